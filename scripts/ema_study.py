"""Does a weight average (``optim.ema_decay``) help? The study behind docs/training_recipe.md,
"Weight average (round 17)".

A run trained with ``optim.ema_decay`` > 0 holds both arms at equal CPU-minutes: the average
steps nothing, so its online weights (``optim.safetensors``, ``online/``) are exactly the weights
of the same run without it (tests/test_train.py checks the loss sequences are identical). For
each run folder given, this exports its last checkpoint twice (``average``: as saved; ``online``:
the online weights put back), runs the shipped post-steps on each (``uncad calibrate``, ``uncad
refit-motion`` on real-train), evaluates both with ``uncad eval`` on every ``--data`` spec and
prints one row per run, arm and spec: map mAP, boundary / divider AP, detection recall (visible)
/ precision at 2 m, DE / CR (stp3 Avg) and the coverage of b at 1·b for dividers / boundaries::

    uncad train configs/vad_uncad.yaml name=vad_uncad_ema_s0 seed=0 out_dir=runs/r17 optim.ema_decay=0.995
    python scripts/ema_study.py runs/r17/vad_uncad_ema_s0 --out runs/r17/study

Not part of the test suite (minutes per run).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from uncad import checkpoint as ck
from uncad.checkpoint_io import MODEL_FILE, OPTIM_FILE, _write_tensors
from uncad.demo import finish_recipe


def export_arms(run: Path, out: Path) -> dict[str, Path]:
    """``{"average": folder, "online": folder}`` from the run's last checkpoint (inference only)."""
    last = ck.find_latest(run)
    if last is None:
        sys.exit(f"{run}: no checkpoint")
    online = ck.read_online_weights(last)
    if online is None:
        sys.exit(f"{last}: no online weights (trained without optim.ema_decay)")
    arms = {}
    for arm in ("average", "online"):
        dest = out / f"{run.name}_{arm}"
        if not dest.is_dir():  # exported and post-stepped by an earlier call: reused
            tmp = out / f".tmp-{run.name}_{arm}"
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(last, tmp, ignore=shutil.ignore_patterns(OPTIM_FILE))
            if arm == "online":
                _write_tensors(online, tmp / MODEL_FILE)
            finish_recipe(tmp)
            tmp.rename(dest)
        arms[arm] = dest
    return arms


def row(report: dict) -> dict:
    ap, det = report["map_ap"]["ap_class"], report["detection"]
    st = report["planning"]["stp3"]["all"]
    cov = report.get("calibration", {}).get("coverage", {})
    c1 = {c: (cov.get(c, {}).get("1.0") or {}).get("empirical") for c in ("divider", "boundary")}
    return {
        "map_mAP": 100 * report["map_ap"]["mean_ap"],
        "boundary_AP": 100 * ap["boundary"],
        "divider_AP": 100 * ap["divider"],
        "recall_2m": 100 * det["recall_2m"],
        "precision_2m": 100 * det["precision_2m"],
        "DE": st["l2"]["columns"]["avg"],
        "CR": 100 * st["collision_grid"]["columns"]["avg"],
        "cov1_div": None if c1["divider"] is None else 100 * c1["divider"],
        "cov1_bnd": None if c1["boundary"] is None else 100 * c1["boundary"],
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders trained with optim.ema_decay > 0")
    p.add_argument("--data", nargs="+", default=["real-val", "views:real-val"])
    p.add_argument("--out", type=Path, default=Path("runs/ema_study"))
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for run in args.runs:
        for arm, folder in export_arms(run, args.out).items():
            for spec in args.data:
                rep_dir = args.out / "eval" / f"{folder.name}_{spec.replace(':', '_')}"
                cmd = [sys.executable, "-m", "uncad.cli", "eval", str(folder), "--data", spec, "--out", str(rep_dir), "--threads", "1"]
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                r = {"run": run.name, "arm": arm, "data": spec, **row(json.loads((rep_dir / "report.json").read_text()))}
                print(json.dumps(r), flush=True)
                rows.append(r)
    (args.out / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


if __name__ == "__main__":
    main()
