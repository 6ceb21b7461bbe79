"""MUE speed: map decoder, uncertainty encoder, matcher and map loss, with same-run baselines.

Figures (demo size unless stated: D = 64, 2 layers, 2 heads, FFN 128, 50 map queries x 20
points, BEV 15 x 8 tokens, 1 thread):

1. Map decoder forward (batch 1 and 32) and forward + backward with ``map_loss`` (batch 32),
   for ``mode="global"`` and ``"sampling"``, Laplace head + uncertainty encoder vs the
   deterministic baseline head (the cost of MUE).
2. The factorised point head (``ReLU(W_q q + W_p e)``) vs the same layer computed per point on
   concatenated ``[q, e]`` features (identical output, checked).
3. ``match_map`` (whole batch, 40 GT elements per sample, a third of them crossings) vs a
   straightforward per-sample, per-element loop building each element's orders.

Run: ``python benchmarks/bench_mue.py`` (under a minute on a 2-core machine). Times are the
median CPU time of several repeats (one thread).
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from uncad.batch import TargetBatch
from uncad.model.encoders import SceneFeatures
from uncad.model.layers import normalise_xy
from uncad.model.map_head import MapDecoder, MapHeadConfig
from uncad.model.map_loss import map_loss
from uncad.model.matching import MatchConfig, focal_cost, match_map
from uncad.model.uncertainty import UncertaintyConfig, UncertaintyEncoder
from uncad.scene import MapClass

ROI = ((-30.0, 30.0), (-15.0, 15.0))
P = 20


def timed(fn, repeats: int = 7, warmup: int = 2) -> float:
    """Median CPU time of ``fn()`` in milliseconds (one thread, so CPU time is compute time;
    on a shared machine it is far steadier than wall time, which waits for other jobs)."""
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeats):
        t = time.process_time()
        fn()
        runs.append((time.process_time() - t) * 1e3)
    return statistics.median(runs)


def features(b: int, d: int) -> SceneFeatures:
    g = torch.Generator().manual_seed(0)
    return SceneFeatures(
        torch.randn(b, 120, d, generator=g), torch.randn(b, 120, d, generator=g), torch.randn(b, d, 15, 8, generator=g), ROI
    )


def map_targets(b: int, g: int, seed: int = 0) -> TargetBatch:
    """A TargetBatch with only the map fields meaningful (the map loss reads nothing else)."""
    gen = torch.Generator().manual_seed(seed)
    start = torch.rand(b, g, 1, 2, generator=gen) * torch.tensor([50.0, 24.0]) - torch.tensor([25.0, 12.0])
    step = torch.randn(b, g, 1, 2, generator=gen) * 0.5
    pts = start + step * torch.arange(P).view(1, 1, P, 1)
    cls = torch.randint(0, 3, (b, g), generator=gen)
    ring = cls == int(MapClass.PED_CROSSING)
    pts[..., -1, :] = torch.where(ring[..., None], pts[..., 0, :], pts[..., -1, :])  # closed rings repeat their start
    z = torch.zeros
    return TargetBatch(
        ego_future=z(b, 6, 2),
        ego_future_yaw=z(b, 6),
        ego_future_mask=z(b, 6, dtype=torch.bool),
        command=z(b, dtype=torch.long),
        agent_boxes=z(b, 0, 5),
        agent_cls=z(b, 0, dtype=torch.long),
        agent_vel=z(b, 0, 2),
        agent_future=z(b, 0, 6, 2),
        agent_future_mask=z(b, 0, 6, dtype=torch.bool),
        agent_mask=z(b, 0, dtype=torch.bool),
        map_points=pts.clamp(-29.9, 29.9),
        map_cls=cls,
        map_mask=torch.ones(b, g, dtype=torch.bool),
        gt_conflict=z(b, 6, dtype=torch.bool),
        obstacle_boxes=z(b, 6, 0, 5),
        obstacle_cls=z(b, 6, 0, dtype=torch.long),
        obstacle_mask=z(b, 6, 0, dtype=torch.bool),
        complete=torch.ones(b, dtype=torch.bool),
        drivable=[None] * b,
        meta=[None] * b,
    )


def naive_match(points, logits, gt_points, gt_cls, cfg: MatchConfig = MatchConfig()):
    """Per-sample, per-element loop (how matchers are often written): the same cost and result."""
    out = []
    for s in range(points.shape[0]):
        pred = normalise_xy(points[s], ROI).flatten(1)
        cols = []
        for g in range(gt_points.shape[1]):
            el = gt_points[s, g]
            if int(gt_cls[s, g]) == int(MapClass.PED_CROSSING):
                body = el[:-1]
                orders = []
                for k in range(len(body)):
                    fwd = body.roll(-k, 0)
                    for o in (fwd, torch.cat([fwd[:1], fwd[1:].flip(0)])):
                        orders.append(torch.cat([o, o[:1]]))
            else:
                orders = [el, el.flip(0)]
            gt_n = normalise_xy(torch.stack(orders), ROI).flatten(1)
            cols.append(torch.cdist(pred, gt_n, p=1).min(dim=1).values)
        l1 = torch.stack(cols, dim=1)
        cls_cost = focal_cost(logits[s], cfg.focal_alpha, cfg.focal_gamma)[:, gt_cls[s]]
        r, c = linear_sum_assignment((cfg.cost_cls * cls_cost + cfg.cost_pts * l1).numpy())
        out.append((r, c))
    return out


def bench_decoder() -> None:
    d = 64
    print("\n1. Map decoder (D=64, 2 layers, 50 queries x 20 points), ms")
    print(f"{'mode':9s} {'head':9s} {'fwd B=1':>9s} {'fwd B=32':>9s} {'fwd+bwd+loss B=32':>18s}")
    tg = map_targets(32, 40)
    f1, f32 = features(1, d), features(32, d)
    results = {}
    for mode in ("global", "sampling"):
        for laplace in (False, True):
            torch.manual_seed(0)
            dec = MapDecoder(MapHeadConfig(num_queries=50, dim=d, layers=2, heads=2, ffn=128, mode=mode, laplace=laplace))
            unc = UncertaintyEncoder(UncertaintyConfig(dim=d, hidden=16)) if laplace else None

            def fwd(f):
                out = dec(f)
                q = unc(out.point_queries, out.final) if unc is not None else out.queries
                return out, q

            def train_step():
                out, q = fwd(f32)
                (map_loss(out.layers, tg)["map_total"] + q.mean()).backward()

            with torch.no_grad():
                t1, t32 = timed(lambda: fwd(f1)), timed(lambda: fwd(f32), repeats=5)
            tt = timed(train_step, repeats=5, warmup=1)
            results[(mode, laplace)] = (t1, t32, tt)
            print(f"{mode:9s} {'MUE' if laplace else 'baseline':9s} {t1:9.2f} {t32:9.1f} {tt:18.1f}")
    for mode in ("global", "sampling"):
        base, mue = results[(mode, False)], results[(mode, True)]
        print(f"MUE / baseline ({mode}): fwd B=32 x{mue[1] / base[1]:.2f}, train step x{mue[2] / base[2]:.2f}")
    print(f"sampling / global (MUE): fwd B=32 x{results[('sampling', True)][1] / results[('global', True)][1]:.2f}")
    dec = MapDecoder(MapHeadConfig())
    unc = UncertaintyEncoder(UncertaintyConfig(dim=256))
    n_mue = sum(p.numel() for p in unc.parameters()) + sum(p.numel() for h in dec.heads for p in h.scale.parameters())
    n_dec = sum(p.numel() for p in dec.parameters())
    print(
        f"paper size: map decoder {n_dec / 1e6:.2f} M params, "
        f"MUE parts (b-head + encoder) {n_mue / 1e3:.1f} k = {100 * n_mue / n_dec:.2f}% of the decoder alone"
    )


def bench_point_head() -> None:
    print("\n2. Point head hidden layer, B=32, M=50, P=20, D=64, ms")
    torch.manual_seed(0)
    b, m, d = 32, 50, 64
    q, e = torch.randn(b, m, d), torch.randn(P, d)
    w_q, w_p, bias = torch.randn(d, d) / 8, torch.randn(d, d) / 8, torch.randn(d) / 8

    def factorised():
        return torch.relu((q @ w_q.T + bias).unsqueeze(2) + e @ w_p.T)

    def per_point():
        x = torch.cat([q.unsqueeze(2).expand(-1, -1, P, -1), e.expand(b, m, -1, -1)], dim=-1)
        return torch.relu(x @ torch.cat([w_q, w_p], dim=1).T + bias)

    assert torch.allclose(factorised(), per_point(), atol=1e-4)
    tf, tp = timed(factorised), timed(per_point)
    print(f"per-point Linear(2D->D) {tp:.2f}   factorised {tf:.2f}   speed-up x{tp / tf:.1f}")


def bench_matching() -> None:
    print("\n3. Hungarian matching, 50 queries vs 40 GT elements (1/3 crossings, 38 orders each), ms per sample")
    b = 16
    tg = map_targets(b, 40, seed=1)
    g = torch.Generator().manual_seed(2)
    pts = tg.map_points[:, torch.randint(0, 40, (50,), generator=g)] + torch.randn(b, 50, P, 2, generator=g)
    logits = torch.randn(b, 50, 3, generator=g)
    fast = match_map(pts, logits, tg.map_points, tg.map_cls, tg.map_mask, ROI)
    slow = naive_match(pts, logits, tg.map_points, tg.map_cls)
    same = all(
        sorted(zip(fast.pred[fast.batch == s].tolist(), fast.gt[fast.batch == s].tolist())) == sorted(zip(r.tolist(), c.tolist()))
        for s, (r, c) in enumerate(slow)
    )
    tf = timed(lambda: match_map(pts, logits, tg.map_points, tg.map_cls, tg.map_mask, ROI), repeats=5) / b
    tn = timed(lambda: naive_match(pts, logits, tg.map_points, tg.map_cls), repeats=3, warmup=1) / b
    print(f"per-element loop {tn:.2f}   batched match_map {tf:.2f}   speed-up x{tn / tf:.1f}   same assignment: {same}")


def main() -> None:
    torch.set_num_threads(1)
    np.random.seed(0)
    print(f"torch {torch.__version__}, 1 thread, median CPU ms")
    bench_decoder()
    bench_point_head()
    bench_matching()


if __name__ == "__main__":
    main()
