"""Speed of uncad's planning metrics against a straightforward per-sample implementation.

Builds a nuScenes-val-sized set (6,019 samples by default) of synthetic scenes: a curved planned
and GT trajectory, ~40 obstacles per future frame (vehicles, pedestrians, barriers; some parked,
some moving) and a realistic drivable polygon (a curved road with a side street and a traffic
island hole, ~100 vertices). It times every registered planning metric, vectorised, over the full
set, and the same metrics written the obvious way (one sample at a time: paint a 200 x 200 grid
with cv2.fillPoly per obstacle, shapely polygons per box, shapely points per corner) on a subset,
extrapolated to the full set. Both are checked to agree on the subset.

    python benchmarks/bench_metrics.py [--samples 6019] [--loop-samples 300]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import shapely
import torch

from uncad.geometry import box_corners
from uncad.metrics import planning as P
from uncad.metrics.registry import compute_metrics


def make_scenes(n: int, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = 6
    speed = rng.uniform(0, 14, n)
    curv = rng.normal(0, 0.03, n)
    s = np.arange(1, t + 1) * 0.5 * speed[:, None]
    heading = curv[:, None] * s
    gt = np.stack([np.sin(heading + 1e-9) / (curv[:, None] + 1e-9), (1 - np.cos(heading)) / (curv[:, None] + 1e-9)], -1)
    gt = np.where(np.abs(curv)[:, None, None] < 1e-6, np.stack([s, np.zeros_like(s)], -1), gt)
    plan = gt + rng.normal(0, 0.4, gt.shape).cumsum(1)
    # Obstacles: positions around the ego path, half parked, half moving along x.
    xy = np.stack([rng.uniform(-40, 50, (n, k)), rng.uniform(-12, 12, (n, k))], -1)
    vel = np.where(rng.random((n, k, 1)) < 0.5, 0.0, rng.normal(0, 6, (n, k, 1))) * np.stack([np.ones((n, k)), np.zeros((n, k))], -1)
    steps = np.arange(1, t + 1)[None, :, None, None] * 0.5
    pos = xy[:, None] + vel[:, None] * steps  # [N, T, K, 2]
    cls = rng.choice([0, 0, 0, 1, 1, 3], size=(n, k))
    size = np.where((cls == 0)[..., None], [4.5, 1.9], np.where((cls == 1)[..., None], [0.7, 0.7], [0.5, 2.0]))
    size = size * rng.uniform(0.8, 1.3, (n, k, 1))
    yaw = rng.normal(0, 0.2, (n, k))
    boxes = np.concatenate([pos, np.broadcast_to(yaw[:, None, :, None], (n, t, k, 1)), np.broadcast_to(size[:, None], (n, t, k, 2))], -1)
    obstacle_cls = np.broadcast_to(cls[:, None], (n, t, k)).astype(np.int64)
    obstacle_mask = np.broadcast_to(rng.random((n, 1, k)) < 0.95, (n, t, k)).copy()
    drivable = []
    for i in range(n):
        c = curv[i]
        xs = np.linspace(-51.2, 51.2, 48)
        ys = (1 - np.cos(c * xs)) / (c + 1e-9) if abs(c) > 1e-6 else np.zeros_like(xs)
        road = shapely.LineString(np.stack([xs, ys], -1)).buffer(rng.uniform(4, 8), quad_segs=4)
        side = shapely.box(rng.uniform(-20, 30), -51.2, 0, 51.2)
        side = shapely.box(side.bounds[0], -51.2, side.bounds[0] + rng.uniform(6, 10), 51.2)
        island = shapely.Point(rng.uniform(10, 40), rng.uniform(-2, 2)).buffer(1.5, quad_segs=3)
        drivable.append(road.union(side).difference(island))
    targets = P.PlanningTargets(gt, np.ones((n, t), bool), boxes, obstacle_cls, obstacle_mask, np.ones(n, bool), tuple(drivable))
    return plan, targets


# ---- the straightforward implementation (one sample at a time) ------------------------------


def loop_metrics(plan: np.ndarray, tg: P.PlanningTargets, cfg: P.PlanningMetricConfig) -> dict:
    import cv2

    n, t = plan.shape[:2]
    out = {k: np.zeros((n, t)) for k in ("l2", "collision_grid", "collision_grid_uniad", "collision_box", "dacr", "dacr_heading")}
    res, half = cfg.grid_resolution, cfg.grid_half_extent
    size = cfg.grid_size
    b = -half + res / 2
    pat = P._ego_cell_pattern(cfg)
    for i in range(n):
        out["l2"][i] = np.sqrt(((plan[i] - tg.ego_future[i]) ** 2).sum(-1))
        for variant, classes, backward in (
            ("collision_grid", cfg.grid_classes, True),
            ("collision_grid_uniad", cfg.grid_vehicle_classes, False),
        ):
            grids = np.zeros((t, size, size), np.uint8)
            for s in range(t):
                for j in range(tg.obstacle_boxes.shape[2]):
                    if not tg.obstacle_mask[i, s, j] or tg.obstacle_cls[i, s, j] not in classes:
                        continue
                    corners = box_corners(*tg.obstacle_boxes[i, s, j])
                    x_l, y_l = -corners[:, 1], corners[:, 0]
                    col = np.round((x_l - b + res / 2) / res)
                    row = np.round(((-y_l if backward else y_l) - b + res / 2) / res)
                    cv2.fillPoly(grids[s], [np.stack([col, row], -1).astype(np.int32)], 1)

            def hits(traj):
                h = np.zeros(t, bool)
                for s in range(t):
                    fwd = traj[s, 0] / res + pat[:, 0]
                    r = np.clip(np.trunc(size - fwd if backward else fwd), 0, size - 1).astype(int)
                    c = np.clip(np.trunc(-traj[s, 1] / res + pat[:, 1]), 0, size - 1).astype(int)
                    h[s] = grids[s, r, c].any()
                return h

            out[variant][i] = hits(plan[i]) & ~hits(tg.ego_future[i])

        def box_hits(traj):
            yaw = P.sparsedrive_heading(traj[None], cfg.box_static_distance)[0]
            h = np.zeros(t, bool)
            for s in range(t):
                c = traj[s] + cfg.ego_center_offset * np.array([np.cos(yaw[s]), np.sin(yaw[s])])
                ego = shapely.Polygon(box_corners(c[0], c[1], yaw[s], cfg.ego_length, cfg.ego_width))
                for j in range(tg.obstacle_boxes.shape[2]):
                    if tg.obstacle_mask[i, s, j] and ego.intersects(shapely.Polygon(box_corners(*tg.obstacle_boxes[i, s, j]))):
                        h[s] = True
                        break
            return h

        out["collision_box"][i] = box_hits(plan[i]) & ~box_hits(tg.ego_future[i])

        def dac(traj, aligned):
            yaw = P.sparsedrive_heading(traj[None], cfg.box_static_distance)[0] if aligned else np.zeros(t)
            h = np.zeros(t, bool)
            for s in range(t):
                off = cfg.ego_center_offset * np.array([np.cos(yaw[s]), np.sin(yaw[s])])
                corners = box_corners(traj[s, 0] + off[0], traj[s, 1] + off[1], yaw[s], cfg.ego_length, cfg.ego_width)
                h[s] = not all(tg.drivable[i].contains(shapely.Point(p)) for p in corners)
            return h

        out["dacr"][i] = dac(plan[i], False) & ~dac(tg.ego_future[i], False)
        out["dacr_heading"][i] = dac(plan[i], True) & ~dac(tg.ego_future[i], True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6019)
    ap.add_argument("--obstacles", type=int, default=40)
    ap.add_argument("--loop-samples", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(1)

    t0 = time.perf_counter()
    plan, tg = make_scenes(args.samples, args.obstacles)
    print(f"built {args.samples} scenes x {args.obstacles} obstacles/frame in {time.perf_counter() - t0:.1f} s")
    cfg = P.PlanningMetricConfig()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    compute_metrics(
        plan[:50],
        P.PlanningTargets(
            *(
                getattr(tg, f)[:50]
                for f in ("ego_future", "ego_future_mask", "obstacle_boxes", "obstacle_cls", "obstacle_mask", "complete")
            ),
            tg.drivable[:50],
        ),
    )
    t0, c0 = time.perf_counter(), time.process_time()
    per = {}
    results = {}
    for name in ("l2", "collision_grid", "collision_grid_uniad", "collision_box", "dacr", "dacr_heading"):
        s, c = time.perf_counter(), time.process_time()
        results.update(compute_metrics(plan, tg, [name], cfg))
        per[name] = (time.perf_counter() - s, time.process_time() - c)
    total, total_cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"vectorised, all planning metrics over {args.samples} samples: {total:.2f} s wall, {total_cpu:.2f} s CPU")
    for name, (sec, cpu) in per.items():
        print(f"  {name:22s} {sec:6.3f} s wall {cpu:6.3f} s CPU   mean value {results[name].value.mean():.4f}")
    inputs_mb = sum(getattr(tg, f).nbytes for f in ("ego_future", "obstacle_boxes", "obstacle_cls", "obstacle_mask")) / 2**20
    print(
        f"peak RSS {rss_before:.0f} MiB after building the scenes, "
        f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB after the metrics (numeric inputs {inputs_mb:.0f} MiB; "
        f"obstacles are processed {cfg.chunk_samples} samples at a time)"
    )

    m = args.loop_samples
    sub = P.PlanningTargets(
        *(getattr(tg, f)[:m] for f in ("ego_future", "ego_future_mask", "obstacle_boxes", "obstacle_cls", "obstacle_mask", "complete")),
        tg.drivable[:m],
    )
    s, c = time.perf_counter(), time.process_time()
    loop = loop_metrics(plan[:m], sub, cfg)
    loop_sec, loop_cpu = time.perf_counter() - s, time.process_time() - c
    scale = args.samples / m
    print(
        f"per-sample loop on {m} samples: {loop_sec:.2f} s wall, {loop_cpu:.2f} s CPU -> "
        f"extrapolated to {args.samples}: {loop_sec * scale:.1f} s wall, {loop_cpu * scale:.1f} s CPU"
    )
    print(f"speed-up: {loop_sec * scale / total:.1f}x wall, {loop_cpu * scale / total_cpu:.1f}x CPU")
    for name, v in loop.items():
        agree = np.allclose(v, results[name].value[:m]) if name == "l2" else np.array_equal(v, results[name].value[:m])
        print(f"  agree on subset: {name:22s} {agree}")


if __name__ == "__main__":
    main()
