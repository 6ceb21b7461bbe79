"""Planning anchors: K-means clusters of ground-truth ego futures, one set per driving command.

UGPnP encodes these clusters into its mode queries (paper §3C, following SparseDrive), so the
planner's ``N_e`` modes per command start from typical manoeuvres. ``fit_anchors`` clusters
training futures ``[N, T, 2]`` into ``[3, N_e, T, 2]`` (metres, ego frame, command order
RIGHT, LEFT, STRAIGHT); ``uncad anchors`` (:mod:`uncad.model.cli`) runs it on a data spec and writes an ``.npz`` file
that :meth:`uncad.model.families.Planner.set_anchors` loads. ``default_anchors`` gives
constant-speed, constant-turn-rate arcs used until a model is given fitted anchors.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError
from ..scene import FUTURE_STEPS, STEP_SECONDS, Command
from ..safe_io import check_npz

NUM_COMMANDS = len(Command)


def default_anchors(
    modes: int, steps: int = FUTURE_STEPS, dt: float = STEP_SECONDS, speed_range: tuple = (2.0, 12.0), turn_rate: float = 0.35
) -> np.ndarray:
    """Arcs ``[3, modes, steps, 2]`` (metres): speeds spread over ``speed_range`` (m/s), turn rate
    ``-turn_rate`` (RIGHT), ``+turn_rate`` (LEFT), 0 (STRAIGHT) rad/s. One mode -> mid speed."""
    speeds = np.linspace(*speed_range, modes) if modes > 1 else np.array([np.mean(speed_range)])
    rates = np.zeros(NUM_COMMANDS)
    rates[Command.RIGHT], rates[Command.LEFT] = -turn_rate, turn_rate
    t = np.arange(1, steps + 1) * dt  # [T]
    yaw = rates[:, None, None] * t  # [3, 1, T]
    # exact integration of a constant-speed, constant-turn-rate path (straight where rate = 0)
    safe = np.where(rates == 0, 1.0, rates)[:, None, None]
    x = np.where(rates[:, None, None] == 0, t, np.sin(yaw) / safe)
    y = np.where(rates[:, None, None] == 0, 0.0 * t, (1 - np.cos(yaw)) / safe)
    out = np.stack([x, y], axis=-1) * speeds[None, :, None, None]  # [3, modes, T, 2]
    return out.astype(np.float32)


def kmeans(points: np.ndarray, k: int, iters: int = 100, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's K-means with k-means++ seeding on ``points [N, F]`` (N >= k).

    Returns (centres ``[k, F]`` sorted by their last feature pair's distance from the origin so
    the order is reproducible, labels ``[N]``). An emptied cluster is re-seeded at the point
    farthest from its centre.
    """
    n = len(points)
    if n < k:
        raise ConfigError(f"kmeans.k: expected at most the number of points {n}, got {k}")
    rng = np.random.default_rng(seed)
    centres = [points[rng.integers(n)]]
    d2 = ((points - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        probs = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1.0 / n)
        centres.append(points[rng.choice(n, p=probs)])
        d2 = np.minimum(d2, ((points - centres[-1]) ** 2).sum(1))
    c = np.stack(centres).astype(np.float64)
    labels = np.zeros(n, dtype=np.int64)
    for it in range(iters):
        dist = ((points[:, None, :] - c[None]) ** 2).sum(-1)  # [N, k]
        new = dist.argmin(1)
        if it > 0 and np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=k)
        sums = np.zeros_like(c)
        np.add.at(sums, labels, points)
        empty = counts == 0
        c = np.where(empty[:, None], c, sums / np.maximum(counts, 1)[:, None])
        if empty.any():
            far = dist[np.arange(n), labels].argsort()[::-1][: int(empty.sum())]
            c[empty] = points[far]
    order = np.argsort(np.linalg.norm(c[:, -2:], axis=1), kind="stable")
    remap = np.empty(k, dtype=np.int64)
    remap[order] = np.arange(k)
    return c[order], remap[labels]


def fit_anchors(
    futures: np.ndarray, commands: np.ndarray, modes: int, mask: np.ndarray | None = None, iters: int = 100, seed: int = 0
) -> np.ndarray:
    """K-means anchors ``[3, modes, T, 2]`` (float32, metres) from GT ego futures.

    futures  [N, T, 2] metres, ego frame; commands [N] Command values; mask [N, T] valid steps
    (only complete futures are clustered). A command with fewer complete futures than ``modes``
    keeps those futures and fills the remaining modes from :func:`default_anchors`.
    """
    futures = np.asarray(futures, dtype=np.float64)
    commands = np.asarray(commands, dtype=np.int64)
    if futures.ndim != 3 or futures.shape[-1] != 2 or commands.shape != futures.shape[:1]:
        raise ConfigError(f"fit_anchors: expected futures [N, T, 2] and commands [N], got {futures.shape} and {commands.shape}")
    n, t, _ = futures.shape
    complete = np.ones(n, bool) if mask is None else np.asarray(mask, bool).all(1)
    out = default_anchors(modes, t).astype(np.float64)
    for cmd in range(NUM_COMMANDS):
        sel = futures[complete & (commands == cmd)].reshape(-1, t * 2)
        if len(sel) >= modes:
            out[cmd] = kmeans(sel, modes, iters, seed)[0].reshape(modes, t, 2)
        elif len(sel):
            out[cmd, : len(sel)] = sel.reshape(-1, t, 2)
    return out.astype(np.float32)


def save_anchors(path: str | Path, anchors: np.ndarray) -> None:
    """Write anchors ``[3, N_e, T, 2]`` to an ``.npz`` file (key ``anchors``; no pickle)."""
    np.savez(Path(path), anchors=np.asarray(anchors, dtype=np.float32))


def load_anchors(path: str | Path) -> np.ndarray:
    """Read anchors written by :func:`save_anchors`; validates shape ``[3, N, T, 2]`` and finiteness."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file", "an anchors .npz written by `uncad anchors`", "no such file")
    check_npz(path, lambda expected, got: DataError(path, "anchors", expected, got))
    try:
        with np.load(path, allow_pickle=False) as f:
            a = f["anchors"]
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as exc:  # missing, pickled, truncated, garbage
        raise DataError(path, "anchors", "an .npz with an 'anchors' array", type(exc).__name__) from None
    if a.dtype.kind not in "fiu" or a.ndim != 4 or a.shape[0] != NUM_COMMANDS or a.shape[-1] != 2 or not np.isfinite(a).all():
        raise DataError(path, "anchors", f"finite float array [{NUM_COMMANDS}, N_e, T, 2]", a.shape)
    return a.astype(np.float32)


__all__ = ["default_anchors", "kmeans", "fit_anchors", "save_anchors", "load_anchors"]
