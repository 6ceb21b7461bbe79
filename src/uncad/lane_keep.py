"""Lane keeping from the predicted map: plan candidates moved sideways into their lane.

The planners' trajectories are an ego-status prior plus a near-constant residual
(docs/findings.md, point 17): they hold the heading they have and do not follow the lane. In
closed loop that drift puts the ego beside its lane and into the traffic next to it (point 14).
The map head does see the lane (divider AP 53-56 %). :func:`lane_keep` uses it: at every waypoint
of every candidate, it finds the nearest predicted divider or boundary on each side, along the
waypoint's left normal, and moves the waypoint towards the middle between the two.

Rules, per waypoint (all metres, ego frame):

- a *side* is a segment of a predicted divider or boundary whose class score is at least
  :data:`SCORE_MIN`, that the waypoint's normal line crosses within :data:`REACH`, and that runs
  along the path (``|cos|`` of the angle between segment and path at least :data:`PARALLEL`: an
  intersection's far kerb, which crosses the path, is no side). ``map_mask`` drops padded
  elements; with ``max_b`` (MUE heads) a segment counts only where both its points have a
  Laplace scale b (the larger axis) of at most ``max_b``;
- a side on the left and one on the right, :data:`MIN_WIDTH` to :data:`MAX_WIDTH` apart: the
  target offset is their middle;
- one side only, closer than :data:`HALF_LANE`: the waypoint is moved away from it until it is
  :data:`HALF_LANE` from it; otherwise (no side, a side farther away, a gap that is no lane)
  nothing moves;
- the offset is clipped to ``max_shift`` and grows linearly from 0 at the ego to its full value
  at ``ramp`` seconds (:data:`DT` between waypoints), so the first waypoints stay where the
  planner put them and the controller steers over gently;
- it is at most :data:`LATERAL_PER_METRE` times the path length driven up to the waypoint: a
  car moves sideways only as it drives, so a standing candidate stays where it stands.

Only lateral positions change (along each waypoint's own normal; a step shorter than 5 cm keeps
the heading of the last longer one); the planner's timing along the path stays. It is a step of
the selection (``UCASConfig.lane_keep``, docs/ucas.md "Lane keeping"): the selection's checks
then score the moved candidates. Everything is batched over samples, candidates and steps.
"""

from __future__ import annotations

from typing import Optional

import torch

from .errors import ConfigError
from .predictions import MapPrediction
from .scene import MapClass

DT = 0.5  # seconds between plan waypoints
SCORE_MIN = 0.4  # class probability a divider or boundary needs to be a side
REACH = 5.0  # metres to either side of a waypoint a side may be
PARALLEL = 0.8  # least |cos| between a side segment and the path
MIN_WIDTH, MAX_WIDTH = 2.4, 5.5  # metres between a left and a right side that make a lane
HALF_LANE = 1.7  # with one side only, keep the waypoint this far from it
LATERAL_PER_METRE = 0.3  # the largest move per metre of path driven up to the waypoint


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _steps(traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The step into each waypoint ``[B, N, T, 2]`` (from the origin for the first) and its length."""
    full = torch.cat([torch.zeros_like(traj[..., :1, :]), traj], -2)
    step = full[..., 1:, :] - full[..., :-1, :]
    return step, torch.linalg.vector_norm(step, dim=-1)


def path_normals(traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit tangent and left normal ``[B, N, T, 2]`` of each waypoint: the direction of the step
    into it (from the origin for the first). A step shorter than 5 cm takes the direction of the
    last longer step before it (a path that turns, then stops, keeps its last heading), or +x
    (the ego's heading) when there is none."""
    step, length = _steps(traj)
    valid = length > 0.05
    idx = torch.arange(step.shape[-2], device=traj.device).expand(valid.shape)
    last = torch.where(valid, idx, torch.full_like(idx, -1)).cummax(-1).values  # last valid step up to each
    u = step / length.clamp_min(1e-6)[..., None]
    u = u.gather(-2, last.clamp_min(0)[..., None].expand(*last.shape, 2))
    ahead = torch.tensor([1.0, 0.0], dtype=traj.dtype, device=traj.device)
    u = torch.where((last >= 0)[..., None], u, ahead)
    return u, torch.stack([-u[..., 1], u[..., 0]], -1)


def lane_sides(
    traj: torch.Tensor,
    map_pred: MapPrediction,
    map_mask: Optional[torch.Tensor] = None,
    max_b: Optional[float] = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Signed distance along each waypoint's left normal to the nearest side on the left
    (``> 0``, ``+inf`` where there is none) and on the right (``< 0``, ``-inf``): ``traj [B, N,
    T, 2]`` -> ``left [B, N, T]``, ``right [B, N, T]``, and the normals ``[B, N, T, 2]``."""
    u, normal = path_normals(traj)
    pts = map_pred.points.to(traj.dtype)  # [B, M, P, 2]
    B, M, P = pts.shape[:3]
    scores = map_pred.scores
    keep = (scores[..., MapClass.DIVIDER] >= SCORE_MIN) | (scores[..., MapClass.BOUNDARY] >= SCORE_MIN)  # [B, M]
    if map_mask is not None:
        keep = keep & map_mask.bool()
    a, e = pts[:, :, :-1], pts[:, :, 1:] - pts[:, :, :-1]  # [B, M, P-1, 2]
    ok = keep[..., None].expand(B, M, max(P - 1, 0))
    if max_b is not None and map_pred.scale is not None:
        b = map_pred.scale.to(traj.dtype).amax(-1)
        ok = ok & (b[:, :, :-1] <= max_b) & (b[:, :, 1:] <= max_b)
    # a segment whose box lies farther than REACH from every waypoint's box cannot be a side
    lo = traj.reshape(B, -1, 2).amin(1)[:, None, None] - REACH  # [B, 1, 1, 2]
    hi = traj.reshape(B, -1, 2).amax(1)[:, None, None] + REACH
    seg_lo, seg_hi = torch.minimum(a, a + e), torch.maximum(a, a + e)
    ok = ok & ((seg_hi >= lo) & (seg_lo <= hi)).all(-1)
    # only the segments that may count, each sample's first (the pair tests below are the cost)
    ok = ok.reshape(B, -1)
    order = torch.sort(ok.to(torch.int8), dim=1, descending=True, stable=True).indices[:, : int(ok.sum(1).max())]
    a = a.reshape(B, -1, 2).gather(1, order[..., None].expand(-1, -1, 2))
    e = e.reshape(B, -1, 2).gather(1, order[..., None].expand(-1, -1, 2))
    ok = ok.gather(1, order)
    a, e, ok = a.reshape(B, 1, 1, -1, 2), e.reshape(B, 1, 1, -1, 2), ok.reshape(B, 1, 1, -1)
    n, t = normal[..., None, :], u[..., None, :]
    w = a - traj[..., None, :]
    # waypoint + s * normal = a + v * e  ->  s = (w x e) / (n x e), v = (w x n) / (n x e)
    den = _cross(n, e)
    valid = den.abs() > 1e-6
    safe = torch.where(valid, den, torch.ones_like(den))
    s, v = _cross(w, e) / safe, _cross(w, n) / safe
    along = (e * t).sum(-1).abs() >= PARALLEL * torch.linalg.vector_norm(e, dim=-1)
    hit = ok & valid & along & (v >= 0) & (v <= 1) & (s.abs() <= REACH)
    inf = torch.tensor(float("inf"), dtype=traj.dtype, device=traj.device)
    left = torch.where(hit & (s > 0), s, inf).amin(-1) if hit.shape[-1] else inf.expand(traj.shape[:-1])
    right = torch.where(hit & (s < 0), s, -inf).amax(-1) if hit.shape[-1] else (-inf).expand(traj.shape[:-1])
    return left, right, normal


def lane_offset(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Where each waypoint should move along its left normal (metres; 0 = stay), by the rules of
    the module docstring, from :func:`lane_sides`' ``left`` and ``right``."""
    has_l, has_r = torch.isfinite(left), torch.isfinite(right)
    width = left - right
    lane = has_l & has_r & (width >= MIN_WIDTH) & (width <= MAX_WIDTH)
    zero = torch.zeros_like(left)
    offset = torch.where(lane, (left + right) / 2, zero)  # (inf - inf only where not a lane, not taken)
    offset = torch.where(has_l & ~has_r & (left < HALF_LANE), left - HALF_LANE, offset)
    return torch.where(has_r & ~has_l & (right > -HALF_LANE), right + HALF_LANE, offset)


def lane_keep(
    traj: torch.Tensor,
    map_pred: MapPrediction,
    max_shift: float,
    ramp: float = 3.0,
    map_mask: Optional[torch.Tensor] = None,
    max_b: Optional[float] = None,
) -> torch.Tensor:
    """``traj [B, N, T, 2]`` (waypoints at DT, 2·DT, ... s) with every waypoint moved towards
    the centre of its predicted lane by at most ``max_shift`` metres, the move growing from 0 to
    full over ``ramp`` seconds, and never more than :data:`LATERAL_PER_METRE` times the path
    length driven up to the waypoint. ``traj`` itself comes back when ``max_shift`` is 0, there
    are no candidates, or the map has no segments; a new tensor otherwise."""
    if not ramp > 0:
        raise ConfigError(f"lane_keep.ramp: expected seconds > 0, got {ramp!r}")
    if max_shift <= 0 or traj.numel() == 0 or map_pred.points.shape[1] == 0 or map_pred.points.shape[2] < 2:
        return traj
    left, right, normal = lane_sides(traj, map_pred, map_mask, max_b)
    shift = lane_offset(left, right).clamp(-max_shift, max_shift)
    t = torch.arange(1, traj.shape[-2] + 1, dtype=traj.dtype, device=traj.device) * DT
    shift = shift * (t / ramp).clamp(max=1.0)
    # a car moves sideways only as it drives: at most LATERAL_PER_METRE of the path driven so
    # far (a standing candidate stays where it stands)
    driven = _steps(traj)[1].cumsum(-1)
    shift = torch.maximum(torch.minimum(shift, LATERAL_PER_METRE * driven), -LATERAL_PER_METRE * driven)
    return traj + shift[..., None] * normal


__all__ = [
    "DT",
    "SCORE_MIN",
    "REACH",
    "PARALLEL",
    "MIN_WIDTH",
    "MAX_WIDTH",
    "HALF_LANE",
    "LATERAL_PER_METRE",
    "path_normals",
    "lane_sides",
    "lane_offset",
    "lane_keep",
]
