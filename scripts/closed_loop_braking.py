"""Experiment (docs/findings.md, point 14): can the selection brake? Every plan candidate is also
offered in copies that follow its own path at a constant deceleration, ranked below every
original, so the agent check picks one only when every original is vetoed. Runs any ``uncad``
command with the copies in place (not a shipped option):

    DECELS=2,4,100 python scripts/closed_loop_braking.py closed-loop checkpoints/vad_uncad \\
        --data real-val --perturb standard --out runs/cl_brake --no-figures

``DECELS``: decelerations in m/s² (a large value is a stop within the first step). The copy's
initial speed is its candidate's first step (distance of the 0.5 s waypoint / 0.5 s); it never
runs further along the path than the candidate itself at any step.
"""

from __future__ import annotations

import os
import sys

import torch

import uncad.select as select
from uncad.predictions import PlanCandidates

DT = 0.5  # seconds between waypoints
MARGIN = 100.0  # logit gap below the originals, per deceleration


def braking_copy(traj: torch.Tensor, decel: float) -> torch.Tensor:
    """``traj [..., T, 2]`` (waypoints at 0.5 ... 3 s, from the origin) followed at ``decel``."""
    t_steps = traj.shape[-2]
    full = torch.cat([torch.zeros_like(traj[..., :1, :]), traj], -2)
    cum = torch.cat([torch.zeros_like(traj[..., :1, 0]), (full[..., 1:, :] - full[..., :-1, :]).norm(dim=-1).cumsum(-1)], -1)
    v1 = cum[..., 1] / DT
    t = torch.arange(1, t_steps + 1, dtype=traj.dtype) * DT
    tc = torch.minimum(t, (v1 / decel)[..., None])
    dist = torch.minimum(v1[..., None] * tc - 0.5 * decel * tc**2, cum[..., 1:])
    j = (torch.searchsorted(cum.contiguous(), dist.contiguous(), right=True) - 1).clamp(0, t_steps - 1)
    c0, c1 = cum.gather(-1, j), cum.gather(-1, j + 1)
    w = ((dist - c0) / (c1 - c0).clamp_min(1e-6)).clamp(0, 1)[..., None]
    idx = j[..., None].expand(*j.shape, 2)
    p0, p1 = full.gather(-2, idx), full.gather(-2, idx + 1)
    return p0 + w * (p1 - p0)


def with_braking_copies(select_plan, decels):
    def patched(plan, command, map_pred, agents, config=select.UCASConfig(), map_mask=None, agent_mask=None):
        trajs = [plan.traj] + [braking_copy(plan.traj, a) for a in decels]
        logits = [plan.logits] + [plan.logits - MARGIN * (k + 1) for k in range(len(decels))]
        aug = PlanCandidates(torch.cat(trajs, 2), torch.cat(logits, 2))
        return select_plan(aug, command, map_pred, agents, config, map_mask, agent_mask)

    return patched


if __name__ == "__main__":
    select.select_plan = with_braking_copies(select.select_plan, [float(x) for x in os.environ.get("DECELS", "2,4,100").split(",")])
    from uncad.cli import main

    sys.exit(main(sys.argv[1:]))
