"""Data sources of ``uncad train`` / ``uncad eval``: one spec string -> a dataset and its collate.

Two kinds of source:

* raster sources (every spec of :mod:`uncad.data.splits` and ``py:package.module:function``):
  lists of :class:`~uncad.scene.Sample` collated by :func:`uncad.batch.collate`, built exactly
  as ``uncad train`` always did;
* camera sources, ``nuscenes-converted:DIR[:SPLIT[:DATAROOT]]``: the planning samples of an
  ``uncad convert nuscenes`` output folder ``DIR`` whose batches carry ``InputBatch.cameras``
  (six images per sample, read from the nuScenes ``DATAROOT`` when a batch is collated, so in
  the DataLoader's worker processes). ``SPLIT`` is ``train``, ``val``, ``test``, ``unlisted``
  (scenes in no official list) or ``all`` (default); ``DATAROOT`` defaults to the dataroot the
  conversion recorded in its ``manifest.json``. A plain folder path stays a raster source
  (the converter's ``scenes/`` are project-format scenes the raster path reads).

A dataset whose batches need more than :func:`uncad.batch.collate` carries its own
``collate_fn``; :func:`collate_fn_of` is how the training loop and the evaluator find it.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
from torch.utils.data import Dataset

from ..batch import collate
from ..config import from_dict
from ..errors import ConfigError, DataError
from ..sim.perception import PRESET_NAMES, PerceptionConfig
from .dataset import AugmentConfig, PlanningDataset
from .nuscenes_reader import collate_camera_samples, load_converted, load_images
from .samples import SampleConfig
from .splits import load_samples

CAMERA_PREFIX = "nuscenes-converted:"
CAMERA_SPLITS = ("train", "val", "test", "unlisted", "all")
# The camera encoder's default input size (CameraEncoderConfig.image_size): a model that names
# no camera setting of its own gets the paper's 256 x 704.
DEFAULT_IMAGE_SIZE = (256, 704)


def is_camera_spec(spec: str) -> bool:
    """Whether ``spec`` names a converted nuScenes folder (a camera source)."""
    return str(spec).startswith(CAMERA_PREFIX)


def parse_camera_spec(spec: str) -> tuple[Path, str, Optional[Path]]:
    """``nuscenes-converted:DIR[:SPLIT[:DATAROOT]]`` -> ``(DIR, SPLIT, DATAROOT or None)``."""
    parts = str(spec)[len(CAMERA_PREFIX) :].split(":", 2)
    folder = parts[0]
    split = parts[1] if len(parts) > 1 and parts[1] else "all"
    dataroot = Path(parts[2]) if len(parts) > 2 and parts[2] else None
    if not folder:
        raise ConfigError(
            f"data spec {spec!r}: expected {CAMERA_PREFIX}DIR[:SPLIT[:DATAROOT]] with the folder of `uncad convert nuscenes --out`"
        )
    if split not in CAMERA_SPLITS:
        raise ConfigError(f"data spec {spec!r}: expected SPLIT one of {', '.join(CAMERA_SPLITS)}, got {split!r}")
    return Path(folder), split, dataroot


class CameraSampleSet(list):
    """The samples of a camera source: a list of plain :class:`~uncad.scene.Sample` (targets and
    metadata, no images) whose :meth:`collate_fn` reads each sample's six images.

    It serves as a map-style training dataset (``set[i]`` is a Sample) and as the sample list
    ``uncad eval`` scores; images are decoded only for the samples of a batch.

    frames      sample_id -> :class:`~uncad.data.nuscenes.CameraFrame` (paths, intrinsics, extrinsics)
    dataroot    folder the image paths are relative to
    image_size  (H, W) pixels the images are resized to (intrinsics scaled to match)
    """

    def __init__(self, samples: Sequence, frames: dict, dataroot: Path, image_size: tuple[int, int]) -> None:
        super().__init__(samples)
        self.frames, self.dataroot, self.image_size = frames, Path(dataroot), (int(image_size[0]), int(image_size[1]))

    @property
    def samples(self) -> list:
        """The plain samples (what anchor fitting reads)."""
        return list(self)

    def subset(self, indices: Sequence[int]) -> "CameraSampleSet":
        """The samples at ``indices``, with the same camera records."""
        return CameraSampleSet([self[i] for i in indices], self.frames, self.dataroot, self.image_size)

    def collate_fn(self, samples: Sequence):
        """``(InputBatch with cameras, TargetBatch)`` of ``samples`` (members of this set)."""
        items = []
        for s in samples:
            frame = self.frames[s.meta.sample_id]
            images, intrinsics = load_images(self.dataroot, frame, self.image_size)
            items.append((s, images, intrinsics, frame.cam_to_ego))
        return collate_camera_samples(items)


def load_camera_samples(spec: str, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE) -> CameraSampleSet:
    """The :class:`CameraSampleSet` a ``nuscenes-converted:`` spec names (module docstring)."""
    folder, split, dataroot = parse_camera_spec(spec)
    converted = load_converted(folder)
    if dataroot is None:
        recorded = converted.manifest.get("dataroot")
        if not recorded:
            raise DataError(
                folder / "manifest.json",
                "dataroot",
                f"a recorded nuScenes dataroot, or one given as {CAMERA_PREFIX}DIR:SPLIT:DATAROOT",
                "none recorded",
            )
        dataroot = Path(recorded)
    if not dataroot.is_dir():
        raise DataError(dataroot, "dataroot", "the nuScenes dataroot holding the converted samples' camera images", "no such folder")
    indices = range(len(converted.samples)) if split == "all" else converted.indices(split)
    frames = {}
    for i in indices:
        sid = converted.samples[i].meta.sample_id
        if sid in frames:
            raise DataError(folder / "cameras.npz", "sample_id", "unique sample ids", f"{sid} twice")
        frames[sid] = converted.cameras[i]
    if not frames:
        raise DataError(
            folder / "manifest.json",
            "scenes",
            f"samples in split {split!r}",
            f"none (splits present: {', '.join(sorted(set(converted.splits))) or 'none'})",
        )
    return CameraSampleSet([converted.samples[i] for i in indices], frames, dataroot, image_size)


def _check_camera_data_section(data) -> None:
    """Camera samples are built at conversion time, with no simulated raster: the raster-side
    options cannot apply to them, so asking for them is an error rather than silently ignored."""
    for key, given in (("sample", data.sample != SampleConfig()), ("perception", data.perception != PerceptionConfig())):
        if given:
            raise ConfigError(
                f"data.{key}: camera sources ({CAMERA_PREFIX}...) use the samples built by `uncad convert nuscenes`; "
                f"expected no overrides, got {getattr(data, key)!r}"
            )
    if data.augment.enabled:
        raise ConfigError(
            f"data.augment: camera sources ({CAMERA_PREFIX}...) have no image-consistent augmentation; "
            f"expected rotate_max_rad = mirror_prob = 0, got {data.augment!r}"
        )


def build_train_set(specs: Sequence[str], data, seed: int, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE) -> Dataset:
    """The training dataset of ``data.train`` specs: the concatenated raster samples with the
    configured augmentation, or one camera source (camera and raster specs do not mix: a batch
    either carries images or it does not). ``image_size``: ``(H, W)`` pixels of the camera
    images, the model's (:func:`uncad.model.registry.image_size_of`)."""
    camera = [s for s in specs if is_camera_spec(s)]
    if not camera:
        return training_dataset([s for spec in specs for s in load_split(spec, data, seed)], data, seed)
    if len(camera) != len(specs):
        raise ConfigError(f"data.train: expected only camera sources or only raster sources, got {list(specs)!r}")
    _check_camera_data_section(data)
    sets = [load_camera_samples(s, image_size) for s in camera]
    merged = CameraSampleSet([x for st in sets for x in st], {}, sets[0].dataroot, image_size)
    for st in sets:
        if st.dataroot != merged.dataroot:
            raise ConfigError(f"data.train: expected camera sources with one dataroot, got {merged.dataroot} and {st.dataroot}")
        clash = merged.frames.keys() & st.frames.keys()
        if clash:
            raise ConfigError(f"data.train: the camera sources share sample {sorted(clash)[0]!r}; expected disjoint splits")
        merged.frames.update(st.frames)
    return merged


def build_eval_set(spec: str, data, seed: int, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE) -> Dataset:
    """The validation dataset of one spec (no augmentation): a camera source (``image_size`` as
    :func:`build_train_set`), or the raster samples as the training loop's ``SampleList``."""
    if is_camera_spec(spec):
        _check_camera_data_section(data)
        return load_camera_samples(spec, image_size)
    return SampleList(load_split(spec, data, seed))


# ----------------------------------------------------------------------------------------------
# Raster sources: a run's data section and its samples
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataSection:
    """``train``: split specs concatenated for training (``real-train``, ``procedural:N:SEED``,
    a folder of raw logs, or camera sources ``nuscenes-converted:DIR[:SPLIT[:DATAROOT]]`` of
    :mod:`uncad.data.sources`); ``val``: the split scored for keep-best (empty: no validation).
    ``sample``: how samples are cut from a scene (a :class:`~uncad.data.samples.SampleConfig`);
    ``augment``: training-time mirror/rotation (an :class:`~uncad.data.dataset.AugmentConfig`);
    ``perception``: the sensor raster (a PerceptionConfig). All three are typed and checked when
    the config is read, so a bad value fails at load naming ``data.<section>.<key>``; a mapping
    given in code is converted the same way. ``cache_dir``: built samples are cached there
    (keyed by spec, configs, seed and code version; empty = no cache)."""

    train: tuple[str, ...] = ("real-train",)
    val: str = ""
    batch_size: int = 32
    num_workers: int = 0
    sample: SampleConfig = field(default_factory=SampleConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    cache_dir: str = ""

    def __post_init__(self) -> None:
        for name, cls in (("sample", SampleConfig), ("perception", PerceptionConfig), ("augment", AugmentConfig)):
            value = getattr(self, name)
            if isinstance(value, dict):
                object.__setattr__(self, name, from_dict(cls, value, f"data.{name}"))
            elif not isinstance(value, cls):
                raise ConfigError(f"data.{name}: expected a mapping or a {cls.__name__}, got {type(value).__name__}")


def load_split(spec: str, data: DataSection, seed: int) -> list:
    """Samples of one split spec with the run's sample/perception overrides.

    ``py:package.module:function`` calls ``function(seed)`` for a list of ``Sample`` (your own
    data pipeline); any other spec goes to :func:`uncad.data.splits.load_samples`.
    """
    if spec.startswith("py:"):
        mod, _, fn = spec[3:].partition(":")
        try:
            factory = getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError, ValueError):
            raise ConfigError(f"data: cannot import sample factory {spec!r}") from None
        return list(factory(seed))
    sample_cfg, perception_cfg = _data_configs(data)
    samples, _report = load_samples(spec, sample_cfg, perception_cfg, seed, cache_dir=data.cache_dir or None)
    return samples


def _data_configs(data: DataSection):
    return data.sample, data.perception


def training_dataset(samples: Sequence, data: DataSection, seed: int) -> Dataset:
    """The training samples with the configured augmentation (deterministic per seed, epoch and
    index, so a resumed run sees the same augmented samples)."""
    _, perception_cfg = _data_configs(data)
    return PlanningDataset(list(samples), data.augment, seed, perception_cfg)


class SampleList(Dataset):
    """A list of ``Sample`` as a map-style dataset (batches come from :func:`uncad.batch.collate`)."""

    def __init__(self, samples: Sequence):
        self.samples = list(samples)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int):
        return self.samples[i]


def load_data(
    spec: str, seed: int = 0, limit: int = 0, image_size: tuple[int, int] | None = None, perception: Optional[PerceptionConfig] = None
) -> list:
    """Samples of a split spec or raw-log folder (as ``uncad train`` reads them); ``limit`` > 0
    keeps that many, evenly spaced over the split (a quick look that still spans every log).
    ``perception``: the simulated sensor raster (default ``PerceptionConfig()``, preset ``clear``;
    the evaluating commands pass :func:`evaluation_perception`).
    A camera source (``nuscenes-converted:...``) gives a :class:`~uncad.data.sources.CameraSampleSet`
    whose batches carry images resized to ``image_size`` (H, W; default the paper's 256 x 704)."""
    camera = is_camera_spec(spec)
    perception = PerceptionConfig() if perception is None else perception
    if not isinstance(perception, PerceptionConfig):
        raise ConfigError(f"load_data.perception: expected a PerceptionConfig, got {type(perception).__name__}")
    if camera and perception != PerceptionConfig():
        raise ConfigError(f"--perception: applies to the simulated raster only, not to the camera source {spec!r}")
    data = DataSection(perception=perception)
    samples = load_camera_samples(spec, image_size or DEFAULT_IMAGE_SIZE) if camera else load_split(spec, data, seed)
    if 0 < limit < len(samples):
        keep = np.linspace(0, len(samples) - 1, limit).round().astype(int)
        samples = samples.subset(keep) if camera else [samples[i] for i in keep]
    return samples


def evaluation_perception(preset: str = "clear", trained: Sequence[dict] = ()) -> PerceptionConfig:
    """The raster every evaluating command renders (``uncad eval``, ``demo``, ``ablate``,
    ``calibrate``, ``closed-loop``), one rule: the raster *geometry* the checkpoints were trained
    on (resolution, ROI, occlusion, line width: what the model's input layer expects) with the
    *degradations* of ``preset`` (``--perception``, default ``clear``), never the training
    preset. ``trained``: the checkpoints' states (their run config's ``data.perception``); the
    checkpoints scored together must share one geometry."""
    if preset not in PRESET_NAMES:
        raise ConfigError(f"--perception: expected one of {', '.join(PRESET_NAMES)}, got {preset!r}")
    found: dict[PerceptionConfig, str] = {}
    for state in trained:
        data = ((state.get("config") or {}).get("data") or {}) if isinstance(state, dict) else {}
        cfg = from_dict(PerceptionConfig, data.get("perception") or {}, "checkpoint config data.perception").with_preset(preset)
        found.setdefault(cfg, str((state.get("config") or {}).get("name") or (state.get("model") or {}).get("name") or "?"))
    if len(found) > 1:
        (a, na), (b, nb) = list(found.items())[:2]
        diff = [k for k in asdict(a) if getattr(a, k) != getattr(b, k)]
        raise ConfigError(
            f"--perception: the checkpoints were trained on different rasters ({na} and {nb} differ in {', '.join(diff)}); "
            "expected one raster geometry: evaluate them separately"
        )
    return next(iter(found), PerceptionConfig(preset=preset))


class _PerceptionFlag(argparse.Action):
    """``--perception PRESET``; an old spelling (``--preset``) still works and says so once."""

    def __call__(self, parser, namespace, values, option_string=None):
        if option_string != "--perception":
            print(f"note: {option_string} is deprecated; use --perception {values}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_perception_argument(parser: argparse.ArgumentParser, help: str, aliases: Sequence[str] = ()) -> None:
    """The ``--perception`` flag of every command that renders the raster: a preset of
    :data:`uncad.sim.perception.PRESETS` (default clear); ``aliases``: deprecated spellings."""
    parser.add_argument(
        "--perception",
        *aliases,
        dest="perception",
        action=_PerceptionFlag,
        choices=PRESET_NAMES,
        default="clear",
        help=f"{help} ({', '.join(PRESET_NAMES)}; default clear)",
    )


def collate_fn_of(dataset) -> Callable:
    """The collate function of ``dataset``'s batches: its own ``collate_fn`` (camera sources)
    or :func:`uncad.batch.collate`."""
    return getattr(dataset, "collate_fn", None) or collate


__all__ = [
    "CAMERA_PREFIX",
    "CAMERA_SPLITS",
    "DEFAULT_IMAGE_SIZE",
    "is_camera_spec",
    "parse_camera_spec",
    "CameraSampleSet",
    "load_camera_samples",
    "build_train_set",
    "build_eval_set",
    "collate_fn_of",
    "DataSection",
    "load_split",
    "training_dataset",
    "SampleList",
    "load_data",
    "evaluation_perception",
    "add_perception_argument",
]
