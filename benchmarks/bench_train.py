"""Training throughput per family on CPU, data loader included.

For each demo model: samples/s of full training steps (DataLoader with the demo's augmentation
and collate -> forward -> all losses -> backward -> AdamW), measured after warm-up steps, and
the share of step time spent in the loader; wall and process-CPU rates (CPU time is the
steadier figure on a shared machine). The baseline of each family is measured in the
same run, so the UncAD/baseline ratio is meaningful on a noisy shared machine.

    python benchmarks/bench_train.py [--steps 8] [--batch 16] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.data import DataLoader, RandomSampler

from uncad.batch import collate
from uncad.train import DataSection, build_model, load_split, training_dataset

MODELS = ("vad_base", "vad_uncad", "sparsedrive_base", "sparsedrive_uncad")


def measure(name: str, dataset, batch: int, steps: int, warmup: int) -> dict:
    torch.manual_seed(0)
    model = build_model(name)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    loader = DataLoader(
        dataset,
        batch_size=batch,
        sampler=RandomSampler(dataset, replacement=True, num_samples=batch * (steps + warmup)),
        collate_fn=collate,
        drop_last=True,
    )
    it = iter(loader)
    load_s = step_s = cpu_s = 0.0
    for i in range(steps + warmup):
        t0, c0 = time.perf_counter(), time.process_time()
        inputs, targets = next(it)
        t1 = time.perf_counter()
        losses = model.loss(model(inputs), targets)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        opt.step()
        t2, c2 = time.perf_counter(), time.process_time()
        if i >= warmup:
            load_s += t1 - t0
            step_s += t2 - t0
            cpu_s += c2 - c0
    n = batch * steps
    return {
        "samples_per_s": n / step_s,
        "samples_per_cpu_s": n / cpu_s,
        "loader_share": load_s / step_s,
        "params": sum(p.numel() for p in model.parameters()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--data", default="real-train")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = DataSection(augment={"mirror_prob": 0.5})
    dataset = training_dataset(load_split(args.data, data, 0), data, 0)
    print(
        f"training throughput, {args.threads} threads, batch {args.batch}, {args.steps} timed steps, "
        f"data {args.data} ({len(dataset)} samples)"
    )
    print(f"{'model':<20} {'params':>9} {'samples/s':>10} {'per CPU-s':>10} {'loader %':>9} {'vs baseline (CPU)':>18}")
    res = {}
    for name in MODELS:
        res[name] = r = measure(name, dataset, args.batch, args.steps, args.warmup)
        base = res.get(name.replace("_uncad", "_base"), r)
        ratio = r["samples_per_cpu_s"] / base["samples_per_cpu_s"]
        print(
            f"{name:<20} {r['params']:>9,} {r['samples_per_s']:>10.1f} "
            f"{r['samples_per_cpu_s']:>10.1f} {100 * r['loader_share']:>8.1f}% {ratio:>17.2f}x"
        )


if __name__ == "__main__":
    main()
