"""The footprint boundary test of UCAS (``UCASConfig.boundary_footprint``; not in the authors' code).

The authors' boundary term flags a waypoint that comes within ``boundary_distance`` of a
boundary *point* (or whose step crosses the nearest boundary). That distance is a proxy for the
car's body touching the kerb, and a poor one: at 0.5 m it misses a kerb 0.8 m beside the
waypoint that the car's 1.85 m width already covers, at 1.65 m it flags plans that keep their
lane (docs/ucas.md, "Boundary distance"). :func:`footprint_boundary_steps` tests the body
itself: a waypoint is flagged when a kept boundary has a point inside the ego footprint there.

- The polylines are resampled so that consecutive points are at most :data:`RESAMPLE` metres
  apart (a map's points are metres apart; a kerb between two of them would slip through).
- The footprint is ``ego_length`` × ``ego_width`` (unscaled: the car, not UCAS's enlarged agent
  box), its centre ``forward_offset`` ahead of the waypoint along the heading ``yaw`` (the
  heading UCAS's agent term uses).
- Points inside the footprint of the ego standing at its t = 0 pose are ignored: no plan can
  move off a kerb the car already touches (a car parked at the kerb, a narrow street). This is
  the boundary counterpart of ``added_contact_only``; without it the test costs 0.06 m of DE on
  the training views for its DACR gain (docs/findings.md, point 23).

Batched over samples, candidates and steps; positions in metres, ego frame (x forward, y left).
"""

from __future__ import annotations

import math

import torch

RESAMPLE = 0.25  # metres between the boundary points the test checks


def resample_polylines(points: torch.Tensor, step: float = RESAMPLE) -> torch.Tensor:
    """Polylines ``[B, M, P, 2]`` with points added so that no two consecutive ones are more than
    ``step`` metres apart: ``[B, M, Q, 2]`` (every segment cut into the same number of pieces,
    enough for the longest one)."""
    seg = points[:, :, 1:] - points[:, :, :-1]
    longest = float(seg.norm(dim=-1).max()) if seg.numel() else 0.0
    k = max(1, math.ceil(longest / step))
    t = torch.arange(k, dtype=points.dtype, device=points.device) / k
    inner = (points[:, :, :-1, None] + seg[:, :, :, None] * t[:, None]).flatten(2, 3)
    return torch.cat([inner, points[:, :, -1:]], 2)


def footprint_boundary_steps(
    traj: torch.Tensor,
    yaw: torch.Tensor,
    points: torch.Tensor,
    keep: torch.Tensor,
    ego_length: float,
    ego_width: float,
    forward_offset: float,
    margin: float = 0.0,
    ignore_standing: bool = True,
) -> torch.Tensor:
    """``[B, N, T]`` bool: a kept boundary point inside the ego footprint at the waypoint.

    traj ``[B, N, T, 2]`` waypoints; yaw ``[B, N, T]`` their headings (radians); points
    ``[B, M, P, 2]`` boundary polylines; keep ``[B, M]`` which of them count. ``margin`` metres
    grow (or, negative, shrink) the footprint on every side; with ``ignore_standing`` (UCAS's
    rule) points inside the standing ego's footprint (origin, heading 0) are ignored (module
    docstring). The two parameters are there for the study of docs/findings.md, point 23."""
    B = traj.shape[0]
    pts = resample_polylines(points)  # [B, M, Q, 2]
    valid = keep[:, :, None].expand(pts.shape[:3]).reshape(B, -1)  # [B, MQ]
    pts = pts.reshape(B, -1, 2)
    half_l, half_w = ego_length / 2 + margin, ego_width / 2 + margin
    if ignore_standing:
        valid = valid & ~(((pts[..., 0] - forward_offset).abs() <= half_l) & (pts[..., 1].abs() <= half_w))
    c, s = torch.cos(yaw), torch.sin(yaw)
    centre = traj + forward_offset * torch.stack([c, s], -1)
    rel = pts[:, None, None] - centre[:, :, :, None]  # [B, N, T, MQ, 2]
    lon = rel[..., 0] * c[..., None] + rel[..., 1] * s[..., None]
    lat = rel[..., 1] * c[..., None] - rel[..., 0] * s[..., None]
    return ((lon.abs() <= half_l) & (lat.abs() <= half_w) & valid[:, None, None]).any(-1)


__all__ = ["RESAMPLE", "resample_polylines", "footprint_boundary_steps"]
