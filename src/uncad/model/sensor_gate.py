"""Free-space gate: detections that the sensor raster contradicts are suppressed (eval only).

A detection is *contradicted* when the raster sees the place where it stands, and sees nothing
there: the visibility channel is 1 at its centre (in range, not in an occlusion shadow) and
none of the three agent-occupancy channels (now, 0.5 s and 1.0 s ago) is above ``occupancy``
anywhere within ``radius`` metres of it (a square window of pixels). A real agent shows in the
occupancy of at least one of those frames; an agent hidden in a shadow is not contradicted,
because the sensor cannot see it; only a claim about visible free space is.

Why (docs/findings.md, "Agent velocity and ghosts"): on real-train, half of the detections that
vetoed the SparseDrive baseline's top plan stood more than 2 m from every GT agent, 87 % of
them on pixels without occupancy and 81 % in visible space. The gate reads only the model's
own input (the raster the encoder saw), never ground truth. It is a post-processing of the
detector, like non-maximum suppression; it lowers the logits of contradicted detections by
``SUPPRESS`` so every consumer (UCAS's agent check, the detection metrics, the figures) sees
the same set.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import ContractError
from ..sim.perception import AGENT_CHANNEL_SECONDS, Channel, PerceptionConfig

SUPPRESS = 20.0  # logit units subtracted from every class of a contradicted detection


def contradicted(raster: torch.Tensor, boxes: torch.Tensor, radius: float = 1.0, occupancy: float = 0.5) -> torch.Tensor:
    """``[B, A]`` bool: detections ``boxes [B, A, 5]`` (ego frame, metres) that stand on visible,
    unoccupied raster pixels ``raster [B, C, H, W]`` (the simulated sensor's layout,
    :class:`uncad.sim.perception.Channel`). Centres outside the raster are never contradicted."""
    if raster.ndim != 4 or raster.shape[1] <= int(Channel.VISIBILITY):
        raise ContractError(f"contradicted.raster: expected [B, C > {int(Channel.VISIBILITY)}, H, W], got {tuple(raster.shape)}")
    if boxes.ndim != 3 or boxes.shape[-1] != 5 or boxes.shape[0] != raster.shape[0]:
        raise ContractError(f"contradicted.boxes: expected [B={raster.shape[0]}, A, 5], got {tuple(boxes.shape)}")
    cfg = PerceptionConfig()
    b, _, h, w = raster.shape
    if (h, w) != cfg.shape[1:]:
        raise ContractError(f"contradicted.raster: expected the simulated sensor's {cfg.shape[1:]} pixels, got {(h, w)}")
    occ_channels = [int(c) for c, _ in AGENT_CHANNEL_SECONDS]
    occ = (raster[:, occ_channels].float() > occupancy).any(1, keepdim=True).float()  # [B, 1, H, W]
    k = max(int(round(radius / cfg.resolution)), 0)
    if k:
        occ = F.max_pool2d(occ, 2 * k + 1, stride=1, padding=k)
    row = torch.floor((cfg.roi_x[1] - boxes[..., 0]) / cfg.resolution).long()  # pixel holding the centre
    col = torch.floor((cfg.roi_y[1] - boxes[..., 1]) / cfg.resolution).long()
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    flat = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).view(b, -1)
    seen = raster[:, int(Channel.VISIBILITY)].float().reshape(b, -1).gather(1, flat) > 0.5
    occupied = occ.reshape(b, -1).gather(1, flat) > 0.5
    return inside & seen & ~occupied


def suppress_contradicted(logits: torch.Tensor, raster: torch.Tensor, boxes: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """``logits [B, A, C]`` with :data:`SUPPRESS` subtracted where :func:`contradicted`."""
    gate = contradicted(raster, boxes, radius)
    return logits - SUPPRESS * gate.unsqueeze(-1).to(logits.dtype)


__all__ = ["SUPPRESS", "contradicted", "suppress_contradicted"]
