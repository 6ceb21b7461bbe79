"""The hold deadband (``uncad.model.ego_status.hold_still``): why it exists, and that every
planner and baseline applies it the same way.

The ST-P3 grid collision truncates ``waypoint / 0.5 m + integer pattern`` to cells, so at a plan
of exactly 0 the ego box edges sit on cell borders and 1 mm of motion adds a whole row of cells.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from uncad.baselines import ConstantVelocity, EgoMLPBaseline
from uncad.config import repo_root
from uncad.scoring import load_data_for, load_planner, predict
from uncad.metrics.planning import PlanningTargets, collision_grid
from uncad.model.ego_status import HOLD_RADIUS, EgoMLP, ego_status_arrays, hold_still
from uncad.model.planning import PlanHead, PlanHeadConfig
from uncad.scene import AgentClass

sys.path.insert(0, str(Path(__file__).parent))
from test_metrics_planning import T, targets  # noqa: E402

NEIGHBOUR = (0.0, 2.4, 0.0, 4.5, 1.9)  # a car parked beside the ego, about 0.5 m of gap


def _stopped_beside_a_car() -> PlanningTargets:
    return targets(gt=np.zeros((T, 2)), boxes=[NEIGHBOUR], cls=[AgentClass.VEHICLE])


def test_the_grid_counts_a_millimetre_move_of_a_stopped_ego_and_the_hold_removes_it():
    tg = _stopped_beside_a_car()
    still = np.zeros((1, T, 2))
    creep = np.tile([0.0, 0.001], (1, T, 1))  # 1 mm towards the neighbour
    assert collision_grid(still, tg).value.sum() == 0
    assert collision_grid(creep, tg).value.sum() == T  # the artefact: every step "collides"
    assert collision_grid(hold_still(creep), tg).value.sum() == 0
    # a real move towards the car is not held and still collides
    real = np.tile([0.0, 0.3], (1, T, 1))
    np.testing.assert_array_equal(hold_still(real), real)
    assert collision_grid(hold_still(real), tg).value.sum() == T


def test_hold_still_zeroes_exactly_the_waypoints_inside_the_radius():
    traj = np.array([[[0.01, -0.02], [0.049, 0.0], [0.05, 0.0], [1.0, 0.3]]])
    want = np.array([[[0.0, 0.0], [0.0, 0.0], [0.05, 0.0], [1.0, 0.3]]])
    np.testing.assert_array_equal(hold_still(traj, 0.05), want)
    out = hold_still(torch.as_tensor(traj, dtype=torch.float32), 0.05)
    assert isinstance(out, torch.Tensor)
    np.testing.assert_array_equal(out.numpy(), want.astype(np.float32))
    assert hold_still(traj, 0.0) is traj


def test_plan_head_holds_in_eval_mode_only():
    torch.manual_seed(0)
    head = PlanHead(PlanHeadConfig(modes=2, hold_radius=0.05))
    anchors = torch.zeros(head.anchors.shape)
    anchors[:, 1] = torch.linspace(0.5, 3.0, T)[:, None]  # mode 1 moves, mode 0 stands
    head.set_anchors(anchors)
    hist = torch.zeros(2, 2, 2)
    d = head.cfg.dim
    args = (hist, torch.zeros(2, 1, d), torch.zeros(2, 1, d), torch.zeros(2, 1, d), torch.zeros(2, 1, d))
    head.train()
    raw = head(*args).traj
    assert (raw[:, :, 0].abs() > 0).any()  # the regression residual is never exactly 0
    head.eval()
    held = head(*args).traj
    assert torch.equal(held[:, :, 0], torch.zeros_like(held[:, :, 0]))
    torch.testing.assert_close(held[:, :, 1], raw[:, :, 1])  # the moving mode is untouched


def test_baselines_hold_a_jittering_stopped_history():
    hist = np.array([[[0.004, -0.002], [0.003, 0.001]]])  # GNSS jitter of a car that stands
    assert np.abs(ConstantVelocity(hold_radius=0.0).plan(hist)).max() > 0
    np.testing.assert_array_equal(ConstantVelocity().plan(hist), np.zeros((1, T, 2)))
    mlp = EgoMLP()
    with torch.no_grad():
        mlp.net[-1].weight.zero_()
        mlp.net[-1].bias.fill_(0.001)  # 1 cm per waypoint, whatever the input
    assert np.abs(EgoMLPBaseline(mlp, hold_radius=0.0).plan(hist, np.array([2]))).max() > 0
    np.testing.assert_array_equal(EgoMLPBaseline(mlp).plan(hist, np.array([2])), np.zeros((1, T, 2)))


@pytest.mark.parametrize("name", ["vad_base"])
def test_shipped_planner_on_a_real_queue(name):
    """Real data: the stopped-queue log of real-val (nuScenes scene-0757). The raw output of the
    shipped planner collides on the grid in stopped samples; with its default hold only plans
    that really move (beyond the radius) still do, and no moving sample's plan changes."""
    folder = repo_root() / "checkpoints" / name
    samples = [s for s in load_data_for([folder], "real-val") if s.meta.sample_id.startswith("scene-0757")]
    hist, _, _, _ = ego_status_arrays(samples)
    stopped = np.linalg.norm(hist[:, -1], axis=-1) < 0.05 * 0.5  # under 5 cm/s
    assert stopped.sum() >= 10
    tg = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    held = predict(load_planner(folder)[0], samples)
    raw = predict(load_planner(folder, plan_hold_radius=0.0)[0], samples)
    assert load_planner(folder)[0].config.plan_hold_radius == HOLD_RADIUS

    def hits(p):
        r = collision_grid(p.traj.astype(np.float64), tg)
        return ((r.value * r.valid).sum(1) > 0) & tg.complete

    assert (hits(raw) & stopped).sum() >= 3
    assert (hits(held) & stopped).sum() < (hits(raw) & stopped).sum() / 3
    assert not (hits(held) & ~hits(raw)).any()
    still_hit = hits(held) & stopped
    assert (np.linalg.norm(held.traj[still_hit], axis=-1).max(-1) >= HOLD_RADIUS).all()
    moving = np.linalg.norm(raw.traj, axis=-1).min(1) >= HOLD_RADIUS
    np.testing.assert_array_equal(held.traj[moving], raw.traj[moving])


def test_eval_hold_radius_flag_is_recorded_and_checked(tmp_path, capsys):
    """``uncad eval --hold-radius``: the report says which deadband scored the plans (the
    checkpoint's default, or the flag's, which the baselines get too); a bad value is one line."""
    import json

    from uncad.cli import main

    folder = str(repo_root() / "checkpoints" / "vad_base")
    reports = {}
    for flag in ([], ["--hold-radius", "0"]):
        out = tmp_path / ("raw" if flag else "default")
        args = ["eval", folder, "--data", "real-val", "--limit", "4", "--threads", "1", "--baselines", "--out", str(out)]
        assert main(args + flag) == 0
        reports[out.name] = json.loads((out / "report.json").read_text())
    assert reports["default"]["hold_radius"] == HOLD_RADIUS and reports["raw"]["hold_radius"] == 0.0
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        main(["eval", folder, "--hold-radius", "2", "--out", str(tmp_path / "bad")])
    assert err.value.code == 2
    msg = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--hold-radius" in msg and "[0, 0.5]" in msg and "'2'" in msg
