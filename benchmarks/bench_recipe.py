"""Old vs new training recipe, in the same run, at equal training CPU-minutes.

Runs ``scripts/recipe_study.py`` twice, one after the other, each single-threaded for
``--minutes`` of training CPU time (evaluation excluded) on the VAD-style + UncAD model:

* old: the recipe of the first shipped checkpoints (3 encoder stages, learned agent and map
  queries, global map attention, absolute plan anchors, focal mode scores, lr 1e-3, real-train +
  procedural);
* new: ``configs/vad_uncad.yaml`` as committed (docs/training_recipe.md).

and prints their real-val figures side by side with the new/old ratio. Both runs see the same
machine within minutes of each other, so the ratio is meaningful even on a loaded machine.
The constant-velocity DE (0.754 m on real-val) is the no-learning reference for the plans.

    python benchmarks/bench_recipe.py [--minutes 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OLD = dict(
    ov={
        "encoder_stages": 3,
        "agent_query_init": "learned",
        "map_dense_aux": False,
        "map_head_mode": None,
        "plan_prior": "none",
        "map_query_init": "learned",
        "plan_score_prior": False,
        "loss": {"plan_cls_loss": "focal"},
    },
    lr=1e-3,
    data=["real-train", "real-train", "real-train", "real-train", "procedural:150:1"],
)


def run(minutes: float, out: Path, old: bool) -> dict:
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "recipe_study.py"),
        "--model",
        "vad_uncad",
        "--minutes",
        str(minutes),
        "--eval-every",
        str(minutes),
        "--out",
        str(out),
    ]
    if old:
        cmd += ["--ov", json.dumps(OLD["ov"]), "--lr", str(OLD["lr"]), "--data", json.dumps(OLD["data"])]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return [json.loads(line) for line in out.read_text().splitlines() if '"step"' in line][-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=3.0, help="training CPU-minutes per recipe")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old = run(a.minutes, Path(tmp) / "old.jsonl", old=True)
        new = run(a.minutes, Path(tmp) / "new.jsonl", old=False)
    rows = [
        ("steps", "step", 1.0),
        ("map mAP (%)", "map_ap", 100.0),
        ("detection recall 2 m (%)", "recall_2m", 100.0),
        ("detection precision 2 m (%)", "precision_2m", 100.0),
    ]
    print(f"training CPU-minutes per recipe: {a.minutes}")
    print(f"{'metric':32s} {'old':>9s} {'new':>9s} {'new/old':>8s}")
    for label, key, scale in rows:
        o, n = old[key] * scale, new[key] * scale
        print(f"{label:32s} {o:9.2f} {n:9.2f} {n / o if o else float('inf'):8.2f}")
    o, n = old["selected"]["l2"], new["selected"]["l2"]
    print(f"{'DE stp3 Avg (m), selected':32s} {o:9.2f} {n:9.2f} {n / o:8.2f}   (constant velocity 0.75)")


if __name__ == "__main__":
    main()
