"""Uncertainty encoder of MUE: fuse the per-point Laplace scale into the map queries.

``Q_unc = MLP(sqrt(2) * b)`` per point (sqrt(2) b is the Laplace standard deviation), then
``Q_m' = pool_P( LN( Linear( ReLU( LN(Q_point + Q_unc) ) ) ) )``, "add then LN-ReLU-Linear-LN"
as the VAD variant of UncAD does, max-pooled over the P points of each element. The paper's
equation writes ``MLP([Q_m, Q_unc])`` (concatenation); a linear layer on a concatenation is a
sum of two linear maps, and the addition keeps that form with the map on ``Q_m`` fixed to the
identity (the MLP that produces ``Q_unc`` already ends in a linear layer), at half the width.
The scale is not detached by default, as in the authors' code: downstream prediction/planning
losses train the b-head through Q_m'. ``detach_scale`` cuts that path, so b is trained by the
Laplace NLL alone; ``detach_queries`` cuts the path into the map decoder's point queries, so
no downstream loss reaches the map decoder through Q_m' (the encoder itself still learns).

The std enters in metres (what :class:`~uncad.predictions.MapPrediction` carries), not in the
normalised ROI units the authors feed: metres put typical values (0.1-5) in a range an MLP
handles without rescaling, and the encoder does not need to know the ROI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from torch import Tensor, nn

from ..errors import ConfigError, ContractError
from ..predictions import MapPrediction
from .layers import MLP


@dataclass(frozen=True)
class UncertaintyConfig:
    """dim: query width D; hidden: width of the per-point std MLP (small: MUE must stay <= 2%
    of the planner's parameters); detach_scale / detach_queries: read b / the point queries
    without their gradient (module docstring)."""

    dim: int = 256
    hidden: int = 64
    detach_scale: bool = False
    detach_queries: bool = False

    def __post_init__(self) -> None:
        if self.dim < 1 or self.hidden < 1:
            raise ConfigError(f"UncertaintyConfig: expected dim, hidden >= 1, got {self.dim}, {self.hidden}")
        for name in ("detach_scale", "detach_queries"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"UncertaintyConfig.{name}: expected true or false, got {getattr(self, name)!r}")


class UncertaintyEncoder(nn.Module):
    """``(queries, map_pred) -> Q_m' [B, M, D]``.

    queries  [B, M, P, D] per-point map queries, or [B, M, D] instance queries (shared by the P
             points of the element)
    map_pred MapPrediction with ``scale`` [B, M, P, 2] metres (a Laplace head is required)
    """

    def __init__(self, cfg: UncertaintyConfig = UncertaintyConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.std_mlp = MLP(2, cfg.hidden, cfg.dim, num_layers=2)
        self.norm_in = nn.LayerNorm(cfg.dim)
        self.fuse = nn.Linear(cfg.dim, cfg.dim)
        self.norm_out = nn.LayerNorm(cfg.dim)

    def forward(self, queries: Tensor, map_pred: MapPrediction) -> Tensor:
        if map_pred.scale is None:
            raise ContractError("MapPrediction.scale: expected the Laplace scale b for the uncertainty encoder, got None (baseline head)")
        b, m, p, _ = map_pred.scale.shape
        if queries.ndim == 3:
            queries = queries.unsqueeze(2)
        if queries.shape[:2] != (b, m) or queries.shape[2] not in (1, p) or queries.shape[-1] != self.cfg.dim:
            raise ContractError(f"UncertaintyEncoder.queries: expected [{b}, {m}, {p} or none, {self.cfg.dim}], got {tuple(queries.shape)}")
        scale = map_pred.scale.detach() if self.cfg.detach_scale else map_pred.scale
        queries = queries.detach() if self.cfg.detach_queries else queries
        q_unc = self.std_mlp(math.sqrt(2.0) * scale)  # [B, M, P, D]
        fused = self.norm_out(self.fuse(self.norm_in(queries + q_unc).relu()))
        return fused.max(dim=2).values


__all__ = ["UncertaintyConfig", "UncertaintyEncoder"]
