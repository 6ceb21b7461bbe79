"""MUE map decoder: vectorised map elements with per-point Laplace uncertainty (UncAD §3.2).

M instance queries, each decoded into P points from ``instance query + point embedding`` (no
attention over M x P point queries: 3-10x cheaper on CPU, DESIGN.md §10). Every decoder layer
refines the points in logit space (``mu = sigmoid(logit(ref) + delta)``, normalised ROI units)
and, with ``laplace=True``, predicts a Laplace scale per coordinate
``b = clamp(softplus(h), b_min, b_max)``. Outputs are converted to metres in the ego frame.

Two ways to gather scene features, one per model family:

``mode="global"``   (VAD)        instance queries cross-attend to all BEV tokens.
``mode="sampling"`` (SparseDrive) each instance samples ``feats.bev`` with ``F.grid_sample`` at
                                 its current points, pools them into the instance query and adds
                                 the per-point samples to the point features.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import ConfigError, ContractError
from ..predictions import MapPrediction
from ..scene import MAP_POINTS, ROI_X, ROI_Y
from .encoders import SceneFeatures
from .laplace import inverse_softplus, laplace_scale
from .layers import MLP, DecoderLayer, Extent, denormalise_xy, inverse_sigmoid, normalise_xy

MODES = ("global", "sampling")
QUERY_INITS = ("learned", "dense", "reader")


@dataclass(frozen=True)
class MapHeadConfig:
    """MUE map decoder configuration (defaults = paper size).

    num_queries  M map instance queries
    num_points   P points per element (must equal the targets' N_p)
    dim / layers / heads / ffn   transformer width, depth, heads, feed-forward width
    num_classes  map classes (MapClass order)
    laplace      predict a Laplace scale b per coordinate (False = deterministic baseline)
    mode         "global" (cross-attention to BEV tokens) or "sampling" (grid_sample at points)
    roi          ((xmin, xmax), (ymin, ymax)) metres the normalised coordinates span
    b_min, b_max clamp range of b in normalised ROI units
    b_init       initial b (normalised units): a moderate value keeps early NLL gradients on the
                 means useful instead of flattening them under a huge default scale
    dropout      attention/FFN dropout; keep 0 on CPU (any dropout selects a ~3x slower kernel)
    query_init   "learned": M learned queries start from M learned anchor polylines (MapTR, VAD);
                 "dense": a 1x1 dense head on the BEV map scores every cell per class and
                 regresses a polyline from it; the M best cells give the initial polylines and,
                 through their features, the query content (two-stage query selection as in
                 Deformable DETR). Starts every query from the input instead of a data prior.
                 "reader": the first ``reader_queries`` queries start from the elements that the
                 no-learning raster reader (:mod:`uncad.map_reader`) traces in the input
                 (``proposals`` of :meth:`MapDecoder.forward`), their content from the reader's
                 class scores; the others, and the slots the reader leaves empty, keep their
                 learned anchors. The head then learns to correct, reclassify, complete and
                 reject what a hand-written pipeline reads, instead of finding every line from a
                 fixed prior (classical proposals, learned refinement).
    reader_queries  with ``query_init="reader"``: how many of the M queries take reader proposals
    dense_aux    build the dense per-cell head (BEV segmentation + per-cell polyline) and train
                 it as an auxiliary loss even with learned queries: a dense, per-pixel signal
                 that teaches the encoder where map elements are far sooner than set matching
    offset_field with the dense head, also regress per class the vector from each cell to the
                 nearest element point (within ``field_range`` metres): the BEV features then
                 encode where the nearest line is, which is exactly what a point sampling them
                 needs to move onto it
    field_range  metres; cells farther than this from every element of a class are not trained
    """

    num_queries: int = 100
    num_points: int = MAP_POINTS
    dim: int = 256
    layers: int = 6
    heads: int = 8
    ffn: int = 512
    num_classes: int = 3
    laplace: bool = True
    mode: str = "global"
    roi: Extent = (ROI_X, ROI_Y)
    b_min: float = 1e-5
    b_max: float = 10.0
    b_init: float = 0.02
    dropout: float = 0.0
    query_init: str = "learned"
    reader_queries: int = 25
    dense_aux: bool = False
    offset_field: bool = False
    field_range: float = 6.0

    @property
    def has_dense(self) -> bool:
        """Whether the dense per-cell head exists (for query selection or as an auxiliary loss)."""
        return self.query_init == "dense" or self.dense_aux

    def __post_init__(self) -> None:
        if self.query_init not in QUERY_INITS:
            raise ConfigError(f"MapHeadConfig.query_init: expected one of {QUERY_INITS}, got {self.query_init!r}")
        if self.query_init == "reader" and not 1 <= self.reader_queries <= self.num_queries:
            raise ConfigError(f"MapHeadConfig.reader_queries: expected 1 .. num_queries ({self.num_queries}), got {self.reader_queries}")
        if self.mode not in MODES:
            raise ConfigError(f"MapHeadConfig.mode: expected one of {MODES}, got {self.mode!r}")
        for name in ("num_queries", "num_points", "dim", "layers", "heads", "ffn", "num_classes"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"MapHeadConfig.{name}: expected >= 1, got {getattr(self, name)}")
        if self.num_points < 2:
            raise ConfigError(f"MapHeadConfig.num_points: expected >= 2, got {self.num_points}")
        if self.dim % self.heads or self.dim % 4:
            raise ConfigError(f"MapHeadConfig.dim: expected a multiple of heads ({self.heads}) and of 4, got {self.dim}")
        if not (0 < self.b_min < self.b_init < self.b_max):
            raise ConfigError(f"MapHeadConfig.b_init: expected b_min < b_init < b_max, got {self.b_min}, {self.b_init}, {self.b_max}")
        (x0, x1), (y0, y1) = self.roi
        if not (x1 > x0 and y1 > y0):
            raise ConfigError(f"MapHeadConfig.roi: expected ((xmin, xmax), (ymin, ymax)) with max > min, got {self.roi}")


@dataclass(frozen=True)
class MapDecoderOutput:
    """What the map decoder returns.

    layers        one :class:`MapPrediction` per decoder layer (metres, ego frame); last = final
    queries       [B, M, D] instance map queries Q_m after the last layer
    point_queries [B, M, P, D] per-point map queries of the last layer: ``Q_m + e_k`` (point
                  embedding), plus the sampled BEV feature in sampling mode
    """

    layers: list
    queries: Tensor
    point_queries: Optional[Tensor]
    dense: Optional["DenseMapOutput"] = None

    @property
    def final(self) -> MapPrediction:
        return self.layers[-1]


@dataclass(frozen=True)
class DenseMapOutput:
    """Per-BEV-cell predictions of ``query_init="dense"`` (trained by :func:`uncad.model.map_loss.dense_map_loss`).

    logits  [B, C, L] class logits per cell (L = h*w cells, row-major as ``SceneFeatures.tokens``)
    points  [B, L, P, 2] polyline per cell, metres, ego frame
    centres [L, 2] cell centres, metres
    cell    (dx, dy) cell size, metres
    field   [B, C, L, 2] or None: per class, the vector (metres) from each cell centre to the
            nearest point of an element of that class (``MapHeadConfig.offset_field``)
    """

    logits: Tensor
    points: Tensor
    centres: Tensor
    cell: tuple
    field: Optional[Tensor] = None


class _PointHead(nn.Module):
    """Per-point regression (mean-logit offsets, optional scale pre-activations) + class head.

    The hidden layer of point ``k`` of element ``m`` is ``ReLU(W_q q_m + W_p e_k + s_mk)``
    (instance query, point embedding, optional sampled BEV feature). Projecting ``q`` and ``e``
    before broadcasting costs O((M + P) D^2) instead of O(M P D^2): the per-point work is
    only additions and the 2- or 4-wide output layers.
    """

    def __init__(self, cfg: MapHeadConfig) -> None:
        super().__init__()
        d = cfg.dim
        self.inst = nn.Linear(d, d)
        self.point = nn.Linear(d, d, bias=False)
        self.mean = nn.Linear(d, 2)
        # The b-head: two outputs per point on the shared hidden layer, 2 (D + 1) parameters per
        # decoder layer; nearly all of MUE's parameter overhead is the uncertainty encoder.
        self.scale = nn.Linear(d, 2) if cfg.laplace else None
        if self.scale is not None:
            nn.init.zeros_(self.scale.weight)
            nn.init.constant_(self.scale.bias, inverse_softplus(cfg.b_init))
        # Small first offsets: each element starts as (nearly) its straight anchor polyline.
        with torch.no_grad():
            self.mean.weight.mul_(0.1)
        nn.init.zeros_(self.mean.bias)
        self.cls = nn.Linear(d, cfg.num_classes)

    def forward(self, queries: Tensor, point_embed: Tensor, sampled: Optional[Tensor]) -> tuple[Tensor, Optional[Tensor], Tensor]:
        """queries [B, M, D], point_embed [P, D], sampled [B, M, P, D] or None ->
        (mean offsets [B, M, P, 2], scale pre-activations [B, M, P, 2] or None, logits [B, M, C])."""
        h = self.inst(queries).unsqueeze(2) + self.point(point_embed)
        if sampled is not None:
            h = h + sampled
        h = F.relu(h)
        if self.scale is None:
            return self.mean(h), None, self.cls(queries)
        # One matmul for both outputs: at M * P rows the per-call overhead dominates.
        out = F.linear(h, torch.cat([self.mean.weight, self.scale.weight]), torch.cat([self.mean.bias, self.scale.bias]))
        return out[..., :2], out[..., 2:], self.cls(queries)


def _segment_anchors(m: int, p: int) -> Tensor:
    """Initial points ``[m, p, 2]`` (normalised): straight segments at random places and headings.

    Map elements are mostly smooth lines, so a straight anchor is a better start than scattered
    points; anchors stay inside ``[0.05, 0.95]`` where the sigmoid is far from saturation (a
    point that starts saturated at the ROI edge barely moves).
    """
    centre = 0.15 + 0.7 * torch.rand(m, 1, 2)
    heading = torch.rand(m, 1) * math.pi
    half = 0.1 + 0.2 * torch.rand(m, 1)
    t = torch.linspace(-1.0, 1.0, p).unsqueeze(0)  # [1, p]
    offset = torch.stack([heading.cos(), heading.sin()], dim=-1) * (half * t).unsqueeze(-1)
    return (centre + offset).clamp(0.05, 0.95)


class MapDecoder(nn.Module):
    """MUE map decoder: ``SceneFeatures -> MapDecoderOutput`` (see the module docstring)."""

    def __init__(self, cfg: MapHeadConfig = MapHeadConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        d, m, p = cfg.dim, cfg.num_queries, cfg.num_points
        self.query = nn.Embedding(m, d)
        self.point_embed = nn.Embedding(p, d)
        # Learned initial polylines (query_init="learned" only; the dense init regresses them per input).
        self.anchors = nn.Parameter(inverse_sigmoid(_segment_anchors(m, p))) if cfg.query_init in ("learned", "reader") else None
        self.reader_proj = nn.Linear(cfg.num_classes, d) if cfg.query_init == "reader" else None
        self.pos_mlp = MLP(2 * p, d, d, num_layers=2)
        sampling = cfg.mode == "sampling"
        blocks = (DecoderLayer(d, cfg.heads, cfg.ffn, cfg.dropout, cross_attn=not sampling) for _ in range(cfg.layers))
        self.blocks = nn.ModuleList(blocks)
        if sampling:
            # Sampling mode gathers its features itself. The projection is a 1x1 convolution on
            # the BEV map before sampling (bilinear sampling is linear, so this equals projecting
            # every sampled point, up to the bias at the map edge, at h*w instead of M*P positions).
            self.sample_proj = nn.ModuleList(nn.Conv2d(d, d, 1) for _ in range(cfg.layers))
            self.sample_norm = nn.ModuleList(nn.LayerNorm(d) for _ in range(cfg.layers))
        self.heads = nn.ModuleList(_PointHead(cfg) for _ in range(cfg.layers))
        self.out_norm = nn.LayerNorm(d)
        if cfg.has_dense:
            self.dense_cls = nn.Conv2d(d, cfg.num_classes, 1)
            self.dense_reg = nn.Conv2d(d, 2 * p, 1)
            self.dense_field = nn.Conv2d(d, 2 * cfg.num_classes, 1) if cfg.offset_field else None
            self.dense_proj = nn.Linear(d, d)
            nn.init.constant_(self.dense_cls.bias, -math.log(99.0))  # focal-loss prior p = 0.01
            with torch.no_grad():
                # Every cell starts as a short straight segment along x through its centre.
                self.dense_reg.weight.mul_(0.01)
                t = torch.linspace(-1.0, 1.0, p) * 0.08
                self.dense_reg.bias.copy_(torch.stack([t, torch.zeros(p)], -1).flatten())

    def _dense_init(self, feats: SceneFeatures) -> tuple[Tensor, Tensor, DenseMapOutput]:
        """Two-stage query selection: (queries [B, M, D], reference logits [B, M, P, 2], dense output)."""
        cfg = self.cfg
        bev = feats.bev
        bsz, _, h, w = bev.shape
        m, p = cfg.num_queries, cfg.num_points
        if h * w < m:
            raise ContractError(f"SceneFeatures.bev: query_init='dense' needs at least num_queries={m} cells, got {h}x{w}")
        logits = self.dense_cls(bev).flatten(2)  # [B, C, L]
        offsets = self.dense_reg(bev).flatten(2).transpose(1, 2).reshape(bsz, h * w, p, 2)  # normalised units
        centres = feats.cell_centers().reshape(h * w, 2)
        centres_n = normalise_xy(centres, cfg.roi)
        points_n = centres_n.view(1, h * w, 1, 2) + offsets
        top = logits.detach().amax(1).topk(m, dim=1).indices  # [B, M] best cells
        ref = points_n.detach().gather(1, top.view(bsz, m, 1, 1).expand(bsz, m, p, 2))
        tok = feats.tokens.gather(1, top.unsqueeze(-1).expand(bsz, m, feats.tokens.shape[-1]))
        q = self.query.weight.unsqueeze(0) + self.dense_proj(tok)
        (x0, x1), (y0, y1) = feats.bev_extent
        field = None
        if self.dense_field is not None:  # [B, C, L, 2] metres
            field = self.dense_field(bev).flatten(2).view(bsz, cfg.num_classes, 2, h * w).transpose(2, 3) * cfg.field_range
        dense = DenseMapOutput(
            logits=logits, points=denormalise_xy(points_n, cfg.roi), centres=centres, cell=((x1 - x0) / h, (y1 - y0) / w), field=field
        )
        return q, inverse_sigmoid(ref.clamp(0.0, 1.0), eps=1e-3), dense

    def _query_pos(self, ref_n: Tensor) -> Tensor:
        """Positional embedding ``[B, M, D]`` of the current points (``ref_n`` [B, M, P, 2] in [0, 1]).

        An MLP on the 2P centred coordinates sees the element's shape and place at once, and is
        far cheaper than sine-encoding each of the M x P points and pooling.
        """
        return self.pos_mlp((ref_n - 0.5).flatten(2))

    def _sample(self, bev: Tensor, feats: SceneFeatures, ref_n: Tensor) -> tuple[Tensor, Tensor]:
        """Features of ``bev [B, D, h, w]`` bilinearly sampled at the points (zero outside the
        map): per point ``[B, M, P, D]`` and max-pooled per element ``[B, M, D]``."""
        grid = feats.grid_coords(denormalise_xy(ref_n, self.cfg.roi))  # [B, M, P, 2]
        out = F.grid_sample(bev, grid, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B, D, M, P]
        # Pool and transpose in grid_sample's layout, where P is the contiguous axis.
        return out.permute(0, 2, 3, 1).contiguous(), out.amax(dim=-1).transpose(1, 2)

    def _reader_init(self, q: Tensor, ref_logit: Tensor, proposals: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        """Put reader proposals (points [B, R', P, 2] metres, class scores [B, R', C], best first,
        score 0 = empty slot) into the first ``reader_queries`` queries."""
        cfg = self.cfg
        points, scores = proposals
        r = min(cfg.reader_queries, points.shape[1])
        if points.shape[2:] != (cfg.num_points, 2) or scores.shape[-1] != cfg.num_classes or points.shape[0] != q.shape[0]:
            raise ContractError(
                f"MapDecoder proposals: expected points [B, R, {cfg.num_points}, 2] and scores [B, R, {cfg.num_classes}], "
                f"got {tuple(points.shape)} and {tuple(scores.shape)}"
            )
        points, scores = points[:, :r].to(q.dtype), scores[:, :r].to(q.dtype)
        used = (scores.amax(-1) > 0)[..., None]  # [B, r, 1]
        prop_logit = inverse_sigmoid(normalise_xy(points, cfg.roi).clamp(0.01, 0.99), eps=1e-3)
        ref_logit = torch.cat([torch.where(used[..., None], prop_logit, ref_logit[:, :r]), ref_logit[:, r:]], 1)
        q = torch.cat([q[:, :r] + self.reader_proj(scores) * used, q[:, r:]], 1)
        return q, ref_logit

    def forward(self, feats: SceneFeatures, proposals: Optional[tuple[Tensor, Tensor]] = None) -> MapDecoderOutput:
        """feats: tokens [B, L, D], bev [B, D, h, w]; ``proposals`` (points [B, R, P, 2] metres,
        scores [B, R, C]) with ``query_init="reader"``. Returns per-layer predictions in metres."""
        cfg = self.cfg
        if feats.tokens.shape[-1] != cfg.dim:
            raise ContractError(f"SceneFeatures.tokens: expected width {cfg.dim} (MapHeadConfig.dim), got {feats.tokens.shape[-1]}")
        bsz = feats.tokens.shape[0]
        dense = None
        if cfg.has_dense:
            q, ref_logit, dense = self._dense_init(feats)
        if cfg.query_init != "dense":
            q = self.query.weight.unsqueeze(0).expand(bsz, -1, -1)
            ref_logit = self.anchors.unsqueeze(0).expand(bsz, -1, -1, -1)
        if cfg.query_init == "reader":
            if proposals is None:
                raise ContractError("MapDecoder.forward: query_init='reader' needs proposals (points, scores) from uncad.map_reader")
            q, ref_logit = self._reader_init(q, ref_logit, proposals)
        (x0, x1), (y0, y1) = cfg.roi
        size = q.new_tensor([x1 - x0, y1 - y0])
        layers = []
        for i, block in enumerate(self.blocks):
            ref_n = ref_logit.sigmoid()
            pos = self._query_pos(ref_n)
            sampled = None
            if cfg.mode == "global":
                q = block(q, feats.tokens, query_pos=pos, memory_pos=feats.pos)
            else:
                sampled, pooled = self._sample(self.sample_proj[i](feats.bev), feats, ref_n)
                q = self.sample_norm[i](q + pooled)
                q = block(q, None, query_pos=pos)
            qn = self.out_norm(q)
            delta, h, logits = self.heads[i](qn, self.point_embed.weight, sampled)
            mu_logit = ref_logit + delta
            mu_n = mu_logit.sigmoid()
            scale = laplace_scale(h, cfg.b_min, cfg.b_max) * size if h is not None else None
            layers.append(MapPrediction(points=denormalise_xy(mu_n, cfg.roi), logits=logits, scale=scale))
            # Refine from the detached estimate, as deformable-DETR box refinement does, so each
            # layer learns its own correction instead of back-propagating through all of them.
            ref_logit = mu_logit.detach()
        point_queries = qn.unsqueeze(2) + self.point_embed.weight
        if sampled is not None:
            point_queries = point_queries + sampled
        return MapDecoderOutput(layers=layers, queries=qn, point_queries=point_queries, dense=dense)


__all__ = ["MapHeadConfig", "MapDecoder", "MapDecoderOutput", "DenseMapOutput", "MODES", "QUERY_INITS"]
