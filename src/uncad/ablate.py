"""``uncad ablate``: Table 3 of the paper, the five ablation rows of the VAD family.

Each row (:data:`ABLATION_ROWS`) is a checkpoint under ``--checkpoints`` (:func:`ablation_checkpoints`:
``vad_base``, ``vad_mue``, ``vad_uncad``) with the selection rule the row names (top score, CAS or
UCAS), scored by :func:`uncad.scoring.evaluate_planner` on the same samples; ``ablation.json`` holds every
row's report and ``ablation.md`` the table of CR and DACR (stp3, Avg).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from .data.sources import add_perception_argument, evaluation_perception, load_data
from .metrics.report import PROTOCOL_NOTES, fmt_scaled
from .outputs import prepare_out
from .scoring import EvalConfig, checkpoint_states, evaluate_planner, load_planner
from .selection import add_selection_arguments, apply_selection, selection_from_args, selection_label, selection_record

# Table 3 rows for the VAD family: (ID, mue, ugpnp, cas, ucas).
ABLATION_ROWS = (
    (1, False, False, False, False),
    (2, True, False, False, False),
    (3, True, True, False, False),
    (4, True, True, True, False),
    (5, True, True, False, True),
)


def ablation_checkpoints(root: Path) -> dict[int, Path]:
    """Checkpoint per Table 3 row under ``root``: ID-1 ``vad_base``, ID-2 ``vad_mue``; ID-3..5
    share ``vad_uncad``'s weights, because CAS and UCAS change only the selection, not the model."""
    return {1: root / "vad_base", 2: root / "vad_mue", 3: root / "vad_uncad", 4: root / "vad_uncad", 5: root / "vad_uncad"}


def _cmd_ablate(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    EvalConfig(batch_size=args.batch_size)
    selection = selection_from_args(args)
    if selection.rule != "own":
        from .errors import ConfigError

        raise ConfigError(
            "selection.rule: each Table 3 row sets the rule (ID-1..3 top, ID-4 cas, ID-5 ucas); "
            f"expected thresholds only, got {selection.rule!r}"
        )
    prepare_out(args.out, "ablate")
    paths = ablation_checkpoints(Path(args.checkpoints))
    samples = load_data(
        args.data, args.seed, args.limit, perception=evaluation_perception(args.perception, checkpoint_states(paths.values()))
    )
    rows, table = {}, []
    for i, mue, ugpnp, cas, ucas in ABLATION_ROWS:
        path = paths[i]
        model, _ = load_planner(path)
        if (model.config.mue, model.config.ugpnp) != (mue, ugpnp):
            from .errors import CheckpointError

            raise CheckpointError(
                f"{path}: model: expected mue={mue}, ugpnp={ugpnp} for Table 3 row ID-{i}, "
                f"got mue={model.config.mue}, ugpnp={model.config.ugpnp}"
            )
        apply_selection(model, dataclasses.replace(selection, rule="ucas" if ucas else "cas" if cas else "top"))
        rep = evaluate_planner(model, samples, EvalConfig(batch_size=args.batch_size, seed=args.seed))
        rep["selection"].update(selection_record(model))
        rows[f"ID-{i}"] = rep
        agg = rep["planning"]["stp3"]["all"]
        tick = lambda b: "✓" if b else ""  # noqa: E731
        table.append(
            f"| {i} | {tick(mue)} | {tick(ugpnp)} | {tick(cas)} | {tick(ucas)} | "
            f"{fmt_scaled(agg['collision_grid']['columns']['avg'], 100)} | {fmt_scaled(agg['dacr']['columns']['avg'], 100)} |"
        )
    md = "\n".join(
        [
            "| ID | MUE | UGPnP | CAS | UCAS | CR (%) | DACR (%) |",
            "|---|---|---|---|---|---:|---:|",
            *table,
            "",
            f"{PROTOCOL_NOTES['stp3']}; Avg columns; data {args.data}, perception {args.perception}"
            + (f"; {selection_label(selection)} (every row)" if selection_label(selection) else "")
            + ".",
        ]
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(rows, indent=1))
    (out / "ablation.md").write_text(md + "\n")
    print(md)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    a = sub.add_parser(
        "ablate",
        help="Table 3: the five ablation rows of the VAD family",
        description="Table 3 of the paper for the VAD family: checkpoints vad_base (ID-1), vad_mue (ID-2) and "
        "vad_uncad (ID-3, and with CAS / UCAS selection ID-4 / ID-5) under --checkpoints.",
    )
    a.add_argument("--checkpoints", default="checkpoints")
    a.add_argument("--data", default="real-val")
    a.add_argument("--out", default="runs/ablate")
    a.add_argument("--batch-size", type=int, default=16)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--threads", type=int, default=2)
    a.add_argument("--limit", type=int, default=0, help="score only this many samples, evenly spaced (0 = all)")
    add_perception_argument(a, "degradation preset of the simulated sensor raster")
    add_selection_arguments(a)  # thresholds only: each row sets the rule
    a.set_defaults(func=_cmd_ablate)


__all__ = ["ABLATION_ROWS", "ablation_checkpoints"]
