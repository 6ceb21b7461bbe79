"""Model outputs exchanged between heads, UCAS, metrics and visualisation.

Every public tensor is in metres in the ego frame (x forward, y left); normalised coordinates
never leave a head. Shapes: B batch, M map queries, P points per element, A agent queries,
K motion modes, C = 3 commands, N planning modes per command, T = T_f future steps.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Optional

import torch

from .errors import ContractError


def _shape_check(owner: str, name: str, t: torch.Tensor, ndim: int, last: Optional[int] = None) -> None:
    if not isinstance(t, torch.Tensor):
        raise ContractError(f"{owner}.{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.ndim != ndim or (last is not None and t.shape[-1] != last):
        raise ContractError(f"{owner}.{name}: expected {ndim} dims" + (f" ending in {last}" if last else "") + f", got {tuple(t.shape)}")


class _Moveable:
    def to(self, device):
        return type(self)(
            **{
                f.name: (getattr(self, f.name).to(device) if isinstance(getattr(self, f.name), torch.Tensor) else getattr(self, f.name))
                for f in fields(self)
            }
        )

    def detach(self):
        return type(self)(
            **{
                f.name: (getattr(self, f.name).detach() if isinstance(getattr(self, f.name), torch.Tensor) else getattr(self, f.name))
                for f in fields(self)
            }
        )


@dataclass(frozen=True)
class MapPrediction(_Moveable):
    """Vectorised map with per-point Laplace scale.

    points [B, M, P, 2] metres (Laplace location mu)
    scale  [B, M, P, 2] metres (Laplace scale b), or None for a deterministic (baseline) head
    logits [B, M, 3] class logits in MapClass order (sigmoid scores, focal-loss style)
    """

    points: torch.Tensor
    logits: torch.Tensor
    scale: Optional[torch.Tensor] = None

    def __post_init__(self) -> None:
        _shape_check("MapPrediction", "points", self.points, 4, 2)
        _shape_check("MapPrediction", "logits", self.logits, 3, 3)
        if self.scale is not None:
            _shape_check("MapPrediction", "scale", self.scale, 4, 2)
            if self.scale.shape != self.points.shape:
                raise ContractError(f"MapPrediction.scale: expected shape {tuple(self.points.shape)}, got {tuple(self.scale.shape)}")

    @property
    def scores(self) -> torch.Tensor:
        """Class probabilities ``[B, M, 3]``."""
        return self.logits.sigmoid()


@dataclass(frozen=True)
class AgentPrediction(_Moveable):
    """Detected agents and their multi-modal motion.

    boxes         [B, A, 5] (x, y, yaw, length, width) at the current time
    logits        [B, A, 4] class logits (AgentClass order)
    motion        [B, A, K, T, 2] absolute future centre positions (ego frame)
    motion_logits [B, A, K] mode logits
    velocity      [B, A, 2] estimated velocity (m/s, ego frame), or None for a head without one
    """

    boxes: torch.Tensor
    logits: torch.Tensor
    motion: torch.Tensor
    motion_logits: torch.Tensor
    velocity: Optional[torch.Tensor] = None

    def __post_init__(self) -> None:
        _shape_check("AgentPrediction", "boxes", self.boxes, 3, 5)
        _shape_check("AgentPrediction", "logits", self.logits, 3)
        _shape_check("AgentPrediction", "motion", self.motion, 5, 2)
        _shape_check("AgentPrediction", "motion_logits", self.motion_logits, 3)
        if self.velocity is not None:
            _shape_check("AgentPrediction", "velocity", self.velocity, 3, 2)
            if self.velocity.shape[:2] != self.boxes.shape[:2]:
                raise ContractError(
                    f"AgentPrediction.velocity: expected shape {tuple(self.boxes.shape[:2]) + (2,)}, got {tuple(self.velocity.shape)}"
                )


@dataclass(frozen=True)
class PlanCandidates(_Moveable):
    """Ego plan candidates per command.

    traj   [B, 3, N, T, 2] absolute positions at 0.5 ... 3.0 s (ego frame)
    logits [B, 3, N] mode scores (higher = preferred)
    """

    traj: torch.Tensor
    logits: torch.Tensor

    def __post_init__(self) -> None:
        _shape_check("PlanCandidates", "traj", self.traj, 5, 2)
        _shape_check("PlanCandidates", "logits", self.logits, 3)
        if self.traj.shape[:3] != self.logits.shape:
            raise ContractError(f"PlanCandidates.logits: expected shape {tuple(self.traj.shape[:3])}, got {tuple(self.logits.shape)}")

    def for_command(self, command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Candidates ``[B, N, T, 2]`` and logits ``[B, N]`` of each sample's command ``[B]``."""
        idx = command.long().view(-1, 1, 1, 1, 1).expand(-1, 1, *self.traj.shape[2:])
        traj = self.traj.gather(1, idx).squeeze(1)
        logits = self.logits.gather(1, command.long().view(-1, 1, 1).expand(-1, 1, self.logits.shape[2])).squeeze(1)
        return traj, logits


@dataclass(frozen=True)
class ModelOutput(_Moveable):
    """Everything a planner returns for a batch. ``aux`` holds per-layer outputs for losses."""

    map: MapPrediction
    agents: AgentPrediction
    plan: PlanCandidates
    aux: dict

    def to(self, device):
        return ModelOutput(self.map.to(device), self.agents.to(device), self.plan.to(device), self.aux)

    def detach(self):
        return ModelOutput(self.map.detach(), self.agents.detach(), self.plan.detach(), {})
