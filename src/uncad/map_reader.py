"""A no-learning map baseline: vectorise the sensor raster's own map channels.

The simulated sensor draws what it sees of the map into the raster (``uncad.sim.perception``):
dividers and boundaries as thin lines, crossings as filled areas, all faded with range, hidden
in occlusion shadows, dropped out and cluttered. :func:`read_map` turns those channels into
vectorised map elements the way a hand-written pipeline would, with no learning:

* lines (divider, boundary): threshold, close 1-pixel gaps, thin to a 1-pixel skeleton
  (Zhang-Suen), cut the skeleton at junctions, trace each piece from one end to the other,
  drop pieces shorter than ``min_length_m``, resample to ``P`` points;
* crossings: threshold, outer contours of the blobs larger than ``min_area_m2``, resampled as
  closed rings (first point repeated at the end, as the GT outlines are);
* score of an element: its mean channel intensity (clipped to [0, 1]) times
  ``1 - exp(-length / 5 m)``, so long, bright elements rank first.

What it cannot do is what a learned head must: complete what the occlusion hides, and tell a
clutter blob from a real line. Its map AP is the reference a learned map head has to beat
(``uncad eval --baselines`` prints it as the "raster map reader" row).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import resample_polyline
from .scene import MAP_POINTS, MapClass
from .sim.perception import Channel, PerceptionConfig, raster_to_ego

_LINE_CHANNELS = ((MapClass.DIVIDER, Channel.DIVIDER), (MapClass.BOUNDARY, Channel.BOUNDARY))


@dataclass(frozen=True)
class MapReaderConfig:
    """threshold: channel value counted as drawn; min_length_m / min_area_m2: smallest line /
    crossing kept; max_elements: elements per sample (best scores first); points: P."""

    threshold: float = 0.25
    min_length_m: float = 2.0
    min_area_m2: float = 2.0
    max_elements: int = 50
    points: int = MAP_POINTS


_NEIGHBOURS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))  # P2..P9, clockwise from north


def thin(mask: np.ndarray) -> np.ndarray:
    """Zhang-Suen thinning of a boolean image ``[H, W]`` to a 1-pixel-wide skeleton (vectorised per sub-iteration)."""
    img = np.pad(mask.astype(np.uint8), 1)
    h, w = img.shape
    while True:
        changed = False
        for step in (0, 1):
            n = [img[1 + dy : h - 1 + dy, 1 + dx : w - 1 + dx] for dy, dx in _NEIGHBOURS]
            p = img[1:-1, 1:-1]
            b = sum(n)
            a = sum(((n[k] == 0) & (n[(k + 1) % 8] == 1)).astype(np.uint8) for k in range(8))
            if step == 0:
                c1, c2 = n[0] * n[2] * n[4], n[2] * n[4] * n[6]
            else:
                c1, c2 = n[0] * n[2] * n[6], n[0] * n[4] * n[6]
            rm = (p == 1) & (b >= 2) & (b <= 6) & (a == 1) & (c1 == 0) & (c2 == 0)
            if rm.any():
                p[rm] = 0
                changed = True
        if not changed:
            return img[1:-1, 1:-1].astype(bool)


def _neighbour_count(skel: np.ndarray) -> np.ndarray:
    k = np.ones((3, 3), np.float32)
    k[1, 1] = 0
    return cv2.filter2D(skel.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT).round().astype(int) * skel


def _trace(pixels: np.ndarray) -> np.ndarray:
    """Order the pixels ``[n, 2]`` of one skeleton piece from an end to the other (greedy walk)."""
    if len(pixels) <= 2:
        return pixels
    d = np.abs(pixels[:, None] - pixels[None]).max(-1)  # Chebyshev: 8-neighbours at 1
    deg = (d == 1).sum(1)
    start = int(np.argmin(deg))
    order, used = [start], np.zeros(len(pixels), bool)
    used[start] = True
    for _ in range(len(pixels) - 1):
        cur = order[-1]
        cand = np.where(used, np.inf, d[cur])
        nxt = int(np.argmin(cand))
        if not np.isfinite(cand[nxt]):
            break
        order.append(nxt)
        used[nxt] = True
    return pixels[order]


def _score(channel: np.ndarray, pixels: np.ndarray, length: float) -> float:
    mean = float(np.clip(channel[pixels[:, 0], pixels[:, 1]], 0.0, 1.0).mean()) if len(pixels) else 0.0
    return mean * (1.0 - np.exp(-length / 5.0))


def read_map(
    raster: np.ndarray, config: MapReaderConfig = MapReaderConfig(), perception: PerceptionConfig = PerceptionConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised map of one raster ``[C, H, W]``: points ``[M, P, 2]`` (ego metres) and class scores ``[M, 3]``.

    ``M = config.max_elements``; unused slots have score 0 (and points at the origin).
    """
    res = perception.resolution
    elements: list[tuple[float, int, np.ndarray]] = []
    for cls, ch in _LINE_CHANNELS:
        chan = raster[int(ch)]
        mask = cv2.morphologyEx((chan >= config.threshold).astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)
        skel = thin(mask)
        skel &= _neighbour_count(skel) <= 2  # cut at junctions
        n, labels = cv2.connectedComponents(skel.astype(np.uint8), connectivity=8)
        for k in range(1, n):
            pix = np.argwhere(labels == k)
            if len(pix) * res < config.min_length_m:
                continue
            path = _trace(pix)
            xy = raster_to_ego(path.astype(np.float64), perception)
            length = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
            if length < config.min_length_m:
                continue
            elements.append((_score(chan, path, length), int(cls), resample_polyline(xy, config.points)))
    chan = raster[int(Channel.PED_CROSSING)]
    mask = (chan >= config.threshold).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    for c in contours:
        pix = c[:, 0, ::-1]  # (row, col)
        if cv2.contourArea(c) * res * res < config.min_area_m2 or len(pix) < 3:
            continue
        xy = raster_to_ego(pix.astype(np.float64), perception)
        ring = np.concatenate([xy, xy[:1]])
        length = float(np.linalg.norm(np.diff(ring, axis=0), axis=1).sum())
        inside = np.zeros_like(mask)
        cv2.drawContours(inside, [c], -1, 1, thickness=-1)
        elements.append((_score(chan, np.argwhere(inside > 0), length), int(MapClass.PED_CROSSING), resample_polyline(ring, config.points)))
    elements.sort(key=lambda e: -e[0])
    m = config.max_elements
    points = np.zeros((m, config.points, 2), np.float32)
    scores = np.zeros((m, len(MapClass)), np.float32)
    for i, (s, cls, pts) in enumerate(elements[:m]):
        points[i], scores[i, cls] = pts, s
    return points, scores


def read_maps(rasters, config: MapReaderConfig = MapReaderConfig()) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_map` over rasters ``[N, C, H, W]`` (or a list): points ``[N, M, P, 2]``, scores ``[N, M, 3]``."""
    out = [read_map(np.asarray(r), config) for r in rasters]
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])


__all__ = ["MapReaderConfig", "read_map", "read_maps", "thin"]
