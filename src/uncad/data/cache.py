"""The on-disk sample cache: the samples of a data spec built once and kept on disk.

One compressed ``.npz`` per shard (``allow_pickle=False``: no pickle anywhere; drivable areas as
hex WKB strings, because WKT text does not round-trip every float64 exactly) and a
``manifest.json`` listing the shards with their SHA-256. Every file is written to a temporary
name and moved into place with ``os.replace``; the manifest is written last, so a crash leaves
either a complete cache or none (temporary files are never read). The cache folder name is a
hash of the spec, both configs, the seed, the (name, size, mtime) of the files the spec reads
and the code that builds samples (its syntax tree: reformatting or a comment keeps the cache). \
:func:`uncad.data.splits.cached_samples` reads or builds it.
"""

from __future__ import annotations

import ast
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import shapely

from .. import __version__
from ..errors import DataError
from ..safe_io import atomic_write, check_npz
from ..scene import Inputs, Sample, SampleMeta, Targets
from ..sim.perception import PerceptionConfig
from .base import read_json
from .real import REAL_SPECS, data_dir
from .samples import SampleConfig, SkipReport

CACHE_FORMAT = "uncad-sample-cache"
CACHE_VERSION = 1
SHARD_SIZE = 256  # samples per .npz shard


_PACKAGE = Path(__file__).resolve().parents[1]  # src/uncad


# The modules of sim/ that make samples: the simulated sensor. The closed-loop simulator
# (vehicle, agents, rollout) lives beside it but never touches a sample, so editing it must not
# throw away every cache.
_SAMPLE_SIM_MODULES = ("__init__.py", "perception.py")


def fingerprint_files() -> list[Path]:
    """The source files whose bytes name a cache: every importer, the procedural world, the
    sample builder and this serializer (``data/``, not its CLI), the perception simulator, the
    contract (``scene.py``) and ``geometry.py``."""
    sources = [
        *(_PACKAGE / "data").rglob("*.py"),
        *(_PACKAGE / "sim" / m for m in _SAMPLE_SIM_MODULES),
        _PACKAGE / "scene.py",
        _PACKAGE / "geometry.py",
    ]
    return sorted(p for p in sources if p.name != "cli.py" and p.exists())


def _code_fingerprint() -> str:
    """Hash of the code that makes samples (:func:`fingerprint_files`), the package version and
    the Python minor version. A file enters as its syntax tree (``ast.dump``, no positions), so a
    formatter or an edited comment keeps every cache, while any change to what runs (a
    docstring included) names a new one; the tree's form differs between Python versions."""
    h = hashlib.sha256(f"{__version__} py{sys.version_info[0]}.{sys.version_info[1]}".encode())
    for path in fingerprint_files():
        h.update(path.relative_to(_PACKAGE).as_posix().encode())
        h.update(ast.dump(ast.parse(path.read_bytes(), str(path))).encode())
    return h.hexdigest()


_DERIVED_PREFIXES = ("views:", "recover:")  # specs made from another spec's scenes (uncad.data.splits)


def _data_fingerprint(spec: str) -> list:
    """(name, size, mtime) of the files a spec reads, so re-converted or edited logs miss the cache.

    Procedural specs read no files (the generator's code is in the code fingerprint). A derived
    spec (``views:SPEC``, ``recover:SPEC``) reads the files of the spec it derives from.
    """
    for prefix in _DERIVED_PREFIXES:
        if spec.startswith(prefix):
            inner = spec[len(prefix) :]
            return _data_fingerprint(inner) if inner else []  # "views:" alone is refused by load_scenes
    if spec in REAL_SPECS:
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
        inputs = Inputs(raster=d["raster"][i], ego_history=d["ego_history"][i], command=int(d["command"][i]))
        out.append(Sample(inputs=inputs, targets=targets, meta=meta))
    return out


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

        atomic_write(folder / name, write)
        shards.append({"file": name, "count": len(arrays["command"]), "sha256": _sha256(folder / name)})
    manifest = {
        "format": CACHE_FORMAT,
        "version": CACHE_VERSION,
        **info,
        "num_samples": len(samples),
        "shards": shards,
        "skips": {"counts": dict(report.counts), "entries": [list(e) for e in report.entries]},
    }
    atomic_write(folder / "manifest.json", lambda tmp: tmp.write_text(json.dumps(manifest, indent=1)))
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


__all__ = ["CACHE_FORMAT", "CACHE_VERSION", "SHARD_SIZE", "cache_key", "read_cache", "write_cache"]
