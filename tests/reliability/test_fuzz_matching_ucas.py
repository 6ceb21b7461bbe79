"""Fuzzing the map matcher and UCAS with adversarial geometry.

Allowed outcomes: a correct value (checked by properties that hold for every input) or
:class:`uncad.errors.ContractError`; never another exception, never NaN in an output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from uncad.errors import ContractError
from uncad.model.matching import equivalent_orders, match_map
from uncad.predictions import AgentPrediction, MapPrediction
from uncad.scene import MapClass
from uncad.select import UCASConfig, select_trajectory

from ._fuzz import bad_float, fuzz, polylines

ROI = ((-30.0, 30.0), (-15.0, 15.0))
P = 6  # points per element: small keeps the examples cheap, the code paths are the same


def _element(draw) -> np.ndarray:
    """One element of P points: resampled from an adversarial polyline (or a ring)."""
    line = draw(polylines(min_points=1, max_points=P, scale=35.0))
    idx = np.linspace(0, len(line) - 1, P).round().astype(int)
    return line[idx]


@st.composite
def match_case(draw):
    b = draw(st.integers(1, 3))
    q = draw(st.integers(1, 6))
    g = draw(st.integers(0, 5))
    identical = draw(st.booleans())  # every query predicts the same element
    preds = np.stack([np.stack([_element(draw) for _ in range(q)]) for _ in range(b)])
    if identical:
        preds[:] = preds[:, :1]
    gts = np.stack([np.stack([_element(draw) for _ in range(g)]) for _ in range(b)]) if g else np.zeros((b, 0, P, 2))
    cls = np.array(draw(st.lists(st.sampled_from([0, 1, 2]), min_size=b * g, max_size=b * g)), dtype=np.int64).reshape(b, g)
    mask = np.array(draw(st.lists(st.booleans(), min_size=b * g, max_size=b * g)), dtype=bool).reshape(b, g)
    # Rings of crossings sometimes repeat their first point, as resampled closed outlines do.
    if g and draw(st.booleans()):
        gts[..., -1, :] = gts[..., 0, :]
    logits = np.array(draw(st.lists(st.floats(-30, 30), min_size=b * q * 3, max_size=b * q * 3))).reshape(b, q, 3)
    return preds, logits, gts, cls, mask


@given(case=match_case())
@fuzz()
def test_match_map_assigns_each_gt_once_in_an_equivalent_order(case, tally):
    tally["fuzz/matcher"] += 1
    preds, logits, gts, cls, mask = case
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    m = match_map(t(preds), t(logits), t(gts), torch.as_tensor(cls), torch.as_tensor(mask), ROI)
    b, q = preds.shape[:2]
    for s in range(b):
        sel = m.batch == s
        # Hungarian matching pairs min(Q, real GT) elements, each query and each GT at most once.
        assert int(sel.sum()) == min(q, int(mask[s].sum()))
        assert len(set(m.pred[sel].tolist())) == int(sel.sum()) and len(set(m.gt[sel].tolist())) == int(sel.sum())
        assert all(mask[s, g] for g in m.gt[sel].tolist())
    assert torch.isfinite(m.target).all()
    for k in range(m.num):  # the target is the GT element in one of its equivalent orders
        s, g = int(m.batch[k]), int(m.gt[k])
        orders, valid = equivalent_orders(t(gts[s, g]), torch.tensor(cls[s, g] == int(MapClass.PED_CROSSING)))
        assert (orders[valid] - m.target[k]).abs().amax(dim=(-1, -2)).min() <= 1e-5


@given(case=match_case(), bad=bad_float, where=st.sampled_from(["points", "logits"]))
@fuzz(0.3)
def test_match_map_refuses_non_finite_predictions(case, bad, where, tally):
    tally["fuzz/matcher-nonfinite"] += 1
    preds, logits, gts, cls, mask = case
    if where == "points":
        preds = preds.copy()
        preds[0, 0, 0, 0] = bad
    else:
        logits = logits.copy()
        logits[0, 0, 0] = bad
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    if not mask.any():  # nothing to match: the empty match, whatever the predictions hold
        assert match_map(t(preds), t(logits), t(gts), torch.as_tensor(cls), torch.as_tensor(mask), ROI).num == 0
        return
    with pytest.raises(ContractError, match="finite"):
        match_map(t(preds), t(logits), t(gts), torch.as_tensor(cls), torch.as_tensor(mask), ROI)


# ----------------------------------------------------------------------------------------------
# UCAS
# ----------------------------------------------------------------------------------------------


@st.composite
def ucas_case(draw):
    b = draw(st.integers(1, 2))
    n = draw(st.integers(1, 5))
    t = draw(st.integers(1, 6))
    kind = draw(st.sampled_from(["random", "identical", "zero", "huge"]))
    traj = np.cumsum(np.array(draw(st.lists(st.floats(-6, 6), min_size=b * n * t * 2, max_size=b * n * t * 2))).reshape(b, n, t, 2), axis=2)
    if kind == "identical":
        traj[:] = traj[:, :1]
    elif kind == "zero":  # a standing ego: every waypoint at the origin
        traj[:] = 0.0
    elif kind == "huge":
        traj = traj * 1e5
    logits = np.array(draw(st.lists(st.floats(-5, 5), min_size=b * n, max_size=b * n))).reshape(b, n)
    if draw(st.booleans()):
        logits[:] = 0.0  # all scores tie
    m = draw(st.integers(0, 4))
    pts = np.stack([np.stack([_element(draw) for _ in range(m)]) for _ in range(b)]) if m else np.zeros((b, 0, P, 2))
    scale = np.array(
        draw(st.lists(st.sampled_from([1e-5 * 60, 0.05, 0.5, 3.0, 600.0]), min_size=b * m * P * 2, max_size=b * m * P * 2))
    ).reshape(b, m, P, 2)
    map_logits = np.array(draw(st.lists(st.floats(-10, 10), min_size=b * m * 3, max_size=b * m * 3))).reshape(b, m, 3)
    a = draw(st.integers(0, 3))
    boxes = np.zeros((b, a, 5))
    motion = np.zeros((b, a, 2, t, 2))
    if a:
        on_ego = draw(st.booleans())  # agents exactly on the ego (centre at the origin, same heading)
        boxes[..., :2] = (
            0.0 if on_ego else np.array(draw(st.lists(st.floats(-20, 20), min_size=b * a * 2, max_size=b * a * 2))).reshape(b, a, 2)
        )
        boxes[..., 2] = np.array(draw(st.lists(st.floats(-4, 4), min_size=b * a, max_size=b * a))).reshape(b, a)
        boxes[..., 3:] = np.array(draw(st.lists(st.sampled_from([0.0, 0.3, 4.5, 12.0]), min_size=b * a * 2, max_size=b * a * 2))).reshape(
            b, a, 2
        )
        motion[:] = boxes[:, :, None, None, :2] + np.linspace(0, 1, t)[None, None, None, :, None] * draw(st.floats(-10, 10))
    agent_logits = np.array(draw(st.lists(st.floats(-5, 5), min_size=b * a * 4, max_size=b * a * 4))).reshape(b, a, 4)
    map_mask = np.array(draw(st.lists(st.booleans(), min_size=b * m, max_size=b * m)), dtype=bool).reshape(b, m)
    family = draw(st.sampled_from(["vad", "sparsedrive", "cas"]))
    return traj, logits, pts, scale, map_logits, boxes, agent_logits, motion, map_mask, family


def _ucas_inputs(case):
    traj, logits, pts, scale, map_logits, boxes, agent_logits, motion, map_mask, family = case
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    cfg = {"vad": UCASConfig.vad(), "sparsedrive": UCASConfig.sparsedrive(), "cas": UCASConfig.cas()}[family]
    mp = MapPrediction(points=f(pts), logits=f(map_logits), scale=f(scale))
    ag = AgentPrediction(boxes=f(boxes), logits=f(agent_logits), motion=f(motion), motion_logits=torch.zeros(motion.shape[:3]))
    return f(traj), f(logits), mp, ag, cfg, torch.as_tensor(map_mask)


@given(case=ucas_case())
@fuzz()
def test_ucas_picks_a_least_cost_candidate_without_nan(case, tally):
    tally["fuzz/ucas"] += 1
    traj, logits, mp, ag, cfg, map_mask = _ucas_inputs(case)
    sel = select_trajectory(traj, logits, mp, ag, cfg, map_mask=map_mask)
    b, n = logits.shape
    for name in ("min_nll", "bd_min_dist", "rescored_logits", "traj"):
        assert not torch.isnan(getattr(sel, name)).any(), name
    assert ((sel.index >= 0) & (sel.index < n)).all()
    rows = torch.arange(b)
    assert torch.equal(sel.traj, traj[rows, sel.index])
    # the chosen candidate has the fewest counted hits and, among those, the best logit
    assert torch.equal(sel.num_col[rows, sel.index], sel.num_col.amin(-1))
    best = torch.where(sel.kept, logits, torch.full_like(logits, -math.inf)).amax(-1)
    assert torch.equal(logits[rows, sel.index], best)
    if (traj == traj[:, :1]).all():  # identical candidates have identical terms: all are kept
        assert sel.kept.all() and torch.equal(sel.index, logits.argmax(-1))


@given(case=ucas_case(), bad=bad_float, where=st.sampled_from(["traj", "logits", "points", "boxes", "motion"]))
@fuzz(0.3)
def test_ucas_refuses_non_finite_inputs(case, bad, where, tally):
    tally["fuzz/ucas-nonfinite"] += 1
    traj, logits, mp, ag, cfg, map_mask = _ucas_inputs(case)
    target = {"traj": traj, "logits": logits, "points": mp.points, "boxes": ag.boxes, "motion": ag.motion}[where]
    if target.numel() == 0:
        return
    target.view(-1)[0] = bad
    uses = {"points": cfg.use_boundary or cfg.use_uncertainty, "boxes": cfg.use_agents, "motion": cfg.use_agents}.get(where, True)
    if not uses:  # an input the configuration never reads cannot poison the result
        sel = select_trajectory(traj, logits, mp, ag, cfg, map_mask=map_mask)
        assert not torch.isnan(sel.rescored_logits).any()
        return
    with pytest.raises(ContractError):
        select_trajectory(traj, logits, mp, ag, cfg, map_mask=map_mask)
