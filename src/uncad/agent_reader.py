"""A no-learning detection baseline: the raster's current occupancy read as blobs.

The simulated sensor draws every agent it sees now as a filled box into the occupancy channel
``Channel.AGENTS_T0`` (``uncad.sim.perception``; agents in another's occlusion shadow and missed
agents are not drawn). :func:`read_agents` reads that channel the way a hand-written pipeline
would: threshold, 8-connected components, one detection per component at its pixel centroid,
ranked by area (largest first). It cannot split two agents whose boxes touch in the raster,
nor tell a class; a learned detector has to do both. Its recall and precision are the reference
a learned detector must beat (``uncad eval --baselines`` prints it beside the models), and its
centroids can start a detector's queries (``PlannerConfig.agent_reader_proposals``).

Only the sensor raster goes in: never a GT box.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ConfigError, ContractError
from .sim.perception import Channel, PerceptionConfig, raster_to_ego


@dataclass(frozen=True)
class AgentReaderConfig:
    """threshold: occupancy counted as drawn; max_agents: detections per sample (largest
    components first; the rest dropped)."""

    threshold: float = 0.5
    max_agents: int = 30

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ConfigError(f"AgentReaderConfig.threshold: expected an occupancy in (0, 1), got {self.threshold!r}")
        if int(self.max_agents) != self.max_agents or self.max_agents < 1:
            raise ConfigError(f"AgentReaderConfig.max_agents: expected a positive integer, got {self.max_agents!r}")


def read_agents(
    raster: np.ndarray, config: AgentReaderConfig = AgentReaderConfig(), perception: PerceptionConfig = PerceptionConfig()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blobs of one raster ``[C, H, W]``: centroids ``[K, 2]`` (ego metres), areas ``[K]`` (m²)
    and ``valid [K]`` bool, ``K = config.max_agents``, largest first; unused slots are invalid
    (centroid at the origin, area 0)."""
    r = np.asarray(raster)
    if r.ndim != 3 or r.shape[0] <= int(Channel.AGENTS_T0):
        raise ContractError(f"read_agents.raster: expected [C > {int(Channel.AGENTS_T0)}, H, W], got {r.shape}")
    occ = (r[int(Channel.AGENTS_T0)] > config.threshold).astype(np.uint8)
    n, _, stats, cent = cv2.connectedComponentsWithStats(occ, connectivity=8)
    k = config.max_agents
    xy, area, valid = np.zeros((k, 2), np.float32), np.zeros(k, np.float32), np.zeros(k, bool)
    if n > 1:
        px = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
        order = np.argsort(-px, kind="stable")[:k]
        rc = cent[1:][order][:, ::-1]  # OpenCV's (x = column, y = row) -> (row, column)
        m = len(order)
        xy[:m] = raster_to_ego(rc, perception)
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
