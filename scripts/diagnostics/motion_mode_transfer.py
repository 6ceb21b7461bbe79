"""Does the motion head's mode choice transfer to logs it was not fitted on? (round 13)

``uncad refit-motion`` fits the mode-score MLP on every matched agent of the training logs. This
diagnostic refits it leaving one training log out at a time (a log, not a scene: scene-0103 is
cut into three; a fresh, seeded MLP on the other logs, the refit's full-batch recipe) and scores the held-out log's agents by the final
displacement error (3 s) of the top-1 mode, with a bias ``beta`` added to mode 0's logit (mode 0
= the agent's own constant-velocity extrapolation, ``motion_zero_mode``). beta = 0 is the learned
choice; a large beta always takes the extrapolation. Pooled over the held-out logs:

    python scripts/diagnostics/motion_mode_transfer.py checkpoints/sparsedrive_base --data real-train
    python scripts/diagnostics/motion_mode_transfer.py checkpoints/sparsedrive_base --data real-train views:real-train --limit 1500

With views (every tracked vehicle of a log as the ego) the fit also takes the other logs' views,
a log is held out with all its views, and the held-out score is over its ego samples' agents
only, so the rows compare on the same agents.

The features are the score MLP's inputs of the checkpoint (its trajectory offsets unchanged), as
``uncad.motion_refit.mode_features`` computes them, so only the choice among the modes is tested.
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F
from torch import nn

from uncad import checkpoint as ck
from uncad.data.real import load_split, scene_log
from uncad.data.sources import collate_fn_of, evaluation_perception, load_data
from uncad.data.splits import check_training_spec
from uncad.model.losses import _wta
from uncad.motion_refit import RefitConfig

BETAS = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 100.0)


def log_of_scene() -> dict:
    """Scene id -> the log it was cut from, for every real scene (a log may hold several scenes:
    scene-0103 is cut into three windows); a view's scene id is ``<scene id>~<vehicle>``."""
    return {s.metadata.scene_id: scene_log(s) for split in ("real-train", "real-val") for s in load_split(split)}


@torch.no_grad()
def matched_modes(model, samples, batch_size: int = 16) -> dict:
    """Score-MLP inputs [N, K, D], per-mode final errors [N, K], WTA winner [N] and log index [N]
    of every GT agent with a full future and a kept detection within 2 m (the refit's matching),
    and whether its sample is a log's own ego sample (not a vehicle view) [N]."""
    model.eval()
    sel = model.selection_config()
    thr = float(sel.agent_score_min)
    seen: list = []
    hook = model.motion_head.score.register_forward_hook(lambda _m, args, _o: seen.append(args[0]))
    logs: dict = {}
    log_of = log_of_scene()
    out: dict = {"feats": [], "fde": [], "winner": [], "log": [], "ego": []}
    collate = collate_fn_of(samples)
    try:
        for start in range(0, len(samples), batch_size):
            seen.clear()
            chunk = samples[start : start + batch_size]
            inputs, tg = collate(chunk)
            ag = model(inputs).agents
            score = ag.logits.sigmoid().amax(-1)
            kept = score >= thr if sel.agent_score_inclusive else score > thr
            d = torch.cdist(tg.agent_boxes[..., :2].float(), ag.boxes[..., :2].float()).masked_fill(~kept[:, None, :], float("inf"))
            dist, k = d.min(-1)
            ok = tg.agent_mask.bool() & (dist <= 2.0) & tg.agent_future_mask.bool().all(-1)
            b, g = ok.nonzero(as_tuple=True)
            q = k[b, g]
            motion, gt = ag.motion[b, q].float(), tg.agent_future[b, g].float()
            winner, _, _ = _wta(motion, gt, tg.agent_future_mask[b, g].bool())
            out["feats"].append(seen[-1][b, q].float())
            out["fde"].append((motion[:, :, -1] - gt[:, None, -1]).norm(dim=-1))
            out["winner"].append(winner)
            ids = [chunk[i].meta.scene_id for i in b.tolist()]  # a view's scene id is "<log>~<vehicle>"
            names = [log_of.get(x.split("~")[0], x.split("~")[0]) for x in ids]
            out["log"].append(torch.tensor([logs.setdefault(name, len(logs)) for name in names], dtype=torch.long))
            out["ego"].append(torch.tensor(["~" not in x for x in ids], dtype=torch.bool))
    finally:
        hook.remove()
    res = {key: torch.cat(v) for key, v in out.items()}
    res["log_names"] = sorted(logs, key=logs.get)
    return res


def leave_one_log_out(m: dict, cfg: RefitConfig = RefitConfig(), betas=BETAS) -> dict:
    """Pooled held-out top-1 FDE per beta, and the extrapolation's (``cv``), over every log."""
    feats, fde, winner, log, ego = m["feats"], m["fde"], m["winner"], m["log"], m["ego"]
    dim = feats.shape[-1]
    total = {b: 0.0 for b in betas}
    per_log = []
    for hold in log.unique().tolist():
        train, test = log != hold, (log == hold) & ego
        if not test.any():  # a log with no matched agent of an ego sample scores nothing
            continue
        torch.manual_seed(0)
        score = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, 1, bias=False))
        opt = torch.optim.AdamW(score.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        for _ in range(cfg.iterations):
            loss = F.cross_entropy(score(feats[train]).squeeze(-1), winner[train])
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            logits = score(feats[test]).squeeze(-1)
        rows = torch.arange(int(test.sum()))
        row = {"log": m["log_names"][hold], "agents": int(test.sum()), "fitted_on": int(train.sum()), "cv": float(fde[test, 0].mean())}
        for b in betas:
            biased = logits.clone()
            biased[:, 0] += b
            err = fde[test][rows, biased.argmax(-1)]
            total[b] += float(err.sum())
            row[f"beta={b:g}"] = float(err.mean())
        per_log.append(row)
    n = int(ego.sum())
    return {
        "agents": n,
        "matched": len(log),
        "logs": len(per_log),
        "cv": float(fde[ego, 0].mean()),
        "pooled": {f"beta={b:g}": total[b] / n for b in betas},
        "per_log": per_log,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", nargs="+", default=["real-train"], help="training specs (never the evaluation split)")
    p.add_argument("--limit", type=int, default=0, help="evenly spaced samples per spec (0 = all)")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    for spec in args.data:
        check_training_spec(spec)
    model, state = ck.load_registered_model(ck.resolve(args.checkpoint), motion_zero_mode=True)
    samples = [s for spec in args.data for s in load_data(spec, limit=args.limit, perception=evaluation_perception("clear", [state]))]
    res = leave_one_log_out(matched_modes(model, samples))
    print(
        f"{args.checkpoint}: {res['matched']} matched agents of {' + '.join(args.data)}; each log held out in turn (fitted on the "
        f"other logs' agents), scored on the {res['agents']} "
        f"of the ego samples of {res['logs']} held-out logs; top-1 FDE (m)"
    )
    print("| beta on mode 0 | " + " | ".join(res["pooled"]) + " | own-velocity CV |")
    print("|---|" + "---:|" * (len(res["pooled"]) + 1))
    print("| pooled | " + " | ".join(f"{v:.3f}" for v in res["pooled"].values()) + f" | {res['cv']:.3f} |")
    print(json.dumps(res["per_log"]))


if __name__ == "__main__":
    main()
