"""Road networks of the procedural world: lanes with successors, crosswalks, map layers, drivable.

Everything here is in a local layout frame (metres); :mod:`uncad.data.procedural` places the
finished scene in the world with a random rigid transform. Traffic is right-hand: a road's
forward lanes lie to the right of its reference line (the road divider).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from ...scene import MapClass, MapElement
from .config import ProceduralConfig


@dataclass
class Lane:
    """A lane centreline ``points`` ``[N, 2]`` (uniform spacing), driven from first to last point.

    ``arm`` is the intersection arm whose signal governs the lane (-1: none); ``stop_s`` is the
    arc position of its stop line (NaN: none).
    """

    points: np.ndarray
    width: float
    arm: int = -1
    stop_s: float = float("nan")
    length: float = field(init=False)  # arc length, m

    def __post_init__(self) -> None:
        self.length = float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


@dataclass
class Crosswalk:
    """A rectangular crossing: centre ``[2]``, unit walking direction ``[2]``, half extents (m)."""

    center: np.ndarray
    walk_dir: np.ndarray
    half_length: float  # along walk_dir (kerb to kerb / 2)
    half_depth: float  # across walk_dir

    def corners(self) -> np.ndarray:
        """``[4, 2]`` outline, counter-clockwise."""
        n = np.array([-self.walk_dir[1], self.walk_dir[0]])
        a, d = self.walk_dir * self.half_length, n * self.half_depth
        return np.stack([self.center + a + d, self.center - a + d, self.center - a - d, self.center + a - d])


@dataclass
class ParkingStrip:
    """A kerb-side shoulder centreline ``[N, 2]`` where cars park, facing ``heading`` ``[N]``."""

    points: np.ndarray
    heading: np.ndarray


@dataclass
class RoadNetwork:
    """Lanes and their successors plus the map layers of one layout (local frame).

    ``roots`` are the lanes without a predecessor, where traffic is placed at the start;
    ``entries`` (default: the roots) are those at the edge of the map where later traffic
    appears (not lanes leaving an intersection, where it would pop up in crossing traffic).
    ``siblings[l]`` lists lanes that start where lane ``l`` starts (connectors out of one
    approach lane), so car following treats a vehicle entering any of them as still ahead.
    ``ego_route`` (lane ids) and ``ego_s0`` (m along it, rear axle) place the expert.
    """

    lanes: list[Lane]
    successors: dict[int, list[int]]
    roots: list[int]
    crosswalks: list[Crosswalk]
    dividers: list[MapElement]
    surfaces: list  # shapely polygons whose union is the drivable area
    parking: list[ParkingStrip]
    ego_route: tuple[int, ...]
    ego_s0: float
    num_arms: int = 0  # signal-controlled arms (0: no signals)
    info: dict = field(default_factory=dict)
    siblings: dict[int, list[int]] = field(default_factory=dict)
    entries: list[int] | None = None

    def __post_init__(self) -> None:
        if self.entries is None:
            self.entries = list(self.roots)

    def drivable(self, tolerance: float = 0.0):
        """Union of the road surfaces (shapely Polygon or MultiPolygon), simplified within
        ``tolerance`` m (straight kerbs then keep their end points only)."""
        union = shapely.union_all(self.surfaces)
        return shapely.simplify(union, tolerance) if tolerance > 0 else union

    def map_elements(self, drivable, tolerance: float = 0.0) -> list[MapElement]:
        """Dividers (simplified within ``tolerance`` m), crossings, and the boundary rings
        (exterior and interior) of ``drivable``."""
        out = list(self.dividers)
        if tolerance > 0 and out:
            idx = np.repeat(np.arange(len(out)), [len(e.points) for e in out])
            lines = shapely.simplify(shapely.linestrings(np.concatenate([e.points for e in out]), indices=idx), tolerance)
            out = [MapElement(e.cls, shapely.get_coordinates(g), e.closed, e.element_id) for e, g in zip(out, lines)]
        for i, cw in enumerate(self.crosswalks):
            out.append(MapElement(MapClass.PED_CROSSING, cw.corners(), closed=True, element_id=f"crosswalk:{i}"))
        polys = getattr(drivable, "geoms", [drivable])
        for pi, poly in enumerate(polys):
            rings = [poly.exterior, *poly.interiors]
            for ri, ring in enumerate(rings):
                pts = np.asarray(ring.coords)[:-1]  # shapely repeats the first point; closed=True says so instead
                out.append(MapElement(MapClass.BOUNDARY, pts, closed=True, element_id=f"boundary:{pi}:{ri}"))
        return out


# ----------------------------------------------------------------------------------------------
# Polyline helpers
# ----------------------------------------------------------------------------------------------


def densify(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline ``[N, 2]`` to (nearly) uniform ``spacing`` metres, keeping both ends."""
    p = np.asarray(points, dtype=np.float64)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    n = max(int(np.ceil(cum[-1] / spacing)) + 1, 2)
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])], -1)


def left_normals(points: np.ndarray) -> np.ndarray:
    """Unit normals ``[N, 2]`` pointing left of the driving direction (central differences)."""
    t = np.gradient(points, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.stack([-t[:, 1], t[:, 0]], -1)


def headings(points: np.ndarray) -> np.ndarray:
    """Unwrapped heading ``[N]`` (radians) of a polyline along its direction."""
    t = np.gradient(points, axis=0)
    return np.unwrap(np.arctan2(t[:, 1], t[:, 0]))


def connector(p0, h0, p1, h1, spacing: float) -> np.ndarray:
    """Turn connector from pose (p0, heading h0) to (p1, h1): a line, or a cubic Bezier.

    Handles are ``4/3 tan(theta/4)`` of the distances to the tangent-line intersection, so a
    symmetric connector is (to 0.03 %) the circular arc tangent to both lanes.
    """
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    t0, t1 = np.array([np.cos(h0), np.sin(h0)]), np.array([np.cos(h1), np.sin(h1)])
    theta = abs(float(np.angle(np.exp(1j * (h1 - h0)))))
    if theta < 1e-6:
        return densify(np.stack([p0, p1]), spacing)
    # p0 + a t0 = p1 - b t1
    a, b = np.linalg.solve(np.stack([t0, t1], -1), p1 - p0)
    k = 4.0 / 3.0 * np.tan(theta / 4.0)
    c = np.stack([p0, p0 + k * a * t0, p1 - k * b * t1, p1])
    u = np.linspace(0.0, 1.0, 200)[:, None]
    curve = ((1 - u) ** 3) * c[0] + 3 * ((1 - u) ** 2) * u * c[1] + 3 * (1 - u) * u**2 * c[2] + u**3 * c[3]
    return densify(curve, spacing)


def _strip(ref: np.ndarray, normals: np.ndarray, d_lo: float, d_hi: float):
    """Polygon between the offsets ``d_lo`` < ``d_hi`` (left positive) of a reference line."""
    return shapely.Polygon(np.concatenate([ref + d_lo * normals, (ref + d_hi * normals)[::-1]]))


# ----------------------------------------------------------------------------------------------
# A two-way road along a reference line
# ----------------------------------------------------------------------------------------------


@dataclass
class _Road:
    forward: list[int]  # lane ids driven along the reference, index 0 next to the divider
    backward: list[int]  # lane ids driven against it


def _two_way_road(
    net_lanes: list[Lane],
    dividers: list[MapElement],
    surfaces: list,
    parking: list[ParkingStrip],
    ref: np.ndarray,
    n_fwd: int,
    n_bwd: int,
    width: float,
    name: str,
    divider_from: float = 0.0,
    shoulders: tuple[float, float] = (0.0, 0.0),
    shoulder_from: float = 0.0,
    spacing: float = 0.5,
) -> _Road:
    """Add a road's lanes, dividers, surface and shoulders; returns its lane ids.

    ``divider_from`` (m along ``ref``) starts the painted lines after a crosswalk;
    ``shoulders`` = (right, left) parking widths (0: none), starting ``shoulder_from`` m along.
    """
    normals = left_normals(ref)
    road = _Road([], [])
    for i in range(n_fwd):
        road.forward.append(len(net_lanes))
        net_lanes.append(Lane(ref - (i + 0.5) * width * normals, width))
    for i in range(n_bwd):
        road.backward.append(len(net_lanes))
        net_lanes.append(Lane((ref + (i + 0.5) * width * normals)[::-1].copy(), width))
    surfaces.append(_strip(ref, normals, -n_fwd * width, n_bwd * width))

    start = int(round(divider_from / spacing))
    if len(ref) - start >= 2:
        r, nr = ref[start:], normals[start:]
        dividers.append(MapElement(MapClass.DIVIDER, r.copy(), element_id=f"road_divider:solid:{name}"))
        for i in range(1, n_fwd):
            dividers.append(MapElement(MapClass.DIVIDER, r - i * width * nr, element_id=f"lane_divider:dashed:{name}:f{i}"))
        for i in range(1, n_bwd):
            dividers.append(MapElement(MapClass.DIVIDER, (r + i * width * nr)[::-1].copy(), element_id=f"lane_divider:dashed:{name}:b{i}"))

    s0 = int(round(shoulder_from / spacing))
    if len(ref) - s0 >= 2:
        r, nr = ref[s0:], normals[s0:]
        yaw = headings(r)
        right, left = shoulders
        if right > 0:
            edge = n_fwd * width
            surfaces.append(_strip(r, nr, -edge - right, -edge + 1e-3))
            parking.append(ParkingStrip(r - (edge + right / 2) * nr, yaw))
        if left > 0:
            edge = n_bwd * width
            surfaces.append(_strip(r, nr, edge - 1e-3, edge + left))
            parking.append(ParkingStrip((r + (edge + left / 2) * nr)[::-1].copy(), (yaw + np.pi)[::-1].copy()))
    return road


def _shoulders(rng: np.random.Generator, cfg: ProceduralConfig) -> tuple[float, float]:
    return tuple(float(rng.uniform(*cfg.shoulder_width)) if rng.random() < cfg.shoulder_prob else 0.0 for _ in range(2))


def _lanes(rng: np.random.Generator, cfg: ProceduralConfig) -> int:
    return int(rng.integers(cfg.lanes_per_direction[0], cfg.lanes_per_direction[1] + 1))


# ----------------------------------------------------------------------------------------------
# Layouts
# ----------------------------------------------------------------------------------------------


def straight_network(rng: np.random.Generator, cfg: ProceduralConfig, ego_reach: float, width: float) -> RoadNetwork:
    """A straight two-way road, optionally with parking shoulders and a mid-block crosswalk."""
    n_f, n_b = _lanes(rng, cfg), _lanes(rng, cfg)
    start_d = float(rng.uniform(*cfg.ego_start_distance))
    length = cfg.behind_margin + ego_reach + cfg.ahead_margin
    ref = densify(np.array([[0.0, 0.0], [length, 0.0]]), cfg.point_spacing)
    lanes, dividers, surfaces, parking = [], [], [], []
    road = _two_way_road(
        lanes, dividers, surfaces, parking, ref, n_f, n_b, width, "road", shoulders=_shoulders(rng, cfg), spacing=cfg.point_spacing
    )
    crosswalks = []
    if rng.random() < cfg.midblock_crosswalk_prob:
        x = cfg.behind_margin + start_d + float(rng.uniform(0.0, 30.0))
        depth = float(rng.uniform(*cfg.crosswalk_depth))
        crosswalks.append(Crosswalk(np.array([x, (n_b - n_f) * width / 2]), np.array([0.0, 1.0]), (n_f + n_b) * width / 2, depth / 2))
    ego_lane = road.forward[int(rng.integers(n_f))]
    return RoadNetwork(
        lanes,
        {},
        road.forward + road.backward,
        crosswalks,
        dividers,
        surfaces,
        parking,
        (ego_lane,),
        cfg.behind_margin,
        info={"layout": "straight", "lanes": (n_f, n_b), "lane_width": width},
    )


def sample_curve_radius(rng: np.random.Generator, cfg: ProceduralConfig) -> float:
    """Innermost lane radius: often from the sharp range, otherwise log-uniform over the full range."""
    if rng.random() < cfg.sharp_curve_prob:
        return float(rng.uniform(*cfg.sharp_radius))
    lo, hi = np.log(cfg.curve_radius[0]), np.log(cfg.curve_radius[1])
    return float(np.exp(rng.uniform(lo, hi)))


def _bend(
    rng: np.random.Generator, cfg: ProceduralConfig, n_f: int, n_b: int, width: float, sign: float = 0.0, max_angle: float = np.inf
) -> tuple[float, float, float]:
    """(sign, reference-line radius, sweep in radians) of one bend; +1 turns left. ``sign`` 0
    draws the direction; the sweep is capped at ``max_angle`` radians.

    The sampled radius is the innermost lane's, shifted down when the outermost lane would exceed
    the maximum, so every lane centreline radius lies in ``cfg.curve_radius``.
    """
    sign = sign or (1.0 if rng.random() < 0.5 else -1.0)
    n_in, n_out = (n_b, n_f) if sign > 0 else (n_f, n_b)  # lanes on the inside / outside of the bend
    r_in = sample_curve_radius(rng, cfg)
    r_in = max(cfg.curve_radius[0], min(r_in, cfg.curve_radius[1] - (n_in + n_out - 1) * width))
    return sign, r_in + (n_in - 0.5) * width, min(float(np.deg2rad(rng.uniform(*cfg.curve_angle_deg))), max_angle)


def curve_network(rng: np.random.Generator, cfg: ProceduralConfig, ego_reach: float, width: float) -> RoadNetwork:
    """Straight lead-in, one circular bend (left or right) or, with ``second_bend_prob``, two
    (an S or a double bend) separated by ``bend_gap`` m of straight, then a straight exit.

    The ego drives a forward lane; the first bend starts ``ego_start_distance`` ahead of it.
    Every lane centreline radius lies in ``cfg.curve_radius``.
    """
    n_f, n_b = _lanes(rng, cfg), _lanes(rng, cfg)
    bends = [_bend(rng, cfg, n_f, n_b, width)]
    gap = 0.0
    if rng.random() < cfg.second_bend_prob:
        gap = float(rng.uniform(*cfg.bend_gap))
        # Same-way bends must not turn the road back onto itself: with the total turn below
        # 180 deg the road is monotone along one direction, so it cannot cross itself. Without
        # room for a same-way bend, the second one is an S.
        room = np.deg2rad(cfg.max_total_turn_deg) - bends[0][2]
        same = rng.random() < 0.5 and room >= np.deg2rad(cfg.curve_angle_deg[0])
        sign = bends[0][0] if same else -bends[0][0]
        bends.append(_bend(rng, cfg, n_f, n_b, width, sign=sign, max_angle=room if same else np.inf))
    start_d = float(rng.uniform(*cfg.ego_start_distance))
    ds = cfg.point_spacing
    l_in = cfg.behind_margin + start_d
    # piecewise-constant curvature: (curvature, length) pieces; each arc uses a slightly adjusted
    # step so that it sweeps exactly its angle
    pieces = [(0.0, l_in)]
    for k, (sign, r_ref, angle) in enumerate(bends):
        if k:
            pieces.append((0.0, gap))
        pieces.append((sign / r_ref, r_ref * angle))
    pieces.append((0.0, ego_reach + cfg.ahead_margin))
    kappa, steps = [], []
    for c, length in pieces:
        n = max(int(np.ceil(length / ds)), 1 if c == 0 else 2)
        kappa.append(np.full(n, c))
        steps.append(np.full(n, length / n))
    kappa, steps = np.concatenate(kappa), np.concatenate(steps)
    yaw = np.concatenate([[0.0], np.cumsum(kappa * steps)])
    mid = 0.5 * (yaw[1:] + yaw[:-1])
    ref = np.concatenate([np.zeros((1, 2)), np.cumsum(np.stack([np.cos(mid), np.sin(mid)], -1) * steps[:, None], axis=0)])
    lanes, dividers, surfaces, parking = [], [], [], []
    road = _two_way_road(lanes, dividers, surfaces, parking, ref, n_f, n_b, width, "road", spacing=ds)
    ego_idx = int(rng.integers(n_f))
    # lane radii per bend: forward lanes lie right of the reference, backward lanes left
    radii = np.array(
        [[r + sign * (i + 0.5) * width for i in range(n_f)] + [r - sign * (i + 0.5) * width for i in range(n_b)] for sign, r, _ in bends]
    )
    return RoadNetwork(
        lanes,
        {},
        road.forward + road.backward,
        [],
        dividers,
        surfaces,
        parking,
        (road.forward[ego_idx],),
        cfg.behind_margin,
        info={
            "layout": "curve",
            "lanes": (n_f, n_b),
            "lane_width": width,
            "bends": [{"sign": int(sg), "ref_radius": float(r), "angle_deg": float(np.rad2deg(a))} for sg, r, a in bends],
            "curve_radius_min": float(radii.min()),
            "curve_radius_max": float(radii.max()),
            "ego_lane_radius": float(radii[:, ego_idx].min()),
            "curve_start": l_in,
        },
    )


# long: the arms, their lanes, the junction box and every movement through it share the arm geometry built at the top
def intersection_network(
    rng: np.random.Generator, cfg: ProceduralConfig, ego_reach: float, width: float, t_junction: bool, turn: str
) -> RoadNetwork:
    """A 4-way or T intersection with signal-controlled arms, crosswalks and turn connectors.

    Arm k points along ``(cos k*90deg, sin k*90deg)`` from the centre; the ego approaches on arm 0
    (driving -x) and leaves by the arm of ``turn`` ('left' -> 3, 'right' -> 1, 'straight' -> 2).
    A T junction drops one arm other than 0, never the ego's exit.
    """
    n_axis = (_lanes(rng, cfg), _lanes(rng, cfg))  # lanes per direction of arms 0/2 and 1/3
    corner = float(rng.uniform(max(cfg.corner_radius[0], cfg.curve_radius[0] - width / 2), max(cfg.corner_radius)))
    corner = max(corner, cfg.curve_radius[0] - width / 2)
    exit_arm = {"left": 3, "right": 1, "straight": 2}[turn]
    present = [True] * 4
    if t_junction:
        present[int(rng.choice([k for k in (1, 2, 3) if k != exit_arm]))] = False
    n = [n_axis[k % 2] for k in range(4)]
    hw = [n_axis[k % 2] * width for k in range(4)]  # half-width of arm k's road
    d = [hw[(k + 1) % 4] + corner for k in range(4)]  # box edge along arm k
    u = [np.array([np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)]).round(12) for k in range(4)]
    gap = float(rng.uniform(*cfg.crosswalk_gap))
    depth = float(rng.uniform(*cfg.crosswalk_depth))
    stop_back = gap + depth + cfg.stop_line_margin  # stop line distance from the box edge
    start_d = float(rng.uniform(*cfg.ego_start_distance))
    ds = cfg.point_spacing

    lanes, dividers, surfaces, parking, crosswalks = [], [], [], [], []
    roads: dict[int, _Road] = {}
    for k in range(4):
        if not present[k]:
            continue
        length = cfg.arm_length
        if k == 0:
            length = max(length, stop_back + start_d + cfg.behind_margin)
        if k == exit_arm:
            length = max(length, ego_reach + cfg.ahead_margin)
        ref = densify(np.stack([d[k] * u[k], (d[k] + length) * u[k]]), ds)
        roads[k] = _two_way_road(
            lanes,
            dividers,
            surfaces,
            parking,
            ref,
            n[k],
            n[k],
            width,
            f"arm{k}",
            divider_from=stop_back,
            shoulders=_shoulders(rng, cfg),
            shoulder_from=cfg.shoulder_clearance,
            spacing=ds,
        )
        for lid in roads[k].backward:  # incoming lanes stop before the crosswalk
            lanes[lid].arm = k
            lanes[lid].stop_s = lanes[lid].length - stop_back
        left = np.array([-u[k][1], u[k][0]])
        crosswalks.append(Crosswalk((d[k] + gap + depth / 2) * u[k], left, hw[k], depth / 2))

    # Box: extent d[k] towards present arms, the through road's kerb towards a missing one.
    ext = [d[k] if present[k] else hw[(k + 1) % 4] for k in range(4)]
    box = shapely.box(-ext[2], -ext[3], ext[0], ext[1])
    fillets = [shapely.Point(sx * d[0], sy * d[1]).buffer(corner, quad_segs=8) for sx in (-1, 1) for sy in (-1, 1)]
    surfaces.append(shapely.difference(box, shapely.union_all(fillets)))

    successors: dict[int, list[int]] = {}
    siblings: dict[int, list[int]] = {}
    for k, road in roads.items():
        moves = {"straight": (k + 2) % 4, "right": (k + 1) % 4, "left": (k + 3) % 4}
        for i, lid in enumerate(road.backward):
            outs = []
            for move, j in moves.items():
                if j not in roads:
                    continue
                if move == "straight":
                    target = roads[j].forward[i]
                elif move == "right" and i == n[k] - 1:
                    target = roads[j].forward[n[j] - 1]
                elif move == "left" and i == 0:
                    target = roads[j].forward[0]
                else:
                    continue
                a, b = lanes[lid].points, lanes[target].points
                h0 = np.arctan2(*(a[-1] - a[-2])[::-1])
                h1 = np.arctan2(*(b[1] - b[0])[::-1])
                cid = len(lanes)
                lanes.append(Lane(connector(a[-1], h0, b[0], h1, ds), width))
                successors[cid] = [target]
                outs.append((move, cid))
            successors[lid] = [c for _, c in outs]
            for _, c in outs:
                siblings[c] = [o for _, o in outs if o != c]
    options = [(lid, c) for lid in roads[0].backward for c in successors[lid] if _move_of(roads, successors, lid, c) == turn]
    ego_lane, ego_conn = options[int(rng.integers(len(options)))]
    ego_route = (ego_lane, ego_conn, successors[ego_conn][0])
    roots = [lid for r in roads.values() for lid in r.backward + r.forward]
    ego_s0 = lanes[ego_lane].stop_s - start_d
    return RoadNetwork(
        lanes,
        successors,
        roots,
        crosswalks,
        dividers,
        surfaces,
        parking,
        ego_route,
        ego_s0,
        num_arms=4,
        siblings=siblings,
        entries=[lid for r in roads.values() for lid in r.backward],
        info={
            "layout": "t_junction" if t_junction else "four_way",
            "lanes": tuple(n_axis),
            "lane_width": width,
            "arms": [k for k in range(4) if present[k]],
            "corner_radius": corner,
            "ego_turn": turn,
            "box_half_extent": (d[0], d[1]),
        },
    )


def _move_of(roads: dict[int, _Road], successors: dict[int, list[int]], lane: int, conn: int) -> str:
    """Which movement ('left', 'right', 'straight') connector ``conn`` out of ``lane`` makes."""
    k = next(k for k, r in roads.items() if lane in r.backward)
    j = next(j for j, r in roads.items() if successors[conn][0] in r.forward)
    return {(k + 2) % 4: "straight", (k + 1) % 4: "right", (k + 3) % 4: "left"}[j]
