"""Checkpoint safety: round trips, and one-line CheckpointErrors for every bad file.

Pickles are crafted so that unpickling them would create a marker file: the marker must never
appear, which proves the file was refused by its bytes, not after loading it.
"""

from __future__ import annotations

import os
import pickle
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

from uncad import checkpoint as ck
from uncad.errors import CheckpointError

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_train import TinyPlanner  # noqa: E402


def _ident(m, name="tiny"):
    return ck.model_identity(m, name, {})


def _trained_optimizer(model):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5**s)
    for _ in range(2):
        opt.zero_grad()
        sum(p.square().sum() for p in model.parameters()).backward()
        opt.step()
        sched.step()
    return opt, sched


def test_round_trip_restores_weights_optimizer_scheduler_and_rng(tmp_path):
    torch.manual_seed(0)
    m = TinyPlanner()
    opt, sched = _trained_optimizer(m)
    folder = ck.save_checkpoint(
        tmp_path / "c", m, _ident(m), step=7, epoch=1, metrics={"val/l2": 1.5}, config={"a": 1}, optimizer=opt, scheduler=sched
    )
    after_save = torch.rand(3)  # what the RNG yields next after the save point
    m2 = TinyPlanner()
    opt2 = torch.optim.AdamW(m2.parameters(), lr=1e-2)
    sched2 = torch.optim.lr_scheduler.LambdaLR(opt2, lambda s: 0.5**s)
    ck.load_weights(m2, folder)
    state = ck.load_training_state(folder, opt2, sched2)
    assert state["step"] == 7 and state["metrics"] == {"val/l2": 1.5} and state["config"] == {"a": 1}
    assert torch.equal(torch.rand(3), after_save)
    for k, v in m.state_dict().items():
        assert torch.equal(v, m2.state_dict()[k])
    s1, s2 = opt.state_dict(), opt2.state_dict()
    for i in s1["state"]:
        for k in s1["state"][i]:
            assert torch.equal(s1["state"][i][k], s2["state"][i][k])
    assert sched2.get_last_lr() == sched.get_last_lr() and sched2.last_epoch == 2
    assert not any(p.suffix in (".pt", ".pth", ".pkl") for p in folder.iterdir())


class _Boom:
    """Unpickling this writes a marker file (what a malicious checkpoint could do)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("how", ["torch_save", "raw_pickle", "renamed_safetensors"])
def test_pickled_checkpoints_are_refused_without_unpickling(tmp_path, how):
    marker = tmp_path / "UNPICKLED"
    payload = {"w": _Boom(str(marker))}
    folder = tmp_path / "c"
    folder.mkdir()
    if how == "torch_save":
        target = folder / "model.pt"
        torch.save(payload, target)
    elif how == "raw_pickle":
        target = folder / "weights.pkl"
        target.write_bytes(pickle.dumps(payload, protocol=4))
    else:  # a pickle under the safetensors name, beside a valid state.json
        m = TinyPlanner()
        ck.save_checkpoint(folder, m, _ident(m), step=1, epoch=0)
        target = folder / ck.MODEL_FILE
        target.write_bytes(pickle.dumps(payload, protocol=4))
    for arg in (target, folder):
        with pytest.raises(CheckpointError) as err:
            ck.load_weights(TinyPlanner(), arg)
        msg = str(err.value)
        assert "\n" not in msg and "pickle" in msg and str(folder) in msg
    assert not marker.exists()


@pytest.mark.parametrize("header_len", [0x80, 0x180, 0x5480])
def test_safetensors_whose_header_length_starts_with_the_pickle_marker_loads(tmp_path, header_len):
    # The first byte of a safetensors file is the low byte of its header length; 0x80 is also
    # pickle's PROTO opcode. A shipped training checkpoint (header 0x5480) was once refused as a
    # pickle. Built by hand: the header padded with spaces (the format allows it) to that length.
    import json
    import struct

    head = json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}).encode()
    head = head + b" " * (header_len - len(head))
    f = tmp_path / "m.safetensors"
    f.write_bytes(struct.pack("<Q", header_len) + head + struct.pack("<2f", 1.5, -2.0))
    assert f.read_bytes()[:1] == b"\x80"
    assert ck.read_header(f) == {"w": ("F32", (2,))}
    assert torch.equal(ck.read_tensors(f)["w"], torch.tensor([1.5, -2.0]))


def test_truncated_and_corrupt_files_give_one_line_errors(tmp_path):
    m = TinyPlanner()
    folder = ck.save_checkpoint(tmp_path / "c", m, _ident(m), step=1, epoch=0, optimizer=_trained_optimizer(m)[0])
    model_file = folder / ck.MODEL_FILE
    good = model_file.read_bytes()
    cases = {
        "truncated": good[: len(good) // 2],
        "truncated header": good[:5],
        "garbage": os.urandom(len(good)),
        "bad header json": good[:8] + b"{not json" + good[17:],
    }
    for name, data in cases.items():
        model_file.write_bytes(data)
        with pytest.raises(CheckpointError) as err:
            ck.load_weights(TinyPlanner(), folder)
        msg = str(err.value)
        assert "\n" not in msg and str(model_file) in msg, name
    model_file.write_bytes(good)
    (folder / ck.STATE_FILE).write_text('{"format": "uncad-checkpoint/1", "st')
    with pytest.raises(CheckpointError, match="state.json: corrupt or truncated JSON"):
        ck.load_weights(TinyPlanner(), folder)
    with pytest.raises(CheckpointError, match="not found"):
        ck.load_weights(TinyPlanner(), tmp_path / "missing")


def test_wrong_family_and_wrong_shape_are_named(tmp_path):
    m = TinyPlanner(width=8)
    folder = ck.save_checkpoint(tmp_path / "c", m, _ident(m), step=1, epoch=0)

    class Other(TinyPlanner):
        family = "vad"

    with pytest.raises(CheckpointError, match=r"model.family: expected 'vad' .* got 'tiny'"):
        ck.load_weights(Other(width=8), folder)
    with pytest.raises(CheckpointError, match=r"conv.0.weight: expected shape \(16, 2, 3, 3\), got \(8, 2, 3, 3\)"):
        ck.load_weights(TinyPlanner(width=16), folder)

    class Extra(TinyPlanner):
        def __init__(self):
            super().__init__(width=8)
            self.extra = nn.Linear(2, 2)

    with pytest.raises(CheckpointError, match="missing"):
        ck.load_weights(Extra(), folder)


def test_inference_checkpoint_cannot_resume_and_manager_keeps_last_and_best(tmp_path):
    m = TinyPlanner()
    folder = ck.save_checkpoint(tmp_path / "inf", m, _ident(m), step=3, epoch=0)
    with pytest.raises(CheckpointError, match="inference-only"):
        ck.load_training_state(folder, torch.optim.AdamW(m.parameters()))
    mgr = ck.CheckpointManager(tmp_path / "run", keep_last=2, keep_best=1, metric="val/l2", mode="min")
    for step, l2 in [(1, 3.0), (2, 1.0), (3, 2.0), (4, 2.5), (5, 4.0)]:
        mgr.save(m, _ident(m), step=step, epoch=0, metrics={"val/l2": l2})
    names = [p.name for p in ck.list_checkpoints(tmp_path / "run")]
    assert names == ["step-00000002", "step-00000004", "step-00000005"]
    assert ck.best_checkpoint(tmp_path / "run").name == "step-00000002"
    assert ck.find_latest(tmp_path / "run").name == "step-00000005"
    assert ck.resolve(tmp_path / "run").name == "step-00000002"  # a run folder means its best
    (tmp_path / "run" / ".tmp-step-00000009-1").mkdir()  # left by a killed writer
    assert ck.find_latest(tmp_path / "run").name == "step-00000005"  # never taken for a checkpoint
    ck.CheckpointManager(tmp_path / "run", keep_last=2, keep_best=1, metric="val/l2", mode="min")
    assert not list((tmp_path / "run").glob(".tmp-*"))  # a restarted run clears it
    mgr2 = ck.CheckpointManager(tmp_path / "run2", keep_last=1, keep_best=0, metric="val/l2", mode="max")
    mgr2.save(m, _ident(m), step=1, epoch=0)
    mgr2.save(m, _ident(m), step=1, epoch=0)  # re-saving a step replaces it whole
    assert [p.name for p in ck.list_checkpoints(tmp_path / "run2")] == ["step-00000001"]


def test_run_label_names_checkpoints_with_overrides_by_their_run():
    run_label = ck.run_label
    assert run_label({"model": {"name": "vad_small", "overrides": {"mue": True}}, "config": {"name": "vad_mue_seed0"}}) == "vad_mue"
    assert run_label({"model": {"name": "vad_base", "overrides": {}}, "config": {"name": "vad_base_seed3"}}) == "vad_base"
    assert run_label({"model": {"name": "vad_small", "overrides": {"mue": True}}}) == "vad_small"  # no run name recorded
    assert run_label({"model": {"name": "vad_small", "overrides": {"mue": True}}, "config": {"name": "my_run"}}) == "my_run"


def test_state_json_records_the_model_once_and_old_files_with_model_config_still_load(tmp_path):
    """The model identity is the ``model`` record (and the run's ``config.model``); the unread
    ``model_config`` copy is no longer written, and files that have it (the shipped checkpoints)
    still load (issue 14)."""
    import json

    from uncad.model.registry import create_model

    torch.manual_seed(0)
    m = create_model("vad_base_tiny")
    folder = ck.save_checkpoint(tmp_path / "new", m, ck.model_identity(m, "vad_base_tiny", {"mue": False}), step=0, epoch=0)
    state = json.loads((folder / ck.STATE_FILE).read_text())
    assert "model_config" not in state and state["model"] == {"name": "vad_base_tiny", "family": "vad", "overrides": {"mue": False}}
    state["model_config"] = {"family": "vad", "dim": 32, "anything": "ignored"}  # as files written before
    (folder / ck.STATE_FILE).write_text(json.dumps(state))
    loaded, st = ck.load_registered_model(folder)
    assert st["model"]["name"] == "vad_base_tiny"
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), m.state_dict().values()))


def test_rewrite_checkpoint_merges_the_records_of_earlier_fits():
    """A post-hoc fit (calibrate, refit-motion) rewrites a checkpoint through one helper: its
    overrides and extra record join those already there (a later fit keeps an earlier fit's
    record), step, config and weights stay, and --out leaves the source as it was."""
    import tempfile

    from uncad.model.registry import create_model

    with tempfile.TemporaryDirectory() as tmp:
        m = create_model("vad_uncad_tiny")
        ident = ck.model_identity(m, m.name, {})
        src = ck.save_checkpoint(Path(tmp) / "c", m, ident, step=5, epoch=1, config={"seed": 3}, extra={"b_calibration": {"scale": 1}})
        model, state = ck.load_registered_model(src)
        before = ck.read_state(src)
        dest = ck.rewrite_checkpoint(
            src, model, state, dest=Path(tmp) / "d", overrides={"motion_zero_mode": True}, extra={"motion_refit": {"n": 2}}
        )
        after = ck.read_state(dest)
        assert after["extra"] == {"b_calibration": {"scale": 1}, "motion_refit": {"n": 2}}
        assert after["model"]["overrides"] == {**before["model"]["overrides"], "motion_zero_mode": True}
        assert after["step"] == 5 and after["epoch"] == 1 and after["config"] == {"seed": 3}
        assert (dest / ck.MODEL_FILE).read_bytes() == (src / ck.MODEL_FILE).read_bytes()
        assert ck.read_state(src) == before


def test_set_eval_switch_rewrites_the_record_and_leaves_the_weights():
    import json
    import tempfile

    from uncad.errors import ConfigError
    from uncad.model.registry import create_model

    with tempfile.TemporaryDirectory() as tmp:
        m = create_model("sparsedrive_base_tiny", agent_velocity=True)
        ident = ck.model_identity(m, m.name, {"agent_velocity": True})
        folder = ck.save_checkpoint(Path(tmp) / "c", m, ident, step=2, epoch=0, config={"model": {"overrides": {"agent_velocity": True}}})
        weights = (folder / ck.MODEL_FILE).read_bytes()
        ck.set_eval_switch(folder, "agent_velocity_from_raster", True)
        state = json.loads((folder / ck.STATE_FILE).read_text())
        assert state["model"]["overrides"] == {"agent_velocity": True, "agent_velocity_from_raster": True}
        assert state["config"]["model"]["overrides"] == {"agent_velocity": True, "agent_velocity_from_raster": True}
        assert state["step"] == 2 and (folder / ck.MODEL_FILE).read_bytes() == weights
        model, _ = ck.load_registered_model(folder)
        assert model.config.agent_velocity_from_raster is True
        bad = (("mue", True), ("agent_velocity_from_raster", "yes"), ("agent_score_fusion", True), ("agent_score_fusion", "mean"))
        for key, value in bad:  # not eval-only / not a bool / not a rule name / an unknown rule
            with pytest.raises(ConfigError, match=key):
                ck.set_eval_switch(folder, key, value)
        assert json.loads((folder / ck.STATE_FILE).read_text()) == state  # a refused switch writes nothing


def test_several_eval_switches_are_set_together_in_any_order_or_not_at_all():
    """``set_eval_switches`` checks every switch before writing and applies them together, so a
    switch that needs another (the restore needs the keep) may come first; a bad value anywhere
    leaves the folder as it was."""
    import json
    import tempfile

    from uncad.errors import ConfigError
    from uncad.model.registry import create_model

    kw = {"agent_query_init": "dense", "agent_reader_proposals_eval": True}
    with tempfile.TemporaryDirectory() as tmp:
        m = create_model("vad_base_tiny", **kw)
        folder = ck.save_checkpoint(
            Path(tmp) / "c", m, ck.model_identity(m, m.name, kw), step=1, epoch=0, config={"model": {"overrides": kw}}
        )
        before = (folder / ck.STATE_FILE).read_text()
        with pytest.raises(ConfigError, match="agent_reader_dedup"):
            ck.set_eval_switches(folder, {"agent_reader_restore": True, "agent_reader_keep": True, "agent_reader_dedup": "yes"})
        assert (folder / ck.STATE_FILE).read_text() == before
        ck.set_eval_switches(folder, {"agent_reader_restore": True, "agent_reader_keep": True})
        state = json.loads((folder / ck.STATE_FILE).read_text())
        assert state["model"]["overrides"] == {**kw, "agent_reader_restore": True, "agent_reader_keep": True}
        model, _ = ck.load_registered_model(folder)
        assert model.config.agent_reader_restore and model.config.agent_reader_keep
