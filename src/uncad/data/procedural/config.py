"""Configuration of the procedural world: every range, density and probability in one place."""

from __future__ import annotations

from dataclasses import dataclass

from ...errors import ConfigError

Range = tuple[float, float]

LAYOUTS = ("straight", "curve", "four_way", "t_junction")
TURNS = ("left", "right", "straight")


@dataclass(frozen=True)
class IDMParams:
    """Intelligent Driver Model parameters (Treiber et al. 2000), SI units."""

    max_accel: float = 1.5  # a, m/s^2
    comfort_decel: float = 2.0  # b, m/s^2, also used by the curve-speed and stop-line planning
    max_decel: float = 8.0  # physical braking limit, m/s^2
    time_headway: float = 1.2  # T, s
    min_gap: float = 2.0  # s0, m (bumper to bumper at standstill)
    delta: float = 4.0  # free-road exponent
    lateral_accel: float = 2.5  # curve speed limit v <= sqrt(a_lat / kappa), m/s^2


@dataclass(frozen=True)
class ProceduralConfig:
    """All ranges of the procedural world. Lengths in metres, times in seconds, speeds in m/s.

    A ``(lo, hi)`` range is sampled uniformly unless its comment says otherwise; integer ranges
    are inclusive.
    """

    # Timeline
    duration: Range = (10.0, 20.0)
    dt: float = 0.1  # 10 Hz, the Scene contract's native rate

    # Layout: probabilities of (straight, curve, four_way, t_junction), normalised on use
    layout_probs: tuple[float, float, float, float] = (0.15, 0.4, 0.27, 0.18)

    # Roads
    lanes_per_direction: tuple[int, int] = (1, 3)
    lane_width: Range = (2.8, 3.8)
    # Curves: radius of every lane centreline lies in curve_radius. Sharp turns matter most in the
    # paper, so with sharp_curve_prob the innermost radius is drawn from sharp_radius instead of
    # log-uniformly over curve_radius.
    curve_radius: Range = (8.0, 200.0)
    sharp_curve_prob: float = 0.5
    sharp_radius: Range = (8.0, 30.0)
    curve_angle_deg: Range = (35.0, 150.0)
    second_bend_prob: float = 0.35  # a second bend (S or double bend) after the first
    bend_gap: Range = (0.0, 25.0)  # straight road between the two bends
    max_total_turn_deg: float = 170.0  # two bends the same way turn at most this much together
    # Intersections: kerb fillet radius; right turns then have radius corner + lane_width / 2,
    # kept >= curve_radius[0] so connectors honour the same radius range as curves.
    corner_radius: Range = (5.0, 12.0)
    arm_length: float = 90.0  # arms the ego does not leave by
    crosswalk_depth: Range = (3.0, 4.5)
    crosswalk_gap: Range = (0.5, 2.0)  # from the intersection box edge to the crosswalk
    stop_line_margin: float = 1.0  # stop line this far before a crosswalk
    midblock_crosswalk_prob: float = 0.35  # straight layouts only
    shoulder_prob: float = 0.5  # a parking shoulder on each kerb side of straight roads and arms
    shoulder_width: Range = (2.2, 2.6)
    shoulder_clearance: float = 15.0  # shoulders end this far from intersection boxes
    behind_margin: float = 40.0  # road kept behind the ego start (history + ROI)
    ahead_margin: float = 60.0  # road kept beyond the farthest point the ego can reach

    # Signals at intersections: one arm green at a time (protected phases), then all-red clearance
    green_time: Range = (8.0, 14.0)
    all_red_time: float = 4.0
    ego_green_start: Range = (-2.0, 4.0)  # when the ego's approach turns green

    # Ego expert
    ego_speed: Range = (7.0, 13.0)  # desired speed
    ego_initial_speed_frac: Range = (0.4, 1.0)
    ego_start_distance: Range = (5.0, 45.0)  # ahead: to the stop line / curve start
    ego_turn_probs: tuple[float, float, float] = (0.4, 0.4, 0.2)  # (left, right, straight)
    ego_idm: IDMParams = IDMParams(max_accel=1.2, comfort_decel=2.0, lateral_accel=2.0)

    # Traffic
    vehicle_speed: Range = (6.0, 14.0)
    vehicle_length: Range = (3.8, 5.2)
    vehicle_width: Range = (1.7, 2.0)
    vehicle_gap: Range = (6.0, 35.0)  # initial spacing along a lane (centre to centre beyond lengths)
    vehicle_idm: IDMParams = IDMParams()
    cyclist_prob: float = 0.06  # share of lane-following road users that are cyclists
    cyclist_length: Range = (1.6, 2.0)
    cyclist_width: Range = (0.6, 0.8)
    cyclist_speed: Range = (3.0, 7.0)
    max_vehicles: int = 30  # placed at random; the ego's lead vehicle comes on top
    spawn_rate: float = 0.05  # vehicles per second entering each lane at its far end
    ego_lead_prob: float = 0.35  # probability of a vehicle placed just ahead of the ego
    parked_spacing: Range = (6.0, 25.0)  # along a shoulder, beyond the car lengths
    max_parked: int = 10

    # Pedestrians
    pedestrians: tuple[int, int] = (0, 10)
    ped_speed: Range = (0.9, 1.6)
    ped_size: tuple[float, float] = (0.6, 0.6)  # (length, width)
    ped_accept_time: float = 4.0  # a pedestrian waits while a vehicle is this many seconds away...
    ped_accept_distance: float = 5.0  # ... plus this many metres (moving vehicles only)
    ped_clear_distance: float = 2.0  # a pedestrian this far past a vehicle's path no longer blocks it
    ped_yield_radius: float = 4.0  # a vehicle yields when a pedestrian is this close to its path crossing
    yield_stop_margin: float = 1.0  # vehicles stop this far before the crossing point
    yield_decel: float = 3.0  # m/s^2: a vehicle that would need harder braking drives on instead

    # World placement: random rotation and a translation within +-world_offset
    world_offset: float = 500.0

    # Speed-limit tracking: a vehicle above its planned limit brakes to meet the limit this many
    # seconds of travel ahead (IDM's free-road term alone lets it overshoot bends by ~25 %).
    speed_preview: float = 0.2
    speed_smoothing: float = 8.0  # m: window that rounds the corners of the planned speed profile

    # Geometry sampling
    point_spacing: float = 0.5  # route and lane polylines, metres
    # Map output: drivable outline and dividers simplified within this many metres, which drops
    # the collinear points of straight roads (20-40x fewer vertices for clipping and DACR).
    simplify_tolerance: float = 0.01

    def __post_init__(self) -> None:
        def bad(name: str, expected: str, got: object) -> ConfigError:
            return ConfigError(f"ProceduralConfig.{name}: expected {expected}, got {got}")

        for name in (
            "duration",
            "lane_width",
            "curve_radius",
            "sharp_radius",
            "curve_angle_deg",
            "bend_gap",
            "corner_radius",
            "crosswalk_depth",
            "crosswalk_gap",
            "shoulder_width",
            "green_time",
            "ego_green_start",
            "ego_speed",
            "ego_initial_speed_frac",
            "ego_start_distance",
            "vehicle_speed",
            "vehicle_length",
            "vehicle_width",
            "cyclist_length",
            "cyclist_width",
            "cyclist_speed",
            "vehicle_gap",
            "parked_spacing",
            "ped_speed",
        ):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise bad(name, "a range (lo, hi) with lo <= hi", (lo, hi))
        if self.duration[0] < 3.5:
            raise bad("duration", "at least 3.5 s (1 s history + 3 s future)", self.duration)
        if not 1 <= self.lanes_per_direction[0] <= self.lanes_per_direction[1] <= 4:
            raise bad("lanes_per_direction", "1 <= lo <= hi <= 4", self.lanes_per_direction)
        if self.curve_radius[0] <= 0 or not (self.curve_radius[0] <= self.sharp_radius[0] and self.sharp_radius[1] <= self.curve_radius[1]):
            raise bad("sharp_radius", f"a positive range inside curve_radius {self.curve_radius}", self.sharp_radius)
        if self.curve_radius[0] <= self.lane_width[1] / 2:
            raise bad("curve_radius", f"minimum above half the widest lane ({self.lane_width[1] / 2} m)", self.curve_radius)
        for name, n in (("layout_probs", 4), ("ego_turn_probs", 3)):
            p = getattr(self, name)
            if len(p) != n or min(p) < 0 or sum(p) <= 0:
                raise bad(name, f"{n} non-negative weights with a positive sum", p)
        if self.dt <= 0 or self.point_spacing <= 0:
            raise bad("dt", "positive dt and point_spacing", (self.dt, self.point_spacing))
