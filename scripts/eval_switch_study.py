"""Which eval-only switches should the shipped checkpoints carry? Measured on training data.

Eval-only planner switches (``uncad.model.families.EVAL_ONLY_SWITCHES``) change what a trained
network's outputs become, never its weights, so each combination can be scored on the same
checkpoint. Every ``--combo NAME:KEY=VALUE,...`` (on top of the checkpoint's own switches; the
checkpoint as shipped is always row ``own``) is run through the full ``uncad eval`` scoring on
every ``--data`` spec and printed as one row: detection recall@2m over visible agents /
precision@2m / centre-distance mAP, the selected plan's DE and CR (stp3 Avg) and the top-scored
plan's, DACR, and the share of samples whose plan the selection changed.

    python scripts/eval_switch_study.py checkpoints/vad_uncad checkpoints/sparsedrive_base --data real-train \\
        --combo reader:agent_reader_proposals_eval=true \\
        --combo reader+gate:agent_reader_proposals_eval=true,agent_free_space_gate=true --out /tmp/study.jsonl

Only training data should decide what ships; pass another spec only to look.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
import yaml

from uncad.model.families import EVAL_ONLY_SWITCHES
from uncad.scoring import EvalConfig, evaluate_planner, load_data_for, load_planner


def parse_combo(text: str) -> tuple[str, dict]:
    """``NAME:KEY=VALUE,...`` -> (name, overrides); only eval-only switches are accepted."""
    name, sep, body = text.partition(":")
    if not sep or not name:
        raise SystemExit(f"--combo {text!r}: expected NAME:KEY=VALUE[,KEY=VALUE...]")
    over = {}
    for item in filter(None, body.split(",")):
        key, eq, raw = item.partition("=")
        if not eq or key not in EVAL_ONLY_SWITCHES:
            raise SystemExit(f"--combo {text!r}: {key!r} is not an eval-only switch ({', '.join(EVAL_ONLY_SWITCHES)})")
        over[key] = yaml.safe_load(raw)
    return name, over


def row(report: dict) -> dict:
    """The figures of one report this study compares."""
    p, top, det = report["planning"]["stp3"]["all"], report["selection"]["top_plan_stp3"], report.get("detection") or {}
    return {
        "recall_2m": det.get("recall_2m"),
        "precision_2m": det.get("precision_2m"),
        "det_map": det.get("mean_ap"),
        "de": p["l2"]["columns"]["avg"],
        "cr": p["collision_grid"]["columns"]["avg"],
        "dacr": p["dacr"]["columns"]["avg"],
        "top_de": top["l2"]["columns"]["avg"],
        "top_cr": top["collision_grid"]["columns"]["avg"],
        "changed": report["selection"]["changed_fraction"],
    }


def pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--data", nargs="+", default=["real-train"])
    ap.add_argument("--combo", action="append", default=[], help="NAME:KEY=VALUE,... (eval-only switches)")
    ap.add_argument("--out", type=Path, default=None, help="append one JSON line per row")
    args = ap.parse_args()
    torch.set_num_threads(1)
    combos = [("own", {})] + [parse_combo(c) for c in args.combo]
    print(
        "| checkpoint | data | switches | recall / precision / det. mAP (%) | DE (m) / CR (%) | top plan DE / CR | DACR (%) | changed (%) |"
    )
    print("|---|---|---|---|---|---|---:|---:|")
    for data in args.data:
        samples = load_data_for(args.checkpoints, data)
        for ck in args.checkpoints:
            for name, over in combos:
                t0 = time.perf_counter()
                planner, _ = load_planner(ck, **over)
                r = row(evaluate_planner(planner, samples, EvalConfig()))
                print(
                    f"| {Path(ck).name} | {data} | {name} | {pct(r['recall_2m'])} / {pct(r['precision_2m'])} / {pct(r['det_map'])} "
                    f"| {r['de']:.3f} / {pct(r['cr'])} | {r['top_de']:.3f} / {pct(r['top_cr'])} | {pct(r['dacr'])} | {pct(r['changed'])} |",
                    flush=True,
                )
                if args.out is not None:
                    with args.out.open("a") as f:
                        f.write(
                            json.dumps(
                                {"checkpoint": ck, "data": data, "combo": name, "switches": over, **r, "seconds": time.perf_counter() - t0}
                            )
                            + "\n"
                        )


if __name__ == "__main__":
    main()
