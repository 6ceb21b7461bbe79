"""Scene encoders: perception input -> scene features shared by every head.

A :class:`SceneEncoder` turns an :class:`~uncad.batch.InputBatch` into :class:`SceneFeatures`,
a BEV feature map plus its flattened tokens and metric positional embeddings. The raster
encoder here is the CPU path (DESIGN.md §5); a camera (lift-splat) encoder implements the same
interface so the heads never know which sensor fed them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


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

    :meth:`cell_centers` gives the metric centre of each cell and :meth:`grid_coords` maps
    metric points to the normalised coordinates ``F.grid_sample(bev, grid, align_corners=False)``
    expects, so sampling heads never re-derive the convention.
    """

    tokens: torch.Tensor
    pos: torch.Tensor
    bev: torch.Tensor
    bev_extent: tuple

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


__all__ = ["SceneFeatures", "cell_centers"]
