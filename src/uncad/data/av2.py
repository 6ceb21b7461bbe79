"""Argoverse 2 sensor-dataset logs -> :class:`~uncad.scene.Scene` (city frame, 10 Hz sweeps).

A log folder holds::

    annotations.feather (or annotations_with_ego.feather)   3D boxes per lidar sweep, in the
                                                             ego frame of that sweep
    city_SE3_egovehicle.feather                              ego poses in the city frame, ~200 Hz
    map/log_map_archive_*.json                               lane segments, crossings, drivable areas

The timeline is the set of annotated sweep timestamps (seconds since the first sweep). Ego
poses are interpolated to those times (translation linearly, yaw from the quaternion, unwrapped
then linearly). Boxes are moved from their sweep's ego frame into the city frame with that
pose; track velocities are finite differences of the box centres.

Categories (AV2 taxonomy) -> :class:`AgentClass`:

* VEHICLE: REGULAR_VEHICLE, LARGE_VEHICLE, BUS, SCHOOL_BUS, ARTICULATED_BUS, BOX_TRUCK, TRUCK,
  TRUCK_CAB, VEHICULAR_TRAILER, RAILED_VEHICLE, MESSAGE_BOARD_TRAILER
* PEDESTRIAN: PEDESTRIAN, OFFICIAL_SIGNALER, WHEELCHAIR (a person on the road)
* CYCLIST: BICYCLIST, MOTORCYCLIST, WHEELED_RIDER, BICYCLE, MOTORCYCLE. The two-wheelers
  themselves count as cyclists because nuScenes (the other source) annotates a ridden bicycle
  as one ``bicycle`` box; in AV2 a ridden bike therefore appears as two CYCLIST boxes.
* OTHER: everything else (BOLLARD, CONSTRUCTION_CONE/BARREL, SIGN, STROLLER, WHEELED_DEVICE,
  DOG, ANIMAL, ...). EGO_VEHICLE rows (``annotations_with_ego``) are dropped: the ego is the
  pose track.

Map (DESIGN.md §3): dividers = lane boundaries whose mark type is not ``NONE``, deduplicated
(adjacent lanes share a boundary, in either direction); crossings = ``edge1`` then reversed
``edge2`` as a closed outline; drivable = union of ``drivable_areas[*].area_boundary``;
boundary = the rings of that union.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon

from ..errors import DataError
from ..geometry import quaternion_yaw
from ..scene import AgentClass, MapClass, MapElement, Scene, SceneMetadata
from ..safe_io import MAX_DATA_FILE_BYTES, check_regular
from .base import check_frame_times, outline_elements, read_json, require_finite, track_velocities

# Columns of one log once decompressed (a real annotations file is a few tens of MB).
MAX_TABLE_BYTES = 2 * 1024**3

LICENCE = "CC BY-NC-SA 4.0 (Argoverse 2 Terms of Use)"
POSE_FILE = "city_SE3_egovehicle.feather"
ANNOTATION_FILES = ("annotations.feather", "annotations_with_ego.feather")
MAP_GLOB = "log_map_archive_*.json"

_VEHICLE = (
    "REGULAR_VEHICLE",
    "LARGE_VEHICLE",
    "BUS",
    "SCHOOL_BUS",
    "ARTICULATED_BUS",
    "BOX_TRUCK",
    "TRUCK",
    "TRUCK_CAB",
    "VEHICULAR_TRAILER",
    "RAILED_VEHICLE",
    "MESSAGE_BOARD_TRAILER",
)
_PEDESTRIAN = ("PEDESTRIAN", "OFFICIAL_SIGNALER", "WHEELCHAIR")
_CYCLIST = ("BICYCLIST", "MOTORCYCLIST", "WHEELED_RIDER", "BICYCLE", "MOTORCYCLE")
CATEGORY_TO_CLASS: dict[str, AgentClass] = {
    **{c: AgentClass.VEHICLE for c in _VEHICLE},
    **{c: AgentClass.PEDESTRIAN for c in _PEDESTRIAN},
    **{c: AgentClass.CYCLIST for c in _CYCLIST},
}
EGO_CATEGORY = "EGO_VEHICLE"
NO_MARK = "NONE"
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "qw", "qx", "qy", "qz", "tx_m", "ty_m")
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m")
TEXT_COLUMNS = ("track_uuid", "category")  # every other column is numeric
# Coordinates are rounded to this many decimals (1 mm) to recognise a boundary shared by two lanes.
DEDUP_DECIMALS = 3


def _read_feather(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    import pyarrow.feather as feather

    import pyarrow as pa

    if not path.exists():
        raise DataError(path, "file", "an existing feather file", "missing")
    check_regular(path, lambda expected, got: DataError(path, "file", expected, got), MAX_DATA_FILE_BYTES)  # no FIFO, no device
    try:
        try:  # Arrow IPC (feather v2): decompress batch by batch, counting, so a compressed bomb stops early
            reader = pa.ipc.open_file(str(path))
        except pa.ArrowInvalid:
            reader = None
        if reader is None:
            table = feather.read_table(path)  # feather v1: never compressed, bounded by the file size
        else:
            batches, total = [], 0
            for i in range(reader.num_record_batches):
                batch = reader.get_batch(i)
                total += batch.nbytes
                if total > MAX_TABLE_BYTES:
                    raise DataError(path, "feather", f"at most {MAX_TABLE_BYTES} bytes of columns once decompressed", "more")
                batches.append(batch)
            table = pa.Table.from_batches(batches, schema=reader.schema)
    except DataError:
        raise
    except Exception as exc:  # pyarrow raises several types (ArrowInvalid, OSError) for bad files
        raise DataError(path, "feather", "a complete Arrow/feather file", f"{type(exc).__name__}: {str(exc)[:80]}") from None
    out = {}
    for c in columns:
        if c not in table.column_names:
            raise DataError(path, c, "a column of that name", f"columns {table.column_names}")
        out[c] = table.column(c).to_numpy(zero_copy_only=False)
        if c not in TEXT_COLUMNS and out[c].dtype.kind not in "fiu":
            raise DataError(path, c, "a numeric column", f"{table.schema.field(c).type} values")
    if len(out["timestamp_ns"]) == 0:
        raise DataError(path, "timestamp_ns", "at least one row", "an empty table")
    return out


def _points(path: Path, field: str, pts: object) -> np.ndarray:
    """``[{x, y, z}, ...]`` -> ``[N, 2]`` float64, checked."""
    try:
        arr = np.array([[p["x"], p["y"]] for p in pts], dtype=np.float64)  # type: ignore[union-attr]
    except (TypeError, KeyError, ValueError):
        raise DataError(path, field, "a list of {x, y, z} points", type(pts).__name__) from None
    if arr.ndim != 2 or len(arr) < 2:
        raise DataError(path, field, ">= 2 points", len(arr))
    return require_finite(path, field, arr)


def _undirected_key(pts: np.ndarray) -> bytes:
    r = np.round(pts, DEDUP_DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    fwd, rev = r.tobytes(), r[::-1].tobytes()
    return min(fwd, rev)


def load_map(path: Path) -> tuple[list[MapElement], object]:
    """Map elements and the drivable (Multi)Polygon (city frame) of a ``log_map_archive`` file."""
    data = read_json(path, "an existing map JSON")
    if not isinstance(data, dict):
        raise DataError(path, "json", "an object with lane_segments/pedestrian_crossings/drivable_areas", type(data).__name__)
    for key in ("lane_segments", "pedestrian_crossings", "drivable_areas"):
        if not isinstance(data.get(key), dict):
            raise DataError(path, key, "an object keyed by id", type(data.get(key)).__name__)
        for eid, entry in data[key].items():
            if not isinstance(entry, dict):
                raise DataError(path, f"{key}.{eid}", "an object", type(entry).__name__)

    elements: list[MapElement] = []
    seen: set[bytes] = set()
    for lid, lane in sorted(data["lane_segments"].items()):
        for side in ("left", "right"):
            field = f"lane_segments.{lid}.{side}_lane_boundary"
            mark = lane.get(f"{side}_lane_mark_type")
            if not isinstance(mark, str):
                raise DataError(path, f"lane_segments.{lid}.{side}_lane_mark_type", "a mark type string", mark)
            pts = _points(path, field, lane.get(f"{side}_lane_boundary"))
            if mark == NO_MARK:
                continue
            key = _undirected_key(pts)
            if key in seen:
                continue
            seen.add(key)
            elements.append(MapElement(MapClass.DIVIDER, pts, element_id=f"lane_{lid}_{side}"))
    for cid, cross in sorted(data["pedestrian_crossings"].items()):
        e1 = _points(path, f"pedestrian_crossings.{cid}.edge1", cross.get("edge1"))
        e2 = _points(path, f"pedestrian_crossings.{cid}.edge2", cross.get("edge2"))
        elements.append(MapElement(MapClass.PED_CROSSING, np.concatenate([e1, e2[::-1]]), closed=True, element_id=f"crossing_{cid}"))
    polys = []
    for aid, area in sorted(data["drivable_areas"].items()):
        pts = _points(path, f"drivable_areas.{aid}.area_boundary", area.get("area_boundary"))
        if len(pts) < 3:
            raise DataError(path, f"drivable_areas.{aid}.area_boundary", ">= 3 points", len(pts))
        polys.append(shapely.make_valid(Polygon(pts)))
    drivable = shapely.union_all(polys) if polys else None
    if drivable is not None:
        # make_valid/union may leave stray lines or points; keep only the surfaces.
        parts = [g for g in getattr(drivable, "geoms", [drivable]) if g.geom_type in ("Polygon", "MultiPolygon")]
        drivable = shapely.union_all(parts) if parts else None
        if drivable is not None and drivable.is_empty:
            drivable = None
    elements.extend(outline_elements(drivable))
    return elements, drivable


def _find_one(path: Path, pattern: str, what: str) -> Path:
    hits = sorted(path.glob(pattern))
    if not hits:
        raise DataError(path, what, f"a file matching {pattern}", "none found")
    return hits[0]


class AV2Importer:
    """Reads one Argoverse 2 sensor log folder (see the module docstring)."""

    name = "av2"

    def can_read(self, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and (path / POSE_FILE).is_file()

    def discover(self, root: Path) -> list[Path]:
        root = Path(root)
        if self.can_read(root):
            return [root]
        return sorted(p.parent for p in root.rglob(POSE_FILE))

    # long: one log read in order (poses, sweep times, boxes into [A, T], Scene), every step checked against its file
    def load(self, path: Path) -> Scene:
        path = Path(path)
        if not path.is_dir():
            raise DataError(path, "log folder", "an existing AV2 log folder", "missing")
        ann_path = next((path / n for n in ANNOTATION_FILES if (path / n).is_file()), None)
        if ann_path is None:
            raise DataError(path, "annotations", f"one of {', '.join(ANNOTATION_FILES)}", "none found")
        ann = _read_feather(ann_path, ANNOTATION_COLUMNS)
        pose = _read_feather(path / POSE_FILE, POSE_COLUMNS)
        map_path = _find_one(path / "map", MAP_GLOB, "map")
        elements, drivable = load_map(map_path)

        # Ego poses -> sweep times.
        pt = pose["timestamp_ns"].astype(np.int64)
        order = np.argsort(pt, kind="stable")
        pt = pt[order]
        if np.any(np.diff(pt) <= 0):
            raise DataError(path / POSE_FILE, "timestamp_ns", "distinct timestamps", "duplicates")
        pxy = require_finite(path / POSE_FILE, "tx_m/ty_m", np.stack([pose["tx_m"], pose["ty_m"]], -1)[order])
        pq = require_finite(path / POSE_FILE, "qw/qx/qy/qz", np.stack([pose[k] for k in ("qw", "qx", "qy", "qz")], -1)[order])
        pyaw = np.unwrap(quaternion_yaw(*pq.T))

        # The timeline is every annotated sweep, EGO_VEHICLE rows included, so a sweep with no
        # other road user still counts; the ego rows are then dropped (the pose is the ego).
        sweeps = np.unique(ann["timestamp_ns"].astype(np.int64))
        keep = ann["category"] != EGO_CATEGORY
        ann = {k: v[keep] for k, v in ann.items()}
        frame = np.searchsorted(sweeps, ann["timestamp_ns"].astype(np.int64))
        if sweeps[0] < pt[0] or sweeps[-1] > pt[-1]:
            raise DataError(
                path / POSE_FILE, "timestamp_ns", f"poses covering the annotated sweeps {sweeps[0]}..{sweeps[-1]}", f"{pt[0]}..{pt[-1]}"
            )
        # Interpolate relative to the first pose so int64 nanoseconds keep their precision.
        rel = (sweeps - pt[0]).astype(np.float64)
        prel = (pt - pt[0]).astype(np.float64)
        ego_xy = np.stack([np.interp(rel, prel, pxy[:, 0]), np.interp(rel, prel, pxy[:, 1])], -1)
        ego_yaw_u = np.interp(rel, prel, pyaw)
        ego_yaw = (ego_yaw_u + np.pi) % (2 * np.pi) - np.pi
        t = (sweeps - sweeps[0]).astype(np.float64) * 1e-9
        check_frame_times(ann_path, "timestamp_ns", t)  # 10 Hz sweeps; a log with half of them is refused

        # Boxes: sweep ego frame -> city frame, gathered into [A, T].
        local = require_finite(ann_path, "tx_m/ty_m", np.stack([ann["tx_m"], ann["ty_m"]], -1))
        q = require_finite(ann_path, "qw/qx/qy/qz", np.stack([ann[k] for k in ("qw", "qx", "qy", "qz")], -1))
        size = require_finite(ann_path, "length_m/width_m", np.stack([ann["length_m"], ann["width_m"]], -1))
        if (size <= 0).any():
            raise DataError(ann_path, "length_m/width_m", "positive sizes", float(size.min()))
        yaw_f = ego_yaw_u[frame]
        c, s = np.cos(yaw_f), np.sin(yaw_f)
        world = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], -1) + ego_xy[frame]
        box_yaw = quaternion_yaw(*q.T) + yaw_f
        box_yaw = (box_yaw + np.pi) % (2 * np.pi) - np.pi

        ids, track = np.unique(ann["track_uuid"].astype(str), return_inverse=True)
        n_a, n_t = len(ids), len(sweeps)
        if np.unique(track * n_t + frame).size != len(track):
            raise DataError(ann_path, "track_uuid/timestamp_ns", "one box per track and sweep", "duplicate rows")
        agent_xy = np.zeros((n_a, n_t, 2))
        agent_yaw = np.zeros((n_a, n_t))
        valid = np.zeros((n_a, n_t), bool)
        agent_xy[track, frame] = world
        agent_yaw[track, frame] = box_yaw
        valid[track, frame] = True
        # A track's size is fixed in AV2; the median guards against an odd annotation.
        agent_size = np.stack([_group_median(track, size[:, j], n_a) for j in range(2)], -1)
        cats = ann["category"].astype(str)
        first_row = np.unique(track, return_index=True)[1]
        agent_cls = np.array([int(CATEGORY_TO_CLASS.get(cat, AgentClass.OTHER)) for cat in cats[first_row]], dtype=np.int64)

        city = map_path.stem.split("____")[-1].split("_")[0] if "____" in map_path.stem else ""
        return Scene(
            timestamps=t,
            ego_xy=ego_xy,
            ego_yaw=ego_yaw,
            agent_ids=[str(i) for i in ids],
            agent_cls=agent_cls,
            agent_xy=agent_xy,
            agent_yaw=agent_yaw,
            agent_size=agent_size,
            agent_vel=track_velocities(agent_xy, valid, t),
            agent_valid=valid,
            map_elements=elements,
            drivable=drivable,
            metadata=SceneMetadata(
                source="av2",
                scene_id=path.name,
                licence=LICENCE,
                city=city,
                extra={"log": path.name, "start_timestamp_ns": int(sweeps[0]), "categories": sorted(set(cats[first_row].tolist()))},
            ),
        )


def _group_median(group: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Median of ``values`` per group id in ``0..n-1`` (vectorised via a sort)."""
    order = np.lexsort((values, group))
    g, v = group[order], values[order]
    start = np.searchsorted(g, np.arange(n), "left")
    stop = np.searchsorted(g, np.arange(n), "right")
    lo = v[start + (stop - start - 1) // 2]
    hi = v[start + (stop - start) // 2]
    return 0.5 * (lo + hi)


IMPORTER = AV2Importer()
