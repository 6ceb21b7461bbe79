"""Does re-reading the agents' velocity off the raster (``agent_velocity_from_raster``) help? (issue 12)

Every checkpoint runs twice on the same samples, with the switch off and on (weights unchanged),
and its own selection picks the plan. Per model the script reports the agents' motion (velocity
error, constant velocity of the estimate, top-1 mode; matched agents, as ``uncad eval``) and the
selected plans' DE / CR (stp3 Avg) with the paired block-bootstrap difference on − off, pooled
over the seeds given (``--checkpoints`` folders, one per seed, each holding NAME/).

    python scripts/raster_velocity_study.py --checkpoints checkpoints runs/seeds/s1 runs/seeds/s2 \\
        --models vad_uncad sparsedrive_base --data real-train views:real-train --limit 1000

Only training data should decide a default; pass another spec only to look.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from uncad.metrics.compare import bootstrap_blocks, paired_bootstrap
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.report import per_sample_planning
from uncad.scoring import load_data_for, load_planner, motion_quality, predict

METRICS = {"l2": ("DE (m)", 1.0), "collision_grid": ("CR (%)", 100.0)}


def run(path: Path, flag: bool, samples, targets) -> dict:
    planner, _ = load_planner(path, agent_velocity_from_raster=flag)
    pred = predict(planner, samples)
    out = per_sample_planning(pred.traj, targets, tuple(METRICS))
    mot = motion_quality(pred, samples)["motion"]  # matched as `uncad eval` matches them
    out["motion"] = {
        split: {k: float(mot[split][k]) for k in ("velocity_error", "cv_pred_velocity_fde", "top1_fde", "min_fde")}
        for split in ("all", "moving")
    }
    out["changed"] = float(pred.changed.mean())
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoints", nargs="+", type=Path, required=True, help="one folder per seed, each holding NAME/")
    p.add_argument("--models", nargs="+", required=True)
    p.add_argument("--data", nargs="+", default=["real-train"])
    p.add_argument("--limit", type=int, default=0)
    p.add_argument("--boot", type=int, default=5000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    samples, blocks, offset = [], [], 0
    for spec in a.data:
        s = load_data_for([c / n for c in a.checkpoints for n in a.models], spec, limit=a.limit)
        b, _ = bootstrap_blocks([x.meta for x in s], 10)
        samples += s
        blocks.append(b + offset)
        offset += int(b.max()) + 1
    blocks = np.concatenate(blocks)
    targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    report = {"data": a.data, "limit": a.limit, "num_samples": len(samples), "models": {}}
    for name in a.models:
        t0 = time.perf_counter()
        runs = {flag: [run(root / name, flag, samples, targets) for root in a.checkpoints] for flag in (False, True)}
        row = {
            "motion": {str(f): [r["motion"] for r in runs[f]] for f in runs},
            "changed": {str(f): [r["changed"] for r in runs[f]] for f in runs},
        }
        for m, (label, scale) in METRICS.items():
            mask = np.logical_and.reduce([r[m][1] for f in runs for r in runs[f]])
            off = np.stack([np.nan_to_num(r[m][0]) for r in runs[False]])
            on = np.stack([np.nan_to_num(r[m][0]) for r in runs[True]])
            d = paired_bootstrap(off, on, mask, blocks, n_boot=a.boot)
            row[m] = d
            lo, hi = d["ci95"]
            print(
                f"{name} {label}: off {d['base'] * scale:.3f} on {d['other'] * scale:.3f} "
                f"diff {d['diff'] * scale:+.3f} [{lo * scale:+.3f}, {hi * scale:+.3f}]"
            )
        for f in (False, True):
            mo = np.mean(
                [
                    [r["motion"][s][k] for s in ("all", "moving") for k in ("velocity_error", "cv_pred_velocity_fde", "top1_fde")]
                    for r in runs[f]
                ],
                0,
            )
            print(
                f"{name} raster velocity {'on ' if f else 'off'}: all v-err {mo[0]:.2f} m/s, CV FDE {mo[1]:.2f}, "
                f"top-1 FDE {mo[2]:.2f}; moving {mo[3]:.2f} / {mo[4]:.2f} / {mo[5]:.2f}"
            )
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
        report["models"][name] = row
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
