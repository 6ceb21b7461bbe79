"""``uncad eval``: the paper's tables from a checkpoint and a data split.

A thin command over :mod:`uncad.scoring` (the report: Table 1 layout per protocol, the
turning/straight split of Table 2, map AP and calibration, agent detection and motion, the
selection's effect), written as ``report.json`` + ``report.md``; it prints the comparison and
perception tables and, for a model with a Laplace map head, the calibration of its scale b.
``--oracle`` adds ``report["oracle"]`` (:func:`uncad.oracle.oracle_selection`: the planner's
candidates re-selected with ground-truth perception, an analysis of the selection, not a model
result), ``--baselines`` the ego-status rows (:mod:`uncad.baselines`), ``--save-predictions``
the prediction file :mod:`uncad.prediction_file` describes.

The scoring functions and the tables over several reports (:func:`comparison_table`,
:func:`calibration_table`, :func:`mean_spread`, from :mod:`uncad.metrics.report`) are importable
from here as well; ``uncad ablate`` (Table 3) is :mod:`uncad.ablate`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from . import checkpoint as ck
from .baselines import RASTER_READERS_LABEL, score_baselines, score_raster_readers
from .data.sources import add_perception_argument, evaluation_perception, load_data
from .metrics.planning import PlanningTargets
from .metrics.report import calibration_table, comparison_table, perception_table
from .model.ego_status import HOLD_RADIUS, MAX_HOLD_RADIUS
from .model.registry import image_size_of
from .oracle import check_scale, oracle_selection
from .outputs import prepare_out
from .prediction_file import save_predictions
from .scoring import EvalConfig, load_planner, predict, score, write_report
from .selection import add_selection_arguments, apply_selection, selection_from_args, selection_label, selection_record

# Re-exported: these lived here before uncad.scoring, uncad.data.sources and uncad.metrics.report.
from .metrics.detection import gt_visibility  # noqa: F401
from .metrics.report import PLANNING_METRICS, SUBSETS, TABLE_METRICS, mean_spread, planning_results, planning_tables  # noqa: F401
from .metrics.report import fmt_fraction as _frac, fmt_scaled as _fmt, subset_result as _subset  # noqa: F401
from .planner_output import PlannerOutput  # noqa: F401
from .scoring import checkpoint_states, detection_quality, evaluate_planner, map_quality, motion_quality  # noqa: F401
from .scoring import report_markdown, selection_effect  # noqa: F401


def _hold_radius(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 <= value <= MAX_HOLD_RADIUS:
        raise argparse.ArgumentTypeError(f"expected metres in [0, {MAX_HOLD_RADIUS:g}], got {text!r}")
    return value


def _cmd_eval(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    if args.oracle:
        check_scale(args.oracle_scale)
    EvalConfig(batch_size=args.batch_size)  # bad arguments and an unwritable --out: one line before the work
    selection = selection_from_args(args)
    prepare_out(args.out, "eval")
    folder = ck.resolve(args.checkpoint)
    model, state = load_planner(folder, **({} if args.hold_radius is None else {"plan_hold_radius": args.hold_radius}))
    apply_selection(model, selection)
    label = ck.run_label(state) + (f" ({selection_label(selection)})" if selection_label(selection) else "")
    samples = load_data(
        args.data,
        args.seed,
        args.limit,
        image_size_of(state["model"]["name"], state["model"]["overrides"]),
        evaluation_perception(args.perception, [state]),
    )
    cfg = EvalConfig(batch_size=args.batch_size, seed=args.seed)
    t0 = time.perf_counter()
    pred = predict(model, samples, cfg.batch_size)
    targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    report = score(pred, samples, cfg, targets=targets)
    report["inference_seconds"] = time.perf_counter() - t0
    hold = float(getattr(getattr(model, "config", None), "plan_hold_radius", HOLD_RADIUS))
    report.update(checkpoint=str(folder), model=state["model"], data=args.data, perception=args.perception, hold_radius=hold)
    report["selection"].update(selection_record(model))
    if args.oracle:
        report["oracle"] = oracle_selection(model, samples, args.oracle_scale, args.batch_size)
    rows = {label: report}
    if args.baselines:
        report["baselines"] = score_baselines(
            samples,
            cfg,
            targets,
            mlp_checkpoint=args.ego_mlp or None,
            hold_radius=hold,
        )
        rows.update({rep["baseline"]: rep for rep in report["baselines"].values()})
    readers = {}
    reader = score_raster_readers(samples, cfg) if args.baselines else None  # the no-learning map and detection references
    if reader is not None:
        report["raster_readers"] = reader
        readers = {RASTER_READERS_LABEL: reader}
    out = Path(args.out)
    write_report(report, out, label)
    print(comparison_table(rows))
    print()
    print(perception_table({**rows, **readers}))
    cal = calibration_table(rows)
    if cal:  # a Laplace map head: the coverage of its scale b beside the nominal
        print()
        print("Calibration of the map uncertainty b (Laplace head):")
        print(cal)
    written = [out / "report.json", out / "report.md"]
    if args.save_predictions:
        written.append(save_predictions(pred, args.save_predictions))
    print("wrote " + ", ".join(map(str, written)))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="score a checkpoint: Table 1 layout, turning/straight split, JSON + Markdown",
        description="Evaluate a checkpoint (folder, its model.safetensors, or a run folder = its best checkpoint).",
    )
    p.add_argument("checkpoint")
    p.add_argument(
        "--data",
        default="real-val",
        help="split spec (real-val, real-train, procedural:N:SEED), a folder of raw logs, "
        "or a camera source nuscenes-converted:DIR[:SPLIT[:DATAROOT]]",
    )
    p.add_argument("--out", default="runs/eval", help="output folder for report.json / report.md")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument(
        "--hold-radius",
        type=_hold_radius,
        default=None,
        metavar="M",
        help="plan waypoints closer than M metres to the current pose are output exactly at it, for the model "
        "and --baselines alike (default: the checkpoint's, 0.05; 0 = the raw regression output, which the "
        "ST-P3 grid counts as a collision when a stopped ego moves 1 mm; docs/training_recipe.md)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the perception degradations")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--limit", type=int, default=0, help="score only this many samples, evenly spaced (0 = all)")
    add_perception_argument(
        p,
        "degradation preset of the simulated sensor raster, on the raster geometry the checkpoint was "
        "trained on (docs/data.md, 'Which raster an evaluation renders'): does the model's uncertainty react?",
    )
    p.add_argument(
        "--oracle",
        action="store_true",
        help="also re-select the planner's candidates with ground-truth map/agents "
        '(an analysis of the selection, not a model result): report.json key "oracle" and a report.md section',
    )
    p.add_argument(
        "--oracle-scale", type=float, default=0.5, metavar="B", help="with --oracle: Laplace scale b (m) of the ground-truth map points"
    )
    p.add_argument(
        "--baselines",
        action="store_true",
        help="also score the ego-status baselines (constant velocity, ego-status MLP) "
        'on the same samples: rows of the printed tables, report.json key "baselines"; and the no-learning raster '
        'readers (map elements and agent blobs read off the input raster): a row of the perception table, key "raster_readers"',
    )
    p.add_argument(
        "--ego-mlp", default="", metavar="DIR", help="with --baselines: the ego-status MLP checkpoint (default checkpoints/ego_mlp)"
    )
    p.add_argument(
        "--save-predictions",
        default="",
        metavar="FILE",
        help="write every sample's selected plan, all candidates, map "
        "elements (points, b, class scores) and agent boxes with scores, motion modes and velocity as an .npz that "
        "`uncad evaluate --predictions` scores (it reproduces this report's planning, map, detection and motion numbers)",
    )
    add_selection_arguments(p)
    p.set_defaults(func=_cmd_eval)


__all__ = [
    "EvalConfig",
    "PlannerOutput",
    "predict",
    "evaluate_planner",
    "planning_results",
    "planning_tables",
    "comparison_table",
    "report_markdown",
    "mean_spread",
    "score",
    "load_planner",
    "load_data",
    "calibration_table",
]
