"""Scene encoders: perception input -> scene features shared by every head.

A :class:`SceneEncoder` turns an :class:`~uncad.batch.InputBatch` into :class:`SceneFeatures`,
a BEV feature map plus its flattened tokens and metric positional embeddings. The raster
encoder here is the CPU path (DESIGN.md §5); a camera (lift-splat) encoder implements the same
interface so the heads never know which sensor fed them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Optional

import torch
from torch import nn

from ..batch import InputBatch, require_inputs
from ..errors import ConfigError, ContractError
from ..scene import ROI_X, ROI_Y
from .layers import metric_encoding


@dataclass(frozen=True)
class SceneFeatures:
    """BEV scene features in the ego frame.

    bev        [B, D, h, w] feature map. Row ``i`` covers x in
               ``[xmin + i*dx, xmin + (i+1)*dx)`` with ``dx = (xmax - xmin) / h`` (row 0 is the
               *rearmost* strip, x grows with the row index); column ``j`` covers y in
               ``[ymin + j*dy, ymin + (j+1)*dy)`` with ``dy = (ymax - ymin) / w`` (column 0 is
               the rightmost strip, y grows to the left with the column index).
    tokens     [B, L, D] with ``L = h*w``: ``bev`` flattened row-major, token ``i*w + j`` is
               cell ``(i, j)``.
    pos        [B, L, D] positional embedding of each token's metric cell centre.
    bev_extent ``((xmin, xmax), (ymin, ymax))`` metres covered by ``bev``.
    fine       optional ``[B, D_f, 2h, 2w]`` map at half the cell size over the same extent (the
               raster encoder's first-stage features), for heads that need finer cells
               (``AgentHeadConfig.dense_fine``); None where the encoder has none.

    :meth:`cell_centers` gives the metric centre of each cell and :meth:`grid_coords` maps
    metric points to the normalised coordinates ``F.grid_sample(bev, grid, align_corners=False)``
    expects, so sampling heads never re-derive the convention.
    """

    tokens: torch.Tensor
    pos: torch.Tensor
    bev: torch.Tensor
    bev_extent: tuple
    fine: Optional[torch.Tensor] = None

    def cell_centers(self) -> torch.Tensor:
        """Metric centres ``[h, w, 2]`` (x, y) of the BEV cells, metres, ego frame."""
        h, w = self.bev.shape[-2:]
        return cell_centers(h, w, self.bev_extent, device=self.bev.device, dtype=self.bev.dtype)

    def grid_coords(self, xy: torch.Tensor) -> torch.Tensor:
        """Map metric points ``[..., 2]`` (x, y) to ``grid_sample`` coordinates ``[..., 2]``.

        ``grid_sample`` wants (column, row) order in [-1, 1]: the first output coordinate comes
        from y (columns), the second from x (rows). Points outside the extent map outside
        [-1, 1] (zero features with ``padding_mode="zeros"``).
        """
        (x0, x1), (y0, y1) = self.bev_extent
        u = (xy[..., 1] - y0) / (y1 - y0) * 2.0 - 1.0
        v = (xy[..., 0] - x0) / (x1 - x0) * 2.0 - 1.0
        return torch.stack([u, v], dim=-1)


def cell_centers(h: int, w: int, extent: tuple, device=None, dtype=torch.float32) -> torch.Tensor:
    """Metric centres ``[h, w, 2]`` (x, y) of an ``h x w`` grid over ``extent`` (SceneFeatures convention)."""
    (x0, x1), (y0, y1) = extent
    xs = x0 + (torch.arange(h, device=device, dtype=dtype) + 0.5) * ((x1 - x0) / h)
    ys = y0 + (torch.arange(w, device=device, dtype=dtype) + 0.5) * ((y1 - y0) / w)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    return torch.stack([gx, gy], dim=-1)


class SceneEncoder(nn.Module, ABC):
    """Interface of every scene encoder: ``forward(inputs: InputBatch) -> SceneFeatures``.

    ``dim`` (the feature width D) and ``extent`` (metres covered by ``bev``) are attributes so the
    heads can be built without running the encoder.
    """

    dim: int
    extent: tuple

    @abstractmethod
    def forward(self, inputs: InputBatch) -> SceneFeatures:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass(frozen=True)
class RasterEncoderConfig:
    """Small CNN over the simulated BEV raster (DESIGN.md §5).

    in_channels   raster channels C (``uncad.sim.perception`` layout, 8 by default)
    dim           output feature width D
    stages        stride-2 stages; 3 stages turn the 120 x 60 raster (0.5 m) into 15 x 8 tokens
    roi           ``((xmin, xmax), (ymin, ymax))`` metres covered by the raster
    raster_x_descending  raster row 0 is the *front* edge (x = xmax), as an image with the car
                  driving upwards; the encoder flips rows so ``bev`` rows grow with x
    raster_y_descending  raster column 0 is the *left* edge (y = ymax); flipped likewise
    groups        GroupNorm groups (GroupNorm, not BatchNorm: batch-1 inference and
                  deterministic outputs must not depend on batch statistics)
    """

    in_channels: int = 8
    dim: int = 64
    stages: int = 3
    roi: tuple = (ROI_X, ROI_Y)
    raster_x_descending: bool = True
    raster_y_descending: bool = True
    groups: int = 8

    def __post_init__(self) -> None:
        if self.groups < 1 or self.dim < 2 * self.groups:
            raise ConfigError(f"RasterEncoderConfig.dim: expected >= 2*groups with groups >= 1, got dim {self.dim}, groups {self.groups}")
        if self.dim % self.groups or (self.dim // 2) % self.groups:
            raise ConfigError(f"RasterEncoderConfig.dim: expected a multiple of 2*groups = {2 * self.groups}, got {self.dim}")
        if self.stages < 1:
            raise ConfigError(f"RasterEncoderConfig.stages: expected >= 1, got {self.stages}")


def _conv_block(cin: int, cout: int, stride: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True))


class RasterBEVEncoder(SceneEncoder):
    """Raster ``[B, C, H, W]`` -> :class:`SceneFeatures` with ``bev [B, D, ceil(H/2^s), ceil(W/2^s)]``.

    Each stage is a stride-2 conv followed by a stride-1 conv (GroupNorm + ReLU). Tokens are
    layer-normalised (attention layers use memory as given) and carry a sine encoding of their
    metric cell centre as ``pos``.
    """

    def __init__(self, cfg: RasterEncoderConfig) -> None:
        super().__init__()
        self.cfg, self.dim, self.extent = cfg, cfg.dim, tuple(tuple(map(float, r)) for r in cfg.roi)
        widths = [cfg.dim // 2] + [cfg.dim] * (cfg.stages - 1)
        blocks, cin = [], cfg.in_channels
        for w in widths:
            blocks += [_conv_block(cin, w, 2, cfg.groups), _conv_block(w, w, 1, cfg.groups)]
            cin = w
        self.backbone = nn.Sequential(*blocks)
        self.proj = nn.Conv2d(cin, cfg.dim, 1)
        self.norm = nn.LayerNorm(cfg.dim)

    def forward(self, inputs: InputBatch) -> SceneFeatures:
        """``inputs.raster [B, C, H, W]`` -> tokens/pos ``[B, h*w, D]``, bev ``[B, D, h, w]``."""
        raster = require_inputs(inputs, "RasterBEVEncoder.forward").raster
        if raster.shape[1] != self.cfg.in_channels:
            raise ContractError(f"InputBatch.raster: expected {self.cfg.in_channels} channels, got {tuple(raster.shape)}")
        flips = [d for d, f in ((2, self.cfg.raster_x_descending), (3, self.cfg.raster_y_descending)) if f]
        if flips:
            raster = raster.flip(flips)
        fine = None
        x = raster
        for i, block in enumerate(self.backbone):
            x = block(x)
            if i == 1 and self.cfg.stages >= 2:
                fine = x  # first stage: [B, D/2, 2h, 2w]
        x = self.proj(x)
        b, d, h, w = x.shape
        tokens = self.norm(x.flatten(2).transpose(1, 2))
        bev = tokens.transpose(1, 2).reshape(b, d, h, w)
        centres = cell_centers(h, w, self.extent, device=x.device, dtype=x.dtype).reshape(1, h * w, 2)
        pos = metric_encoding(centres, self.extent, d).expand(b, -1, -1)
        return SceneFeatures(tokens=tokens, pos=pos, bev=bev, bev_extent=self.extent, fine=fine)


__all__ = ["SceneFeatures", "SceneEncoder", "RasterEncoderConfig", "RasterBEVEncoder", "cell_centers"]
