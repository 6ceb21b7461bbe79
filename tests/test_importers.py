"""Importers (AV2, ScenarioNet, project format) and the shipped real data.

Real-data cases use only the repository's copies: ``data/real/<source>/`` (project format) and
``data/real/raw_excerpt/`` (the first 3 s of real raw logs in their original formats). Hand-built
cases are written to ``tmp_path``.
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)
import pyarrow.feather as feather
import pytest
import shapely
from shapely.geometry import Point

from uncad.data import av2, real, scenarionet
from uncad.data.base import importer_for, load_scene, track_velocities
from uncad.errors import ConfigError, DataError
from uncad.scene import AgentClass, MapClass, Scene

EXCERPT = real.data_dir() / "raw_excerpt"
EXCERPT_AV2 = EXCERPT / "av2" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
EXCERPT_SN = EXCERPT / "scenarionet" / "sd_nuscenes_v1.0-mini_scene-0103.pkl"
EXCERPT_SN_CW = (
    EXCERPT / "scenarionet" / "sd_nuscenes_mini_val_scene-0103_dc762bf1bc694d3e8141bf592f9b1456_747aa46b9a4641fe90db05d97db2acea.pkl"
)
EXCERPT_FRAMES = 30


@pytest.fixture(scope="module")
def shipped() -> dict[str, Scene]:
    return {s.metadata.scene_id: s for s in map(real.load_project_scene, real.list_real_scenes())}


def assert_scenes_equal(a: Scene, b: Scene) -> None:
    for f in real.SCENE_ARRAYS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.agent_ids == b.agent_ids and a.dt == b.dt and a.metadata == b.metadata
    assert len(a.map_elements) == len(b.map_elements)
    for ea, eb in zip(a.map_elements, b.map_elements):
        assert (ea.cls, ea.closed, ea.element_id) == (eb.cls, eb.closed, eb.element_id)
        np.testing.assert_array_equal(ea.points, eb.points)
    assert (a.drivable is None) == (b.drivable is None)
    if a.drivable is not None:
        assert shapely.equals_exact(a.drivable, b.drivable, 0.0)


def map_counts(scene: Scene) -> np.ndarray:
    return np.bincount([int(e.cls) for e in scene.map_elements], minlength=3)


# ----------------------------------------------------------------------------------------------
# Shipped project-format copies
# ----------------------------------------------------------------------------------------------


def test_shipped_scenes_are_complete_and_plausible(shipped):
    assert sorted(s.metadata.source for s in shipped.values()) == ["av2"] * 4 + ["scenarionet-nuscenes"] * 8
    for sid, s in shipped.items():
        is_window = "_" in sid and sid.startswith("scene-")
        if s.metadata.source == "av2":
            assert s.num_frames in (156, 157) and 15.4 < s.timestamps[-1] < 15.7
        else:
            assert s.num_frames == 81 if is_window else 191 <= s.num_frames <= 201
            assert s.metadata.extra["keyframe_interval"] == 5
        assert s.num_agents >= 25 and s.metadata.licence.startswith("CC BY-NC-SA 4.0")
        assert np.allclose(np.diff(s.timestamps), 0.1, atol=0.01)
        counts = map_counts(s)
        assert counts[MapClass.DIVIDER] > 5 and counts[MapClass.BOUNDARY] > 0, sid
        if s.metadata.source == "av2" or is_window:
            assert counts[MapClass.PED_CROSSING] > 0, sid
        assert s.drivable is not None and s.drivable.area > 1500
        inside = shapely.contains_xy(s.drivable, s.ego_xy[:, 0], s.ego_xy[:, 1])
        assert inside.mean() > 0.95, sid
        # Smooth, car-like motion at the annotation rate (nuScenes 10 Hz poses jitter: a pose
        # is occasionally a sweep early or late, so single 0.1 s steps are not a fair test).
        k = s.metadata.extra.get("keyframe_interval", 1)
        xy, t = s.ego_xy[::k], s.timestamps[::k]
        speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t)
        accel = np.abs(np.diff(speed)) / np.diff(t)[1:]
        assert speed.max() < 15.0 and np.percentile(accel, 95) < 4.0, sid
        # Headings follow the motion wherever the car moves (yaw and path agree).
        moving = speed > 3.0
        if moving.any():
            d = np.diff(xy, axis=0)[moving]
            err = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - s.ego_yaw[::k][:-1][moving])))
            assert np.abs(err).max() < 0.3, sid


def test_shipped_classes_and_parked_scenes(shipped):
    all_cls = np.concatenate([s.agent_cls for s in shipped.values()])
    assert set(all_cls.tolist()) == {int(c) for c in AgentClass}
    for s in shipped.values():
        assert (s.agent_cls == AgentClass.VEHICLE).sum() > 10
        assert s.agent_valid.any(axis=1).all()  # no empty tracks
        assert (s.agent_xy[~s.agent_valid] == 0).all() and (s.agent_vel[~s.agent_valid] == 0).all()
    travelled = {sid: np.linalg.norm(s.ego_xy[-1] - s.ego_xy[0]) for sid, s in shipped.items()}
    assert travelled["scene-0553"] < 1.0 and travelled["scene-1100"] < 5.0  # parked ego
    assert travelled["scene-0655"] > 150.0


def test_splits_are_whole_logs_with_both_sources():
    train, val = real.load_split("real-train"), real.load_split("real-val")
    ids_t = {s.metadata.scene_id for s in train}
    ids_v = {s.metadata.scene_id for s in val}
    assert not ids_t & ids_v and len(ids_t) + len(ids_v) == len(real.list_real_scenes())
    assert {s.metadata.source for s in val} == {"av2", "scenarionet-nuscenes"}
    assert not {real.scene_log(s) for s in train} & {real.scene_log(s) for s in val}
    windows = [s for s in train if s.metadata.scene_id.startswith("scene-0103_")]
    assert len(windows) == 2 and all(real.scene_log(s) == "scene-0103" for s in windows)
    with pytest.raises(ConfigError, match="split: expected one of real-train, real-val, got 'real-test'"):
        real.load_split("real-test")


def test_data_dir_override(tmp_path, monkeypatch):
    monkeypatch.setenv(real.DATA_DIR_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(DataError, match="nowhere: data folder"):
        real.list_real_scenes()


# ----------------------------------------------------------------------------------------------
# Raw real excerpts through the importers
# ----------------------------------------------------------------------------------------------


def _assert_prefix_matches(raw: Scene, full: Scene, vel_frames: slice) -> None:
    """The raw excerpt's timeline equals the first frames of the shipped full log."""
    n = raw.num_frames
    np.testing.assert_allclose(raw.timestamps, full.timestamps[:n], atol=1e-9)
    np.testing.assert_allclose(raw.ego_xy, full.ego_xy[:n], atol=1e-9)
    np.testing.assert_allclose(raw.ego_yaw, full.ego_yaw[:n], atol=1e-9)
    idx = np.array([full.agent_ids.index(a) for a in raw.agent_ids])
    np.testing.assert_array_equal(raw.agent_valid, full.agent_valid[idx, :n])
    np.testing.assert_allclose(raw.agent_xy, full.agent_xy[idx, :n], atol=1e-9)
    np.testing.assert_array_equal(raw.agent_cls, full.agent_cls[idx])
    np.testing.assert_allclose(raw.agent_vel[:, vel_frames], full.agent_vel[idx, :n][:, vel_frames], atol=1e-9)


def test_av2_raw_excerpt_matches_the_shipped_log(shipped, tmp_path):
    assert isinstance(importer_for(EXCERPT_AV2), av2.AV2Importer)
    s = load_scene(EXCERPT_AV2)
    assert s.num_frames == EXCERPT_FRAMES and s.metadata.city == "PIT" and s.num_agents > 50
    assert {AgentClass.VEHICLE, AgentClass.PEDESTRIAN, AgentClass.CYCLIST} <= set(s.agent_cls.tolist())
    # Interior frames have both neighbours in the excerpt, so the central differences agree.
    _assert_prefix_matches(s, shipped[s.metadata.scene_id], slice(1, EXCERPT_FRAMES - 1))
    counts = map_counts(s)
    assert counts.min() > 0
    divs = [e.points for e in s.map_elements if e.cls == MapClass.DIVIDER]
    keys = {av2._undirected_key(p) for p in divs}
    assert len(keys) == len(divs)  # shared lane boundaries kept once
    assert shapely.contains_xy(s.drivable, s.ego_xy[:, 0], s.ego_xy[:, 1]).all()
    # Round trip raw -> project format (cropped as the converter does) -> Scene.
    cropped = real.crop_scene(s)
    assert_scenes_equal(real.load_project_scene(real.save_project_scene(cropped, tmp_path / "x.json")), cropped)


@pytest.mark.parametrize("path", [EXCERPT_SN, EXCERPT_SN_CW], ids=["scene-0103", "window-with-crosswalks"])
def test_scenarionet_raw_excerpt_matches_the_shipped_scene(shipped, tmp_path, path):
    assert isinstance(importer_for(path), scenarionet.ScenarioNetImporter)
    s = load_scene(path)
    assert s.num_frames == EXCERPT_FRAMES and s.metadata.city == "boston-seaport"
    assert real.scene_log(s) == "scene-0103" and s.metadata.extra["keyframe_interval"] == 5
    # Velocities come from the file, so every frame agrees.
    _assert_prefix_matches(s, shipped[s.metadata.scene_id], slice(None))
    counts = map_counts(s)
    assert counts[MapClass.DIVIDER] > 0 and counts[MapClass.BOUNDARY] > 0
    assert (counts[MapClass.PED_CROSSING] > 0) == (path == EXCERPT_SN_CW)
    assert shapely.contains_xy(s.drivable, s.ego_xy[:, 0], s.ego_xy[:, 1]).all()
    assert_scenes_equal(real.load_project_scene(real.save_project_scene(s, tmp_path / "y.json")), s)


# ----------------------------------------------------------------------------------------------
# Hand-built AV2 log: answers known by construction
# ----------------------------------------------------------------------------------------------


def _yaw_quat(yaw):
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)


def _pt(x, y):
    return {"x": float(x), "y": float(y), "z": 0.0}


def write_av2_log(root: Path, *, nan_box: bool = False) -> Path:
    """Ego drives north (yaw 90 deg) at 10 m/s from (100, 200); a car sits 2 m ahead of it in
    the ego frame (so it moves with the ego), a pedestrian stands at local (0, 3) at t=0 only."""
    log = root / "log_a"
    (log / "map").mkdir(parents=True)
    t0 = 1_000_000_000_000
    pt = t0 - 5_000_000 + np.arange(0, 1_100_000_000, 5_000_000)  # 200 Hz, brackets the sweeps
    ts = (pt - t0) * 1e-9
    qw, qx, qy, qz = _yaw_quat(np.full(len(pt), np.pi / 2))
    feather.write_feather(
        pa.table(
            {
                "timestamp_ns": pt,
                "qw": qw,
                "qx": qx,
                "qy": qy,
                "qz": qz,
                "tx_m": np.full(len(pt), 100.0),
                "ty_m": 200.0 + 10.0 * ts,
                "tz_m": np.zeros(len(pt)),
            }
        ),
        log / "city_SE3_egovehicle.feather",
    )
    sweeps = t0 + np.arange(5) * 100_000_000
    rows = {
        k: []
        for k in (
            "timestamp_ns",
            "track_uuid",
            "category",
            "length_m",
            "width_m",
            "height_m",
            "qw",
            "qx",
            "qy",
            "qz",
            "tx_m",
            "ty_m",
            "tz_m",
        )
    }

    def add(t, uid, cat, x, y, yaw, size=(4.0, 2.0)):
        w, a, b, c = (float(q) for q in _yaw_quat(yaw))
        for k, v in zip(rows, (int(t), uid, cat, size[0], size[1], 1.5, w, a, b, c, x, y, 0.0)):
            rows[k].append(v)

    for i, t in enumerate(sweeps):
        add(t, "car", "REGULAR_VEHICLE", np.nan if (nan_box and i == 2) else 2.0, 0.0, 0.0)
        add(t, "ego", "EGO_VEHICLE", 0.0, 0.0, 0.0)
    add(sweeps[0], "ped", "PEDESTRIAN", 0.0, 3.0, np.pi / 2, (0.5, 0.5))
    add(sweeps[1], "bike", "BICYCLE", -5.0, 0.0, 0.0, (1.8, 0.6))
    add(sweeps[1], "cone", "CONSTRUCTION_CONE", 5.0, 5.0, 0.0, (0.3, 0.3))
    feather.write_feather(pa.table(rows), log / "annotations.feather")
    shared = [_pt(98, 190), _pt(98, 220)]
    lanes = {
        "1": {
            "left_lane_boundary": shared,
            "left_lane_mark_type": "DASHED_WHITE",
            "right_lane_boundary": [_pt(102, 190), _pt(102, 220)],
            "right_lane_mark_type": "NONE",
        },
        # The neighbour lane lists the shared boundary in the opposite direction.
        "2": {
            "left_lane_boundary": [_pt(94, 220), _pt(94, 190)],
            "left_lane_mark_type": "SOLID_YELLOW",
            "right_lane_boundary": shared[::-1],
            "right_lane_mark_type": "DASHED_WHITE",
        },
    }
    crossings = {"7": {"edge1": [_pt(94, 215), _pt(102, 215)], "edge2": [_pt(94, 218), _pt(102, 218)]}}
    square = lambda x0, x1, y0, y1: [_pt(x0, y0), _pt(x1, y0), _pt(x1, y1), _pt(x0, y1)]  # noqa: E731
    areas = {"a": {"area_boundary": square(90, 106, 180, 210)}, "b": {"area_boundary": square(90, 106, 205, 230)}}
    (log / "map" / "log_map_archive_log_a____PIT_city_1.json").write_text(
        json.dumps({"lane_segments": lanes, "pedestrian_crossings": crossings, "drivable_areas": areas})
    )
    return log


def test_av2_hand_built_log_by_construction(tmp_path):
    s = load_scene(write_av2_log(tmp_path))
    assert s.num_frames == 5 and s.metadata.city == "PIT"
    np.testing.assert_allclose(s.timestamps, np.arange(5) * 0.1, atol=1e-12)
    np.testing.assert_allclose(s.ego_xy, np.stack([np.full(5, 100.0), 200.0 + np.arange(5)], -1), atol=1e-9)
    np.testing.assert_allclose(s.ego_yaw, np.pi / 2, atol=1e-12)
    assert s.agent_ids == ["bike", "car", "cone", "ped"]  # EGO_VEHICLE rows dropped
    assert s.agent_cls.tolist() == [AgentClass.CYCLIST, AgentClass.VEHICLE, AgentClass.OTHER, AgentClass.PEDESTRIAN]
    car, ped, bike = 1, 3, 0
    # Local (2, 0) with the ego facing +y is 2 m north of the ego in the city frame.
    np.testing.assert_allclose(s.agent_xy[car], s.ego_xy + [0.0, 2.0], atol=1e-9)
    np.testing.assert_allclose(s.agent_yaw[car], np.pi / 2, atol=1e-9)
    np.testing.assert_allclose(s.agent_vel[car], np.tile([0.0, 10.0], (5, 1)), atol=1e-6)
    np.testing.assert_allclose(s.agent_xy[ped, 0], [97.0, 200.0], atol=1e-9)  # local +y = city -x
    assert abs(np.angle(np.exp(1j * (s.agent_yaw[ped, 0] - np.pi)))) < 1e-9  # 90 deg local + 90 deg ego
    assert s.agent_valid[ped].tolist() == [True, False, False, False, False] and (s.agent_vel[ped] == 0).all()
    np.testing.assert_allclose(s.agent_size[bike], [1.8, 0.6])
    divs = [e for e in s.map_elements if e.cls == MapClass.DIVIDER]
    assert len(divs) == 2  # the shared DASHED_WHITE once, SOLID_YELLOW; NONE dropped
    assert sorted(float(e.points[0, 0]) for e in divs) == [94.0, 98.0]
    (cross,) = [e for e in s.map_elements if e.cls == MapClass.PED_CROSSING]
    assert cross.closed
    np.testing.assert_allclose(cross.points, [[94, 215], [102, 215], [102, 218], [94, 218]])
    assert shapely.Polygon(cross.points).is_valid  # edge2 reversed: no bow-tie
    (bnd,) = [e for e in s.map_elements if e.cls == MapClass.BOUNDARY]
    assert bnd.closed and shapely.Polygon(bnd.points).area == pytest.approx(16 * 50)
    assert s.drivable.area == pytest.approx(16 * 50) and s.drivable.geom_type == "Polygon"


def test_av2_bad_inputs_name_file_and_field(tmp_path):
    log = write_av2_log(tmp_path / "ok")
    with pytest.raises(DataError, match=r"annotations\.feather: tx_m/ty_m: expected finite"):
        load_scene(write_av2_log(tmp_path / "nan", nan_box=True))
    ann = log / "annotations.feather"
    data = ann.read_bytes()
    ann.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match=r"annotations\.feather: feather: expected a complete"):
        av2.IMPORTER.load(log)
    ann.write_bytes(data)
    feather.write_feather(pa.table({"timestamp_ns": [1], "qw": [1.0]}), log / "city_SE3_egovehicle.feather")
    with pytest.raises(DataError, match=r"city_SE3_egovehicle\.feather: qx: expected a column"):
        av2.IMPORTER.load(log)
    (log / "city_SE3_egovehicle.feather").unlink()
    with pytest.raises(DataError, match=r"city_SE3_egovehicle\.feather: file: expected an existing"):
        av2.IMPORTER.load(log)
    log2 = write_av2_log(tmp_path / "json")
    mp = next((log2 / "map").glob("*.json"))
    mp.write_text('{"lane_segments": {')
    with pytest.raises(DataError, match=r"log_map_archive_log_a____PIT_city_1\.json: json: expected valid JSON"):
        av2.IMPORTER.load(log2)
    mp.write_text(
        json.dumps(
            {
                "lane_segments": {
                    "1": {"left_lane_boundary": [_pt(0, 0), {"x": float("nan"), "y": 1, "z": 0}], "left_lane_mark_type": "DASHED_WHITE"}
                },
                "pedestrian_crossings": {},
                "drivable_areas": {},
            }
        )
    )
    with pytest.raises(DataError, match=r"lane_segments\.1\.left_lane_boundary: expected finite"):
        av2.IMPORTER.load(log2)


# ----------------------------------------------------------------------------------------------
# Hand-built ScenarioNet descriptions (nuScenes rings, Waymo-style names)
# ----------------------------------------------------------------------------------------------


def _track(kind, xy, valid, size=(4.0, 2.0)):
    n = len(valid)
    xy = np.asarray(xy, dtype=np.float64)
    v = np.asarray(valid, dtype=np.float64)
    return {
        "type": kind,
        "state": {
            "position": np.concatenate([xy, np.zeros((n, 1))], 1) * v[:, None],
            "heading": np.full(n, 0.5) * v,
            "velocity": np.tile([1.0, 0.0], (n, 1)) * v[:, None],
            "valid": v,
            "length": (np.full((n, 1), size[0]) * v[:, None]),
            "width": (np.full((n, 1), size[1]) * v[:, None]),
        },
        "metadata": {},
    }


def _description(features: dict, dataset: str = "waymo") -> dict:
    n = 4
    line = np.stack([np.arange(n) * 1.0, np.zeros(n)], -1)
    return {
        "id": "hand-built",
        "version": "test",
        "length": n,
        "metadata": {"sdc_id": "sdc", "ts": np.arange(n) * 0.1, "dataset": dataset, "map": "town"},
        "tracks": {
            "sdc": _track("VEHICLE", line, [1, 1, 1, 1]),
            "car": _track("VEHICLE", line + [0, 3], [0, 1, 1, 0], (4.5, 1.9)),
            "walker": _track("PEDESTRIAN", line + [0, 6], [1, 1, 1, 1], (0.6, 0.6)),
            "rider": _track("CYCLIST", line + [0, 9], [1, 0, 0, 0], (1.8, 0.7)),
            "cone": _track("TRAFFIC_CONE", line + [5, 9], [1, 1, 1, 1], (0.3, 0.3)),
            "ghost": _track("VEHICLE", line, [0, 0, 0, 0]),
        },
        "dynamic_map_states": {},
        "map_features": features,
    }


def _load_via_pickle(tmp_path: Path, sd: dict) -> Scene:
    path = tmp_path / "hand.pkl"
    path.write_bytes(pickle.dumps(sd, protocol=4))
    return load_scene(path)


def test_waymo_style_names(tmp_path):
    pl = lambda *pts: np.array(pts, dtype=np.float64)  # noqa: E731
    feats = {
        "101": {"type": "ROAD_EDGE_BOUNDARY", "polyline": pl([0, -5, 0], [50, -5, 0])},
        "102": {"type": "ROAD_EDGE_MEDIAN", "polyline": pl([0, 12, 0], [50, 12, 0])},
        "103": {"type": "ROAD_LINE_SOLID_DOUBLE_YELLOW", "polyline": pl([0, 5, 0], [50, 5, 0])},
        "104": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": pl([0, 2, 0], [25, 2, 0], [50, 2, 0])},
        "105": {"type": "CROSSWALK", "polygon": pl([20, -5, 0], [24, -5, 0], [24, 12, 0], [20, 12, 0])},
        "106": {"type": "LANE_SURFACE_STREET", "polyline": pl([0, 0, 0], [50, 0, 0])},
        "107": {"type": "STOP_SIGN", "position": pl([10, 10, 0])},
        "108": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": pl([0, 8, 0], [50, 8, 0])},  # a line, not a boundary_ ring
    }
    s = _load_via_pickle(tmp_path, _description(feats))
    by_id = {e.element_id: e for e in s.map_elements}
    assert set(by_id) == {"101", "102", "103", "104", "105", "108"}
    assert [by_id[k].cls for k in ("101", "102")] == [MapClass.BOUNDARY] * 2
    assert [by_id[k].cls for k in ("103", "104", "108")] == [MapClass.DIVIDER] * 3
    assert by_id["105"].cls == MapClass.PED_CROSSING and by_id["105"].closed and len(by_id["105"].points) == 4
    assert s.drivable is None  # Waymo road edges are lines, not a surface
    assert s.agent_ids == ["car", "cone", "rider", "walker"]  # sdc is the ego, ghost never valid
    assert s.agent_cls.tolist() == [AgentClass.VEHICLE, AgentClass.OTHER, AgentClass.CYCLIST, AgentClass.PEDESTRIAN]
    np.testing.assert_allclose(s.agent_size, [[4.5, 1.9], [0.3, 0.3], [1.8, 0.7], [0.6, 0.6]])  # invalid frames' zeros ignored
    np.testing.assert_array_equal(s.agent_valid[0], [False, True, True, False])
    np.testing.assert_allclose(s.agent_xy[0], [[0, 0], [1, 3], [2, 3], [0, 0]])
    np.testing.assert_allclose(s.ego_xy[:, 0], np.arange(4.0))
    assert s.metadata.source == "scenarionet-waymo" and "keyframe_interval" not in s.metadata.extra


def test_nuscenes_boundary_rings_make_the_drivable_area(tmp_path):
    ring = lambda x0, x1, y0, y1: np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], dtype=np.float64)  # noqa: E731
    feats = {
        "boundary_0": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": ring(-10, 60, -20, 20)},
        "boundary_1": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": ring(20, 40, 5, 15)},  # a hole
        "boundary_2": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": ring(25, 30, 8, 12)},  # an island in it
        "d1": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": np.array([[0.0, 2.0], [50.0, 2.0]])},
        "d2": {"type": "ROAD_LINE_SOLID_SINGLE_YELLOW", "polyline": np.array([[0.0, -2.0], [50.0, -2.0]])},
        "lane": {"type": "LANE_SURFACE_STREET", "polyline": np.zeros((3, 3)), "polygon": ring(0, 5, 0, 5)},
        "walk": {"type": "ROAD_EDGE_SIDEWALK", "polygon": ring(-10, 60, 20, 25)},
    }
    s = _load_via_pickle(tmp_path, _description(feats, dataset="nuscenes"))
    assert s.drivable.area == pytest.approx(70 * 40 - 20 * 10 + 5 * 4)
    assert s.drivable.contains(Point(0, 0)) and not s.drivable.contains(Point(22, 10)) and s.drivable.contains(Point(27, 10))
    counts = map_counts(s)
    assert counts.tolist() == [2, 0, 3]  # two dividers; outer ring, hole ring, island ring
    assert all(e.closed for e in s.map_elements if e.cls == MapClass.BOUNDARY)
    assert s.metadata.extra["keyframe_interval"] == 5


def test_scenarionet_bad_inputs_name_file_and_field(tmp_path):
    sd = _description({})
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(sd)[:-100])
    with pytest.raises(DataError, match=r"cut\.pkl: pickle stream"):
        load_scene(path)
    sd["tracks"]["car"]["state"]["position"][1, 0] = np.nan
    with pytest.raises(DataError, match=r"hand\.pkl: tracks\.car\.state\.position: expected finite"):
        _load_via_pickle(tmp_path, sd)
    sd = _description({})
    del sd["tracks"]["sdc"]
    with pytest.raises(DataError, match=r"tracks\.sdc: expected the ego"):
        _load_via_pickle(tmp_path, sd)
    sd = _description({"x": {"type": "CROSSWALK"}})
    with pytest.raises(DataError, match=r"map_features\.x\.polygon: expected a present field"):
        _load_via_pickle(tmp_path, sd)
    with pytest.raises(DataError, match=r"missing\.pkl: path"):
        load_scene(tmp_path / "missing.pkl")


# ----------------------------------------------------------------------------------------------
# Project format errors and helpers
# ----------------------------------------------------------------------------------------------


def test_project_format_bad_inputs(tmp_path, shipped):
    scene = shipped["scene-0757"]
    js = real.save_project_scene(scene, tmp_path / "s.json")
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temporaries
    npz = js.with_suffix(".npz")
    good_json, good_npz = js.read_text(), npz.read_bytes()
    js.write_text(good_json[:50])
    with pytest.raises(DataError, match=r"s\.json: json: expected valid JSON"):
        real.load_project_scene(js)
    js.write_text(good_json.replace('"uncad-scene"', '"other"'))
    with pytest.raises(DataError, match=r"s\.json: format"):
        real.load_project_scene(js)
    js.write_text(good_json)
    npz.write_bytes(good_npz[: len(good_npz) // 2])
    with pytest.raises(DataError, match=r"s\.npz: npz: expected a complete"):
        real.load_project_scene(js)
    arrays = dict(np.load(io.BytesIO(good_npz)))
    arrays["ego_xy"] = arrays["ego_xy"].copy()
    arrays["ego_xy"][3, 1] = np.nan
    np.savez(npz, **arrays)
    with pytest.raises(DataError, match=r"s\.npz: ego_xy: expected finite"):
        real.load_project_scene(js)
    npz.unlink()
    with pytest.raises(DataError, match=r"s\.npz: file: expected an existing"):
        real.load_project_scene(js)


def test_crop_keeps_the_map_near_the_ego():
    full = load_scene(EXCERPT_SN)
    cropped = real.crop_scene(full, real.CropConfig(radius_m=30.0))
    region = shapely.LineString(full.ego_xy).buffer(30.0 + 1e-6)
    assert 0 < len(cropped.map_elements) and all(region.covers(shapely.MultiPoint(e.points)) for e in cropped.map_elements)
    assert cropped.drivable.area < full.drivable.area and region.covers(cropped.drivable)
    assert cropped.drivable.area == pytest.approx(full.drivable.intersection(region).area, rel=1e-6)
    np.testing.assert_array_equal(cropped.agent_xy, full.agent_xy)


def test_track_velocities_by_construction():
    t = np.array([0.0, 0.1, 0.3, 0.4, 0.5])
    xy = np.zeros((1, 5, 2))
    xy[0, :, 0] = 2.0 * t  # 2 m/s along x, uneven frame spacing
    valid = np.array([[True, True, True, False, True]])
    v = track_velocities(xy, valid, t)
    np.testing.assert_allclose(v[0, :3, 0], 2.0)
    assert (v[0, 3] == 0).all() and (v[0, 4] == 0).all()  # invalid, then isolated


def test_ego_only_scenario_without_map_round_trips(tmp_path):
    sd = _description({})
    sd["tracks"] = {"sdc": sd["tracks"]["sdc"]}
    s = _load_via_pickle(tmp_path, sd)
    assert s.num_agents == 0 and s.agent_xy.shape == (0, 4, 2) and s.map_elements == [] and s.drivable is None
    assert_scenes_equal(real.load_project_scene(real.save_project_scene(s, tmp_path / "empty.json")), s)


def test_av2_without_annotated_sweeps_is_refused(tmp_path):
    log = write_av2_log(tmp_path)
    table = feather.read_table(log / "annotations.feather")
    feather.write_feather(table.slice(0, 0), log / "annotations.feather")
    with pytest.raises(DataError, match=r"annotations\.feather: timestamp_ns: expected at least one row"):
        load_scene(log)


def test_av2_sweeps_with_only_the_ego_give_a_scene_without_agents(tmp_path):
    log = write_av2_log(tmp_path)
    table = feather.read_table(log / "annotations.feather")
    ego_rows = table.filter(pa.compute.equal(table["category"], "EGO_VEHICLE"))
    feather.write_feather(ego_rows, log / "annotations_with_ego.feather")
    (log / "annotations.feather").unlink()
    s = load_scene(log)
    assert s.num_frames == 5 and s.num_agents == 0 and s.agent_valid.shape == (0, 5)


def test_discover_finds_each_shipped_scene_once():
    from uncad.data.base import discover

    found = discover(real.data_dir())
    assert found == real.list_real_scenes() and len(found) == 12  # raw excerpts are skipped
    assert len(discover(EXCERPT)) == 0
    assert av2.IMPORTER.discover(EXCERPT) == [EXCERPT_AV2]  # but each importer still sees them
