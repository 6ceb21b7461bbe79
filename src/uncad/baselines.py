"""Ego-status baselines: planners that see only the ego history and the command, no sensor.

They keep the learned planners honest (AD-MLP; Li et al., "Is Ego Status All You Need for
Open-Loop End-to-End Autonomous Driving?", CVPR 2024): a learned planner that does not beat
them on DE has learned nothing from its perception. Two of them, with one interface
(:class:`EgoStatusBaseline`: ``plan(ego_history [B, H, 2], command [B]) -> [B, T, 2]``), scored
by the same :func:`uncad.scoring.score` path as the learned planners (:func:`baseline_predictions`):

* :class:`ConstantVelocity`: the last 0.5 s displacement of the ego history, repeated for the
  six future steps (``p_k = -k * h[-1]``, the ego at the origin; ``Inputs.ego_history`` holds the
  positions at -1.0 s and -0.5 s, oldest first). No parameters.
* :class:`EgoMLP`: a 2-hidden-layer MLP from the history (positions at -1.0 s and -0.5 s) and
  the one-hot command to the six future points, trained by :func:`fit_ego_mlp` on the training
  mixture of the shipped models (``configs/vad_base.yaml`` data section, mirror augmentation as
  every mirrored copy). ``uncad fit-ego-mlp --out checkpoints/ego_mlp`` (:mod:`uncad.fit_ego_mlp`) wrote the
  shipped weights (deterministic: seed 0, one thread).

Both hold exactly still where the plan stays within :data:`uncad.model.ego_status.HOLD_RADIUS`
of the current pose, as the learned planners do (``hold_radius``; the same output rule for every
row of a table, see that constant for why). A baseline has no map and no detections: its report
says so under ``"not_scored"``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from . import checkpoint as ck
from .config import load_config, repo_root
from .data.sources import load_split
from .errors import CheckpointError, ConfigError
from .agent_reader import read_agents_batch
from .map_reader import read_maps
from .metrics.detection import detection_metrics, gt_visibility
from .metrics.map import map_ap
from .model.ego_status import HOLD_RADIUS, EgoMLP, ego_status_arrays, hold_still, train_ego_mlp
from .planner_output import PlannerOutput
from .scoring import EvalConfig, score
from .train_config import TrainConfig

FUTURE_STEPS = 6
BASELINES = ("constant_velocity", "ego_mlp")
LABELS = {"constant_velocity": "Constant velocity (ego status)", "ego_mlp": "Ego-status MLP"}
MLP_NAME = "ego_mlp"
MLP_FAMILY = EgoMLP.family


def _history(ego_history) -> np.ndarray:
    h = np.asarray(ego_history, np.float64)
    if h.ndim != 3 or h.shape[-1] != 2 or h.shape[1] < 1:
        raise ConfigError(f"ego-status baseline: ego_history: expected [B, H >= 1, 2], got {h.shape}")
    return h


class EgoStatusBaseline:
    """A planner from ego status alone: ``plan(ego_history [B, H, 2], command [B]) -> [B, T, 2]``
    (ego frame, metres, steps at 0.5 ... 3.0 s). ``name`` keys it in reports, ``label`` in tables."""

    name: str = ""
    label: str = ""

    def plan(self, ego_history: np.ndarray, command: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


class ConstantVelocity(EgoStatusBaseline):
    """Repeat the last 0.5 s displacement: ``p_k = -k * h[-1]`` for k = 1..steps (module doc)."""

    name, label = "constant_velocity", LABELS["constant_velocity"]

    def __init__(self, steps: int = FUTURE_STEPS, hold_radius: float = HOLD_RADIUS) -> None:
        self.steps, self.hold_radius = int(steps), float(hold_radius)

    def plan(self, ego_history: np.ndarray, command: Optional[np.ndarray] = None) -> np.ndarray:
        step = -_history(ego_history)[:, -1]  # [B, 2]: displacement from -0.5 s to now (the origin)
        return hold_still(np.arange(1, self.steps + 1)[None, :, None] * step[:, None, :], self.hold_radius)


class EgoMLPBaseline(EgoStatusBaseline):
    """:class:`EgoMLP` weights behind the baseline interface."""

    name, label = "ego_mlp", LABELS["ego_mlp"]

    def __init__(self, model: EgoMLP, hold_radius: float = HOLD_RADIUS) -> None:
        self.model, self.hold_radius = model.eval(), float(hold_radius)

    @torch.no_grad()
    def plan(self, ego_history: np.ndarray, command: np.ndarray) -> np.ndarray:
        h = _history(ego_history)
        if h.shape[1] != self.model.history_steps:
            raise ConfigError(f"ego_mlp: ego_history: expected {self.model.history_steps} past steps, got {h.shape[1]}")
        out = self.model(torch.as_tensor(h, dtype=torch.float32), torch.as_tensor(np.asarray(command), dtype=torch.long))
        return hold_still(out.double().numpy(), self.hold_radius)


# ----------------------------------------------------------------------------------------------
# Scoring through uncad.scoring
# ----------------------------------------------------------------------------------------------


def baseline_predictions(baseline: EgoStatusBaseline, samples: Sequence):
    """:class:`uncad.planner_output.PlannerOutput` of ``baseline`` on ``samples``: the plan is
    both the selected and the top-scored one; no map, no detections, no selection flags."""
    hist = np.stack([np.asarray(s.inputs.ego_history) for s in samples])
    command = np.array([int(s.inputs.command) for s in samples], np.int64)
    traj = baseline.plan(hist, command)
    n = len(samples)
    return PlannerOutput(
        traj=traj,
        top=traj,
        command=command,
        selected=np.zeros(n, np.int64),
        changed=np.zeros(n, bool),
        sample_ids=[s.meta.sample_id for s in samples],
    )


def load_baselines(
    names: Sequence[str] = BASELINES, mlp_checkpoint: str | Path | None = None, hold_radius: float = HOLD_RADIUS
) -> list[EgoStatusBaseline]:
    """The named baselines; ``ego_mlp`` reads ``mlp_checkpoint`` (default the shipped
    ``checkpoints/ego_mlp``); ``hold_radius`` their hold deadband (metres, 0 = off)."""
    out: list[EgoStatusBaseline] = []
    for n in names:
        if n == "constant_velocity":
            out.append(ConstantVelocity(hold_radius=hold_radius))
        elif n == "ego_mlp":
            out.append(EgoMLPBaseline(load_ego_mlp(mlp_checkpoint or default_mlp_checkpoint()), hold_radius=hold_radius))
        else:
            raise ConfigError(f"baselines: expected names from {', '.join(BASELINES)}, got {n!r}")
    return out


def score_baselines(
    samples: Sequence,
    cfg=None,
    targets=None,
    names: Sequence[str] = BASELINES,
    mlp_checkpoint=None,
    results_out: Optional[dict] = None,
    hold_radius: float = HOLD_RADIUS,
) -> dict[str, dict]:
    """``{name: report}`` of each baseline on ``samples`` (the report of :func:`uncad.scoring.score`,
    with ``"baseline"`` = its table label); ``results_out[name]`` receives its per-sample results;
    ``hold_radius`` as :func:`load_baselines`."""
    cfg = cfg or EvalConfig()
    reports = {}
    for b in load_baselines(names, mlp_checkpoint, hold_radius):
        res: dict = {}
        rep = score(baseline_predictions(b, samples), samples, cfg, targets=targets, results_out=res)
        rep.update(baseline=b.label, model={"name": b.name, "family": MLP_FAMILY, "overrides": {}})
        reports[b.name] = rep
        if results_out is not None:
            results_out[b.name] = res
    return reports


RASTER_READERS_LABEL = "Raster readers (no learning)"


def score_raster_readers(samples: Sequence, cfg=None) -> Optional[dict]:
    """Report of the no-learning raster readers on ``samples``: ``map_ap`` of
    :mod:`uncad.map_reader` (the raster's own map channels vectorised) and ``detection`` of
    :mod:`uncad.agent_reader` (one agent per blob of the current occupancy, touching boxes cut
    apart, at its centroid, class-agnostic: recall and precision at 2 m, no class AP), with ``not_scored`` saying why
    nothing else is there. None when the samples carry no sensor raster (camera sources)."""
    cfg = cfg or EvalConfig()
    rasters = [getattr(s.inputs, "raster", None) for s in samples]
    if not rasters or any(r is None or not np.size(r) for r in rasters):
        return None
    pts, scores = read_maps(rasters)
    rep = map_ap(pts, scores, [s.targets.map_points for s in samples], [s.targets.map_cls for s in samples], cfg.map_ap).to_dict()
    xy, _, valid = read_agents_batch(rasters)
    boxes = np.zeros(xy.shape[:2] + (5,))
    boxes[..., :2], boxes[..., 3:] = xy, 1.0
    agent_scores = np.zeros(xy.shape[:2] + (cfg.detection.num_classes,))
    agent_scores[..., 0] = 1.0  # every blob passes any threshold; its class is unknown
    det = detection_metrics(
        boxes,
        agent_scores,
        [s.targets.agent_boxes for s in samples],
        [s.targets.agent_cls for s in samples],
        gt_visibility(samples),
        cfg.detection,
        valid,
    ).to_dict()
    det["mean_ap"], det["ap_class"] = None, {}  # class-agnostic blobs: no class AP
    return {
        "map_ap": rep,
        "detection": det,
        "baseline": RASTER_READERS_LABEL,
        "model": {"name": "raster_readers", "family": "no_learning", "overrides": {}},
        "not_scored": {"detection mAP": "blobs carry no class", "planning": "perception baselines (no plans)"},
    }


# ----------------------------------------------------------------------------------------------
# Training the MLP
# ----------------------------------------------------------------------------------------------


def default_mlp_checkpoint() -> Path:
    return repo_root() / "checkpoints" / MLP_NAME


def training_samples(config: str | Path, seed: int = 0) -> tuple[list, dict]:
    """The training samples the config's data section lists (each spec loaded once, repeated as
    listed) and a summary of that mixture."""
    cfg = load_config(config, TrainConfig)
    cache: dict[str, list] = {}
    samples: list = []
    for spec in cfg.data.train:
        if spec not in cache:
            cache[spec] = load_split(spec, cfg.data, seed)
        samples += cache[spec]
    return samples, {"train": list(cfg.data.train), "mirror_prob": cfg.data.augment.mirror_prob, "num_samples": len(samples)}


def fit_ego_mlp(
    out: str | Path, config: str | Path, steps: int = 3000, seed: int = 0, batch_size: int = 256, lr: float = 1e-3, hidden: int = 128
) -> Path:
    """Train the ego-status MLP on the config's training mixture and write it as a checkpoint
    folder (``model.safetensors`` + ``state.json``, :func:`uncad.checkpoint.save_checkpoint`)."""
    t0 = time.perf_counter()
    samples, mix = training_samples(config, seed)
    hist, cmd, fut, mask = ego_status_arrays(samples, mirror=mix["mirror_prob"] > 0)
    t_data = time.perf_counter() - t0
    model, losses = train_ego_mlp(hist, cmd, fut, mask, steps, batch_size, lr, seed, hidden)
    t_fit = time.perf_counter() - t0 - t_data
    ident = ck.ModelIdentity(name=MLP_NAME, family=MLP_FAMILY, overrides={})
    cfg = {
        "data": {**mix, "config": str(config), "mirror_copies": bool(mix["mirror_prob"] > 0)},
        "seed": seed,
        "steps": steps,
        "batch_size": batch_size,
        "lr": lr,
        "hidden": hidden,
        "history_steps": int(hist.shape[1]),
        "future_steps": int(fut.shape[1]),
        "scale": model.scale,
    }
    folder = ck.save_checkpoint(
        out,
        model,
        ident,
        step=steps,
        epoch=0,
        metrics={"train_l2": losses[-1]},
        config=cfg,
        extra={"loss_every_100": losses, "data_seconds": round(t_data, 1), "fit_seconds": round(t_fit, 1)},
    )
    print(
        f"ego-status MLP: {len(hist)} training examples ({mix['num_samples']} samples{' + mirrored' if mix['mirror_prob'] > 0 else ''}), "
        f"{steps} steps, final train L2 {losses[-1]:.3f} m; data {t_data:.0f} s, fit {t_fit:.0f} s; wrote {folder}"
    )
    return folder


def load_ego_mlp(path: str | Path) -> EgoMLP:
    """The :class:`EgoMLP` of a checkpoint folder written by :func:`fit_ego_mlp` (checked, no pickle)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no ego-status MLP checkpoint (write one with `uncad fit-ego-mlp --out {path}`)")
    state = ck.read_state(path)
    if state["model"].get("name") != MLP_NAME:
        raise CheckpointError(f"{path}: model.name: expected {MLP_NAME!r}, got {state['model'].get('name')!r}")
    c = state["config"]
    model = EgoMLP(int(c["history_steps"]), int(c["future_steps"]), int(c["hidden"]), float(c["scale"]))
    ck.load_weights(model, path)
    return model.eval()


__all__ = [
    "EgoStatusBaseline",
    "ConstantVelocity",
    "EgoMLP",
    "EgoMLPBaseline",
    "baseline_predictions",
    "score_baselines",
    "load_baselines",
    "train_ego_mlp",
    "fit_ego_mlp",
    "load_ego_mlp",
    "ego_status_arrays",
    "BASELINES",
    "LABELS",
]
