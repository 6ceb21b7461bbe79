"""Planner speed on CPU: forward latency (batch 1), throughput (batch 16), UCAS time per frame.

For each family the baseline and the UncAD variant of the same size (``_small`` by default:
D=64, 2 layers, 2 heads, FFN 128, 50 map queries x 20 points, 30 agents) are timed in the same
run, interleaved call by call so load from other jobs hits both alike. Two clocks:

* wall clock with ``--threads`` intra-op threads (2 by default): what a user sees; on a machine
  shared with other jobs it swings widely, so the median of the interleaved calls is reported
  (fastest call in brackets) and the UncAD/baseline ratio compares medians;
* CPU time of the calling thread with 1 intra-op thread (``time.thread_time``): all compute
  runs in that thread and time spent waiting for a core is not counted, so this is the
  noise-robust measure of the work each variant does; the <= 10 % latency target is judged on it.

UCAS is timed at batch 32 with 18 candidates per frame (3 commands x 6 modes), 50 map elements
x 20 points and 50 agents (target <= 1 ms per frame), next to agent-only CAS on the same inputs.

    python benchmarks/bench_model.py [--sizes small [paper]] [--threads 2] [--calls 15] [--write]

``--write`` replaces the "Model speed (bench_model.py)" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from uncad.batch import InputBatch
from uncad.model.registry import create_model
from uncad.predictions import AgentPrediction, MapPrediction
from uncad.select import UCASConfig, select_trajectory

HEADING = "## Model speed (bench_model.py)"


def _inputs(b: int) -> InputBatch:
    g = torch.Generator().manual_seed(0)
    return InputBatch(torch.randn(b, 8, 120, 60, generator=g), torch.randn(b, 2, 2, generator=g), torch.randint(0, 3, (b,), generator=g))


def _interleaved(fns: dict, calls: int, clock=time.perf_counter) -> dict:
    """Seconds (median, fastest) of each function over ``calls`` calls, alternating between the
    functions call by call so that load from other jobs hits every variant alike."""
    times = {k: [] for k in fns}
    for _ in range(calls):
        for k, fn in fns.items():
            t0 = clock()
            fn()
            times[k].append(clock() - t0)
    return {k: (statistics.median(v), min(v)) for k, v in times.items()}


def bench_models(size: str, calls: int, threads: int) -> list[dict]:
    rows = []
    for fam in ("vad", "sparsedrive"):
        models = {}
        for v in ("base", "uncad"):
            torch.manual_seed(0)
            models[v] = create_model(f"{fam}_{v}_{size}").eval()
        x1, x16 = _inputs(1), _inputs(16)
        one = {v: (lambda m=m: m(x1)) for v, m in models.items()}
        many = {v: (lambda m=m: m(x16)) for v, m in models.items()}
        with torch.inference_mode():
            _interleaved(many, 2)  # warm-up
            torch.set_num_threads(threads)
            lat, thr = _interleaved(one, 6 * calls), _interleaved(many, calls)
            torch.set_num_threads(1)
            cpu1, cpu16 = _interleaved(one, 6 * calls, time.thread_time), _interleaved(many, calls, time.thread_time)
        for v, m in models.items():
            rows.append(
                dict(
                    name=f"{fam}_{v}_{size}",
                    params=sum(p.numel() for p in m.parameters()),
                    lat=1e3 * lat[v][0],
                    lat_min=1e3 * lat[v][1],
                    thr=16 / thr[v][0],
                    thr_max=16 / thr[v][1],
                    cpu1=1e3 * cpu1[v][0],
                    cpu16=16 / cpu16[v][0],
                )
            )
        base, unc = rows[-2], rows[-1]
        unc["ratios"] = {k: unc[k] / base[k] for k in ("lat", "thr", "cpu1", "cpu16")}
    return rows


def bench_ucas(calls: int) -> dict:
    g = torch.Generator().manual_seed(1)
    b, n, t, m, p, a, k = 32, 18, 6, 50, 20, 50, 6
    steps = torch.arange(1, t + 1).float()
    speed = torch.rand(b, n, 1, generator=g) * 10
    lat = (torch.rand(b, n, 1, generator=g) - 0.5) * 8
    traj = torch.stack([speed * steps * 0.5, lat * (steps / t) ** 2], -1)
    logits = torch.randn(b, n, generator=g)
    pts = torch.stack([torch.rand(b, m, p, generator=g) * 60 - 30, torch.rand(b, m, p, generator=g) * 30 - 15], -1)
    mp = MapPrediction(points=pts, logits=torch.randn(b, m, 3, generator=g), scale=torch.rand(b, m, p, 2, generator=g) + 0.05)
    boxes = torch.cat([torch.rand(b, a, 2, generator=g) * 40 - 20, torch.rand(b, a, 1, generator=g) * 6, torch.full((b, a, 2), 2.0)], -1)
    motion = boxes[:, :, None, None, :2] + torch.randn(b, a, k, t, 2, generator=g).cumsum(3)
    agents = AgentPrediction(boxes, torch.randn(b, a, 4, generator=g), motion, torch.randn(b, a, k, generator=g))
    cfgs = {"ucas": UCASConfig.vad(), "cas": UCASConfig.cas(UCASConfig.vad())}
    fns = {k: (lambda c=c: select_trajectory(traj, logits, mp, agents, c)) for k, c in cfgs.items()}
    wall, cpu = _interleaved(fns, calls), _interleaved(fns, calls, time.thread_time)
    return {k: dict(wall=1e3 * wall[k][0] / b, cpu=1e3 * cpu[k][0] / b) for k in cfgs}


def report(sizes: list, threads: int, rows: list[dict], ucas: dict, ucas_threads: int) -> str:
    lines = [
        HEADING,
        "",
        f"Machine: 2-core CPU shared with other jobs (noisy; load average {os.getloadavg()[0]:.1f} at the end of the run); "
        f"torch {torch.__version__}, {platform.machine()}. Configs {', '.join(f'`_{x}`' for x in sizes)}, "
        "random rasters, eval mode, calls interleaved "
        f"base/UncAD. Wall: {threads} threads, median (fastest call). CPU: 1 thread, median CPU time of the calling thread.",
        "",
        "| model | params | forward b=1 wall ms | b=16 wall samples/s | forward b=1 CPU ms | b=16 CPU samples/s | "
        "UncAD/base: wall latency, wall thr., CPU latency, CPU thr. |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = ", ".join(f"{r['ratios'][k]:.3f}" for k in ("lat", "thr", "cpu1", "cpu16")) if "ratios" in r else "-"
        lines.append(
            f"| {r['name']} | {r['params']:,} | {r['lat']:.2f} ({r['lat_min']:.2f}) | {r['thr']:.0f} ({r['thr_max']:.0f}) | "
            f"{r['cpu1']:.2f} | {r['cpu16']:.0f} | {ratio} |"
        )
    lines += [
        "",
        f"UCAS per frame (batch 32, 18 candidates, 50 map x 20 points, 50 agents, T=6; {ucas_threads} thread(s) wall, "
        f"1 thread CPU): UCAS {ucas['ucas']['wall']:.3f} ms wall / {ucas['ucas']['cpu']:.3f} ms CPU (target <= 1 ms); "
        f"agent-only CAS {ucas['cas']['wall']:.3f} ms wall / {ucas['cas']['cpu']:.3f} ms CPU.",
        "",
    ]
    return "\n".join(lines)


def write_section(text: str, path: Path, heading: str = HEADING) -> None:
    """Replace (or append) the section ``heading`` of RESULTS.md (this benchmark's by default),
    leaving other sections alone."""
    old = path.read_text() if path.exists() else "# Benchmark results\n\n"
    if heading in old:
        start = old.index(heading)
        nxt = old.find("\n## ", start + len(heading))
        old = old[:start] + (old[nxt + 1 :] if nxt >= 0 else "")
    path.write_text(old.rstrip("\n") + "\n\n" + text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["small"], choices=("tiny", "small", "paper"), help="config sizes to time")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--calls", type=int, default=15, help="batch-16 calls per model (batch-1: 6x as many)")
    ap.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
    args = ap.parse_args()
    rows = [r for size in args.sizes for r in bench_models(size, args.calls, args.threads)]
    torch.set_num_threads(1)  # thread CPU time below only counts with one intra-op thread
    ucas = bench_ucas(args.calls)
    text = report(args.sizes, args.threads, rows, ucas, 1)
    print(text)
    if args.write:
        write_section(text, Path(__file__).with_name("RESULTS.md"))


if __name__ == "__main__":
    main()
