"""How fast does the MUE map head learn? The study behind README "What we found", point 3.

Two experiments, both on the committed training mixture (configs/<model>.yaml data section):

``curve``    train a planner for --steps (AdamW, warm-up + cosine as `uncad train`) and print,
             every --eval-every steps, real-val map AP, the share of samples with a boundary
             score >= 0.4, the coverage of b, UCAS's flag shares and the stp3 Avg metrics of the
             selected and the top-scored plan. Variants: --map-only (only the map loss trains),
             --kmeans (map and agent query anchors from K-means of the training GT), --ov '{json}'
             (PlannerConfig overrides, e.g. '{"map_query_init": "dense"}').
``overfit``  fit the map loss alone on the first --samples samples of real-train and print map AP
             on those same samples: can the head learn at all?
``calibrate`` for a checkpoint: Platt-scale its boundary logits on training data (real-train +
             procedural:20:1; a predicted element is a hit when its Chamfer distance to a GT
             boundary is <= 1 m), print the fit and what the raw UCAS threshold maps to, and
             compare UCAS on real-val and procedural-sharp:12:4242 with raw and calibrated scores:
             are the thresholds in the wrong units?

    python scripts/map_head_study.py curve --model vad_uncad --steps 1000
    python scripts/map_head_study.py curve --model vad_uncad --steps 1000 --ov '{"map_query_init": "dense"}'
    python scripts/map_head_study.py overfit --model vad_uncad --samples 16 --steps 100
    python scripts/map_head_study.py calibrate --checkpoint checkpoints/vad_uncad

Prints one JSON line per evaluation. Not part of the test suite (minutes per run on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler

from uncad.batch import collate
from uncad.config import load_config
from uncad.data.sources import build_train_set, collate_fn_of, load_data
from uncad.scoring import evaluate_planner, map_quality, predict
from uncad.model.anchors import kmeans
from uncad.model.layers import inverse_sigmoid
from uncad.model.registry import create_model, image_size_of
from uncad.train import TrainConfig, _init_anchors, lr_factor


def kmeans_query_anchors(model, samples) -> None:
    """Map anchors = K-means of GT polylines (direction made canonical, mirrored copies added, as
    the mirror augmentation), agent references = K-means of GT agent centres (SparseDrive style)."""
    els, ctr = [], []
    for s in samples:
        for mir in (1.0, -1.0):
            els.append(s.targets.map_points * np.array([1.0, mir]))
            ctr.append(s.targets.agent_boxes[:, :2] * np.array([1.0, mir]))
    els, ctr = np.concatenate(els), np.concatenate(ctr)
    d = els[:, -1] - els[:, 0]
    flip = (d[:, 0] < 0) | ((np.abs(d[:, 0]) < 1e-6) & (d[:, 1] < 0))
    els = np.where(flip[:, None, None], els[:, ::-1], els)
    (x0, x1), (y0, y1) = model.config.roi
    norm = lambda p: np.stack([(p[..., 0] - x0) / (x1 - x0), (p[..., 1] - y0) / (y1 - y0)], -1)  # noqa: E731
    rng = np.random.default_rng(0)
    e = norm(els).reshape(len(els), -1)
    # subsampled: uncad.model.anchors.kmeans holds an [N, k, F] distance tensor per iteration
    e = e[rng.choice(len(e), min(len(e), 8000), replace=False)]
    m, p = model.map_head.anchors.shape[:2]
    model.map_head.anchors.data = inverse_sigmoid(
        torch.tensor(kmeans(e, m, iters=50)[0].reshape(m, p, 2).clip(0.02, 0.98), dtype=torch.float32)
    )
    c = norm(ctr)
    c = c[(c > 0).all(1) & (c < 1).all(1)]
    c = c[rng.choice(len(c), min(len(c), 8000), replace=False)]
    model.agent_head.ref.data = inverse_sigmoid(
        torch.tensor(kmeans(c, model.agent_head.ref.shape[0], iters=50)[0].clip(0.02, 0.98), dtype=torch.float32)
    )


def _report(model, val, step: int, t0: float) -> dict:
    model.eval()
    rep = evaluate_planner(model, val)
    out = {
        "step": step,
        "minutes": round((time.time() - t0) / 60, 2),
        "map_ap": rep["map_ap"]["mean_ap"],
        "ap_class": rep["map_ap"]["ap_class"],
    }
    if rep.get("calibration"):
        out["coverage_1b"] = rep["calibration"]["coverage"]["all"]["1.0"]["empirical"]
    out["flagged_share"] = rep["selection"]["flagged_share"]
    out["changed"] = rep["selection"]["changed_fraction"]
    with torch.no_grad():
        inputs, _ = collate(val)
        p_bd = model(inputs).map.logits[..., 2].sigmoid()
    out["share_boundary_p_ge_0.4"] = float((p_bd >= 0.4).any(-1).float().mean())
    pl = rep["planning"]["stp3"]["all"]
    out["selected"] = {m: pl[m]["columns"]["avg"] for m in ("l2", "collision_grid", "dacr")}
    out["top"] = {m: rep["selection"]["top_plan_stp3"][m]["columns"]["avg"] for m in ("l2", "collision_grid", "dacr")}
    model.train()
    return out


def curve(a: argparse.Namespace) -> None:
    cfg = load_config(f"configs/{a.model}.yaml", TrainConfig)
    torch.manual_seed(a.seed)
    np.random.seed(a.seed)
    train_set = build_train_set(cfg.data.train, cfg.data, a.seed, image_size_of(cfg.model.name, cfg.model.overrides))
    model = create_model(a.model, **json.loads(a.ov))
    _init_anchors(model, "fit", train_set)
    if a.kmeans:
        kmeans_query_anchors(model, train_set.samples)
    val = load_data("real-val", perception=cfg.data.perception)
    decay = [p for n, p in model.named_parameters() if p.ndim > 1 and not n.endswith(".bias")]
    rest = [p for n, p in model.named_parameters() if not (p.ndim > 1 and not n.endswith(".bias"))]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.optim.weight_decay}, {"params": rest, "weight_decay": 0.0}], lr=cfg.optim.lr
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg.optim.warmup_steps, a.steps, cfg.optim.min_lr_ratio))
    gen = torch.Generator().manual_seed(a.seed)
    step, t0 = 0, time.time()
    model.train()
    while step < a.steps:
        loader = DataLoader(
            train_set,
            batch_size=cfg.data.batch_size,
            sampler=RandomSampler(train_set, generator=gen),
            drop_last=True,
            collate_fn=collate_fn_of(train_set),
        )
        for inputs, targets in loader:
            losses = model.loss(model(inputs), targets)
            opt.zero_grad()
            (losses["map_total"] if a.map_only else losses["total"]).backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip)
            opt.step()
            sched.step()
            step += 1
            if step % a.eval_every == 0 or step == a.steps:
                print(json.dumps(_report(model, val, step, t0)), flush=True)
            if step >= a.steps:
                break


def overfit(a: argparse.Namespace) -> None:
    torch.manual_seed(a.seed)
    samples = load_data("real-train")[: a.samples]
    model = create_model(a.model, **json.loads(a.ov))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    inputs, targets = collate(samples)
    t0 = time.time()
    for i in range(a.steps):
        loss = model.loss(model(inputs), targets)["map_total"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        if (i + 1) % a.eval_every == 0 or i + 1 == a.steps:
            model.eval()
            q = map_quality(predict(model, samples), samples)
            model.train()
            print(
                json.dumps(
                    {
                        "step": i + 1,
                        "seconds": round(time.time() - t0),
                        "map_loss": float(loss.detach()),
                        "map_ap": q["map_ap"]["mean_ap"],
                        "ap_class": q["map_ap"]["ap_class"],
                    }
                ),
                flush=True,
            )


def _outputs(model, samples, bs: int = 32):
    for k in range(0, len(samples), bs):
        inputs, _ = collate(samples[k : k + bs])
        with torch.no_grad():
            yield samples[k : k + bs], inputs, model(inputs)


def _platt(model, samples, cls: int = 2, thr: float = 1.0) -> tuple[float, float, float]:
    from uncad.metrics.map import chamfer, densify

    xs, ys = [], []
    for chunk, _, out in _outputs(model, samples):
        pts, lg = out.map.points.numpy(), out.map.logits[..., cls].numpy()
        for b, s in enumerate(chunk):
            g = s.targets.map_points[s.targets.map_cls == cls]
            hit = np.zeros(len(pts[b]))
            if len(g):
                pd, gd = densify(pts[b], 50), densify(g, 50)
                d = chamfer(np.repeat(pd, len(gd), 0), np.tile(gd, (len(pd), 1, 1))).reshape(len(pd), len(gd)).min(1)
                hit = (d <= thr).astype(float)
            xs.append(lg[b])
            ys.append(hit)
    x, y = torch.tensor(np.concatenate(xs)), torch.tensor(np.concatenate(ys))
    ab = torch.tensor([1.0, 0.0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([ab], max_iter=200)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(ab[0] * x + ab[1], y)
        loss.backward()
        return loss

    opt.step(closure)
    ab = ab.detach()
    return float(ab[0]), float(ab[1]), float(y.mean())


def _selection_row(model, samples, ab) -> dict:
    from uncad.metrics.report import planning_results, planning_tables
    from uncad.metrics.planning import PlanningTargets
    from uncad.predictions import MapPrediction
    from uncad.select import select_plan

    trajs, flags = [], []
    for _, inputs, out in _outputs(model, samples):
        lg = out.map.logits.clone()
        if ab is not None:
            lg[..., 2] = ab[0] * lg[..., 2] + ab[1]
        sel = select_plan(out.plan, inputs.command, MapPrediction(out.map.points, lg, out.map.scale), out.agents, model.selection_config())
        trajs.append(sel.traj.numpy())
        flags.append(sel.bd_steps.any(-1).float().mean(-1).numpy())
    targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    cmd = np.array([int(s.inputs.command) for s in samples])
    r = planning_tables(planning_results(np.concatenate(trajs), targets), cmd, ["stp3"])["stp3"]["all"]
    return {
        **{m: r[m]["columns"]["avg"] for m in ("l2", "collision_grid", "dacr")},
        "boundary_flagged": float(np.concatenate(flags).mean()),
    }


def calibrate(a: argparse.Namespace) -> None:
    from uncad.scoring import load_data_for, load_planner

    model, _ = load_planner(a.checkpoint)
    model.eval()
    slope, bias, hit_rate = _platt(model, load_data_for([a.checkpoint], "real-train") + load_data_for([a.checkpoint], "procedural:20:1"))
    cfg = model.selection_config()
    raw = cfg.boundary_score_min if cfg.boundary_score_is_logit else float(np.log(cfg.boundary_score_min / (1 - cfg.boundary_score_min)))
    cal = 1 / (1 + np.exp(-(slope * raw + bias)))
    print(
        json.dumps(
            {
                "checkpoint": a.checkpoint,
                "platt_slope": slope,
                "platt_bias": bias,
                "hit_rate": hit_rate,
                "threshold_raw_logit": raw,
                "threshold_calibrated_p": float(cal),
            }
        ),
        flush=True,
    )
    for spec in ("real-val", "procedural-sharp:12:4242"):
        samples = load_data_for([a.checkpoint], spec)
        print(
            json.dumps(
                {"data": spec, "raw": _selection_row(model, samples, None), "calibrated": _selection_row(model, samples, (slope, bias))}
            ),
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", choices=["curve", "overfit", "calibrate"])
    ap.add_argument("--checkpoint", default="checkpoints/vad_uncad", help="calibrate: the checkpoint to study")
    ap.add_argument("--model", default="vad_uncad")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--samples", type=int, default=16, help="overfit: real-train samples to fit")
    ap.add_argument("--ov", default="{}", help="PlannerConfig overrides as JSON")
    ap.add_argument("--map-only", action="store_true", help="curve: train the map loss only")
    ap.add_argument("--kmeans", action="store_true", help="curve: K-means map/agent query anchors")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    {"curve": curve, "overfit": overfit, "calibrate": calibrate}[a.study](a)


if __name__ == "__main__":
    main()
