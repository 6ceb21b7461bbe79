"""Planner speed on CPU: forward latency (batch 1), throughput (batch 16), UCAS time per frame.

For each family the baseline and the UncAD variant of the same size (``_small`` by default:
D=64, 2 layers, 2 heads, FFN 128, 50 map queries x 20 points, 30 agents) are timed in the same
run, interleaved round by round so machine noise hits both alike. On a shared machine noise only
ever adds time, so each figure is the best round (the median of the calls within a round, then
the fastest round) and the ratio compares those; the UncAD/baseline ratio (target: UncAD adds <= 10 % latency). UCAS is timed at batch 32 with 18
candidates per frame (3 commands x 6 modes), 50 map elements x 20 points and 50 agents (target
<= 1 ms per frame), next to agent-only CAS on the same inputs.

    python benchmarks/bench_model.py [--size small] [--threads 2] [--rounds 7] [--write]

``--write`` replaces the "Model speed (bench_model.py)" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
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


def _time(fn, repeats: int) -> float:
    """Median seconds of ``repeats`` calls."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def bench_models(size: str, rounds: int) -> list[dict]:
    rows = []
    for fam in ("vad", "sparsedrive"):
        models = {}
        for v in ("base", "uncad"):
            torch.manual_seed(0)
            models[v] = create_model(f"{fam}_{v}_{size}").eval()
        x1, x16 = _inputs(1), _inputs(16)
        lat = {v: [] for v in models}
        thr = {v: [] for v in models}
        with torch.inference_mode():
            for m in models.values():  # warm-up
                for _ in range(3):
                    m(x1)
                m(x16)
            for _ in range(rounds):
                for v, m in models.items():
                    lat[v].append(_time(lambda: m(x1), 10))
                    thr[v].append(16 / _time(lambda: m(x16), 2))
        for v, m in models.items():
            rows.append(dict(name=f"{fam}_{v}_{size}", params=sum(p.numel() for p in m.parameters()),
                             latency_ms=1e3 * min(lat[v]), throughput=max(thr[v])))
        base, unc = rows[-2], rows[-1]
        unc["latency_ratio"] = unc["latency_ms"] / base["latency_ms"]
        unc["throughput_ratio"] = unc["throughput"] / base["throughput"]
    return rows


def bench_ucas(rounds: int) -> dict:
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
    out = {}
    for label, cfg in (("ucas", UCASConfig.vad()), ("cas", UCASConfig.cas(UCASConfig.vad()))):
        select_trajectory(traj, logits, mp, agents, cfg)
        out[label] = 1e3 * min(_time(lambda: select_trajectory(traj, logits, mp, agents, cfg), 5) for _ in range(rounds)) / b
    return out


def report(size: str, threads: int, rows: list[dict], ucas: dict) -> str:
    lines = [HEADING, "",
             f"Machine: 2-core CPU, shared with other jobs (noisy); torch {torch.__version__}, {threads} threads, "
             f"{platform.processor() or platform.machine()}. Configs `_{size}`; random rasters; best of interleaved rounds (median of the calls in a round).", "",
             "| model | params | forward batch 1 (ms) | throughput batch 16 (samples/s) | UncAD / base latency | UncAD / base throughput |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['latency_ratio']:.3f}" if "latency_ratio" in r else "-"
        tr = f"{r['throughput_ratio']:.3f}" if "throughput_ratio" in r else "-"
        lines.append(f"| {r['name']} | {r['params']:,} | {r['latency_ms']:.2f} | {r['throughput']:.0f} | {ratio} | {tr} |")
    lines += ["", f"UCAS per frame (batch 32, 18 candidates, 50 map x 20 points, 50 agents, T=6): {ucas['ucas']:.3f} ms "
              f"(target <= 1 ms); agent-only CAS on the same inputs: {ucas['cas']:.3f} ms.", ""]
    return "\n".join(lines)


def write_section(text: str, path: Path) -> None:
    """Replace (or append) this benchmark's section of RESULTS.md, leaving other sections alone."""
    old = path.read_text() if path.exists() else "# Benchmark results\n\n"
    if HEADING in old:
        start = old.index(HEADING)
        nxt = old.find("\n## ", start + len(HEADING))
        old = old[:start] + (old[nxt + 1:] if nxt >= 0 else "")
    path.write_text(old.rstrip("\n") + "\n\n" + text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="small", choices=("tiny", "small", "paper"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = bench_models(args.size, args.rounds)
    ucas = bench_ucas(args.rounds)
    text = report(args.size, args.threads, rows, ucas)
    print(text)
    if args.write:
        write_section(text, Path(__file__).with_name("RESULTS.md"))


if __name__ == "__main__":
    main()
