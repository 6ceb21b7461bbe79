"""Full nuScenes (with cameras) through the official devkit -> uncad scenes, samples and camera records.

Needs the optional devkit (``nuscenes-devkit``; README "nuScenes with cameras" says how to install
it beside numpy 2 / shapely 2.2). It is imported only when a conversion runs.

What one conversion writes under ``out`` (no pickle anywhere, every file written atomically):

* ``scenes/<scene-name>.json`` + ``.npz``: each scene as a :class:`~uncad.scene.Scene` on its
  2 Hz keyframe timeline, world (global map) frame, in the project format of
  :mod:`uncad.data.real` (agents through instance tokens, map of DESIGN.md §3 within
  ``map_radius_m`` of the ego path). The raster (CPU) path can train on these directly.
* ``samples/``: the planning samples in the sample cache of :mod:`uncad.data.dataset`, built by
  :func:`uncad.data.samples.build_samples` (ego history/future, command, agents and futures,
  60 x 30 m map vectors, +-51.2 m drivable area, GT footprint conflicts). Their raster is empty
  (``[0, 1, 1]``): camera models read the images instead.
* ``cameras.npz``: per sample (same order) the six image paths relative to the dataroot,
  ``intrinsics [S, 6, 3, 3]`` and ``cam_to_ego [S, 6, 4, 4]`` (camera -> ego frame of the
  keyframe's reference sensor pose, so the small ego motion between a camera's exposure and
  the keyframe is compensated).
* ``manifest.json`` (last): counts, the split of each scene (the devkit's official lists), the
  absolute dataroot the image paths are relative to, and a summary of what was skipped and why.

Map layers (DESIGN.md §3) and how their records are found: :mod:`uncad.data.nuscenes_map`.
Reading a conversion back: :mod:`uncad.data.nuscenes_reader` (its names are importable from
here as well).

Frames: nuScenes ego poses are global (x east, y north); the ego origin is the rear axle.
Annotation sizes are ``[width, length, height]``; the Scene stores ``(length, width)``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from shapely.geometry import LineString, Point

from ..errors import ConfigError, DataError
from ..geometry import quaternion_yaw as _yaw
from ..safe_io import atomic_write
from ..scene import AgentClass, Inputs, Sample, Scene, SceneMetadata
from ..sim.perception import PerceptionConfig
from .base import track_velocities
from .cache import write_cache
from .nuscenes_map import MapIndex
from .nuscenes_reader import FORMAT_NAME, FORMAT_VERSION, _is_relative_inside
from .nuscenes_reader import CameraFrame, ConvertedNuScenes, collate_camera_samples, load_converted
from .nuscenes_reader import load_images
from .real import save_project_scene
from .samples import SampleConfig, SkipReport, build_samples

CAMERA_CHANNELS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
VERSIONS = ("v1.0-trainval", "v1.0-mini", "v1.0-test")
SOURCE = "nuscenes"
LICENCE = "nuScenes terms of use, CC BY-NC-SA 4.0 (non-commercial)"
EMPTY_RASTER_SHAPE = (0, 1, 1)  # camera samples carry no simulated raster

# Scene-level skip reasons (sample-level ones come from the sample builder).
SKIP_MAP = "map expansion file missing for the log's location"
SKIP_REFERENCE = "keyframe without the reference sensor"
SKIP_CAMERA = "keyframe without one of the cameras"
SKIP_IMAGE = "camera image file missing on disk"
SKIP_SHORT = "scene with fewer than 2 keyframes"


def _default_sample_config() -> SampleConfig:
    # Keyframes are the 2 Hz timeline: one keyframe per planning step.
    return SampleConfig(source_hz=2.0)


@dataclass(frozen=True)
class NuScenesConfig:
    """How a nuScenes conversion cuts scenes and samples.

    cameras           channels kept, in this order (the camera axis of every camera array)
    reference_channel the sensor whose keyframe ego pose is the sample's ego pose
    map_radius_m      map content kept within this distance of a scene's ego path (80 m covers
                      the corners of the +-51.2 m drivable patch, 72.4 m away, with margin)
    check_images      skip scenes whose camera files are missing under the dataroot
    sample            the sample builder's settings (``source_hz`` = 2: keyframes)
    seed              seed of the sample builder
    """

    cameras: tuple[str, ...] = CAMERA_CHANNELS
    reference_channel: str = "LIDAR_TOP"
    map_radius_m: float = 80.0
    check_images: bool = True
    sample: SampleConfig = field(default_factory=_default_sample_config)
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not self.cameras:
            raise ConfigError("NuScenesConfig.cameras: expected at least one camera channel, got none")
        if self.map_radius_m <= 0:
            raise ConfigError(f"NuScenesConfig.map_radius_m: expected > 0 metres, got {self.map_radius_m}")
        if self.sample.frames_per_step != 1:
            raise ConfigError(
                "NuScenesConfig.sample: expected one 2 Hz keyframe per step (source_hz * step_seconds = 1), "
                f"got {self.sample.frames_per_step}"
            )


# ----------------------------------------------------------------------------------------------
# Small geometry helpers (quaternions as nuScenes writes them: [w, x, y, z])
# ----------------------------------------------------------------------------------------------


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` of a unit quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_yaw(q) -> float:
    """Heading (rotation about z, radians, counter-clockwise from +x) of ``[w, x, y, z]``."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return float(_yaw(w, x, y, z))


def pose_matrix(translation, rotation) -> np.ndarray:
    """Homogeneous ``[4, 4]`` transform of a nuScenes record (translation [3], quaternion [4])."""
    m = np.eye(4)
    m[:3, :3] = quaternion_matrix(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def agent_class(category: str) -> AgentClass:
    """nuScenes category -> AgentClass: bicycles and motorcycles (ridden or not) are CYCLIST,
    other ``vehicle.*`` VEHICLE, ``human.pedestrian.*`` PEDESTRIAN, everything else OTHER."""
    if category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return AgentClass.CYCLIST
    if category.startswith("vehicle."):
        return AgentClass.VEHICLE
    if category.startswith("human.pedestrian"):
        return AgentClass.PEDESTRIAN
    return AgentClass.OTHER


# ----------------------------------------------------------------------------------------------
# One scene
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraTimeline:
    """Camera records of a scene's keyframes (T keyframes, N cameras).

    paths       [T, N] str, relative to the dataroot
    intrinsics  [T, N, 3, 3] float64 pixels (of the stored image)
    cam_to_ego  [T, N, 4, 4] float64 camera -> ego frame of the keyframe's reference pose
    """

    paths: np.ndarray
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray


class SceneSkipped(Exception):
    """A scene the converter leaves out; ``reason`` is one of the ``SKIP_*`` strings."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(reason)
        self.reason, self.detail = reason, detail


def _split_of(name: str, version: str) -> str:
    from nuscenes.utils.splits import create_splits_scenes

    keys = ("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "val", "test")
    splits = create_splits_scenes()
    for k in keys:
        if name in splits[k]:
            return k.replace("mini_", "")
    return "unlisted"


def convert_scene(nusc, maps: dict, scene_record: dict, config: NuScenesConfig = NuScenesConfig()) -> tuple[Scene, CameraTimeline]:
    """One devkit scene -> (Scene on the keyframe timeline, its cameras). Raises :class:`SceneSkipped`.

    ``maps`` maps a location name to its :class:`MapIndex` (missing -> skipped).
    """
    cfg = config
    log = nusc.get("log", scene_record["log_token"])
    location = log["location"]
    if location not in maps:
        raise SceneSkipped(SKIP_MAP, location)
    samples = _keyframes(nusc, scene_record)
    t = len(samples)
    ts = np.empty(t)
    ego_xy, ego_yaw = np.empty((t, 2)), np.empty(t)
    n = len(cfg.cameras)
    paths = np.empty((t, n), dtype=object)
    intr, c2e = np.empty((t, n, 3, 3)), np.empty((t, n, 4, 4))
    tracks: dict[str, dict] = {}
    for k, s in enumerate(samples):
        where = f"{scene_record['name']} keyframe {k}"
        ref_tok = s["data"].get(cfg.reference_channel)
        if ref_tok is None:
            raise SceneSkipped(SKIP_REFERENCE, where)
        ref_pose = nusc.get("ego_pose", nusc.get("sample_data", ref_tok)["ego_pose_token"])
        ts[k] = s["timestamp"] * 1e-6
        ego_xy[k] = ref_pose["translation"][:2]
        ego_yaw[k] = quaternion_yaw(ref_pose["rotation"])
        world_to_ref = np.linalg.inv(pose_matrix(ref_pose["translation"], ref_pose["rotation"]))
        for c, ch in enumerate(cfg.cameras):
            paths[k, c], intr[k, c], c2e[k, c] = _camera_record(nusc, s, ch, world_to_ref, cfg.check_images, where)
        _add_annotations(nusc, s, k, tracks)
    ids, cls, axy, ayaw, avalid, size = _agent_arrays(tracks, t)
    path = LineString(ego_xy) if len(np.unique(ego_xy, axis=0)) > 1 else Point(ego_xy[0])
    elements, drivable = maps[location].elements(path.buffer(cfg.map_radius_m))
    meta = SceneMetadata(
        source=SOURCE,
        scene_id=scene_record["name"],
        licence=LICENCE,
        city=location,
        extra={"scene_token": scene_record["token"], "log_token": log["token"], "split": _split_of(scene_record["name"], nusc.version)},
    )
    scene = Scene(
        timestamps=ts,
        ego_xy=ego_xy,
        ego_yaw=ego_yaw,
        agent_ids=ids,
        agent_cls=cls,
        agent_xy=axy,
        agent_yaw=ayaw,
        agent_size=size,
        agent_vel=track_velocities(axy, avalid, ts),
        agent_valid=avalid,
        map_elements=elements,
        drivable=drivable,
        metadata=meta,
        dt=cfg.sample.step_seconds,
    )
    return scene, CameraTimeline(paths=paths.astype(str), intrinsics=intr, cam_to_ego=c2e)


def _keyframes(nusc, scene_record: dict) -> list[dict]:
    """The scene's keyframe (``sample``) records in time order; a scene of fewer than 2 is skipped."""
    samples = []
    tok = scene_record["first_sample_token"]
    while tok:
        s = nusc.get("sample", tok)
        samples.append(s)
        tok = s["next"]
    if len(samples) < 2:
        raise SceneSkipped(SKIP_SHORT, scene_record["name"])
    return samples


def _camera_record(nusc, sample: dict, channel: str, world_to_ref: np.ndarray, check_images: bool, where: str) -> tuple:
    """``(image path, intrinsics [3, 3], cam_to_ego [4, 4])`` of one camera of a keyframe, its
    exposure's ego pose compensated (``world_to_ref``: world -> the keyframe's reference ego frame)."""
    sd_tok = sample["data"].get(channel)
    if sd_tok is None:
        raise SceneSkipped(SKIP_CAMERA, f"{where} {channel}")
    sd = nusc.get("sample_data", sd_tok)
    if not _is_relative_inside(str(sd["filename"])):
        raise DataError(
            Path(nusc.dataroot) / nusc.version / "sample_data.json",
            "filename",
            "a path inside the dataroot",
            str(sd["filename"])[:80],
        )
    if check_images and not os.path.isfile(os.path.join(nusc.dataroot, sd["filename"])):
        raise SceneSkipped(SKIP_IMAGE, sd["filename"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    cam_to_ego = world_to_ref @ pose_matrix(pose["translation"], pose["rotation"]) @ pose_matrix(cs["translation"], cs["rotation"])
    return sd["filename"], np.asarray(cs["camera_intrinsic"], dtype=np.float64), cam_to_ego


def _add_annotations(nusc, sample: dict, k: int, tracks: dict) -> None:
    """Add keyframe ``k``'s annotations to ``tracks`` (instance token -> class, poses per keyframe, size)."""
    for ann_tok in sample["anns"]:
        ann = nusc.get("sample_annotation", ann_tok)
        tr = tracks.setdefault(ann["instance_token"], {"cls": int(agent_class(ann["category_name"])), "frames": {}, "size": None})
        tr["frames"][k] = (ann["translation"][0], ann["translation"][1], quaternion_yaw(ann["rotation"]))
        tr["size"] = (ann["size"][1], ann["size"][0])  # nuScenes [w, l, h] -> (length, width)


def _agent_arrays(tracks: dict, t: int) -> tuple:
    """``(ids, cls [A], xy [A, T, 2], yaw [A, T], valid [A, T], size [A, 2])`` of the tracks over ``t`` keyframes."""
    ids = list(tracks)
    a = len(ids)
    axy, ayaw, avalid = np.zeros((a, t, 2)), np.zeros((a, t)), np.zeros((a, t), bool)
    for i, inst in enumerate(ids):
        for k, (x, y, yaw) in tracks[inst]["frames"].items():
            axy[i, k], ayaw[i, k], avalid[i, k] = (x, y), yaw, True
    size = np.array([tracks[i]["size"] for i in ids], dtype=np.float64).reshape(a, 2)
    size = np.maximum(size, 0.05)  # a few annotations have zero extents; Scene wants positive sizes
    cls = np.array([tracks[i]["cls"] for i in ids], dtype=np.int64)
    return ids, cls, axy, ayaw, avalid, size


def strip_raster(sample: Sample) -> Sample:
    """``sample`` with an empty raster (camera samples carry images, not a simulated raster)."""
    return replace(
        sample,
        inputs=Inputs(
            raster=np.zeros(EMPTY_RASTER_SHAPE, np.float32), ego_history=sample.inputs.ego_history, command=sample.inputs.command
        ),
    )


# ----------------------------------------------------------------------------------------------
# Whole dataset, in parallel workers
# ----------------------------------------------------------------------------------------------

_WORKER: dict = {}


def import_devkit() -> tuple:
    """``(NuScenes, NuScenesMap)`` from the optional devkit; ConfigError when it is not installed.

    The devkit's map module sets a global matplotlib style when first imported; importing it
    inside ``rc_context`` keeps the caller's plotting style untouched.
    """
    import matplotlib

    try:
        with matplotlib.rc_context():
            from nuscenes.map_expansion.map_api import NuScenesMap
            from nuscenes.nuscenes import NuScenes
    except ImportError as exc:
        raise ConfigError(
            f"nuscenes-devkit: expected the optional devkit to be importable (README 'nuScenes with cameras'), got {exc}"
        ) from None
    return NuScenes, NuScenesMap


def _load_devkit(dataroot: str, version: str, locations) -> tuple:
    NuScenes, NuScenesMap = import_devkit()  # noqa: N806 - the devkit's class names
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    maps = {}
    for loc in sorted(locations or {nusc.get("log", s["log_token"])["location"] for s in nusc.scene}):
        if os.path.isfile(os.path.join(dataroot, "maps", "expansion", f"{loc}.json")):
            maps[loc] = MapIndex(NuScenesMap(dataroot=dataroot, map_name=loc))
    return nusc, maps


def _worker_init(dataroot: str, version: str, config: NuScenesConfig, out: str) -> None:
    if "nusc" not in _WORKER:  # inherited through fork when the parent loaded it
        _WORKER["nusc"], _WORKER["maps"] = _load_devkit(dataroot, version, None)
    _WORKER["config"], _WORKER["out"] = config, out


def _convert_one(scene_token: str):
    """Worker: one scene -> (name, split, samples, camera arrays, skip report) or a skip."""
    nusc, maps, cfg, out = _WORKER["nusc"], _WORKER["maps"], _WORKER["config"], Path(_WORKER["out"])
    rec = nusc.get("scene", scene_token)
    try:
        scene, cams = convert_scene(nusc, maps, rec, cfg)
    except SceneSkipped as exc:
        return {"name": rec["name"], "skipped": exc.reason, "detail": exc.detail}
    save_project_scene(scene, out / "scenes" / f"{rec['name']}.json")
    samples, report = build_samples(scene, cfg.sample, PerceptionConfig(), cfg.seed)
    frames = np.array([s.meta.frame for s in samples], dtype=np.int64)
    return {
        "name": rec["name"],
        "split": scene.metadata.extra["split"],
        "samples": [strip_raster(s) for s in samples],
        "report": report,
        "paths": cams.paths[frames],
        "intrinsics": cams.intrinsics[frames],
        "cam_to_ego": cams.cam_to_ego[frames],
    }


@dataclass
class ConvertSummary:
    """What a conversion produced and what it left out (``skipped_scenes``: reason -> scene names)."""

    scenes: int = 0
    samples: int = 0
    skipped_scenes: dict = field(default_factory=dict)
    skipped_samples: dict = field(default_factory=dict)
    splits: dict = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = [
            f"converted {self.scenes} scenes into {self.samples} samples "
            f"({', '.join(f'{k}: {v}' for k, v in sorted(self.splits.items())) or 'no split'})"
        ]
        for reason, names in sorted(self.skipped_scenes.items()):
            out.append(f"skipped {len(names)} scenes: {reason} (e.g. {names[0]})")
        for reason, count in sorted(self.skipped_samples.items()):
            out.append(f"skipped {count} keyframes: {reason}")
        return out


def convert_nuscenes(
    dataroot: str | Path,
    version: str,
    out: str | Path,
    workers: int = 1,
    config: NuScenesConfig = NuScenesConfig(),
    scene_names: list[str] | None = None,
    progress: bool = False,
) -> ConvertSummary:
    """Convert a nuScenes release at ``dataroot`` into ``out`` (module docstring), with ``workers`` processes.

    ``scene_names`` limits the conversion to those scenes (default: every scene of ``version``);
    ``progress`` shows a per-scene progress bar on stderr.
    """
    if version not in VERSIONS:
        raise ConfigError(f"convert nuscenes --version: expected one of {', '.join(VERSIONS)}, got {version!r}")
    dataroot, out = Path(dataroot), Path(out)
    if not (dataroot / version).is_dir():
        raise DataError(dataroot / version, "tables", f"the {version} JSON tables of a nuScenes dataroot", "missing")
    if workers < 1:
        raise ConfigError(f"convert nuscenes --workers: expected >= 1, got {workers}")
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    results = _convert_scenes(dataroot, version, out, workers, config, scene_names, progress)
    summary, scene_rows, samples, report, cams = _merge_results(results)
    _write_conversion(out, dataroot, version, config, summary, scene_rows, samples, report, cams)
    return summary


def _convert_scenes(dataroot: Path, version: str, out: Path, workers: int, config: NuScenesConfig, scene_names, progress: bool) -> list:
    """The result of :func:`_convert_one` for every scene (by name), in ``workers`` processes."""
    from tqdm import tqdm

    _WORKER["nusc"], _WORKER["maps"] = _load_devkit(str(dataroot), version, None)
    nusc = _WORKER["nusc"]
    records = [s for s in nusc.scene if scene_names is None or s["name"] in scene_names]
    for rec in records:  # names become output file names: they must not reach outside ``out``
        name = str(rec["name"])
        if name in ("", ".", "..") or Path(name).name != name or "\\" in name:
            raise DataError(dataroot / version / "scene.json", "name", "a plain scene name (no folder part)", name[:80])
    tokens = [s["token"] for s in sorted(records, key=lambda s: s["name"])]
    try:
        bar = dict(total=len(tokens), desc="nuScenes scenes", unit="scene", disable=not progress)
        if workers == 1:
            _worker_init(str(dataroot), version, config, str(out))
            return [_convert_one(t) for t in tqdm(tokens, **bar)]
        # fork shares the loaded tables with the workers; spawn (no fork) loads them per worker.
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        with ctx.Pool(workers, initializer=_worker_init, initargs=(str(dataroot), version, config, str(out))) as pool:
            return list(tqdm(pool.imap(_convert_one, tokens, chunksize=1), **bar))  # imap keeps the scene order
    finally:
        _WORKER.clear()


def _merge_results(results: list) -> tuple:
    """``(summary, manifest scene rows, samples, skip report, camera arrays per scene)`` of the scenes' results."""
    summary = ConvertSummary()
    samples, report = [], SkipReport()
    cams = {"paths": [], "intrinsics": [], "cam_to_ego": []}
    scene_rows = []
    for r in results:
        if "skipped" in r:
            summary.skipped_scenes.setdefault(r["skipped"], []).append(r["name"])
            scene_rows.append({"name": r["name"], "skipped": r["skipped"], "detail": r["detail"]})
            continue
        summary.scenes += 1
        summary.splits[r["split"]] = summary.splits.get(r["split"], 0) + len(r["samples"])
        scene_rows.append({"name": r["name"], "split": r["split"], "samples": len(r["samples"]), "scene_file": f"scenes/{r['name']}.json"})
        samples.extend(r["samples"])
        report.merge(r["report"])
        for k in cams:
            cams[k].append(r[k])
    summary.samples = len(samples)
    summary.skipped_samples = dict(Counter(report.counts))
    return summary, scene_rows, samples, report, cams


def _write_conversion(
    out: Path,
    dataroot: Path,
    version: str,
    config: NuScenesConfig,
    summary: ConvertSummary,
    scene_rows: list,
    samples: list,
    report,
    cams: dict,
) -> None:
    """``samples/``, ``cameras.npz`` and, last, ``manifest.json`` of a conversion (module docstring)."""
    n = len(config.cameras)
    arrays = {
        "channels": np.array(config.cameras),
        "sample_id": np.array([s.meta.sample_id for s in samples], dtype=str).reshape(-1),
        "paths": np.concatenate(cams["paths"]) if samples else np.zeros((0, n), dtype="<U1"),
        "intrinsics": np.concatenate(cams["intrinsics"]) if samples else np.zeros((0, n, 3, 3)),
        "cam_to_ego": np.concatenate(cams["cam_to_ego"]) if samples else np.zeros((0, n, 4, 4)),
    }

    def write_npz(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    write_cache(out / "samples", samples, report, {"source": SOURCE, "nuscenes_version": version})
    atomic_write(out / "cameras.npz", write_npz)
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "nuscenes_version": version,
        "licence": LICENCE,
        # where the camera images are: camera data sources (uncad.data.sources) read them from here
        "dataroot": str(dataroot.resolve()),
        "config": json.loads(json.dumps(asdict(config), default=list)),
        "scenes": scene_rows,
        "summary": {
            "scenes": summary.scenes,
            "samples": summary.samples,
            "splits": summary.splits,
            "skipped_scenes": summary.skipped_scenes,
            "skipped_samples": summary.skipped_samples,
        },
    }
    atomic_write(out / "manifest.json", lambda tmp: tmp.write_text(json.dumps(manifest, indent=1)))


__all__ = [
    "CAMERA_CHANNELS",
    "NuScenesConfig",
    "import_devkit",
    "MapIndex",
    "CameraTimeline",
    "SceneSkipped",
    "convert_scene",
    "convert_nuscenes",
    "ConvertSummary",
    "CameraFrame",
    "ConvertedNuScenes",
    "load_converted",
    "load_images",
    "collate_camera_samples",
    "agent_class",
    "quaternion_yaw",
    "quaternion_matrix",
    "pose_matrix",
]
