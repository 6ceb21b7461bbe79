"""Is the plan head's trajectory MLP alive? Dead ReLU units and the spread of its residual.

For each checkpoint, on the first 128 samples of a split: how many units of each hidden layer of
``plan_head.traj`` any sample activates, and how much the residual it adds to ``prior + anchor``
varies across samples (metres, std over samples, mean over commands, modes, steps and x/y). A
dead head adds one constant to every plan: std 0.

    python scripts/diagnostics/plan_head_alive.py checkpoints/vad_base checkpoints/vad_uncad [--data real-train]
"""

from __future__ import annotations

import argparse

import torch

from uncad import scoring
from uncad.batch import collate


def alive(planner, samples) -> dict:
    """Units ever active per hidden layer of ``plan_head.traj`` and the residual's spread (metres)."""
    head = planner.plan_head
    seen = {}
    hook = head.traj.register_forward_hook(lambda mod, args, out: seen.update(q=args[0], r=out))
    try:
        with torch.no_grad():
            planner(collate(samples)[0])
            x, units = seen["q"], []
            for layer in head.traj.layers[:-1]:
                x = head.traj.act(layer(x))
                units.append(int(((x.reshape(-1, x.shape[-1]) > 0).any(0)).sum()))
    finally:
        hook.remove()
    r = seen["r"].reshape(len(samples), -1) * head.cfg.motion_scale
    return {"units": units, "width": head.cfg.dim, "residual_std_m": float(r.std(0).mean()), "residual_mean_abs_m": float(r.abs().mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--data", default="real-train")
    ap.add_argument("--samples", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| checkpoint | active units per hidden layer | residual std over samples (m) | mean abs residual (m) |\n|---|---|---:|---:|")
    for ck in args.checkpoints:
        planner, _ = scoring.load_planner(ck, plan_hold_radius=0.0)
        a = alive(planner.eval(), scoring.load_data_for([ck], args.data)[: args.samples])
        units = " / ".join(f"{u}/{a['width']}" for u in a["units"])
        print(f"| {ck} | {units} | {a['residual_std_m']:.4f} | {a['residual_mean_abs_m']:.4f} |", flush=True)


if __name__ == "__main__":
    main()
