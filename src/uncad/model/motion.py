"""Agents: detection decoder and uncertainty-guided motion prediction (UGPnP, paper §3C).

``AgentDecoder`` turns A learned agent queries into boxes and class logits, layer by layer,
gathering scene features either by cross-attention to all BEV tokens (``mode="global"``, VAD)
or by sampling ``feats.bev`` around each query's current centre (``mode="sampling"``,
SparseDrive). ``MotionHead`` then follows the paper's equations::

    Q_a'  = SelfAttention(Q_a)
    Q_a'' = CrossAttention(q=Q_a', k=v=Q_m')        # Q_m' = uncertainty-fused map queries
    tau_a = MLP(Q_a'' + mode embedding)               # [B, A, K, T, 2] + mode logits [B, A, K]

With ``ugpnp=False`` the caller passes the deterministic map queries Q_m instead of Q_m'.
Everything leaving this module is in metres in the ego frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import ConfigError, ContractError
from ..scene import FUTURE_STEPS, ROI_X, ROI_Y, STEP_SECONDS, AgentClass
from .encoders import SceneFeatures, cell_centers
from .layers import MLP, Attention, DecoderLayer, Extent, FeedForward, denormalise_xy, inverse_sigmoid, metric_encoding, normalise_xy

MODES = ("global", "sampling")
QUERY_INITS = ("learned", "dense")
PROPOSAL_NMS = ("cell", "centre", "class")


@dataclass(frozen=True)
class AgentHeadConfig:
    """Agent detection + motion configuration (defaults = tiny CPU size).

    num_queries    A agent queries
    dim / layers / heads / ffn   detection decoder width, depth, heads, feed-forward width
    num_classes    agent classes (AgentClass order)
    mode           "global" (cross-attention to BEV tokens) or "sampling" (grid_sample)
    roi            ((xmin, xmax), (ymin, ymax)) metres; box centres live inside it
    sample_points  sampling mode: feature samples per agent, offsets learned per query
    sample_radius  sampling mode: largest sample offset from the centre, metres
    size_init      initial (length, width) metres of every query's box
    motion_modes   K motion modes per agent
    motion_layers  self-attention + map cross-attention rounds of the motion head
    steps          T_f future steps
    query_init     "learned": A learned reference centres (DETR); "dense": a CenterNet-style
                   dense head on the BEV map (per-class centre heatmap + per-cell box) proposes
                   the A best cells after 3x3 peak suppression, and their boxes and features
                   start the queries (two-stage selection as in Deformable DETR). Trained by
                   :func:`uncad.model.losses.dense_agent_loss`.
    heatmap_sigma  metres: spread of the Gaussian centre target of the dense head
    proposal_nms   which dense cells may propose (``query_init="dense"``): "cell" = the 3x3
                   maximum of the heatmap (CenterNet), so of two agents in neighbouring cells
                   (2-4 m apart on the 2 m grid) only the stronger one is proposed; "centre" =
                   a cell is suppressed only by a stronger 3x3 neighbour whose regressed centre
                   lies within ``proposal_radius`` metres of its own (the two cells point at the
                   same agent); "class" = "centre" with the radius ``proposal_radii`` of the
                   stronger cell's best class (CenterPoint's per-class suppression radius): a
                   row of cones or a group of pedestrians, each on its own cell, all propose, and
                   so do two cars parked side by side, while two cells on one car do not
    proposal_radius  metres, for ``proposal_nms="centre"``
    proposal_radii   metres per class (vehicle, pedestrian, cyclist, other), for ``"class"``
    reader_radius    metres: with reader proposals (:meth:`AgentDecoder.forward`), a dense peak
                     whose regressed centre lies this close to a reader centre is the same agent
    dense_fine     the dense head runs at half the BEV cell size (1 m cells with 2 encoder
                   stages): the final BEV map, upsampled, fused with the encoder's first-stage
                   features (``SceneFeatures.fine``, ``fine_dim`` channels) by a 1x1 conv, so the
                   3x3 peak suppression spans 3 m instead of 6 m and agents 2-4 m apart get
                   cells of their own
    fine_dim       channels of ``SceneFeatures.fine`` (the raster encoder's: ``dim // 2``)
    velocity       every detection layer (and the dense head) also regresses the agent's
                   velocity (m/s, ego frame), and the motion head predicts each mode as an
                   offset from the constant-velocity extrapolation of that estimate: an
                   untrained head starts at "every agent keeps its speed", and a mode only
                   learns the deviation (braking, turning). False: modes are displacements from
                   the detected centre alone, so motion must be read from the query features.
    zero_mode      motion mode 0 has no learned offset: it is exactly the constant-velocity
                   extrapolation of the detected velocity (with ``velocity``) or the agent standing
                   still (without). Winner-takes-all then assigns it every agent the extrapolation
                   already fits, and the mode score learns when it does; the other modes learn
                   the deviations (docs/findings.md, point 20)
    """

    num_queries: int = 30
    dim: int = 64
    layers: int = 2
    heads: int = 2
    ffn: int = 128
    num_classes: int = len(AgentClass)
    mode: str = "global"
    roi: Extent = (ROI_X, ROI_Y)
    sample_points: int = 4
    sample_radius: float = 3.0
    size_init: tuple = (4.0, 1.8)
    motion_modes: int = 6
    motion_layers: int = 1
    steps: int = FUTURE_STEPS
    query_init: str = "learned"
    heatmap_sigma: float = 1.0
    velocity: bool = False
    proposal_nms: str = "cell"
    proposal_radius: float = 1.0
    proposal_radii: tuple = (1.5, 0.5, 1.5, 0.5)
    reader_radius: float = 1.0
    dense_fine: bool = False
    fine_dim: int = 32
    zero_mode: bool = False

    def __post_init__(self) -> None:
        if self.query_init not in QUERY_INITS:
            raise ConfigError(f"AgentHeadConfig.query_init: expected one of {QUERY_INITS}, got {self.query_init!r}")
        if self.proposal_nms not in PROPOSAL_NMS:
            raise ConfigError(f"AgentHeadConfig.proposal_nms: expected one of {PROPOSAL_NMS}, got {self.proposal_nms!r}")
        if not self.proposal_radius > 0:
            raise ConfigError(f"AgentHeadConfig.proposal_radius: expected > 0 metres, got {self.proposal_radius}")
        radii = tuple(self.proposal_radii)
        if len(radii) != self.num_classes or not all(isinstance(r, (int, float)) and not isinstance(r, bool) and r > 0 for r in radii):
            raise ConfigError(
                f"AgentHeadConfig.proposal_radii: expected {self.num_classes} metres > 0 (one per class), got {self.proposal_radii!r}"
            )
        object.__setattr__(self, "proposal_radii", tuple(float(r) for r in radii))
        if not (isinstance(self.reader_radius, (int, float)) and self.reader_radius > 0):
            raise ConfigError(f"AgentHeadConfig.reader_radius: expected > 0 metres, got {self.reader_radius!r}")
        if self.zero_mode and self.motion_modes < 2:
            raise ConfigError(f"AgentHeadConfig.zero_mode: expected motion_modes >= 2 (mode 0 plus learned ones), got {self.motion_modes}")
        if not self.heatmap_sigma > 0:
            raise ConfigError(f"AgentHeadConfig.heatmap_sigma: expected > 0 metres, got {self.heatmap_sigma}")
        if self.mode not in MODES:
            raise ConfigError(f"AgentHeadConfig.mode: expected one of {MODES}, got {self.mode!r}")
        for name in (
            "num_queries",
            "dim",
            "layers",
            "heads",
            "ffn",
            "num_classes",
            "sample_points",
            "motion_modes",
            "motion_layers",
            "steps",
        ):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"AgentHeadConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.dim % self.heads or self.dim % 4:
            raise ConfigError(f"AgentHeadConfig.dim: expected a multiple of heads ({self.heads}) and of 4, got {self.dim}")


@dataclass(frozen=True)
class AgentLayerOutput:
    """One detection layer. boxes [B, A, 5] (x, y, yaw, length, width) metres/radians; logits [B, A, C];
    velocity [B, A, 2] m/s in the ego frame (``AgentHeadConfig.velocity``) or None."""

    boxes: Tensor
    logits: Tensor
    velocity: Optional[Tensor] = None


@dataclass(frozen=True)
class DenseAgentOutput:
    """Per-BEV-cell predictions of ``query_init="dense"``.

    logits  [B, C, h, w] centre-heatmap logits per class
    boxes   [B, h*w, 5] box per cell (x, y, yaw, length, width), metres / radians, ego frame
    centres [h*w, 2] cell centres, metres
    velocity [B, h*w, 2] velocity per cell (m/s, ego frame; ``AgentHeadConfig.velocity``) or None
    proposal_logits [B, A] the heatmap logit (best class) of the cell each query was proposed from,
            in query order (what :func:`fuse_scores` combines with the decoder's score)
    """

    logits: Tensor
    boxes: Tensor
    centres: Tensor
    velocity: Optional[Tensor] = None
    proposal_logits: Optional[Tensor] = None


@dataclass(frozen=True)
class AgentDecoderOutput:
    """layers: one :class:`AgentLayerOutput` per layer (last = final); queries [B, A, D] Q_a;
    dense: the dense proposal head's output (``query_init="dense"``) or None."""

    layers: list
    queries: Tensor
    dense: Optional[DenseAgentOutput] = None

    @property
    def final(self) -> AgentLayerOutput:
        return self.layers[-1]


class _BoxHead(nn.Module):
    """Box refinement (centre delta in logit space, yaw as a unit vector, log size) + class logits."""

    def __init__(self, cfg: AgentHeadConfig) -> None:
        super().__init__()
        d = cfg.dim
        self.reg = MLP(d, d, 6, num_layers=2)  # d_cx, d_cy, sin, cos, d log l, d log w
        self.cls = nn.Linear(d, cfg.num_classes)
        self.vel = MLP(d, d, 2, num_layers=2) if cfg.velocity else None  # absolute m/s per layer, not a refinement
        # Tiny (not zero, so every layer gets a gradient) initial corrections of the reference box.
        nn.init.normal_(self.reg.layers[-1].weight, std=1e-3)
        with torch.no_grad():
            self.reg.layers[-1].bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0]))

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Optional[Tensor]]:
        r = self.reg(q)
        vel = self.vel(q) if self.vel is not None else None
        return r[..., 0:2], torch.atan2(r[..., 2], r[..., 3]), r[..., 4:6], self.cls(q), vel


SCORE_FUSIONS = ("decoder", "max", "geomean")


def fuse_scores(logits: Tensor, proposal_logits: Tensor, rule: str = "decoder") -> Tensor:
    """Detection class logits ``[B, A, C]`` with the dense proposal's heatmap score folded in.

    ``proposal_logits [B, A]``: each query's proposal heatmap logit (best class). "decoder": the
    decoder's logits as they are; "max": the top class's probability becomes the larger of the
    decoder's and the heatmap's (a detection counts when either stage is confident; the other
    classes keep theirs); "geomean": every class probability becomes ``sqrt(p_c * p_heat)``, the
    two-stage score of CenterPoint. The arg-max class never changes. A proposal suppressed by the
    peak test (logit lowered by 1e4) adds nothing under "max"."""
    if rule == "decoder":
        return logits
    if rule not in SCORE_FUSIONS:
        raise ConfigError(f"fuse_scores.rule: expected one of {SCORE_FUSIONS}, got {rule!r}")
    heat = proposal_logits.to(logits.dtype).unsqueeze(-1)  # [B, A, 1]
    if rule == "max":
        top = logits.argmax(-1, keepdim=True)
        best = torch.maximum(logits.gather(-1, top), heat)
        return logits.scatter(-1, top, best)
    log_p = 0.5 * (F.logsigmoid(logits) + F.logsigmoid(heat))  # log of the geometric mean
    return log_p - torch.log1p(-log_p.exp().clamp(max=1 - 1e-6))  # back to logits


def proposal_peaks(score: Tensor, centre: Tensor, nms: str = "cell", radius: float | Tensor = 1.0) -> Tensor:
    """Which dense cells may propose an agent: ``[B, 1, h, w]`` bool.

    score [B, 1, h, w] heatmap (any monotone scale); centre [B, h*w, 2] each cell's regressed
    agent centre (metres). "cell": the 3x3 maximum (CenterNet peak suppression); "centre": a
    cell is suppressed only by a 3x3 neighbour with a higher score whose regressed centre is
    within ``radius`` metres of its own, so neighbouring cells that point at two different
    agents both propose (ties: both kept, as with "cell"); "class": as "centre" with the
    radius of the stronger neighbour's class (``radius [B, 1, h, w]``, metres per cell), as
    CenterPoint suppresses within a radius per class."""
    if nms == "cell":
        return score == F.max_pool2d(score, 3, 1, 1)
    b, _, h, w = score.shape
    nb_score = F.unfold(F.pad(score, (1, 1, 1, 1), value=float("-inf")), 3).view(b, 9, h * w)
    c = centre.transpose(1, 2).reshape(b, 2, h, w)
    nb_centre = F.unfold(F.pad(c, (1, 1, 1, 1), value=1e6), 3).view(b, 2, 9, h * w)  # padding: far away
    dist = (nb_centre - c.flatten(2).unsqueeze(2)).norm(dim=1)  # [B, 9, L]
    if nms == "class":
        if not isinstance(radius, Tensor) or radius.shape != score.shape:
            got = tuple(radius.shape) if isinstance(radius, Tensor) else radius
            raise ContractError(f"proposal_peaks: nms='class' needs radius [B, 1, h, w] = {tuple(score.shape)} metres, got {got}")
        radius = F.unfold(F.pad(radius.to(score.dtype), (1, 1, 1, 1), value=0.0), 3).view(b, 9, h * w)
    stronger = nb_score > score.flatten(2)
    return ~((dist < radius) & stronger).any(1).view(b, 1, h, w)


class AgentDecoder(nn.Module):
    """``SceneFeatures -> AgentDecoderOutput``: A queries refine their boxes layer by layer."""

    def __init__(self, cfg: AgentHeadConfig = AgentHeadConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        d, a = cfg.dim, cfg.num_queries
        self.query = nn.Embedding(a, d)
        # Initial centres in logit space, spread over the ROI so queries start on distinct places.
        self.ref = nn.Parameter(inverse_sigmoid(torch.rand(a, 2)))
        self.log_size = nn.Parameter(torch.tensor(cfg.size_init).log())
        self.pos_mlp = MLP(d, d, d, num_layers=2)
        if cfg.mode == "global":
            self.blocks = nn.ModuleList(DecoderLayer(d, cfg.heads, cfg.ffn) for _ in range(cfg.layers))
        else:
            self.self_attn = nn.ModuleList(Attention(d, cfg.heads) for _ in range(cfg.layers))
            self.offsets = nn.ModuleList(nn.Linear(d, cfg.sample_points * 2) for _ in range(cfg.layers))
            self.sample_proj = nn.ModuleList(nn.Linear(d, d) for _ in range(cfg.layers))
            self.sample_norm = nn.ModuleList(nn.LayerNorm(d) for _ in range(cfg.layers))
            self.ffn = nn.ModuleList(FeedForward(d, cfg.ffn) for _ in range(cfg.layers))
        self.heads = nn.ModuleList(_BoxHead(cfg) for _ in range(cfg.layers))
        self.out_norm = nn.LayerNorm(d)
        if cfg.query_init == "dense":
            self.dense_cls = nn.Conv2d(d, cfg.num_classes, 1)
            self.dense_reg = nn.Conv2d(d, 6, 1)  # centre offset (metres), sin, cos, log l, log w
            self.dense_proj = nn.Linear(d, d)
            self.dense_vel = nn.Conv2d(d, 2, 1) if cfg.velocity else None  # m/s per cell
            if cfg.dense_fine:
                self.dense_fuse = nn.Sequential(nn.Conv2d(d + cfg.fine_dim, d, 1), nn.GroupNorm(min(8, d // 4), d), nn.ReLU(inplace=True))
            nn.init.constant_(self.dense_cls.bias, -math.log(99.0))  # focal prior p = 0.01
            with torch.no_grad():
                self.dense_reg.weight.mul_(0.01)
                self.dense_reg.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0, *(math.log(v) for v in cfg.size_init)]))

    def _dense_init(
        self, feats: SceneFeatures, reader: Optional[tuple[Tensor, Tensor]] = None
    ) -> tuple[Tensor, Tensor, Tensor, DenseAgentOutput]:
        """Two-stage proposals: (queries [B, A, D], centre logits [B, A, 2], log size [B, A, 2], dense output).

        With ``reader`` the valid reader centres come first (each with the token and size of the
        cell it falls in, its centre its own), then the best dense peaks whose regressed centre is
        farther than ``reader_radius`` from every reader centre."""
        cfg = self.cfg
        bev, tokens = feats.bev, feats.tokens
        if cfg.dense_fine:
            if feats.fine is None or feats.fine.shape[1] != cfg.fine_dim:
                got = None if feats.fine is None else tuple(feats.fine.shape)
                raise ContractError(f"SceneFeatures.fine: dense_fine needs first-stage features [B, {cfg.fine_dim}, H, W], got {got}")
            up = F.interpolate(bev, size=feats.fine.shape[-2:], mode="bilinear", align_corners=False)
            bev = self.dense_fuse(torch.cat([up, feats.fine], 1))
            tokens = bev.flatten(2).transpose(1, 2)
        bsz, _, h, w = bev.shape
        a = cfg.num_queries
        if h * w < a:
            raise ContractError(f"SceneFeatures.bev: query_init='dense' needs at least num_queries={a} cells, got {h}x{w}")
        logits = self.dense_cls(bev)  # [B, C, h, w]
        reg = self.dense_reg(bev).flatten(2).transpose(1, 2)  # [B, L, 6]
        centres = cell_centers(h, w, feats.bev_extent, device=bev.device, dtype=bev.dtype).reshape(h * w, 2)
        xy = centres.unsqueeze(0) + reg[..., 0:2]
        yaw = torch.atan2(reg[..., 2], reg[..., 3])
        boxes = torch.cat([xy, yaw.unsqueeze(-1), reg[..., 4:6].exp()], dim=-1)
        score, best = logits.detach().max(1, keepdim=True)  # [B, 1, h, w] each: the best class's logit and index
        radius = score.new_tensor(cfg.proposal_radii)[best] if cfg.proposal_nms == "class" else cfg.proposal_radius
        peak = proposal_peaks(score, xy.detach(), cfg.proposal_nms, radius)
        raw = score.flatten(1)
        score = torch.where(peak, score, score - 1e4).flatten(1)
        top_score, top = score.topk(a, dim=1)  # [B, A]
        idx = top.unsqueeze(-1)
        ref_xy = xy.detach().gather(1, idx.expand(bsz, a, 2))
        if reader is not None:
            ref_xy, top, top_score = self._with_reader(reader, ref_xy, top, top_score, raw, feats.bev_extent, h, w)
            idx = top.unsqueeze(-1)
        log_size = reg[..., 4:6].detach().gather(1, idx.expand(bsz, a, 2))
        tok = tokens.gather(1, idx.expand(bsz, a, tokens.shape[-1]))
        q = self.query.weight.unsqueeze(0) + self.dense_proj(tok)
        ref_logit = inverse_sigmoid(normalise_xy(ref_xy, cfg.roi).clamp(0.0, 1.0), eps=1e-3)
        vel = self.dense_vel(bev).flatten(2).transpose(1, 2) if self.dense_vel is not None else None  # [B, L, 2]
        dense = DenseAgentOutput(logits=logits, boxes=boxes, centres=centres, velocity=vel, proposal_logits=top_score)
        return q, ref_logit, log_size, dense

    def _with_reader(
        self, reader: tuple[Tensor, Tensor], dense_xy: Tensor, dense_top: Tensor, dense_score: Tensor, raw: Tensor, extent, h: int, w: int
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Merge reader centres (first) and dense peaks: ``(centres [B, A, 2], cell index [B, A],
        proposal logit [B, A])``; a reader proposal's logit is the heatmap's at its cell."""
        centres, valid = reader
        bsz, a = dense_top.shape
        if centres.ndim != 3 or centres.shape[0] != bsz or centres.shape[-1] != 2 or valid.shape != centres.shape[:2]:
            raise ContractError(
                f"AgentDecoder.reader: expected centres [{bsz}, K, 2] and valid [{bsz}, K], "
                f"got {tuple(centres.shape)}, {tuple(valid.shape)}"
            )
        centres = centres.to(dense_xy.dtype)
        (x0, x1), (y0, y1) = extent
        row = ((centres[..., 0] - x0) / (x1 - x0) * h).floor().clamp(0, h - 1).long()
        col = ((centres[..., 1] - y0) / (y1 - y0) * w).floor().clamp(0, w - 1).long()
        cell = row * w + col  # [B, K]
        k = centres.shape[1]
        near = (torch.cdist(dense_xy, centres) < self.cfg.reader_radius) & valid[:, None, :]  # [B, A, K]
        # float32 whatever the autocast dtype: in bf16 the 2e4 - i steps would tie, and the reader's
        # blobs must keep their order (slot i is blob i; uncad.model.sensor_gate relies on it)
        prio = torch.cat(
            [
                torch.where(
                    valid,
                    2e4 - torch.arange(k, device=valid.device, dtype=torch.float32),
                    torch.full(valid.shape, -3e4, device=valid.device),
                ),
                torch.where(near.any(-1), dense_score.float() - 2e4, dense_score.float()),
            ],
            1,
        )  # [B, K + A]: reader first (in order), then dense peaks not on a reader centre, then the rest
        order = prio.topk(a, dim=1).indices  # [B, A]
        all_xy = torch.cat([centres, dense_xy], 1)
        all_cell = torch.cat([cell, dense_top], 1)
        all_score = torch.cat([raw.gather(1, cell), dense_score], 1)
        pick = order.unsqueeze(-1)
        return all_xy.gather(1, pick.expand(bsz, a, 2)), all_cell.gather(1, order), all_score.gather(1, order)

    def _sample(self, feats: SceneFeatures, i: int, q: Tensor, centre: Tensor) -> Tensor:
        """Mean of BEV features ``[B, A, D]`` sampled at learned offsets around ``centre`` (metres)."""
        b, a, _ = q.shape
        off = torch.tanh(self.offsets[i](q)).view(b, a, self.cfg.sample_points, 2) * self.cfg.sample_radius
        grid = feats.grid_coords(centre.unsqueeze(2) + off)  # [B, A, S, 2]
        s = F.grid_sample(feats.bev, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return self.sample_proj[i](s.mean(-1).transpose(1, 2))

    def forward(self, feats: SceneFeatures, reader: Optional[tuple[Tensor, Tensor]] = None) -> AgentDecoderOutput:
        """feats: tokens [B, L, D], bev [B, D, h, w] -> boxes per layer (metres) and Q_a [B, A, D].

        reader: optional ``(centres [B, K, 2] metres, valid [B, K] bool)`` of agents a no-learning
        reader found in the input raster (:mod:`uncad.agent_reader`), best first; with
        ``query_init="dense"`` they take the first query slots and the dense peaks fill the rest."""
        cfg = self.cfg
        if feats.tokens.shape[-1] != cfg.dim:
            raise ContractError(f"SceneFeatures.tokens: expected width {cfg.dim} (AgentHeadConfig.dim), got {feats.tokens.shape[-1]}")
        bsz = feats.tokens.shape[0]
        dense = None
        if reader is not None and cfg.query_init != "dense":
            raise ContractError("AgentDecoder.reader: reader proposals need query_init='dense'")
        if cfg.query_init == "dense":
            q, ref_logit, log_size, dense = self._dense_init(feats, reader)
        else:
            q = self.query.weight.unsqueeze(0).expand(bsz, -1, -1)
            ref_logit = self.ref.unsqueeze(0).expand(bsz, -1, -1)
            log_size = self.log_size.expand(bsz, cfg.num_queries, 2)
        layers = []
        for i in range(cfg.layers):
            centre = denormalise_xy(ref_logit.sigmoid(), cfg.roi)
            pos = self.pos_mlp(metric_encoding(centre, cfg.roi, cfg.dim))
            if cfg.mode == "global":
                q = self.blocks[i](q, feats.tokens, query_pos=pos, memory_pos=feats.pos)
            else:
                q = self.self_attn[i](q, pos)
                q = self.sample_norm[i](q + self._sample(feats, i, q, centre))
                q = self.ffn[i](q)
            qn = self.out_norm(q)
            d_xy, yaw, d_size, logits, vel = self.heads[i](qn)
            xy_logit = ref_logit + d_xy
            size = (log_size + d_size).exp()
            boxes = torch.cat([denormalise_xy(xy_logit.sigmoid(), cfg.roi), yaw.unsqueeze(-1), size], dim=-1)
            layers.append(AgentLayerOutput(boxes=boxes, logits=logits, velocity=vel))
            # Refine from detached estimates (deformable-DETR style): each layer learns its own correction.
            ref_logit, log_size = xy_logit.detach(), (log_size + d_size).detach()
        return AgentDecoderOutput(layers=layers, queries=qn, dense=dense)


def map_query_pos(points: Tensor, extent: Extent, dim: int) -> Tensor:
    """Positional embedding ``[B, M, D]`` of map elements: sine encoding of their mean point.

    points [B, M, P, 2] metres. Detached: map geometry guides the heads as a position, the map
    loss alone decides where the elements are.
    """
    return metric_encoding(points.detach().mean(dim=2), extent, dim)


class MotionHead(nn.Module):
    """UGPnP motion prediction: agent self-attention, cross-attention to map queries, K modes.

    forward(agent_q [B, A, D], boxes [B, A, 5], map_q [B, M, D], map_pos [B, M, D], velocity [B, A, 2] or None)
    -> (motion [B, A, K, T, 2] absolute positions in metres, logits [B, A, K], Q_a'' [B, A, D])

    With ``AgentHeadConfig.velocity`` the modes are offsets from ``centre + velocity * t`` (the
    detected velocity, detached: the detection loss alone trains it), and the last trajectory
    layer starts at a tenth of its default scale, so every mode starts near constant velocity.
    """

    def __init__(self, cfg: AgentHeadConfig = AgentHeadConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        self.self_attn = nn.ModuleList(Attention(d, cfg.heads) for _ in range(cfg.motion_layers))
        self.map_attn = nn.ModuleList(Attention(d, cfg.heads) for _ in range(cfg.motion_layers))
        self.ffn = nn.ModuleList(FeedForward(d, cfg.ffn) for _ in range(cfg.motion_layers))
        self.mode_embed = nn.Embedding(cfg.motion_modes, d)
        self.traj = MLP(d, d, cfg.steps * 2, num_layers=3)
        # No bias on the last score layer: a bias shared by all modes cancels in the mode softmax.
        self.score = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 1, bias=False))
        self.norm = nn.LayerNorm(d)
        if cfg.velocity:
            with torch.no_grad():
                self.traj.layers[-1].weight.mul_(0.1)
                self.traj.layers[-1].bias.zero_()

    def forward(
        self, agent_q: Tensor, boxes: Tensor, map_q: Tensor, map_pos: Tensor, velocity: Optional[Tensor] = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        cfg = self.cfg
        if cfg.velocity and velocity is None:
            raise ContractError("MotionHead.forward: AgentHeadConfig.velocity is set, expected the detected velocity [B, A, 2], got None")
        centre = boxes[..., :2].detach()
        pos = metric_encoding(centre, cfg.roi, cfg.dim)
        q = agent_q
        for sa, ca, ffn in zip(self.self_attn, self.map_attn, self.ffn):
            q = sa(q, pos)
            q = ca(q, pos, map_q, map_pos)
            q = ffn(q)
        q = self.norm(q)
        b, a, _ = q.shape
        mq = q.unsqueeze(2) + self.mode_embed.weight  # [B, A, K, D]
        # Per-step displacements, accumulated from the detected centre (detached so the motion
        # loss does not move the detection): positions stay absolute, as AgentPrediction wants.
        steps = self.traj(mq).view(b, a, cfg.motion_modes, cfg.steps, 2).cumsum(dim=3)
        if cfg.zero_mode:  # mode 0: no offset (the extrapolation, or standing still)
            steps = torch.cat([torch.zeros_like(steps[:, :, :1]), steps[:, :, 1:]], dim=2)
        motion = centre[:, :, None, None, :] + steps
        if cfg.velocity:
            t = STEP_SECONDS * torch.arange(1, cfg.steps + 1, device=q.device, dtype=q.dtype)
            motion = motion + velocity.detach()[:, :, None, None, :] * t[:, None]
        return motion, self.score(mq).squeeze(-1), q


__all__ = [
    "AgentHeadConfig",
    "AgentDecoder",
    "AgentDecoderOutput",
    "AgentLayerOutput",
    "DenseAgentOutput",
    "QUERY_INITS",
    "MotionHead",
    "map_query_pos",
    "MODES",
]
