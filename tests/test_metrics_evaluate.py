"""``uncad evaluate`` end to end: a prediction file scored against hand-built samples."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import shapely

from model_fixtures import ego_only_targets

from uncad import cli
from uncad import evaluate_file
from uncad import prediction_file as ev
from uncad.errors import DataError
from uncad.geometry import ego_to_lidar
from uncad.scene import Inputs, Sample, SampleMeta

T = 6
GT = np.stack([np.arange(1, T + 1) * 2.0, np.zeros(T)], -1).astype(np.float32)


def make_sample(sid: str, obstacle_x: float | None = None, complete: bool = True) -> Sample:
    k = 0 if obstacle_x is None else 1
    boxes = np.zeros((T, k, 5), np.float32)
    if k:
        boxes[:, 0] = [obstacle_x, 3.0, 0.0, 4.0, 1.8]  # a parked car 3 m to the left
    mask = np.ones(T, bool) if complete else np.array([1, 1, 1, 1, 0, 0], bool)
    map_points = np.stack([np.stack([np.linspace(-10, 20, 20), np.full(20, y)], -1) for y in (-5.0, 5.0)]).astype(np.float32)
    targets = ego_only_targets(
        GT.copy(),
        ego_future_mask=mask,
        map_points=map_points,
        map_cls=np.array([0, 2], np.int64),
        drivable=shapely.box(-51.2, -4.0, 51.2, 51.2),
        obstacle_boxes=boxes,
        obstacle_cls=np.zeros((T, k), np.int64),
        obstacle_mask=np.ones((T, k), bool),
    )
    inputs = Inputs(raster=np.zeros((1, 4, 4), np.float32), ego_history=np.zeros((2, 2), np.float32), command=2)
    return Sample(inputs, targets, SampleMeta(sid, "scene-a", "hand", 0, 0.0))


SAMPLES = [make_sample("s0"), make_sample("s1", obstacle_x=8.0), make_sample("s2", complete=False)]


def plans():
    p = np.repeat(GT[None].astype(np.float64), 3, 0)
    p[1, 3:, 1] = 3.0  # s1 swerves into the parked car from step 4 on
    p[0, :, 1] = -3.5  # s0 drifts off the road's right edge at y = -4 (corner at -4.425)
    return p


def write(tmp_path, name="pred.npz", **fields):
    path = tmp_path / name
    np.savez(path, **fields)
    return path


def run_cli(args, monkeypatch):
    monkeypatch.setattr(evaluate_file, "_load_samples", lambda spec: SAMPLES)
    return cli.main(args)


def test_cli_scores_a_prediction_file_and_writes_json_and_markdown(tmp_path, monkeypatch, capsys):
    map_pts = np.repeat(SAMPLES[0].targets.map_points[None], 3, 0) + np.array([0.0, 0.3])
    scores = np.repeat(np.array([[[0.9, 0.0, 0.0], [0.0, 0.0, 0.8]]]), 3, 0)
    path = write(
        tmp_path,
        sample_id=np.array(["s2", "s1", "s0"]),
        plan=plans()[[2, 1, 0]],
        map_points=map_pts,
        map_scores=scores,
        map_scale=np.full(map_pts.shape, 0.3),
    )
    assert run_cli(["evaluate", "--predictions", str(path), "--data", "hand", "--out", str(tmp_path / "out")], monkeypatch) == 0
    report = json.loads((tmp_path / "out" / "metrics.json").read_text())
    rows = {(m["metric"], m["protocol"]): m for m in report["metrics"]}
    # stp3 skips the incomplete s2: 2 scored. s1 hits the car at steps 4..6 in the box variant
    # (footprint x 6.5..10.5 vs car 6..10): 3 of 12 steps at 3 s, 0 at 1 s.
    box = rows[("collision_box", "stp3")]
    assert box["num_scored"] == 2 and box["num_skipped_incomplete"] == 1
    assert box["columns"]["1s"] == 0.0 and box["columns"]["3s"] == pytest.approx(3 / 12)
    dacr = rows[("dacr", "stp3")]  # s0 is off-road at every step
    assert dacr["columns"]["1s"] == pytest.approx(0.5) and dacr["columns"]["3s"] == pytest.approx(0.5)
    assert rows[("l2", "uniad")]["num_scored"] == 3
    assert report["map_ap"]["mean_ap"] is not None and report["map_ap"]["ap"]["divider"]["0.5"] == 1.0
    assert report["calibration"]["num_points"]["all"] == 3 * 2 * 20
    md = (tmp_path / "out" / "metrics.md").read_text()
    assert "DE (m) [stp3]" in md and "CR box (%) [uniad]" in md and "Map AP" in md
    assert (tmp_path / "out" / "reliability.png").exists()
    assert "[stp3]" in capsys.readouterr().out


def test_lidar_frame_file_scores_identically(tmp_path, monkeypatch):
    ego = write(tmp_path, "ego.npz", sample_id=np.array(["s0", "s1", "s2"]), plan=plans())
    lidar = write(tmp_path, "lidar.npz", sample_id=np.array(["s0", "s1", "s2"]), plan=ego_to_lidar(plans()), frame=np.array("lidar"))
    outs = []
    for path in (ego, lidar):
        report = ev.evaluate_predictions(ev.load_predictions(path), SAMPLES).report
        outs.append([m["columns"] for m in report["metrics"]])
    assert outs[0] == outs[1]


def test_agent_fields_give_a_detection_section_in_either_frame(tmp_path):
    """Agents in the file: detection is scored (no raster here, so no visible-only recall); a
    lidar-frame file scores the same; the older format without agents has no detection section."""
    from uncad.geometry import ego_yaw_to_lidar

    samples = [make_sample("s0"), make_sample("s1")]
    gt = np.array([[8.0, 3.0, 0.2, 4.0, 1.8], [20.0, -2.0, 0.0, 4.0, 1.8]], np.float32)
    samples = [
        Sample(
            s.inputs,
            replace(
                s.targets,
                agent_boxes=gt,
                agent_cls=np.zeros(2, np.int64),
                agent_vel=np.zeros((2, 2), np.float32),
                agent_future=np.zeros((2, T, 2), np.float32),
                agent_future_mask=np.zeros((2, T), bool),
            ),
            s.meta,
        )
        for s in samples
    ]
    boxes = np.repeat(gt[None].astype(np.float64), 2, 0)
    boxes[:, 1, 0] += 3.0  # the second detection is 3 m off: a false positive at 2 m
    scores = np.zeros((2, 2, 4))
    scores[:, :, 0] = [0.9, 0.5]
    ids = np.array(["s0", "s1"])
    ego = write(tmp_path, "ego.npz", sample_id=ids, plan=plans()[:2], agent_boxes=boxes, agent_scores=scores)
    lidar_boxes = np.concatenate([ego_to_lidar(boxes[..., :2]), ego_yaw_to_lidar(boxes[..., 2:3]), boxes[..., 3:]], -1)
    lidar = write(
        tmp_path,
        "lidar.npz",
        sample_id=ids,
        plan=ego_to_lidar(plans()[:2]),
        frame=np.array("lidar"),
        agent_boxes=lidar_boxes,
        agent_scores=scores,
    )
    dets = [ev.evaluate_predictions(ev.load_predictions(p), samples).report["detection"] for p in (ego, lidar)]
    assert dets[0]["recall_2m_all"] == 0.5 and dets[0]["precision_2m"] == 0.5 and dets[0]["recall_2m"] is None
    for k in ("recall_2m_all", "precision_2m", "mean_ap", "num_tp", "num_pred_kept"):
        assert dets[0][k] == pytest.approx(dets[1][k]), k
    old = write(tmp_path, "old.npz", sample_id=ids, plan=plans()[:2])
    assert "detection" not in ev.evaluate_predictions(ev.load_predictions(old), samples).report
    with pytest.raises(DataError, match="both or neither"):
        ev.load_predictions(write(tmp_path, "half.npz", sample_id=ids, plan=plans()[:2], agent_boxes=boxes))
    with pytest.raises(DataError, match=r"probabilities in \[0, 1\]"):
        ev.load_predictions(write(tmp_path, "logits.npz", sample_id=ids, plan=plans()[:2], agent_boxes=boxes, agent_scores=scores * 5))


def test_agent_motion_fields_give_a_motion_section_in_either_frame(tmp_path):
    """Motion modes (and velocity) in the file: a motion section, identical for a lidar-frame file;
    an older file with agents but no motion has none; bad motion fields are one-line errors."""
    t = 0.5 * np.arange(1, T + 1)
    gt = np.array([[8.0, 3.0, 0.0, 4.0, 1.8], [20.0, -2.0, 0.0, 4.0, 1.8]], np.float32)
    fut = np.stack([gt[:, None, 0] + 2.0 * t, np.repeat(gt[:, None, 1], T, 1)], -1).astype(np.float32)  # 2 m/s along x
    s0 = make_sample("s0")
    sample = Sample(
        s0.inputs,
        replace(
            s0.targets,
            agent_boxes=gt,
            agent_cls=np.zeros(2, np.int64),
            agent_vel=np.array([[2.0, 0.0], [2.0, 0.0]], np.float32),
            agent_future=fut,
            agent_future_mask=np.ones((2, T), bool),
        ),
        s0.meta,
    )
    boxes = gt[None].astype(np.float64)
    scores = np.zeros((1, 2, 4))
    scores[0, :, 0] = 0.9
    motion = np.stack([np.repeat(boxes[0, :, None, :2], T, 1), fut], 1)[None]  # [1, A, K=2, T, 2]: static, exact
    logits = np.array([[[1.0, 0.0], [0.0, 1.0]]])  # agent 0's top mode stands still, agent 1's is exact
    vel = np.array([[[2.0, 0.0], [1.0, 0.0]]])
    agents = dict(agent_boxes=boxes, agent_scores=scores, agent_motion=motion, agent_motion_logits=logits, agent_velocity=vel)
    ego = write(tmp_path, "ego.npz", sample_id=np.array(["s0"]), plan=plans()[:1], **agents)
    from uncad.geometry import ego_yaw_to_lidar

    lidar_agents = dict(
        agents,
        agent_boxes=np.concatenate([ego_to_lidar(boxes[..., :2]), ego_yaw_to_lidar(boxes[..., 2:3]), boxes[..., 3:]], -1),
        agent_motion=ego_to_lidar(motion),
        agent_velocity=ego_to_lidar(vel),
    )
    lidar = write(
        tmp_path, "lidar.npz", sample_id=np.array(["s0"]), plan=ego_to_lidar(plans()[:1]), frame=np.array("lidar"), **lidar_agents
    )
    mots = [ev.evaluate_predictions(ev.load_predictions(p), [sample]).report["motion"] for p in (ego, lidar)]
    a = mots[0]["all"]
    assert a["num_agents"] == 2 and a["min_fde"] == 0.0 and a["top1_fde"] == pytest.approx(3.0) and a["static_fde"] == pytest.approx(6.0)
    assert a["velocity_error"] == pytest.approx(0.5) and a["cv_gt_velocity_fde"] == pytest.approx(0.0, abs=1e-6)
    for k, v in a.items():
        assert mots[1]["all"][k] == pytest.approx(v, abs=1e-9), k
    ev.write_evaluation(ev.evaluate_predictions(ev.load_predictions(ego), [sample]), tmp_path / "o")
    assert "## Agent motion" in (tmp_path / "o" / "metrics.md").read_text()
    no_vel = write(
        tmp_path, "novel.npz", sample_id=np.array(["s0"]), plan=plans()[:1], **{k: v for k, v in agents.items() if k != "agent_velocity"}
    )
    m = ev.evaluate_predictions(ev.load_predictions(no_vel), [sample]).report["motion"]
    assert not m["has_velocity"] and m["all"]["velocity_error"] is None and m["all"]["top1_fde"] == a["top1_fde"]
    short = write(tmp_path, "short.npz", sample_id=np.array(["s0"]), plan=plans()[:1], **dict(agents, agent_motion=motion[..., :4, :]))
    with pytest.raises(DataError, match="agent_motion: expected at least 6 future steps like the split's samples, got 4"):
        ev.evaluate_predictions(ev.load_predictions(short), [sample])
    old = write(tmp_path, "old.npz", sample_id=np.array(["s0"]), plan=plans()[:1], agent_boxes=boxes, agent_scores=scores)
    assert "motion" not in ev.evaluate_predictions(ev.load_predictions(old), [sample]).report
    bad = {
        "half": (dict(agents, agent_motion_logits=None), "agent_motion/agent_motion_logits: expected both or neither"),
        "logits": (dict(agents, agent_motion_logits=logits[..., :1]), r"agent_motion_logits: expected \[1, 2, 2\] like agent_motion"),
        "modes": (dict(agents, agent_motion=motion[..., 0]), "agent_motion: expected 5 dims ending in 2"),
        "queries": (
            dict(agents, agent_motion=motion[:, :1], agent_motion_logits=logits[:, :1]),
            r"agent_motion: expected \[N, 2, K, T, 2\]",
        ),
        "vel": (dict(agents, agent_velocity=vel[:, :1]), r"agent_velocity: expected \[N, 2, 2\] like agent_boxes"),
        "noboxes": (dict(agents, agent_boxes=None, agent_scores=None), "agent_motion: expected agent_boxes and agent_scores"),
        "nan": (dict(agents, agent_motion=np.where(motion > 10, np.nan, motion)), "agent_motion: expected finite values"),
    }
    for name, (fields, msg) in bad.items():
        path = write(
            tmp_path, f"{name}.npz", sample_id=np.array(["s0"]), plan=plans()[:1], **{k: v for k, v in fields.items() if v is not None}
        )
        with pytest.raises(DataError, match=msg) as err:
            ev.load_predictions(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_missing_unknown_and_malformed_predictions_are_one_line_errors(tmp_path, monkeypatch, capsys):
    part = write(tmp_path, sample_id=np.array(["s0", "s1"]), plan=plans()[:2])
    with pytest.raises(DataError, match="1 missing, e.g. 's2'"):
        ev.evaluate_predictions(ev.load_predictions(part), SAMPLES)
    report = ev.evaluate_predictions(ev.load_predictions(part), SAMPLES, allow_missing=True).report
    assert report["num_missing_predictions"] == 1 and report["num_evaluated"] == 2
    unknown = write(tmp_path, "u.npz", sample_id=np.array(["s0", "s1", "zz"]), plan=plans())
    with pytest.raises(DataError, match="unknown, e.g. 'zz'"):
        ev.evaluate_predictions(ev.load_predictions(unknown), SAMPLES)
    bad = plans()
    bad[0, 0, 0] = np.nan
    cases = {
        "nan.npz": (dict(sample_id=np.array(["s0", "s1", "s2"]), plan=bad), "plan: expected finite"),
        "shape.npz": (dict(sample_id=np.array(["s0", "s1", "s2"]), plan=plans()[:, :, :1]), "plan: expected 3 dims ending in 2"),
        "dup.npz": (dict(sample_id=np.array(["s0", "s0", "s2"]), plan=plans()), "expected unique ids"),
        "frame.npz": (
            dict(sample_id=np.array(["s0", "s1", "s2"]), plan=plans(), frame=np.array("world")),
            "frame: expected 'ego' or 'lidar'",
        ),
        "noplan.npz": (dict(sample_id=np.array(["s0"])), "plan: expected a field"),
    }
    for name, (fields, msg) in cases.items():
        path = write(tmp_path, name, **fields)
        assert run_cli(["evaluate", "--predictions", str(path), "--data", "hand", "--out", str(tmp_path / "o")], monkeypatch) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and str(path) in err and msg in err, err
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert (
        run_cli(["evaluate", "--predictions", str(tmp_path / "junk.npz"), "--data", "hand", "--out", str(tmp_path / "o")], monkeypatch) == 2
    )
    assert "expected an .npz" in capsys.readouterr().err


def test_real_split_end_to_end(tmp_path):
    """On the shipped real validation logs: the GT future scores zero everywhere; standing still
    scores an L2 equal to the distance driven and never drives off the road."""
    from uncad.data.splits import load_samples

    samples, _ = load_samples("real-val")
    ids = np.array([s.meta.sample_id for s in samples])
    gt = np.stack([s.targets.ego_future for s in samples]).astype(np.float64)
    report = ev.evaluate_predictions(ev.load_predictions(write(tmp_path, "gt.npz", sample_id=ids, plan=gt)), samples).report
    for m in report["metrics"]:
        assert m["num_scored"] + m["num_skipped_incomplete"] + m["num_unscorable"] == len(samples)
        if m["metric"] == "l2":
            assert m["num_scored"] > 50
        assert all(v == 0.0 for v in m["columns"].values() if v is not None), m
    still = np.zeros_like(gt)
    assert (
        cli.main(
            [
                "evaluate",
                "--predictions",
                str(write(tmp_path, "still.npz", sample_id=ids, plan=still)),
                "--data",
                "real-val",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    report = json.loads((tmp_path / "o" / "metrics.json").read_text())
    l2 = next(m for m in report["metrics"] if m["metric"] == "l2" and m["protocol"] == "stp3")
    keep = np.array([s.targets.complete and s.targets.ego_future_mask.all() for s in samples])
    assert l2["columns"]["3s"] == pytest.approx(np.linalg.norm(gt[keep], axis=-1).mean(), rel=1e-6)


def test_planning_targets_from_a_collated_batch_equal_from_targets():
    from uncad.batch import collate
    from uncad.metrics.planning import PlanningTargets
    from uncad.metrics.registry import compute_metrics

    _, batch = collate(SAMPLES)
    a = PlanningTargets.from_batch(batch)
    b = PlanningTargets.from_targets([s.targets for s in SAMPLES], [s.meta.sample_id for s in SAMPLES])
    assert a.sample_ids == b.sample_ids == ("s0", "s1", "s2")
    ra, rb = compute_metrics(plans(), a), compute_metrics(plans(), b)
    for name in ra:
        np.testing.assert_array_equal(ra[name].value, rb[name].value, err_msg=name)
