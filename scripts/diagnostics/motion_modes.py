"""Do a planner's motion modes keep the agents' own velocity? Mode by mode, on matched agents.

For every GT agent with a full future and a kept detection within 2 m (the planner's agent
score threshold), its K motion modes against the GT displacement at 3 s: the top-1 mode's final
displacement error (FDE), the constant-velocity extrapolation of the model's own velocity
estimate, the best mode, how often the score picks the best mode, and per mode its mean FDE,
its mean distance from the extrapolation at 3 s and how often it is top-1 / best
(docs/findings.md, point 20). Velocity heads only.

    python scripts/diagnostics/motion_modes.py checkpoints/sparsedrive_base real-train
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from uncad.data.sources import collate_fn_of
from uncad.scene import STEP_SECONDS
from uncad.scoring import load_data_for, load_planner


def main() -> None:
    torch.set_num_threads(1)
    ck, data = sys.argv[1], sys.argv[2]
    planner, _ = load_planner(ck)
    planner.eval()
    s = load_data_for([ck], data)
    col = collate_fn_of(s)
    thr = planner.selection_config().agent_score_min
    rows = []
    with torch.no_grad():
        for i in range(0, len(s), 16):
            inp, tg = col(s[i : i + 16])
            ag = planner(inp).agents
            score = ag.logits.sigmoid().amax(-1)
            gt = tg.agent_boxes[..., :2].float()
            gm = tg.agent_mask.bool()
            d = torch.cdist(gt, ag.boxes[..., :2]).masked_fill(~(score > thr)[:, None, :], float("inf"))
            dm, k = d.min(-1)
            ok = gm & (dm <= 2.0) & tg.agent_future_mask.bool().all(-1)
            t = STEP_SECONDS * torch.arange(1, ag.motion.shape[3] + 1)
            for b, g in ok.nonzero().tolist():
                q = int(k[b, g])
                disp = ag.motion[b, q] - ag.boxes[b, q, :2]
                gd = tg.agent_future[b, g].float() - gt[b, g]
                err = (disp[:, -1] - gd[-1]).norm(dim=-1).numpy()
                cv = (ag.velocity[b, q] * t[-1] - gd[-1]).norm().item()
                off = (disp[:, -1] - ag.velocity[b, q] * t[-1]).norm(dim=-1).numpy()  # each mode's offset from own CV at 3 s
                rows.append(np.concatenate([[gd[-1].norm().item(), cv, int(ag.motion_logits[b, q].argmax())], err, off]))
    r = np.array(rows)
    K = (r.shape[1] - 3) // 2
    err, off = r[:, 3 : 3 + K], r[:, 3 + K :]
    top = r[:, 2].astype(int)
    print(ck, data, "n", len(r), "K", K)
    print(" top1 FDE", err[np.arange(len(r)), top].mean().round(2), "CV", r[:, 1].mean().round(2), "minFDE", err.min(1).mean().round(2))
    print(" top1 == argmin:", (top == err.argmin(1)).mean().round(3), " chance", 1 / K)
    print(
        " per mode: FDE",
        err.mean(0).round(2),
        " offset from CV at 3s",
        off.mean(0).round(2),
        " top-1 share",
        np.bincount(top, minlength=K) / len(r),
    )
    print(" best-mode share", np.bincount(err.argmin(1), minlength=K) / len(r))
    mv = r[:, 0] > 3
    print(
        " static agents (<=3m): top1",
        err[~mv][np.arange((~mv).sum()), top[~mv]].mean().round(2),
        "CV",
        r[~mv, 1].mean().round(2),
        " moving: top1",
        err[mv][np.arange(mv.sum()), top[mv]].mean().round(2),
        "CV",
        r[mv, 1].mean().round(2),
    )


if __name__ == "__main__":
    main()
