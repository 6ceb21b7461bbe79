"""Hostile files: code-executing pickles, checkpoints that are pickles, broken safetensors, JSON
bombs, and links or ``..`` paths that lead out of a dataset or output folder.

Every case asserts the refusal (an ``uncad.errors`` error with a one-line message naming the
file) and that nothing ran: each payload would create a sentinel file, and the test checks that
the sentinel does not exist. Each payload is also shown to be live: plain ``pickle.loads``
does run it (so a test that passes proves the loader stopped it, not that the payload was dud).
"""

from __future__ import annotations

import builtins
import copyreg
import io
import json
import os
import pickle
import shutil
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from uncad import checkpoint as ck
from uncad.data import av2, real, scenarionet
from uncad.data.base import discover
from uncad.data.safe_pickle import safe_load, safe_loads
from uncad.data.splits import load_scenes
from uncad.errors import CheckpointError, DataError, UncadError

REPO = Path(__file__).resolve().parents[2]
SHIPPED = sorted((REPO / "data" / "real" / "nuscenes").glob("*.json"))


# ----------------------------------------------------------------------------------------------
# Payloads: each, when unpickled by plain pickle, creates the file ``sentinel``
# ----------------------------------------------------------------------------------------------


class _Reduce:
    """``__reduce__`` -> ``builtins.open(sentinel, "w")``: creating the file is the effect."""

    def __init__(self, sentinel: Path):
        self.sentinel = str(sentinel)

    def __reduce__(self):
        return (builtins.open, (self.sentinel, "w"))


class _ReduceEx(_Reduce):
    """The same through ``__reduce_ex__`` (what pickle calls first), via ``builtins.exec``."""

    def __reduce_ex__(self, protocol):
        return (builtins.exec, (f"open({self.sentinel!r}, 'w').close()",))


class _System(_Reduce):
    def __reduce__(self):
        return (os.system, (f"touch {self.sentinel}",))


class _Copyreg(_Reduce):
    """``copyreg._reconstructor``, how protocols 0/1 rebuild plain objects (and a classic way to
    reach ``__new__`` of arbitrary types); refused for the global it names."""

    def __reduce__(self):
        return (copyreg._reconstructor, (object, builtins.open, None))


def _manual(sentinel: Path) -> dict[str, bytes]:
    """Hand-written opcode streams for the places ``pickle.dumps`` cannot reach."""
    s = str(sentinel).encode()
    open_call = b"cbuiltins\nopen\n(V" + s + b"\nVw\ntR"  # open(sentinel, "w")
    return {
        # the payload as an argument of numpy's array reconstruction (an allowed global)
        "numpy-reconstruct-arg": b"cnumpy.core.multiarray\n_reconstruct\n(" + open_call + b"I0\nVb\ntR.",
        # as the state that BUILD hands to a reconstructed ndarray
        "numpy-setstate": b"cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I0\ntVb\ntR(" + open_call + b"tb.",
        # as the argument of the bytes decoder protocol-2 streams use
        "codecs-arg": b"c_codecs\nencode\n(" + open_call + b"Vlatin1\ntR.",
        # a codec other than latin1 (zlib/hex/rot13 transform data past the reader)
        "codecs-other-codec": b"c_codecs\nencode\n(Vx\nVzlib\ntR.",
        # INST opcode: class + call in one instruction
        "inst": b"(V" + s + b"\nVw\nibuiltins\nopen\n.",
        # OBJ opcode with the callable pushed by STACK_GLOBAL (protocol 4 names from the stack)
        "stack-global-obj": b"\x80\x04(\x8c\x08builtins\x8c\x04open\x93\x8c" + bytes([len(s)]) + s + b"\x8c\x01wo.",
        # a Python 2 spelling that _compat_pickle maps to builtins.eval
        "py2-name": b"c__builtin__\neval\n(Vopen(" + repr(str(sentinel)).encode() + b", 'w')\ntR.",
        # an allowed module with a forbidden name
        "numpy-load": b"cnumpy\nload\n(V" + s + b"\ntR.",
        # getattr is the usual first step of attribute-walking payloads
        "getattr": b"cbuiltins\ngetattr\n(cbuiltins\ndict\nVfromkeys\ntR.",
        # persistent ids and the extension registry resolve objects outside the stream
        "persistent-id": b"P" + s + b"\n.",
        "extension-code": b"\x80\x02\x82\x7f.",
    }


def _payloads(sentinel: Path) -> dict[str, bytes]:
    """Every payload as pickle bytes, in every place a ScenarioDescription pickle holds data."""
    objs = {"reduce": _Reduce(sentinel), "reduce-ex": _ReduceEx(sentinel), "os-system": _System(sentinel), "copyreg": _Copyreg(sentinel)}
    out = {}
    for name, obj in objs.items():
        for proto in (0, 2, 5):
            out[f"{name}/top/p{proto}"] = pickle.dumps(obj, protocol=proto)
        # nested where a ScenarioDescription keeps its data
        out[f"{name}/in-dict"] = pickle.dumps({"metadata": {"sdc_id": "ego"}, "tracks": {"ego": {"state": {"position": obj}}}}, protocol=2)
        out[f"{name}/in-list"] = pickle.dumps([1, 2.0, [np.zeros(3), obj]], protocol=4)
        out[f"{name}/after-array"] = pickle.dumps((np.arange(5.0), {"x": obj}), protocol=2)
    out.update({f"manual/{k}": v for k, v in _manual(sentinel).items()})
    return out


PAYLOAD_NAMES = sorted(_payloads(Path("/x")))
# Streams that are refused for what they name, not for a sentinel-writing effect.
NO_EFFECT = {"manual/codecs-other-codec", "manual/numpy-load", "manual/getattr", "manual/persistent-id", "manual/extension-code"}


@pytest.mark.parametrize("name", PAYLOAD_NAMES)
def test_code_executing_pickles_are_refused_before_running(name, tmp_path, tally):
    sentinel = tmp_path / "pwned"
    data = _payloads(sentinel)[name]
    with pytest.raises(DataError) as exc:
        safe_loads(data, tmp_path / "evil.pkl")
    assert str(tmp_path / "evil.pkl") in str(exc.value) and "\n" not in str(exc.value)
    assert not sentinel.exists(), "the payload ran"
    # The same bytes as a dataset file, through the importer registry and a data spec.
    folder = tmp_path / "dataset"
    folder.mkdir()
    (folder / "sd_evil.pkl").write_bytes(data)
    with pytest.raises(DataError):
        scenarionet.IMPORTER.load(folder / "sd_evil.pkl")
    with pytest.raises(DataError):
        load_scenes(str(folder))
    assert not sentinel.exists(), "the payload ran"
    tally["hostile/pickle-payload"] += 1
    if name not in NO_EFFECT and not name.startswith("copyreg/"):  # prove the payload is real: the standard unpickler runs it
        live = tmp_path / "live"
        try:
            pickle.loads(_payloads(live)[name])
        except Exception:  # some fail after the effect (e.g. numpy given a file object)
            pass
        assert live.exists()


def test_allowed_content_still_loads(tmp_path):
    """The allow-list is not a deny-all: the data these pickles hold round-trips exactly."""
    value = {
        "a": [1, 2.5, "x", b"\x00\xff", (True, None)],
        "arr": np.arange(6, dtype=np.float32).reshape(2, 3),
        "s": np.float64(3.5),
        "set": {1, 2},
    }
    for proto in (0, 2, 4, 5):
        got = safe_loads(pickle.dumps(value, protocol=proto))
        assert got["a"] == value["a"] and got["set"] == value["set"] and got["s"] == 3.5
        np.testing.assert_array_equal(got["arr"], value["arr"])


def test_real_scenario_pickle_excerpt_loads():
    raw = sorted((REPO / "data" / "real" / "raw_excerpt" / "scenarionet").glob("*.pkl"))
    assert raw, "the shipped raw excerpt is missing"
    scene = scenarionet.IMPORTER.load(raw[0])
    assert scene.num_frames > 10 and scene.map_elements


# ----------------------------------------------------------------------------------------------
# Checkpoints that are pickles, and broken safetensors
# ----------------------------------------------------------------------------------------------


@pytest.fixture()
def good_checkpoint(tmp_path) -> Path:
    model = torch.nn.Linear(3, 2)
    return ck.save_checkpoint(tmp_path / "run" / "step-00000001", model, ck.ModelIdentity("lin", "Linear", {}), step=1, epoch=0)


def _safetensors(header: bytes, data: bytes = b"", claimed: int | None = None) -> bytes:
    return struct.pack("<Q", len(header) if claimed is None else claimed) + header + data


def _broken_safetensors() -> dict[str, bytes]:
    ok = json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}).encode()
    return {
        "empty": b"",
        "short-length": b"\x05\x00",
        "length-beyond-file": _safetensors(ok, b"\0" * 8, claimed=10_000),
        "length-2^63": _safetensors(ok, b"\0" * 8, claimed=2**63),
        "huge-header-claim": _safetensors(ok, b"\0" * 8, claimed=200 * 1024 * 1024),
        "truncated-data": _safetensors(ok, b"\0" * 3),
        "header-not-utf8": _safetensors(b"\xff\xfe" * 8),
        "header-not-json": _safetensors(b"{this is not json}"),
        "header-list": _safetensors(b"[1, 2, 3]"),
        "header-nesting-bomb": _safetensors(b"[" * 50_000 + b"]" * 50_000),
        "offsets-not-a-pair": _safetensors(json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": "0-8"}}).encode(), b"\0" * 8),
        "offsets-negative": _safetensors(json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": [-8, 8]}}).encode(), b"\0" * 8),
        "offsets-beyond": _safetensors(json.dumps({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 10**15]}}).encode(), b"\0" * 8),
        "shape-mismatch": _safetensors(json.dumps({"w": {"dtype": "F32", "shape": [1000], "data_offsets": [0, 8]}}).encode(), b"\0" * 8),
        "unknown-dtype": _safetensors(json.dumps({"w": {"dtype": "EVIL", "shape": [2], "data_offsets": [0, 8]}}).encode(), b"\0" * 8),
    }


@pytest.mark.parametrize("name", sorted(_broken_safetensors()))
def test_broken_safetensors_are_refused(name, good_checkpoint, tally):
    path = good_checkpoint / ck.MODEL_FILE
    path.write_bytes(_broken_safetensors()[name])
    with pytest.raises(CheckpointError) as exc:
        ck.read_tensors(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(CheckpointError):
        ck.load_weights(torch.nn.Linear(3, 2), good_checkpoint)
    tally["hostile/safetensors"] += 1


def _pickled_checkpoints(sentinel: Path) -> dict[str, bytes]:
    buf = io.BytesIO()
    torch.save({"weight": torch.zeros(2, 3), "payload": _Reduce(sentinel)}, buf)
    return {
        "torch-save-zip": buf.getvalue(),
        "pickle-p2": pickle.dumps({"weight": _Reduce(sentinel)}, protocol=2),
        "pickle-p0": pickle.dumps({"weight": _System(sentinel)}, protocol=0),
    }


@pytest.mark.parametrize("name", ["torch-save-zip", "pickle-p2", "pickle-p0"])
def test_checkpoints_that_are_pickles_are_refused_unread(name, good_checkpoint, tmp_path, tally):
    sentinel = tmp_path / "pwned"
    data = _pickled_checkpoints(sentinel)[name]
    # in place of the weights of an otherwise valid checkpoint folder
    (good_checkpoint / ck.MODEL_FILE).write_bytes(data)
    with pytest.raises(CheckpointError):
        ck.load_weights(torch.nn.Linear(3, 2), good_checkpoint)
    # as a file a user points at directly, under the names such files usually carry
    for fname in ("model.pt", "model.pth", "last.ckpt", "weights.bin"):
        f = tmp_path / "given" / fname
        f.parent.mkdir(exist_ok=True)
        f.write_bytes(data)
        with pytest.raises(CheckpointError, match="refused without unpickling"):
            ck.load_weights(torch.nn.Linear(3, 2), f)
    # a run folder that holds only a pickle
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / "model.pt").write_bytes(data)
    with pytest.raises(CheckpointError, match="pickle"):
        ck.resolve(lone)
    assert not sentinel.exists(), "the payload ran"
    tally["hostile/pickle-checkpoint"] += 1


def test_state_json_bombs_are_refused(good_checkpoint, tally):
    for text in ("[" * 100_000 + "]" * 100_000, '{"format": ' * 50_000, json.dumps([0] * 1_000_000)):
        (good_checkpoint / ck.STATE_FILE).write_text(text)
        with pytest.raises(CheckpointError):
            ck.read_state(good_checkpoint)
        (good_checkpoint.parent / "best.json").write_text(text)
        ck.best_checkpoint(good_checkpoint.parent)  # a broken run index is ignored, not fatal
        tally["hostile/checkpoint-json"] += 1


# ----------------------------------------------------------------------------------------------
# JSON bombs in map files and scene files
# ----------------------------------------------------------------------------------------------


BOMBS = {
    "deep-array": "[" * 200_000 + "]" * 200_000,
    "deep-object": '{"a":' * 100_000 + "1" + "}" * 100_000,
    "huge-array-for-object": json.dumps({"lane_segments": [0] * 2_000_000, "pedestrian_crossings": {}, "drivable_areas": {}}),
    "huge-point-list": json.dumps(
        {"lane_segments": {}, "pedestrian_crossings": {}, "drivable_areas": {"0": {"area_boundary": [{"x": 1.0}] * 500_000}}}
    ),
}


@pytest.mark.parametrize("name", sorted(BOMBS))
def test_json_bombs_in_map_and_scene_files_are_refused(name, tmp_path, tally):
    path = tmp_path / "log_map_archive_bomb.json"
    path.write_text(BOMBS[name])
    with pytest.raises(DataError) as exc:
        av2.load_map(path)
    assert str(path) in str(exc.value)
    scene_json = tmp_path / "scene.json"
    scene_json.write_text(BOMBS[name])
    with pytest.raises(DataError):
        real.load_project_scene(scene_json)
    tally["hostile/json-bomb"] += 2


def test_a_large_but_honest_map_still_loads(tmp_path):
    n = 20_000
    ring = [{"x": float(np.cos(a)) * 50, "y": float(np.sin(a)) * 50, "z": 0.0} for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    path = tmp_path / "log_map_archive_big.json"
    path.write_text(json.dumps({"lane_segments": {}, "pedestrian_crossings": {}, "drivable_areas": {"0": {"area_boundary": ring}}}))
    elements, drivable = av2.load_map(path)
    assert drivable.area == pytest.approx(np.pi * 50**2, rel=1e-3) and len(elements) == 1


# ----------------------------------------------------------------------------------------------
# Links and ``..`` in dataset folders; nothing written outside the output folder
# ----------------------------------------------------------------------------------------------


def _copy_scene(src_json: Path, folder: Path, name: str = "scene") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    doc = json.loads(src_json.read_text())
    (folder / f"{name}.npz").write_bytes((src_json.parent / doc["arrays"]).read_bytes())
    doc["arrays"] = f"{name}.npz"
    (folder / f"{name}.json").write_text(json.dumps(doc))
    return folder / f"{name}.json"


@pytest.mark.parametrize("arrays", ["../outside.npz", "/etc/passwd", "sub/scene.npz", "..", "", "a\\..\\b.npz"])
def test_scene_json_cannot_point_outside_its_folder(arrays, tmp_path, tally):
    assert SHIPPED, "shipped nuScenes scenes are missing"
    js = _copy_scene(SHIPPED[0], tmp_path / "data")
    _copy_scene(SHIPPED[0], tmp_path, "outside")
    doc = json.loads(js.read_text())
    doc["arrays"] = arrays
    js.write_text(json.dumps(doc))
    with pytest.raises(DataError, match="arrays"):
        real.load_project_scene(js)
    tally["hostile/path-escape"] += 1


def test_links_out_of_a_dataset_folder_are_refused_or_not_followed(tmp_path, tally):
    data, elsewhere = tmp_path / "data", tmp_path / "elsewhere"
    js = _copy_scene(SHIPPED[0], data)
    _copy_scene(SHIPPED[0], elsewhere, "secret")
    # the arrays file is a link to another folder's data
    (data / "scene.npz").unlink()
    (data / "scene.npz").symlink_to(elsewhere / "secret.npz")
    with pytest.raises(DataError, match="another folder"):
        real.load_project_scene(js)
    # a linked folder and a link loop: discovery terminates and lists nothing from outside
    (data / "linked").symlink_to(elsewhere, target_is_directory=True)
    (data / "loop").symlink_to(data, target_is_directory=True)
    found = discover(data)
    assert all(elsewhere not in p.resolve().parents for p in found) and all("linked" not in p.parts for p in found)
    with pytest.raises(DataError):
        load_scenes(str(data))  # the one scene listed is the refused link
    # the whole dataset folder may itself be a link (data on another disk): that is fine
    (tmp_path / "alias").symlink_to(elsewhere, target_is_directory=True)
    assert load_scenes(str(tmp_path / "alias"))[0].num_frames > 0
    tally["hostile/symlink"] += 2


@pytest.fixture(scope="module")
def mini_nuscenes(tmp_path_factory):
    from uncad.data import nuscenes as nu

    try:
        nu.import_devkit()
    except UncadError as exc:
        pytest.skip(f"nuScenes devkit not importable: {exc}")
    sys.path.insert(0, str(REPO / "tests"))
    try:
        from fixtures import mini_nuscenes as mini
    finally:
        sys.path.remove(str(REPO / "tests"))
    return mini, mini.write_mini_nuscenes(tmp_path_factory.mktemp("nusc"))


def _tree(root: Path) -> set:
    return {p for p in root.rglob("*")}


@pytest.mark.parametrize("name", ["../../escaped", "/tmp/abs-escape", "sub/dir", ".."])
def test_nuscenes_scene_names_cannot_write_outside_the_output_folder(name, mini_nuscenes, tmp_path, tally):
    from uncad.data import nuscenes as nu

    mini, root = mini_nuscenes
    table = root / mini.VERSION / "scene.json"
    original = table.read_text()
    rows = json.loads(original)
    rows[0]["name"] = name
    table.write_text(json.dumps(rows))
    out = tmp_path / "a" / "b" / "out"
    before = _tree(tmp_path)
    try:
        with pytest.raises(DataError, match="name"):
            nu.convert_nuscenes(root, mini.VERSION, out)
    finally:
        table.write_text(original)
    assert {p for p in _tree(tmp_path) - before if out not in p.parents and p != out} <= {tmp_path / "a", tmp_path / "a" / "b"}
    assert not Path("/tmp/abs-escape.json").exists()
    tally["hostile/path-escape"] += 1


def test_camera_paths_with_dotdot_are_refused(mini_nuscenes, tmp_path, tally):
    from uncad.data import nuscenes as nu

    mini, root = mini_nuscenes
    table = root / mini.VERSION / "sample_data.json"
    original = table.read_text()
    rows = json.loads(original)
    rows[0]["filename"] = "../../../etc/passwd"
    table.write_text(json.dumps(rows))
    try:
        with pytest.raises(DataError, match="filename"):
            nu.convert_nuscenes(root, mini.VERSION, tmp_path / "out")
    finally:
        table.write_text(original)
    frame = nu.CameraFrame(("../outside.jpg",), np.eye(3)[None], np.eye(4)[None])
    with pytest.raises(DataError, match="inside the dataroot"):
        nu.load_images(root, frame, (8, 16))
    tally["hostile/path-escape"] += 2


def test_truncated_and_garbage_raw_files_are_refused(tmp_path, tally):
    """Truncated pickles and feather files, garbage bytes under a known name."""
    raw = sorted((REPO / "data" / "real" / "raw_excerpt" / "scenarionet").glob("*.pkl"))[0]
    data = raw.read_bytes()
    for cut in (0, 1, len(data) // 3, len(data) - 1):
        p = tmp_path / f"cut{cut}.pkl"
        p.write_bytes(data[:cut])
        with pytest.raises(DataError):
            safe_load(p)
        tally["hostile/truncated"] += 1
    log = sorted((REPO / "data" / "real" / "raw_excerpt" / "av2").iterdir())[0]
    for i, name in enumerate((av2.POSE_FILE, "annotations.feather")):
        copy = tmp_path / f"log{i}"
        shutil.copytree(log, copy)
        target = copy / name
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
        with pytest.raises(DataError, match=name.split(".")[0]):
            av2.AV2Importer().load(copy)
        tally["hostile/truncated"] += 1


# ----------------------------------------------------------------------------------------------
# Other files users hand to uncad: planner predictions (uncad evaluate) and the sample cache
# ----------------------------------------------------------------------------------------------


def test_prediction_files_with_pickles_or_garbage_are_refused(tmp_path, tally):
    from uncad.prediction_file import load_predictions

    sentinel = tmp_path / "pwned"
    np.savez(tmp_path / "ok.npz", sample_id=np.array(["a"]), plan=np.zeros((1, 6, 2)))
    good = (tmp_path / "ok.npz").read_bytes()
    cases = {
        "object-array.npz": None,  # written below: a pickled object array with a payload
        "truncated.npz": good[: len(good) // 2],
        "zip-magic-garbage.npz": b"PK\x03\x04" + b"\0" * 200,
        "pickle.npz": pickle.dumps({"plan": _Reduce(sentinel)}, protocol=2),
        "json-bomb.npz": b"[" * 100_000,
    }
    np.savez(tmp_path / "object-array.npz", sample_id=np.array([_Reduce(sentinel)], dtype=object), plan=np.zeros((1, 6, 2)))
    for name, data in cases.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        with pytest.raises(DataError) as exc:
            load_predictions(tmp_path / name)
        assert str(tmp_path / name) in str(exc.value)
        tally["hostile/prediction-file"] += 1
    assert not sentinel.exists()
    assert load_predictions(tmp_path / "ok.npz").plan.shape == (1, 6, 2)


@pytest.mark.parametrize("manifest", ["bomb", "list", "no-shards", "shard-outside", "shard-not-a-dict"])
def test_sample_cache_manifests_are_validated(manifest, tmp_path, tally):
    from uncad.data.dataset import CACHE_FORMAT, CACHE_VERSION, read_cache

    head = {"format": CACHE_FORMAT, "version": CACHE_VERSION, "skips": {"entries": []}}
    text = {
        "bomb": "[" * 100_000 + "]" * 100_000,
        "list": "[1, 2]",
        "no-shards": json.dumps(head),
        "shard-outside": json.dumps({**head, "shards": [{"file": "../elsewhere.npz", "sha256": "0"}]}),
        "shard-not-a-dict": json.dumps({**head, "shards": [7]}),
    }[manifest]
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(DataError, match="manifest.json"):
        read_cache(tmp_path)
    tally["hostile/cache-manifest"] += 1


def test_the_cli_reports_a_hostile_file_in_one_line(tmp_path, capsys, tally):
    """What a user sees: ``uncad data inspect`` on a folder with a payload pickle exits 2 with
    one line naming the file and the refused global; the payload never runs."""
    from uncad.cli import main

    sentinel = tmp_path / "pwned"
    folder = tmp_path / "logs"
    folder.mkdir()
    (folder / "sd_evil.pkl").write_bytes(pickle.dumps({"tracks": _System(sentinel)}, protocol=2))
    assert main(["data", "inspect", str(folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "sd_evil.pkl" in err and "pickle global" in err and "system" in err
    assert not sentinel.exists()
    tally["hostile/pickle-payload (CLI)"] += 1


def _laughs(levels: int) -> str:
    """A "billion laughs" YAML: each level repeats the previous one 9 times by alias."""
    rows = ['    l0: &l0 ["ha", "ha", "ha", "ha", "ha", "ha", "ha", "ha", "ha"]']
    rows += [f"    l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "model:\n  name: vad_tiny\n  overrides:\n" + "\n".join(rows) + "\n"


@pytest.mark.parametrize("bomb", ["billion-laughs", "deep-nesting", "override-nesting"])
def test_yaml_config_bombs_are_refused(bomb, tmp_path, tally):
    """Configs travel with checkpoints and runs from strangers; a bomb is refused quickly."""
    import time

    from uncad.config import load_config
    from uncad.errors import ConfigError
    from uncad.train import TrainConfig

    path = tmp_path / "config.yaml"
    path.write_text(
        {"billion-laughs": _laughs(9), "deep-nesting": "name: " + "[" * 20_000 + "]" * 20_000, "override-nesting": "name: run\n"}[bomb]
    )
    overrides = ["name=" + "[" * 10_000] if bomb == "override-nesting" else []
    t0 = time.perf_counter()
    with pytest.raises(ConfigError):
        load_config(path, TrainConfig, overrides)
    assert time.perf_counter() - t0 < 30  # 9^9 = 387 million values, refused without expanding them
    tally["hostile/yaml-bomb"] += 1


def test_anchor_files_with_pickles_or_garbage_are_refused(tmp_path, tally):
    from uncad.model.anchors import load_anchors, save_anchors

    sentinel = tmp_path / "pwned"
    save_anchors(tmp_path / "ok.npz", np.zeros((3, 6, 6, 2)))
    good = (tmp_path / "ok.npz").read_bytes()
    np.savez(tmp_path / "object.npz", anchors=np.array([_Reduce(sentinel)], dtype=object))
    np.savez(tmp_path / "text.npz", anchors=np.full((3, 6, 6, 2), "x"))
    (tmp_path / "truncated.npz").write_bytes(good[: len(good) // 2])
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04" + b"\0" * 64)
    for name in ("object.npz", "text.npz", "truncated.npz", "garbage.npz"):
        with pytest.raises(DataError, match="anchors"):
            load_anchors(tmp_path / name)
        tally["hostile/anchor-file"] += 1
    assert not sentinel.exists()
    assert load_anchors(tmp_path / "ok.npz").shape == (3, 6, 6, 2)
