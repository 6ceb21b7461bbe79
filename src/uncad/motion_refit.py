"""``uncad refit-motion``: a zero-offset motion mode and its score, refitted on training data.

The shipped motion heads predict every mode as a learned offset from the constant-velocity
extrapolation of the detected velocity, and none of the learned modes stays near that
extrapolation: the closest ends 2.0-2.4 m from it at 3 s, so the top-1 mode loses to the
extrapolation itself, on the training logs too (docs/findings.md, point 20). This command turns
on ``motion_zero_mode`` in a trained checkpoint (mode 0 becomes the extrapolation itself: its
learned offset, a mode that almost never won, is dropped) and refits the mode-score MLP alone,
by cross-entropy on the winner-takes-all mode, exactly as training scores modes. Everything
else is frozen, so detection, map, the agent queries and therefore the plans are unchanged; only
which mode is top-1 (what UCAS's agent check reads) moves::

    uncad refit-motion checkpoints/vad_uncad --data real-train

The planner runs in eval mode with the checkpoint's own eval-time switches (the agents it is
evaluated with). Every GT agent with a full future takes its nearest detection within 2 m
that passes the planner's agent score threshold (the threshold and distance of the motion
metrics; unlike their one-to-one greedy matching, one detection may serve two GT agents, a
winner for each). The score MLP's
inputs are computed once (a forward hook) and the MLP is fitted on them full-batch. Refused on
the evaluation split.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch
import torch.nn.functional as F

from . import checkpoint as ck
from .data.sources import collate_fn_of, evaluation_perception, load_data
from .data.splits import check_training_spec
from .errors import ConfigError
from .metrics.detection import DetectionConfig
from .model.losses import _wta


@dataclasses.dataclass(frozen=True)
class RefitConfig:
    """iterations / lr / weight_decay of the full-batch AdamW fit; batch_size of the feature pass."""

    iterations: int = 300
    lr: float = 3e-3
    weight_decay: float = 1e-4
    batch_size: int = 16

    def __post_init__(self) -> None:
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ConfigError(f"RefitConfig.iterations: expected an int >= 1, got {self.iterations!r}")
        for key in ("lr", "weight_decay"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 and v == v and v != float("inf")):
                raise ConfigError(f"RefitConfig.{key}: expected a finite number >= 0, got {v!r}")
        if not self.lr > 0:
            raise ConfigError(f"RefitConfig.lr: expected > 0, got {self.lr!r}")


@torch.no_grad()
def matched_agents(model: torch.nn.Module, samples: list, batch_size: int = 16) -> dict[str, torch.Tensor]:
    """The matched agents of ``samples`` (model in eval mode): ``feats`` the score-MLP inputs
    ``[N, K, D]``, ``winner`` their winner-takes-all mode ``[N]``, ``top`` their top-1 mode under
    the current scores ``[N]``, ``fde`` each mode's final-step error ``[N, K]`` (metres) and
    ``sample`` the index into ``samples`` of the sample each comes from ``[N]``."""
    model.eval()
    sel = model.selection_config()
    det_cfg = DetectionConfig(score_threshold=float(sel.agent_score_min), score_inclusive=bool(sel.agent_score_inclusive))
    seen: list[torch.Tensor] = []
    hook = model.motion_head.score.register_forward_hook(lambda _m, args, _out: seen.append(args[0]))
    out: dict[str, list] = {"feats": [], "winner": [], "top": [], "fde": [], "sample": []}
    collate = collate_fn_of(samples)
    try:
        for start in range(0, len(samples), batch_size):
            seen.clear()
            inputs, tg = collate(samples[start : start + batch_size])
            ag = model(inputs).agents
            mq = seen[-1]  # [B, A, K, D]
            score = ag.logits.sigmoid().amax(-1)
            kept = score >= det_cfg.score_threshold if det_cfg.score_inclusive else score > det_cfg.score_threshold
            gt = tg.agent_boxes[..., :2].float()
            d = torch.cdist(gt, ag.boxes[..., :2].float()).masked_fill(~kept[:, None, :], float("inf"))
            dist, k = d.min(-1)  # each GT agent's nearest kept detection
            ok = tg.agent_mask.bool() & (dist <= det_cfg.match_distance) & tg.agent_future_mask.bool().all(-1)
            b, g = ok.nonzero(as_tuple=True)
            q = k[b, g]
            motion, future = ag.motion[b, q].float(), tg.agent_future[b, g].float()
            winner, _, _ = _wta(motion, future, tg.agent_future_mask[b, g].bool())
            out["feats"].append(mq[b, q].float())
            out["winner"].append(winner)
            out["top"].append(ag.motion_logits[b, q].argmax(-1))
            out["fde"].append((motion[:, :, -1] - future[:, None, -1]).norm(dim=-1))
            out["sample"].append(b + start)
    finally:
        hook.remove()
    return {key: torch.cat(v) for key, v in out.items()}


def mode_features(model: torch.nn.Module, samples: list, batch_size: int = 16) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Score-MLP inputs ``[N, K, D]`` of the matched agents of ``samples``, their winner-takes-all
    mode ``[N]`` and their top-1 mode under the current scores ``[N]`` (:func:`matched_agents`)."""
    m = matched_agents(model, samples, batch_size)
    return m["feats"], m["winner"], m["top"]


def refit_scores(score: torch.nn.Module, feats: torch.Tensor, winners: torch.Tensor, cfg: RefitConfig = RefitConfig()) -> list[float]:
    """Fit ``score`` (``[N, K, D] -> [N, K, 1]``) by full-batch cross-entropy on ``winners``;
    returns the loss before and after."""
    opt = torch.optim.AdamW(score.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses = []
    for _ in range(cfg.iterations):
        loss = F.cross_entropy(score(feats).squeeze(-1), winners)
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        losses.append(float(F.cross_entropy(score(feats).squeeze(-1), winners)))
    return [losses[0], losses[-1]]


def refit_checkpoint(
    folder: str | Path, data: str = "real-train", out: str | Path | None = None, cfg: RefitConfig = RefitConfig(), limit: int = 0
) -> tuple[dict, Path]:
    """Turn on ``motion_zero_mode`` in the checkpoint ``folder`` and refit its mode scores on
    ``data`` (``limit`` evenly spaced samples of it, 0 = all); write it to ``out`` (default: in
    place). Returns ``(stats, written folder)``."""
    check_training_spec(data)
    folder = ck.resolve(folder)
    model, state = ck.load_registered_model(folder, motion_zero_mode=True)
    if not getattr(model.config, "agent_velocity", False):
        raise ConfigError(f"{folder}: expected a model with the agent velocity head (agent_velocity=True), got {state['model']['name']}")
    torch.manual_seed(0)
    samples = load_data(data, limit=limit, perception=evaluation_perception("clear", [state]))  # the raster uncad eval scores it on
    feats, winners, tops = mode_features(model, samples, cfg.batch_size)
    if not len(winners):
        raise ConfigError(f"--data {data!r}: no GT agent with a full future matched a detection; nothing to fit the mode scores on")
    before = float((tops == winners).float().mean())
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("motion_head.score."))
    losses = refit_scores(model.motion_head.score, feats, winners, cfg)
    for p in model.parameters():
        p.requires_grad_(True)
    with torch.no_grad():
        after = float((model.motion_head.score(feats).squeeze(-1).argmax(-1) == winners).float().mean())
    stats = {
        "data": data,
        "matched_agents": int(len(winners)),
        "zero_mode_wins": float((winners == 0).float().mean()),
        "top1_is_winner_before": before,
        "top1_is_winner_after": after,
        "ce_before": losses[0],
        "ce_after": losses[1],
        "iterations": cfg.iterations,
    }
    # The model record gets the switch; the run config stays the one it was trained with (the
    # refit is a post-step, recorded under extra, as `uncad calibrate` records map_b_scale).
    dest = ck.rewrite_checkpoint(folder, model, state, dest=out, overrides={"motion_zero_mode": True}, extra={"motion_refit": stats})
    return stats, dest


def _cmd(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    stats, dest = refit_checkpoint(args.checkpoint, args.data, args.out or None, RefitConfig(iterations=args.iterations), args.limit)
    print(
        f"{stats['matched_agents']} matched agents of {args.data}; the zero-offset mode wins {100 * stats['zero_mode_wins']:.1f} %; "
        f"top-1 = winner {100 * stats['top1_is_winner_before']:.1f} % -> {100 * stats['top1_is_winner_after']:.1f} %; wrote {dest}"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "refit-motion",
        help="turn on the zero-offset motion mode and refit the mode scores on training data",
        description=__doc__.split("\n\n")[0] + " Rewrites the checkpoint (or writes --out); only the mode-score weights change.",
    )
    p.add_argument("checkpoint", help="checkpoint folder of a model with the agent velocity head")
    p.add_argument("--data", default="real-train", help="training split to fit on (never the evaluation split)")
    p.add_argument("--out", default="", help="write the refitted checkpoint here instead of in place")
    p.add_argument("--iterations", type=int, default=RefitConfig.iterations, help="full-batch AdamW steps on the mode scores")
    p.add_argument("--limit", type=int, default=0, help="fit on this many evenly spaced samples (0 = all)")
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=_cmd)


__all__ = ["RefitConfig", "matched_agents", "mode_features", "refit_scores", "refit_checkpoint"]
