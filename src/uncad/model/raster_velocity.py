"""Agent velocity read off the raster's past occupancy (eval only): a template match per detection.

The velocity head (``agent_velocity``) regresses each agent's velocity from 2 m BEV cells; on
real-val its error on moving agents is ~2 m/s, and constant velocity of the *true* velocity
would cut the motion error of moving agents four-fold (docs/findings.md). The raster itself
holds the answer at 0.5 m: the agent-occupancy channel of now and of 1.0 s ago. This module
finds, for every detection, the shift that best carries the occupancy pattern around it now onto
the pattern 1.0 s ago, and reports ``-shift / 1.0 s`` as its velocity:

1. *Centre now.* The detected box is slid over the current occupancy (±``centre_search_m``) to
   the position it covers best; a detection that covers less than ``min_overlap`` of occupied
   pixels there (hidden in a shadow, a ghost) keeps the head's velocity.
2. *Template.* The current occupancy is sampled on a grid over the box enlarged by
   ``patch_margin_m`` on every side: the agent *and* the free space around it, so a car in a
   row of parked cars matches itself and not its neighbour.
3. *Match.* The template is compared (mean absolute difference) with the occupancy of 1.0 s ago
   at shifts within ``search_m`` of the head's own guess (``-v̂ · 1 s``), coarse then fine, with
   a small penalty ``prior_weight`` per metre away from that guess (ties between repeated
   patterns go to the head). Vectorised over batch, agents and shifts (``grid_sample``).

It reads only the model's input raster, never ground truth, and changes nothing while training
(like :mod:`uncad.model.sensor_gate`). The motion modes, offsets from the constant-velocity
extrapolation, then start from the refined velocity.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..errors import ConfigError, ContractError
from ..sim.perception import AGENT_CHANNEL_SECONDS, Channel, PerceptionConfig


@dataclass(frozen=True)
class RasterVelocityConfig:
    """Search and template settings (metres; module docstring)."""

    search_m: float = 3.0
    coarse_step_m: float = 0.5
    fine_step_m: float = 0.125
    centre_search_m: float = 1.0
    patch_margin_m: float = 1.0
    prior_weight: float = 0.05
    min_overlap: float = 0.5

    def __post_init__(self) -> None:
        for name in ("search_m", "coarse_step_m", "fine_step_m", "centre_search_m", "patch_margin_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"RasterVelocityConfig.{name}: expected > 0 metres, got {getattr(self, name)}")
        if self.prior_weight < 0 or not 0.0 < self.min_overlap <= 1.0:
            raise ConfigError("RasterVelocityConfig: expected prior_weight >= 0 and min_overlap in (0, 1]")


PAST_CHANNEL, PAST_SECONDS = next((ch, s) for ch, s in AGENT_CHANNEL_SECONDS if s == 1.0)


def _box_grid(boxes: torch.Tensor, nu: int, nv: int, extent: float = 0.35, margin: float = 0.0) -> torch.Tensor:
    """``[B, A, nu*nv, 2]`` points on an ``nu x nv`` grid over each box (x, y, yaw, length,
    width) grown by ``margin`` metres on every side, spanning ``2*extent`` of its size."""
    u = torch.linspace(-extent, extent, nu, device=boxes.device, dtype=boxes.dtype)
    v = torch.linspace(-extent, extent, nv, device=boxes.device, dtype=boxes.dtype)
    uu, vv = torch.meshgrid(u, v, indexing="ij")
    x, y, yaw, length, width = boxes.unbind(-1)
    lu = uu.reshape(-1) * (length[..., None] + 2 * margin)
    wv = vv.reshape(-1) * (width[..., None] + 2 * margin)
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    return torch.stack([x[..., None] + c * lu - s * wv, y[..., None] + s * lu + c * wv], -1)


def _to_grid(pts: torch.Tensor, cfg: PerceptionConfig, h: int, w: int, offset: bool = True) -> torch.Tensor:
    """``grid_sample`` coordinates (column, row in [-1, 1]) of ego-frame points ``[..., 2]``; with
    ``offset=False`` the linear part only, for displacements. Pixel centres at +0.5 (perception's frame)."""
    sx, sy = -2.0 / (cfg.resolution * h), -2.0 / (cfg.resolution * w)
    gx, gy = pts[..., 1] * sy, pts[..., 0] * sx
    if offset:
        gx, gy = gx + cfg.roi_y[1] * 2.0 / (cfg.resolution * w) - 1.0, gy + cfg.roi_x[1] * 2.0 / (cfg.resolution * h) - 1.0
    return torch.stack([gx, gy], -1)


def _sample_grid(channel: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear values of ``channel [B, H, W]`` at ``grid [B, ..., 2]`` (``_to_grid``; 0 outside)."""
    out = F.grid_sample(channel[:, None], grid.reshape(grid.shape[0], -1, 1, 2).to(channel.dtype), align_corners=False)
    return out.reshape(grid.shape[:-1])


def _sample(channel: torch.Tensor, pts: torch.Tensor, cfg: PerceptionConfig) -> torch.Tensor:
    """Bilinear values of ``channel [B, H, W]`` at ego-frame points ``pts [B, ..., 2]`` (0 outside)."""
    return _sample_grid(channel, _to_grid(pts, cfg, *channel.shape[1:]))


def _offsets(radius: float, step: float, like: torch.Tensor) -> torch.Tensor:
    r = torch.arange(-radius, radius + 1e-6, step, device=like.device, dtype=like.dtype)
    dx, dy = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], -1)  # [D, 2]


def _best(score: torch.Tensor, shifts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The shift ``[B, A, 2]`` of the highest ``score [B, A, D]`` among ``shifts [B, A, D, 2]``, and that score."""
    i = score.argmax(-1)
    return torch.gather(shifts, 2, i[..., None, None].expand(-1, -1, 1, 2))[:, :, 0], score.max(-1).values


def _shifted(channel: torch.Tensor, pts: torch.Tensor, shifts: torch.Tensor, cfg: PerceptionConfig) -> torch.Tensor:
    """``[B, A, D, P]`` values of ``channel`` at every point ``pts [B, A, P, 2]`` moved by every
    shift ``[B, A, D, 2]``. The transform to grid coordinates is affine, so points and shifts are
    transformed apart and the ``D x P`` grid is built by one broadcast add (the cost of the match)."""
    h, w = channel.shape[1:]
    grid = _to_grid(pts, cfg, h, w)[:, :, None] + _to_grid(shifts, cfg, h, w, offset=False)[:, :, :, None]
    return _sample_grid(channel, grid)


def _cover(now: torch.Tensor, pts: torch.Tensor, centre: torch.Tensor, radius: float, step: float, cfg: PerceptionConfig):
    shifts = centre[:, :, None] + _offsets(radius, step, pts)[None, None]  # [B, A, D, 2]
    return _best(_shifted(now, pts, shifts, cfg).mean(-1), shifts)


def _match(past, tmpl, pts, centre, guess, radius, step, weight, cfg):
    shifts = centre[:, :, None] + _offsets(radius, step, pts)[None, None]
    diff = (_shifted(past, pts, shifts, cfg) - tmpl[:, :, None]).abs_().mean(-1)
    return _best(-diff - weight * (shifts - guess[:, :, None]).norm(dim=-1), shifts)


def refine_velocity(
    raster: torch.Tensor, boxes: torch.Tensor, velocity: torch.Tensor, config: RasterVelocityConfig = RasterVelocityConfig()
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(velocity [B, A, 2] m/s, matched [B, A] bool)``: each detection's velocity from the
    raster's occupancy now and 1.0 s ago (module docstring); unmatched detections keep
    ``velocity``. ``raster [B, C, H, W]`` in the simulated sensor's layout, ``boxes [B, A, 5]``
    ego frame (x, y, yaw, length, width), ``velocity [B, A, 2]`` the head's estimate."""
    cfg = PerceptionConfig()
    if raster.ndim != 4 or raster.shape[1] <= int(PAST_CHANNEL) or tuple(raster.shape[2:]) != cfg.shape[1:]:
        raise ContractError(
            f"refine_velocity.raster: expected [B, C > {int(PAST_CHANNEL)}, {cfg.shape[1]}, {cfg.shape[2]}], got {tuple(raster.shape)}"
        )
    if boxes.ndim != 3 or boxes.shape[-1] != 5 or boxes.shape[0] != raster.shape[0] or velocity.shape != boxes.shape[:2] + (2,):
        raise ContractError(
            f"refine_velocity: expected boxes [B, A, 5] and velocity [B, A, 2], got {tuple(boxes.shape)} and {tuple(velocity.shape)}"
        )
    c = config
    raster, boxes, v0 = raster.detach().float(), boxes.detach().float(), velocity.detach().float()
    now, past = raster[:, Channel.AGENTS_T0], raster[:, PAST_CHANNEL]
    inner = _box_grid(boxes, 5, 3)
    zero = torch.zeros_like(boxes[..., :2])
    d0, _ = _cover(now, inner, zero, c.centre_search_m, c.centre_search_m / 4, cfg)
    d0, overlap = _cover(now, inner, d0, c.centre_search_m / 4, c.centre_search_m / 16, cfg)
    matched = overlap >= c.min_overlap
    out = v0.clone()
    if matched.any():  # only matched detections are searched (the rest keep the head's velocity)
        bi, ai = matched.nonzero(as_tuple=True)
        now_m, past_m, sel = now[bi], past[bi], boxes[bi, ai][:, None]  # each matched detection its own batch row
        moved = torch.cat([sel[..., :2] + d0[bi, ai][:, None], sel[..., 2:]], -1)
        patch = _box_grid(moved, 17, 11, extent=0.5, margin=c.patch_margin_m)
        tmpl = _sample(now_m, patch, cfg)
        guess = -v0[bi, ai][:, None] * PAST_SECONDS
        d, _ = _match(past_m, tmpl, patch, guess, guess, c.search_m, c.coarse_step_m, c.prior_weight, cfg)
        d, _ = _match(past_m, tmpl, patch, d, guess, c.coarse_step_m, c.fine_step_m, c.prior_weight, cfg)
        out[bi, ai] = -d[:, 0] / PAST_SECONDS
    return out.to(velocity.dtype), matched


__all__ = ["RasterVelocityConfig", "refine_velocity"]
