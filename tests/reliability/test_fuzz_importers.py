"""Fuzzing the importers' parsing layer: ScenarioNet dicts and pickle streams, AV2 map JSON and
feather logs, and the project format.

Every file is hand-built here from a small valid log, then mutated. Allowed outcomes: a
:class:`~uncad.scene.Scene` (whose own checks guarantee finite arrays) or
:class:`uncad.errors.DataError`; never another exception.
"""

from __future__ import annotations

import copy
import json
import pickle
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
from hypothesis import given
from hypothesis import strategies as st

from uncad.data import av2, real, scenarionet
from uncad.data.safe_pickle import safe_loads
from uncad.errors import DataError
from uncad.scene import MapClass, Scene

from ._fuzz import fuzz, polygon_rings, polylines

N_T = 8
# Values a broken converter or a hostile file could put where an array or a name belongs.
HOSTILE_VALUES = [
    None,
    "text",
    3,
    -1.5,
    {},
    [],
    [[1, 2], [3]],
    np.array([]),
    np.zeros((0, 2)),
    np.full((N_T, 2), np.nan),
    np.full((N_T, 3), np.inf),
    np.zeros((N_T, 7)),
    np.zeros((2, 2)),
    np.array(["a", "b"]),
    np.full(N_T, 1e308),
    np.zeros((N_T, 2, 2)),
    np.ones(N_T) * -1.0,
    True,
    b"bytes",
    np.zeros(N_T, dtype=complex),
]


def _track(kind: str, x0: float, vx: float) -> dict:
    t = np.arange(N_T) * 0.1
    return {
        "type": kind,
        "state": {
            "position": np.stack([x0 + vx * t, np.zeros(N_T), np.zeros(N_T)], 1),
            "heading": np.zeros(N_T),
            "velocity": np.stack([np.full(N_T, vx), np.zeros(N_T)], 1),
            "valid": np.ones(N_T, dtype=bool),
            "length": np.full(N_T, 4.5),
            "width": np.full(N_T, 1.9),
        },
    }


def base_description() -> dict:
    """A valid, tiny nuScenes-style ScenarioDescription (ego + 2 agents, 4 map features)."""
    ring = np.array([[-50.0, -8], [50, -8], [50, 8], [-50, 8], [-50, -8]])
    return {
        "id": "fuzz-scene",
        "version": "1",
        "metadata": {"sdc_id": "ego", "ts": np.arange(N_T) * 0.1, "dataset": "nuscenes", "map": "town"},
        "tracks": {"ego": _track("VEHICLE", 0.0, 5.0), "car": _track("VEHICLE", 10.0, 4.0), "ped": _track("PEDESTRIAN", 5.0, 1.0)},
        "map_features": {
            "boundary_0": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": ring},
            "lane_1": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.array([[-50.0, 0], [50, 0]])},
            "road_2": {"type": "ROAD_LINE_SOLID_SINGLE_YELLOW", "polyline": np.array([[-50.0, 4], [0, 4], [50, 4]])},
            "cw_3": {"type": "CROSSWALK", "polygon": np.array([[20.0, -8], [24, -8], [24, 8], [20, 8]])},
        },
    }


def _paths(d, prefix=()):
    """Every key path of a nested dict (the places a mutation may hit)."""
    for k, v in d.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))


BASE_PATHS = sorted(_paths(base_description()), key=str)


def _parent(d, path: tuple):
    """The dict holding ``path[-1]``, or None once an earlier mutation replaced a parent."""
    for k in path[:-1]:
        d = d.get(k) if isinstance(d, dict) else None
    return d if isinstance(d, dict) else None


def _check_scene(scene: Scene) -> None:
    # the Scene contract already refused non-finite arrays; map elements are >= 2 points
    assert all(len(e.points) >= 2 and np.isfinite(e.points).all() for e in scene.map_elements)
    if scene.drivable is not None:
        assert scene.drivable.geom_type in ("Polygon", "MultiPolygon")


@st.composite
def mutated_description(draw):
    sd = copy.deepcopy(base_description())
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(BASE_PATHS))
        action = draw(st.sampled_from(["replace", "delete", "nan-one"]))
        parent = _parent(sd, path)
        if parent is None:
            continue
        if action == "delete":
            parent.pop(path[-1], None)
        elif action == "nan-one":
            v = parent.get(path[-1])
            if isinstance(v, np.ndarray) and v.dtype.kind == "f" and v.size:
                v = v.copy()
                v.reshape(-1)[draw(st.integers(0, v.size - 1))] = draw(st.sampled_from([np.nan, np.inf, 1e300]))
                parent[path[-1]] = v
        else:
            parent[path[-1]] = copy.deepcopy(draw(st.sampled_from(HOSTILE_VALUES)))
    return sd


@given(sd=mutated_description())
@fuzz(1.5)
def test_scenario_description_gives_a_scene_or_data_error(sd, tally):
    tally["fuzz/scenarionet-dict"] += 1
    try:
        scene = scenarionet.scene_from_description(Path("fuzz.pkl"), sd)
    except DataError as exc:
        assert "fuzz.pkl" in str(exc) and "\n" not in str(exc)
        return
    _check_scene(scene)


@given(
    features=st.dictionaries(
        st.sampled_from(["boundary_a", "boundary_b", "lane", "edge", "cw", "x"]),
        st.tuples(
            st.sampled_from(
                ["ROAD_LINE_SOLID_SINGLE_WHITE", "ROAD_LINE_BROKEN_SINGLE_WHITE", "ROAD_EDGE_BOUNDARY", "CROSSWALK", "LANE_SURFACE_STREET"]
            ),
            st.one_of(polylines(min_points=1, max_points=10), polygon_rings()),
        ),
        max_size=6,
    )
)
@fuzz()
def test_map_features_with_degenerate_geometry(features, tally):
    """Single points, duplicates, bow-ties, zero-area and nested rings (holes) in map features."""
    tally["fuzz/scenarionet-map"] += 1
    feats = {k: {"type": t, "polygon" if t == "CROSSWALK" else "polyline": pts} for k, (t, pts) in features.items()}
    try:
        elements, drivable = scenarionet.map_from_features(Path("fuzz.pkl"), feats)
    except DataError:
        return
    assert all(len(e.points) >= 2 and np.isfinite(e.points).all() for e in elements)
    if drivable is not None:
        assert drivable.geom_type in ("Polygon", "MultiPolygon") and drivable.area > 0


@given(
    sd=mutated_description(),
    protocol=st.integers(2, 5),
    cut=st.floats(0, 1),
    flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=4),
)
@fuzz(1.5)
def test_pickle_streams_load_or_refuse(sd, protocol, cut, flips, tally):
    """A mutated ScenarioDescription pickled, then truncated and bit-flipped: the allow-list
    loader returns a value or a DataError, and the importer then a Scene or a DataError."""
    tally["fuzz/pickle-stream"] += 1
    data = bytearray(pickle.dumps(sd, protocol=protocol))
    for where, byte in flips:
        data[int(where * (len(data) - 1))] = byte
    if cut < 0.3:
        data = data[: int(len(data) * cut / 0.3)]
    try:
        loaded = safe_loads(bytes(data), "fuzz.pkl")
    except DataError as exc:
        assert "fuzz.pkl" in str(exc)
        return
    try:
        scene = scenarionet.scene_from_description(Path("fuzz.pkl"), loaded)
    except DataError:
        return
    _check_scene(scene)


# ----------------------------------------------------------------------------------------------
# Argoverse 2: map JSON and feather logs
# ----------------------------------------------------------------------------------------------


def _pts(a) -> list:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in np.asarray(a)]


@st.composite
def av2_map_doc(draw):
    lanes = {}
    for i in range(draw(st.integers(0, 4))):
        left, right = draw(polylines(min_points=1, max_points=6)), draw(polylines(min_points=1, max_points=6))
        same = draw(st.booleans())  # adjacent lanes share a boundary: deduplication
        lanes[str(i)] = {
            "left_lane_boundary": _pts(left),
            "right_lane_boundary": _pts(left if same else right),
            "left_lane_mark_type": draw(st.sampled_from(["NONE", "SOLID_WHITE", "DASHED_YELLOW"])),
            "right_lane_mark_type": draw(st.sampled_from(["NONE", "SOLID_WHITE", 7])),
        }
    crossings = {
        str(i): {"edge1": _pts(draw(polylines(min_points=1, max_points=4))), "edge2": _pts(draw(polylines(min_points=1, max_points=4)))}
        for i in range(draw(st.integers(0, 2)))
    }
    areas = {str(i): {"area_boundary": _pts(draw(polygon_rings()))} for i in range(draw(st.integers(0, 3)))}
    doc = {"lane_segments": lanes, "pedestrian_crossings": crossings, "drivable_areas": areas}
    if draw(st.booleans()):  # a structural fault: a section of the wrong type, a point without y
        key = draw(st.sampled_from(sorted(doc)))
        doc[key] = draw(st.sampled_from([[], None, "x", {"0": None}, {"0": {"area_boundary": [{"x": 1.0}]}}, {"0": []}]))
    return doc


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz-importers")


@given(doc=av2_map_doc())
@fuzz()
def test_av2_map_json_gives_elements_or_data_error(doc, scratch, tally):
    tally["fuzz/av2-map-json"] += 1
    path = scratch / "log_map_archive_fuzz.json"
    path.write_text(json.dumps(doc))
    try:
        elements, drivable = av2.load_map(path)
    except DataError as exc:
        assert str(path) in str(exc)
        return
    assert all(len(e.points) >= 2 and np.isfinite(e.points).all() for e in elements)
    dividers = [e for e in elements if e.cls == MapClass.DIVIDER]
    keys = {av2._undirected_key(e.points) for e in dividers}
    assert len(keys) == len(dividers)  # shared lane boundaries appear once


def _av2_tables(n_pose: int, n_sweep: int) -> tuple[dict, dict]:
    t0 = 1_600_000_000_000_000_000
    pose = {
        "timestamp_ns": np.arange(n_pose, dtype=np.int64) * 5_000_000 + t0,
        "qw": np.ones(n_pose),
        "qx": np.zeros(n_pose),
        "qy": np.zeros(n_pose),
        "qz": np.zeros(n_pose),
        "tx_m": np.linspace(0, 10, n_pose),
        "ty_m": np.zeros(n_pose),
    }
    sweeps = t0 + np.arange(n_sweep, dtype=np.int64) * 100_000_000
    ann = {
        "timestamp_ns": np.repeat(sweeps, 2),
        "track_uuid": np.array(["ego", "car"] * n_sweep),
        "category": np.array(["EGO_VEHICLE", "REGULAR_VEHICLE"] * n_sweep),
        "length_m": np.full(2 * n_sweep, 4.5),
        "width_m": np.full(2 * n_sweep, 1.9),
        "qw": np.ones(2 * n_sweep),
        "qx": np.zeros(2 * n_sweep),
        "qy": np.zeros(2 * n_sweep),
        "qz": np.zeros(2 * n_sweep),
        "tx_m": np.tile([0.0, 12.0], n_sweep),
        "ty_m": np.zeros(2 * n_sweep),
    }
    return pose, ann


COLUMN_FAULTS = ["nan", "inf", "strings", "negative", "duplicate-ts", "drop", "empty", "huge", "ints"]


@given(
    n_sweep=st.integers(1, 5),
    faults=st.lists(
        st.tuples(st.sampled_from(["pose", "ann"]), st.sampled_from(av2.ANNOTATION_COLUMNS), st.sampled_from(COLUMN_FAULTS)), max_size=2
    ),
)
@fuzz(0.7)
def test_av2_log_folder_gives_a_scene_or_data_error(n_sweep, faults, scratch, tally):
    """Small AV2 log folders whose feather columns are corrupted: NaN/inf, text, negative
    sizes, duplicate timestamps, missing or empty columns, huge coordinates."""
    tally["fuzz/av2-log"] += 1
    pose, ann = _av2_tables(n_pose=int(n_sweep * 20) + 1, n_sweep=n_sweep)
    for table_name, col, fault in faults:
        table = pose if table_name == "pose" else ann
        if col not in table:
            continue
        v = table[col]
        if not len(v):  # emptied by an earlier fault
            continue
        if fault == "nan" and v.dtype.kind == "f":
            v = v.copy()
            v[0] = np.nan  # noqa: E702
        elif fault == "inf" and v.dtype.kind == "f":
            v = v.copy()
            v[-1] = np.inf  # noqa: E702
        elif fault == "strings":
            v = np.array(["x"] * len(v))
        elif fault == "negative" and v.dtype.kind in "fi":
            v = -np.abs(v)
        elif fault == "duplicate-ts" and col == "timestamp_ns":
            v = np.full_like(v, v[0])
        elif fault == "drop":
            table.pop(col)
            continue
        elif fault == "empty":
            for k in list(table):
                table[k] = table[k][:0]
            continue
        elif fault == "huge" and v.dtype.kind == "f":
            v = v + 1e15
        elif fault == "ints" and v.dtype.kind == "f":
            v = v.astype(np.int64)
        table[col] = v
    log = scratch / f"log-{tally['fuzz/av2-log']}"
    (log / "map").mkdir(parents=True)
    feather.write_feather(pa.table(pose), log / av2.POSE_FILE)
    feather.write_feather(pa.table(ann), log / "annotations.feather")
    (log / "map" / "log_map_archive_fuzz____PIT_city_1.json").write_text(
        json.dumps({"lane_segments": {}, "pedestrian_crossings": {}, "drivable_areas": {}})
    )
    try:
        scene = av2.AV2Importer().load(log)
    except DataError as exc:
        assert str(log) in str(exc)
        return
    _check_scene(scene)
    assert scene.num_frames == n_sweep


# ----------------------------------------------------------------------------------------------
# The project format
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def project_scene(scratch) -> Path:
    scene = scenarionet.scene_from_description(Path("base.pkl"), base_description())
    (scratch / "base").mkdir()
    return real.save_project_scene(scene, scratch / "base" / "scene.json")


ARRAY_FAULTS = [
    np.zeros(0),
    np.zeros((3, 3)),
    np.full(5, np.nan),
    np.array(["a"]),
    np.zeros((N_T, 2), dtype=np.int8),
    np.arange(4)[::-1].copy(),
    np.ones((N_T, N_T, 2)),
]


@given(
    array_faults=st.lists(
        st.tuples(st.sampled_from(real.SCENE_ARRAYS + real.MAP_ARRAYS), st.sampled_from(range(len(ARRAY_FAULTS)))), max_size=2
    ),
    json_fault=st.sampled_from(
        [
            None,
            ("dt", -1.0),
            ("dt", "x"),
            ("agent_ids", ["a"] * 9),
            ("map_ids", []),
            ("version", 99),
            ("metadata", {"source": 1}),
            ("arrays", "missing.npz"),
        ]
    ),
)
@fuzz(0.7)
def test_project_scene_gives_a_scene_or_data_error(array_faults, json_fault, project_scene, scratch, tally):
    tally["fuzz/project-format"] += 1
    folder = scratch / f"p{tally['fuzz/project-format']}"
    folder.mkdir()
    doc = json.loads(project_scene.read_text())
    with np.load(project_scene.with_suffix(".npz"), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    for name, i in array_faults:
        arrays[name] = ARRAY_FAULTS[i]
    if json_fault is not None:
        doc[json_fault[0]] = json_fault[1]
    np.savez(folder / "scene.npz", **arrays)
    (folder / "scene.json").write_text(json.dumps(doc))
    try:
        scene = real.load_project_scene(folder / "scene.json")
    except DataError as exc:
        assert str(folder) in str(exc)
        return
    _check_scene(scene)
