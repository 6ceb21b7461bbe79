"""Batched tensors for models, losses and metrics, and the collate that builds them.

``InputBatch`` is the only thing a model's ``forward`` accepts; ``TargetBatch`` goes to losses and
metrics. Padding is explicit: every padded axis has a boolean mask (True = real entry).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Optional, Sequence

import numpy as np
import torch

from .errors import ContractError
from .scene import Sample, SampleMeta


def _to(x: Any, device) -> Any:
    return x.to(device) if isinstance(x, (torch.Tensor, CameraInputs)) else x


@dataclass(frozen=True)
class CameraInputs:
    """Multi-view camera inputs of a batch (no ground truth): what a camera BEV encoder sees.

    images      [B, N_cam, 3, H, W] float32 RGB in [0, 1] at the network input size
    intrinsics  [B, N_cam, 3, 3] float32 pinhole matrices for *that* image size (pixels)
    cam_to_ego  [B, N_cam, 4, 4] float32 camera (x right, y down, z forward) -> ego frame at the
                sample time (x forward, y left, z up; metres)
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor

    def __post_init__(self) -> None:
        if self.images.ndim != 5 or self.images.shape[2] != 3:
            raise ContractError(f"CameraInputs.images: expected [B, N_cam, 3, H, W], got {tuple(self.images.shape)}")
        b, n = self.images.shape[:2]
        if tuple(self.intrinsics.shape) != (b, n, 3, 3):
            raise ContractError(f"CameraInputs.intrinsics: expected [{b}, {n}, 3, 3], got {tuple(self.intrinsics.shape)}")
        if tuple(self.cam_to_ego.shape) != (b, n, 4, 4):
            raise ContractError(f"CameraInputs.cam_to_ego: expected [{b}, {n}, 4, 4], got {tuple(self.cam_to_ego.shape)}")

    def to(self, device) -> "CameraInputs":
        return CameraInputs(self.images.to(device), self.intrinsics.to(device), self.cam_to_ego.to(device))


@dataclass(frozen=True)
class InputBatch:
    """Model inputs (no ground truth).

    raster      [B, C, H, W] float32
    ego_history [B, H_hist, 2] float32 (ego frame, metres)
    command     [B] int64 (0 RIGHT, 1 LEFT, 2 STRAIGHT)
    cameras     optional :class:`CameraInputs` (camera encoders); None for the raster path
    """

    raster: torch.Tensor
    ego_history: torch.Tensor
    command: torch.Tensor
    cameras: Optional[CameraInputs] = None

    def __post_init__(self) -> None:
        b = self.raster.shape[0]
        if self.raster.ndim != 4:
            raise ContractError(f"InputBatch.raster: expected [B, C, H, W], got {tuple(self.raster.shape)}")
        if self.ego_history.shape[0] != b or self.ego_history.shape[-1] != 2:
            raise ContractError(f"InputBatch.ego_history: expected [{b}, H, 2], got {tuple(self.ego_history.shape)}")
        if self.command.shape != (b,):
            raise ContractError(f"InputBatch.command: expected [{b}], got {tuple(self.command.shape)}")
        if self.cameras is not None and (not isinstance(self.cameras, CameraInputs) or self.cameras.images.shape[0] != b):
            raise ContractError(f"InputBatch.cameras: expected CameraInputs with batch size {b}, got {type(self.cameras).__name__}")

    @property
    def batch_size(self) -> int:
        return int(self.raster.shape[0])

    def to(self, device) -> "InputBatch":
        return InputBatch(**{f.name: _to(getattr(self, f.name), device) for f in fields(self)})


@dataclass(frozen=True)
class TargetBatch:
    """Ground truth, padded. Shapes: B samples, A agents, M map elements, K obstacles, T = T_f.

    ego_future [B,T,2], ego_future_yaw [B,T], ego_future_mask [B,T] bool, command [B]
    agent_boxes [B,A,5] (x,y,yaw,l,w), agent_cls [B,A], agent_vel [B,A,2],
    agent_future [B,A,T,2], agent_future_mask [B,A,T], agent_mask [B,A]
    map_points [B,M,N_p,2], map_cls [B,M], map_mask [B,M]
    gt_conflict [B,T] bool, obstacle_boxes [B,T,K,5], obstacle_cls [B,T,K], obstacle_mask [B,T,K]
    complete [B] bool
    drivable: list of shapely geometries (or None), one per sample, ego frame
    meta: list of SampleMeta
    """

    ego_future: torch.Tensor
    ego_future_yaw: torch.Tensor
    ego_future_mask: torch.Tensor
    command: torch.Tensor
    agent_boxes: torch.Tensor
    agent_cls: torch.Tensor
    agent_vel: torch.Tensor
    agent_future: torch.Tensor
    agent_future_mask: torch.Tensor
    agent_mask: torch.Tensor
    map_points: torch.Tensor
    map_cls: torch.Tensor
    map_mask: torch.Tensor
    gt_conflict: torch.Tensor
    obstacle_boxes: torch.Tensor
    obstacle_cls: torch.Tensor
    obstacle_mask: torch.Tensor
    complete: torch.Tensor
    drivable: list
    meta: list

    @property
    def batch_size(self) -> int:
        return int(self.ego_future.shape[0])

    def to(self, device) -> "TargetBatch":
        return TargetBatch(**{f.name: _to(getattr(self, f.name), device) for f in fields(self)})


def _pad_stack(arrays: Sequence[np.ndarray], axis: int, fill=0) -> tuple[np.ndarray, np.ndarray]:
    """Stack arrays that differ only along ``axis`` (0-based, per-sample), padding with ``fill``.

    Returns (stacked [B, ...], mask [B, L]) where mask marks real entries along ``axis``.
    """
    n = max((a.shape[axis] for a in arrays), default=0)
    out, mask = [], np.zeros((len(arrays), n), dtype=bool)
    for i, a in enumerate(arrays):
        pad = [(0, 0)] * a.ndim
        pad[axis] = (0, n - a.shape[axis])
        out.append(np.pad(a, pad, constant_values=fill))
        mask[i, : a.shape[axis]] = True
    return np.stack(out), mask


def collate(samples: Sequence[Sample]) -> tuple[InputBatch, TargetBatch]:
    """Collate samples into ``(InputBatch, TargetBatch)``, padding agents, map elements, obstacles."""
    if not samples:
        raise ContractError("collate: expected at least one Sample, got an empty list")
    ins = [s.inputs for s in samples]
    tg = [s.targets for s in samples]
    t = torch.from_numpy
    inputs = InputBatch(
        raster=t(np.stack([i.raster for i in ins])),
        ego_history=t(np.stack([i.ego_history for i in ins])),
        command=torch.tensor([int(i.command) for i in ins], dtype=torch.int64),
    )
    boxes, amask = _pad_stack([x.agent_boxes for x in tg], 0)
    acls, _ = _pad_stack([x.agent_cls for x in tg], 0)
    avel, _ = _pad_stack([x.agent_vel for x in tg], 0)
    afut, _ = _pad_stack([x.agent_future for x in tg], 0)
    afm, _ = _pad_stack([x.agent_future_mask for x in tg], 0, fill=False)
    mpts, mmask = _pad_stack([x.map_points for x in tg], 0)
    mcls, _ = _pad_stack([x.map_cls for x in tg], 0)
    obox, _ = _pad_stack([x.obstacle_boxes for x in tg], 1)
    ocls, _ = _pad_stack([x.obstacle_cls for x in tg], 1)
    omask, _ = _pad_stack([x.obstacle_mask for x in tg], 1, fill=False)
    targets = TargetBatch(
        ego_future=t(np.stack([x.ego_future for x in tg])),
        ego_future_yaw=t(np.stack([x.ego_future_yaw for x in tg])),
        ego_future_mask=t(np.stack([x.ego_future_mask for x in tg])),
        command=inputs.command.clone(),
        agent_boxes=t(boxes),
        agent_cls=t(acls),
        agent_vel=t(avel),
        agent_future=t(afut),
        agent_future_mask=t(afm),
        agent_mask=t(amask),
        map_points=t(mpts),
        map_cls=t(mcls),
        map_mask=t(mmask),
        gt_conflict=t(np.stack([x.gt_conflict for x in tg])),
        obstacle_boxes=t(obox),
        obstacle_cls=t(ocls),
        obstacle_mask=t(omask),
        complete=torch.tensor([bool(x.complete) for x in tg]),
        drivable=[x.drivable for x in tg],
        meta=[s.meta for s in samples],
    )
    return inputs, targets


def require_inputs(obj: Any, who: str) -> InputBatch:
    """Guard for model entry points: refuse anything that is not an ``InputBatch``.

    This is how the type system keeps ground truth away from models: a ``TargetBatch``,
    a ``Sample`` or a raw dict is rejected with ``TypeError``.
    """
    if not isinstance(obj, InputBatch):
        raise TypeError(f"{who}: expected an InputBatch (model inputs only), got {type(obj).__name__}")
    return obj


__all__ = ["CameraInputs", "InputBatch", "TargetBatch", "collate", "require_inputs", "SampleMeta"]
