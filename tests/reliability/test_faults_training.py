"""Fault injection in training: ``kill -9`` at random moments (during start-up, between steps,
in the middle of a checkpoint write) and a disk that fills up during a checkpoint write.

The run is the product's own: ``uncad train`` in a subprocess with the smallest registered
planner (``vad_tiny``) on one procedural scene (21 samples, batch 4), a checkpoint every 3 steps.
After every kill: each checkpoint left is complete and loads into a fresh model; a resume
continues from the last complete one; when the run finally finishes, its loss curve is the
loss curve of an uninterrupted run, step for step.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from uncad import checkpoint as ck
from uncad.config import dump_yaml
from uncad.model.registry import create_model
from uncad.train import CheckpointSection, DataSection, LogSection, ModelSection, OptimSection, ScheduleSection, TrainConfig, train

STEPS, EVERY = 24, 3
MODEL = "vad_tiny"
REPO = Path(__file__).resolve().parents[2]
# The subprocess runs ``uncad train``; with UNCAD_FAULT_MARKER set it first wraps the checkpoint
# tensor writer so that its first write leaves a torn file, announces itself and stalls, which
# lets the parent kill it exactly there. UNCAD_FAULT_TRIM does the same to the rewrite of
# metrics.jsonl that a resumed run makes when it drops the steps the killed run never saved.
WORKER = """
import os, sys, time
from pathlib import Path
marker = os.environ.get("UNCAD_FAULT_MARKER")
if marker:
    from uncad import checkpoint as ck
    real_write = ck._write_tensors
    def torn_write(tensors, path):
        real_write(tensors, path)
        data = Path(path).read_bytes()
        Path(path).write_bytes(data[: len(data) // 2])
        Path(marker).write_text(str(path))
        time.sleep(120)
    ck._write_tensors = torn_write
trim = os.environ.get("UNCAD_FAULT_TRIM")
if trim:  # the resumed run's rewrite of metrics.jsonl: write half of it, announce, stall
    import pathlib
    real_write_text = pathlib.Path.write_text
    def torn_write_text(self, data, *args, **kwargs):
        if self.name.startswith("metrics.jsonl"):
            real_write_text(self, data[: len(data) // 2], *args, **kwargs)
            real_write_text(pathlib.Path(trim), str(self))
            time.sleep(120)
        return real_write_text(self, data, *args, **kwargs)
    pathlib.Path.write_text = torn_write_text
from uncad.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _config(root: Path, name: str) -> TrainConfig:
    return TrainConfig(
        name=name,
        out_dir=str(root / "runs"),
        seed=5,
        device="cpu",
        amp=False,
        threads=1,
        model=ModelSection(name=MODEL, anchors="fit"),
        data=DataSection(train=("procedural:1:0",), val="", batch_size=4, cache_dir=str(root / "cache")),
        optim=OptimSection(lr=2e-3, warmup_steps=2),
        schedule=ScheduleSection(max_steps=STEPS),
        checkpoint=CheckpointSection(every_steps=EVERY, keep_last=100, keep_best=0),
        log=LogSection(every_steps=1, tensorboard=False, progress=False),
    )


def _losses(run_dir: Path) -> dict[int, float]:
    """Logged training loss per step ({} before the first log line)."""
    log = run_dir / "metrics.jsonl"
    if not log.exists():
        return {}
    rows = []
    for line in log.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # the half-written last line of a killed process
            continue
    return {r["step"]: r["train/total"] for r in rows if "train/total" in r}


def _steps(run_dir: Path) -> list[int]:
    return [int(p.name[len(ck.STEP_PREFIX) :]) for p in ck.list_checkpoints(run_dir)]


def _all_loadable(run_dir: Path, tally) -> None:
    """Every checkpoint the run lists is complete: state, weights and optimizer tensors load."""
    for folder in ck.list_checkpoints(run_dir):
        state = ck.read_state(folder)
        ck.load_weights(create_model(MODEL), folder)
        ck.read_tensors(folder / ck.OPTIM_FILE)
        assert state["step"] % EVERY == 0
        tally["faults/checkpoint loads verified"] += 1


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run (in this process; it also fills the sample cache the killed
    runs read, so their start-up is short)."""
    root = tmp_path_factory.mktemp("faults")
    torch.set_num_threads(1)
    res = train(_config(root, "reference"))
    assert res.step == STEPS
    return root, _losses(res.run_dir), ck.read_tensors(ck.find_latest(res.run_dir) / ck.MODEL_FILE)


_STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def _no_stray_trainers():
    """A failing assertion between start and kill must not leave a stalled trainer behind."""
    yield
    for proc in _STARTED:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    _STARTED.clear()


def _start(cfg_path: Path, env_extra: dict | None = None) -> subprocess.Popen:
    env = dict(
        os.environ,
        OMP_NUM_THREADS="1",
        PYTHONPATH=os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")]),
        **(env_extra or {}),
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER, "train", str(cfg_path), "--resume"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    _STARTED.append(proc)
    return proc


def _wait(proc: subprocess.Popen, until, timeout: float = 90.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None and not until():
        time.sleep(0.01)


def test_kill_9_at_random_moments_then_resume_gives_the_uninterrupted_run(reference, tally):
    root, ref_losses, ref_weights = reference
    cfg = _config(root, "killed")
    cfg_path = root / "killed.yaml"
    dump_yaml(cfg, cfg_path)
    run = cfg.run_dir
    rng = np.random.default_rng(8)
    # Moments: during start-up (imports, sample cache, model build), right after a given step
    # was logged (plus a random delay, so some kills land inside a step), inside the resumed
    # run's rewrite of its loss log, and inside a checkpoint write (the torn-write hooks).
    plan = ["startup", "step", "trim", "write", "step", "step", "write", "step"]
    kills = 0
    for moment in plan:
        before = _steps(run)
        marker = root / f"marker-{kills}"
        hook = {"write": {"UNCAD_FAULT_MARKER": str(marker)}, "trim": {"UNCAD_FAULT_TRIM": str(marker)}}.get(moment)
        proc = _start(cfg_path, hook)
        if moment == "startup":
            time.sleep(float(rng.uniform(0.2, 1.5)))
        elif moment == "step":
            # beyond what any earlier (killed) process logged, so the kill lands in new work
            logged = max(_losses(run), default=0)
            # and past at least one more checkpoint, so the next process resumes (and trims its log)
            target = min(STEPS - 1, max(logged, max(before, default=0)) + int(rng.integers(EVERY + 1, 2 * EVERY + 1)))
            _wait(proc, lambda: max(_losses(run), default=0) >= target)
            time.sleep(float(rng.uniform(0.0, 0.15)))
        else:
            _wait(proc, marker.exists)
            assert marker.exists(), f"the run never reached the hooked {moment}"
        if proc.poll() is not None:  # finished (or failed) before the kill: nothing to test here
            assert proc.returncode == 0, proc.stderr.read()[-1500:]
            break
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
        kills += 1
        after = _steps(run)
        assert after[: len(before)] == before, "a complete checkpoint was lost"
        tally["faults/complete checkpoints lost"] += len(set(before) - set(after))  # 0, or the assert above fails
        _all_loadable(run, tally)
        # the logged curve up to the last complete checkpoint survives every kill
        assert set(range(1, max(after, default=0) + 1)) <= set(_losses(run)), "logged loss steps were lost"
        if moment == "write":
            torn = Path(marker.read_text())
            assert torn.parent.name.startswith(".tmp-") and torn.exists(), "the kill did not land inside the write"
            # the torn folder is not a checkpoint: the latest is still the previous complete one
            assert int(torn.parent.name.split("-")[2]) not in after
        tally["faults/kill-9 " + moment] += 1
    assert kills >= 5
    proc = _start(cfg_path)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-1500:]
    assert _steps(run)[-1] == STEPS and not list(run.glob(".tmp-*"))
    _all_loadable(run, tally)
    got = _losses(run)
    assert sorted(got) == list(range(1, STEPS + 1))  # the curve has every step once
    np.testing.assert_allclose([got[s] for s in range(1, STEPS + 1)], [ref_losses[s] for s in range(1, STEPS + 1)], rtol=1e-5)
    tally["faults/loss-curve steps equal to the uninterrupted run"] += STEPS
    weights = ck.read_tensors(ck.find_latest(run) / ck.MODEL_FILE)
    assert all(torch.allclose(weights[k], ref_weights[k], atol=1e-5) for k in ref_weights)


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_a_full_disk_during_a_checkpoint_write_keeps_the_previous_checkpoint(reference, monkeypatch, tally):
    root, ref_losses, _ = reference
    cfg = _config(root, "full-disk")
    first = train(cfg, stop_at_step=2 * EVERY)
    previous = ck.find_latest(first.run_dir)
    assert previous.name.endswith(f"{2 * EVERY:08d}")
    digest = _digest(previous)

    real_write = ck._write_tensors

    def enospc(tensors, path):  # half the bytes reach the disk, then it is full
        real_write(tensors, path)
        data = Path(path).read_bytes()
        Path(path).write_bytes(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(ck, "_write_tensors", enospc)
    with pytest.raises(OSError) as exc:
        train(cfg, resume=True)
    assert exc.value.errno == errno.ENOSPC
    monkeypatch.setattr(ck, "_write_tensors", real_write)
    # the previous checkpoint is byte-for-byte intact and still the latest; no torn folder is left
    assert ck.find_latest(first.run_dir) == previous and _digest(previous) == digest
    assert not list(first.run_dir.glob(".tmp-*"))
    _all_loadable(first.run_dir, tally)
    done = train(cfg, resume=True)  # space freed: the run picks up from the intact checkpoint
    assert done.step == STEPS
    got = _losses(done.run_dir)
    np.testing.assert_allclose([got[s] for s in range(1, STEPS + 1)], [ref_losses[s] for s in range(1, STEPS + 1)], rtol=1e-5)
    tally["faults/loss-curve steps equal to the uninterrupted run"] += STEPS
    tally["faults/full-disk write"] += 1


def test_a_checkpoint_damaged_after_the_fact_is_refused_and_older_ones_load(reference, tally):
    """Bit rot or a partial copy of the newest checkpoint: loading refuses it with a clear
    error rather than loading garbage, and the older checkpoints stay usable."""
    root, _, _ = reference
    cfg = replace(_config(root, "damaged"), schedule=ScheduleSection(max_steps=2 * EVERY))
    res = train(cfg)
    newest = ck.find_latest(res.run_dir)
    (newest / ck.MODEL_FILE).write_bytes((newest / ck.MODEL_FILE).read_bytes()[:100])
    with pytest.raises(ck.CheckpointError, match="truncated"):
        ck.load_weights(create_model(MODEL), newest)
    ck.load_weights(create_model(MODEL), ck.list_checkpoints(res.run_dir)[0])
    tally["faults/damaged checkpoint"] += 1
