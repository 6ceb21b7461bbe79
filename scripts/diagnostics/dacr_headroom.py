"""How far can a selection lower DACR on a planner's own candidates, and what does UCAS's boundary
test leave? (docs/findings.md, point 23)

On a data spec, for one checkpoint (its own selection, lane keeping included), stp3 Avg DE / CR /
DACR of:

- ``own``: the planner's selection; ``top``: its top-scored candidate (moved into its lane);
- ``floor``: per sample, the best of the command's K scored candidates by DACR against the GT
  drivable area (an oracle choice, DACR only: what the candidates allow, not a selection);
- the point-distance boundary test (UCAS's, ``boundary_distance`` d) with the predicted map and
  with the GT map (``uncad.oracle.oracle_map``; no uncertain-area term there);
- the footprint test of :mod:`uncad.footprint` (``UCASConfig.boundary_footprint`` is its
  ``+0.0 m added`` row, with the planner's own boundary threshold): a waypoint is flagged when a
  confident boundary point (top class here), the polylines resampled every 0.25 m, lies inside
  the ego box grown by ``margin``; ``added`` ignores the points already inside the standing
  ego's box (as ``added_contact_only`` does for agents). It replaces the boundary term in UCAS's
  count; the agent and uncertain-area terms and the ranking stay UCAS's.

    python scripts/diagnostics/dacr_headroom.py checkpoints/vad_uncad views:real-train 4

(args: checkpoint, spec, every n-th sample). One thread; ~15 min for 1,880 samples.
"""

import dataclasses
import sys

import numpy as np
import torch

from uncad.batch import collate
from uncad.footprint import footprint_boundary_steps
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.report import per_sample_planning
from uncad.oracle import oracle_map
from uncad.scene import MapClass
from uncad.scoring import load_data_for, load_planner
from uncad.select import select_plan, track_yaw

DISTANCES = (0.5, 0.9, 1.2, 1.65)
MARGINS = (-0.3, 0.0)


def footprint_flags(traj, map_pred, map_mask, cfg, margin: float, added: bool) -> torch.Tensor:
    """[B, N, T] bool: uncad.footprint's test with a confident boundary (top class, probability >=
    the selection's threshold), the footprint grown by ``margin``, the standing ego's kerb ignored
    with ``added``."""
    B, N, _, _ = traj.shape
    logits = map_pred.logits
    keep = (logits[..., int(MapClass.BOUNDARY)].sigmoid() >= cfg.boundary_score_min) & (logits.argmax(-1) == int(MapClass.BOUNDARY))
    if map_mask is not None:
        keep = keep & map_mask
    yaw = track_yaw(torch.cat([torch.zeros_like(traj[:, :, :1]), traj], 2), traj.new_zeros((B, N)), cfg.static_displacement)
    return footprint_boundary_steps(
        traj, yaw, map_pred.points.float(), keep, cfg.ego_length, cfg.ego_width, cfg.ego_forward_offset, margin, added
    )


def rank(sel, bd_steps: torch.Tensor, logits: torch.Tensor, use_unc: bool) -> torch.Tensor:
    """UCAS's choice with ``bd_steps`` as the boundary term: least count, then highest logit."""
    num = sel.agent_hits + (sel.unc_flag.long() if use_unc else 0) + bd_steps.long().sum(-1)
    kept = num == num.amin(-1, keepdim=True)
    idx = torch.where(kept, logits, torch.full_like(logits, -float("inf"))).argmax(-1)
    return sel.candidates[torch.arange(len(idx)), idx]


# long: one pass over the samples gathers every row, so the planner runs once per batch
def main(ckpt: str, spec: str, stride: int) -> None:
    torch.set_num_threads(1)
    planner, _ = load_planner(ckpt)
    planner.eval()
    samples = load_data_for([ckpt], spec)[::stride]
    base = planner.selection_config()
    rows: dict[str, list] = {"own": [], "top": []}
    cands, ids = [], []
    with torch.no_grad():
        for st in range(0, len(samples), 16):
            inputs, tg = collate(samples[st : st + 16])
            out = planner(inputs)
            _, logits = out.plan.for_command(inputs.command)
            own = select_plan(out.plan, inputs.command, out.map, out.agents, base)
            rows["own"].append(own.traj)
            rows["top"].append(own.candidates[torch.arange(len(logits)), logits.argmax(-1)])
            cands.append(own.candidates.numpy())
            gt_map, gt_mask = oracle_map(tg, 0.5)
            for d in DISTANCES:
                cfg = dataclasses.replace(base, boundary_distance=d)
                sel = select_plan(out.plan, inputs.command, out.map, out.agents, cfg)
                rows.setdefault(f"points {d} m, predicted map", []).append(sel.traj)
                cfg = dataclasses.replace(cfg, use_uncertainty=False)
                sel = select_plan(out.plan, inputs.command, gt_map, out.agents, cfg, map_mask=gt_mask)
                rows.setdefault(f"points {d} m, GT map", []).append(sel.traj)
            nobd = select_plan(out.plan, inputs.command, out.map, out.agents, dataclasses.replace(base, use_boundary=False))
            for m in MARGINS:
                for added in (False, True):
                    tag = f"footprint {m:+.1f} m{' added' if added else ''}"
                    fp = footprint_flags(nobd.candidates, out.map, None, base, m, added)
                    rows.setdefault(f"{tag}, predicted map", []).append(rank(nobd, fp, logits, True))
                    fp = footprint_flags(nobd.candidates, gt_map, gt_mask, base, m, added)
                    rows.setdefault(f"{tag}, GT map", []).append(rank(nobd, fp, logits, False))
            ids += [x.meta.sample_id for x in samples[st : st + 16]]
    targets = PlanningTargets.from_targets([x.targets for x in samples], ids)

    def per(traj: np.ndarray, metric: str) -> np.ndarray:
        return per_sample_planning(traj, targets, (metric,))[metric][0]

    cands = np.concatenate(cands)
    with np.errstate(all="ignore"):
        floor = np.nanmin(np.stack([per(cands[:, k], "dacr") for k in range(cands.shape[1])], 1), 1)
    print(f"{ckpt} on {spec}, every {stride}th sample ({len(samples)}); K = {cands.shape[1]} candidates")
    own = per(torch.cat(rows["own"]).numpy(), "dacr")
    events = int((own > 0).sum())
    avoidable = int(((own > 0) & (floor == 0)).sum())
    print(f"{'floor (best candidate by GT DACR)':44s} DACR {100 * np.nanmean(floor):.3f}")
    print(f"samples where the own selection conflicts: {events}, of them with a conflict-free candidate: {avoidable}")
    for name, parts in rows.items():
        t = torch.cat(parts).numpy()
        de, cr, dacr = (np.nanmean(per(t, m)) for m in ("l2", "collision_grid", "dacr"))
        print(f"{name:44s} DE {de:.4f} CR {100 * cr:.3f} DACR {100 * dacr:.3f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 1)
