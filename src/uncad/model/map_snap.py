"""Map points snapped onto what the sensor draws (``map_snap_radius``, eval only).

The learned map head places its boundaries about a metre off: on real-train only 16 % of the GT
boundaries have a prediction within a Chamfer distance of 0.5 m, though 66 % have one within
1.5 m (docs/training_recipe.md, "Map points snapped to the raster"). Where the sensor raster
draws the element's class near a predicted point, the drawn pixels say where the line is to a
pixel (0.5 m). Each point of a divider or boundary (the element's top class) moves to the
centroid of the lit pixels of its class's channel (the current view, or with memory channels
also the sensor's past views) within ``radius`` metres of the pixel it falls in; points with no
lit pixel that near, hidden parts of the element and pedestrian crossings stay where the head
put them. Only the sensor's input raster is read, never a GT map.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import ContractError
from ..scene import MapClass
from ..sim.perception import MAP_CHANNELS, MEMORY_CHANNELS, Channel, PerceptionConfig

# class index of MapPrediction.logits -> raster channel; pedestrian crossings are areas, not lines: not snapped
SNAPPED = ((int(MapClass.DIVIDER), Channel.DIVIDER), (int(MapClass.BOUNDARY), Channel.BOUNDARY))
LIT = 0.25  # a channel value counted as drawn (the raster reader's threshold)


def _disc(radius_px: float, device) -> torch.Tensor:
    k = int(radius_px)
    d = torch.arange(-k, k + 1, device=device, dtype=torch.float32)
    return ((d[:, None] ** 2 + d[None, :] ** 2) <= radius_px**2 + 1e-6).float()


def snap_to_raster(points: torch.Tensor, cls: torch.Tensor, raster: torch.Tensor, radius: float) -> torch.Tensor:
    """``points [B, M, P, 2]`` (ego metres) with those of dividers and boundaries (``cls [B, M]``,
    the element's top class) moved to the centroid of their channel's lit pixels within ``radius``
    metres; ``raster [B, C, H, W]`` is the simulated sensor's layout (:class:`Channel`, memory
    channels after it when present)."""
    if points.ndim != 4 or points.shape[-1] != 2 or cls.shape != points.shape[:2]:
        raise ContractError(f"snap_to_raster: expected points [B, M, P, 2] and cls [B, M], got {tuple(points.shape)}, {tuple(cls.shape)}")
    cfg = PerceptionConfig()
    b, c, h, w = raster.shape
    if (h, w) != cfg.shape[1:] or c <= int(Channel.VISIBILITY) or raster.shape[0] != points.shape[0]:
        want = f"[B={points.shape[0]}, C >= {int(Channel.VISIBILITY) + 1}, {cfg.shape[1]}, {cfg.shape[2]}]"
        raise ContractError(f"snap_to_raster.raster: expected {want} of the simulated sensor, got {tuple(raster.shape)}")
    if radius <= 0:
        return points
    with torch.autocast(raster.device.type, enabled=False):  # metre sums in full precision under mixed precision
        return _snap(points.float(), cls, raster.float(), radius, cfg).to(points.dtype)


def _snap(points: torch.Tensor, cls: torch.Tensor, raster: torch.Tensor, radius: float, cfg: PerceptionConfig) -> torch.Tensor:
    """:func:`snap_to_raster` on float32 inputs: one disc convolution per snapped class gives the
    count and the summed pixel centres of the lit pixels around every pixel."""
    b, c, h, w = raster.shape
    res = cfg.resolution
    memory = c >= MEMORY_CHANNELS[-1] + 1
    # pixel centres in ego metres
    x = cfg.roi_x[1] - (torch.arange(h, device=raster.device, dtype=torch.float32) + 0.5) * res
    y = cfg.roi_y[1] - (torch.arange(w, device=raster.device, dtype=torch.float32) + 0.5) * res
    gx, gy = x[:, None].expand(h, w), y[None, :].expand(h, w)
    kernel = _disc(radius / res, raster.device)[None, None]
    pad = kernel.shape[-1] // 2
    row = torch.floor((cfg.roi_x[1] - points[..., 0]) / res).long()  # [B, M, P]
    col = torch.floor((cfg.roi_y[1] - points[..., 1]) / res).long()
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    flat = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).reshape(b, -1)
    out = points.clone()
    for k, channel in SNAPPED:
        lit = raster[:, int(channel)].float() > LIT
        if memory:
            lit = lit | (raster[:, MEMORY_CHANNELS[MAP_CHANNELS.index(channel)]].float() > LIT)
        lit = lit.float()[:, None]  # [B, 1, H, W]
        sums = F.conv2d(torch.cat([lit, lit * gx, lit * gy], 1).reshape(b * 3, 1, h, w), kernel, padding=pad).reshape(b, 3, h * w)
        at = sums.gather(2, flat[:, None].expand(b, 3, flat.shape[1])).reshape(b, 3, *points.shape[1:3])  # [B, 3, M, P]
        hit = inside & (at[:, 0] > 0.5) & (cls == k)[..., None]
        centroid = torch.stack([at[:, 1], at[:, 2]], -1) / at[:, 0].clamp_min(1.0)[..., None]
        out = torch.where(hit[..., None], centroid, out)
    return out
