"""The PyTorch dataset over planning samples: augmentation, an on-disk sample cache, loaders.

- :class:`PlanningDataset` yields :class:`uncad.scene.Sample` objects; batch them with
  :func:`uncad.batch.collate` (``make_loader`` does). Augmentation (:class:`AugmentConfig`) is
  drawn from ``(seed, epoch, index)``, so a sample is augmented the same way whatever worker
  loads it; call :func:`set_epoch` each epoch to draw new augmentations.
- :func:`cached_samples` builds the samples of a data spec once and keeps them on disk: one
  compressed ``.npz`` per shard (``allow_pickle=False``: no pickle anywhere; drivable areas as
  hex WKB strings, because WKT text does not round-trip every float64 exactly) and a ``manifest.json`` listing the shards with their SHA-256.
  Every file is written to a temporary name and moved into place with ``os.replace``; the
  manifest is written last, so a crash leaves either a complete cache or none (temporary files
  are never read). The cache folder name is a hash of the spec, both configs, the seed, the
  (name, size, mtime) of the files the spec reads and the code that builds samples.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import random
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from .. import __version__
from ..batch import collate
from ..errors import ConfigError, DataError
from ..geometry import wrap_angle
from ..safe_io import check_npz
from ..scene import Command, Inputs, Sample, SampleMeta, Targets
from ..sim.perception import PerceptionConfig, ego_to_raster, raster_to_ego
from .base import read_json
from .samples import SampleConfig, SkipReport

CACHE_FORMAT = "uncad-sample-cache"
CACHE_VERSION = 1
SHARD_SIZE = 256  # samples per .npz shard


# ----------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation of whole samples (ego frame).

    rotate_max_rad  rotate the sample about the ego by an angle uniform in [-max, max] (0 = off).
                    Rotated map points may lie up to ``max * 33.5 m`` outside the ROI corners.
                    The command is kept: the route intent does not change with a small rotation.
    mirror_prob     probability of mirroring y -> -y (LEFT and RIGHT commands swap)
    """

    rotate_max_rad: float = 0.0
    mirror_prob: float = 0.0

    def __post_init__(self) -> None:
        if self.rotate_max_rad < 0:
            raise ConfigError(f"AugmentConfig.rotate_max_rad: expected >= 0, got {self.rotate_max_rad}")
        if not 0.0 <= self.mirror_prob <= 1.0:
            raise ConfigError(f"AugmentConfig.mirror_prob: expected a probability in [0, 1], got {self.mirror_prob}")

    @property
    def enabled(self) -> bool:
        return self.rotate_max_rad > 0 or self.mirror_prob > 0


_SWAP_LR = {int(Command.LEFT): int(Command.RIGHT), int(Command.RIGHT): int(Command.LEFT), int(Command.STRAIGHT): int(Command.STRAIGHT)}


def _map_xy(a: np.ndarray, fn) -> np.ndarray:
    """Apply ``fn`` to the ``[..., 2]`` positions of ``a`` and return float32."""
    return fn(a.astype(np.float64)).astype(np.float32)


def _transform_sample(sample: Sample, xy_fn, yaw_fn, raster: np.ndarray, command: int) -> Sample:
    """A copy of ``sample`` with positions mapped by ``xy_fn``, yaws by ``yaw_fn`` (masked entries stay 0)."""
    t = sample.targets

    def boxes(b: np.ndarray, mask: np.ndarray) -> np.ndarray:
        out = b.astype(np.float64).copy()
        out[..., :2] = xy_fn(out[..., :2])
        out[..., 2] = yaw_fn(out[..., 2])
        return np.where(mask[..., None], out, 0.0).astype(np.float32)

    drivable = None if t.drivable is None else shapely.transform(t.drivable, xy_fn)
    targets = dataclasses.replace(
        t,
        ego_future=np.where(t.ego_future_mask[:, None], _map_xy(t.ego_future, xy_fn), 0.0).astype(np.float32),
        ego_future_yaw=np.where(t.ego_future_mask, yaw_fn(t.ego_future_yaw.astype(np.float64)), 0.0).astype(np.float32),
        agent_boxes=boxes(t.agent_boxes, np.ones(len(t.agent_boxes), bool)),
        agent_vel=_map_xy(t.agent_vel, lambda v: xy_fn(v) - xy_fn(np.zeros_like(v))),  # linear part only
        agent_future=np.where(t.agent_future_mask[..., None], _map_xy(t.agent_future, xy_fn), 0.0).astype(np.float32),
        map_points=_map_xy(t.map_points, xy_fn),
        drivable=drivable,
        obstacle_boxes=boxes(t.obstacle_boxes, t.obstacle_mask),
    )
    inputs = Inputs(raster=raster, ego_history=_map_xy(sample.inputs.ego_history, xy_fn), command=command)
    return Sample(inputs=inputs, targets=targets, meta=sample.meta)


def mirror_sample(sample: Sample) -> Sample:
    """Mirror y -> -y: positions, yaws (-> -yaw), drivable area, raster columns; LEFT <-> RIGHT."""
    flip = lambda p: p * np.array([1.0, -1.0])  # noqa: E731
    raster = np.ascontiguousarray(sample.inputs.raster[:, :, ::-1])
    return _transform_sample(sample, flip, lambda y: wrap_angle(-y), raster, _SWAP_LR[int(sample.inputs.command)])


def rotate_sample(sample: Sample, angle: float, perception_config: PerceptionConfig = PerceptionConfig()) -> Sample:
    """Rotate the whole sample counter-clockwise by ``angle`` radians about the ego (origin).

    The raster is resampled bilinearly about the ego pixel (pixels rotated in from outside the
    raster are 0, i.e. not visible); ``perception_config`` gives its pixel <-> metre mapping.
    """
    c, s = np.cos(angle), np.sin(angle)
    rot = lambda p: np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1)  # noqa: E731
    unrot = lambda p: np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1]], -1)  # noqa: E731
    # Affine map output pixel (col, row) -> source pixel (col, row), from three reference pixels.
    dst_rc = np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    src_rc = ego_to_raster(unrot(raster_to_ego(dst_rc, perception_config)), perception_config)
    m = _affine_from_points(dst_rc[:, ::-1], src_rc[:, ::-1])
    r = sample.inputs.raster
    hwc = np.ascontiguousarray(r.transpose(1, 2, 0))
    warped = cv2.warpAffine(hwc, m, (r.shape[2], r.shape[1]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0)
    raster = np.ascontiguousarray(warped.reshape(r.shape[1], r.shape[2], r.shape[0]).transpose(2, 0, 1)).astype(np.float32)
    return _transform_sample(sample, rot, lambda y: wrap_angle(y + angle), raster, int(sample.inputs.command))


def _affine_from_points(src_uv: np.ndarray, dst_uv: np.ndarray) -> np.ndarray:
    """The 2x3 affine matrix taking three points ``src_uv`` to ``dst_uv``."""
    a = np.concatenate([src_uv, np.ones((3, 1))], 1)
    return np.linalg.solve(a, dst_uv).T.astype(np.float64)


class PlanningDataset(Dataset):
    """Samples, optionally augmented; items are :class:`uncad.scene.Sample`.

    ``perception_config`` must be the one that rendered the rasters (rotation needs its pixel
    mapping).
    """

    def __init__(
        self,
        samples: list,
        augment: AugmentConfig = AugmentConfig(),
        seed: int = 0,
        perception_config: PerceptionConfig = PerceptionConfig(),
    ) -> None:
        self.samples = list(samples)
        self.augment = augment
        self.seed = int(seed)
        self.perception_config = perception_config
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> Sample:
        sample = self.samples[index]
        if not self.augment.enabled:
            return sample
        rng = np.random.default_rng([self.seed & 0xFFFFFFFF, self.epoch, int(index)])
        mirror = rng.random() < self.augment.mirror_prob
        angle = rng.uniform(-self.augment.rotate_max_rad, self.augment.rotate_max_rad)
        if mirror:
            sample = mirror_sample(sample)
        if self.augment.rotate_max_rad > 0:
            sample = rotate_sample(sample, angle, self.perception_config)
        return sample


def worker_init_fn(worker_id: int) -> None:
    """Seed NumPy's and Python's global generators from the worker's torch seed; one OpenCV thread.

    Without it every worker would start from the same global NumPy state. (The dataset's own
    augmentation does not use global state; this protects any code that does.)
    """
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)
    cv2.setNumThreads(1)  # one thread per worker: the workers already use the cores


def make_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool = True,
    num_workers: int = 0,
    distributed: bool = False,
    seed: int = 0,
    drop_last: bool = False,
) -> DataLoader:
    """A DataLoader yielding ``(InputBatch, TargetBatch)``.

    ``distributed=True`` shards the data across the ranks of the initialised process group with
    a :class:`DistributedSampler` (shuffled with ``seed``). Call :func:`set_epoch` every epoch.
    """
    if batch_size < 1:
        raise ConfigError(f"make_loader.batch_size: expected >= 1, got {batch_size}")
    sampler = DistributedSampler(dataset, shuffle=shuffle, seed=seed, drop_last=drop_last) if distributed else None
    generator = torch.Generator().manual_seed(int(seed))
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle and sampler is None,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate,
        worker_init_fn=worker_init_fn,
        generator=generator,
        drop_last=drop_last,
    )


def set_epoch(loader: DataLoader, epoch: int) -> None:
    """New shuffling (distributed sampler) and new augmentations for ``epoch``."""
    if isinstance(loader.sampler, DistributedSampler):
        loader.sampler.set_epoch(epoch)
    if hasattr(loader.dataset, "set_epoch"):
        loader.dataset.set_epoch(epoch)


# ----------------------------------------------------------------------------------------------
# On-disk cache
# ----------------------------------------------------------------------------------------------


_PACKAGE = Path(__file__).resolve().parents[1]  # src/uncad


def _code_fingerprint() -> str:
    """Hash of the code that makes samples: every importer, the procedural world, the sample
    builder, the perception simulator, this serializer and the contract (not the CLIs)."""
    files = sorted(p for p in [*(_PACKAGE / "data").rglob("*.py"), *(_PACKAGE / "sim").rglob("*.py"), _PACKAGE / "scene.py", _PACKAGE / "geometry.py"] if p.name != "cli.py")
    h = hashlib.sha256(__version__.encode())
    for path in files:
        h.update(path.relative_to(_PACKAGE).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _data_fingerprint(spec: str) -> list:
    """(name, size, mtime) of the files a spec reads, so re-converted or edited logs miss the cache.

    Procedural specs read no files (the generator's code is in the code fingerprint).
    """
    from .splits import REAL_SPECS

    if spec in REAL_SPECS:
        from .real import data_dir

        root = data_dir()
    elif Path(spec).exists():
        root = Path(spec)
    else:
        return []
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    return [[p.as_posix(), p.stat().st_size, p.stat().st_mtime_ns] for p in files]


def cache_key(spec: str, sample_config: SampleConfig, perception_config: PerceptionConfig, seed: int) -> str:
    """Hex digest naming the cache of these samples: it changes with the spec, either config, the
    seed, the files the spec reads and the code that builds samples."""
    blob = json.dumps(
        {
            "spec": str(spec),
            "sample": sample_config.to_dict(),
            "perception": perception_config.to_dict(),
            "seed": int(seed),
            "format": CACHE_VERSION,
            "code": _code_fingerprint(),
            "data": _data_fingerprint(str(spec)),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _ragged(arrays: list[np.ndarray], tail: tuple, dtype) -> tuple[np.ndarray, np.ndarray]:
    counts = np.array([len(a) for a in arrays], dtype=np.int64)
    flat = np.concatenate(arrays).astype(dtype) if arrays and counts.sum() else np.zeros((0, *tail), dtype)
    return flat, counts


def _split(flat: np.ndarray, counts: np.ndarray) -> list[np.ndarray]:
    return np.split(flat, np.cumsum(counts)[:-1]) if len(counts) else []


def _encode(samples: list) -> dict[str, np.ndarray]:
    tg = [s.targets for s in samples]
    tf = tg[0].ego_future.shape[0]
    npts = max((t.map_points.shape[1] for t in tg), default=0)
    out: dict[str, np.ndarray] = {
        "raster": np.stack([s.inputs.raster for s in samples]),
        "ego_history": np.stack([s.inputs.ego_history for s in samples]),
        "command": np.array([int(s.inputs.command) for s in samples], np.int64),
        "ego_future": np.stack([t.ego_future for t in tg]),
        "ego_future_yaw": np.stack([t.ego_future_yaw for t in tg]),
        "ego_future_mask": np.stack([t.ego_future_mask for t in tg]),
        "gt_conflict": np.stack([t.gt_conflict for t in tg]),
        "complete": np.array([bool(t.complete) for t in tg]),
        "has_drivable": np.array([t.drivable is not None for t in tg]),
        "drivable_wkb": np.array([shapely.to_wkb(t.drivable, hex=True) if t.drivable is not None else "" for t in tg]),
        "sample_id": np.array([s.meta.sample_id for s in samples]),
        "scene_id": np.array([s.meta.scene_id for s in samples]),
        "source": np.array([s.meta.source for s in samples]),
        "licence": np.array([s.meta.licence for s in samples]),
        "frame": np.array([s.meta.frame for s in samples], np.int64),
        "timestamp": np.array([s.meta.timestamp for s in samples], np.float64),
    }
    out["agent_boxes"], out["agent_count"] = _ragged([t.agent_boxes for t in tg], (5,), np.float32)
    out["agent_cls"], _ = _ragged([t.agent_cls for t in tg], (), np.int64)
    out["agent_vel"], _ = _ragged([t.agent_vel for t in tg], (2,), np.float32)
    out["agent_future"], _ = _ragged([t.agent_future for t in tg], (tf, 2), np.float32)
    out["agent_future_mask"], _ = _ragged([t.agent_future_mask for t in tg], (tf,), bool)
    out["map_points"], out["map_count"] = _ragged([t.map_points for t in tg], (npts, 2), np.float32)
    out["map_cls"], _ = _ragged([t.map_cls for t in tg], (), np.int64)
    # Obstacles are [T_f, K, 5] with K varying: stored K-major so K is the ragged axis.
    out["obstacle_boxes"], out["obstacle_count"] = _ragged([t.obstacle_boxes.transpose(1, 0, 2) for t in tg], (tf, 5), np.float32)
    out["obstacle_cls"], _ = _ragged([t.obstacle_cls.T for t in tg], (tf,), np.int64)
    out["obstacle_mask"], _ = _ragged([t.obstacle_mask.T for t in tg], (tf,), bool)
    return out


def _decode(d: dict[str, np.ndarray]) -> list:
    n = len(d["command"])
    ac, mc, oc = d["agent_count"], d["map_count"], d["obstacle_count"]
    ragged = {k: _split(d[k], ac) for k in ("agent_boxes", "agent_cls", "agent_vel", "agent_future", "agent_future_mask")}
    ragged.update({k: _split(d[k], mc) for k in ("map_points", "map_cls")})
    ragged.update({k: _split(d[k], oc) for k in ("obstacle_boxes", "obstacle_cls", "obstacle_mask")})
    out = []
    for i in range(n):
        drivable = shapely.from_wkb(str(d["drivable_wkb"][i])) if d["has_drivable"][i] else None
        targets = Targets(
            ego_future=d["ego_future"][i],
            ego_future_yaw=d["ego_future_yaw"][i],
            ego_future_mask=d["ego_future_mask"][i],
            agent_boxes=ragged["agent_boxes"][i],
            agent_cls=ragged["agent_cls"][i],
            agent_vel=ragged["agent_vel"][i],
            agent_future=ragged["agent_future"][i],
            agent_future_mask=ragged["agent_future_mask"][i],
            map_points=ragged["map_points"][i],
            map_cls=ragged["map_cls"][i],
            drivable=drivable,
            gt_conflict=d["gt_conflict"][i],
            obstacle_boxes=np.ascontiguousarray(ragged["obstacle_boxes"][i].transpose(1, 0, 2)),
            obstacle_cls=np.ascontiguousarray(ragged["obstacle_cls"][i].T),
            obstacle_mask=np.ascontiguousarray(ragged["obstacle_mask"][i].T),
            complete=bool(d["complete"][i]),
        )
        meta = SampleMeta(
            sample_id=str(d["sample_id"][i]),
            scene_id=str(d["scene_id"][i]),
            source=str(d["source"][i]),
            frame=int(d["frame"][i]),
            timestamp=float(d["timestamp"][i]),
            licence=str(d["licence"][i]),
        )
        out.append(Sample(inputs=Inputs(raster=d["raster"][i], ego_history=d["ego_history"][i], command=int(d["command"][i])), targets=targets, meta=meta))
    return out


def _atomic_write(path: Path, write) -> None:
    """Write via ``write(tmp_path)`` to a temporary file beside ``path``, then ``os.replace``."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_cache(folder: str | Path, samples: list, report: SkipReport, info: dict) -> Path:
    """Write ``samples`` and ``report`` as a cache in ``folder`` (shards first, manifest last)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    shards = []
    for k, start in enumerate(range(0, len(samples), SHARD_SIZE)):
        name = f"shard_{k:05d}.npz"
        arrays = _encode(samples[start : start + SHARD_SIZE])

        def write(tmp: Path, arrays=arrays) -> None:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)

        _atomic_write(folder / name, write)
        shards.append({"file": name, "count": len(arrays["command"]), "sha256": _sha256(folder / name)})
    manifest = {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        **info,
        "num_samples": len(samples),
        "shards": shards,
        "skips": {"counts": dict(report.counts), "entries": [list(e) for e in report.entries]},
    }
    _atomic_write(folder / "manifest.json", lambda tmp: tmp.write_text(json.dumps(manifest, indent=1)))
    return folder


def read_cache(folder: str | Path) -> tuple[list, SkipReport]:
    """Read a cache written by :func:`write_cache`; :class:`DataError` when it is incomplete or corrupt."""
    folder = Path(folder)
    mpath = folder / "manifest.json"
    if not mpath.is_file():
        raise DataError(mpath, "manifest", "a complete sample cache (manifest written last)", "missing")
    manifest = read_json(mpath, "a complete sample cache (manifest written last)")
    if not isinstance(manifest, dict) or manifest.get("format") != CACHE_FORMAT or manifest.get("version") != CACHE_VERSION:
        got = f"{manifest.get('format')} {manifest.get('version')}" if isinstance(manifest, dict) else type(manifest).__name__
        raise DataError(mpath, "format", f"{CACHE_FORMAT} version {CACHE_VERSION}", got)
    samples: list = []
    try:
        shards, entries = list(manifest["shards"]), list(manifest["skips"]["entries"])
        for shard in shards:
            name = str(shard["file"])
            if Path(name).name != name:  # shards live in the cache folder itself
                raise DataError(mpath, "shards.file", "a file name inside the cache folder", name[:80])
            path = folder / name
            if not path.is_file() or _sha256(path) != shard["sha256"]:
                raise DataError(path, "sha256", "the shard the manifest lists", "missing or changed")
            check_npz(path, lambda expected, got, path=path: DataError(path, "shard", expected, got))
            with np.load(path, allow_pickle=False) as z:
                samples.extend(_decode({k: z[k] for k in z.files}))
        report = SkipReport()
        for scene_id, frame, reason in entries:
            report.add(scene_id, frame, reason)
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(mpath, "manifest", "the shards and skips a sample cache lists", f"{type(exc).__name__}: {str(exc)[:60]}") from None
    return samples, report


def cached_samples(
    spec: str,
    sample_config: SampleConfig = SampleConfig(),
    perception_config: PerceptionConfig = PerceptionConfig(),
    seed: int = 0,
    cache_dir: str | Path = ".uncad_cache",
) -> tuple[list, SkipReport]:
    """The samples of ``spec``, read from the cache under ``cache_dir`` or built and cached there."""
    from .splits import load_samples

    folder = Path(cache_dir) / cache_key(spec, sample_config, perception_config, seed)
    try:
        return read_cache(folder)
    except DataError:
        pass  # absent, partial or stale: rebuild
    samples, report = load_samples(spec, sample_config, perception_config, seed)
    info = {"spec": str(spec), "seed": int(seed), "sample_config": sample_config.to_dict(), "perception_config": perception_config.to_dict()}
    write_cache(folder, samples, report, info)
    return samples, report


__all__ = [
    "AugmentConfig",
    "PlanningDataset",
    "cache_key",
    "cached_samples",
    "make_loader",
    "mirror_sample",
    "read_cache",
    "rotate_sample",
    "set_epoch",
    "worker_init_fn",
    "write_cache",
]
