"""Trainer tests: schedule, a real (tiny) planner learning, checkpoints, resume, kill -9, DDP.

``TinyPlanner`` is a small but real nn.Module that follows the planner API (InputBatch in,
ModelOutput out, ``loss`` with "total", ``select``, ``config``, ``family``); the product's
planners are exercised in the eval/demo tests. Its samples are hand-built so the plan is a
learnable function of the raster.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch import nn

from model_fixtures import ego_only_targets

from uncad import checkpoint as ck
from uncad.batch import require_inputs
from uncad.predictions import AgentPrediction, MapPrediction, ModelOutput, PlanCandidates
from uncad.scene import Inputs, Sample, SampleMeta
from uncad.train import (
    CheckpointSection,
    DataSection,
    LogSection,
    ModelSection,
    OptimSection,
    ScheduleSection,
    TrainConfig,
    lr_factor,
    train,
)

TESTS = Path(__file__).resolve().parent
T = 6


@dataclass(frozen=True)
class TinyConfig:
    width: int = 8
    dropout: float = 0.1
    modes: int = 2


class TinyPlanner(nn.Module):
    """Raster CNN -> MLP (with dropout, so RNG state matters for resume) -> plans per command."""

    family = "tiny"

    def __init__(self, width: int = 8, dropout: float = 0.1, modes: int = 2):
        super().__init__()
        self.config = TinyConfig(width, dropout, modes)
        self.conv = nn.Sequential(nn.Conv2d(2, width, 3, stride=2, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(1))
        self.mlp = nn.Sequential(nn.Linear(width + 4, 32), nn.ReLU(), nn.Dropout(dropout), nn.Linear(32, 3 * modes * (T * 2 + 1)))
        self.map_head = nn.Linear(width, 2 * 20 * 2 + 2 * 3)

    def forward(self, inputs):
        inputs = require_inputs(inputs, "TinyPlanner")
        b = inputs.batch_size
        f = self.conv(inputs.raster).flatten(1)
        h = self.mlp(torch.cat([f, inputs.ego_history.flatten(1)], 1)).view(b, 3, self.config.modes, T * 2 + 1)
        m = self.map_head(f)
        map_pred = MapPrediction(points=m[:, :80].view(b, 2, 20, 2), logits=m[:, 80:].view(b, 2, 3))
        agents = AgentPrediction(torch.zeros(b, 0, 5), torch.zeros(b, 0, 4), torch.zeros(b, 0, 1, T, 2), torch.zeros(b, 0, 1))
        plan = PlanCandidates(traj=h[..., : T * 2].reshape(b, 3, self.config.modes, T, 2).cumsum(3), logits=h[..., -1])
        return ModelOutput(map=map_pred, agents=agents, plan=plan, aux={})

    def loss(self, out, targets):
        traj, logits = out.plan.for_command(targets.command)
        err = ((traj - targets.ego_future[:, None]).abs().sum(-1) * targets.ego_future_mask[:, None]).mean(-1)  # [B, N]
        best = err.argmin(1)
        l1 = err.gather(1, best[:, None]).mean()
        cls = nn.functional.cross_entropy(logits, best)
        return {"total": l1 + 0.1 * cls, "plan_l1": l1, "plan_cls": cls}

    def select(self, out, command):
        traj, logits = out.plan.for_command(command)
        idx = logits.argmax(1)
        return _Sel(idx, traj[torch.arange(len(idx)), idx])


@dataclass(frozen=True)
class _Sel:
    index: torch.Tensor
    traj: torch.Tensor


def make_tiny(**kw):
    return TinyPlanner(**kw)


def tiny_samples(seed: int, n: int = 48) -> list[Sample]:
    """Samples whose GT future is a straight line at a speed set by the raster's brightness."""
    rng = np.random.default_rng(1234 + seed)
    out = []
    for i in range(n):
        level = rng.uniform(0, 1)
        raster = (rng.normal(0, 0.1, (2, 12, 6)) + level).astype(np.float32)
        speed = 2.0 + 8.0 * level
        fut = np.stack([speed * 0.5 * np.arange(1, T + 1), np.zeros(T)], 1).astype(np.float32)
        hist = np.stack([-speed * np.array([1.0, 0.5]), np.zeros(2)], 1).astype(np.float32)
        tg = ego_only_targets(fut)
        meta = SampleMeta(sample_id=f"tiny-{i}", scene_id="tiny", source="test", frame=i, timestamp=float(i))
        out.append(Sample(Inputs(raster=raster, ego_history=hist, command=2), tg, meta))
    return out


def tiny_val(seed: int) -> list[Sample]:
    return tiny_samples(seed + 999, n=16)


def tiny_config(tmp_path: Path, name="run", **kw) -> TrainConfig:
    base = TrainConfig(
        name=name,
        out_dir=str(tmp_path),
        seed=3,
        device="cpu",
        threads=1,
        model=ModelSection(name="test_train:make_tiny", overrides={"width": 8}, allow_custom=True),
        data=DataSection(train=("py:test_train:tiny_samples",), val="py:test_train:tiny_val", batch_size=8),
        optim=OptimSection(lr=1e-2, warmup_steps=3),
        schedule=ScheduleSection(epochs=3),
        checkpoint=CheckpointSection(every_steps=4, keep_last=2, keep_best=1, metric="val/l2"),
        log=LogSection(every_steps=1, tensorboard=False, progress=False),
    )
    return replace(base, **kw)


def losses(run_dir: Path) -> dict[int, float]:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["train/total"] for r in rows if "train/total" in r}


@pytest.fixture(autouse=True)
def _tests_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))


def test_lr_schedule_warms_up_then_decays_to_floor():
    f = [lr_factor(s, 10, 100, 0.1) for s in range(101)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a < b for a, b in zip(f[:10], f[1:10]))  # linear ramp
    assert all(a >= b for a, b in zip(f[10:], f[11:]))  # monotone cosine decay
    assert f[55] == pytest.approx(0.1 + 0.9 * 0.5)  # half way through the cosine
    assert f[100] == pytest.approx(0.1)


def test_training_learns_and_writes_checkpoints(tmp_path):
    cfg = tiny_config(tmp_path)
    res = train(cfg)
    assert res.step == 3 * (48 // 8)
    seq = losses(res.run_dir)
    assert sorted(seq) == list(range(1, res.step + 1))
    assert np.mean([seq[s] for s in range(res.step - 3, res.step + 1)]) < 0.5 * np.mean([seq[s] for s in range(1, 4)])
    kept = ck.list_checkpoints(res.run_dir)
    # saved at 4, 8, 12, 16, 18: keep the last two plus the best by val/l2
    best = ck.best_checkpoint(res.run_dir)
    assert {p.name for p in kept} == {p.name for p in kept[-2:]} | {best.name}
    assert kept[-1].name == "step-00000018"
    state = ck.read_state(kept[-1])
    assert state["model"] == {"name": "test_train:make_tiny", "family": "tiny", "overrides": {"width": 8}}
    assert state["config"]["optim"]["lr"] == 1e-2 and (kept[-1] / "config.yaml").exists()
    assert yaml.safe_load((res.run_dir / "config.yaml").read_text())["model"]["name"] == "test_train:make_tiny"
    assert not list(res.run_dir.glob(".tmp-*"))
    # weights round-trip into a fresh model and give the same outputs
    fresh = make_tiny(width=8).eval()
    ck.load_weights(fresh, kept[-1])
    assert all(torch.equal(v, res.model.state_dict()[k]) for k, v in fresh.state_dict().items())


def test_stop_and_resume_gives_the_uninterrupted_loss_sequence(tmp_path):
    full = train(tiny_config(tmp_path, name="full"))
    part = tiny_config(tmp_path, name="part")
    first = train(part, stop_at_step=10)  # last checkpoint at 8: steps 9, 10 are redone
    assert first.step == 10
    second = train(part, resume=True)
    assert second.step == full.step
    a, b = losses(full.run_dir), losses(second.run_dir)
    assert sorted(b) == sorted(a)
    assert [a[s] for s in sorted(a)] == [b[s] for s in sorted(b)]  # bit-identical on one thread
    wa = ck.read_tensors(ck.find_latest(full.run_dir) / ck.MODEL_FILE)
    wb = ck.read_tensors(ck.find_latest(second.run_dir) / ck.MODEL_FILE)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_weight_average_follows_the_closed_form_and_keeps_integer_buffers():
    from uncad.ema import WeightAverage

    net = torch.nn.Linear(1, 1, bias=False)
    net.register_buffer("count", torch.tensor(0))
    with torch.no_grad():
        net.weight.fill_(0.0)
    avg = WeightAverage(net, decay=0.2)
    expect = 0.0
    for step in range(1, 6):  # the online weight is 1, 2, 3, ...; the average keeps min(0.2, (1 + s) / (10 + s)): capped from step 2
        with torch.no_grad():
            net.weight.fill_(float(step))
        net.count.fill_(step)
        avg.update(net, step)
        d = 0.18181818181818182 if step == 1 else 0.2  # 2/11, then the cap
        expect = d * expect + (1 - d) * step
        assert avg.shadow["weight"].item() == pytest.approx(expect)
        assert avg.shadow["count"].item() == step  # copied, not averaged
    with avg.applied(net) as online:
        assert net.weight.item() == pytest.approx(expect) and online["weight"].item() == 5.0
    assert net.weight.item() == 5.0  # the online weights are back
    with pytest.raises(ValueError, match="decay: expected a number in"):
        WeightAverage(net, decay=1.0)


def test_weight_average_is_what_is_saved_and_resume_is_exact(tmp_path):
    cfg = lambda name: tiny_config(tmp_path, name=name, optim=OptimSection(lr=1e-2, warmup_steps=3, ema_decay=0.8))  # noqa: E731
    full = train(cfg("full"))
    plain = train(tiny_config(tmp_path, name="plain"))
    assert losses(full.run_dir) == losses(plain.run_dir)  # the average does not touch what the optimiser steps
    last = ck.find_latest(full.run_dir)
    saved = ck.read_tensors(last / ck.MODEL_FILE)
    online = ck.read_online_weights(last)
    assert online is not None and ck.read_online_weights(ck.find_latest(plain.run_dir)) is None
    assert all(torch.equal(online[k], v) for k, v in full.model.state_dict().items())  # the run ends on its online weights
    assert all(torch.equal(online[k], ck.read_tensors(ck.find_latest(plain.run_dir) / ck.MODEL_FILE)[k]) for k in online)
    assert any(not torch.equal(saved[k], online[k]) for k in saved if saved[k].is_floating_point())  # the checkpoint holds the average
    part = cfg("part")
    train(part, stop_at_step=10)
    second = train(part, resume=True)
    assert losses(second.run_dir) == losses(full.run_dir)
    resumed = ck.read_tensors(ck.find_latest(second.run_dir) / ck.MODEL_FILE)
    assert all(torch.equal(saved[k], resumed[k]) for k in saved)  # the average resumes exactly too
    # resumed with the average switched off, the optimiser still continues from its online weights
    off = tiny_config(tmp_path, name="part")
    train(cfg("part"), stop_at_step=10, overwrite=True)
    third = train(off, resume=True)
    assert losses(third.run_dir) == losses(plain.run_dir)


def _train_cli(cfg_path: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]), OMP_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, "-m", "uncad.cli", "train", str(cfg_path), *extra],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _write_cfg(tmp_path: Path, cfg: TrainConfig) -> Path:
    from uncad.config import dump_yaml

    p = tmp_path / f"{cfg.name}.yaml"
    dump_yaml(cfg, p)
    return p


def test_kill_9_mid_epoch_then_resume_continues_from_last_complete_checkpoint(tmp_path):
    ref = train(
        tiny_config(tmp_path, name="ref", schedule=ScheduleSection(epochs=6), checkpoint=CheckpointSection(every_steps=5, keep_last=50))
    )
    cfg = tiny_config(
        tmp_path, name="killed", schedule=ScheduleSection(epochs=6), checkpoint=CheckpointSection(every_steps=5, keep_last=50)
    )
    path = _write_cfg(tmp_path, cfg)
    proc = _train_cli(path)
    run = cfg.run_dir
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if any(int(p.name[5:]) >= 15 for p in ck.list_checkpoints(run)):
            break
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before it could be killed: " + proc.stderr.read()[-500:]
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    killed_at = max(int(p.name[5:]) for p in ck.list_checkpoints(run))
    assert killed_at < ref.step
    for p in ck.list_checkpoints(run):  # everything left is complete and readable
        ck.read_tensors(p / ck.MODEL_FILE)
        ck.read_state(p)
    done = _train_cli(path, "--resume")
    out, err = done.communicate(timeout=120)
    assert done.returncode == 0, err[-800:]
    assert not list(run.glob(".tmp-*"))
    a, b = losses(ref.run_dir), losses(run)
    assert sorted(b) == sorted(a)
    assert max(abs(a[s] - b[s]) for s in a) < 1e-6
    wa = ck.read_tensors(ck.find_latest(ref.run_dir) / ck.MODEL_FILE)
    wb = ck.read_tensors(ck.find_latest(run) / ck.MODEL_FILE)
    assert all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg: TrainConfig, out_dir: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    import torch.distributed as dist
    from safetensors.torch import save_file

    res = train(cfg)
    dist.destroy_process_group()
    save_file({k: v.contiguous() for k, v in res.model.state_dict().items()}, os.path.join(out_dir, f"rank{rank}.safetensors"))


def test_ddp_two_processes_keep_parameters_identical(tmp_path):
    import torch.multiprocessing as mp

    cfg = tiny_config(tmp_path, name="ddp", schedule=ScheduleSection(max_steps=2), checkpoint=CheckpointSection(every_steps=1, keep_last=5))
    mp.start_processes(_ddp_worker, args=(2, _free_port(), cfg, str(tmp_path)), nprocs=2, start_method="spawn", join=True)
    r0 = ck.read_tensors(tmp_path / "rank0.safetensors")
    r1 = ck.read_tensors(tmp_path / "rank1.safetensors")
    torch.manual_seed(cfg.seed)  # the trainer seeds before it builds the model
    init = make_tiny(width=8).state_dict()
    assert all(torch.equal(r0[k], r1[k]) for k in r0)  # gradients were averaged across ranks
    assert any(not torch.equal(r0[k], init[k]) for k in r0)  # and a step was taken
    saved = ck.read_tensors(ck.find_latest(cfg.run_dir) / ck.MODEL_FILE)
    assert ck.read_state(ck.find_latest(cfg.run_dir))["step"] == 2
    assert all(torch.equal(saved[k], r0[k]) for k in r0)  # rank 0 checkpointed what all ranks hold
