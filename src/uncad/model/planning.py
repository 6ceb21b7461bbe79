"""Uncertainty-guided ego planning (UGPnP, paper §3C).

The ego query comes from the ego history (no ego status, as the paper); mode queries encode the
K-means anchors ``[3, N_e, T, 2]`` (one set per driving command, see :mod:`.anchors`)::

    Q_e'   = SelfAttention(Q_e + Q_mode)              # 3 * N_e plan queries
    Q_e''  = CrossAttention(q=Q_e', k=v=Q_a'')        # agents after motion prediction
    Q_e''' = CrossAttention(q=Q_e'', k=v=Q_m')        # uncertainty-fused map queries
    tau_e  = anchor + MLP(Q_e''')                      # [B, 3, N_e, T, 2] + scores [B, 3, N_e]

With ``ugpnp=False`` the caller passes the deterministic map queries Q_m instead of Q_m'; the
VAD baseline uses one anchor per command (``N_e = 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from ..errors import ConfigError, ContractError
from ..predictions import PlanCandidates
from ..scene import FUTURE_STEPS, HISTORY_STEPS, ROI_X, ROI_Y, Command, MapClass
from .anchors import default_anchors, fit_anchors
from .ego_status import MAX_HOLD_RADIUS, EgoMLP, hold_still, train_ego_mlp
from .layers import ACTIVATIONS, MLP, Attention, Extent, FeedForward, metric_encoding


@dataclass(frozen=True)
class PlanHeadConfig:
    """Ego planning head configuration (defaults = tiny CPU size).

    dim / layers / heads / ffn   width, rounds of (self, agent, map) attention, heads, FFN width
    modes          N_e plan modes per command
    steps          T_f future steps
    history_steps  past ego positions fed to the ego query
    motion_scale   metres per unit for the anchor/history MLP inputs (keeps them O(1))
    roi            extent of the positional encodings of agents (metres)
    prior          "none": ``tau_e = anchor + MLP(Q)`` (the paper); "cv": the anchors are offsets
                   from the constant-velocity extrapolation of the ego history,
                   ``tau_e = cv(history) + anchor + MLP(Q)``, and are fitted on
                   ``future - cv(history)`` (:func:`constant_velocity`). The plan still comes from
                   the learned queries; the prior only moves the origin of every mode to where
                   the car would be without acting, so an untrained head starts at the
                   no-learning baseline instead of at a speed-agnostic anchor.
                   "ego_mlp": as "cv" with a learned origin, ``tau_e = f(history, command) +
                   anchor + MLP(Q)``: ``f`` is an :class:`.ego_status.EgoMLP` fitted on the
                   training set's ego status before the first step (:func:`fit_plan_priors`),
                   then frozen and carried in the weights. The head only learns what perception
                   adds to ego status (see :mod:`.ego_status` for why it is fitted apart).
    score_prior    add a per-command, per-mode log-frequency ``logit_prior [3, N_e]`` (how often
                   each anchor is the training-set winner, :func:`fit_plan_priors`) to the mode
                   scores, as a detector's classification bias starts at the class prior: an
                   untrained score head then prefers the commonest mode instead of an arbitrary
                   one.
    activation     nonlinearity of the trajectory and score MLPs, "relu" or "gelu". With ReLU
                   and the tiny initial output layer below, every shipped plan head up to round 7
                   ended with all 64 units of the trajectory MLP's second hidden layer dead (no
                   input activates one), so its residual was one constant for every sample and
                   the plans were the prior plus a fixed offset (docs/findings.md, point 17).
                   GELU has no dead region.
    bev_sample     each mode's query also reads the BEV features sampled along the path it
                   starts from (the prior's origin plus its anchor, from the current pose to the
                   last waypoint) and at ``bev_sample_lateral`` metres to either side of it, as a
                   sparse head samples features at its points: the queries then see where the
                   lane, the kerb and the traffic lie relative to each candidate path, not only
                   through the map and agent queries. ``forward`` needs ``bev`` then.
    bev_sample_lateral  metres across the path (left +) at which it is sampled
    map_geometry   each mode's query also reads, at the current pose and at each waypoint of the
                   path it starts from, the lateral distance to the nearest predicted divider and
                   boundary on its left and on its right (points of elements whose class score is
                   at least ``map_geometry_score``, within ``MAP_GEOMETRY_WINDOW`` metres along the
                   path; capped at ``MAP_GEOMETRY_CAP``). The predicted map, detached: no GT.
                   ``forward`` needs ``map_pred`` then.
    map_geometry_score  class score an element needs to count
    hold_radius    metres; in eval mode every candidate waypoint closer than this to the
                   current pose is output exactly at it (:func:`.ego_status.hold_still`: the
                   ST-P3 grid counts a 1 mm move of a stopped ego as entering the next cell row).
                   Training is unchanged. 0 turns it off.
    """

    dim: int = 64
    layers: int = 1
    heads: int = 2
    ffn: int = 128
    modes: int = 6
    steps: int = FUTURE_STEPS
    history_steps: int = HISTORY_STEPS
    motion_scale: float = 10.0
    roi: Extent = (ROI_X, ROI_Y)
    prior: str = "none"
    ego_skip: bool = False
    score_prior: bool = False
    activation: str = "relu"
    bev_sample: bool = False
    bev_sample_lateral: tuple[float, ...] = (-2.0, -1.0, 0.0, 1.0, 2.0)
    map_geometry: bool = False
    map_geometry_score: float = 0.3
    hold_radius: float = 0.0

    def __post_init__(self) -> None:
        r = self.hold_radius
        if not (isinstance(r, (int, float)) and not isinstance(r, bool) and 0.0 <= r <= MAX_HOLD_RADIUS):
            raise ConfigError(f"PlanHeadConfig.hold_radius: expected metres in [0, {MAX_HOLD_RADIUS:g}], got {r!r}")
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"PlanHeadConfig.activation: expected one of {tuple(ACTIVATIONS)}, got {self.activation!r}")
        if self.prior not in PLAN_PRIORS:
            raise ConfigError(f"PlanHeadConfig.prior: expected one of {PLAN_PRIORS}, got {self.prior!r}")
        for name in ("dim", "layers", "heads", "ffn", "modes", "steps", "history_steps"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"PlanHeadConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.dim % self.heads or self.dim % 4:
            raise ConfigError(f"PlanHeadConfig.dim: expected a multiple of heads ({self.heads}) and of 4, got {self.dim}")
        lat = self.bev_sample_lateral
        if not (
            isinstance(lat, (tuple, list))
            and lat
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) <= 10 for v in lat)
        ):
            raise ConfigError(f"PlanHeadConfig.bev_sample_lateral: expected a non-empty list of metres in [-10, 10], got {lat!r}")
        object.__setattr__(self, "bev_sample_lateral", tuple(float(v) for v in lat))
        if not 0.0 <= self.map_geometry_score < 1.0:
            raise ConfigError(f"PlanHeadConfig.map_geometry_score: expected a score in [0, 1), got {self.map_geometry_score!r}")
        if not self.motion_scale > 0:
            raise ConfigError(f"PlanHeadConfig.motion_scale: expected > 0 metres, got {self.motion_scale}")


PLAN_PRIORS = ("none", "cv", "ego_mlp")
MAP_GEOMETRY_WINDOW = 2.0  # metres along the path within which a map point counts as beside a path point
MAP_GEOMETRY_CAP = 6.0  # metres: the lateral distance reported where no element is that close


def constant_velocity(ego_history: Tensor, steps: int) -> Tensor:
    """Constant-velocity extrapolation ``[B, steps, 2]`` of ``ego_history [B, H, 2]``.

    The history is oldest first and ends 0.5 s before the current pose, which is the origin of
    the ego frame; the last displacement (origin - last history point) is repeated per step.
    """
    step = -ego_history[:, -1, :]  # [B, 2] metres per 0.5 s
    k = torch.arange(1, steps + 1, device=ego_history.device, dtype=ego_history.dtype)
    return step[:, None, :] * k[None, :, None]


class PlanHead(nn.Module):
    """forward(ego_history [B, H, 2], agent_q [B, A, D], agent_pos [B, A, D], map_q [B, M, D],
    map_pos [B, M, D]) -> PlanCandidates(traj [B, 3, N_e, T, 2] metres, logits [B, 3, N_e]).

    ``anchors`` is a buffer ``[3, N_e, T, 2]`` (saved with the weights); :meth:`set_anchors`
    replaces it with fitted anchors.
    """

    def __init__(self, cfg: PlanHeadConfig = PlanHeadConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        d, c = cfg.dim, len(Command)
        self.register_buffer("anchors", torch.from_numpy(default_anchors(cfg.modes, cfg.steps)))
        self.ego_mlp = MLP(cfg.history_steps * 2, d, d, num_layers=2)
        self.mode_mlp = MLP(cfg.steps * 2, d, d, num_layers=2)
        self.cmd_embed = nn.Embedding(c, d)
        self.self_attn = nn.ModuleList(Attention(d, cfg.heads) for _ in range(cfg.layers))
        self.agent_attn = nn.ModuleList(Attention(d, cfg.heads) for _ in range(cfg.layers))
        self.map_attn = nn.ModuleList(Attention(d, cfg.heads) for _ in range(cfg.layers))
        self.ffn = nn.ModuleList(FeedForward(d, cfg.ffn) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.traj = MLP(d, d, cfg.steps * 2, num_layers=3, activation=cfg.activation)
        self.score = MLP(d, d, 1, num_layers=2, activation=cfg.activation)
        self.ego_skip = MLP(cfg.history_steps * 2 + c, d, d, num_layers=2) if cfg.ego_skip else None
        self.prior_net = EgoMLP(cfg.history_steps, cfg.steps, scale=cfg.motion_scale) if cfg.prior == "ego_mlp" else None
        if self.prior_net is not None:  # fitted once by fit_plan_priors, then frozen
            self.prior_net.requires_grad_(False)
        if cfg.score_prior:
            self.register_buffer("logit_prior", torch.zeros(c, cfg.modes))
        if cfg.bev_sample:
            n_pts = (cfg.steps + 1) * len(cfg.bev_sample_lateral)
            self.register_buffer("bev_lateral", torch.tensor(cfg.bev_sample_lateral), persistent=False)
            self.bev_in = nn.Sequential(nn.Linear(n_pts * d, d), nn.LayerNorm(d), nn.ReLU(), nn.Linear(d, d))  # BEV channels = dim
        if cfg.map_geometry:
            self.geometry_in = MLP((cfg.steps + 1) * 4, d, d, num_layers=2, activation=cfg.activation)
        # Start close to the anchors: a tiny (not zero, so every layer gets a gradient) residual.
        nn.init.normal_(self.traj.layers[-1].weight, std=1e-3)
        nn.init.zeros_(self.traj.layers[-1].bias)

    def set_anchors(self, anchors: Tensor) -> None:
        """Replace the anchors with ``[3, N_e, T, 2]`` metres (e.g. from :func:`.anchors.fit_anchors`)."""
        anchors = torch.as_tensor(anchors, dtype=self.anchors.dtype)
        if anchors.shape != self.anchors.shape or not torch.isfinite(anchors).all():
            raise ContractError(f"PlanHead.set_anchors: expected finite anchors {tuple(self.anchors.shape)}, got {tuple(anchors.shape)}")
        self.anchors.copy_(anchors)

    def forward(
        self, ego_history: Tensor, agent_q: Tensor, agent_pos: Tensor, map_q: Tensor, map_pos: Tensor, bev=None, map_pred=None
    ) -> PlanCandidates:
        """``bev``: the :class:`.encoders.SceneFeatures` of the scene, read when ``cfg.bev_sample``;
        ``map_pred``: the predicted :class:`uncad.predictions.MapPrediction`, read when ``cfg.map_geometry``."""
        cfg = self.cfg
        b = ego_history.shape[0]
        c, n = self.anchors.shape[:2]
        if ego_history.shape[1:] != (cfg.history_steps, 2):
            raise ContractError(f"InputBatch.ego_history: expected [B, {cfg.history_steps}, 2], got {tuple(ego_history.shape)}")
        ego = self.ego_mlp(ego_history.reshape(b, -1) / cfg.motion_scale)  # [B, D]
        mode = self.mode_mlp(self.anchors.reshape(c, n, -1) / cfg.motion_scale) + self.cmd_embed.weight[:, None]  # [3, N, D]
        q = ego[:, None, :] + mode.reshape(1, c * n, -1)  # [B, 3N, D]
        pos = mode.reshape(1, c * n, -1).expand(b, -1, -1)
        if cfg.bev_sample:
            if bev is None:
                raise ContractError("PlanHead.forward: bev_sample=True needs the scene's SceneFeatures (bev=...), got None")
            q = q + self.bev_in(self.path_features(bev, ego_history))
        if cfg.map_geometry:
            if map_pred is None:
                raise ContractError("PlanHead.forward: map_geometry=True needs the predicted map (map_pred=...), got None")
            q = q + self.geometry_in(self.path_geometry(map_pred, ego_history).reshape(b, c * n, -1) / MAP_GEOMETRY_CAP)
        for sa, aa, ma, ffn in zip(self.self_attn, self.agent_attn, self.map_attn, self.ffn):
            q = sa(q, pos)
            q = aa(q, pos, agent_q, agent_pos)
            q = ma(q, pos, map_q, map_pos)
            q = ffn(q)
        q = self.norm(q).view(b, c, n, -1)
        if self.ego_skip is not None:  # ego status straight to the output MLPs, per command
            cmd = torch.eye(c, device=q.device, dtype=q.dtype)
            hist = (ego_history.reshape(b, 1, -1) / cfg.motion_scale).expand(b, c, -1)
            q = q + self.ego_skip(torch.cat([hist, cmd.expand(b, c, c)], -1)).unsqueeze(2)
        traj = self.anchors + self.traj(q).view(b, c, n, cfg.steps, 2) * cfg.motion_scale + self.origin(ego_history)[:, :, None]
        if cfg.hold_radius > 0 and not self.training:
            traj = hold_still(traj, cfg.hold_radius)
        logits = self.score(q).squeeze(-1)
        if cfg.score_prior:
            logits = logits + self.logit_prior
        return PlanCandidates(traj=traj, logits=logits)

    def path_frame(self, ego_history: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Each mode's path before the residual and its local frame, ``[B, 3, N, T + 1, 2]`` each:
        the current pose and the T waypoints of ``origin + anchor``, the unit heading of the step
        into each point (the first point takes the first step's; x ahead where the path stands),
        and its left normal."""
        path = self.anchors[None] + self.origin(ego_history)[:, :, None]  # [B, 3, N, T, 2]
        path = torch.cat([path.new_zeros(*path.shape[:3], 1, 2), path], 3)  # the current pose first
        step = torch.diff(path, dim=3)
        step = torch.cat([step[:, :, :, :1], step], 3)
        length = torch.linalg.vector_norm(step, dim=-1, keepdim=True)
        ahead = torch.tensor([1.0, 0.0], device=path.device, dtype=path.dtype)
        u = torch.where(length > 0.05, step / length.clamp_min(1e-6), ahead)
        return path, u, torch.stack([-u[..., 1], u[..., 0]], -1)

    def path_points(self, ego_history: Tensor) -> Tensor:
        """Where each mode's path is sampled: ``[B, 3, N, T + 1, L, 2]`` metres, the points of
        :meth:`path_frame` each moved ``bev_sample_lateral`` metres along the path's left normal."""
        path, _, normal = self.path_frame(ego_history)
        return path[..., None, :] + self.bev_lateral[:, None] * normal[..., None, :]

    def path_features(self, bev, ego_history: Tensor) -> Tensor:
        """The BEV features along each mode's path, flattened per query: ``[B, 3N, (T+1) * L * D]``."""
        pts = self.path_points(ego_history).detach()
        b, c, n = pts.shape[:3]
        grid = bev.grid_coords(pts).reshape(b, c * n, -1, 2)
        f = torch.nn.functional.grid_sample(bev.bev, grid.to(bev.bev.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
        return f.permute(0, 2, 3, 1).reshape(b, c * n, -1)  # [B, D, 3N, P] -> [B, 3N, P * D]

    def path_geometry(self, map_pred, ego_history: Tensor) -> Tensor:
        """``[B, 3, N, T + 1, 4]`` metres: from the current pose and each waypoint of every mode's
        path, the lateral distance to the nearest predicted divider on the left, on the right, and
        the same for boundaries (``map_geometry``); ``MAP_GEOMETRY_CAP`` where there is none."""
        path, u, nrm = self.path_frame(ego_history)
        pts, score = map_pred.points.detach(), map_pred.logits.detach().sigmoid()  # [B, M, P, 2], [B, M, 3]
        b = pts.shape[0]
        rel = pts.reshape(b, 1, 1, 1, -1, 2) - path[..., None, :]  # [B, 3, N, T+1, M*P, 2]
        along = (rel * u[..., None, :]).sum(-1)
        across = (rel * nrm[..., None, :]).sum(-1)
        near = along.abs() <= MAP_GEOMETRY_WINDOW
        out = []
        for cls in (MapClass.DIVIDER, MapClass.BOUNDARY):
            keep = (score[..., cls] >= self.cfg.map_geometry_score)[:, :, None].expand(-1, -1, pts.shape[2]).reshape(b, 1, 1, 1, -1)
            ok = near & keep
            cap = across.new_tensor(MAP_GEOMETRY_CAP)
            left = torch.where(ok & (across >= 0), across, cap).amin(-1)
            right = torch.where(ok & (across < 0), -across, cap).amin(-1)
            out += [left.clamp(max=MAP_GEOMETRY_CAP), right.clamp(max=MAP_GEOMETRY_CAP)]
        return torch.stack(out, -1)

    def origin(self, ego_history: Tensor) -> Tensor:
        """Where the prior puts the car, per command: ``[B, 3, T, 2]`` metres (zeros for "none")."""
        b, cfg = ego_history.shape[0], self.cfg
        if cfg.prior == "cv":
            return constant_velocity(ego_history, cfg.steps)[:, None].expand(b, len(Command), -1, -1)
        if cfg.prior == "ego_mlp":
            return self.prior_net.all_commands(ego_history)
        return ego_history.new_zeros(b, len(Command), cfg.steps, 2)


def fit_plan_priors(
    head: PlanHead,
    hist: np.ndarray,
    cmd: np.ndarray,
    fut: np.ndarray,
    mask: np.ndarray,
    seed: int = 0,
    prior_steps: int = 3000,
    prior_examples: tuple | None = None,
) -> dict:
    """Fit what the plan head takes from the training set before its first step, in place.

    hist [N, H, 2], cmd [N], fut [N, T, 2], mask [N, T]: the training samples' ego status, as the
    logs drive (un-augmented). In order: the ``ego_mlp`` prior network (``prior_steps`` AdamW steps
    of 256 examples, :func:`.ego_status.train_ego_mlp`, on ``prior_examples`` = (hist, cmd, fut,
    mask) if given, e.g. with mirrored copies where training mirrors); the K-means anchors of
    ``fut - origin`` per command (:func:`.anchors.fit_anchors`); with ``score_prior`` the
    log-frequency of each anchor being the winner (closest final point, as the loss picks it),
    add-one smoothed per command. Returns a summary (prior train loss, winner counts).
    """
    cfg, info = head.cfg, {}
    if cfg.prior == "ego_mlp":
        head.prior_net.requires_grad_(True)
        _, losses = train_ego_mlp(*(prior_examples or (hist, cmd, fut, mask)), steps=prior_steps, seed=seed, model=head.prior_net)
        head.prior_net.requires_grad_(False)
        for p in head.prior_net.parameters():  # no stale gradient of the fit may reach the planner's optimiser
            p.grad = None
        info["prior_train_l2"] = losses[-1]
    with torch.no_grad():
        org = head.origin(torch.from_numpy(np.asarray(hist, np.float32)))  # [N, 3, T, 2]
        org = org[torch.arange(len(cmd)), torch.as_tensor(cmd)].numpy()
    res = np.asarray(fut, np.float32) - org
    anchors = fit_anchors(res, cmd, cfg.modes, mask=mask)
    head.set_anchors(anchors)
    if cfg.score_prior:
        counts = np.ones((len(Command), cfg.modes))
        m = np.asarray(mask, bool)
        last = np.where(m.any(1), m.shape[1] - 1 - np.argmax(m[:, ::-1], axis=1), -1)
        ok = last >= 0
        end = res[np.arange(len(res)), np.maximum(last, 0)]  # [N, 2]
        end_a = anchors[cmd, :, np.maximum(last, 0)]  # [N, N_e, 2]
        win = np.linalg.norm(end_a - end[:, None], axis=-1).argmin(-1)
        np.add.at(counts, (cmd[ok], win[ok]), 1.0)
        head.logit_prior.copy_(torch.from_numpy(np.log(counts / counts.sum(1, keepdims=True))).float())
        info["winner_counts"] = counts.astype(int).tolist()
    return info


def agent_pos(boxes: Tensor, extent: Extent, dim: int) -> Tensor:
    """Positional embedding ``[B, A, D]`` of detected agents (sine encoding of their centres)."""
    return metric_encoding(boxes[..., :2].detach(), extent, dim)


__all__ = ["PLAN_PRIORS", "PlanHeadConfig", "PlanHead", "agent_pos", "constant_velocity", "fit_plan_priors"]
