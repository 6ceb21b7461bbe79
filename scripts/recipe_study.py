"""Which training recipe learns per CPU-minute? The study behind docs/training_recipe.md.

Trains one planner on the committed training mixture of ``configs/<model>.yaml`` (its data,
augmentation and optimiser sections; ``--lr`` and ``--ov`` change them) for ``--minutes`` of
*training* CPU time (process time of this single-threaded process, evaluation excluded), and
every ``--eval-every`` CPU-minutes scores it on ``real-val``: map mAP and boundary AP, detection
recall / precision at 2 m, DE / CR (stp3 Avg) of the selected and the top-scored plan, and the
coverage of b. One JSON line per evaluation goes to stdout and ``--out``.

Equal CPU-minutes, not equal steps, is the budget: a change that makes a step slower must pay
for it. Run two at a time on a 2-core machine (one thread each)::

    python scripts/recipe_study.py --model vad_uncad --minutes 8 --out runs/study/old.jsonl
    python scripts/recipe_study.py --model vad_uncad --minutes 8 --ov '{"encoder_stages": 2}' --out runs/study/stages2.jsonl

Not part of the test suite (minutes per run).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler

from uncad.config import load_config
from uncad.data.sources import build_train_set, collate_fn_of, load_data
from uncad.scoring import evaluate_planner
from uncad.model.registry import create_model, image_size_of
from uncad.train import TrainConfig, _init_anchors, lr_factor


def detection_at_2m(model, samples, score_min: float, bs: int = 32) -> dict:
    """Greedy centre matching at 2 m: recall over GT agents in the ROI, precision of predictions
    scoring >= ``score_min`` (a quick check; ``uncad eval`` reports the full detection section)."""
    from uncad.batch import collate

    tp = n_gt = n_pred = 0
    with torch.no_grad():
        for k in range(0, len(samples), bs):
            chunk = samples[k : k + bs]
            inputs, targets = collate(chunk)
            out = model(inputs)
            score = out.agents.logits.sigmoid().amax(-1).numpy()
            ctr = out.agents.boxes[..., :2].numpy()
            for b in range(len(chunk)):
                g = targets.agent_boxes[b, targets.agent_mask[b], :2].numpy()
                keep = score[b] >= score_min
                p, s = ctr[b][keep], score[b][keep]
                n_gt, n_pred = n_gt + len(g), n_pred + len(p)
                used = np.zeros(len(g), bool)
                for i in np.argsort(-s):
                    if not len(g):
                        break
                    d = np.linalg.norm(g - p[i], axis=1)
                    d[used] = np.inf
                    j = int(d.argmin())
                    if d[j] <= 2.0:
                        used[j], tp = True, tp + 1
    return {"recall_2m": tp / max(n_gt, 1), "precision_2m": tp / max(n_pred, 1)}


def report(model, val, step: int, cpu_min: float) -> dict:
    model.eval()
    rep = evaluate_planner(model, val)
    sel = model.selection_config()
    out = {"step": step, "cpu_minutes": round(cpu_min, 2), "map_ap": rep["map_ap"]["mean_ap"], "ap_class": rep["map_ap"]["ap_class"]}
    if rep.get("calibration"):
        cov = rep["calibration"]["coverage"]["all"]
        out["coverage"] = {k: v["empirical"] for k, v in cov.items()}
    det = rep.get("detection") or {}
    quick = detection_at_2m(model, val, float(sel.agent_score_min))
    # recall_2m / precision_2m: the eval report's (GT visible in the raster; the selection's
    # threshold); recall_roi_2m: the quick greedy check over every GT agent in the ROI.
    out.update(
        recall_2m=det.get("recall_2m", quick["recall_2m"]),
        precision_2m=det.get("precision_2m", quick["precision_2m"]),
        recall_2m_all=det.get("recall_2m_all"),
        det_map=det.get("mean_ap"),
        recall_roi_2m=quick["recall_2m"],
    )
    pl = rep["planning"]["stp3"]["all"]
    out["selected"] = {m: pl[m]["columns"]["avg"] for m in ("l2", "collision_grid", "dacr")}
    out["top"] = {m: rep["selection"]["top_plan_stp3"][m]["columns"]["avg"] for m in ("l2", "collision_grid", "dacr")}
    model.train()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="vad_uncad", help="configs/<model>.yaml gives the data and optimiser")
    ap.add_argument("--ov", default="{}", help="PlannerConfig overrides as JSON, on top of the config's")
    ap.add_argument("--lr", type=float, default=0.0, help="learning rate (0 = the config's)")
    ap.add_argument("--minutes", type=float, default=8.0, help="training CPU-minutes")
    ap.add_argument("--eval-every", type=float, default=2.0, help="CPU-minutes between evaluations")
    ap.add_argument("--steps-hint", type=int, default=1500, help="steps the cosine schedule spans")
    ap.add_argument("--data", default="", help="training specs as JSON list (default: the config's data.train)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="append the JSON lines to this file too")
    a = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(f"configs/{a.model}.yaml", TrainConfig)
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    ov = {**cfg.model.overrides, **json.loads(a.ov)}
    specs = json.loads(a.data) if a.data else list(cfg.data.train)
    train_set = build_train_set(specs, cfg.data, a.seed, image_size_of(cfg.model.name, ov))
    model = create_model(cfg.model.name, **ov)
    t_prior = time.process_time()
    prior_info = _init_anchors(model, cfg.model.anchors, train_set, mirror=float(cfg.data.augment.get("mirror_prob", 0.0)) > 0, seed=a.seed)
    prior_minutes = (time.process_time() - t_prior) / 60  # fitting the priors is training time too
    val = load_data("real-val")
    lr = a.lr or cfg.optim.lr
    decay = [p for n, p in model.named_parameters() if p.ndim > 1 and not n.endswith(".bias")]
    rest = [p for n, p in model.named_parameters() if not (p.ndim > 1 and not n.endswith(".bias"))]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.optim.weight_decay}, {"params": rest, "weight_decay": 0.0}], lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg.optim.warmup_steps, a.steps_hint, cfg.optim.min_lr_ratio))
    gen = torch.Generator().manual_seed(a.seed)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    sink = open(a.out, "a") if a.out else None
    if sink:
        sink.write(
            json.dumps(
                {
                    "model": a.model,
                    "ov": ov,
                    "lr": lr,
                    "minutes": a.minutes,
                    "seed": a.seed,
                    "data": specs,
                    "train_samples": len(train_set),
                    "prior_cpu_minutes": round(prior_minutes, 3),
                    "prior": prior_info,
                }
            )
            + "\n"
        )
    step, cpu, next_eval, t_wall = 0, prior_minutes, a.eval_every, time.time()
    model.train()
    done = False
    while not done:
        loader = DataLoader(
            train_set,
            batch_size=cfg.data.batch_size,
            sampler=RandomSampler(train_set, generator=gen),
            drop_last=True,
            collate_fn=collate_fn_of(train_set),
        )
        it = iter(loader)
        while True:
            t0 = time.process_time()
            try:
                inputs, targets = next(it)
            except StopIteration:
                cpu += (time.process_time() - t0) / 60
                break
            losses = model.loss(model(inputs), targets)
            opt.zero_grad()
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            opt.step()
            sched.step()
            step += 1
            cpu += (time.process_time() - t0) / 60
            if cpu >= next_eval or cpu >= a.minutes:
                row = report(model, val, step, cpu)
                row["wall_minutes"] = round((time.time() - t_wall) / 60, 2)
                line = json.dumps(row)
                print(line, flush=True)
                if sink:
                    sink.write(line + "\n")
                    sink.flush()
                next_eval += a.eval_every
                if cpu >= a.minutes:
                    done = True
                    break


if __name__ == "__main__":
    main()
