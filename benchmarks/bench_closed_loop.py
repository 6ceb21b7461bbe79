"""Closed-loop speed: simulated seconds per wall-clock second, measured in one run.

Rows (all on the ``real-val`` scenes, or ``--data``):
- ``log replay``: the simulator alone (perception raster, controller, bicycle, agents) with the
  scripted expert policy, no network;
- ``<model>, serial``: the demo planner (``vad_uncad_small`` by default, untrained is fine for
  timing) called once per scene per plan (batch 1, the baseline);
- ``<model>, lockstep``: the same planner with every scene in one batch per plan
  (:func:`uncad.sim.rollout.simulate_many`), the way ``uncad closed-loop`` runs.
Metrics are scored after the timed rollouts and timed separately. Target: >= 10x real time
with 2 threads.

Run: ``python benchmarks/bench_closed_loop.py [--threads 2] [--model vad_uncad_small]``.
"""

from __future__ import annotations

import argparse
import time

import torch

from uncad.data.splits import load_scenes
from uncad.metrics.closed_loop import scene_metrics
from uncad.model.registry import create_model
from uncad.sim.rollout import ClosedLoopConfig, LogReplayPolicy, PlannerPolicy, simulate, simulate_many


def timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="real-val")
    ap.add_argument("--model", default="vad_uncad_small")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=None, help="simulate at most this long per scene")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    scenes = load_scenes(args.data)
    cfg = ClosedLoopConfig(seconds=args.seconds)
    policy = PlannerPolicy(create_model(args.model))
    simulate(scenes[0], policy, ClosedLoopConfig(seconds=1.0))  # warm-up (lazy imports, allocator)

    rows = []
    rolls, wall, cpu = timed(lambda: simulate_many(scenes, LogReplayPolicy(), cfg))
    sim = sum(r.seconds for r in rolls)
    rows.append(("log replay (simulator only)", sim, wall, cpu))
    rolls, wall, cpu = timed(lambda: [simulate(s, policy, cfg) for s in scenes])
    rows.append((f"{args.model}, serial (batch 1)", sim, wall, cpu))
    rolls, wall, cpu = timed(lambda: simulate_many(scenes, policy, cfg))
    rows.append((f"{args.model}, lockstep (batch {len(scenes)})", sim, wall, cpu))
    _, m_wall, _ = timed(lambda: [scene_metrics(s, r) for s, r in zip(scenes, rolls)])

    print(f"{len(scenes)} scenes of {args.data}, {sim:.1f} simulated s, torch threads {args.threads}")
    print("| rollout | wall s | sim s / wall s | CPU s | vs serial |")
    print("|---|---|---|---|---|")
    serial = rows[1][2]
    for name, s, w, c in rows:
        print(f"| {name} | {w:.2f} | {s / w:.1f}x | {c:.2f} | {serial / w:.2f}x |")
    print(f"metrics for all scenes: {m_wall:.2f} s wall ({sim / m_wall:.0f}x real time)")


if __name__ == "__main__":
    main()
