"""Free-space gate: detections that the sensor raster contradicts are suppressed (eval only).

A detection is *contradicted* when the raster sees the place where it stands, and sees nothing
there: the visibility channel is 1 at its centre (in range, not in an occlusion shadow) and
none of the three agent-occupancy channels (now, 0.5 s and 1.0 s ago) is above ``occupancy``
anywhere within ``radius`` metres of it (a square window of pixels). A real agent shows in the
occupancy of at least one of those frames; an agent hidden in a shadow is not contradicted,
because the sensor cannot see it; only a claim about visible free space is.

Why (docs/findings.md, "Agent velocity and ghosts"): on real-train, half of the detections that
vetoed the SparseDrive baseline's top plan stood more than 2 m from every GT agent, 87 % of
them on pixels without occupancy and 81 % in visible space. The gate reads only the model's
own input (the raster the encoder saw), never ground truth. It is a post-processing of the
detector, like non-maximum suppression; it lowers the logits of contradicted detections by
``SUPPRESS`` so every consumer (UCAS's agent check, the detection metrics, the figures) sees
the same set.

Its counterpart, :func:`keep_confirmed` (``PlannerConfig.agent_reader_keep``, eval only): a
detection whose query started on a blob of the no-learning agent reader
(:mod:`uncad.agent_reader`) and whose decoded centre stayed within ``radius`` of that blob is
one the sensor confirms, and it is kept: its best class probability is raised to at least
``KEEP_FLOOR`` (above both families' agent score thresholds). Why (docs/findings.md point 21):
on real-val the shipped decoders dropped 105 visible agents the reader found (77 of them
"other" objects such as cones) while finding 45 it missed. And :func:`suppress_duplicates`
(``PlannerConfig.agent_reader_dedup``, eval only): an unconfirmed detection within
``DEDUP_RADIUS`` of a confirmed one is suppressed as its duplicate (on real-train F1 +0.003 to
+0.017 in the five checkpoints, precision +3.5 to +6.3 points, recall −1.3 to −2.2).
And :func:`restore_unclaimed` (``PlannerConfig.agent_reader_restore``, eval only): a query that
started on a blob and whose decoded centre left it, while no detection of probability
``>= CLAIM_SCORE`` that stays put (confirmed on its own blob, or a dense peak) stands within
``radius`` of the blob, goes back onto the blob (its centre only; yaw, size and class as
decoded), so the blob keeps a detection (docs/findings.md point 26: many visible agents the
decoders missed on real-train were small objects drawn whole in the raster with no detection
within 2 m, consistent with a query that drifted onto a neighbour and was suppressed as its
duplicate).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..errors import ContractError
from ..sim.perception import AGENT_CHANNEL_SECONDS, Channel, PerceptionConfig

SUPPRESS = 20.0  # logit units subtracted from every class of a contradicted detection
KEEP_FLOOR = 0.55  # best class probability of a confirmed detection: above > 0.4 (VAD) and >= 0.5 (SparseDrive)
DEDUP_RADIUS = 2.0  # metres: an unconfirmed detection this close to a confirmed one is its duplicate
CLAIM_SCORE = 0.4  # best class probability of a detection that accounts for a blob it stands on (the lower family threshold)


def contradicted(raster: torch.Tensor, boxes: torch.Tensor, radius: float = 1.0, occupancy: float = 0.5) -> torch.Tensor:
    """``[B, A]`` bool: detections ``boxes [B, A, 5]`` (ego frame, metres) that stand on visible,
    unoccupied raster pixels ``raster [B, C, H, W]`` (the simulated sensor's layout,
    :class:`uncad.sim.perception.Channel`). Centres outside the raster are never contradicted."""
    if raster.ndim != 4 or raster.shape[1] <= int(Channel.VISIBILITY):
        raise ContractError(f"contradicted.raster: expected [B, C > {int(Channel.VISIBILITY)}, H, W], got {tuple(raster.shape)}")
    if boxes.ndim != 3 or boxes.shape[-1] != 5 or boxes.shape[0] != raster.shape[0]:
        raise ContractError(f"contradicted.boxes: expected [B={raster.shape[0]}, A, 5], got {tuple(boxes.shape)}")
    cfg = PerceptionConfig()
    b, _, h, w = raster.shape
    if (h, w) != cfg.shape[1:]:
        raise ContractError(f"contradicted.raster: expected the simulated sensor's {cfg.shape[1:]} pixels, got {(h, w)}")
    occ_channels = [int(c) for c, _ in AGENT_CHANNEL_SECONDS]
    occ = (raster[:, occ_channels].float() > occupancy).any(1, keepdim=True).float()  # [B, 1, H, W]
    k = max(int(round(radius / cfg.resolution)), 0)
    if k:
        occ = F.max_pool2d(occ, 2 * k + 1, stride=1, padding=k)
    row = torch.floor((cfg.roi_x[1] - boxes[..., 0]) / cfg.resolution).long()  # pixel holding the centre
    col = torch.floor((cfg.roi_y[1] - boxes[..., 1]) / cfg.resolution).long()
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    flat = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).view(b, -1)
    seen = raster[:, int(Channel.VISIBILITY)].float().reshape(b, -1).gather(1, flat) > 0.5
    occupied = occ.reshape(b, -1).gather(1, flat) > 0.5
    return inside & seen & ~occupied


def suppress_contradicted(logits: torch.Tensor, raster: torch.Tensor, boxes: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """``logits [B, A, C]`` with :data:`SUPPRESS` subtracted where :func:`contradicted`."""
    gate = contradicted(raster, boxes, radius)
    return logits - SUPPRESS * gate.unsqueeze(-1).to(logits.dtype)


def confirmed(boxes: torch.Tensor, reader_xy: torch.Tensor, reader_valid: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """``[B, A]`` bool: detections the reader confirms. Query ``i`` started on reader blob ``i``
    when ``reader_valid [B, K]`` holds (the decoder puts the valid blobs first, in order;
    :meth:`uncad.model.motion.AgentDecoder.forward`); it is confirmed when its decoded centre
    ``boxes [B, A, :2]`` is within ``radius`` metres of ``reader_xy [B, K, 2]``."""
    if boxes.ndim != 3 or reader_xy.ndim != 3 or reader_xy.shape[:2] != reader_valid.shape or reader_xy.shape[0] != boxes.shape[0]:
        raise ContractError(
            f"confirmed: expected boxes [B, A, 5], reader [B, K, 2] and [B, K]; got "
            f"{tuple(boxes.shape)}, {tuple(reader_xy.shape)}, {tuple(reader_valid.shape)}"
        )
    n = min(boxes.shape[1], reader_xy.shape[1])
    out = torch.zeros(boxes.shape[:2], dtype=torch.bool, device=boxes.device)
    near = (boxes[:, :n, :2] - reader_xy[:, :n].to(boxes.dtype)).norm(dim=-1) <= radius
    out[:, :n] = reader_valid[:, :n] & near
    return out


def keep_confirmed(
    logits: torch.Tensor,
    boxes: torch.Tensor,
    reader_xy: torch.Tensor,
    reader_valid: torch.Tensor,
    radius: float = 1.0,
    floor: float = KEEP_FLOOR,
) -> torch.Tensor:
    """Class logits ``[B, A, C]`` with every :func:`confirmed` detection's best class raised to
    at least probability ``floor`` (the other classes and the arg-max unchanged)."""
    if logits.ndim != 3 or boxes.shape[:2] != logits.shape[:2]:
        raise ContractError(
            f"keep_confirmed: expected logits [B, A, C] and boxes [B, A, 5]; got {tuple(logits.shape)}, {tuple(boxes.shape)}"
        )
    if not 0.0 < floor < 1.0:
        raise ContractError(f"keep_confirmed.floor: expected a probability in (0, 1), got {floor!r}")
    conf = confirmed(boxes, reader_xy, reader_valid, radius)
    top = logits.argmax(-1, keepdim=True)
    best = logits.gather(-1, top)
    raised = torch.where(conf.unsqueeze(-1), best.clamp(min=float(torch.logit(torch.tensor(floor)))), best)
    return logits.scatter(-1, top, raised)


def restore_unclaimed(
    boxes: torch.Tensor,
    logits: torch.Tensor,
    reader_xy: torch.Tensor,
    reader_valid: torch.Tensor,
    radius: float = 1.0,
    claim: float = CLAIM_SCORE,
) -> torch.Tensor:
    """``boxes [B, A, 5]`` with every query that started on a valid reader blob (query ``i`` on
    blob ``i``, as in :func:`confirmed`), is not confirmed, and whose blob no claimant stands
    within ``radius`` metres of, moved back onto its blob: its centre becomes the blob's
    centroid; yaw, length and width stay as decoded. A claimant is a detection of best class
    probability ``>= claim`` (``sigmoid(logits [B, A, C])``) that stays where it is: one its own
    blob confirms, or one that started on no blob (a dense peak). A query that drifted off its
    own blob claims nothing, since it may itself go back, so a blob it drifted onto keeps its own
    query."""
    if logits.ndim != 3 or boxes.ndim != 3 or boxes.shape[:2] != logits.shape[:2] or boxes.shape[-1] != 5:
        raise ContractError(
            f"restore_unclaimed: expected boxes [B, A, 5] and logits [B, A, C]; got {tuple(boxes.shape)}, {tuple(logits.shape)}"
        )
    if not 0.0 < claim < 1.0:
        raise ContractError(f"restore_unclaimed.claim: expected a probability in (0, 1), got {claim!r}")
    conf = confirmed(boxes, reader_xy, reader_valid, radius)  # [B, A] (and the reader's shapes checked)
    n = min(boxes.shape[1], reader_xy.shape[1])
    on_blob = torch.zeros(boxes.shape[:2], dtype=torch.bool, device=boxes.device)
    on_blob[:, :n] = reader_valid[:, :n]  # the queries that started on a blob
    claimant = (torch.sigmoid(logits.float()).amax(-1) >= claim) & (conf | ~on_blob)  # [B, A]
    blob = reader_xy[:, :n].to(boxes.dtype)  # [B, n, 2]
    near = torch.cdist(blob.float(), boxes[..., :2].float()) <= radius  # [B, n, A] (fp32: no bf16 cdist)
    claimed = (near & claimant[:, None, :]).any(-1)  # [B, n]
    move = on_blob[:, :n] & ~conf[:, :n] & ~claimed  # [B, n]
    out = boxes.clone()
    out[:, :n, :2] = torch.where(move.unsqueeze(-1), blob, boxes[:, :n, :2])
    return out


def suppress_duplicates(
    logits: torch.Tensor, boxes: torch.Tensor, reader_xy: torch.Tensor, reader_valid: torch.Tensor, radius: float = DEDUP_RADIUS
) -> torch.Tensor:
    """Class logits ``[B, A, C]`` with every detection that is not :func:`confirmed` but stands
    within ``radius`` metres of one that is lowered by ``SUPPRESS``: the blob already accounts
    for the object there."""
    if logits.ndim != 3 or boxes.shape[:2] != logits.shape[:2]:
        raise ContractError(
            f"suppress_duplicates: expected logits [B, A, C] and boxes [B, A, 5]; got {tuple(logits.shape)}, {tuple(boxes.shape)}"
        )
    conf = confirmed(boxes, reader_xy, reader_valid)
    d = torch.cdist(boxes[..., :2], boxes[..., :2])  # [B, A, A]
    dup = ~conf & ((d < radius) & conf[:, None, :]).any(-1)
    return logits - SUPPRESS * dup.unsqueeze(-1).to(logits.dtype)


__all__ = [
    "CLAIM_SCORE",
    "DEDUP_RADIUS",
    "KEEP_FLOOR",
    "SUPPRESS",
    "confirmed",
    "contradicted",
    "keep_confirmed",
    "restore_unclaimed",
    "suppress_contradicted",
    "suppress_duplicates",
]
