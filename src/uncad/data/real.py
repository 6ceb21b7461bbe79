"""The real driving data shipped with uncad, in the project's own safe format, and its splits.

Format (one scene = two files side by side, no pickle anywhere):

* ``<name>.json``: ``format``/``version``, ``metadata`` (source, scene_id, licence, city, extra),
  ``dt``, ``agent_ids``, ``map_ids``, and ``arrays`` (the ``.npz`` file name).
* ``<name>.npz`` (read with ``allow_pickle=False``): the Scene arrays (``timestamps``, ``ego_xy``,
  ``ego_yaw``, ``agent_cls``, ``agent_xy``, ``agent_yaw``, ``agent_size``, ``agent_vel``,
  ``agent_valid``), the map as ragged arrays (``map_points [P, 2]``, ``map_offsets [M + 1]``,
  ``map_cls [M]``, ``map_closed [M]``) and the drivable area as WKB bytes (``drivable_wkb``,
  exact float64; empty when unknown).

The shipped copies live in ``data/real/`` of the repository (``UNCAD_DATA_DIR`` overrides the
location); ``scripts/convert_real_data.py`` makes them from the raw logs, cropping each map
to the region the ego can see over the log (:func:`crop_scene`).

Splits are made of whole logs (a window cut from a log stays in that log's split):

* ``real-val``: AV2 log ``7fab2350`` (Pittsburgh), nuScenes ``scene-0655`` and ``scene-0757``
  (Boston; both moving).
* ``real-train``: every other shipped log: AV2 ``3b3570b4`` (Miami), ``3bffdcff``, ``adcf7d18``
  (Pittsburgh); nuScenes ``scene-0061``, ``scene-0103`` with its two ``with_crosswalks``
  windows, ``scene-0553`` and ``scene-1100`` (ego parked or nearly so).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from ..errors import ConfigError, DataError
from ..safe_io import atomic_write, check_npz
from ..scene import MapElement, Scene, SceneMetadata
from .base import read_json

FORMAT_NAME = "uncad-scene"
FORMAT_VERSION = 1
DATA_DIR_ENV = "UNCAD_DATA_DIR"
SCENE_ARRAYS = ("timestamps", "ego_xy", "ego_yaw", "agent_cls", "agent_xy", "agent_yaw", "agent_size", "agent_vel", "agent_valid")
MAP_ARRAYS = ("map_points", "map_offsets", "map_cls", "map_closed", "drivable_wkb")

VAL_LOGS = frozenset({"7fab2350-7eaf-3b7e-a39d-6937a4c1bede", "scene-0655", "scene-0757"})
TRAIN_LOGS = frozenset(
    {
        "3b3570b4-7b0b-3268-a571-b0889dbf40b6",
        "3bffdcff-c3a7-38b6-a0f2-64196d130958",
        "adcf7d18-0510-35b0-a2fa-b4cea13a6d76",
        "scene-0061",
        "scene-0103",
        "scene-0553",
        "scene-1100",
    }
)
SPLITS = {"real-train": TRAIN_LOGS, "real-val": VAL_LOGS}
REAL_SPECS = ("real-train", "real-val", "real-all")  # the data specs of the shipped logs (uncad.data.splits)


@dataclass(frozen=True)
class CropConfig:
    """Map cropping for the shipped copies.

    ``radius_m``: keep map content within this distance of the ego path. 80 m covers the
    corners of the +-51.2 m drivable patch (72.4 m from the ego) with margin.
    """

    radius_m: float = 80.0


def data_dir() -> Path:
    """Folder of the shipped scenes: ``$UNCAD_DATA_DIR`` or ``<repo>/data/real``."""
    env = os.environ.get(DATA_DIR_ENV)
    return Path(env) if env else Path(__file__).resolve().parents[3] / "data" / "real"


# ----------------------------------------------------------------------------------------------
# Cropping
# ----------------------------------------------------------------------------------------------


def _line_pieces(geom) -> list[np.ndarray]:
    """Coordinates of every LineString piece in a clip result (points and empties dropped)."""
    if geom.is_empty:
        return []
    if geom.geom_type == "LineString":
        return [np.asarray(geom.coords, dtype=np.float64)[:, :2]]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _line_pieces(g)]
    return []


def crop_scene(scene: Scene, config: CropConfig = CropConfig()) -> Scene:
    """``scene`` with its map reduced to within ``config.radius_m`` of the ego path.

    Open polylines are clipped (a piece that leaves and re-enters becomes several elements,
    ids suffixed ``#k``); closed outlines (crossings, boundary rings) entirely inside are kept
    closed, partly inside ones become their clipped open pieces; the drivable area is
    intersected with the region. Timeline and agents are unchanged.
    """
    path = LineString(scene.ego_xy) if len(np.unique(scene.ego_xy, axis=0)) > 1 else Point(scene.ego_xy[0])
    region = path.buffer(config.radius_m)
    shapely.prepare(region)
    out: list[MapElement] = []
    for el in scene.map_elements:
        pts = np.concatenate([el.points, el.points[:1]]) if el.closed else el.points
        line = LineString(pts)
        if not region.intersects(line):
            continue
        if region.contains(line):
            out.append(el)
            continue
        pieces = [p for p in _line_pieces(region.intersection(line)) if len(p) >= 2]
        out.extend(MapElement(el.cls, p, closed=False, element_id=f"{el.element_id}#{k}") for k, p in enumerate(pieces))
    drivable = scene.drivable
    if drivable is not None:
        drivable = drivable.intersection(region)
        parts = [g for g in getattr(drivable, "geoms", [drivable]) if g.geom_type in ("Polygon", "MultiPolygon") and not g.is_empty]
        drivable = shapely.union_all(parts) if parts else None
    return Scene(**{**_scene_fields(scene), "map_elements": out, "drivable": drivable})


def _scene_fields(scene: Scene) -> dict:
    return {f: getattr(scene, f) for f in scene.__dataclass_fields__}


# ----------------------------------------------------------------------------------------------
# Project format: write / read
# ----------------------------------------------------------------------------------------------


def save_project_scene(scene: Scene, json_path: str | Path) -> Path:
    """Write ``scene`` as ``<name>.json`` + ``<name>.npz`` (atomically). Returns the JSON path."""
    json_path = Path(json_path)
    if json_path.suffix != ".json":
        raise DataError(json_path, "path", "a .json file name", json_path.suffix)
    npz_path = json_path.with_suffix(".npz")
    els = scene.map_elements
    counts = np.array([len(e.points) for e in els], dtype=np.int64)
    arrays = {name: getattr(scene, name) for name in SCENE_ARRAYS}
    arrays["map_points"] = np.concatenate([e.points for e in els]) if els else np.zeros((0, 2))
    arrays["map_offsets"] = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    arrays["map_cls"] = np.array([int(e.cls) for e in els], dtype=np.int64)
    arrays["map_closed"] = np.array([e.closed for e in els], dtype=bool)
    wkb = b"" if scene.drivable is None else shapely.to_wkb(scene.drivable)
    arrays["drivable_wkb"] = np.frombuffer(wkb, dtype=np.uint8)
    md = scene.metadata
    doc = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "arrays": npz_path.name,
        "dt": scene.dt,
        "metadata": {"source": md.source, "scene_id": md.scene_id, "licence": md.licence, "city": md.city, "extra": md.extra},
        "agent_ids": list(scene.agent_ids),
        "map_ids": [e.element_id for e in els],
    }

    def write_npz(tmp: Path) -> None:
        with open(tmp, "wb") as fh:  # a file object: np.savez would append ".npz" to a name
            np.savez_compressed(fh, **arrays)

    atomic_write(npz_path, write_npz)
    atomic_write(json_path, lambda tmp: tmp.write_text(json.dumps(doc, indent=1, sort_keys=True)))
    return json_path


def load_project_scene(path: str | Path) -> Scene:
    """Read a scene in the project format (``path`` is its ``.json`` or ``.npz``).

    Raises :class:`DataError` naming the file and field for missing, truncated or malformed
    files; the arrays are then validated by :class:`Scene` itself.
    """
    json_path = Path(path).with_suffix(".json")
    doc = read_json(json_path, "an existing scene JSON")
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise DataError(json_path, "format", f"'{FORMAT_NAME}'", doc.get("format") if isinstance(doc, dict) else type(doc).__name__)
    if doc.get("version") != FORMAT_VERSION:
        raise DataError(json_path, "version", str(FORMAT_VERSION), doc.get("version"))
    for key, kind in (("arrays", str), ("dt", (int, float)), ("metadata", dict), ("agent_ids", list), ("map_ids", list)):
        if not isinstance(doc.get(key), kind):
            raise DataError(json_path, key, "a " + getattr(kind, "__name__", "number"), type(doc.get(key)).__name__)
    md = doc["metadata"]
    for key in ("source", "scene_id", "licence"):
        if not isinstance(md.get(key), str):
            raise DataError(json_path, f"metadata.{key}", "a string", type(md.get(key)).__name__)
    # The arrays live beside the JSON: a name with a folder part ("../x.npz", "/etc/x") would
    # make the scene read a file elsewhere.
    if doc["arrays"] in ("", ".", "..") or Path(doc["arrays"]).name != doc["arrays"] or "\\" in doc["arrays"]:
        raise DataError(json_path, "arrays", "a file name beside the JSON (no folder part)", repr(doc["arrays"])[:80])
    npz_path = json_path.with_name(doc["arrays"])
    if npz_path.exists() and npz_path.resolve().parent != json_path.resolve().parent:
        raise DataError(npz_path, "arrays", "a file in the scene's own folder, not a link to another folder", str(npz_path.resolve())[:80])
    if npz_path.exists():  # sizes from the zip/npy headers before anything is inflated
        check_npz(npz_path, lambda expected, got: DataError(npz_path, "npz", expected, got))
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            missing = [k for k in SCENE_ARRAYS + MAP_ARRAYS if k not in z.files]
            if missing:
                raise DataError(npz_path, missing[0], "an array of that name", "missing")
            arr = {k: z[k] for k in SCENE_ARRAYS + MAP_ARRAYS}
    except FileNotFoundError:
        raise DataError(npz_path, "file", "an existing scene .npz", "missing") from None
    except DataError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError (pickled object refused)
        raise DataError(
            npz_path, "npz", "a complete numpy .npz archive without pickled objects", f"{type(exc).__name__}: {str(exc)[:80]}"
        ) from None
    for k in SCENE_ARRAYS + ("map_points",):
        if arr[k].dtype.kind == "f" and not np.isfinite(arr[k]).all():
            raise DataError(npz_path, k, "finite values", "NaN or inf")
    off, cls, closed, pts = arr["map_offsets"], arr["map_cls"], arr["map_closed"], arr["map_points"]
    m = len(cls)
    if (
        len(off) != m + 1
        or len(closed) != m
        or len(doc["map_ids"]) != m
        or (m and (off[0] != 0 or off[-1] != len(pts) or np.any(np.diff(off) < 2)))
        or pts.ndim != 2
    ):
        raise DataError(npz_path, "map_offsets", f"M + 1 increasing offsets into map_points, M = {m} elements of >= 2 points", off.shape)
    try:
        elements = [
            MapElement(int(c), pts[a:b].astype(np.float64), bool(cl), str(i))
            for c, cl, a, b, i in zip(cls, closed, off[:-1], off[1:], doc["map_ids"])
        ]
        wkb = arr["drivable_wkb"].tobytes()
        drivable = shapely.from_wkb(wkb) if wkb else None
        return Scene(
            **{k: arr[k] for k in SCENE_ARRAYS},
            agent_ids=[str(a) for a in doc["agent_ids"]],
            map_elements=elements,
            drivable=drivable,
            metadata=SceneMetadata(
                source=md["source"],
                scene_id=md["scene_id"],
                licence=md["licence"],
                city=str(md.get("city", "")),
                extra=dict(md.get("extra", {})),
            ),
            dt=float(doc["dt"]),
        )
    except DataError:
        raise
    except (ValueError, shapely.errors.ShapelyError) as exc:  # ContractError is a ValueError
        raise DataError(npz_path, "scene", "arrays that satisfy the Scene contract", str(exc)[:120]) from None


class ProjectImporter:
    """Reads scenes in the project format (``<name>.json`` beside ``<name>.npz``)."""

    name = "project"

    def can_read(self, path: Path) -> bool:
        path = Path(path)
        return (
            path.is_file()
            and path.suffix in (".json", ".npz")
            and path.with_suffix(".json").is_file()
            and path.with_suffix(".npz").is_file()
        )

    def discover(self, root: Path) -> list[Path]:
        root = Path(root)
        if self.can_read(root):
            return [root.with_suffix(".json")]
        return sorted(p for p in root.rglob("*.json") if p.with_suffix(".npz").is_file())

    def load(self, path: Path) -> Scene:
        return load_project_scene(path)


IMPORTER = ProjectImporter()


# ----------------------------------------------------------------------------------------------
# Shipped scenes and splits
# ----------------------------------------------------------------------------------------------


def list_real_scenes(root: str | Path | None = None) -> list[Path]:
    """JSON paths of every shipped scene under ``root`` (default :func:`data_dir`), sorted."""
    root = Path(root) if root is not None else data_dir()
    if not root.is_dir():
        raise DataError(root, "data folder", f"the shipped real data (set {DATA_DIR_ENV} to its location)", "missing")
    return IMPORTER.discover(root)


def scene_log(scene: Scene) -> str:
    """The log a scene was cut from (splits are made of whole logs): :attr:`SceneMetadata.log`."""
    return scene.metadata.log


def load_split(name: str, root: str | Path | None = None) -> list[Scene]:
    """Scenes of the split ``name`` (``real-train`` or ``real-val``), sorted by scene id."""
    if name not in SPLITS:
        raise ConfigError(f"split: expected one of {', '.join(sorted(SPLITS))}, got {name!r}")
    scenes = [load_project_scene(p) for p in list_real_scenes(root)]
    return sorted((s for s in scenes if scene_log(s) in SPLITS[name]), key=lambda s: s.metadata.scene_id)
