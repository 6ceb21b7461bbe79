"""UCAS speed: batched ``select_trajectory`` vs per-frame evaluation, measured in the same run.

Scene per frame: N candidates (6 = one command, as UCAS runs; 18 = all three commands), T = 6
steps, 50 map elements x 20 points, 50 agents with 6 motion modes. Two maps: "typical" (each
element has one dominant class, about a third are boundaries and most of those are confident)
and "worst" (all 50 elements are confident boundaries).
Baselines: the same function called one frame at a time (B = 1, as the authors' code runs) and
the plain-Python per-frame oracle of ``tests/test_select.py`` (on a few frames: it is slow).
Beside them, the batched call with lane keeping on (``lane_keep=1.0``: every candidate moved
into its predicted lane first), as a ratio to the batched call without it.

Run: ``python benchmarks/bench_select.py`` (prints ms per frame and the speed-up ratios).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_select import oracle  # noqa: E402  (the readable loop version is the baseline)

from uncad.predictions import AgentPrediction, MapPrediction  # noqa: E402
from uncad.select import UCASConfig, select_trajectory  # noqa: E402


def scene(B: int, N: int, T: int = 6, M: int = 50, P: int = 20, A: int = 50, K: int = 6, seed: int = 0, worst: bool = False):
    g = torch.Generator().manual_seed(seed)
    traj = torch.cumsum(torch.rand(B, N, T, 2, generator=g) * torch.tensor([3.0, 1.0]) - torch.tensor([0.0, 0.5]), 2)
    logits = torch.randn(B, N, generator=g)
    start = torch.rand(B, M, 1, 2, generator=g) * torch.tensor([60.0, 30.0]) - torch.tensor([30.0, 15.0])
    pts = start + torch.randn(B, M, 1, 2, generator=g) * torch.arange(P).view(1, 1, P, 1)
    scale = torch.rand(B, M, P, 2, generator=g) * 1.5 + 0.05
    cls = torch.full((B, M), 2) if worst else torch.randint(0, 3, (B, M), generator=g)
    map_logits = torch.full((B, M, 3), -3.0)
    conf = torch.randn(B, M, 1, generator=g) * 1.5 + 1.0
    map_logits.scatter_(2, cls.unsqueeze(-1), conf.abs() if worst else conf)  # worst: p >= 0.5
    boxes = torch.cat(
        [torch.rand(B, A, 2, generator=g) * 60 - 30, torch.rand(B, A, 1, generator=g) * 6 - 3, torch.rand(B, A, 2, generator=g) * 3 + 1], -1
    )
    motion = boxes[:, :, None, None, :2] + torch.cumsum(torch.randn(B, A, K, T, 2, generator=g), 3)
    agents = AgentPrediction(boxes, torch.randn(B, A, 4, generator=g), motion, torch.randn(B, A, K, generator=g))
    return traj, logits, MapPrediction(pts, map_logits, scale), agents


def timed(fn, repeat: int) -> tuple[float, float]:
    """Best wall and best CPU seconds of ``repeat`` calls (after a warm-up). On a shared machine
    the CPU time of this single-threaded process is the steadier figure."""
    fn()
    wall = cpu = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--oracle-frames", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = UCASConfig.vad()
    B = args.batch
    print(f"torch {torch.__version__}, {args.threads} thread(s), batch {B}, T=6, 50 map x 20 pts, 50 agents x 6 modes")
    for N, worst in ((6, False), (18, False), (6, True), (18, True)):
        traj, logits, mp, ag = scene(B, N, worst=worst)
        batched, batched_cpu = (x / B for x in timed(lambda: select_trajectory(traj, logits, mp, ag, cfg), args.repeat))

        def per_frame():
            for i in range(B):
                select_trajectory(
                    traj[i : i + 1],
                    logits[i : i + 1],
                    MapPrediction(mp.points[i : i + 1], mp.logits[i : i + 1], mp.scale[i : i + 1]),
                    AgentPrediction(ag.boxes[i : i + 1], ag.logits[i : i + 1], ag.motion[i : i + 1], ag.motion_logits[i : i + 1]),
                    cfg,
                )

        single, single_cpu = (x / B for x in timed(per_frame, max(1, args.repeat // 4)))
        keep_cfg = replace(cfg, lane_keep=1.0)
        _, keep_cpu = (x / B for x in timed(lambda: select_trajectory(traj, logits, mp, ag, keep_cfg), args.repeat))
        F = args.oracle_frames
        d = lambda x: x.double().numpy()  # noqa: E731
        ones = torch.ones(mp.points.shape[1], dtype=torch.bool).numpy()
        aones = torch.ones(ag.boxes.shape[1], dtype=torch.bool).numpy()

        def run_oracle():
            for i in range(F):
                oracle(
                    d(traj[i]),
                    d(logits[i]),
                    d(mp.points[i]),
                    d(mp.scale[i]),
                    d(mp.logits[i]),
                    ones,
                    d(ag.boxes[i]),
                    d(ag.logits[i]),
                    d(ag.motion[i]),
                    d(ag.motion_logits[i]),
                    aones,
                    cfg,
                )

        loop, loop_cpu = (x / F for x in timed(run_oracle, 1))
        print(
            f"{'worst' if worst else 'typical'} map, N={N:2d}: batched {batched * 1e3:6.3f} ms/frame wall, {batched_cpu * 1e3:6.3f} CPU | "
            f"per-frame calls (B=1) {single * 1e3:6.3f} wall ({single / batched:4.1f}x), "
            f"{single_cpu * 1e3:6.3f} CPU ({single_cpu / batched_cpu:4.1f}x) | "
            f"Python loop oracle {loop_cpu * 1e3:7.1f} CPU ({loop_cpu / batched_cpu:5.0f}x) | "
            f"with lane_keep {keep_cpu * 1e3:6.3f} CPU ({keep_cpu / batched_cpu:4.2f}x) | "
            f"target <= 1 ms/frame (CPU): {'met' if batched_cpu <= 1e-3 else 'NOT met'}"
        )


if __name__ == "__main__":
    main()
