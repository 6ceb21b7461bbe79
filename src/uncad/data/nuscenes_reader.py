"""Reading a nuScenes conversion back: samples with their cameras, images, camera batches.

What :func:`uncad.data.nuscenes.convert_nuscenes` wrote (``manifest.json``, ``samples/``,
``cameras.npz``) read without the devkit: :func:`load_converted` checks the manifest's format and
pairs every sample with its :class:`CameraFrame` and split, :func:`load_images` reads and resizes
one sample's camera images (intrinsics scaled to match), and :func:`collate_camera_samples`
turns them into batches with cameras. Training and evaluation read a conversion as a
:class:`uncad.data.sources.CameraSampleSet` (spec ``nuscenes-converted:DIR``), whose
``collate_fn`` calls these two; :func:`uncad.data.dataset.make_loader` batches it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..batch import CameraInputs, InputBatch, TargetBatch, collate
from ..errors import DataError
from ..safe_io import check_npz
from .base import read_json
from .cache import read_cache
from .samples import SkipReport

FORMAT_NAME = "uncad-nuscenes"
FORMAT_VERSION = 1


def _is_relative_inside(rel: str) -> bool:
    """Whether a path from the tables stays inside its root (no absolute path, no ``..``)."""
    parts = Path(rel).parts
    return bool(parts) and not Path(rel).is_absolute() and ".." not in parts


# ----------------------------------------------------------------------------------------------
# Reading a conversion back, and camera batches
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraFrame:
    """The cameras of one sample: ``paths`` (N, relative to the dataroot), ``intrinsics [N, 3, 3]``,
    ``cam_to_ego [N, 4, 4]`` (see :class:`uncad.data.nuscenes.CameraTimeline`)."""

    paths: tuple
    intrinsics: np.ndarray
    cam_to_ego: np.ndarray


@dataclass(frozen=True)
class ConvertedNuScenes:
    """A conversion read back: ``samples[i]`` goes with ``cameras[i]`` and ``splits[i]``."""

    samples: list
    cameras: list
    splits: list
    report: SkipReport
    manifest: dict

    def indices(self, split: str) -> list[int]:
        """Sample indices of one split (``train``, ``val``, ``test`` or ``unlisted``)."""
        return [i for i, s in enumerate(self.splits) if s == split]


def load_converted(out: str | Path) -> ConvertedNuScenes:
    """Read what :func:`convert_nuscenes` wrote to ``out``; :class:`DataError` when incomplete."""
    out = Path(out)
    mpath = out / "manifest.json"
    if not mpath.is_file():
        raise DataError(mpath, "manifest", "a finished nuScenes conversion (manifest written last)", "missing")
    manifest = read_json(mpath, "a finished nuScenes conversion (manifest written last)")
    if not isinstance(manifest, dict):
        raise DataError(mpath, "json", "an object with format/scenes", type(manifest).__name__)
    if manifest.get("format") != FORMAT_NAME or manifest.get("format_version") != FORMAT_VERSION:
        raise DataError(
            mpath, "format", f"{FORMAT_NAME} version {FORMAT_VERSION}", f"{manifest.get('format')} {manifest.get('format_version')}"
        )
    samples, report = read_cache(out / "samples")
    check_npz(out / "cameras.npz", lambda expected, got: DataError(out / "cameras.npz", "npz", expected, got))
    try:
        with np.load(out / "cameras.npz", allow_pickle=False) as z:
            cam = {k: z[k] for k in ("sample_id", "paths", "intrinsics", "cam_to_ego")}
    except (OSError, KeyError, ValueError) as exc:
        raise DataError(out / "cameras.npz", "arrays", "sample_id, paths, intrinsics, cam_to_ego", str(exc)[:80]) from None
    ids = [s.meta.sample_id for s in samples]
    if list(cam["sample_id"]) != ids:
        raise DataError(out / "cameras.npz", "sample_id", "the samples of samples/ in the same order", f"{len(cam['sample_id'])} ids")
    cameras = [CameraFrame(tuple(str(p) for p in cam["paths"][i]), cam["intrinsics"][i], cam["cam_to_ego"][i]) for i in range(len(ids))]
    split_of = {r["name"]: r.get("split", "unlisted") for r in manifest["scenes"]}
    return ConvertedNuScenes(samples, cameras, [split_of.get(s.meta.scene_id, "unlisted") for s in samples], report, manifest)


def load_images(dataroot: str | Path, frame: CameraFrame, image_size: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Images ``[N, 3, H, W]`` float32 RGB in [0, 1] resized to ``image_size = (H, W)``, and the
    intrinsics ``[N, 3, 3]`` scaled to that size (``u' = u * W / W0``, ``v' = v * H / H0``)."""
    import cv2

    h, w = int(image_size[0]), int(image_size[1])
    images, intr = np.empty((len(frame.paths), 3, h, w), np.float32), frame.intrinsics.copy()
    for c, rel in enumerate(frame.paths):
        if not _is_relative_inside(rel):
            raise DataError(Path(dataroot) / str(rel), "image", "a camera image path inside the dataroot", str(rel)[:80])
        path = Path(dataroot) / rel
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(path, "image", "a readable camera image", "missing or unreadable")
        h0, w0 = img.shape[:2]
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if w < w0 else cv2.INTER_LINEAR)
        images[c] = img[:, :, ::-1].transpose(2, 0, 1) / np.float32(255.0)
        intr[c, 0] *= w / w0
        intr[c, 1] *= h / h0
    return images, intr


def collate_camera_samples(items) -> tuple[InputBatch, TargetBatch]:
    """``[(Sample, images [N,3,H,W], intrinsics [N,3,3], cam_to_ego [N,4,4])]`` -> batches with cameras."""
    inputs, targets = collate([it[0] for it in items])
    t = lambda k: torch.from_numpy(np.stack([it[k] for it in items]).astype(np.float32))  # noqa: E731
    cams = CameraInputs(images=t(1), intrinsics=t(2), cam_to_ego=t(3))
    return replace(inputs, cameras=cams), targets


__all__ = [
    "CameraFrame",
    "ConvertedNuScenes",
    "load_converted",
    "load_images",
    "collate_camera_samples",
]
