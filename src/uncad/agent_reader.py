"""A no-learning detection baseline: the raster's current occupancy read as blobs.

The simulated sensor draws every agent it sees now as a filled box into the occupancy channel
``Channel.AGENTS_T0`` (``uncad.sim.perception``; agents in another's occlusion shadow and missed
agents are not drawn). :func:`read_agents` reads that channel the way a hand-written pipeline
would: threshold, 8-connected components, one detection per component at its pixel centroid,
ranked by area (largest first). It cannot tell a class; a learned detector has to.

Touching boxes draw one component. With ``AgentReaderConfig.split`` (the default) the reader
splits a component two ways, both classical image processing, no learning:

- **at a neck**: the distance transform ``d`` of the occupancy (each pixel's distance to free
  space) peaks once per box. Lower it by ``h = split_height_px`` and rebuild it by
  morphological reconstruction under ``d``; the pixels where ``d`` stands above the rebuilt
  surface form the seeds, one per connected group. A part gets a seed of its own when it
  rises above the neck that joins it to the rest and that neck is either more than ``h``
  below the top of the wider part or at least ``h`` below its own top. So a small box that
  touches a large one through a narrow neck comes apart even when it rises little above the
  neck (the neck lies far below the large box's top); a small box pressed flat against a large
  one's side has no top of its own and does not; the shallow ripples along one box's spine stay
  within ``h`` of its top and never split it (all tested). This is not the textbook h-maxima
  rule, which keeps a part only if it rises ``h`` above its own neck (measured in
  docs/findings.md point 21). The component's pixels then flood down ``d`` from the seeds
  (watershed by priority flood);
- **along a row**: a piece longer than ``split_length_m`` and at most ``split_width_m`` wide
  (its principal axes) is cut across its long axis into ``max(2, round(length /
  piece_length_m))`` equal parts (boxes parked bumper to bumper draw a rectangle with no neck).

A long vehicle drawn no wider than ``split_width_m`` is cut too (a 12 x 2.55 m bus draws wider
and stays whole; tested); the parameters were chosen on the training logs (docs/findings.md
point 21). Side-by-side boxes draw a wide rectangle with no neck and stay one blob.
``split=False`` is the plain blob reader of rounds 10 and 11. The reader's recall and precision
are the reference a learned detector must beat
(``uncad eval --baselines`` prints it beside the models), and its centroids can start a
detector's queries (``PlannerConfig.agent_reader_proposals``).

Only the sensor raster goes in: never a GT box.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage as ndi

from .errors import ConfigError, ContractError
from .sim.perception import Channel, PerceptionConfig, raster_to_ego

_EIGHT = np.ones((3, 3), bool)


@dataclass(frozen=True)
class AgentReaderConfig:
    """threshold: occupancy counted as drawn; max_agents: detections per sample (largest pieces
    first; the rest dropped); split: cut touching boxes apart (module docstring) with
    split_height_px (h, in distance-transform pixels: a part is seeded when its neck lies more
    than h below the larger part's top or at least h below its own),
    split_length_m / split_width_m (a piece longer than this and at most that wide is a row)
    and piece_length_m (the length of one box of a row)."""

    threshold: float = 0.5
    max_agents: int = 30
    split: bool = True
    split_height_px: float = 0.9
    split_length_m: float = 7.5
    split_width_m: float = 2.6
    piece_length_m: float = 4.8

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"AgentReaderConfig.threshold: expected an occupancy in (0, 1), got {self.threshold!r}")
        if int(self.max_agents) != self.max_agents or self.max_agents < 1:
            raise ConfigError(f"AgentReaderConfig.max_agents: expected a positive integer, got {self.max_agents!r}")
        if not isinstance(self.split, bool):
            raise ConfigError(f"AgentReaderConfig.split: expected true or false, got {self.split!r}")
        for name in ("split_height_px", "split_length_m", "split_width_m", "piece_length_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ConfigError(f"AgentReaderConfig.{name}: expected a positive number, got {v!r}")
        if self.piece_length_m > self.split_length_m:
            raise ConfigError(
                f"AgentReaderConfig.piece_length_m: expected at most split_length_m ({self.split_length_m}), got {self.piece_length_m!r}"
            )


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _flood(dist: np.ndarray, mask: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """Marker watershed by priority flood: the labelled ``seeds`` grow into the unlabelled
    ``mask`` pixels highest distance first, each pixel taking the label that reaches it first
    (ties in the order they were queued). Returns the labels ``[H, W]``."""
    lab = seeds.copy()
    h, w = lab.shape
    heap: list = []
    count = 0

    def push(r: int, c: int, label: int) -> None:
        nonlocal count
        for dr, dc in _NEIGHBOURS:
            a, b = r + dr, c + dc
            if 0 <= a < h and 0 <= b < w and mask[a, b] and lab[a, b] == 0:
                heapq.heappush(heap, (-float(dist[a, b]), count, a, b, label))
                count += 1

    for r, c in zip(*np.nonzero(lab)):
        push(int(r), int(c), int(lab[r, c]))
    while heap:
        _, _, r, c, label = heapq.heappop(heap)
        if lab[r, c] == 0:
            lab[r, c] = label
            push(r, c, label)
    return lab


def _neck_labels(occ: np.ndarray, height: float) -> tuple[np.ndarray, int]:
    """Pieces of the occupancy ``occ [H, W]`` bool cut at necks: labels ``[H, W]`` (0 off, 1..n)
    and n. One piece per seed (the connected groups of pixels where the distance transform
    stands above its reconstruction from itself lowered by ``height``; module docstring); a
    component with several floods down the distance transform from them (:func:`_flood`, on
    the components that need it). Every component holds a seed: its top stands ``height``
    above the reconstruction."""
    comp, n_comp = ndi.label(occ, structure=_EIGHT)
    if n_comp == 0:
        return comp, 0
    dist = ndi.distance_transform_edt(occ)
    # reconstruct (dist - h) by dilation under dist; the seeds stand above what is rebuilt
    rec = np.maximum(dist - height, 0.0)
    while True:
        nxt = np.minimum(ndi.grey_dilation(rec, footprint=_EIGHT), dist)
        if np.array_equal(nxt, rec):
            break
        rec = nxt
    peaks, n_peaks = ndi.label((dist - rec > 1e-9) & occ, structure=_EIGHT)
    if n_peaks <= n_comp:  # every component holds at least one peak: no component has two
        return comp, n_comp
    peak_comp = ndi.maximum(comp, peaks, np.arange(1, n_peaks + 1)).astype(int)  # the component of each peak
    several = np.bincount(peak_comp, minlength=n_comp + 1) > 1
    out = np.where(occ & ~several[comp], n_peaks + comp, 0)  # one-peak components: whole
    boxes = ndi.find_objects(comp)
    for k in np.nonzero(several)[0]:
        sl = boxes[k - 1]
        mask = comp[sl] == k
        out[sl] = np.where(mask, _flood(dist[sl], mask, np.where(mask, peaks[sl], 0)), out[sl])
    ids = np.unique(out[out > 0])  # peaks of flooded components, then the whole components: 1..n
    remap = np.zeros(int(ids[-1]) + 1, comp.dtype)
    remap[ids] = np.arange(1, len(ids) + 1)
    return remap[out], len(ids)


def _row_pieces(rc: np.ndarray, config: AgentReaderConfig, resolution: float) -> list[np.ndarray]:
    """The pixels ``rc [N, 2]`` of one piece, cut into a row of boxes when long and narrow."""
    if len(rc) < 5:
        return [rc]
    centred = rc - rc.mean(0)
    _, axes = np.linalg.eigh(centred.T @ centred)
    along, across = centred @ axes[:, 1], centred @ axes[:, 0]
    length = (np.ptp(along) + 1.0) * resolution
    width = (np.ptp(across) + 1.0) * resolution
    if length <= config.split_length_m or width > config.split_width_m:
        return [rc]
    k = max(2, int(round(length / config.piece_length_m)))
    part = np.minimum(((along - along.min()) / (np.ptp(along) + 1e-9) * k).astype(int), k - 1)
    return [rc[part == j] for j in range(k) if np.any(part == j)]


def read_agents(
    raster: np.ndarray, config: AgentReaderConfig = AgentReaderConfig(), perception: PerceptionConfig = PerceptionConfig()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blobs of one raster ``[C, H, W]``: centroids ``[K, 2]`` (ego metres), areas ``[K]`` (m²)
    and ``valid [K]`` bool, ``K = config.max_agents``, largest first; unused slots are invalid
    (centroid at the origin, area 0)."""
    r = np.asarray(raster)
    if r.ndim != 3 or r.shape[0] <= int(Channel.AGENTS_T0):
        raise ContractError(f"read_agents.raster: expected [C > {int(Channel.AGENTS_T0)}, H, W], got {r.shape}")
    occ = r[int(Channel.AGENTS_T0)] > config.threshold
    k = config.max_agents
    xy, area, valid = np.zeros((k, 2), np.float32), np.zeros(k, np.float32), np.zeros(k, bool)
    if config.split:
        labels, n = _neck_labels(occ, config.split_height_px)
        rows, cols = np.nonzero(labels)
        lab = labels[rows, cols]
        order_px = np.argsort(lab, kind="stable")
        # one group of pixels per label 1..n (none when nothing is drawn)
        groups = (
            np.split(np.stack([rows, cols], -1)[order_px].astype(np.float64), np.cumsum(np.bincount(lab, minlength=n + 1))[1:-1])
            if n
            else []
        )
        pieces = [p for g in groups for p in _row_pieces(g, config, perception.resolution)]
        px = np.array([len(p) for p in pieces], np.float64)
        cent = np.array([p.mean(0) for p in pieces]).reshape(-1, 2)  # (row, column)
    else:
        n, _, stats, cc = cv2.connectedComponentsWithStats(occ.astype(np.uint8), connectivity=8)
        px = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
        cent = cc[1:, ::-1]  # OpenCV's (x = column, y = row) -> (row, column)
    if len(px):
        order = np.argsort(-px, kind="stable")[:k]
        m = len(order)
        xy[:m] = raster_to_ego(cent[order], perception)
        area[:m] = px[order] * perception.resolution**2
        valid[:m] = True
    return xy, area, valid


def read_agents_batch(
    rasters, config: AgentReaderConfig = AgentReaderConfig(), perception: PerceptionConfig = PerceptionConfig()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`read_agents` over rasters ``[N, C, H, W]`` (or a list): ``[N, K, 2]``, ``[N, K]``, ``[N, K]``."""
    out = [read_agents(np.asarray(r), config, perception) for r in rasters]
    if not out:
        k = config.max_agents
        return np.zeros((0, k, 2), np.float32), np.zeros((0, k), np.float32), np.zeros((0, k), bool)
    return np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), np.stack([o[2] for o in out])


__all__ = ["AgentReaderConfig", "read_agents", "read_agents_batch"]
