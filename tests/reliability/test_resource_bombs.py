"""Small files that used to exhaust memory or time, each run in a fresh interpreter whose address
space is capped at what its imports use plus 1 GiB (``_limits.run_limited``): the file must be
refused with one DataError/CheckpointError line, quickly and without a MemoryError.

Peak memory (resident-set growth) and time of each are recorded for docs/reliability.md.
"""

from __future__ import annotations

import io
import os
import pickle
import struct
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ._limits import record_bomb, run_limited

GIB = 1024**3
# the importer modules, imported before the limit is set (their address space is not the bomb's)
SETUP = """
import numpy as np
from pathlib import Path
from uncad.errors import DataError, CheckpointError
from uncad.data.scenarionet import ScenarioNetImporter
from uncad.data.safe_pickle import safe_loads
from uncad.data import av2
from uncad import prediction_file, checkpoint
"""


class _Strided:
    """Pickles as ``numpy.ndarray((frames, 2), f8, 16 bytes, 0, strides (0, 0))``."""

    def __init__(self, frames: int):
        self.frames = frames

    def __reduce__(self):
        return (np.ndarray, ((self.frames, 2), np.dtype("<f8"), b"\0" * 16, 0, (0, 0)))


class _Strided1(_Strided):
    def __reduce__(self):
        return (np.ndarray, ((self.frames,), np.dtype("<f8"), b"\0" * 8, 0, (0,)))


def _scenario(position, heading, valid, tracks: int = 50) -> dict:
    state = {"position": position, "heading": heading, "velocity": position, "valid": valid, "length": heading, "width": heading}
    return {
        "metadata": {"sdc_id": "ego"},
        "map_features": {},
        "tracks": {"ego": {"type": "VEHICLE", "state": state}, **{f"a{i}": {"type": "VEHICLE", "state": state} for i in range(tracks)}},
    }


def _stride_pickle() -> bytes:
    return pickle.dumps(_scenario(_Strided(10**6), _Strided1(10**6), _Strided1(10**6)), protocol=2)


def _binbytes8(n: int = 2 * GIB) -> bytes:
    return b"\x80\x04\x8e" + struct.pack("<Q", n) + b"x" * 87 + b"."


def _bytearray_call(n: int = 2 * GIB) -> bytes:
    return b"\x80\x02cbuiltins\nbytearray\n\x8a\x05" + n.to_bytes(5, "little") + b"\x85R."


def _colliding_ints(n: int = 100_000) -> bytes:
    p, out = 2**61 - 1, io.BytesIO()
    out.write(b"\x80\x02}(")
    for k in range(1, n + 1):
        v = k * p + 1
        b = v.to_bytes((v.bit_length() + 8) // 8, "little", signed=True)
        out.write(b"\x8a" + bytes([len(b)]) + b + b"K\x00")
    out.write(b"u.")
    return out.getvalue()


def _colliding_complex(n: int = 60_000) -> bytes:
    # hash(a + bj) = hash(a) + 1000003 * hash(b): (1000003 * (n - k), k) all collide
    out = io.BytesIO()
    out.write(b"\x80\x02}(")
    for k in range(n):
        out.write(b"cbuiltins\ncomplex\nG" + struct.pack(">d", 1000003.0 * (n - k)) + b"G" + struct.pack(">d", float(k)) + b"\x86RK\x00")
    out.write(b"u.")
    return out.getvalue()


PICKLES = {
    "pickle: strided ndarray claiming 10^6 frames x 51 tracks": _stride_pickle,
    "pickle: BINBYTES8 claiming 2 GiB (99 bytes)": _binbytes8,
    "pickle: bytearray(2 GiB) call": _bytearray_call,
    "pickle: 100 000 colliding int keys": _colliding_ints,
    "pickle: 60 000 colliding complex keys": _colliding_complex,
}


@pytest.mark.parametrize("name", list(PICKLES))
def test_pickle_bombs_are_refused_under_a_memory_limit(tmp_path, name, tally):
    path = tmp_path / "scenario.pkl"
    path.write_bytes(PICKLES[name]())
    res = run_limited(
        f"""
        try:
            ScenarioNetImporter().load(Path({str(path)!r}))
        except DataError as exc:
            print("REFUSED", exc)
    """,
        setup=SETUP,
        headroom=GIB,
    )
    assert res["out"].startswith("REFUSED") and "\n" not in res["out"].strip(), res
    assert res["seconds"] < 10 and res["peak_mb"] < 300, res
    record_bomb(f"{name} ({path.stat().st_size} B)", res)
    tally["bombs/pickle"] += 1


def _fifo(tmp_path: Path, name: str) -> Path:
    p = tmp_path / name
    os.mkfifo(p)
    return p


def _zero_link(tmp_path: Path, name: str) -> Path:
    p = tmp_path / name
    p.symlink_to("/dev/zero")
    return p


SPECIALS = [
    ("AV2 map JSON that is a FIFO", _fifo, "log_map_archive_x.json", "av2.load_map(Path({p!r}))"),
    ("AV2 map JSON linked to /dev/zero", _zero_link, "log_map_archive_x.json", "av2.load_map(Path({p!r}))"),
    ("ScenarioNet pickle that is a FIFO", _fifo, "s.pkl", "ScenarioNetImporter().load(Path({p!r}))"),
    ("ScenarioNet pickle linked to /dev/zero", _zero_link, "s.pkl", "ScenarioNetImporter().load(Path({p!r}))"),
    ("prediction .npz that is a FIFO", _fifo, "p.npz", "prediction_file.load_predictions(Path({p!r}))"),
    ("prediction .npz linked to /dev/zero", _zero_link, "p.npz", "prediction_file.load_predictions(Path({p!r}))"),
    ("checkpoint path that is a FIFO", _fifo, "ck", "checkpoint.read_state(Path({p!r}))"),
    ("checkpoint path linked to /dev/zero", _zero_link, "ck", "checkpoint.read_state(Path({p!r}))"),
    ("state.json that is a FIFO", lambda d, n: _fifo(_ck_dir(d), "state.json").parent, "ck", "checkpoint.read_state(Path({p!r}))"),
    (
        "model.safetensors linked to /dev/zero",
        lambda d, n: _zero_link(_ck_dir(d), "model.safetensors").parent,
        "ck",
        "checkpoint.read_header(Path({p!r}) / 'model.safetensors')",
    ),
]


def _ck_dir(tmp_path: Path) -> Path:
    d = tmp_path / "ckdir"
    d.mkdir(exist_ok=True)
    return d


@pytest.mark.parametrize("case", SPECIALS, ids=[c[0] for c in SPECIALS])
def test_fifos_and_devices_are_refused_without_blocking(tmp_path, case, tally):
    """In process (nothing to allocate): a reader that blocked on the FIFO is freed after 20 s by
    a writer that opens and closes it, so the test fails instead of hanging."""
    from uncad import checkpoint, prediction_file  # noqa: F401  (names used by the calls)
    from uncad.data import av2  # noqa: F401
    from uncad.data.scenarionet import ScenarioNetImporter  # noqa: F401
    from uncad.errors import CheckpointError, DataError

    name, make, fname, call = case
    p = str(make(tmp_path, fname))
    unblock = threading.Timer(20, lambda: _unblock(p))
    unblock.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises((DataError, CheckpointError)) as info:
            eval(call.format(p=p))
    finally:
        unblock.cancel()
    seconds = time.perf_counter() - t0
    why = str(info.value).split(": ", 1)[1]  # after the path (the test's folder name says "devices")
    assert ("FIFO" in why or "device" in why) and "\n" not in why, why
    assert seconds < 5
    record_bomb(name, {"out": "REFUSED " + str(info.value), "peak_mb": 0.0, "seconds": seconds})
    tally["bombs/special file"] += 1


def _unblock(p: str) -> None:
    try:
        fd = os.open(p, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
    except OSError:
        pass


def _deflate_bomb(path: Path, gib: float) -> None:
    """An .npz whose ``plan`` member is ``gib`` GiB of zeros, deflated (a few MB on disk)."""
    n = int(gib * GIB) // 8 // 12
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (n, 6, 2)})
    chunk = b"\0" * (64 * 1024 * 1024)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        with zf.open("sample_id.npy", "w") as fh:
            np.lib.format.write_array(fh, np.array(["a"]))
        with zf.open("plan.npy", "w", force_zip64=True) as fh:
            fh.write(header.getvalue())
            left = n * 96
            while left > 0:
                fh.write(chunk[: min(left, len(chunk))])
                left -= len(chunk)


def _huge_header(path: Path) -> None:
    """A 200-byte member whose .npy header claims 10^12 rows."""
    body = io.BytesIO()
    np.lib.format.write_array_header_1_0(body, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 6, 2)})
    with zipfile.ZipFile(path, "w") as zf:
        with zf.open("sample_id.npy", "w") as fh:
            np.lib.format.write_array(fh, np.array(["a"]))
        zf.writestr("plan.npy", body.getvalue() + b"\0" * 96)


@pytest.mark.parametrize("kind", ["deflate 1.5 GiB", "npy header 10^12 rows"])
def test_npz_bombs_are_refused_from_their_headers(tmp_path, kind, tally):
    path = tmp_path / "pred.npz"
    (_deflate_bomb(path, 1.5) if kind.startswith("deflate") else _huge_header(path))
    res = run_limited(
        f"""
        try:
            prediction_file.load_predictions(Path({str(path)!r}))
        except DataError as exc:
            print("REFUSED", exc)
    """,
        setup=SETUP,
        headroom=GIB,
    )
    want = "inflate at most" if kind.startswith("deflate") else "headers that match"
    assert res["out"].startswith("REFUSED") and want in res["out"], res
    assert res["seconds"] < 5 and res["peak_mb"] < 100, res
    record_bomb(f"prediction .npz: {kind} ({path.stat().st_size} B)", res)
    tally["bombs/npz"] += 1


def test_genuine_files_still_load(tmp_path):
    """The limits leave real data alone: a ScenarioNet-shaped pickle (91 frames, 200 tracks) and
    a prediction file of 20 000 plans compressed."""
    t = 91
    st = {
        "position": np.zeros((t, 3), np.float32) + np.arange(t)[:, None],
        "heading": np.zeros(t, np.float32),
        "velocity": np.zeros((t, 2), np.float32),
        "valid": np.ones(t, bool),
        "length": np.full(t, 4.0),
        "width": np.full(t, 2.0),
    }
    sd = {
        "metadata": {"sdc_id": "ego", "ts": np.arange(t) * 0.1},
        "map_features": {},
        "tracks": {"ego": {"type": "VEHICLE", "state": st}, **{f"a{i}": {"type": "VEHICLE", "state": st} for i in range(200)}},
    }
    p = tmp_path / "s.pkl"
    p.write_bytes(pickle.dumps(sd, protocol=4))
    from uncad.data.scenarionet import ScenarioNetImporter

    assert ScenarioNetImporter().load(p).num_agents == 200
    from uncad.prediction_file import load_predictions

    rng = np.random.default_rng(0)
    np.savez_compressed(tmp_path / "p.npz", sample_id=np.array([f"s{i}" for i in range(20_000)]), plan=rng.normal(0, 5, (20_000, 6, 2)))
    assert load_predictions(tmp_path / "p.npz").plan.shape == (20_000, 6, 2)


def test_anchor_files_are_bounded_before_they_inflate(tmp_path):
    """An anchors .npz whose header claims 10^12 rows is refused from its header (no allocation)."""
    import struct
    import zipfile

    from uncad.errors import DataError
    from uncad.model.anchors import load_anchors

    head = "{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000000, 6, 6, 2), }"
    head = head + " " * (118 - len(head)) + "\n"
    data = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(head)) + head.encode() + b"\0" * 64
    path = tmp_path / "anchors.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("anchors.npy", data)
    with pytest.raises(DataError, match="headers that match their data"):
        load_anchors(path)
