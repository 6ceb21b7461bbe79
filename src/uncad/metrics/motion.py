"""Agent motion-prediction metrics (pure numpy): ADE / FDE of the detected agents' motion modes
beside two no-learning references on the same agents.

Inputs over ``N`` samples (ego frame at the current time, metres; ``T`` future steps of
``step_seconds``, 0.5 s ... 3.0 s):

* predictions: ``boxes [N, A, 5]`` (x, y, yaw, length, width), ``scores [N, A, C]`` class
  probabilities in ``[0, 1]``, ``motion [N, A, K, T_a, 2]`` absolute future centres of ``K``
  modes (``T_a >= T``; the first ``T`` steps are scored, as UCAS reads them),
  ``motion_logits [N, A, K]``, optional ``velocity [N, A, 2]`` (m/s; None for a head without
  one), optional ``mask [N, A]`` (False = padding);
* ground truth: ``N`` arrays each of boxes ``[G, 5]``, future centres ``[G, T, 2]`` (absolute),
  future mask ``[G, T]`` bool and current velocity ``[G, 2]`` m/s (``Targets.agent_boxes``,
  ``agent_future``, ``agent_future_mask``, ``agent_vel``).

Definitions (``docs/metrics.md`` writes them out):

* **matching**: the detection metrics' class-agnostic matching of ``recall_2m`` /
  ``precision_2m`` (:func:`uncad.metrics.detection.threshold_match`): predictions whose best class
  probability passes the planner's agent score threshold, greedy by score, centre distance
  ``<= match_distance`` (2 m);
* **scored agents**: the matched GT agents whose future is valid at every one of the ``T``
  steps (an agent that leaves the log or the annotation early is not scored, and counted in
  ``num_matched - num_scored``); unmatched GT agents and unmatched predictions are not scored
  here (detection's recall and precision count them);
* **displacements** are relative to each one's own current centre: a prediction's motion minus
  its predicted box centre, the GT future minus the GT box centre, so the detection's centre
  error is not counted a second time;
* per scored agent and mode ``k``: ``e_k(t) = |d_pred_k(t) - d_gt(t)|``; ``ADE_k = mean_t e_k(t)``,
  ``FDE_k = e_k(T)``;
* ``min_ade`` / ``min_fde``: the minimum over the ``K`` modes, each taken on its own (the
  best-ADE and best-FDE modes may differ, as nuScenes' ``minADE_K``);
* ``top1_ade`` / ``top1_fde``: the mode with the highest motion logit (the first on ties),
  the one UCAS's agent check reads;
* ``miss_rate_2m``: share of scored agents with ``min FDE > miss_threshold`` (2 m, the Argoverse
  definition);
* no-learning references on the same agents: ``static_ade`` / ``static_fde`` (every agent stands
  still: zero displacement), ``cv_pred_velocity_ade`` / ``_fde`` (constant velocity of the
  prediction's own velocity, ``v_pred * t``; None without a velocity head), and
  ``cv_gt_velocity_ade`` / ``_fde`` (the GT current velocity ``v_gt * t``: an **oracle** reference
  that reads the ground truth, not a baseline a planner could run);
* ``velocity_error``: mean ``|v_pred - v_gt|`` (m/s, like nuScenes' mAVE but class-agnostic and
  at the 2 m matching) over the same scored agents; None without a velocity head;
* split: ``all`` scored agents and ``moving`` ones, whose GT displacement at the last step is
  ``> moving_threshold`` (3 m in 3 s); each with its count ``num_agents``.

Every mean is over agents (each scored agent weighs the same). Distances are in metres (the
report says ``"unit": "m"``), velocities in m/s, the miss rate a fraction; ``None`` in
:meth:`MotionResult.to_dict` where a split has no agent.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Optional, Sequence

import numpy as np

from ..errors import ContractError
from ..scene import STEP_SECONDS
from .detection import DetectionConfig, threshold_match
from .results import RATE, json_float

REFERENCES = {
    "static": "every agent stands still (zero displacement)",
    "cv_pred_velocity": "constant velocity of the prediction's own velocity (velocity heads only)",
    "cv_gt_velocity": "oracle: constant GT current velocity (reads the ground truth)",
}


@dataclass(frozen=True)
class MotionConfig:
    """``moving_threshold``: GT displacement (m) at the last step above which an agent is
    ``moving``; ``miss_threshold``: min FDE (m) above which an agent is a miss; ``step_seconds``:
    time between future steps (the constant-velocity references' ``t``)."""

    moving_threshold: float = 3.0
    miss_threshold: float = 2.0
    step_seconds: float = STEP_SECONDS

    def __post_init__(self) -> None:
        if not (self.moving_threshold >= 0 and self.miss_threshold > 0 and self.step_seconds > 0):
            raise ContractError(
                "MotionConfig: expected moving_threshold >= 0, miss_threshold > 0 and step_seconds > 0, "
                f"got {self.moving_threshold}, {self.miss_threshold}, {self.step_seconds}"
            )


@dataclass(frozen=True)
class MotionSplit:
    """Means over the ``num_agents`` scored agents of one split (metres; m/s; miss rate a
    fraction); NaN where there is no agent or no velocity head."""

    num_agents: int
    min_ade: float
    min_fde: float
    top1_ade: float
    top1_fde: float
    miss_rate_2m: float
    static_ade: float
    static_fde: float
    cv_pred_velocity_ade: float
    cv_pred_velocity_fde: float
    cv_gt_velocity_ade: float
    cv_gt_velocity_fde: float
    velocity_error: float

    def to_dict(self) -> dict:
        return {k.name: (self.num_agents if k.name == "num_agents" else json_float(getattr(self, k.name))) for k in fields(self)}


@dataclass(frozen=True)
class MotionResult:
    """The ``all`` and ``moving`` splits plus the counts behind them: ``num_gt`` GT agents,
    ``num_matched`` of them matched, ``num_scored`` matched with a valid future at every step."""

    all: MotionSplit
    moving: MotionSplit
    num_gt: int
    num_matched: int
    num_scored: int
    num_modes: int
    num_steps: int
    has_velocity: bool
    detection: DetectionConfig
    config: MotionConfig

    def to_dict(self) -> dict:
        d, c = self.detection, self.config
        return {
            "unit": "m",
            "velocity_unit": "m/s",
            "miss_rate_unit": RATE,
            "all": self.all.to_dict(),
            "moving": self.moving.to_dict(),
            "num_gt": self.num_gt,
            "num_matched": self.num_matched,
            "num_scored": self.num_scored,
            "num_modes": self.num_modes,
            "num_steps": self.num_steps,
            "has_velocity": self.has_velocity,
            "references": dict(REFERENCES),
            "match_distance_m": d.match_distance,
            "score_threshold": d.score_threshold,
            "score_inclusive": d.score_inclusive,
            "moving_threshold_m": c.moving_threshold,
            "miss_threshold_m": c.miss_threshold,
            "step_seconds": c.step_seconds,
        }


def _np(x: Any) -> Optional[np.ndarray]:
    if x is None:
        return None
    return (x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)).astype(np.float64)


def _pad_gt(gt_boxes, gt_future, gt_future_mask, gt_velocity, n: int, steps: int):
    lens = (len(gt_boxes), len(gt_future), len(gt_future_mask), len(gt_velocity))
    if any(k != n for k in lens):
        raise ContractError(f"motion_metrics: expected {n} GT entries (boxes, future, future mask, velocity), got {lens}")
    boxes = [np.asarray(b, np.float64).reshape(-1, 5) for b in gt_boxes]
    futs = [np.asarray(f, np.float64) for f in gt_future]
    g = max((len(b) for b in boxes), default=0)
    xy, fut = np.zeros((n, g, 2)), np.zeros((n, g, steps, 2))
    fmask, vel, valid = np.zeros((n, g, steps), bool), np.zeros((n, g, 2)), np.zeros((n, g), bool)
    for i in range(n):
        k = len(boxes[i])
        fm, v = np.asarray(gt_future_mask[i]), np.asarray(gt_velocity[i], np.float64)
        if futs[i].shape != (k, steps, 2) or fm.shape != (k, steps) or v.shape != (k, 2):
            raise ContractError(
                f"motion_metrics: sample {i}: expected GT future [{k}, {steps}, 2], future mask [{k}, {steps}] and "
                f"velocity [{k}, 2] like its {k} boxes, got {futs[i].shape}, {fm.shape} and {v.shape}"
            )
        if fm.dtype != bool:
            raise ContractError(f"motion_metrics: sample {i}: GT future mask: expected bool, got {fm.dtype}")
        if not (np.isfinite(boxes[i]).all() and np.isfinite(futs[i][fm]).all() and np.isfinite(v).all()):
            raise ContractError(f"motion_metrics: sample {i}: GT boxes/future/velocity: expected finite values, got NaN or inf")
        xy[i, :k], fut[i, :k], fmask[i, :k], vel[i, :k], valid[i, :k] = boxes[i][:, :2], futs[i], fm, v, True
    return xy, fut, fmask, vel, valid


def _split(keep: np.ndarray, per_agent: dict) -> MotionSplit:
    n = int(keep.sum())
    mean = lambda v: float(v[keep].mean()) if n and v is not None else float("nan")  # noqa: E731
    return MotionSplit(n, **{k: mean(v) for k, v in per_agent.items()})


# long: the shape and value checks of the inputs (half the body), then the matching and the errors over the matched agents
def motion_metrics(
    pred_boxes: Any,
    pred_scores: Any,
    pred_motion: Any,
    pred_motion_logits: Any,
    gt_boxes: Sequence[np.ndarray],
    gt_future: Sequence[np.ndarray],
    gt_future_mask: Sequence[np.ndarray],
    gt_velocity: Sequence[np.ndarray],
    pred_velocity: Any = None,
    detection: DetectionConfig = DetectionConfig(),
    config: MotionConfig = MotionConfig(),
    pred_mask: Any = None,
) -> MotionResult:
    """ADE / FDE of the matched agents' motion and the no-learning references (module docstring).

    pred_boxes [N, A, 5], pred_scores [N, A, C] probabilities, pred_motion [N, A, K, T_a, 2]
    absolute, pred_motion_logits [N, A, K], pred_velocity [N, A, 2] m/s or None, pred_mask
    [N, A] bool or None; gt_*: N arrays ``[G, 5]``, ``[G, T, 2]``, ``[G, T]`` bool, ``[G, 2]``.
    ``detection``: the matching distance and score threshold (the planner's, as the detection
    section counts at)."""
    boxes, scores = _np(pred_boxes), _np(pred_scores)
    motion, logits, velocity = _np(pred_motion), _np(pred_motion_logits), _np(pred_velocity)
    nc = detection.num_classes
    if boxes.ndim != 3 or boxes.shape[-1] != 5 or scores.shape != boxes.shape[:2] + (nc,):
        raise ContractError(
            f"motion_metrics: expected pred_boxes [N, A, 5] and pred_scores [N, A, {nc}], got {boxes.shape} and {scores.shape}"
        )
    n, a = boxes.shape[:2]
    if motion.ndim != 5 or motion.shape[:2] != (n, a) or motion.shape[-1] != 2:
        raise ContractError(f"motion_metrics: pred_motion: expected [{n}, {a}, K, T, 2] like pred_boxes, got {motion.shape}")
    k = motion.shape[2]
    if logits.shape != (n, a, k):
        raise ContractError(f"motion_metrics: pred_motion_logits: expected [{n}, {a}, {k}] like pred_motion, got {logits.shape}")
    if velocity is not None and velocity.shape != (n, a, 2):
        raise ContractError(f"motion_metrics: pred_velocity: expected [{n}, {a}, 2] like pred_boxes, got {velocity.shape}")
    for name, x in (("pred_boxes", boxes), ("pred_scores", scores), ("pred_motion", motion), ("pred_motion_logits", logits)):
        if not np.isfinite(x).all():
            raise ContractError(f"motion_metrics: {name}: expected finite values, got NaN or inf")
    if velocity is not None and not np.isfinite(velocity).all():
        raise ContractError("motion_metrics: pred_velocity: expected finite values, got NaN or inf")
    if scores.size and (scores.min() < 0 or scores.max() > 1):
        raise ContractError("motion_metrics: pred_scores: expected probabilities in [0, 1] (sigmoid of the logits), got values outside")
    mask = np.ones((n, a), bool) if pred_mask is None else np.asarray(_np(pred_mask)).astype(bool)
    if mask.shape != (n, a):
        raise ContractError(f"motion_metrics: pred_mask: expected shape {(n, a)}, got {mask.shape}")
    if k == 0 or motion.shape[3] == 0:
        raise ContractError(f"motion_metrics: pred_motion: expected at least one mode and one step, got {motion.shape}")
    steps = next((np.shape(f)[1] for f in gt_future if np.ndim(f) == 3), motion.shape[3])
    if steps < 1 or motion.shape[3] < steps:
        raise ContractError(
            f"motion_metrics: pred_motion: expected at least {steps} (>= 1) future steps like the GT, got {motion.shape[3]}"
        )
    g_xy, g_fut, g_fmask, g_vel, g_valid = _pad_gt(gt_boxes, gt_future, gt_future_mask, gt_velocity, n, steps)
    t = steps

    match, _ = threshold_match(boxes[..., :2], scores, mask, g_xy, g_valid, detection)  # [N, A]
    bb, aa = np.nonzero(match >= 0)
    gg = match[bb, aa]
    full = g_fmask[bb, gg].all(-1)
    num_matched = len(bb)
    bb, aa, gg = bb[full], aa[full], gg[full]

    gt_disp = g_fut[bb, gg] - g_xy[bb, gg][:, None]  # [M, T, 2]
    pred_disp = motion[bb, aa, :, :t] - boxes[bb, aa, None, None, :2]  # [M, K, T, 2]
    err = np.linalg.norm(pred_disp - gt_disp[:, None], axis=-1)  # [M, K, T]
    ade, fde = err.mean(-1), err[..., -1]  # [M, K]
    top = logits[bb, aa].argmax(-1)  # [M], the first maximum on ties
    rows = np.arange(len(bb))
    time = config.step_seconds * np.arange(1, t + 1)[:, None]  # [T, 1]

    def ref(disp):  # ADE and FDE of a reference displacement [M, T, 2]
        e = np.linalg.norm(disp - gt_disp, axis=-1)
        return e.mean(-1), e[:, -1]

    static = ref(np.zeros_like(gt_disp))
    cv_gt = ref(g_vel[bb, gg][:, None] * time)
    cv_pred = ref(velocity[bb, aa][:, None] * time) if velocity is not None else (None, None)
    per_agent = {
        "min_ade": ade.min(-1),
        "min_fde": fde.min(-1),
        "top1_ade": ade[rows, top],
        "top1_fde": fde[rows, top],
        "miss_rate_2m": (fde.min(-1) > config.miss_threshold).astype(np.float64),
        "static_ade": static[0],
        "static_fde": static[1],
        "cv_pred_velocity_ade": cv_pred[0],
        "cv_pred_velocity_fde": cv_pred[1],
        "cv_gt_velocity_ade": cv_gt[0],
        "cv_gt_velocity_fde": cv_gt[1],
        "velocity_error": np.linalg.norm(velocity[bb, aa] - g_vel[bb, gg], axis=-1) if velocity is not None else None,
    }
    moving = np.linalg.norm(gt_disp[:, -1], axis=-1) > config.moving_threshold
    return MotionResult(
        _split(np.ones(len(bb), bool), per_agent),
        _split(moving, per_agent),
        int(g_valid.sum()),
        num_matched,
        len(bb),
        k,
        t,
        velocity is not None,
        detection,
        config,
    )


def gt_motion(samples: Sequence) -> tuple[list, list, list, list]:
    """The GT arguments of :func:`motion_metrics` from samples: per sample ``agent_boxes``,
    ``agent_future``, ``agent_future_mask`` and ``agent_vel`` of its targets."""
    t = [s.targets for s in samples]
    return [x.agent_boxes for x in t], [x.agent_future for x in t], [x.agent_future_mask for x in t], [x.agent_vel for x in t]


__all__ = ["MotionConfig", "MotionResult", "MotionSplit", "motion_metrics", "gt_motion", "REFERENCES"]
