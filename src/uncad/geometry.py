"""Planar geometry shared by every module: SE(2) poses, frame changes, boxes, polylines.

Conventions (DESIGN.md §2): metres; the ego frame has x forward, y left; yaw in radians,
counter-clockwise, 0 = +x. The nuScenes LIDAR_TOP planning frame has x right, y forward:
``x_lidar = -y_ego``, ``y_lidar = x_ego``.

All functions are vectorised over leading dimensions and never modify their inputs.
"""

from __future__ import annotations

import numpy as np

# Ego footprint used by every planning metric (DESIGN.md §2).
EGO_LENGTH = 4.084
EGO_WIDTH = 1.85
EGO_CENTER_OFFSET = 0.5  # footprint centre lies this far ahead of the trajectory point


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(yaw: np.ndarray | float) -> np.ndarray:
    """Rotation matrices ``[..., 2, 2]`` for yaw angles ``[...]``."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def world_to_local(points: np.ndarray, origin_xy: np.ndarray, origin_yaw: float) -> np.ndarray:
    """Express world points ``[..., 2]`` in the frame of a pose (origin_xy ``[2]``, yaw)."""
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    d = np.asarray(points, dtype=np.float64) - np.asarray(origin_xy, dtype=np.float64)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def local_to_world(points: np.ndarray, origin_xy: np.ndarray, origin_yaw: float) -> np.ndarray:
    """Inverse of :func:`world_to_local`."""
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    p = np.asarray(points, dtype=np.float64)
    o = np.asarray(origin_xy, dtype=np.float64)
    return np.stack([c * p[..., 0] - s * p[..., 1] + o[0], s * p[..., 0] + c * p[..., 1] + o[1]], -1)


def ego_to_lidar(points: np.ndarray) -> np.ndarray:
    """Ego frame (x fwd, y left) -> nuScenes lidar planning frame (x right, y fwd)."""
    p = np.asarray(points)
    return np.stack([-p[..., 1], p[..., 0]], -1)


def lidar_to_ego(points: np.ndarray) -> np.ndarray:
    """nuScenes lidar planning frame (x right, y fwd) -> ego frame (x fwd, y left)."""
    p = np.asarray(points)
    return np.stack([p[..., 1], -p[..., 0]], -1)


def ego_yaw_to_lidar(yaw: np.ndarray | float) -> np.ndarray:
    """Yaw measured in the ego frame -> the same heading measured in the lidar frame."""
    return wrap_angle(np.asarray(yaw) + np.pi / 2)


def lidar_yaw_to_ego(yaw: np.ndarray | float) -> np.ndarray:
    """Inverse of :func:`ego_yaw_to_lidar`."""
    return wrap_angle(np.asarray(yaw) - np.pi / 2)


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """Corners ``[..., 4, 2]`` (counter-clockwise from front-left) of oriented boxes.

    ``length`` is along the heading, ``width`` across it; all arguments broadcast.
    """
    x, y, yaw, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (x, y, yaw, length, width)))
    hl, hw = length / 2.0, width / 2.0
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([-hl, hw], -1), np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)], -2
    )  # [..., 4, 2]
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    cx = c * local[..., 0] - s * local[..., 1] + x[..., None]
    cy = s * local[..., 0] + c * local[..., 1] + y[..., None]
    return np.stack([cx, cy], -1)


def polyline_length(points: np.ndarray) -> float:
    """Total arc length of a polyline ``[N, 2]``."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline ``[N, 2]`` to ``num`` points evenly spaced by arc length.

    A closed outline must be passed with its first point repeated at the end; the result then
    also starts and ends at the same point. Degenerate input (one point or zero length) gives
    ``num`` copies of the first point.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise ValueError(f"resample_polyline: expected points of shape [N, 2], got {p.shape}")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if total <= 1e-9:
        return np.repeat(p[:1], num, axis=0)
    keep = np.concatenate([[True], seg > 1e-9])  # drop duplicate points so interp is well defined
    cum, p = cum[keep], p[keep]
    s = np.linspace(0.0, total, num)
    return np.stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])], -1)


def heading_from_positions(traj: np.ndarray, start_yaw: float = 0.0, min_step: float = 0.5) -> np.ndarray:
    """Heading per waypoint of trajectories ``[..., T, 2]`` that start at the origin.

    Each step's heading is the direction from the previous waypoint (the origin for step 0);
    where the ego moved less than ``min_step`` metres the previous heading is kept (the first
    falls back to ``start_yaw``), the convention of SparseDrive's box collision test.
    """
    t = np.asarray(traj, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(t[..., :1, :]), t[..., :-1, :]], -2)
    d = t - prev
    dist = np.linalg.norm(d, axis=-1)
    raw = np.arctan2(d[..., 1], d[..., 0])
    out = np.empty(t.shape[:-1])
    last = np.full(t.shape[:-2], float(start_yaw))
    for i in range(t.shape[-2]):
        last = np.where(dist[..., i] >= min_step, raw[..., i], last)
        out[..., i] = last
    return out


def quaternion_yaw(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """Yaw (rotation about z, radians, counter-clockwise from +x) of unit quaternions, ZYX convention."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
