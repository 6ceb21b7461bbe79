"""Which visible GT agents does a planner miss? Recall at 2 m split by class, range and crowding.

For every GT agent visible in the input raster (:func:`uncad.metrics.detection.visible_in_raster`)
of a split, whether a kept detection (the planner's own agent score threshold) matched it at 2 m
(the matching of ``recall_2m``), tabulated by class, distance from the ego, and distance to the
nearest other GT agent (crowding: on the 2 m BEV grid, agents 2-4 m apart fall in neighbouring
cells). Optional ``--nms`` runs the checkpoint with another dense-proposal suppression
(``PlannerConfig.agent_proposal_nms``; an eval-time switch, the weights are unchanged).

    python scripts/diagnostics/detection_misses.py checkpoints/vad_uncad [--data real-val] [--nms centre]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from uncad import scoring
from uncad.metrics.detection import _pad_gt, gt_visibility, threshold_match
from uncad.scene import AgentClass


def miss_table(planner, samples) -> np.ndarray:
    """Rows ``[class, range m, nearest other GT m, matched]`` per visible GT agent."""
    pred = scoring.predict(planner, samples)
    boxes, scores = np.asarray(pred.agent_boxes, np.float64), np.asarray(pred.agent_scores, np.float64)
    gt_xy, gt_cls, gt_valid, gt_vis = _pad_gt(
        [s.targets.agent_boxes for s in samples], [s.targets.agent_cls for s in samples], gt_visibility(samples), len(samples)
    )
    dcfg = scoring._planner_detection_config(pred, scoring.EvalConfig())
    m, _ = threshold_match(boxes[..., :2], scores, np.ones(boxes.shape[:2], bool), gt_xy, gt_valid, dcfg)  # [B, A]
    matched = np.zeros_like(gt_valid)
    bb, aa = np.nonzero(m >= 0)
    matched[bb, m[bb, aa]] = True
    d = np.linalg.norm(gt_xy[:, :, None] - gt_xy[:, None], axis=-1)  # [B, G, G]
    d = np.where(gt_valid[:, None, :] & ~np.eye(gt_xy.shape[1], dtype=bool), d, np.inf).min(-1)
    keep = gt_valid & gt_vis
    return np.stack([gt_cls[keep], np.hypot(gt_xy[..., 0], gt_xy[..., 1])[keep], d[keep], matched[keep]], -1).astype(np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", default="real-val")
    ap.add_argument("--nms", choices=("cell", "centre"), default=None, help="dense proposal suppression at eval time")
    ap.add_argument("--radius", type=float, default=1.0, help="metres, for --nms centre")
    args = ap.parse_args()
    torch.set_num_threads(1)
    samples = scoring.load_data_for([args.checkpoint], args.data)
    over = {} if args.nms is None else {"agent_proposal_nms": args.nms, "agent_proposal_radius": args.radius}
    planner, _ = scoring.load_planner(args.checkpoint, **over)
    r = miss_table(planner, samples)
    print(f"{args.checkpoint} on {args.data}: {len(r)} visible GT agents, recall@2m {r[:, 3].mean():.3f}")
    print("| split | bin | GT | recall@2m |\n|---|---|---:|---:|")
    for c in AgentClass:
        k = r[:, 0] == int(c)
        if k.any():
            print(f"| class | {c.name.lower()} | {int(k.sum())} | {r[k, 3].mean():.3f} |")
    for name, col, edges in (("range (m)", 1, (0, 10, 20, 30, np.inf)), ("nearest other GT (m)", 2, (0, 2, 4, 8, np.inf))):
        for lo, hi in zip(edges[:-1], edges[1:]):
            k = (r[:, col] >= lo) & (r[:, col] < hi)
            if k.any():
                print(f"| {name} | {lo:g}-{hi:g} | {int(k.sum())} | {r[k, 3].mean():.3f} |")


if __name__ == "__main__":
    main()
