"""Cost of ``agent_velocity_from_raster`` at inference: the shipped planner with the switch off and
on, same weights, on real-val batches of 16, timed interleaved call by call in the same run.

The clock is CPU time of the calling thread with 1 intra-op thread (``time.thread_time``), the
noise-robust measure of the work each variant does on a shared machine (as bench_model.py).
Prints the median seconds per batch of each and the on/off ratio; records nothing.

    python benchmarks/bench_raster_velocity.py [--checkpoint checkpoints/sparsedrive_uncad] [--calls 8]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from uncad.data.sources import collate_fn_of
from uncad.scoring import load_data_for, load_planner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default="checkpoints/sparsedrive_uncad")
    ap.add_argument("--calls", type=int, default=8)
    a = ap.parse_args()
    torch.set_num_threads(1)
    samples = load_data_for([a.checkpoint], "real-val", limit=16)
    inputs, _ = collate_fn_of(samples)(samples)
    planners = {flag: load_planner(a.checkpoint, agent_velocity_from_raster=flag)[0].eval() for flag in (False, True)}
    times = {flag: [] for flag in planners}
    with torch.no_grad():
        for _ in range(a.calls):
            for flag, p in planners.items():
                t0 = time.thread_time()
                out = p(inputs)
                p.select(out, inputs.command)
                times[flag].append(time.thread_time() - t0)
    off, on = statistics.median(times[False]), statistics.median(times[True])
    print(f"{a.checkpoint}, batch 16 of real-val, 1 thread, {platform.processor() or platform.machine()}, {a.calls} calls each")
    print(f"forward + selection: off {off * 1000:.0f} ms, on {on * 1000:.0f} ms per batch; on/off {on / off:.2f}x")


if __name__ == "__main__":
    main()
