"""Where do a planner's drivable-area conflicts happen? (docs/findings.md, point 23, round 15)

On a data spec, for one checkpoint (its own selection, lane keeping included), every scored
sample's stp3 Avg DACR of the selected plan and of each of the command's scored candidates,
broken down by the driving command and by the GT heading change over the 3 s future. Prints,
per group: scored samples, DACR (%), samples with a conflict, and the floor (the best candidate
per sample by GT DACR, an oracle choice), then DE / CR / DACR of the whole set.

``--passes N`` applies the selection's lane keeping N times in a row (each pass re-reads the
predicted lane sides along the moved path): the round-15 prototype of "lane keeping that bends
turns", not a selection option (it raised DACR, docs/findings.md point 23). ``--parallel C``
sets the least ``|cos|`` between a lane side and the path (``uncad.lane_keep.PARALLEL``, 0.8
as shipped), the other prototype of round 15.

    python scripts/diagnostics/dacr_conflicts.py checkpoints/vad_uncad views:real-train 4 [--passes 2]

(args: checkpoint, spec, every n-th sample; add ``--parallel 0.6`` for the relaxed sides). One thread; ~5 min for 1,880 samples.
"""

import argparse

import numpy as np
import torch

import uncad.lane_keep as lk
import uncad.select as select_module
from uncad.batch import collate
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.report import per_sample_planning
from uncad.scene import Command
from uncad.scoring import load_data_for, load_planner
from uncad.select import select_plan

YAW_BINS = (0.0, 0.1, 0.3, 0.7, np.inf)  # |GT heading change| over the future, rad


def repeat_lane_keep(passes: int) -> None:
    """Make the selection apply lane keeping ``passes`` times (a prototype; 1 = as shipped)."""
    once = select_module.lane_keep

    def repeated(traj, map_pred, max_shift, ramp=3.0, map_mask=None, max_b=None):
        for _ in range(passes):
            traj = once(traj, map_pred, max_shift, ramp, map_mask, max_b)
        return traj

    select_module.lane_keep = repeated


def run(ckpt: str, spec: str, stride: int):
    """Selected plans [N, T, 2], candidates [N, K, T, 2], commands [N], the samples."""
    planner, _ = load_planner(ckpt)
    planner.eval()
    samples = load_data_for([ckpt], spec)[::stride]
    cfg = planner.selection_config()
    own, cands, cmd = [], [], []
    with torch.no_grad():
        for st in range(0, len(samples), 16):
            inputs, _ = collate(samples[st : st + 16])
            out = planner(inputs)
            sel = select_plan(out.plan, inputs.command, out.map, out.agents, cfg)
            own.append(sel.traj.numpy())
            cands.append(sel.candidates.numpy())
            cmd.append(inputs.command.numpy())
    return np.concatenate(own), np.concatenate(cands), np.concatenate(cmd), samples


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("spec")
    p.add_argument("stride", type=int, nargs="?", default=1)
    p.add_argument("--passes", type=int, default=1, help="lane keeping applied this many times (prototype; 1 = shipped)")
    p.add_argument("--parallel", type=float, default=lk.PARALLEL, help="least |cos| of a lane side to the path (prototype)")
    a = p.parse_args()
    torch.set_num_threads(1)
    if a.passes < 1:
        raise SystemExit(f"--passes: expected an integer >= 1, got {a.passes}")
    if not 0.0 <= a.parallel <= 1.0:
        raise SystemExit(f"--parallel: expected a cosine in [0, 1], got {a.parallel}")
    lk.PARALLEL = a.parallel
    if a.passes > 1:
        repeat_lane_keep(a.passes)
    own, cands, cmd, samples = run(a.checkpoint, a.spec, a.stride)
    targets = PlanningTargets.from_targets([x.targets for x in samples], [x.meta.sample_id for x in samples])

    def per(traj: np.ndarray, metric: str) -> np.ndarray:
        return per_sample_planning(traj, targets, (metric,))[metric][0]

    own_res = per_sample_planning(own, targets)  # scored once, every metric read from it
    dacr, de, cr = (own_res[m][0] for m in ("dacr", "l2", "collision_grid"))
    with np.errstate(all="ignore"):
        cand_dacr = np.stack([per(cands[:, k], "dacr") for k in range(cands.shape[1])], 1)  # [N, K]
        floor = np.nanmin(cand_dacr, 1)
    yaw = np.array([abs(float(np.angle(np.exp(1j * x.targets.ego_future_yaw[-1])))) for x in samples])
    scored = ~np.isnan(dacr)
    groups = {f"command {c.name}": cmd == int(c) for c in Command}
    groups.update({f"|heading change| {lo:.1f}-{hi:.1f} rad": (yaw >= lo) & (yaw < hi) for lo, hi in zip(YAW_BINS[:-1], YAW_BINS[1:])})
    print(
        f"{a.checkpoint} on {a.spec}, every {a.stride}th sample ({len(samples)}, {int(scored.sum())} scored);",
        f"lane keeping passes {a.passes}, parallel {a.parallel}",
    )
    print(f"{'group':34s} {'scored':>7s} {'DACR %':>7s} {'conflicts':>9s} {'floor %':>8s}")
    for name, g in groups.items():
        s = g & scored
        if s.any():
            print(
                f"{name:34s} {int(s.sum()):7d} {100 * dacr[s].mean():7.2f} {int((dacr[s] > 0).sum()):9d} {100 * np.nanmean(floor[s]):8.2f}"
            )
    gt = np.stack([x.targets.ego_future[:, :2] for x in samples])
    ends = np.linalg.norm(own[:, -1] - gt[:, -1], axis=-1)
    conflict = scored & (dacr > 0)
    print(
        f"final-waypoint error, median: conflicting {np.median(ends[conflict]):.2f} m, others {np.median(ends[scored & ~conflict]):.2f} m"
    )
    # in the conflicting samples: the selected plan's ADE to the logged path against the nearest
    # conflict-free candidate's (is the way out of the conflict also nearer the log?)
    ade_own = np.linalg.norm(own - gt, axis=-1).mean(-1)
    ade_c = np.linalg.norm(cands - gt[:, None], axis=-1).mean(-1)
    conflict_free = cand_dacr == 0  # NaN (unscored) is not conflict-free
    free = np.where(conflict_free, ade_c, np.inf)
    for name, g in (("turn commands", cmd != int(Command.STRAIGHT)), ("STRAIGHT", cmd == int(Command.STRAIGHT))):
        s = conflict & g & conflict_free.any(1)
        if s.any():
            print(
                f"conflicting, {name}, with a conflict-free candidate: {int(s.sum())};",
                f"ADE median selected {np.median(ade_own[s]):.2f} m, nearest conflict-free candidate {np.median(free[s].min(1)):.2f} m",
            )
    print(
        f"all: DE {np.nanmean(de):.4f} CR {100 * np.nanmean(cr):.3f} DACR {100 * np.nanmean(dacr):.3f},",
        f"conflicts {int(conflict.sum())}, floor {100 * np.nanmean(floor):.3f}",
    )


if __name__ == "__main__":
    main()
