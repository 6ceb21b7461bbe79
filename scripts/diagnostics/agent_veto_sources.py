"""Where do the agent check's vetoes come from: ghost detections, or wrong predicted motion?

The planner runs once per batch on a split; its candidates are then selected by its own
selection (``planner.selection_config()``) with the agent set swapped for hybrids that fix one
thing at a time:

    top            no selection (the top-scored plan)
    pred           the planner's detections and motion (what it ships with)
    matched        only predictions within 2 m of a GT agent (no ghosts), predicted motion
    matched+gt     those, each moved along its matched GT agent's logged future
    matched+cv     those, each moved at its matched GT agent's current velocity
    pred+cv        every prediction; matched ones at the GT velocity, ghosts as predicted
    pred+own-cv    every prediction moved at its own predicted velocity (no GT; velocity heads only)
    gt             the GT agents and their logged futures (:func:`uncad.oracle.oracle_agents`)

Each row gives the number of samples whose top plan the agent check vetoes and the stp3 Avg DE
and CR of the selected plans. A second table scores the top-1 motion mode of the matched agents
(GT agents with a confident prediction within 2 m and a full future): its final displacement
error against "the agent stands still" and against constant GT velocity, all agents and those
that move more than 3 m in 3 s.

    python scripts/diagnostics/agent_veto_sources.py checkpoints/sparsedrive_base real-train
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from uncad.data.sources import collate_fn_of
from uncad.scoring import load_data_for, load_planner
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.report import per_sample_planning
from uncad.oracle import oracle_agents
from uncad.scene import STEP_SECONDS
from uncad.select import select_plan

MATCH = 2.0


def _with_top1(agents, matched, positions):
    """``agents`` with the top-1 mode of every matched agent replaced by ``positions [B, A, T, 2]``."""
    b, a = agents.boxes.shape[:2]
    motion = agents.motion.clone()
    top1 = agents.motion_logits.argmax(-1)
    bi, ai = torch.arange(b)[:, None].expand(b, a), torch.arange(a)[None].expand(b, a)
    motion[bi, ai, top1] = torch.where(matched[..., None, None], positions, motion[bi, ai, top1])
    return dataclasses.replace(agents, motion=motion)


@torch.no_grad()
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("data", nargs="?", default="real-train")
    p.add_argument("--limit", type=int, default=0)
    a = p.parse_args()
    torch.set_num_threads(1)
    planner, _ = load_planner(a.checkpoint)
    planner.eval()
    cfg = planner.selection_config()
    samples = load_data_for([a.checkpoint], a.data, limit=a.limit)
    collate = collate_fn_of(samples)
    names = ("top", "pred", "matched", "matched+gt", "matched+cv", "pred+cv", "pred+own-cv", "gt")
    plans = {k: [] for k in names}
    vetoes = dict.fromkeys(names, 0)
    fde = []  # per matched GT agent: gt displacement, top-1 FDE, min FDE, static FDE, CV(GT velocity) FDE
    for start in range(0, len(samples), 16):
        inputs, tg = collate(samples[start : start + 16])
        pred = planner(inputs)
        ag = pred.agents
        traj, logits = pred.plan.for_command(inputs.command)
        top = logits.argmax(-1)
        rows = torch.arange(len(top))
        T = ag.motion.shape[3]
        gt_xy, gt_mask = tg.agent_boxes[..., :2].float(), tg.agent_mask.bool()
        d = torch.cdist(ag.boxes[..., :2], gt_xy).masked_fill(~gt_mask[:, None, :], float("inf"))
        dmin, j = d.min(-1)  # nearest GT of each prediction
        matched = dmin <= MATCH
        gather = lambda x: torch.gather(x, 1, j.view(*j.shape, *([1] * (x.ndim - 2))).expand(*j.shape, *x.shape[2:]))  # noqa: E731
        g_future, g_fmask, g_vel = gather(tg.agent_future.float()), gather(tg.agent_future_mask.bool()), gather(tg.agent_vel.float())
        g_disp = torch.where(g_fmask[..., None], g_future - gather(gt_xy)[:, :, None], torch.zeros_like(g_future))
        t = STEP_SECONDS * torch.arange(1, T + 1, dtype=torch.float32)
        centre = ag.boxes[:, :, None, :2]
        gt_agents, gt_agent_mask = oracle_agents(tg)
        hybrids = {
            "pred": (ag, None),
            "matched": (ag, matched),
            "matched+gt": (_with_top1(ag, matched, centre + g_disp[:, :, :T]), matched),
            "matched+cv": (_with_top1(ag, matched, centre + g_vel[:, :, None] * t[:, None]), matched),
            "pred+cv": (_with_top1(ag, matched, centre + g_vel[:, :, None] * t[:, None]), None),
            "gt": (gt_agents, gt_agent_mask),
        }
        if ag.velocity is not None:
            everyone = torch.ones_like(matched)
            hybrids["pred+own-cv"] = (_with_top1(ag, everyone, centre + ag.velocity[:, :, None] * t[:, None]), None)
        else:
            hybrids["pred+own-cv"] = (ag, None)
        for name, (agents, mask) in hybrids.items():
            sel = select_plan(pred.plan, inputs.command, pred.map, agents, cfg, agent_mask=mask)
            plans[name].append(sel.traj.numpy())
            if name == "pred":  # the top candidate as the selection scored it (moved into its lane by lane keeping)
                plans["top"].append(sel.candidates[rows, top].numpy())
            vetoes[name] += int((sel.agent_hits[rows, top] > 0).sum())
        # Motion of matched GT agents (nearest confident prediction within 2 m, full future).
        score = ag.logits.sigmoid().amax(-1)
        keep = score >= cfg.agent_score_min
        dg = torch.cdist(gt_xy, ag.boxes[..., :2]).masked_fill(~keep[:, None, :], float("inf"))
        dgm, k = dg.min(-1)
        ok = gt_mask & (dgm <= MATCH) & tg.agent_future_mask.bool().all(-1)
        for b, g in ok.nonzero().tolist():
            q = int(k[b, g])
            disp = ag.motion[b, q] - ag.boxes[b, q, :2]  # [K, T, 2]
            gd = tg.agent_future[b, g].float() - gt_xy[b, g]
            err = (disp[:, -1] - gd[-1]).norm(dim=-1)
            cv = tg.agent_vel[b, g].float() * t[-1]
            fde.append([gd[-1].norm(), err[ag.motion_logits[b, q].argmax()], err.min(), gd[-1].norm(), (cv - gd[-1]).norm()])
    targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    print(f"{a.checkpoint} on {a.data}: {len(samples)} samples\n")
    print("| agents | top plans vetoed | DE (m) | CR (%) |\n|---|---:|---:|---:|")
    for name in names:
        res = per_sample_planning(np.concatenate(plans[name]), targets, ("l2", "collision_grid"))
        de, cr = res["l2"][0], res["collision_grid"][0]
        print(f"| {name} | {vetoes[name]} | {np.nanmean(de):.3f} | {100 * np.nanmean(cr):.3f} |")
    f = np.array(fde, float).reshape(-1, 5)
    print("\n| matched GT agents | n | top-1 FDE | min FDE | stands still | constant GT velocity |\n|---|---:|---:|---:|---:|---:|")
    for label, m in (("all", np.ones(len(f), bool)), ("moving > 3 m", f[:, 0] > 3.0)):
        r = f[m]
        print(f"| {label} | {len(r)} | {r[:, 1].mean():.2f} | {r[:, 2].mean():.2f} | {r[:, 3].mean():.2f} | {r[:, 4].mean():.2f} |")


if __name__ == "__main__":
    main()
