"""Fuzzing ``uncad evaluate`` prediction files: any fields, shapes, dtypes and values, archives
cut or bit-flipped. Allowed outcomes: a PredictionFile whose arrays are finite and physical, or
one DataError line; never another exception.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from uncad.errors import DataError
from uncad.prediction_file import MAX_ABS_VALUE, load_predictions

from ._fuzz import fuzz

VALUES = st.sampled_from([0.0, 1.5, -30.0, 1e155, 3e38, -3e38, float("nan"), float("inf"), 1e4, 1e4 + 1])
DTYPES = st.sampled_from(["<f8", "<f4", "<f2", "<i4", "|b1", "<U3", "|S2", "<c8"])


@st.composite
def prediction_arrays(draw) -> dict:
    n = draw(st.integers(0, 4))
    out: dict = {}
    if draw(st.booleans()) or n == 0:
        out["sample_id"] = np.array([f"s{i}" for i in range(n)] if draw(st.booleans()) else ["s0"] * n)
    for name, shape in (("plan", (n, 6, 2)), ("map_points", (n, 3, 20, 2)), ("map_scores", (n, 3, 3)), ("map_scale", (n, 3, 20, 2))):
        if name != "plan" and not draw(st.booleans()):
            continue
        if name == "plan" and not draw(st.integers(0, 9)):
            continue
        if draw(st.integers(0, 4)) == 0:
            shape = tuple(draw(st.lists(st.integers(0, 4), min_size=0, max_size=5)))
        a = np.full(shape, draw(VALUES))
        if a.size and draw(st.booleans()):
            a.flat[draw(st.integers(0, a.size - 1))] = draw(VALUES)
        out[name] = a.astype(draw(DTYPES)) if draw(st.integers(0, 3)) == 0 else a
    if draw(st.booleans()):
        out["frame"] = np.array(draw(st.sampled_from(["ego", "lidar", "map", ""])))
    return out


@given(arrays=prediction_arrays(), compressed=st.booleans(), damage=st.sampled_from(["none", "cut", "flip"]), where=st.floats(0, 1))
@fuzz()
def test_prediction_files_load_or_refuse(tmp_path_factory, arrays, compressed, damage, where, tally):
    tally["fuzz/prediction-file"] += 1
    buf = io.BytesIO()
    with np.errstate(all="ignore"):
        (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    data = bytearray(buf.getvalue())
    if damage == "cut":
        data = data[: int(len(data) * where)]
    elif damage == "flip" and data:
        data[int(where * (len(data) - 1))] ^= 0x5A
    path = tmp_path_factory.mktemp("p") / "pred.npz"
    path.write_bytes(bytes(data))
    try:
        pred = load_predictions(path)
    except DataError as exc:
        assert "\n" not in str(exc)
        return
    for a in (pred.plan, pred.map_points, pred.map_scale):
        if a is not None:
            assert np.isfinite(a).all() and (a.size == 0 or np.abs(a).max() <= MAX_ABS_VALUE)


@pytest.mark.parametrize("value", [1e155, 3e38, -2e4])
def test_non_physical_plans_are_refused_with_one_line(tmp_path, value, tally):
    plan = np.zeros((2, 6, 2))
    plan[1, 3, 0] = value
    np.savez(tmp_path / "p.npz", sample_id=np.array(["a", "b"]), plan=plan.astype(np.float32 if value == 3e38 else np.float64))
    with pytest.raises(DataError, match=r"plan: expected physical values") as info:
        load_predictions(tmp_path / "p.npz")
    assert "\n" not in str(info.value)
    tally["hostile/non-physical plan"] += 1
