"""``uncad evaluate``: score any planner's saved outputs against the samples of a data split.

Researchers run their own model, save its trajectories in the documented file format, and
get uncad's planning metrics (and map AP / calibration when map predictions are included) as
JSON and Markdown, under both protocols.

The file format and the scoring are :mod:`uncad.prediction_file` (importable from here as well);
this is the command over them (``uncad eval``, the command that scores a checkpoint, is
:mod:`uncad.eval`).
"""

from __future__ import annotations

import argparse
from typing import Callable, Optional

from .data.sources import add_perception_argument, evaluation_perception, load_data
from .metrics.registry import metric_names
from .metrics.results import Protocol
from .metrics.tables import format_table
from .outputs import prepare_out
from .prediction_file import evaluate_predictions, load_predictions, write_evaluation
from .sim.perception import PerceptionConfig

# Re-exported: they lived in uncad.evaluate, this command's module before uncad.prediction_file.
from .prediction_file import MAX_ABS_VALUE, Evaluation, PredictionFile, save_predictions  # noqa: F401


def _load_samples(spec: str, perception: Optional[PerceptionConfig] = None):
    """The split's samples, as ``uncad eval`` reads them (indirection so tests can inject
    hand-built samples); ``perception``: the raster (default: preset clear)."""
    return load_data(spec, perception=perception)


def run(args: argparse.Namespace, loader: Callable[[str], list] | None = None) -> int:
    prepare_out(args.out, "evaluate")  # a read-only or full --out: one line before the work
    pred = load_predictions(args.predictions)
    perception = evaluation_perception(getattr(args, "perception", "clear"))  # no checkpoint here: the default geometry
    samples = (loader or _load_samples)(args.data, **({"perception": perception} if perception != PerceptionConfig() else {}))
    evaluation = evaluate_predictions(pred, samples, args.protocol, args.metrics, args.allow_missing)
    written = write_evaluation(evaluation, args.out)
    print(format_table(evaluation.aggregates, markdown=False))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="score a planner's saved trajectories against a data split",
        description=__doc__.split("\n\n")[1]
        + " File format: see `python -c 'import uncad.prediction_file; help(uncad.prediction_file)'` or docs/metrics.md.",
    )
    p.add_argument(
        "--predictions",
        required=True,
        help="prediction .npz (sample_id, plan [N, 6, 2], optional frame / map_* / agent_* with agent_motion*), "
        "e.g. from `uncad eval --save-predictions`",
    )
    p.add_argument("--data", required=True, help="data split spec, as for `uncad train` (e.g. real-val, procedural:50:1)")
    p.add_argument("--out", required=True, help="folder for metrics.json and metrics.md")
    p.add_argument(
        "--protocol",
        nargs="+",
        choices=[x.value for x in Protocol],
        default=["stp3", "uniad"],
        help="aggregation protocols (default: both)",
    )
    p.add_argument("--metrics", nargs="+", choices=metric_names(), default=None, help="planning metrics (default: all)")
    p.add_argument("--allow-missing", action="store_true", help="skip split samples without a prediction instead of failing")
    add_perception_argument(
        p,
        "degradation preset of the split's simulated raster; it decides which GT agents count as "
        "visible for detection recall, so give the one `uncad eval --save-predictions` ran with",
    )
    p.set_defaults(func=run)
