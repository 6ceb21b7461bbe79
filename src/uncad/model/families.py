"""The two planner families of the paper and the switches of its ablation (Table 3).

One :class:`Planner` class wires the pieces; a :class:`PlannerConfig` says which::

    SceneEncoder -> MapDecoder (MUE when mue=True) -> [UncertaintyEncoder when ugpnp=True]
                 -> AgentDecoder -> MotionHead (cross to Q_m' or Q_m) -> PlanHead -> selection

family "vad"          global attention over the dense BEV tokens (map and agents); without
                      UGPnP it plans one trajectory per command (N_e = 1) and does no selection.
family "sparsedrive"  sparse instance queries that sample ``bev`` at their points; multi-modal
                      plans in every setting; its baseline rescored by agent-only CAS.

switches (Table 3): ``mue`` Laplace map head (scale b); ``ugpnp`` motion and planning
cross-attend to the uncertainty-fused Q_m' (else to the deterministic Q_m) and, for VAD, plan
N_e = 6 modes; ``cas`` agent-only collision-aware selection; ``ucas`` full UCAS.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import Tensor, nn

from ..batch import InputBatch, TargetBatch, require_inputs
from ..errors import ConfigError
from ..agent_reader import AgentReaderConfig, read_agents_batch
from ..map_reader import MapReaderConfig, read_maps
from ..predictions import AgentPrediction, ModelOutput
from ..scene import FUTURE_STEPS, HISTORY_STEPS, MAP_POINTS, ROI_X, ROI_Y
from ..select import UCASConfig
from ..selection import SelectionConfig, own_rule, resolve_selection
from .camera import CameraEncoderConfig
from .ego_status import HOLD_RADIUS
from .map_snap import snap_to_raster
from .encoders import RasterBEVEncoder, RasterEncoderConfig
from .layers import ACTIVATIONS, Extent
from .losses import LossConfig, dense_agent_loss, detection_loss, motion_loss, plan_loss
from .map_head import MapDecoder, MapHeadConfig
from .map_loss import MapLossConfig, map_loss
from .motion import SCORE_FUSIONS, AgentDecoder, AgentHeadConfig, MotionHead, fuse_scores, map_query_pos
from .planning import PlanHead, PlanHeadConfig, agent_pos
from .raster_velocity import refine_velocity
from .sensor_gate import keep_confirmed, restore_unclaimed, suppress_contradicted, suppress_duplicates
from .uncertainty import UncertaintyConfig, UncertaintyEncoder

FAMILIES = ("vad", "sparsedrive")
ENCODERS = ("raster", "camera")


# Switches read only in eval mode (post-processing of what the network outputs, never read while
# training): a checkpoint trained without one is the checkpoint trained with it. Each with the
# values it takes (what `uncad.checkpoint.set_eval_switch` accepts).
EVAL_ONLY_SWITCHES = {
    "agent_free_space_gate": (False, True),
    "agent_velocity_from_raster": (False, True),
    "agent_score_fusion": SCORE_FUSIONS,
    "agent_reader_proposals_eval": (False, True),
    "agent_reader_split": (False, True),
    "agent_reader_keep": (False, True),
    "agent_reader_dedup": (False, True),
    "agent_reader_restore": (False, True),
    "map_snap_radius": (0.0, 1.0, 1.5, 2.0),
}


@dataclass(frozen=True)
class PlannerConfig:
    """Everything that defines a planner; serialisable with ``dataclasses.asdict``.

    family                  "vad" or "sparsedrive"
    mue / ugpnp / cas / ucas  ablation switches (module docstring); ugpnp and ucas need mue
    dim / layers / heads / ffn  transformer width, decoder depth, heads, feed-forward width
    map_queries / map_points   M map instance queries x P points
    agent_queries           A agent queries
    motion_modes            K motion modes per agent
    plan_modes              N_e per command; None = the family default (VAD: 6 with UGPnP, 1
                            without; SparseDrive: 6)
    motion_layers / plan_layers  attention rounds of the motion / planning heads
    in_channels             raster channels
    unc_hidden              width of the uncertainty encoder's std MLP
    unc_detach_scale        the uncertainty encoder reads b detached, so the motion and plan losses
                            do not train the b-head through Q_m' (the authors' code does not
                            detach; off = the paper; ``UncertaintyConfig.detach_scale``)
    unc_detach_queries      the same for the map point queries: no motion or plan loss reaches the map
                            decoder through Q_m' (off = the paper; ``UncertaintyConfig.detach_queries``)
    roi                     metres covered by the map/agent heads and the raster
    loss / map_loss         loss weights
    encoder                 "raster" (simulated BEV raster, the CPU path) or "camera" (multi-view
                            images, lift-splat: :class:`uncad.model.camera.CameraBEVEncoder`)
    camera                  the camera encoder's config (required when encoder == "camera")
    map_query_init          "learned" map queries/anchors, "dense" two-stage query selection, or
                            "reader": the first ``map_reader_queries`` queries start from what the
                            no-learning raster reader traces in the input
                            (:class:`uncad.model.map_head.MapHeadConfig`; raster encoder only)
    map_dense_aux           train the map head's dense per-cell head (BEV segmentation) as an
                            auxiliary loss even with learned queries
    map_offset_field        the dense head also regresses, per class, the vector from each BEV cell
                            to the nearest element point (``MapHeadConfig.offset_field``)
    agent_query_init        "learned" agent references or "dense" CenterNet-style proposals
                            (:class:`uncad.model.motion.AgentHeadConfig`)
    agent_proposal_nms / agent_proposal_radius / agent_proposal_radii  how dense proposals are
                            suppressed: "cell" (3x3 heatmap maximum), "centre" (only by a stronger
                            neighbour whose regressed centre is within the radius, metres) or
                            "class" (the same with a radius per class of the stronger cell:
                            vehicle, pedestrian, cyclist, other; ``AgentHeadConfig.proposal_nms``)
    agent_reader_proposals  the first agent queries start on the blobs a no-learning reader finds
                            in the input raster's current occupancy (:mod:`uncad.agent_reader`,
                            never a GT box), each with the features of its cell; the dense peaks
                            that lie on no blob fill the other slots (needs agent_query_init="dense")
    agent_reader_proposals_eval  the same, in eval mode only: training keeps the dense peaks, so a
                            checkpoint trained without it is the checkpoint trained with it
    agent_reader_split      in eval mode, the reader cuts touching boxes apart (at necks and along
                            rows; ``AgentReaderConfig.split``); training keeps the plain blobs
    agent_reader_keep       in eval mode, a detection whose query started on a reader blob and whose
                            centre stayed within 1 m of it is kept: its best class probability is
                            raised to at least 0.55 (:func:`uncad.model.sensor_gate.keep_confirmed`)
    agent_reader_dedup      in eval mode, a detection that no blob confirms but stands within 2 m of
                            one that a blob confirms is suppressed as its duplicate
                            (:func:`uncad.model.sensor_gate.suppress_duplicates`; needs agent_reader_keep)
    agent_reader_restore    in eval mode, a query that started on a reader blob and left it (> 1 m),
                            while no detection of probability >= 0.4 that stays put (confirmed on
                            its own blob, or a dense peak) stands within 1 m of the blob, is moved
                            back onto the blob, where agent_reader_keep keeps it
                            (:func:`uncad.model.sensor_gate.restore_unclaimed`; needs agent_reader_keep)
    motion_zero_mode        motion mode 0 is the constant-velocity extrapolation itself, with no learned
                            offset (``AgentHeadConfig.zero_mode``); ``uncad refit-motion`` turns it on
                            in a trained checkpoint and refits the mode scores alone
    agent_dense_fine        the dense agent proposals come from a map of half the BEV cell size
                            (the final map upsampled and fused with the raster encoder's first
                            stage; ``AgentHeadConfig.dense_fine``): with 2 encoder stages, 1 m
                            cells, so agents 2-4 m apart are proposed apart
    agent_score_fusion      in eval mode, how each detection's class scores fold in its dense
                            proposal's heatmap score: "decoder" (unchanged), "max" or "geomean"
                            (:func:`uncad.model.motion.fuse_scores`; needs agent_query_init="dense")
    agent_free_space_gate   in eval mode, detections that stand on visible, unoccupied pixels of the
                            input raster get their logits lowered by 20 (:mod:`uncad.model.sensor_gate`;
                            raster encoder only): a claim the sensor contradicts reaches no consumer
    agent_velocity_from_raster  in eval mode (with ``agent_velocity``), each detection's velocity is
                            re-read from the input raster's occupancy now and 1.0 s ago by a template
                            match around the head's estimate (:mod:`uncad.model.raster_velocity`;
                            raster encoder only); the motion modes start from it
    agent_velocity          the detection head also estimates each agent's velocity, and the
                            motion modes are offsets from its constant-velocity extrapolation
                            (``AgentHeadConfig.velocity``; velocity losses ``LossConfig.det_vel``)
    encoder_stages          stride-2 stages of the raster encoder: 3 -> 15 x 8 tokens (4 m cells),
                            2 -> 30 x 15 tokens (2 m cells)
    plan_prior              "none" (anchors are absolute trajectories, the paper), "cv" (anchors
                            are offsets from the constant-velocity extrapolation of the ego
                            history) or "ego_mlp" (offsets from an ego-status MLP fitted on the
                            training set, then frozen; :class:`uncad.model.planning.PlanHeadConfig`)
    plan_score_prior        mode scores start at the training-set log-frequency of each anchor
                            being the winner (``PlanHeadConfig.score_prior``)
    map_head_mode           how the map decoder gathers features: None = the family's
                            (:attr:`head_mode`), or "global" / "sampling" (features sampled at the
                            element's points, as MapTR's deformable attention does in VAD)
    plan_hold_radius        metres; in eval mode plan waypoints closer than this to the current pose
                            are output exactly at it (``PlanHeadConfig.hold_radius``,
                            :data:`uncad.model.ego_status.HOLD_RADIUS` the default; 0 = off)
    plan_activation         "relu" or "gelu": the plan head's trajectory and score MLPs
                            (``PlanHeadConfig.activation``; with ReLU the trajectory MLP of every
                            model up to round 7 died, docs/findings.md point 17)
    plan_bev_sample         each plan query also reads the BEV features along its mode's path and
                            beside it (``PlanHeadConfig.bev_sample``): the plans see the lane and
                            the traffic directly, not only through the map and agent queries
    plan_map_geometry       each plan query also reads the lateral distances from its path to the
                            nearest predicted divider and boundary on either side
                            (``PlanHeadConfig.map_geometry``; the predicted map, never the GT)
    plan_ego_skip           the ego history (and command) also reach the plan head's output MLPs
                            directly (:class:`uncad.model.planning.PlanHeadConfig` ``ego_skip``)
    map_b_scale             post-hoc temperature of the Laplace scale per map class (divider,
                            crossing, boundary): in eval mode the *output* b of an element is
                            multiplied by the factor of its top class (training, the NLL and the
                            uncertainty encoder's input are unchanged); ``uncad calibrate`` fits it
                            on training data
    map_snap_radius         in eval mode, each reported divider / boundary point (its element's top
                            class) moves to the centroid of its class's lit raster pixels within
                            this many metres (:mod:`uncad.model.map_snap`), after Q_m' and the
                            heads' map inputs are computed: only the reported map, UCAS, lane
                            keeping and the validation losses see it (as with every eval-only
                            switch); 0 = off
    """

    family: str = "vad"
    mue: bool = False
    ugpnp: bool = False
    cas: bool = False
    ucas: bool = False
    dim: int = 64
    layers: int = 2
    heads: int = 2
    ffn: int = 128
    map_queries: int = 50
    map_points: int = MAP_POINTS
    agent_queries: int = 30
    motion_modes: int = 6
    plan_modes: Optional[int] = None
    motion_layers: int = 1
    plan_layers: int = 1
    steps: int = FUTURE_STEPS
    history_steps: int = HISTORY_STEPS
    in_channels: int = 8
    unc_hidden: int = 64
    unc_detach_scale: bool = False
    unc_detach_queries: bool = False
    roi: Extent = (ROI_X, ROI_Y)
    loss: LossConfig = field(default_factory=LossConfig)
    map_loss: MapLossConfig = field(default_factory=MapLossConfig)
    encoder: str = "raster"
    camera: Optional[CameraEncoderConfig] = None
    map_query_init: str = "learned"
    map_dense_aux: bool = False
    map_offset_field: bool = False
    agent_query_init: str = "learned"
    agent_proposal_nms: str = "cell"
    agent_proposal_radius: float = 1.0
    agent_proposal_radii: tuple = (1.5, 0.5, 1.5, 0.5)
    agent_reader_proposals: bool = False
    agent_reader_proposals_eval: bool = False
    agent_reader_split: bool = False
    agent_reader_keep: bool = False
    agent_reader_dedup: bool = False
    agent_reader_restore: bool = False
    motion_zero_mode: bool = False
    agent_dense_fine: bool = False
    encoder_stages: int = 3
    plan_prior: str = "none"
    map_head_mode: Optional[str] = None
    map_b_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    plan_ego_skip: bool = False
    plan_bev_sample: bool = False
    plan_map_geometry: bool = False
    plan_activation: str = "relu"
    plan_score_prior: bool = False
    agent_velocity: bool = False
    agent_free_space_gate: bool = False
    agent_score_fusion: str = "decoder"
    agent_velocity_from_raster: bool = False
    map_reader_queries: int = 25
    map_snap_radius: float = 0.0
    plan_hold_radius: float = HOLD_RADIUS

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ConfigError(f"PlannerConfig.encoder: expected one of {ENCODERS}, got {self.encoder!r}")
        if self.encoder == "camera" and self.camera is None:
            raise ConfigError("PlannerConfig.camera: expected a CameraEncoderConfig for encoder='camera', got None")
        if self.family not in FAMILIES:
            raise ConfigError(f"PlannerConfig.family: expected one of {FAMILIES}, got {self.family!r}")
        for key in ("unc_detach_scale", "unc_detach_queries"):
            if getattr(self, key) and not self.ugpnp:
                raise ConfigError(f"PlannerConfig.{key}: acts on the uncertainty encoder of UGPnP; expected ugpnp=True, got ugpnp=False")
        if self.ugpnp and not self.mue:
            raise ConfigError("PlannerConfig.ugpnp: expected mue=True (UGPnP is guided by the MUE uncertainty), got mue=False")
        if self.ucas and not self.mue:
            raise ConfigError("PlannerConfig.ucas: expected mue=True (UCAS needs the Laplace scale b), got mue=False")
        if self.cas and self.ucas:
            raise ConfigError("PlannerConfig.cas: expected at most one of cas / ucas, got both")
        sc = self.map_b_scale
        if not (
            isinstance(sc, (tuple, list))
            and len(sc) == 3
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0.25 <= float(v) <= 4.0 for v in sc)
        ):
            raise ConfigError(f"PlannerConfig.map_b_scale: expected 3 numbers in [0.25, 4] (divider, crossing, boundary), got {sc!r}")
        object.__setattr__(self, "map_b_scale", tuple(float(v) for v in sc))
        if self.map_offset_field and not (self.map_dense_aux or self.map_query_init == "dense"):
            raise ConfigError(
                "PlannerConfig.map_offset_field: expected map_dense_aux=True or map_query_init='dense' (the field is a dense-head output)"
            )
        if self.agent_score_fusion not in SCORE_FUSIONS:
            raise ConfigError(f"PlannerConfig.agent_score_fusion: expected one of {SCORE_FUSIONS}, got {self.agent_score_fusion!r}")
        if self.agent_score_fusion != "decoder" and self.agent_query_init != "dense":
            raise ConfigError(
                f"PlannerConfig.agent_score_fusion: {self.agent_score_fusion!r} reads the dense proposals; "
                f"expected agent_query_init='dense', got {self.agent_query_init!r}"
            )
        r = self.map_snap_radius
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not (r == 0 or 0.5 <= r <= 4.0):
            raise ConfigError(f"PlannerConfig.map_snap_radius: expected 0 (off) or metres in [0.5, 4], got {r!r}")
        object.__setattr__(self, "map_snap_radius", float(r))
        if self.map_snap_radius and self.encoder != "raster":
            raise ConfigError(f"PlannerConfig.map_snap_radius: reads the raster; expected encoder='raster', got {self.encoder!r}")
        if self.agent_free_space_gate and self.encoder != "raster":
            raise ConfigError(f"PlannerConfig.agent_free_space_gate: reads the raster; expected encoder='raster', got {self.encoder!r}")
        if self.agent_velocity_from_raster and (self.encoder != "raster" or not self.agent_velocity):
            raise ConfigError(
                "PlannerConfig.agent_velocity_from_raster: refines the velocity head from the raster; "
                f"expected encoder='raster' and agent_velocity=True, got {self.encoder!r} and {self.agent_velocity}"
            )
        self._check_agent_reader()
        if self.agent_dense_fine and (self.encoder != "raster" or self.encoder_stages < 2 or self.agent_query_init != "dense"):
            raise ConfigError(
                "PlannerConfig.agent_dense_fine: reads the raster encoder's first stage; expected encoder='raster', "
                f"encoder_stages >= 2 and agent_query_init='dense', got {self.encoder!r}, {self.encoder_stages}, {self.agent_query_init!r}"
            )
        if self.map_query_init == "reader" and self.encoder != "raster":
            raise ConfigError(f"PlannerConfig.map_query_init: 'reader' reads the raster; expected encoder='raster', got {self.encoder!r}")
        if self.plan_activation not in ACTIVATIONS:
            raise ConfigError(f"PlannerConfig.plan_activation: expected one of {tuple(ACTIVATIONS)}, got {self.plan_activation!r}")
        if self.map_head_mode not in (None, "global", "sampling"):
            raise ConfigError(f"PlannerConfig.map_head_mode: expected None, 'global' or 'sampling', got {self.map_head_mode!r}")
        if self.encoder_stages not in (1, 2, 3, 4):
            raise ConfigError(f"PlannerConfig.encoder_stages: expected 1 .. 4, got {self.encoder_stages!r}")
        if self.plan_modes is not None and self.plan_modes < 1:
            raise ConfigError(f"PlannerConfig.plan_modes: expected None or >= 1, got {self.plan_modes}")
        if tuple(map(tuple, self.map_loss.roi)) != tuple(map(tuple, self.roi)):
            raise ConfigError(f"PlannerConfig.map_loss.roi: expected the planner roi {self.roi}, got {self.map_loss.roi}")

    def _check_agent_reader(self) -> None:
        """The switches acting on the agent reader's blobs need the reader and each other."""
        for key in ("agent_reader_proposals", "agent_reader_proposals_eval"):
            if getattr(self, key) and (self.agent_query_init != "dense" or self.encoder != "raster"):
                raise ConfigError(
                    f"PlannerConfig.{key}: reads the raster's occupancy into the dense proposals; expected "
                    f"agent_query_init='dense' and encoder='raster', got {self.agent_query_init!r} and {self.encoder!r}"
                )
        for key in ("agent_reader_split", "agent_reader_keep", "agent_reader_dedup", "agent_reader_restore"):
            if getattr(self, key) and not (self.agent_reader_proposals or self.agent_reader_proposals_eval):
                raise ConfigError(
                    f"PlannerConfig.{key}: acts on the reader's blobs; expected agent_reader_proposals or "
                    "agent_reader_proposals_eval to be true"
                )
        for key in ("agent_reader_dedup", "agent_reader_restore"):
            if getattr(self, key) and not self.agent_reader_keep:
                raise ConfigError(
                    f"PlannerConfig.{key}: acts on the detections a blob confirms, which must be kept themselves; "
                    "expected agent_reader_keep to be true"
                )

    @property
    def num_plan_modes(self) -> int:
        """N_e after the family default is applied."""
        if self.plan_modes is not None:
            return self.plan_modes
        return 1 if self.family == "vad" and not self.ugpnp else 6

    @property
    def head_mode(self) -> str:
        """How the map and agent decoders gather scene features."""
        return "global" if self.family == "vad" else "sampling"


class Planner(nn.Module):
    """End-to-end planner: ``planner(inputs: InputBatch) -> ModelOutput`` (metres, ego frame).

    out.map    final-layer MapPrediction (scale None without MUE)
    out.agents AgentPrediction, motion [B, A, K, T, 2]
    out.plan   PlanCandidates, traj [B, 3, N_e, T, 2], logits [B, 3, N_e]
    out.aux    {"map_layers": [MapPrediction per layer], "agent_layers": [AgentLayerOutput per layer]}
    """

    selection: SelectionConfig = SelectionConfig()  # the planner's own selection (uncad.selection)

    def __init__(self, config: PlannerConfig, name: str = "") -> None:
        super().__init__()
        c = config
        self.config, self.name, self.family = c, name or f"{c.family}_custom", c.family
        mode = c.head_mode
        if c.encoder == "camera":
            from .camera import CameraBEVEncoder

            self.encoder = CameraBEVEncoder(c.camera, dim=c.dim, roi=c.roi)
        else:
            self.encoder = RasterBEVEncoder(
                RasterEncoderConfig(in_channels=c.in_channels, dim=c.dim, stages=c.encoder_stages, roi=c.roi, groups=min(8, c.dim // 4))
            )
        self.map_head = MapDecoder(
            MapHeadConfig(
                num_queries=c.map_queries,
                num_points=c.map_points,
                dim=c.dim,
                layers=c.layers,
                heads=c.heads,
                ffn=c.ffn,
                laplace=c.mue,
                mode=c.map_head_mode or mode,
                roi=c.roi,
                query_init=c.map_query_init,
                dense_aux=c.map_dense_aux,
                reader_queries=c.map_reader_queries,
                offset_field=c.map_offset_field,
            )
        )
        self.uncertainty = (
            UncertaintyEncoder(
                UncertaintyConfig(dim=c.dim, hidden=c.unc_hidden, detach_scale=c.unc_detach_scale, detach_queries=c.unc_detach_queries)
            )
            if c.ugpnp
            else None
        )
        agent_cfg = AgentHeadConfig(
            num_queries=c.agent_queries,
            dim=c.dim,
            layers=c.layers,
            heads=c.heads,
            ffn=c.ffn,
            mode=mode,
            roi=c.roi,
            motion_modes=c.motion_modes,
            motion_layers=c.motion_layers,
            steps=c.steps,
            query_init=c.agent_query_init,
            velocity=c.agent_velocity,
            proposal_nms=c.agent_proposal_nms,
            proposal_radius=c.agent_proposal_radius,
            proposal_radii=tuple(c.agent_proposal_radii),
            dense_fine=c.agent_dense_fine,
            fine_dim=c.dim // 2,
            zero_mode=c.motion_zero_mode,
        )
        self.agent_head = AgentDecoder(agent_cfg)
        self.motion_head = MotionHead(agent_cfg)
        self.plan_head = PlanHead(
            PlanHeadConfig(
                dim=c.dim,
                layers=c.plan_layers,
                heads=c.heads,
                ffn=c.ffn,
                modes=c.num_plan_modes,
                steps=c.steps,
                history_steps=c.history_steps,
                roi=c.roi,
                prior=c.plan_prior,
                ego_skip=c.plan_ego_skip,
                score_prior=c.plan_score_prior,
                bev_sample=c.plan_bev_sample,
                activation=c.plan_activation,
                map_geometry=c.plan_map_geometry,
                hold_radius=c.plan_hold_radius,
            )
        )

    def forward(self, inputs: InputBatch) -> ModelOutput:
        inputs = require_inputs(inputs, f"{type(self).__name__}.forward")
        c = self.config
        feats = self.encoder(inputs)
        maps = self.map_head(feats, self._reader_proposals(inputs) if c.map_query_init == "reader" else None)
        map_pred = maps.final
        if self.uncertainty is not None:
            q_point = maps.point_queries if maps.point_queries is not None else maps.queries
            map_q = self.uncertainty(q_point, map_pred)  # Q_m'
        else:
            map_q = maps.queries  # Q_m: the deterministic guidance of the ablation
        if any(v != 1.0 for v in c.map_b_scale) and not self.training and map_pred.scale is not None:
            # post-hoc calibration of the reported b by each element's top class (after Q_m' was computed from the raw b)
            factor = map_pred.scale.new_tensor(c.map_b_scale)[map_pred.logits.argmax(-1)]  # [B, M]
            map_pred = dataclasses.replace(map_pred, scale=map_pred.scale * factor[..., None, None])
        map_pos = map_query_pos(map_pred.points, c.roi, c.dim)
        head_map = map_pred  # what the plan head reads: the points it was trained on
        if c.map_snap_radius and not self.training:
            snapped = snap_to_raster(map_pred.points, map_pred.logits.argmax(-1), inputs.raster, c.map_snap_radius)
            map_pred = dataclasses.replace(map_pred, points=snapped)
        use_reader = c.agent_reader_proposals or (c.agent_reader_proposals_eval and not self.training)
        reader = self._agent_reader_proposals(inputs) if use_reader else None
        det = self.agent_head(feats, reader)
        boxes, logits, velocity = det.final.boxes, det.final.logits, det.final.velocity
        if c.agent_score_fusion != "decoder" and not self.training and det.dense is not None:
            logits = fuse_scores(logits, det.dense.proposal_logits, c.agent_score_fusion)
        if c.agent_reader_restore and not self.training and reader is not None:
            boxes = restore_unclaimed(boxes, logits, *reader)
        if c.agent_reader_keep and not self.training and reader is not None:
            logits = keep_confirmed(logits, boxes, *reader)
        if c.agent_reader_dedup and not self.training and reader is not None:
            logits = suppress_duplicates(logits, boxes, *reader)
        if c.agent_free_space_gate and not self.training:
            logits = suppress_contradicted(logits, inputs.raster, boxes)
        if c.agent_velocity_from_raster and not self.training and velocity is not None:
            velocity, _ = refine_velocity(inputs.raster, boxes, velocity)
        motion, motion_logits, agent_q = self.motion_head(det.queries, boxes, map_q, map_pos, velocity)
        plan = self.plan_head(inputs.ego_history, agent_q, agent_pos(boxes, c.roi, c.dim), map_q, map_pos, bev=feats, map_pred=head_map)
        agents = AgentPrediction(boxes=boxes, logits=logits, motion=motion, motion_logits=motion_logits, velocity=velocity)
        return ModelOutput(
            map=map_pred,
            agents=agents,
            plan=plan,
            aux={"map_layers": maps.layers, "map_dense": maps.dense, "agent_layers": det.layers, "agent_dense": det.dense},
        )

    def _reader_proposals(self, inputs: InputBatch) -> tuple[Tensor, Tensor]:
        """Map elements the no-learning reader traces in the input raster (never the GT map):
        points [B, R, P, 2] metres and class scores [B, R, 3], best first."""
        cfg = MapReaderConfig(max_elements=self.map_head.cfg.reader_queries, points=self.map_head.cfg.num_points)
        pts, scores = read_maps(inputs.raster.detach().float().cpu().numpy(), cfg)
        dev = inputs.raster.device
        return torch.from_numpy(pts).to(dev), torch.from_numpy(scores).to(dev)

    def _agent_reader_proposals(self, inputs: InputBatch) -> tuple[Tensor, Tensor]:
        """Agents the no-learning reader finds in the input raster's occupancy (never the GT
        boxes): centres [B, A, 2] metres and valid [B, A], largest first; touching boxes cut
        apart in eval mode with ``agent_reader_split``, plain blobs otherwise."""
        split = self.config.agent_reader_split and not self.training
        xy, _, valid = read_agents_batch(
            inputs.raster.detach().float().cpu().numpy(), AgentReaderConfig(max_agents=self.agent_head.cfg.num_queries, split=split)
        )
        dev = inputs.raster.device
        return torch.from_numpy(xy).to(dev), torch.from_numpy(valid).to(dev)

    def loss(self, out: ModelOutput, targets: TargetBatch) -> dict[str, Tensor]:
        """All loss terms (weighted scalars) and their sum ``"total"``."""
        if not isinstance(targets, TargetBatch):
            raise TypeError(f"{type(self).__name__}.loss: expected a TargetBatch, got {type(targets).__name__}")
        c = self.config
        terms = dict(map_loss(out.aux["map_layers"], targets, c.map_loss, dense=out.aux.get("map_dense")))
        total = terms["map_total"]
        match = None
        for layer in out.aux["agent_layers"]:
            det, match = detection_loss(layer.boxes, layer.logits, targets, c.roi, c.loss, layer.velocity)
            for k, v in det.items():
                terms[k] = terms.get(k, 0.0) + v
        dense_det = out.aux.get("agent_dense")
        if dense_det is not None:
            d = dense_agent_loss(
                dense_det, targets, c.roi, self.agent_head.cfg.heatmap_sigma, vel_beta=c.loss.vel_beta, box_radius=c.loss.dense_box_radius
            )
            terms["det_dense_cls"], terms["det_dense_box"] = c.loss.dense_det_cls * d["cls"], c.loss.dense_det_box * d["box"]
            total = total + terms["det_dense_cls"] + terms["det_dense_box"]
            if "vel" in d:
                terms["det_dense_vel"] = c.loss.dense_det_vel * d["vel"]
                total = total + terms["det_dense_vel"]
        if "det_vel" in terms:
            total = total + terms["det_vel"]
        terms.update(motion_loss(out.agents, match, targets, c.loss))
        terms.update(plan_loss(out.plan, out.map, out.agents, targets, c.loss))
        for k in (
            "det_cls",
            "det_box",
            "motion_reg",
            "motion_cls",
            "plan_reg",
            "plan_cls",
            "plan_boundary",
            "plan_collision",
            "plan_direction",
        ):
            total = total + terms[k]
        terms["total"] = total
        return terms

    def selection_config(self) -> UCASConfig:
        """The :class:`uncad.select.UCASConfig` the switches ask for (all checks off = argmax),
        changed by :attr:`selection` (set it with :func:`uncad.selection.apply_selection`)."""
        return resolve_selection(self.family, own_rule(self.config), self.selection)

    @torch.no_grad()
    def select(self, out: ModelOutput, command: Tensor):
        """One trajectory per sample for ``command [B]``: UCAS, CAS or the top-scored plan.

        Returns :class:`uncad.select.Selection` (``traj [B, T, 2]`` plus per-candidate terms).
        """
        from ..select import select_plan

        return select_plan(out.plan, command, out.map, out.agents, self.selection_config())

    def set_anchors(self, anchors) -> None:
        """Planning anchors ``[3, N_e, T, 2]`` metres (array/tensor, or a path from ``uncad anchors``)."""
        if isinstance(anchors, (str, bytes)) or hasattr(anchors, "__fspath__"):
            from .anchors import load_anchors

            anchors = load_anchors(anchors)
        self.plan_head.set_anchors(anchors)


__all__ = ["FAMILIES", "ENCODERS", "EVAL_ONLY_SWITCHES", "PlannerConfig", "Planner"]
