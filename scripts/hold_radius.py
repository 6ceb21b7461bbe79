"""Choose the plan hold deadband (``uncad.model.ego_status.HOLD_RADIUS``) by measurement.

For each checkpoint and data spec: the raw plans (``plan_hold_radius=0``) are scored with every
waypoint within r of the origin set to 0, for each r, beside both ego-status baselines. For a
one-plan-per-command model (the VAD baseline) this is exactly the model's own rule; for
multi-mode models the model applies it before selection. docs/training_recipe.md, "The hold
deadband", has the table this printed.

    python scripts/hold_radius.py --data real-train views:real-train --checkpoints checkpoints/vad_base
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from uncad.baselines import ConstantVelocity, EgoMLPBaseline, default_mlp_checkpoint, load_ego_mlp
from uncad.scoring import load_data_for, load_planner, predict, score
from uncad.model.ego_status import ego_status_arrays, hold_still


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", default=["real-train"])
    ap.add_argument("--checkpoints", nargs="+", default=["checkpoints/vad_base"])
    ap.add_argument("--radii", type=float, nargs="+", default=[0.0, 0.02, 0.05, 0.1, 0.2])
    args = ap.parse_args()
    torch.set_num_threads(1)
    for spec in args.data:
        samples = load_data_for(args.checkpoints, spec)
        hist, cmd, _, _ = ego_status_arrays(samples)
        rows = {}
        for path in args.checkpoints:
            rows[path] = predict(load_planner(path, plan_hold_radius=0.0)[0], samples)
        pred0 = next(iter(rows.values()))
        rows["ego-status MLP"] = dataclasses.replace(
            pred0, traj=EgoMLPBaseline(load_ego_mlp(default_mlp_checkpoint()), 0.0).plan(hist, cmd)
        )
        rows["constant velocity"] = dataclasses.replace(pred0, traj=ConstantVelocity(hold_radius=0.0).plan(hist))
        print(f"## {spec} ({len(samples)} samples): DE (m) / CR grid (%) / CR box (%), stp3 Avg")
        for name, pred in rows.items():
            cells = []
            for r in args.radii:
                p = score(dataclasses.replace(pred, traj=hold_still(pred.traj, r)), samples)["planning"]["stp3"]["all"]
                de, cr, crb = (p[k]["columns"]["avg"] for k in ("l2", "collision_grid", "collision_box"))
                cells.append(f"r={r:g}: {de:.4f} / {100 * cr:.2f} / {100 * crb:.2f}")
            print(f"{name:24s} " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
