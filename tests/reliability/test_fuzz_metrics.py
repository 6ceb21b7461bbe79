"""Fuzzing every registered planning metric, the protocols, map AP and calibration.

Allowed outcomes: a correct value (rates in {0, 1} per step, distances >= 0, AP in [0, 1]) or
:class:`uncad.errors.ContractError`; never another exception, never NaN where a value is due.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st

from uncad.errors import ContractError
from uncad.metrics.calibration import calibration, match_points
from uncad.metrics.map import map_ap
from uncad.metrics.planning import PlanningMetricConfig, PlanningTargets
from uncad.metrics.registry import compute_metrics, get_metric, metric_names
from uncad.metrics.results import Protocol, aggregate

from ._fuzz import bad_float, fuzz, polygon_rings, polylines

T = 6


@st.composite
def drivable(draw):
    """None, an ordinary box, a box with a hole, a bow-tie (invalid, self-intersecting), a
    zero-area sliver, an empty polygon or a MultiPolygon of those."""
    kind = draw(st.sampled_from(["none", "box", "hole", "bowtie", "zero", "empty", "multi"]))
    if kind == "none":
        return None
    if kind == "empty":
        return shapely.Polygon()
    if kind == "hole":
        r = draw(st.floats(3, 60))
        inner = draw(st.floats(0.5, 0.9)) * r
        return shapely.Polygon(
            [(-r, -r), (r, -r), (r, r), (-r, r)], holes=[[(-inner, -inner), (inner, -inner), (inner, inner), (-inner, inner)]]
        )
    if kind == "multi":
        parts = [shapely.Polygon(draw(polygon_rings())) for _ in range(draw(st.integers(1, 3)))]
        return shapely.MultiPolygon([p for p in parts if p.geom_type == "Polygon"])
    ring = draw(polygon_rings())
    if kind == "zero":
        ring = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    return shapely.Polygon(ring)


@st.composite
def planning_case(draw):
    n = draw(st.integers(1, 3))
    k = draw(st.integers(0, 4))
    kind = draw(st.sampled_from(["random", "zero", "huge", "gt"]))
    steps = np.array(draw(st.lists(st.floats(-5, 8), min_size=n * T * 2, max_size=n * T * 2))).reshape(n, T, 2)
    fut = np.cumsum(steps, 1)
    plans = np.cumsum(np.array(draw(st.lists(st.floats(-5, 8), min_size=n * T * 2, max_size=n * T * 2))).reshape(n, T, 2), 1)
    if kind == "zero":  # zero-length trajectories: the ego never moves
        plans[:] = 0.0
        fut[:] = 0.0 if draw(st.booleans()) else fut
    elif kind == "huge":
        plans = plans * 1e6
    elif kind == "gt":
        plans = fut.copy()
    mask = np.array(draw(st.lists(st.booleans(), min_size=n * T, max_size=n * T)), dtype=bool).reshape(n, T)
    boxes = np.zeros((n, T, k, 5))
    if k:
        on_ego = draw(st.booleans())  # obstacles exactly on the ego's planned positions
        centres = (
            np.repeat(plans[:, :, None], k, 2)
            if on_ego
            else np.array(draw(st.lists(st.floats(-60, 60), min_size=n * T * k * 2, max_size=n * T * k * 2))).reshape(n, T, k, 2)
        )
        boxes[..., :2] = centres
        boxes[..., 2] = np.array(draw(st.lists(st.floats(-7, 7), min_size=n * T * k, max_size=n * T * k))).reshape(n, T, k)
        boxes[..., 3:] = np.array(
            draw(st.lists(st.sampled_from([0.01, 0.5, 4.5, 20.0]), min_size=n * T * k * 2, max_size=n * T * k * 2))
        ).reshape(n, T, k, 2)
    cls = np.array(draw(st.lists(st.integers(0, 3), min_size=n * T * k, max_size=n * T * k)), dtype=np.int64).reshape(n, T, k)
    omask = np.array(draw(st.lists(st.booleans(), min_size=n * T * k, max_size=n * T * k)), dtype=bool).reshape(n, T, k)
    complete = np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n)), dtype=bool)
    targets = PlanningTargets(fut, mask, boxes, cls, omask, complete, tuple(draw(drivable()) for _ in range(n)))
    return plans, targets


@given(case=planning_case())
@fuzz()
def test_every_planning_metric_gives_finite_values_and_protocols_aggregate(case, tally):
    tally["fuzz/planning-metrics"] += 1
    plans, targets = case
    results = compute_metrics(plans, targets)
    assert set(results) == set(metric_names())
    for name, res in results.items():
        assert res.value.shape == (targets.num_samples, T), name
        assert np.isfinite(res.value).all(), name
        if get_metric(name).percent:
            assert np.isin(res.value, (0.0, 1.0)).all(), name
        else:
            assert (res.value >= 0).all(), name
        for protocol in Protocol:
            agg = aggregate(res, protocol)
            for label, v in agg.columns.items():  # a column is undefined only when nobody was scored
                assert np.isfinite(v) == (agg.num_scored > 0), (name, protocol, label, agg)
                assert not np.isfinite(v) or v >= 0
    if (plans == targets.ego_future).all():  # the GT plan itself: no error, no conflict the GT lacks
        for name, res in results.items():
            assert (res.value == 0).all(), name


@given(case=planning_case(), bad=bad_float)
@fuzz(0.3)
def test_planning_metrics_refuse_non_finite_plans(case, bad, tally):
    tally["fuzz/planning-metrics-nonfinite"] += 1
    plans, targets = case
    plans = plans.copy()
    plans[-1, -1, 0] = bad
    for name in metric_names():
        with pytest.raises(ContractError):
            get_metric(name).fn(plans, targets, PlanningMetricConfig())


@st.composite
def map_case(draw):
    b = draw(st.integers(1, 3))
    m = draw(st.integers(0, 5))
    p = 5
    pts = np.stack(
        [
            np.stack([_resampled(draw(polylines(min_points=1, max_points=6)), p) for _ in range(m)]) if m else np.zeros((0, p, 2))
            for _ in range(b)
        ]
    )
    if m and draw(st.booleans()):
        pts[:] = pts[:, :1]  # every prediction identical
    scores = np.array(draw(st.lists(st.sampled_from([0.0, 0.2, 0.5, 0.9, 1.0]), min_size=b * m * 3, max_size=b * m * 3))).reshape(b, m, 3)
    scale = np.array(draw(st.lists(st.sampled_from([6e-4, 0.1, 1.0, 600.0]), min_size=b * m * p * 2, max_size=b * m * p * 2))).reshape(
        b, m, p, 2
    )
    gts, gcls = [], []
    for _ in range(b):
        g = draw(st.integers(0, 4))
        gts.append(np.stack([_resampled(draw(polylines(min_points=1, max_points=6)), p) for _ in range(g)]) if g else np.zeros((0, p, 2)))
        gcls.append(np.array(draw(st.lists(st.integers(0, 2), min_size=g, max_size=g)), dtype=np.int64))
    return pts, scores, scale, gts, gcls


def _resampled(line: np.ndarray, p: int) -> np.ndarray:
    return line[np.linspace(0, len(line) - 1, p).round().astype(int)]


@given(case=map_case())
@fuzz()
def test_map_ap_and_calibration_are_bounded(case, tally):
    tally["fuzz/map-ap+calibration"] += 1
    pts, scores, scale, gts, gcls = case
    res = map_ap(pts, scores, gts, gcls)
    for c, n_gt in res.num_gt.items():
        v = res.ap_class[c]
        # AP is undefined (NaN, None in JSON) exactly where a class has no GT element
        assert np.isnan(v) if n_gt == 0 else 0.0 <= v <= 1.0, (c, n_gt, v)
    cal = calibration(match_points(pts, scale, scores, gts, gcls))
    for c, n in cal.num_points.items():
        assert np.isnan(cal.nll[c]) == (n == 0), c
        for k, (emp, nom) in cal.coverage[c].items():
            assert 0.0 < nom < 1.0 and (np.isnan(emp) if n == 0 else 0.0 <= emp <= 1.0)
    for row in cal.reliability:
        assert all(np.isfinite(x) for x in row)


@given(case=map_case(), bad=bad_float, where=st.sampled_from(["points", "scale"]))
@fuzz(0.3)
def test_map_metrics_refuse_non_finite_predictions(case, bad, where, tally):
    tally["fuzz/map-metrics-nonfinite"] += 1
    pts, scores, scale, gts, gcls = case
    if not pts.size:
        return
    if where == "points":
        pts = pts.copy()
        pts.reshape(-1)[0] = bad
        with pytest.raises(ContractError):
            map_ap(pts, scores, gts, gcls)
    else:
        scale = scale.copy()
        scale.reshape(-1)[0] = bad
    with pytest.raises(ContractError):
        match_points(pts, scale, scores, gts, gcls)
