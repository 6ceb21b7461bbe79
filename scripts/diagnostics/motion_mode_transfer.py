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
``uncad.motion_refit.matched_agents`` collects them for the refit, so only the choice among the
modes is tested.
"""

from __future__ import annotations

import argparse
import copy
import json

import torch

from uncad import checkpoint as ck
from uncad.data.real import load_split, scene_log
from uncad.data.sources import evaluation_perception, load_data
from uncad.data.splits import check_training_spec
from uncad.motion_refit import RefitConfig, matched_agents, refit_scores

BETAS = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 100.0)


def log_of_scene() -> dict:
    """Scene id -> the log it was cut from, for every real scene (a log may hold several scenes:
    scene-0103 is cut into three windows); a view's scene id is ``<scene id>~<vehicle>``."""
    return {s.metadata.scene_id: scene_log(s) for split in ("real-train", "real-val") for s in load_split(split)}


def leave_one_log_out(model, samples, cfg: RefitConfig = RefitConfig(), betas=BETAS) -> dict:
    """Pooled held-out top-1 FDE per beta, and the extrapolation's (``cv``), over every log: the
    matched agents of :func:`uncad.motion_refit.matched_agents`, each log's scored on its ego
    samples (not its vehicle views) with the score MLP re-initialised (seeded) and fitted by
    :func:`uncad.motion_refit.refit_scores` on the other logs' agents."""
    m = matched_agents(model, samples)
    feats, fde, winner = m["feats"], m["fde"], m["winner"]
    log_of = log_of_scene()
    ids = [samples[i].meta.scene_id for i in m["sample"].tolist()]  # a view's scene id is "<scene id>~<vehicle>"
    names = sorted({log_of.get(x.split("~")[0], x.split("~")[0]) for x in ids})
    log = torch.tensor([names.index(log_of.get(x.split("~")[0], x.split("~")[0])) for x in ids], dtype=torch.long)
    ego = torch.tensor(["~" not in x for x in ids], dtype=torch.bool)
    total = {b: 0.0 for b in betas}
    per_log = []
    for hold, name in enumerate(names):
        train, test = log != hold, (log == hold) & ego
        if not test.any():  # a log with no matched agent of an ego sample scores nothing
            continue
        score = copy.deepcopy(model.motion_head.score)
        torch.manual_seed(0)
        for layer in score:
            if hasattr(layer, "reset_parameters"):
                layer.reset_parameters()
        refit_scores(score, feats[train], winner[train], cfg)
        with torch.no_grad():
            logits = score(feats[test]).squeeze(-1)
        rows = torch.arange(int(test.sum()))
        row = {"log": name, "agents": int(test.sum()), "fitted_on": int(train.sum()), "cv": float(fde[test, 0].mean())}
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
    res = leave_one_log_out(model, samples)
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
