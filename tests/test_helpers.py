"""The one home of each cross-cutting helper (issue 14): atomic writes, quaternion yaw, the
perception preset names."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from uncad.geometry import quaternion_yaw
from uncad.safe_io import atomic_write
from uncad.sim.perception import PRESETS


def test_atomic_write_replaces_whole_or_not_at_all(tmp_path):
    path = tmp_path / "f.json"
    atomic_write(path, lambda tmp: tmp.write_text("one"))
    assert path.read_text() == "one"

    def broken(tmp):
        tmp.write_text("half")
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write(path, broken)
    assert path.read_text() == "one" and sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]
    atomic_write(path, lambda tmp: tmp.write_text("two"), tmp_path / "f.json.tmp")  # a caller's temporary name
    assert path.read_text() == "two" and sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]


def test_quaternion_yaw_is_the_one_of_both_importers():
    from uncad.data import av2, nuscenes

    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    yaw = quaternion_yaw(*q.T)
    assert av2.quaternion_yaw is quaternion_yaw
    assert [nuscenes.quaternion_yaw(x) for x in q] == pytest.approx(yaw, abs=1e-12)
    assert quaternion_yaw(np.cos(0.3), 0.0, 0.0, np.sin(0.3)) == pytest.approx(0.6)


def test_every_perception_flag_offers_the_presets():
    from uncad.cli import build_parser

    choices = []

    def walk(parser: argparse.ArgumentParser, where: str) -> None:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    walk(sub, f"{where} {name}")
            elif action.dest in ("perception", "preset") and action.choices:
                choices.append((where, tuple(action.choices)))

    walk(build_parser(), "uncad")
    assert len(choices) >= 5, choices
    assert all(tuple(c for c in cs if c) == tuple(PRESETS) for _, cs in choices), choices
