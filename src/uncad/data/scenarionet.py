"""ScenarioNet ``ScenarioDescription`` pickles -> :class:`~uncad.scene.Scene` (world frame, 10 Hz).

The pickle is read with the allow-list unpickler (:mod:`uncad.data.safe_pickle`): a file that
names any other global is refused before any of its code runs.

A ScenarioDescription is a dict with ``tracks`` (per object: ``type`` and a ``state`` of
``position [T, 2|3]``, ``heading [T]``, ``velocity [T, 2]``, ``valid [T]``, ``length``/``width
[T] or [T, 1]``), ``map_features`` (by id: ``type`` and ``polyline``/``polygon``) and
``metadata`` (``sdc_id`` names the ego track, ``ts`` the frame times, ``dataset``).

Track types -> :class:`AgentClass`: VEHICLE, PEDESTRIAN, CYCLIST keep their class; every other
type (TRAFFIC_CONE, TRAFFIC_BARRIER, OTHER, ...) is OTHER. A track's size is the median over its
valid frames (the files store 0 where a track is invalid). nuScenes tracks are linearly
interpolated from 2 Hz keyframes; the real annotations sit at frames 0, 5, 10, ...
(``metadata.extra["keyframe_interval"] = 5``).

Map types (DESIGN.md §3), nuScenes and Waymo converters alike:

* ``ROAD_LINE_SOLID_SINGLE_WHITE`` under a key starting with ``boundary_``: a drivable-area
  outline ring (nuScenes). The rings are combined by even-odd nesting (outer outlines and
  holes) into the drivable (Multi)Polygon, whose rings are the boundary elements.
* any other ``ROAD_LINE_*`` (lane divider, road divider, Waymo lines): divider.
* ``ROAD_EDGE_BOUNDARY``, ``ROAD_EDGE_MEDIAN``, ``ROAD_EDGE_UNKNOWN`` (Waymo road edges): boundary
  polylines; such files carry no drivable polygon (``Scene.drivable`` is None).
* ``CROSSWALK``: crossing polygon.
* lanes (``LANE_*``), ``ROAD_EDGE_SIDEWALK`` (walkway polygons), stop signs, speed bumps and
  driveways are not map classes of the planner and are ignored.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon

from ..errors import ContractError, DataError
from ..scene import AgentClass, MapClass, MapElement, Scene, SceneMetadata
from .base import check_frame_times, outline_elements, require_finite
from .safe_pickle import safe_load

LICENCES = {"nuscenes": "CC BY-NC-SA 4.0 (nuScenes)", "waymo": "Waymo Open Dataset License Agreement (non-commercial)"}


@dataclass(frozen=True)
class ScenarioNetMapTypes:
    """Which ScenarioNet map feature types become which map class."""

    boundary_ring_type: str = "ROAD_LINE_SOLID_SINGLE_WHITE"
    boundary_ring_key_prefix: str = "boundary_"
    divider_prefix: str = "ROAD_LINE_"
    boundary_edge_types: tuple[str, ...] = ("ROAD_EDGE_BOUNDARY", "ROAD_EDGE_MEDIAN", "ROAD_EDGE_UNKNOWN")
    crossing_types: tuple[str, ...] = ("CROSSWALK",)


# Bounds of one scenario (a Waymo scenario is 91 frames x ~200 tracks, a nuScenes window 200 x 300):
# a file beyond them is refused before its arrays are converted (a few hundred bytes of pickle
# used to claim a million frames and fill 5 GB).
MAX_FRAMES = 20_000
MAX_TRACKS = 20_000
MAX_TRACK_FRAMES = 5_000_000  # tracks x frames
MAX_MAP_FEATURES = 200_000
MAX_POINTS = 10_000_000  # polyline/polygon points of all map features

TRACK_CLASSES = {"VEHICLE": AgentClass.VEHICLE, "PEDESTRIAN": AgentClass.PEDESTRIAN, "CYCLIST": AgentClass.CYCLIST}
# nuScenes keyframes are every 5th 10 Hz frame (2 Hz); the others are interpolated.
KEYFRAME_INTERVAL = {"nuscenes": 5}


def _field(path: Path, d: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise DataError(path, f"{where}{key}", "a present field", "missing")
    v = d[key]
    if not isinstance(v, kind):
        names = " or ".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
        raise DataError(path, f"{where}{key}", names, type(v).__name__)
    return v


def _array(path: Path, field: str, v: Any, n: int | None, cols: tuple[int, ...] | None) -> np.ndarray:
    """``v`` as float64 ``[n]`` (cols None) or ``[n, c]`` with c in ``cols``; finite."""
    if isinstance(v, (np.ndarray, list)):  # judge the size before the float64 copy is made
        rows = len(v) if not isinstance(v, np.ndarray) or v.ndim else 1
        limit = n if n is not None else MAX_POINTS
        if rows > limit or (isinstance(v, np.ndarray) and v.size > rows * 3):
            want = f"[{n if n is not None else f'<= {MAX_POINTS}'}{'' if cols is None else ', ' + '|'.join(map(str, cols))}]"
            raise DataError(path, field, f"shape {want}", getattr(v, "shape", rows))
    try:
        a = np.array(v, dtype=np.float64)  # a copy: the pickled arrays are never aliased
    except (TypeError, ValueError):
        raise DataError(path, field, "a numeric array", type(v).__name__) from None
    if cols is None and a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]  # sizes are stored as [T, 1] by some converter versions
    want_ndim = 1 if cols is None else 2
    if a.ndim != want_ndim or (n is not None and a.shape[0] != n) or (cols is not None and a.shape[1] not in cols):
        raise DataError(
            path, field, f"shape [{n if n is not None else 'N'}{'' if cols is None else ', ' + '|'.join(map(str, cols))}]", a.shape
        )
    return require_finite(path, field, a)


def _drivable_from_rings(rings: list[np.ndarray]) -> Any:
    """Even-odd combination of outline rings: outer outlines add area, rings nested inside
    them (holes) remove it, islands inside holes add it back."""
    polys = [shapely.make_valid(Polygon(r)) for r in rings if len(r) >= 3]
    polys = [p for p in polys if not p.is_empty and p.area > 0]
    if not polys:
        return None
    area = polys[0]
    for p in polys[1:]:
        area = shapely.symmetric_difference(area, p)
    parts = [g for g in getattr(area, "geoms", [area]) if g.geom_type in ("Polygon", "MultiPolygon")]
    area = shapely.union_all(parts) if parts else None
    return None if area is None or area.is_empty else area


def map_from_features(path: Path, features: dict, types: ScenarioNetMapTypes = ScenarioNetMapTypes()) -> tuple[list[MapElement], Any]:
    """Map elements and drivable area (world frame) from ScenarioNet ``map_features``."""
    elements: list[MapElement] = []
    rings: list[np.ndarray] = []
    if len(features) > MAX_MAP_FEATURES:
        raise DataError(path, "map_features", f"at most {MAX_MAP_FEATURES} features", len(features))
    points = 0
    for fid in sorted(features, key=str):
        feat = features[fid]
        for key in ("polyline", "polygon"):
            arr = feat.get(key) if isinstance(feat, dict) else None
            points += len(arr) if isinstance(arr, (np.ndarray, list)) and getattr(arr, "ndim", 1) >= 1 else 0
        if points > MAX_POINTS:
            raise DataError(path, "map_features", f"at most {MAX_POINTS} points in all", f"more (at {str(fid)[:40]})")
    for fid in sorted(features, key=str):
        feat = features[fid]
        where = f"map_features.{fid}."
        ftype = _field(path, feat, "type", str, where)
        is_ring = ftype == types.boundary_ring_type and str(fid).startswith(types.boundary_ring_key_prefix)
        if ftype in types.crossing_types:
            pts = _array(path, where + "polygon", _field(path, feat, "polygon", (np.ndarray, list), where), None, (2, 3))[:, :2]
            if len(pts) > 2 and np.allclose(pts[0], pts[-1]):
                pts = pts[:-1]  # closed outlines do not repeat the first point
            if len(pts) >= 3:
                elements.append(MapElement(MapClass.PED_CROSSING, pts, closed=True, element_id=str(fid)))
            continue
        if not (is_ring or ftype.startswith(types.divider_prefix) or ftype in types.boundary_edge_types):
            continue
        pts = _array(path, where + "polyline", _field(path, feat, "polyline", (np.ndarray, list), where), None, (2, 3))[:, :2]
        if len(pts) < 2:
            continue
        if is_ring:
            rings.append(pts)
        elif ftype in types.boundary_edge_types:
            elements.append(MapElement(MapClass.BOUNDARY, pts, element_id=str(fid)))
        else:
            elements.append(MapElement(MapClass.DIVIDER, pts, element_id=str(fid)))
    drivable = _drivable_from_rings(rings)
    elements.extend(outline_elements(drivable))
    return elements, drivable


class ScenarioNetImporter:
    """Reads one ScenarioNet ``ScenarioDescription`` pickle (see the module docstring)."""

    name = "scenarionet"
    map_types = ScenarioNetMapTypes()

    def can_read(self, path: Path) -> bool:
        path = Path(path)
        return path.is_file() and path.suffix == ".pkl"

    def discover(self, root: Path) -> list[Path]:
        root = Path(root)
        if self.can_read(root):
            return [root]
        # dataset_summary.pkl / dataset_mapping.pkl are ScenarioNet index files, not scenarios.
        return sorted(p for p in root.rglob("*.pkl") if not p.name.startswith("dataset_"))

    def load(self, path: Path) -> Scene:
        path = Path(path)
        return scene_from_description(path, safe_load(path), self.map_types)


# long: a ScenarioDescription read field by field (ego, tracks, map, metadata), each checked where it is read
def scene_from_description(path: Path, sd: Any, types: ScenarioNetMapTypes = ScenarioNetMapTypes()) -> Scene:
    """Build a :class:`Scene` from an already loaded ScenarioDescription dict (``path`` names
    the file in errors)."""
    if not isinstance(sd, dict):
        raise DataError(path, "scenario", "a ScenarioDescription dict", type(sd).__name__)
    meta = _field(path, sd, "metadata", dict, "")
    tracks = _field(path, sd, "tracks", dict, "")
    features = _field(path, sd, "map_features", dict, "")
    sdc = str(meta.get("sdc_id", "ego"))
    if sdc not in tracks:
        raise DataError(path, f"tracks.{sdc}", "the ego (sdc_id) track", "missing")

    def state(tid: str) -> dict:
        return _field(path, _field(path, tracks, tid, dict, "tracks."), "state", dict, f"tracks.{tid}.")

    ego = state(sdc)
    raw_pos = ego.get("position")
    if isinstance(raw_pos, (np.ndarray, list)) and len(raw_pos) > MAX_FRAMES:
        raise DataError(path, f"tracks.{sdc}.state.position", f"at most {MAX_FRAMES} frames", len(raw_pos))
    if len(tracks) > MAX_TRACKS or len(tracks) * len(raw_pos if isinstance(raw_pos, (np.ndarray, list)) else ()) > MAX_TRACK_FRAMES:
        raise DataError(path, "tracks", f"at most {MAX_TRACKS} tracks and {MAX_TRACK_FRAMES} track frames", f"{len(tracks)} tracks")
    ego_pos = _array(path, f"tracks.{sdc}.state.position", raw_pos, None, (2, 3))[:, :2]
    n_t = len(ego_pos)
    if "ts" in meta:
        t = _array(path, "metadata.ts", meta["ts"], n_t, None)
    else:
        rate = meta.get("sample_rate", 0.1)
        if isinstance(rate, bool) or not isinstance(rate, (int, float, np.number)) or not np.isfinite(rate) or rate <= 0:
            raise DataError(path, "metadata.sample_rate", "a positive frame step in seconds", str(rate)[:40])
        t = np.arange(n_t) * float(rate)
    if n_t < 1 or np.any(np.diff(t) <= 0):
        raise DataError(path, "metadata.ts", "strictly increasing frame times", "non-increasing")
    check_frame_times(path, "metadata.ts" if "ts" in meta else "metadata.sample_rate", t)
    ego_valid = _array(path, f"tracks.{sdc}.state.valid", ego.get("valid"), n_t, None) > 0.5
    if not ego_valid.all():
        raise DataError(path, f"tracks.{sdc}.state.valid", "an ego pose at every frame", f"{int((~ego_valid).sum())} invalid frames")
    ego_yaw = _array(path, f"tracks.{sdc}.state.heading", ego.get("heading"), n_t, None)

    ids, cls, xy, yaw, vel, valid, size = [], [], [], [], [], [], []
    for tid in sorted((k for k in tracks if str(k) != sdc), key=str):
        st, w = state(tid), f"tracks.{tid}.state."
        v = _array(path, w + "valid", st.get("valid"), n_t, None) > 0.5
        if not v.any():
            continue
        ln = _array(path, w + "length", st.get("length"), n_t, None)
        wd = _array(path, w + "width", st.get("width"), n_t, None)
        lw = np.array([np.median(ln[v]), np.median(wd[v])])
        if (lw <= 0).any():
            raise DataError(path, w + "length/width", "positive sizes on valid frames", lw.tolist())
        ids.append(str(tid))
        cls.append(int(TRACK_CLASSES.get(str(tracks[tid].get("type")), AgentClass.OTHER)))
        xy.append(_array(path, w + "position", st.get("position"), n_t, (2, 3))[:, :2])
        yaw.append(_array(path, w + "heading", st.get("heading"), n_t, None))
        vel.append(_array(path, w + "velocity", st.get("velocity"), n_t, (2,)))
        valid.append(v)
        size.append(lw)
    n_a = len(ids)
    valid_a = np.array(valid, dtype=bool).reshape(n_a, n_t)
    mask3 = valid_a[..., None]

    def stack(arrs: list, shape: tuple) -> np.ndarray:
        return np.array(arrs, dtype=np.float64).reshape(shape)

    elements, drivable = map_from_features(path, features, types)
    dataset = str(meta.get("dataset", ""))
    extra: dict = {"dataset": dataset, "version": str(sd.get("version", ""))}
    if dataset in KEYFRAME_INTERVAL:
        extra["keyframe_interval"] = KEYFRAME_INTERVAL[dataset]
    scene_id = str(sd.get("id", meta.get("scenario_id", path.stem)))
    # Windows cut from a longer log (e.g. ``scene-0103_<track>_<token>``) name their log first;
    # splits are made by whole logs so a window never leaks across them.
    log = re.match(r"scene-\d+", scene_id) if dataset == "nuscenes" else None
    extra["log"] = log.group(0) if log else scene_id
    try:
        return Scene(
            timestamps=t - t[0],
            ego_xy=ego_pos,
            ego_yaw=ego_yaw,
            agent_ids=ids,
            agent_cls=np.array(cls, dtype=np.int64),
            agent_xy=np.where(mask3, stack(xy, (n_a, n_t, 2)), 0.0),
            agent_yaw=np.where(valid_a, stack(yaw, (n_a, n_t)), 0.0),
            agent_size=stack(size, (n_a, 2)),
            agent_vel=np.where(mask3, stack(vel, (n_a, n_t, 2)), 0.0),
            agent_valid=valid_a,
            map_elements=elements,
            drivable=drivable,
            metadata=SceneMetadata(
                source=f"scenarionet-{dataset}" if dataset else "scenarionet",
                scene_id=scene_id,
                licence=LICENCES.get(dataset, "see the dataset's licence"),
                city=str(meta.get("map", "")),
                extra=extra,
            ),
        )
    except ContractError as exc:  # e.g. sizes that overflow to inf in the median of huge values
        raise DataError(path, "scene", "values that satisfy the Scene contract", str(exc)[:120]) from None


IMPORTER = ScenarioNetImporter()
