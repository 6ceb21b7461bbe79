"""The PyTorch dataset over planning samples: augmentation and loaders.

- :class:`PlanningDataset` yields :class:`uncad.scene.Sample` objects; batch them with
  :func:`uncad.batch.collate` (``make_loader`` does). Augmentation (:class:`AugmentConfig`) is
  drawn from ``(seed, epoch, index)``, so a sample is augmented the same way whatever worker
  loads it; call :func:`set_epoch` each epoch to draw new augmentations.
- The on-disk sample cache is :mod:`uncad.data.cache` (``cached_samples``, ``read_cache`` and
  ``write_cache`` stay importable from here).
"""

from __future__ import annotations

import dataclasses
import random
from dataclasses import dataclass

import cv2
import numpy as np
import shapely
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from ..batch import collate
from ..errors import ConfigError
from ..geometry import wrap_angle
from ..scene import Command, Inputs, Sample
from ..sim.perception import PerceptionConfig, ego_to_raster, raster_to_ego
from .cache import CACHE_FORMAT, CACHE_VERSION, SHARD_SIZE, cache_key, read_cache, write_cache  # noqa: F401 (they lived here)
from .splits import cached_samples  # noqa: F401 (it lived here)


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
    """Seed NumPy's and Python's global generators from the worker's torch seed.

    Without it every worker would start from the same global NumPy state. (The dataset's own
    augmentation does not use global state; this protects any code that does.)

    No ``cv2.setNumThreads`` here: a forked worker inherits the parent's OpenCV thread pool
    without its threads, and resizing that pool waits forever in ``pthread_cond_destroy`` for
    the parent's idle pool threads: a stall at 0 % CPU once the parent has run any parallel
    OpenCV call (tests/test_dataset.py, ``test_workers_start_after_opencv_ran_in_the_parent``).
    """
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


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

    Batches are collated by the dataset's own ``collate_fn`` when it has one (a
    :class:`~uncad.data.sources.CameraSampleSet` reads each sample's images there; the rule of
    :func:`uncad.data.sources.collate_fn_of`), else by :func:`uncad.batch.collate`.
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
        collate_fn=getattr(dataset, "collate_fn", None) or collate,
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
