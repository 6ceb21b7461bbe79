"""Agent motion metrics (uncad.metrics.motion): hand-built cases with answers known by
construction, the matching shared with the detection metrics, bad inputs, GT-as-prediction on
real-val, and ``uncad eval`` of a shipped checkpoint on a few real samples."""

from __future__ import annotations

import json

import numpy as np
import pytest

from uncad.errors import ContractError
from uncad.metrics.detection import DetectionConfig, detection_metrics
from uncad.metrics.motion import MotionConfig, gt_motion, motion_metrics
from uncad.scene import STEP_SECONDS, AgentClass

T = 6
TIME = STEP_SECONDS * np.arange(1, T + 1)  # 0.5 ... 3.0 s
V = int(AgentClass.VEHICLE)


def _line(x0, y0, vx, vy=0.0):
    """Centres [T, 2] of an agent at (x0, y0) moving at (vx, vy) m/s."""
    return np.stack([x0 + vx * TIME, y0 + vy * TIME], -1)


def _gt(*agents, invalid=()):
    """One sample's GT from (x, y, vx, vy) per agent; ``invalid``: (agent, step) pairs masked out."""
    boxes = np.array([[x, y, 0.0, 4.0, 2.0] for x, y, _, _ in agents]).reshape(-1, 5)
    fut = np.stack([_line(x, y, vx, vy) for x, y, vx, vy in agents]).reshape(-1, T, 2)
    mask = np.ones((len(agents), T), bool)
    for a, t in invalid:
        mask[a, t] = False
    vel = np.array([[vx, vy] for _, _, vx, vy in agents]).reshape(-1, 2)
    return [boxes], [fut], [mask], [vel]


def _pred(centres, score, modes, logits, velocity=None):
    """One sample's predictions: per agent a centre, a vehicle score, modes [K, T, 2] and logits [K]."""
    a = len(centres)
    boxes = np.zeros((1, a, 5))
    boxes[0, :, :2], boxes[0, :, 3:] = centres, (4.0, 2.0)
    scores = np.zeros((1, a, len(AgentClass)))
    scores[0, :, V] = score
    motion = np.stack(modes)[None]
    out = dict(pred_boxes=boxes, pred_scores=scores, pred_motion=motion, pred_motion_logits=np.array(logits, float)[None])
    if velocity is not None:
        out["pred_velocity"] = np.array(velocity, float)[None]
    return out


def _score(pred, gt, **kw):
    return motion_metrics(
        pred["pred_boxes"], pred["pred_scores"], pred["pred_motion"], pred["pred_motion_logits"], *gt, **pred_extra(pred), **kw
    )


def pred_extra(pred):
    return {"pred_velocity": pred["pred_velocity"]} if "pred_velocity" in pred else {}


def test_top_mode_static_second_exact_min_zero_top1_and_static_six_metres():
    """One agent at 2 m/s along x (6 m in 3 s), detected 0.5 m off; its top mode stands still, the
    second is exact: min 0, top-1 = static = 6 m at 3 s (ADE: mean of 1..6 m = 3.5 m), CV of the GT
    velocity 0. The 0.5 m detection error does not count: displacements are from each own centre."""
    gt = _gt((10.0, 0.0, 2.0, 0.0))
    c = np.array([10.5, 0.0])
    modes = [np.stack([np.repeat(c[None], T, 0), c + _line(0.0, 0.0, 2.0)])]  # [K=2, T, 2]
    r = _score(_pred([c], 0.9, modes, [[1.0, 0.0]]), gt)
    a = r.all
    assert (r.num_gt, r.num_matched, r.num_scored, r.num_modes, r.num_steps) == (1, 1, 1, 2, T)
    assert (a.num_agents, a.min_ade, a.min_fde) == (1, 0.0, 0.0)
    assert (a.top1_fde, a.static_fde, a.top1_ade, a.static_ade) == pytest.approx((6.0, 6.0, 3.5, 3.5))
    assert (a.cv_gt_velocity_ade, a.cv_gt_velocity_fde, a.miss_rate_2m) == (0.0, 0.0, 0.0)
    assert np.isnan(a.velocity_error) and np.isnan(a.cv_pred_velocity_fde)  # no velocity head
    assert r.moving.num_agents == 1  # 6 m > 3 m
    d = r.to_dict()
    assert d["unit"] == "m" and d["velocity_unit"] == "m/s" and d["all"]["velocity_error"] is None and not d["has_velocity"]
    assert d["all"]["top1_fde"] == 6.0 and d["moving"]["min_fde"] == 0.0 and "oracle" in d["references"]["cv_gt_velocity"]
    json.dumps(d)  # JSON-safe
    # the exact mode on top: top-1 = min = 0; equal logits: the first mode (static) is top-1
    assert _score(_pred([c], 0.9, modes, [[0.0, 1.0]]), gt).all.top1_fde == 0.0
    assert _score(_pred([c], 0.9, modes, [[0.5, 0.5]]), gt).all.top1_fde == pytest.approx(6.0)


def test_velocity_error_and_the_predicted_velocity_reference():
    gt = _gt((10.0, 0.0, 2.0, 0.0))
    c = np.array([10.0, 0.0])
    modes = [np.repeat(c[None, None], T, 1)]  # one static mode
    r = _score(_pred([c], 0.9, modes, [[0.0]], velocity=[[1.0, 0.0]]), gt)  # 1 m/s too slow
    assert r.has_velocity and r.all.velocity_error == pytest.approx(1.0)
    assert (r.all.cv_pred_velocity_ade, r.all.cv_pred_velocity_fde) == pytest.approx((1.75, 3.0))  # half of static's 3.5 / 6
    assert r.to_dict()["all"]["velocity_error"] == pytest.approx(1.0)


def test_unmatched_invalid_future_and_below_threshold_agents_are_not_scored():
    """GT 0 matched and scored; GT 1 has no prediction within 2 m; GT 2 is matched but its future
    has one invalid step; GT 3's only prediction scores 0.3 < 0.4. Only GT 0 is scored, and it is
    parked (not moving)."""
    gt = _gt((10.0, 0.0, 0.0, 0.0), (0.0, 10.0, 3.0, 0.0), (-10.0, 0.0, 2.0, 0.0), (20.0, 5.0, 2.0, 0.0), invalid=[(2, 4)])
    centres = np.array([[10.2, 0.0], [0.0, 13.0], [-10.0, 0.0], [20.0, 5.0]])
    modes = [centres[a][None, None] + np.zeros((1, T, 2)) + [1.0, 0.0] for a in range(4)]  # 1 m ahead of itself, every step
    pred = _pred(centres, np.array([0.9, 0.8, 0.7, 0.3]), modes, np.zeros((4, 1)))
    r = _score(pred, gt)
    assert (r.num_gt, r.num_matched, r.num_scored) == (4, 2, 1)
    assert (r.all.num_agents, r.all.top1_fde, r.all.static_fde, r.all.miss_rate_2m) == (1, 1.0, 0.0, 0.0)
    assert r.moving.num_agents == 0 and r.to_dict()["moving"] == {
        "num_agents": 0,
        **{k: None for k in r.to_dict()["moving"] if k != "num_agents"},
    }
    # the matching is the detection section's: same matched count at the same threshold, inclusive counts equality
    det = detection_metrics(pred["pred_boxes"], pred["pred_scores"], gt[0], [np.full(4, V)])
    assert det.num_tp == r.num_matched
    incl = DetectionConfig(score_threshold=0.3, score_inclusive=True)
    assert _score(pred, gt, detection=incl).num_matched == 3 and _score(pred, gt, detection=incl).num_scored == 2
    assert _score(pred, gt, detection=DetectionConfig(score_threshold=0.3)).num_matched == 2


def test_moving_split_rule_and_the_miss_rate():
    """Moving = GT displacement at the last step > 3 m: 1 m/s (3 m in 3 s) is not moving, 1.1 m/s is."""
    gt = _gt((10.0, 0.0, 1.0, 0.0), (0.0, 10.0, 1.1, 0.0))
    centres = np.array([[10.0, 0.0], [0.0, 10.0]])
    modes = [np.repeat(centres[a][None, None], T, 1) for a in range(2)]  # both predicted to stand still
    r = _score(_pred(centres, 0.9, modes, np.zeros((2, 1))), gt)
    assert r.all.num_agents == 2 and r.moving.num_agents == 1
    assert r.moving.top1_fde == pytest.approx(3.3) and r.all.top1_fde == pytest.approx(3.15)
    assert r.all.miss_rate_2m == 1.0  # both min FDEs > 2 m
    assert _score(_pred(centres, 0.9, modes, np.zeros((2, 1))), gt, config=MotionConfig(miss_threshold=3.2)).all.miss_rate_2m == 0.5


def test_longer_motion_is_scored_on_the_gt_steps_and_no_agents_give_none():
    gt = _gt((10.0, 0.0, 2.0, 0.0))
    c = np.array([10.0, 0.0])
    long = np.concatenate([c + _line(0.0, 0.0, 2.0), np.full((4, 2), 99.0)])[None]  # 10 steps, the last 4 wrong
    assert _score(_pred([c], 0.9, [long], [[0.0]]), gt).all.min_fde == 0.0
    empty = ([np.zeros((0, 5))], [np.zeros((0, T, 2))], [np.zeros((0, T), bool)], [np.zeros((0, 2))])
    r = _score(_pred([c], 0.9, [long], [[0.0]]), empty)
    assert r.num_gt == 0 and r.to_dict()["all"]["top1_fde"] is None and r.to_dict()["all"]["num_agents"] == 0


def test_bad_inputs_are_named():
    gt = _gt((10.0, 0.0, 2.0, 0.0))
    c = np.array([10.0, 0.0])
    ok = _pred([c], 0.9, [np.zeros((2, T, 2))], [[0.0, 1.0]])

    def call(gt=gt, **change):
        p = {**ok, **change}
        return motion_metrics(p["pred_boxes"], p["pred_scores"], p["pred_motion"], p["pred_motion_logits"], *gt, **pred_extra(p))

    bad_nan = ok["pred_motion"].copy()
    bad_nan[0, 0, 0, 0, 0] = np.nan
    cases = [
        (dict(pred_motion=np.zeros((1, 1, 2, T))), r"pred_motion: expected \[1, 1, K, T, 2\]"),
        (dict(pred_motion_logits=np.zeros((1, 1, 3))), r"pred_motion_logits: expected \[1, 1, 2\]"),
        (dict(pred_velocity=np.zeros((1, 2, 2))), r"pred_velocity: expected \[1, 1, 2\]"),
        (dict(pred_motion=bad_nan), "pred_motion: expected finite values"),
        (dict(pred_scores=ok["pred_scores"] * 5), r"probabilities in \[0, 1\]"),
        (dict(pred_motion=np.zeros((1, 1, 2, T - 1, 2))), f"expected at least {T} .* future steps"),
        (dict(pred_motion=np.zeros((1, 1, 0, T, 2)), pred_motion_logits=np.zeros((1, 1, 0))), "at least one mode"),
    ]
    for change, msg in cases:
        with pytest.raises(ContractError, match=msg):
            call(**change)
    b, f, m, v = gt
    with pytest.raises(ContractError, match=r"sample 0: expected GT future \[1, 4, 2\], future mask \[1, 4\] .* got \(1, 4, 2\), \(1, 6\)"):
        call(gt=(b, [f[0][:, :4]], m, v))
    with pytest.raises(ContractError, match="expected 1 GT entries"):
        call(gt=(b, f, m, v + v))
    with pytest.raises(ContractError, match="GT future mask: expected bool"):
        call(gt=(b, f, [m[0].astype(int)], v))
    with pytest.raises(ContractError, match="MotionConfig"):
        MotionConfig(miss_threshold=0.0)


def test_ground_truth_as_prediction_on_real_val_scores_zero():
    """Every GT agent predicted exactly (GT boxes, GT future as the only mode, GT velocity): every
    error is 0, every agent with a full future is scored, and static / CV-oracle errors are those of
    the GT itself."""
    from uncad.data.sources import load_data

    samples = load_data("real-val", limit=12)
    g_boxes, g_fut, g_mask, g_vel = gt_motion(samples)
    a = max(len(x) for x in g_boxes)
    n = len(samples)
    boxes, scores = np.zeros((n, a, 5)), np.zeros((n, a, len(AgentClass)))
    motion, vel = np.zeros((n, a, 1, T, 2)), np.zeros((n, a, 2))
    for i in range(n):
        k = len(g_boxes[i])
        boxes[i, :k], scores[i, :k, 0], motion[i, :k, 0], vel[i, :k] = g_boxes[i], 1.0, g_fut[i], g_vel[i]
    r = motion_metrics(boxes, scores, motion, np.zeros((n, a, 1)), g_boxes, g_fut, g_mask, g_vel, pred_velocity=vel)
    full = sum(int(m.all(-1).sum()) for m in g_mask)
    assert r.num_gt == r.num_matched == sum(map(len, g_boxes)) and r.num_scored == full > 20
    for name in ("min_ade", "min_fde", "top1_ade", "top1_fde", "miss_rate_2m", "velocity_error"):
        assert getattr(r.all, name) == pytest.approx(0.0, abs=1e-5), name
    assert r.all.cv_pred_velocity_fde == pytest.approx(r.all.cv_gt_velocity_fde)
    disp = [np.linalg.norm(f[m.all(-1), -1] - b[m.all(-1), :2], axis=-1) for b, f, m in zip(g_boxes, g_fut, g_mask)]
    assert r.all.static_fde == pytest.approx(np.concatenate(disp).mean(), rel=1e-5)
    assert r.moving.num_agents == int((np.concatenate(disp) > 3.0).sum()) > 0


def test_eval_of_a_shipped_checkpoint_reports_motion_beside_the_static_reference(tmp_path):
    """``uncad eval checkpoints/sparsedrive_base`` on 4 real samples: a motion section matched as the
    detection (its matched count = detection's true positives), top-1 FDE beside the static one in
    report.md; the shipped model estimates velocities, and on real data its top-1 mode beats
    "every agent stands still" (real-val, all 105 samples: top-1 FDE 1.67 m against 3.59 m)."""
    from uncad.cli import main
    from uncad.demo import repo_root

    out = tmp_path / "out"
    ck = repo_root() / "checkpoints" / "sparsedrive_base"
    assert main(["eval", str(ck), "--data", "real-val", "--limit", "4", "--out", str(out), "--threads", "1"]) == 0
    rep = json.loads((out / "report.json").read_text())
    mot, det = rep["motion"], rep["detection"]
    assert mot["unit"] == "m" and (mot["score_threshold"], mot["score_inclusive"]) == (det["score_threshold"], det["score_inclusive"])
    assert mot["num_matched"] == det["num_tp"] and 0 < mot["num_scored"] <= mot["num_matched"] and mot["num_gt"] == det["num_gt"]
    a = mot["all"]
    assert a["num_agents"] == mot["num_scored"] and a["min_fde"] <= a["top1_fde"] and a["min_ade"] <= a["top1_ade"]
    assert a["static_fde"] > 0 and mot["has_velocity"] and a["velocity_error"] is not None and a["cv_pred_velocity_fde"] is not None
    assert a["top1_fde"] < a["static_fde"]
    md = (out / "report.md").read_text()
    assert "## Agent motion" in md and "| agents | n | top-1 FDE | static FDE (no learning) |" in md
    assert f"| all | {a['num_agents']} | {a['top1_fde']:.2f} | {a['static_fde']:.2f} |" in md


def test_section_table_and_seed_mean_put_top1_beside_static():
    """report.md's section and the demo's table print the top-1 FDE next to the static one and say
    where the top-1 mode loses; a baseline row says why it has no motion; seeds are averaged."""
    from uncad.metrics.report import mean_spread, motion_section, motion_table

    gt = _gt((10.0, 0.0, 2.0, 0.0), (0.0, 10.0, 0.0, 0.0))
    centres = np.array([[10.0, 0.0], [0.0, 10.0]])
    ahead = [centres[a] + _line(0.0, 0.0, 3.0) for a in range(2)]  # both predicted at 3 m/s: 3 m too far / 9 m off
    mot = _score(_pred(centres, 0.9, [m[None] for m in ahead], np.zeros((2, 1))), gt).to_dict()
    assert (mot["all"]["top1_fde"], mot["all"]["static_fde"], mot["moving"]["top1_fde"]) == pytest.approx((6.0, 3.0, 3.0))
    md = "\n".join(motion_section(mot))
    assert "| all | 2 | 6.00 | 3.00 | 3.50 | 1.75 |" in md and "| moving | 1 | 3.00 | 6.00 |" in md
    assert "worse than 'every agent stands still' on: all agents." in md and "No velocity head" in md
    table = motion_table({"m": {"motion": mot}, "Constant velocity": {"not_scored": {"motion": "no agent detections"}}})
    assert "| m | 2 | 6.00 | 3.00 | – | 6.00 | 100.0 | 1 | 3.00 | 6.00 | – | – | top-1 worse than static |" in table
    own = json.loads(json.dumps(mot))  # a velocity head whose own constant velocity beats the top-1 mode
    own["all"]["cv_pred_velocity_fde"], own["moving"]["cv_pred_velocity_fde"] = 2.0, 1.5
    assert (
        "| m | 2 | 6.00 | 3.00 | 2.00 | 6.00 | 100.0 | 1 | 3.00 | 6.00 | 1.50 | – | top-1 worse than static and its own velocity's CV |"
        in (motion_table({"m": {"motion": own}}))
    )
    assert "| Constant velocity | – |" in table and "no agent detections |" in table
    other = json.loads(json.dumps(mot))
    other["all"]["top1_fde"] = 4.0
    mean = mean_spread([{"planning": {}, "motion": mot}, {"planning": {}, "motion": other}])["motion"]
    assert mean["all"]["top1_fde"] == 5.0 and mean["all"]["spread"]["top1_fde"] == 1.0 and mean["all"]["num_agents"] == 2
    assert "| m | 2 | 5.00 ± 1.00 |" in motion_table({"m": {"motion": mean}})
