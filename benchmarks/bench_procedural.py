"""Procedural world speed: milliseconds per generated scene on one core.

Target: < 50 ms per scene (training draws thousands). Baseline measured in the same run: the
same generator with traffic and pedestrians switched off (map + ego expert only), so the ratio
shows what the traffic simulation costs. Wall and process-CPU times are both printed; on a
shared machine the CPU time is the steadier figure.

    python benchmarks/bench_procedural.py [--scenes 200]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from uncad.data.procedural import ProceduralConfig, command_histogram, generate_scene  # noqa: E402

TARGET_MS = 50.0


def measure(seeds, cfg):
    wall, cpu, scenes = [], [], []
    for s in seeds:
        w0, c0 = time.perf_counter(), time.process_time()
        scenes.append(generate_scene(int(s), cfg))
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return np.array(wall) * 1e3, np.array(cpu) * 1e3, scenes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200)
    args = ap.parse_args()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    cfg = ProceduralConfig()
    seeds = np.arange(args.scenes)
    generate_scene(0, cfg)  # warm imports and caches
    wall, cpu, scenes = measure(seeds, cfg)
    base_cfg = replace(cfg, max_vehicles=0, spawn_rate=0.0, ego_lead_prob=0.0, pedestrians=(0, 0), max_parked=0)
    b_wall, b_cpu, _ = measure(seeds, base_cfg)

    print(f"procedural scenes: {args.scenes}, one thread")
    print(
        f"  full world      wall median {np.median(wall):6.1f} ms  p90 {np.quantile(wall, 0.9):6.1f} ms | "
        f"cpu median {np.median(cpu):6.1f} ms  mean {cpu.mean():6.1f} ms"
    )
    print(
        f"  map + ego only  wall median {np.median(b_wall):6.1f} ms  p90 {np.quantile(b_wall, 0.9):6.1f} ms | "
        f"cpu median {np.median(b_cpu):6.1f} ms  mean {b_cpu.mean():6.1f} ms"
    )
    print(f"  traffic cost ratio (full / map+ego, cpu mean): {cpu.mean() / b_cpu.mean():.2f}x")
    print(f"  target {TARGET_MS:.0f} ms: cpu mean is {TARGET_MS / cpu.mean():.2f}x faster than the target; {1e3 / cpu.mean():.0f} scenes/s")
    layouts = np.array([sc.metadata.extra["layout"] for sc in scenes])
    for name in ("straight", "curve", "four_way", "t_junction"):
        m = layouts == name
        if m.any():
            print(
                f"  {name:10s} n={m.sum():4d}  cpu mean {cpu[m].mean():6.1f} ms  "
                f"agents {np.mean([scenes[i].num_agents for i in np.flatnonzero(m)]):5.1f}"
            )
    hist = command_histogram(scenes)
    total = sum(hist.values())
    print("  commands (2 Hz samples, 3 s future): " + ", ".join(f"{c.name} {n} ({100 * n / total:.1f}%)" for c, n in hist.items()))


if __name__ == "__main__":
    main()
