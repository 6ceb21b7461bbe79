"""A run folder holds one run, one trainer at a time, and no kill hides a checkpoint.

* ``checkpoint.keep_last`` < 1 is refused (it deleted every checkpoint);
* training into a folder that holds a run needs ``--resume`` (continue it) or ``--overwrite``
  (only the new run is left); without either it is refused and nothing is touched;
* a second trainer on a folder is refused while the first runs; a killed one's lock is taken over;
* a bit-rotted ``state.json`` of an older checkpoint does not stop later saves;
* a kill between the two renames of a checkpoint swap is recovered on the next start;
* a model of repeated and concurrent runs (Hypothesis) keeps these invariants over any sequence.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from uncad import checkpoint as ck
from uncad.cli import main
from uncad.errors import CheckpointError, ConfigError
from uncad.train import CheckpointSection, TrainConfig, train

from ._fuzz import fuzz

TESTS = Path(__file__).resolve().parents[1]
SRC = TESTS.parent / "src"


@pytest.fixture(autouse=True)
def _tests_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))


def _cfg(tmp_path: Path, **kw) -> TrainConfig:
    from test_train import tiny_config

    return tiny_config(tmp_path, **kw)


def _steps(run_dir: Path) -> list[int]:
    return [json.loads((p / ck.STATE_FILE).read_text())["step"] for p in ck.list_checkpoints(run_dir)]


def _logged(run_dir: Path) -> list[int]:
    return [json.loads(x)["step"] for x in (run_dir / "metrics.jsonl").read_text().splitlines() if "train/total" in x]


def _cli(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code
    return rc, out.getvalue() + err.getvalue()


@pytest.mark.parametrize("keep_last", [0, -1, -100])
def test_keep_last_below_one_is_refused(tmp_path, keep_last, tally):
    with pytest.raises(ConfigError, match="checkpoint.keep_last: expected an integer >= 1"):
        _cfg(tmp_path, checkpoint=CheckpointSection(every_steps=4, keep_last=keep_last))
    with pytest.raises(CheckpointError, match="keep_last"):
        ck.CheckpointManager(tmp_path / "r", keep_last, 1, "val/l2", "min")
    cfg = tmp_path / "c.yaml"
    cfg.write_text("name: r\nout_dir: " + str(tmp_path) + "\n")
    rc, text = _cli(["train", str(cfg), f"checkpoint.keep_last={keep_last}"])
    assert rc == 2 and "keep_last" in text and "Traceback" not in text and len(text.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()
    tally["runs/keep_last refused"] += 1


def test_rerun_without_resume_is_refused_and_overwrite_leaves_only_the_new_run(tmp_path, tally):
    first = train(_cfg(tmp_path))  # 18 steps, checkpoints at 4..18
    before = {p.name: (p / ck.STATE_FILE).read_bytes() for p in ck.list_checkpoints(first.run_dir)}
    # the README workflow: the same config again with another learning rate
    second = _cfg(tmp_path, schedule=replace(_cfg(tmp_path).schedule, epochs=1))
    with pytest.raises(ConfigError, match="already holds a run .* pass --resume to continue it or --overwrite") as info:
        train(second)
    assert "\n" not in str(info.value)
    assert {p.name: (p / ck.STATE_FILE).read_bytes() for p in ck.list_checkpoints(first.run_dir)} == before  # untouched
    with pytest.raises(ConfigError, match="at most one"):
        train(second, resume=True, overwrite=True)
    res = train(second, overwrite=True)  # 6 steps: checkpoints 4 and 6 only, the log of this run only
    assert res.step == 6 and _steps(res.run_dir) == [4, 6] and _logged(res.run_dir) == list(range(1, 7))
    assert res.last_checkpoint.is_dir() and not (res.run_dir / ck.LOCK_FILE).exists()
    # --resume continues the run that is there now: the new one, already finished
    again = train(second, resume=True)
    assert again.step == 6 and _steps(res.run_dir) == [4, 6]
    tally["runs/rerun refused, overwrite, resume"] += 1


def test_a_second_trainer_on_the_same_folder_is_refused(tmp_path, tally):
    cfg = _cfg(tmp_path)
    with ck.RunLock(cfg.run_dir):  # another trainer holds the folder
        with pytest.raises(CheckpointError, match=rf"another trainer \(PID {os.getpid()}\) is using this run folder"):
            train(cfg)
    assert ck.list_checkpoints(cfg.run_dir) == []
    # a lock left by a killed trainer (its PID in the file, no lock held) is taken over
    (cfg.run_dir / ck.LOCK_FILE).write_text("999999999\n")
    res = train(cfg)
    assert res.step == 18 and not (cfg.run_dir / ck.LOCK_FILE).exists()
    tally["runs/second trainer refused, stale lock taken over"] += 1


def test_two_trainers_started_together_one_runs_one_is_refused(tmp_path, tally):
    """The issue's case: two ``uncad train`` processes on one folder both exited 0 and one run's
    checkpoints and log were gone. Now one trains, the other exits 2 with one line."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        textwrap.dedent(f"""
        name: run
        out_dir: {tmp_path}
        seed: 3
        device: cpu
        threads: 1
        model: {{name: "test_train:make_tiny", overrides: {{width: 8}}, allow_custom: true}}
        data: {{train: ["py:test_train:tiny_samples"], val: "py:test_train:tiny_val", batch_size: 8}}
        schedule: {{epochs: 3}}
        checkpoint: {{every_steps: 4, keep_last: 2, keep_best: 1, metric: val/l2}}
        log: {{every_steps: 1, tensorboard: false, progress: false}}
    """)
    )
    env = {**os.environ, "PYTHONPATH": f"{SRC}{os.pathsep}{TESTS}", "OMP_NUM_THREADS": "1"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "uncad.cli", "train", str(cfg)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=240) for p in procs]
    codes = sorted(p.returncode for p in procs)
    text = "".join(o + e for o, e in outs)
    assert codes == [0, 2], text
    assert "Traceback" not in text and ("another trainer" in text or "already holds a run" in text)
    run = tmp_path / "run"
    assert _logged(run) == list(range(1, 19)) and _steps(run)[-1] == 18
    tally["runs/two trainers started together"] += 1


def _net() -> torch.nn.Module:
    return torch.nn.Linear(3, 2)


IDENT = ck.ModelIdentity("lin", "Linear", {})


ROTS = [
    b"\x00\xff garbage",
    b'{"format": "uncad-checkpoint/1", "metrics": [',
    b'{"metrics": {"val/l2": 1e999}}',
    b"[" * 100_000,
    b'{"metrics": {"val/l2": 123456789012345678901234567890}}',
    b'{"metrics": "x"}',
    b"",
]


@pytest.mark.parametrize("rot", ROTS, ids=lambda r: r[:20].decode("latin1"))
def test_a_bit_rotted_older_state_json_does_not_stop_later_saves(tmp_path, rot, tally):
    m = ck.CheckpointManager(tmp_path, 2, 1, "val/l2", "min")
    for step, l2 in ((1, 0.5), (2, 0.9), (3, 0.8)):
        m.save(_net(), IDENT, step=step, epoch=0, metrics={"val/l2": l2})
    assert _steps(tmp_path) == [1, 2, 3]  # 1 is the best
    (tmp_path / "step-00000001" / ck.STATE_FILE).write_bytes(rot)
    m.save(_net(), IDENT, step=4, epoch=0, metrics={"val/l2": 0.7})
    m.save(_net(), IDENT, step=5, epoch=0, metrics={"val/l2": 0.6})
    assert ck.best_checkpoint(tmp_path).name == "step-00000005"
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["step-00000004", "step-00000005"]  # the rotted one is not "best"
    tally["runs/bit-rotted state.json survived"] += 1


_KILL_BETWEEN_RENAMES = """
import os, signal, sys, pathlib, torch
from uncad import checkpoint as ck
real = pathlib.Path.rename
def rename(self, target):
    out = real(self, target)
    if pathlib.Path(target).name.startswith(".old-"):
        os.kill(os.getpid(), signal.SIGKILL)   # between the two renames of the swap
    return out
pathlib.Path.rename = rename
torch.manual_seed(1)
ck.save_checkpoint(sys.argv[1], torch.nn.Linear(3, 2), ck.ModelIdentity("lin", "Linear", {}), step=4, epoch=1, metrics={"v": 2.0})
"""


def test_a_kill_between_the_renames_of_a_swap_is_recovered(tmp_path, tally):
    run = tmp_path / "run"
    torch.manual_seed(0)
    ck.save_checkpoint(run / "step-00000004", _net(), IDENT, step=4, epoch=0, metrics={"v": 1.0})
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-c", _KILL_BETWEEN_RENAMES, str(run / "step-00000004")], env=env, capture_output=True, timeout=120
    )
    assert proc.returncode == -9
    assert not (run / "step-00000004").exists() and list(run.glob(".old-step-00000004-*")) and list(run.glob(".tmp-step-00000004-*"))
    assert ck.find_latest(run) is None  # hidden, as the issue found
    cfg = _cfg(tmp_path, checkpoint=CheckpointSection(every_steps=4, keep_last=2, keep_best=1, metric="v"))
    with ck.RunLock(run):
        assert ck.recover_run(run)[0].startswith("restored step-00000004 from .tmp-")
    assert ck.find_latest(run).name == "step-00000004" and ck.read_state(run)["metrics"] == {"v": 2.0}  # the new one
    assert not list(run.glob(".old-*")) and not list(run.glob(".tmp-*"))
    # only the old folder left (the new one lost): the old one comes back
    old = run / ".old-step-00000004-77"
    (run / "step-00000004").rename(old)
    ck.CheckpointManager(run, 2, 1, "v", "min")  # every trainer start recovers
    assert ck.find_latest(run).name == "step-00000004" and not old.exists()
    del cfg
    tally["runs/kill between swap renames recovered"] += 2


# ----------------------------------------------------------------------------------------------
# A model of repeated and concurrent runs
# ----------------------------------------------------------------------------------------------

OPS = st.one_of(
    st.tuples(st.just("save"), st.sampled_from([0.1, 0.5, 2.0, float("nan"), float("inf"), None])),
    st.tuples(st.just("rot"), st.integers(0, 10)),
    st.tuples(st.just("half-swap"), st.booleans()),
    st.tuples(st.just("torn-tmp"), st.just(None)),
    st.tuples(st.just("restart"), st.just(None)),
    st.tuples(st.just("second-trainer"), st.just(None)),
    st.tuples(st.just("rerun"), st.sampled_from(["refuse", "overwrite", "resume"])),
)


@given(ops=st.lists(OPS, min_size=1, max_size=14), keep_last=st.integers(1, 3), keep_best=st.integers(0, 2))
@fuzz(0.7)
def test_model_of_repeated_and_concurrent_runs(tmp_path_factory, ops, keep_last, keep_best, tally):
    tally["fuzz/run-folder-manager"] += 1
    run = tmp_path_factory.mktemp("rf") / "run"
    lock = ck.RunLock(run).acquire()
    mgr = ck.CheckpointManager(run, keep_last, keep_best, "v", "min")
    step, saved, hidden = 0, set(), set()  # saved: complete checkpoints that must not vanish unless pruned
    try:
        for op, arg in ops:
            if op == "save":
                step += 1
                mgr.save(_net(), IDENT, step=step, epoch=0, metrics={} if arg is None else {"v": arg})
                assert _steps(run)[-1] == step and len(ck.list_checkpoints(run)) <= keep_last + keep_best
                saved = {int(p.name[5:]) for p in ck.list_checkpoints(run)} | hidden
            elif op == "rot" and saved - hidden:
                victim = sorted(saved - hidden)[arg % len(saved - hidden)]
                (run / f"step-{victim:08d}" / ck.STATE_FILE).write_bytes(b"\x00rot")
                saved.discard(victim)  # now incomplete as data: may be pruned, never crashes anything
            elif op == "half-swap" and saved - hidden:
                hidden.add(max(saved - hidden))
                name = f"step-{max(hidden):08d}"
                (run / name).rename(run / f".old-{name}-4242")
                if arg:  # the new copy was written before the kill
                    shutil.copytree(run / f".old-{name}-4242", run / f".tmp-{name}-4242")
            elif op == "torn-tmp":
                (run / f".tmp-step-{step + 1:08d}-99").mkdir(exist_ok=True)
            elif op == "restart":  # the trainer dies and a new one starts on the folder
                lock.release()
                lock = ck.RunLock(run).acquire()
                ck.recover_run(run)
                mgr = ck.CheckpointManager(run, keep_last, keep_best, "v", "min")
                assert not list(run.glob(".old-*")) and not list(run.glob(".tmp-*"))
                assert saved <= {int(p.name[5:]) for p in ck.list_checkpoints(run)}  # nothing hidden or lost
                hidden = set()
            elif op == "second-trainer":
                with pytest.raises(CheckpointError, match="another trainer"):
                    ck.RunLock(run).acquire()
            elif op == "rerun":
                lock.release()
                lock = ck.RunLock(run).acquire()
                ck.recover_run(run)
                hidden = set()
                held = ck.run_in_folder(run)
                if arg == "overwrite":
                    ck.clear_run(run)
                    step, saved, hidden = 0, set(), set()
                    assert ck.run_in_folder(run) is None and ck.list_checkpoints(run) == []
                elif arg == "refuse":
                    assert (held is not None) == bool(list(run.glob("step-*")))
                mgr = ck.CheckpointManager(run, keep_last, keep_best, "v", "min")
            # the run-level readers never crash on what the folder holds
            ck.find_latest(run)
            ck.best_checkpoint(run)
    finally:
        lock.release()
