"""What a planner produced, as numpy: the one type that evaluation, the closed-loop rollout and
the figures read (issue 14: it replaces ``eval.Predictions``, ``sim.rollout.PlanStep`` and
``viz_figures.Panel``).

:class:`PlannerOutput` holds a batch of N decisions (metres, ego frame at the plan time). Only
``traj`` is required: a scripted policy (log replay, the ego-status baselines) fills what it has
and leaves the rest None. :func:`planner_output` runs a learned planner on one
:class:`uncad.batch.InputBatch` (forward, then its own selection) and fills every field;
:meth:`PlannerOutput.concat` joins batches and :meth:`PlannerOutput.take` picks samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import numpy as np
import torch

from .errors import ContractError

# Per-sample arrays: the first axis of each is the batch (N).
_ARRAYS = (
    "traj",
    "top",
    "command",
    "selected",
    "changed",
    "map_points",
    "map_scores",
    "map_scale",
    "candidates",
    "candidate_logits",
    "scored_candidates",
    "agent_boxes",
    "agent_scores",
    "agent_motion",
    "agent_motion_logits",
    "agent_velocity",
)


@dataclass(frozen=True)
class PlannerOutput:
    """N planning decisions (numpy, metres, ego frame).

    traj [N, T, 2] the selected plan; top [N, T, 2] the top-scored plan of the command (before
    any rescoring; as the selection scored it, so moved into its lane like ``traj`` when the
    selection's ``lane_keep`` is on); command [N]; selected [N] candidate index; changed [N] bool: the selection
    (UCAS / CAS) differs from the top score; sample_ids list of N (empty where the caller has
    none, e.g. a closed-loop step).

    All candidates and the perception (None for planners without them): candidates
    [N, 3, K, T, 2] and candidate_logits [N, 3, K] per command, as the plan head gave them;
    scored_candidates [N, K, T, 2] the command's candidates as the selection scored them (moved
    into their lane when the selection's ``lane_keep`` is on, else the command's ``candidates``):
    ``traj`` is ``scored_candidates[i, selected[i]]`` and ``top`` the top-scored one of them; map_points [N, M, P, 2],
    map_scores [N, M, 3] class probabilities, map_scale [N, M, P, 2] Laplace b or None
    (deterministic map head); agent_boxes [N, A, 5] (x, y, yaw, length, width) and agent_scores
    [N, A, C] class probabilities; agent_motion [N, A, K, T, 2] motion modes (absolute future
    centres) with agent_motion_logits [N, A, K]; agent_velocity [N, A, 2] m/s (None for a head
    without velocity).

    flags: per-sample share of candidates that a UCAS selection flagged as uncertain (``unc``),
    near/crossing a boundary (``boundary``) or hitting an agent (``agent``), each [N] (empty for
    other selections); agent_score_threshold / agent_score_inclusive: the agent score threshold
    of the planner's selection (what the detection and motion metrics count at).
    """

    traj: np.ndarray
    top: Optional[np.ndarray] = None
    command: Optional[np.ndarray] = None
    selected: Optional[np.ndarray] = None
    changed: Optional[np.ndarray] = None
    map_points: Optional[np.ndarray] = None
    map_scores: Optional[np.ndarray] = None
    map_scale: Optional[np.ndarray] = None
    flags: dict = field(default_factory=dict)
    sample_ids: list = field(default_factory=list)
    candidates: Optional[np.ndarray] = None
    candidate_logits: Optional[np.ndarray] = None
    scored_candidates: Optional[np.ndarray] = None
    agent_boxes: Optional[np.ndarray] = None
    agent_scores: Optional[np.ndarray] = None
    agent_motion: Optional[np.ndarray] = None
    agent_motion_logits: Optional[np.ndarray] = None
    agent_velocity: Optional[np.ndarray] = None
    agent_score_threshold: float = 0.4
    agent_score_inclusive: bool = False

    def __post_init__(self) -> None:
        traj = np.asarray(self.traj)
        if traj.ndim != 3 or traj.shape[-1] != 2:
            raise ContractError(f"PlannerOutput.traj: expected [N, T, 2] metres, got shape {traj.shape}")
        n = traj.shape[0]
        for name in _ARRAYS[1:]:
            v = getattr(self, name)
            if v is not None and np.shape(v)[:1] != (n,):
                raise ContractError(f"PlannerOutput.{name}: expected {n} rows like traj, got shape {np.shape(v)}")
        for name, v in self.flags.items():
            if np.shape(v) != (n,):
                raise ContractError(f"PlannerOutput.flags[{name!r}]: expected shape ({n},), got {np.shape(v)}")
        if self.sample_ids and len(self.sample_ids) != n:
            raise ContractError(f"PlannerOutput.sample_ids: expected {n} ids like traj, got {len(self.sample_ids)}")

    def __len__(self) -> int:
        return int(np.shape(self.traj)[0])

    def command_candidates(self) -> Optional[np.ndarray]:
        """[N, K, T, 2]: the candidates of each sample's own command (None without candidates)."""
        if self.candidates is None:
            return None
        if self.command is None:
            raise ContractError("PlannerOutput.command: needed to pick the candidates of the command, got None")
        return self.candidates[np.arange(len(self)), np.asarray(self.command)]

    def selection_candidates(self) -> Optional[np.ndarray]:
        """[N, K, T, 2]: the candidates the selection chose from (``scored_candidates``; the
        command's ``candidates`` where the planner did not report them; None without candidates)."""
        return self.scored_candidates if self.scored_candidates is not None else self.command_candidates()

    def agent_max_scores(self) -> Optional[np.ndarray]:
        """[N, A]: each detected agent's highest class probability (None without detections)."""
        return None if self.agent_scores is None else np.asarray(self.agent_scores).max(-1)

    def take(self, index) -> "PlannerOutput":
        """The samples ``index`` (an int array, a slice or a list) as a new batch; ``take([i])``
        keeps sample i as a batch of one."""
        if isinstance(index, (int, np.integer)):
            raise ContractError("PlannerOutput.take: expected a list, array or slice of samples (keep a batch), got an int")
        pick = {k: (None if getattr(self, k) is None else np.asarray(getattr(self, k))[index]) for k in _ARRAYS}
        ids = list(np.asarray(self.sample_ids, dtype=object)[index]) if self.sample_ids else []
        return replace(self, **pick, flags={k: np.asarray(v)[index] for k, v in self.flags.items()}, sample_ids=ids)

    @classmethod
    def concat(cls, parts: Sequence["PlannerOutput"]) -> "PlannerOutput":
        """Batches joined along the samples; a field is kept only where every part has it, the
        agent threshold is the first part's."""
        if not parts:
            raise ContractError("PlannerOutput.concat: expected at least one batch, got none")

        def join(values):
            return None if any(v is None for v in values) else np.concatenate(values)

        arrays = {k: join([getattr(p, k) for p in parts]) for k in _ARRAYS}
        flags = {k: np.concatenate([p.flags[k] for p in parts]) for k in parts[0].flags if all(k in p.flags for p in parts)}
        ids = [x for p in parts for x in p.sample_ids]
        return replace(parts[0], **arrays, flags=flags, sample_ids=ids)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().cpu().numpy()


@torch.no_grad()
def planner_output(planner: torch.nn.Module, inputs, sample_ids: Sequence = ()) -> PlannerOutput:
    """Run ``planner`` (a :class:`uncad.model.families.Planner`, or anything with
    ``forward(InputBatch)`` and ``select(out, command)``) on one batch and keep everything it
    produced: forward, then the planner's own selection (UCAS, CAS or the top score)."""
    out = planner(inputs)
    sel = planner.select(out, inputs.command)
    head_cand, logits = out.plan.for_command(inputs.command)
    top_idx = logits.argmax(-1)
    # the command's candidates as the selection scored them (moved into their lane with lane_keep);
    # a planner whose select() returns no candidates (a custom model) gives its head's
    cand = getattr(sel, "candidates", None)
    cand = head_cand if cand is None else cand
    flags = {}
    if hasattr(sel, "unc_flag"):  # a UCAS Selection carries its per-candidate terms
        flags = {
            "unc": _np(sel.unc_flag.float().mean(-1)),
            "boundary": _np(sel.bd_steps.any(-1).float().mean(-1)),
            "agent": _np((sel.agent_hits > 0).float().mean(-1)),
        }
    velocity = getattr(out.agents, "velocity", None)
    sel_cfg = planner.selection_config() if hasattr(planner, "selection_config") else None
    thr = (
        {}
        if sel_cfg is None
        else {"agent_score_threshold": float(sel_cfg.agent_score_min), "agent_score_inclusive": bool(sel_cfg.agent_score_inclusive)}
    )
    return PlannerOutput(
        traj=_np(sel.traj),
        top=_np(cand[torch.arange(len(top_idx)), top_idx]),
        command=inputs.command.cpu().numpy(),
        selected=sel.index.cpu().numpy(),
        changed=(sel.index != top_idx).cpu().numpy(),
        map_points=_np(out.map.points),
        map_scores=_np(out.map.scores),
        map_scale=None if out.map.scale is None else _np(out.map.scale),
        flags=flags,
        sample_ids=list(sample_ids),
        candidates=_np(out.plan.traj),
        candidate_logits=_np(out.plan.logits),
        scored_candidates=_np(cand),
        agent_boxes=_np(out.agents.boxes),
        agent_scores=_np(out.agents.logits.float().sigmoid()),
        agent_motion=_np(out.agents.motion),
        agent_motion_logits=_np(out.agents.motion_logits),
        agent_velocity=None if velocity is None else _np(velocity),
        **thr,
    )


__all__ = ["PlannerOutput", "planner_output"]
