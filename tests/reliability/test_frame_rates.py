"""Logs at another rate than 10 Hz are refused, not read as 10 Hz (where "1 s of history" would
span 5 s): ScenarioNet scenarios whose timestamps are 0.5 s apart or whose sample_rate says so,
AV2 logs with half their sweeps. uncad does not resample; the error says so."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pytest

from uncad.data.base import load_scene
from uncad.errors import DataError

TESTS = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _tests_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))


@pytest.mark.parametrize(
    "ts",
    [np.arange(4) * 0.5, np.arange(4) * 0.05, np.array([0.0, 0.1, 0.2, 0.9]), np.array([0.0, 0.1, 0.3, 0.4])],
    ids=["2 Hz", "20 Hz", "a 0.7 s gap", "one dropped frame"],
)
def test_scenarionet_timestamps_not_at_10_hz_are_refused(tmp_path, ts, tally):
    from test_importers import _description

    sd = _description({})
    sd["metadata"]["ts"] = ts
    path = tmp_path / "s.pkl"
    path.write_bytes(pickle.dumps(sd, protocol=4))
    with pytest.raises(DataError, match=r"metadata.ts: expected frames 0.1 s apart .*does not resample") as info:
        load_scene(path)
    assert "\n" not in str(info.value)
    tally["hostile/frame rate"] += 1


def test_scenarionet_sample_rate_is_checked_too(tmp_path):
    from test_importers import _description

    sd = _description({})
    del sd["metadata"]["ts"]
    sd["metadata"]["sample_rate"] = 0.5
    path = tmp_path / "s.pkl"
    path.write_bytes(pickle.dumps(sd, protocol=4))
    with pytest.raises(DataError, match="metadata.sample_rate: expected frames 0.1 s apart"):
        load_scene(path)
    sd["metadata"]["sample_rate"] = 0.1
    path.write_bytes(pickle.dumps(sd, protocol=4))
    assert load_scene(path).num_frames == 4


def test_av2_log_with_half_its_sweeps_is_refused(tmp_path, tally):
    from test_importers import write_av2_log

    log = write_av2_log(tmp_path)
    assert load_scene(log).num_frames == 5
    ann = feather.read_table(log / "annotations.feather")
    sweeps = np.unique(ann.column("timestamp_ns").to_numpy())
    keep = np.isin(ann.column("timestamp_ns").to_numpy(), sweeps[::2])
    feather.write_feather(ann.filter(keep), log / "annotations.feather")
    with pytest.raises(DataError, match=r"annotations.feather: timestamp_ns: expected frames 0.1 s apart .* median 0.2 s") as info:
        load_scene(log)
    assert "\n" not in str(info.value)
    tally["hostile/frame rate"] += 1
