#!/usr/bin/env python
"""GPU check of the nuScenes camera configs: a few training steps, then inference FPS and memory.

    python scripts/gpu_check.py                          # every configs/nuscenes/*.yaml, on the GPU
    python scripts/gpu_check.py configs/nuscenes/vad_uncad.yaml --steps 20 --iters 50
    python scripts/gpu_check.py --toy                    # CPU, toy size (the `_cam_toy` registry twin)

Inputs are synthetic but shaped exactly like the converted nuScenes batches: six cameras at the
config's image size (256 x 704) with a nuScenes-like rig (intrinsics of the 1600 x 900 images
scaled to that size, extrinsics of the six mounting positions) and hand-built targets (ego
future, agents, map vectors). The check measures compute, not accuracy, so no dataset is needed.

Reported per config: parameters, training step time (median of the timed steps, after warm-up),
peak memory while training (GPU: ``torch.cuda.max_memory_allocated``; CPU: process peak RSS),
inference FPS at batch 1 (forward + trajectory selection, after warm-up) and peak inference
memory (plus the process CPU time per inference call, steadier than wall time on a shared
machine). ``--json FILE`` writes the figures as well. The published figures to compare with:
VAD-Tiny 16.8 FPS, VAD-Base 4.5 FPS (RTX 3090), SparseDrive-S 9.0 FPS (RTX 4090).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from uncad.batch import CameraInputs, collate  # noqa: E402
from uncad.config import load_config  # noqa: E402
from uncad.model.registry import create_model  # noqa: E402
from uncad.scene import Inputs, Sample, SampleMeta, Targets, command_from_future  # noqa: E402
from uncad.train import TrainConfig  # noqa: E402

PUBLISHED_FPS = {"VAD-Tiny": 16.8, "VAD-Base": 4.5, "SparseDrive-S": 9.0}
# nuScenes rig: optical-axis yaw (rad, ego frame) and mounting position (m) of the six cameras.
RIG = [
    (0.0, (1.7, 0.0, 1.5)),
    (-0.96, (1.5, -0.5, 1.5)),
    (0.96, (1.5, 0.5, 1.5)),
    (math.pi, (-1.0, 0.0, 1.6)),
    (1.92, (0.0, 0.8, 1.5)),
    (-1.92, (0.0, -0.8, 1.5)),
]
NUSC_FOCAL, NUSC_W, NUSC_H = 1266.0, 1600, 900


def _sample(i: int, rng: np.random.Generator) -> Sample:
    tf = 6
    t = np.arange(1, tf + 1, dtype=np.float32) * 0.5
    fut = np.stack([5.0 * t, 0.3 * i * t**2], -1).astype(np.float32)
    a, m = 20, 30
    boxes = np.concatenate([rng.uniform([-25, -12, -3], [25, 12, 3], (a, 3)), np.tile([4.5, 1.9], (a, 1))], 1).astype(np.float32)
    vel = rng.uniform(-5, 5, (a, 2)).astype(np.float32)
    xs = np.linspace(-30, 30, 20, dtype=np.float32)
    pts = np.stack([np.stack([xs, np.full(20, y, np.float32)], -1) for y in np.linspace(-14, 14, m)])
    targets = Targets(
        ego_future=fut,
        ego_future_yaw=np.zeros(tf, np.float32),
        ego_future_mask=np.ones(tf, bool),
        agent_boxes=boxes,
        agent_cls=(np.arange(a) % 4).astype(np.int64),
        agent_vel=vel,
        agent_future=(boxes[:, None, :2] + vel[:, None] * t[None, :, None]).astype(np.float32),
        agent_future_mask=np.ones((a, tf), bool),
        map_points=pts,
        map_cls=(np.arange(m) % 3).astype(np.int64),
        drivable=None,
        gt_conflict=np.zeros(tf, bool),
        obstacle_boxes=np.zeros((tf, 0, 5), np.float32),
        obstacle_cls=np.zeros((tf, 0), np.int64),
        obstacle_mask=np.zeros((tf, 0), bool),
        complete=True,
    )
    inputs = Inputs(
        raster=np.zeros((0, 1, 1), np.float32),
        ego_history=np.array([[-5, 0], [-2.5, 0]], np.float32),
        command=int(command_from_future(fut, np.ones(tf, bool))),
    )
    return Sample(inputs, targets, SampleMeta(f"gpu_check:{i}", "gpu_check", "synthetic", i, 0.0))


def camera_batch(batch: int, image_size: tuple, num_cameras: int, device, seed: int = 0):
    """(InputBatch with CameraInputs, TargetBatch) of ``batch`` synthetic nuScenes-shaped samples."""
    rng = np.random.default_rng(seed)
    inputs, targets = collate([_sample(i, rng) for i in range(batch)])
    h, w = image_size
    f = NUSC_FOCAL * w / NUSC_W  # resize 1600 x 900 to width w, keep the central h rows: focal scales, centre stays central
    k = torch.tensor([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ext = []
    for yaw, tr in (RIG * math.ceil(num_cameras / len(RIG)))[:num_cameras]:
        c, s = math.cos(yaw), math.sin(yaw)
        e = np.eye(4)
        e[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ base
        e[:3, 3] = tr
        ext.append(e)
    gen = torch.Generator().manual_seed(seed)
    cams = CameraInputs(
        images=torch.rand(batch, num_cameras, 3, h, w, generator=gen),
        intrinsics=k.expand(batch, num_cameras, 3, 3).clone(),
        cam_to_ego=torch.tensor(np.stack(ext), dtype=torch.float32).expand(batch, num_cameras, 4, 4).clone(),
    )
    return dataclasses.replace(inputs, cameras=cams).to(device), targets.to(device)


def _sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mb(device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def check(config_path: Path, toy: bool, steps: int, iters: int, batch: int | None, device, amp: bool) -> dict:
    cfg = load_config(config_path, TrainConfig)
    name = cfg.model.name.replace("_cam_paper", "_cam_toy") if toy else cfg.model.name
    torch.manual_seed(0)
    model = create_model(name, **cfg.model.overrides).to(device)
    cam = model.config.camera
    bs = batch or cfg.data.batch_size
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    scaler = torch.amp.GradScaler(device.type, enabled=amp and device.type == "cuda")
    inputs, targets = camera_batch(bs, cam.image_size, cam.num_cameras, device)
    use_amp = amp and device.type == "cuda"
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    model.train()
    times = []
    for step in range(steps + 2):  # two warm-up steps
        _sync(device)
        t0 = time.perf_counter()
        with torch.autocast(device.type, enabled=use_amp):
            out = model(inputs)
            loss = model.loss(out, targets)["total"]
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        _sync(device)
        if step >= 2:
            times.append(time.perf_counter() - t0)
        if not torch.isfinite(loss):
            raise SystemExit(f"{config_path}: training loss is not finite at step {step}")
    train_mem = _peak_mb(device)
    model.eval()
    one, _ = camera_batch(1, cam.image_size, cam.num_cameras, device, seed=1)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    lat, cpu = [], []
    with torch.no_grad():
        for i in range(iters + 3):
            _sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            with torch.autocast(device.type, enabled=use_amp):
                out = model(one)
            model.select(out, one.command)
            _sync(device)
            if i >= 3:
                lat.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
    infer_mem = _peak_mb(device)
    med = statistics.median(lat)
    return {
        "config": str(config_path.relative_to(ROOT) if config_path.is_relative_to(ROOT) else config_path),
        "model": name,
        "params_m": params / 1e6,
        "image_size": list(cam.image_size),
        "cameras": cam.num_cameras,
        "batch": bs,
        "train_step_s": statistics.median(times),
        "train_peak_mb": train_mem,
        "infer_ms": med * 1e3,
        "fps": 1.0 / med,
        "infer_cpu_ms": statistics.median(cpu) * 1e3,
        "infer_peak_mb": infer_mem,
        "amp": use_amp,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("configs", nargs="*", type=Path, help="config files (default: configs/nuscenes/*.yaml)")
    p.add_argument("--toy", action="store_true", help="CPU, the toy-size twin of each config (`_cam_toy`), 64 x 32 images")
    p.add_argument("--steps", type=int, default=None, help="timed training steps (default 10 on GPU, 3 with --toy)")
    p.add_argument("--iters", type=int, default=None, help="timed inference calls (default 30 on GPU, 10 with --toy)")
    p.add_argument("--batch", type=int, default=None, help="training batch size (default: the config's data.batch_size)")
    p.add_argument("--device", default=None, help="torch device (default: cuda if available; cpu with --toy)")
    p.add_argument("--no-amp", action="store_true", help="train and infer in float32 on the GPU")
    p.add_argument(
        "--threads", type=int, default=1, help="CPU threads (default 1: on a shared 2-core machine more threads spin and slow down)"
    )
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    configs = args.configs or sorted((ROOT / "configs" / "nuscenes").glob("*.yaml"))
    device = torch.device(args.device or ("cpu" if args.toy or not torch.cuda.is_available() else "cuda"))
    if device.type == "cpu" and not args.toy:
        print("note: no GPU; the paper-size configs on CPU are slow, consider --toy", file=sys.stderr)
    steps = args.steps if args.steps is not None else (3 if args.toy else 10)
    iters = args.iters if args.iters is not None else (10 if args.toy else 30)
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(
        f"device: {card} | torch {torch.__version__} | {'toy size' if args.toy else 'paper size'} | "
        f"{steps} train steps, {iters} inference calls"
    )
    print(
        f"{'config':<38} {'model':<28} {'params':>8} {'batch':>5} {'step s':>7} {'train MB':>9} "
        f"{'infer ms':>9} {'FPS':>7} {'infer MB':>9} {'CPU ms':>7}"
    )
    rows = []
    for path in configs:
        r = check(Path(path).resolve(), args.toy, steps, iters, args.batch, device, not args.no_amp)
        rows.append(r)
        print(
            f"{r['config']:<38} {r['model']:<28} {r['params_m']:>7.1f}M {r['batch']:>5} "
            f"{r['train_step_s']:>7.3f} {r['train_peak_mb']:>9.0f} "
            f"{r['infer_ms']:>9.1f} {r['fps']:>7.1f} {r['infer_peak_mb']:>9.0f} {r['infer_cpu_ms']:>7.1f}"
        )
    print("published: " + ", ".join(f"{k} {v} FPS" for k, v in PUBLISHED_FPS.items()) + " (VAD: RTX 3090; SparseDrive: RTX 4090)")
    if device.type == "cpu":
        print("memory on CPU is the process peak RSS (cumulative over the configs run so far)")
    if args.json:
        args.json.write_text(json.dumps({"device": card, "toy": args.toy, "torch": torch.__version__, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
