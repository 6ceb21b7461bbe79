"""The allow-list unpickler refuses foreign globals before running any of the payload."""

from __future__ import annotations

import collections
import os
import pickle
import subprocess

import numpy as np
import pytest

from uncad.data.safe_pickle import ALLOWED_GLOBALS, safe_load, safe_loads
from uncad.errors import DataError


class _WriteFile:
    """Unpickling this calls ``builtins.open(target, "w")``: it would create the file."""

    def __init__(self, target: str) -> None:
        self.target = target

    def __reduce__(self):
        return (open, (self.target, "w"))


class _System:
    def __init__(self, target: str) -> None:
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


class _Subprocess:
    def __init__(self, target: str) -> None:
        self.target = target

    def __reduce__(self):
        return (subprocess.call, (["touch", self.target],))


class _NestedInArray:
    """A numpy reconstruction whose argument is itself a malicious object."""

    def __init__(self, evil) -> None:
        self.evil = evil

    def __reduce__(self):
        return (np.ndarray.__reduce__(np.zeros(1))[0], (np.ndarray, (0,), self.evil))


def _scenario_like() -> dict:
    counts = collections.defaultdict(int)
    counts["VEHICLE"] += 3
    return {
        "tracks": {"ego": {"state": {"position": np.arange(6.0).reshape(3, 2), "valid": np.ones(3)}}},
        "meta": collections.OrderedDict(ts=np.float64(0.1), n=np.int64(3), name="x"),
        "counts": counts,
        "misc": (1, 2.5, True, None, b"raw", {1, 2}, frozenset({3})),
    }


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_allowed_content_round_trips(tmp_path, protocol):
    data = _scenario_like()
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    out = safe_load(path)
    np.testing.assert_array_equal(out["tracks"]["ego"]["state"]["position"], data["tracks"]["ego"]["state"]["position"])
    assert isinstance(out["counts"], collections.defaultdict) and out["counts"]["VEHICLE"] == 3
    assert isinstance(out["meta"], collections.OrderedDict) and out["meta"]["n"] == 3
    assert out["misc"] == data["misc"]


@pytest.mark.parametrize("payload_cls,name", [(_WriteFile, "io.open"), (_System, "system"), (_Subprocess, "subprocess.call")])
@pytest.mark.parametrize("nested", [False, True])
def test_malicious_global_refused_before_running(tmp_path, payload_cls, name, nested):
    target = tmp_path / "pwned.txt"
    evil = payload_cls(str(target))
    payload = {"tracks": {"a": [1, 2, _NestedInArray(evil) if nested else evil]}}
    data = pickle.dumps(payload, protocol=4)
    # The plain unpickler really would run it (so the test can fail).
    if payload_cls is _WriteFile and not nested:
        pickle.loads(data).__getitem__("tracks")["a"][2].close()
        assert target.exists()
        target.unlink()
    path = tmp_path / "evil.pkl"
    path.write_bytes(data)
    with pytest.raises(DataError) as err:
        safe_load(path)
    msg = str(err.value)
    assert str(path) in msg and "pickle global" in msg and name in msg and "\n" not in msg
    assert not target.exists()


def test_hand_written_builtins_open_refused(tmp_path):
    target = tmp_path / "pwned.txt"
    # Protocol 0 by hand: GLOBAL builtins.open, MARK, two strings, TUPLE, REDUCE, STOP.
    data = f"cbuiltins\nopen\n(V{target}\nVw\ntR.".encode()
    with pytest.raises(DataError, match="got builtins.open"):
        safe_loads(data, "hand.pkl")
    assert not target.exists()
    pickle.loads(data).close()  # the same bytes through the plain unpickler do create it
    assert target.exists()


def test_truncated_and_missing_files_name_the_file(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(_scenario_like())[:-40])
    with pytest.raises(DataError, match=r"cut\.pkl: pickle stream"):
        safe_load(path)
    with pytest.raises(DataError, match=r"absent\.pkl: file"):
        safe_load(tmp_path / "absent.pkl")
    with pytest.raises(DataError, match="pickle stream"):
        safe_loads(b"not a pickle at all")


def test_allow_list_has_no_callables_that_run_code():
    modules = {m for m, _ in ALLOWED_GLOBALS}
    assert not modules & {"os", "posix", "subprocess", "sys", "importlib", "runpy", "shutil", "pickle", "copyreg"}
    assert not {("builtins", n) for n in ("eval", "exec", "open", "getattr", "__import__", "compile")} & ALLOWED_GLOBALS
