"""Hand-built planning-metric cases whose answers follow from their construction."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from uncad.errors import ContractError
from uncad.geometry import ego_to_lidar, ego_yaw_to_lidar, lidar_to_ego, lidar_yaw_to_ego
from uncad.metrics.planning import (
    PlanningMetricConfig,
    PlanningTargets,
    collision_box,
    collision_grid,
    drivable_conflict,
    l2_error,
    sparsedrive_heading,
)
from uncad.metrics.registry import compute_metrics
from uncad.metrics.results import aggregate
from uncad.scene import AgentClass

T = 6
STRAIGHT = np.stack([np.arange(1, T + 1) * 2.0, np.zeros(T)], -1)  # 4 m/s along +x
BIG_ROAD = shapely.box(-60, -60, 60, 60)


def targets(gt=STRAIGHT, boxes=(), cls=(), drivable=BIG_ROAD, mask=None, complete=True):
    """One-sample PlanningTargets; each obstacle box [5] (or [T, 5]) stays for every step."""
    k = max(len(boxes), 1)
    b = np.zeros((1, T, k, 5))
    c = np.zeros((1, T, k), np.int64)
    m = np.zeros((1, T, k), bool)
    for j, (bx, cl) in enumerate(zip(boxes, cls)):
        b[0, :, j] = bx
        c[0, :, j] = int(cl)
        m[0, :, j] = True
    fm = np.ones((1, T), bool) if mask is None else np.asarray(mask, bool)[None]
    return PlanningTargets(np.asarray(gt, float)[None], fm, b, c, m, np.array([complete]), (drivable,))


def stack(*tgs):
    """Concatenate one-sample targets into a batch (same K)."""
    return PlanningTargets(
        *(
            np.concatenate([getattr(t, f) for t in tgs])
            for f in ("ego_future", "ego_future_mask", "obstacle_boxes", "obstacle_cls", "obstacle_mask", "complete")
        ),
        tuple(g for t in tgs for g in t.drivable),
    )


# ---- DACR ----------------------------------------------------------------------------------


def test_straight_boundary_inside_and_outside():
    # Drivable area: everything left of the line y = -3 (a road edge 3 m to the right).
    road = shapely.box(-60, -3, 60, 60)
    inside = STRAIGHT.copy()  # footprint spans y = +-0.925: inside
    drifting = STRAIGHT.copy()
    drifting[3:, 1] = [-2.0, -2.5, -3.5]  # right edge at y - 0.925: -2.925 (in), -3.425, -4.425 (out)
    tg = stack(targets(drivable=road), targets(drivable=road))
    res = drivable_conflict(np.stack([inside, drifting]), tg)
    np.testing.assert_array_equal(res.value, [[0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 1, 1]])
    agg = aggregate(res, "stp3")
    assert agg.columns["1s"] == 0 and agg.columns["2s"] == 0
    assert agg.columns["3s"] == pytest.approx(2 / 12)


def test_dacr_excludes_steps_where_gt_also_leaves_the_road():
    road = shapely.box(-60, -3, 60, 60)
    gt = STRAIGHT.copy()
    gt[5, 1] = -4.0  # the logged car itself leaves the polygon at the last step
    plan = STRAIGHT.copy()
    plan[4:, 1] = -4.0
    res = drivable_conflict(plan[None], targets(gt=gt, drivable=road))
    np.testing.assert_array_equal(res.value[0], [0, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(res.extra["gt_conflict"][0], [0, 0, 0, 0, 0, 1])


def test_axis_aligned_and_heading_aligned_footprints_differ_on_a_turn():
    # Road edge at y = 2.9. The plan turns left in place at the end: last waypoint (10, 0.5),
    # heading +90 deg (from (10, 0)). Rotated, the footprint's front reaches 0.5 + 0.5 + 2.042 =
    # 3.04 > 2.9; axis-aligned it spans y = 0.5 +- 0.925 only.
    road = shapely.box(-60, -60, 60, 2.9)
    plan = np.array([[2, 0], [4, 0], [6, 0], [8, 0], [10, 0], [10, 0.5]], float)
    tg = targets(drivable=road)
    np.testing.assert_array_equal(drivable_conflict(plan[None], tg).value[0], [0] * 6)
    np.testing.assert_array_equal(drivable_conflict(plan[None], tg, heading_aligned=True).value[0], [0, 0, 0, 0, 0, 1])


def test_polygon_with_a_hole_counts_the_hole_as_off_road():
    hole = shapely.box(9, -2, 13, 2)  # a traffic island straddling the path at x = 9..13
    road = shapely.Polygon(shapely.box(-60, -60, 60, 60).exterior.coords, [hole.exterior.coords])
    gt = np.stack([np.arange(1, T + 1) * 2.0, np.full(T, 6.0)], -1)  # GT drives beside the island
    res = drivable_conflict(STRAIGHT[None], targets(gt=gt, drivable=road))
    # Footprint x-range at waypoint x: [x + 0.5 - 2.042, x + 0.5 + 2.042]; overlaps 9..13 for x = 8, 10, 12.
    np.testing.assert_array_equal(res.value[0], [0, 0, 0, 1, 1, 1])


def test_missing_drivable_makes_the_sample_unscorable_not_zero():
    tg = stack(targets(drivable=None), targets(drivable=shapely.box(-60, -3, 60, 60)))
    plan = np.stack([STRAIGHT, STRAIGHT + [0, -3.0]])
    res = drivable_conflict(plan, tg)
    np.testing.assert_array_equal(res.sample_valid, [False, True])
    agg = aggregate(res, "stp3")
    assert agg.num_unscorable == 1 and agg.num_scored == 1 and agg.columns["3s"] == 1.0


# ---- collisions ----------------------------------------------------------------------------


TURN_LEFT = np.array([[2, 0], [4, 0.2], [6, 0.8], [7.5, 2], [8, 3], [8, 4]], float)


def test_parked_car_hit_only_by_turning_plan_in_box_variant():
    # Last waypoint (8, 4) heading +90 deg (from (8, 3)): the rotated box spans y up to
    # 4 + 0.5 + 2.042 = 6.54 and overlaps the car at y >= 7.2 - 0.9 = 6.3. The grid variant never
    # rotates the ego box, whose lateral extent at (8, 4) ends near y = 4.9: no hit there.
    car = [8.0, 7.2, 0.0, 4.0, 1.8]
    tg = targets(boxes=[car], cls=[AgentClass.VEHICLE])
    np.testing.assert_array_equal(collision_box(TURN_LEFT[None], tg).value[0], [0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(collision_grid(TURN_LEFT[None], tg).value[0], [0] * 6)
    np.testing.assert_array_equal(collision_grid(TURN_LEFT[None], tg, variant="uniad").value[0], [0] * 6)


def test_gt_colliding_steps_are_excluded_but_stay_in_the_denominator():
    # Obstacle A sits on the GT path at x = 8 (steps 4 and 5 overlap it); the plan follows GT.
    # Obstacle B sits 3 m to the left at x = 12, only the plan swerves into it at step 6.
    a = [8.5, 0.0, 0.0, 1.0, 1.0]
    b = [12.5, 3.0, 0.0, 1.0, 1.0]
    plan = STRAIGHT.copy()
    plan[5] = [12.0, 3.0]
    tg = targets(boxes=[a, b], cls=[AgentClass.VEHICLE, AgentClass.PEDESTRIAN])
    for res in (collision_box(plan[None], tg), collision_grid(plan[None], tg)):
        assert res.extra["gt_collision"][0, 3] and res.extra["gt_collision"][0, 4]
        np.testing.assert_array_equal(res.value[0], [0, 0, 0, 0, 0, 1])
        assert aggregate(res, "stp3").columns["3s"] == pytest.approx(1 / 6)


def test_class_filters_of_the_grid_variants():
    ped = [6.5, 0.0, 0.0, 0.6, 0.6]
    plan = STRAIGHT[None]
    gt = np.stack([np.arange(1, T + 1) * 2.0, np.full(T, 10.0)], -1)  # GT far to the left
    for cls, vad, uniad, box in [(AgentClass.PEDESTRIAN, 1, 0, 1), (AgentClass.CYCLIST, 1, 1, 1), (AgentClass.OTHER, 0, 0, 1)]:
        tg = targets(gt=gt, boxes=[ped], cls=[cls])
        assert collision_grid(plan, tg).value[0, 2] == vad, cls
        assert collision_grid(plan, tg, variant="uniad").value[0, 2] == uniad, cls
        assert collision_box(plan, tg).value[0, 2] == box, cls


def test_empty_obstacle_sets_never_collide():
    tg = targets()
    assert collision_box(TURN_LEFT[None], tg).value.sum() == 0
    assert collision_grid(TURN_LEFT[None], tg).value.sum() == 0


def test_sparsedrive_heading_rules():
    h = sparsedrive_heading(TURN_LEFT[None])[0]
    assert h[0] == pytest.approx(np.arctan2(0.2, 4.0))  # origin -> waypoint 2
    assert h[-1] == pytest.approx(np.pi / 2)  # last: waypoint 5 -> 6
    assert (sparsedrive_heading(np.full((1, T, 2), 0.1)) == 0).all()  # nearly static: forward
    stop = STRAIGHT.copy()
    stop[4:] = stop[3]  # stands still from step 4 on
    h = sparsedrive_heading(stop[None])[0]
    assert h[-1] == 0.0  # keeps the previous heading
    assert sparsedrive_heading(stop[None], lidar_zero_motion=True)[0, -1] == pytest.approx(-np.pi / 2)


# ---- L2 and protocols --------------------------------------------------------------------


def test_cumulative_stp3_versus_per_step_uniad():
    errors = np.arange(1.0, T + 1)  # known per-step errors of 1..6 m
    plan = STRAIGHT + np.stack([np.zeros(T), errors], -1)
    incomplete_mask = [1, 1, 1, 1, 0, 0]
    tg = stack(targets(), targets(mask=incomplete_mask, complete=False))
    res = l2_error(np.stack([plan, plan]), tg)
    np.testing.assert_allclose(res.value[0], errors)
    stp3 = aggregate(res, "stp3")
    assert stp3.num_scored == 1 and stp3.num_skipped_incomplete == 1
    assert [stp3.columns[k] for k in ("1s", "2s", "3s", "avg")] == pytest.approx([1.5, 2.5, 3.5, 2.5])
    uniad = aggregate(res, "uniad")  # both samples; the incomplete one's step 6 counts as 0
    assert [uniad.columns[k] for k in ("1s", "2s", "3s")] == pytest.approx([2.0, 4.0, 3.0])
    assert uniad.columns["avg"] == pytest.approx(3.0)


# ---- frames, batching, bad input ------------------------------------------------------------


def test_lidar_frame_scene_scores_identically_to_the_ego_frame_scene():
    # The same scene written in the nuScenes lidar frame (x right, y forward), then read back
    # the way a user would: every metric must be bit-identical.
    rng = np.random.default_rng(3)
    road = shapely.Polygon(shapely.box(-40, -6, 40, 40).exterior.coords, [shapely.box(10, 3, 14, 5).exterior.coords])
    boxes = np.stack(
        [rng.uniform(0, 20, 12), rng.uniform(-5, 5, 12), rng.uniform(-3, 3, 12), rng.uniform(0.5, 5, 12), rng.uniform(0.5, 2, 12)], -1
    )
    cls = rng.integers(0, 4, 12)
    tg_ego = targets(boxes=list(boxes), cls=list(cls), drivable=road)
    plan = TURN_LEFT + rng.normal(0, 0.3, TURN_LEFT.shape)

    lidar_boxes = np.concatenate([ego_to_lidar(boxes[:, :2]), ego_yaw_to_lidar(boxes[:, 2:3]), boxes[:, 3:]], -1)
    lidar_road = shapely.transform(road, ego_to_lidar)
    lidar_plan, lidar_gt = ego_to_lidar(plan), ego_to_lidar(STRAIGHT)
    back_boxes = np.concatenate([lidar_to_ego(lidar_boxes[:, :2]), lidar_yaw_to_ego(lidar_boxes[:, 2:3]), lidar_boxes[:, 3:]], -1)
    tg_lidar = targets(
        gt=lidar_to_ego(lidar_gt), boxes=list(back_boxes), cls=list(cls), drivable=shapely.transform(lidar_road, lidar_to_ego)
    )

    a = compute_metrics(plan[None], tg_ego)
    b = compute_metrics(lidar_to_ego(lidar_plan)[None], tg_lidar)
    assert sum(r.value.sum() for k, r in a.items() if k != "l2") > 0  # the scene exercises hits
    for name in a:
        np.testing.assert_array_equal(a[name].value, b[name].value, err_msg=name)


def test_batch_equals_one_sample_at_a_time():
    rng = np.random.default_rng(5)
    tgs, plans = [], []
    for _ in range(7):
        boxes = np.stack(
            [rng.uniform(0, 14, 5), rng.uniform(-3, 3, 5), rng.uniform(-3, 3, 5), rng.uniform(0.5, 5, 5), rng.uniform(0.5, 2, 5)], -1
        )
        tgs.append(targets(boxes=list(boxes), cls=list(rng.integers(0, 4, 5)), drivable=shapely.box(-50, -2, 50, 50)))
        plans.append(STRAIGHT + rng.normal(0, 1.0, STRAIGHT.shape))
    batch = compute_metrics(np.stack(plans), stack(*tgs), cfg=PlanningMetricConfig(chunk_samples=3))
    for i in range(7):
        single = compute_metrics(plans[i][None], tgs[i])
        for name in single:
            np.testing.assert_array_equal(batch[name].value[i], single[name].value[0], err_msg=name)


def test_nan_plans_and_bad_shapes_raise_one_line_errors():
    tg = targets()
    bad = STRAIGHT.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ContractError, match="plans: expected finite values"):
        l2_error(bad[None], tg)
    with pytest.raises(ContractError, match=r"plans: expected shape"):
        collision_box(STRAIGHT[None, :4], tg)
    with pytest.raises(ContractError, match="obstacle_boxes: expected positive length"):
        targets(boxes=[[1, 1, 0, 0.0, 1]], cls=[0])


# ---- properties --------------------------------------------------------------------------

coords = st.floats(-30, 30, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.tuples(coords, coords), min_size=T, max_size=T),
    st.lists(st.tuples(coords, coords, st.floats(-3.2, 3.2), st.floats(0.3, 8), st.floats(0.3, 3)), max_size=6),
    st.floats(1.0, 20.0),
)
def test_properties_of_random_scenes(traj, obstacles, hole):
    plan = np.array(traj, dtype=float)
    outer = shapely.box(-40, -40, 40, 40)
    road = shapely.Polygon(outer.exterior.coords, [shapely.box(-hole / 2, 5, hole / 2, 5 + hole).exterior.coords])
    tg = targets(gt=plan, boxes=list(obstacles), cls=[AgentClass.VEHICLE] * len(obstacles), drivable=road)
    res = compute_metrics(plan[None], tg)
    # Following the GT exactly: zero error, and nothing the GT itself does can count against it.
    assert res["l2"].value.max() == 0
    for name, r in res.items():
        assert set(np.unique(r.value)) <= {0.0, 1.0} or name == "l2"
        assert r.value.sum() == 0, name
    # Moving the plan never creates NaN and keeps rates binary.
    moved = compute_metrics((plan + 1.7)[None], tg)
    for name, r in moved.items():
        assert np.isfinite(r.value).all(), name
    assert moved["l2"].value == pytest.approx(np.full((1, T), np.hypot(1.7, 1.7)))


def _brute_force_grid(plan, boxes, cfg=PlanningMetricConfig()):
    """The obvious ST-P3 implementation: paint a full 200 x 200 grid per step with cv2."""
    import cv2

    from uncad.geometry import box_corners
    from uncad.metrics.planning import _ego_cell_pattern

    n, r = cfg.grid_size, cfg.grid_resolution
    b = -cfg.grid_half_extent + r / 2
    pat = _ego_cell_pattern(cfg)
    out = np.zeros(T, bool)
    for t in range(T):
        img = np.zeros((n, n), np.uint8)
        for box in boxes:
            c = box_corners(*box)
            verts = np.stack([np.round((-c[:, 1] - b + r / 2) / r), np.round((-c[:, 0] - b + r / 2) / r)], -1)
            cv2.fillPoly(img, [verts.astype(np.int32)], 1)
        rows = np.clip(np.trunc(n - (plan[t, 0] / r + pat[:, 0])), 0, n - 1).astype(int)
        cols = np.clip(np.trunc(-plan[t, 1] / r + pat[:, 1]), 0, n - 1).astype(int)
        out[t] = img[rows, cols].any()
    return out


def test_grid_border_obstacles_and_off_grid_waypoints_match_a_full_raster():
    # Obstacles straddling the +-50 m grid edge (OpenCV clips their outline there) and waypoints
    # beyond the edge (their cells are clipped onto the border, as in the references).
    rng = np.random.default_rng(7)
    far_gt = np.stack([np.zeros(T), np.full(T, -30.0)], -1)  # GT well away from everything
    hits = 0
    for _ in range(30):
        plan = np.stack([np.linspace(44, 56, T) + rng.normal(0, 1, T), rng.normal(0, 2, T)], -1)
        boxes = [[rng.uniform(46, 54), rng.uniform(-4, 4), rng.uniform(-3, 3), rng.uniform(1, 8), rng.uniform(0.5, 3)] for _ in range(4)]
        tg = targets(gt=far_gt, boxes=boxes, cls=[AgentClass.VEHICLE] * 4)
        res = collision_grid(plan[None], tg)
        np.testing.assert_array_equal(res.value[0].astype(bool), _brute_force_grid(plan, boxes))
        hits += int(res.value.sum())
    assert hits > 20  # the scenes do exercise collisions at the border


@settings(max_examples=25, deadline=None)
@given(st.integers(0, T - 1), st.integers(0, 1), st.sampled_from([np.nan, np.inf, -np.inf]))
def test_any_non_finite_plan_value_is_refused_by_every_metric(step, axis, bad):
    plan = STRAIGHT.copy()
    plan[step, axis] = bad
    tg = targets(boxes=[[6.0, 0.0, 0.0, 4.0, 1.8]], cls=[AgentClass.VEHICLE])
    for fn in (l2_error, collision_box, collision_grid, drivable_conflict):
        with pytest.raises(ContractError, match="planning metrics.plans: expected finite values"):
            fn(plan[None], tg)
