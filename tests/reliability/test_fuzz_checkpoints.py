"""Fuzzing checkpoint folders from strangers: ``state.json`` with any value in any record and
safetensors files with bytes flipped or cut. Allowed outcomes: the checkpoint loads (and then
restores the exact weights) or one :class:`uncad.errors.CheckpointError` line; never another
exception.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from uncad import checkpoint as ck
from uncad.errors import CheckpointError

from ._fuzz import fuzz

HOSTILE = [None, "x", 3, -1, 2.5, 1e308, True, [], [1, "a"], {}, {"a": {"b": None}}, {"tensor": "missing.key"}]


def _net() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))


def _opt(net):
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[Path, dict, dict]:
    net = _net()
    opt, sched = _opt(net)
    net(torch.ones(2, 3)).sum().backward()
    opt.step()
    sched.step()
    folder = ck.save_checkpoint(
        tmp_path_factory.mktemp("ck") / "run" / "step-00000007",
        net,
        ck.ModelIdentity("seq", "Sequential", {}),
        step=7,
        epoch=1,
        metrics={"val/l2": 1.5},
        optimizer=opt,
        scheduler=sched,
    )
    state = json.loads((folder / ck.STATE_FILE).read_text())
    return folder, state, {k: v.clone() for k, v in net.state_dict().items()}


def _paths(d, prefix=()):
    for k, v in d.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for i, item in enumerate(v[:2]):
                yield from _paths(item, prefix + (k, i))


def _has(container, key) -> bool:
    if isinstance(container, dict):
        return key in container
    return isinstance(container, list) and isinstance(key, int) and key < len(container)


@st.composite
def mutated_state(draw, base: dict):
    state = copy.deepcopy(base)
    paths = sorted(_paths(base), key=str)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        parent = state
        for k in path[:-1]:  # earlier mutations may have replaced a parent: then skip
            parent = parent[k] if _has(parent, k) else None
        if not _has(parent, path[-1]):
            continue
        if isinstance(parent, dict) and draw(st.booleans()):
            del parent[path[-1]]
        else:
            parent[path[-1]] = copy.deepcopy(draw(st.sampled_from(HOSTILE)))
    return state


@given(data=st.data())
@fuzz()
def test_mutated_state_json_loads_or_refuses(saved, tmp_path_factory, data, tally):
    tally["fuzz/checkpoint-state-json"] += 1
    folder, base, weights = saved
    state = data.draw(mutated_state(base))
    work = tmp_path_factory.mktemp("m") / "run"
    shutil.copytree(folder.parent, work)
    target = work / folder.name
    (target / ck.STATE_FILE).write_text(json.dumps(state))
    net = _net()
    try:
        ck.load_weights(net, target)
    except CheckpointError as exc:
        assert "\n" not in str(exc)
    else:
        assert all(torch.equal(net.state_dict()[k], weights[k]) for k in weights)
    opt, sched = _opt(net)
    try:
        ck.load_training_state(target, opt, sched)
    except CheckpointError as exc:
        assert "\n" not in str(exc)
    # the run-level helpers never crash on it either
    assert ck.find_latest(work) in (target, None)
    ck.best_checkpoint(work)


@given(
    cuts=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=6),
    cut=st.floats(0, 1),
    which=st.sampled_from([ck.MODEL_FILE, ck.OPTIM_FILE]),
)
@fuzz()
def test_bit_flipped_or_cut_safetensors_load_or_refuse(saved, tmp_path_factory, cuts, cut, which, tally):
    tally["fuzz/checkpoint-safetensors"] += 1
    folder, _, _ = saved
    work = tmp_path_factory.mktemp("b") / folder.name
    shutil.copytree(folder, work)
    data = bytearray((work / which).read_bytes())
    for where, byte in cuts:
        data[int(where * (len(data) - 1))] = byte
    if cut < 0.3:
        data = data[: int(len(data) * cut / 0.3)]
    (work / which).write_bytes(bytes(data))
    net = _net()
    try:
        ck.load_weights(net, work)
        ck.load_training_state(work, *_opt(net))
    except CheckpointError as exc:
        assert "\n" not in str(exc)
