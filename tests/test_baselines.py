"""Ego-status baselines (uncad.baselines): constant velocity by construction, the MLP's training
is deterministic and its shipped weights are a meaningful baseline on real-val."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncad.baselines import (
    ConstantVelocity,
    EgoMLP,
    EgoMLPBaseline,
    baseline_predictions,
    default_mlp_checkpoint,
    ego_status_arrays,
    load_ego_mlp,
    score_baselines,
    train_ego_mlp,
)
from uncad.errors import CheckpointError, ConfigError


def test_constant_velocity_continues_a_straight_constant_speed_line_exactly():
    hist = np.array([[[-10.0, 0.0], [-5.0, 0.0]], [[-2.0, -1.0], [-1.0, -0.5]]])  # 10 m/s straight; 2.24 m/s at an angle
    plan = ConstantVelocity().plan(hist, np.array([2, 2]))
    assert plan.shape == (2, 6, 2)
    assert (plan[0] == np.stack([5.0 * np.arange(1, 7), np.zeros(6)], 1)).all()
    assert (plan[1] == np.stack([1.0 * np.arange(1, 7), 0.5 * np.arange(1, 7)], 1)).all()
    assert (ConstantVelocity().plan(np.zeros((1, 2, 2)))[0] == 0).all()  # standing still stays
    with pytest.raises(ConfigError, match="ego_history"):
        ConstantVelocity().plan(np.zeros((2, 2)))


def test_mlp_training_is_deterministic_and_learns_a_simple_rule():
    rng = np.random.default_rng(0)
    v = rng.uniform(0, 15, 400).astype(np.float32)  # straight constant speed: the answer is the continued line
    hist = np.stack([np.stack([-v, 0 * v], 1), np.stack([-0.5 * v, 0 * v], 1)], 1)
    fut = (0.5 * v[:, None, None] * np.arange(1, 7)[None, :, None] * np.array([1.0, 0.0])).astype(np.float32)
    cmd, mask = np.full(400, 2), np.ones((400, 6), bool)
    a, la = train_ego_mlp(hist, cmd, fut, mask, steps=400, batch_size=64, seed=3)
    b, lb = train_ego_mlp(hist, cmd, fut, mask, steps=400, batch_size=64, seed=3)
    assert la == lb and all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert la[-1] < 0.25 * la[0]
    err = np.linalg.norm(EgoMLPBaseline(a).plan(hist, cmd) - fut, axis=-1).mean()
    assert err < 0.5  # metres, against 0.5 * 15 * 6 / 2 ~ 22 m for a zero plan at top speed
    with pytest.raises(ConfigError, match="steps"):
        train_ego_mlp(hist, cmd, fut, mask, steps=0)


def test_mirroring_swaps_left_and_right():
    from uncad.data.sources import load_data

    samples = load_data("real-val", limit=5)
    hist, cmd, fut, mask = ego_status_arrays(samples, mirror=True)
    assert len(hist) == 10 and (hist[5:, :, 1] == -hist[:5, :, 1]).all() and (fut[5:, :, 1] == -fut[:5, :, 1]).all()
    assert (cmd[5:] == np.array([1, 0, 2])[cmd[:5]]).all()


def test_shipped_mlp_beats_a_zero_plan_and_is_near_constant_velocity_on_real_val():
    from uncad.data.sources import load_data
    from uncad.scoring import score

    samples = load_data("real-val")
    reps = score_baselines(samples)
    de = {k: r["planning"]["stp3"]["all"]["l2"]["columns"]["avg"] for k, r in reps.items()}
    zero = baseline_predictions(ConstantVelocity(), samples)
    zero = type(zero)(**{**zero.__dict__, "traj": np.zeros_like(zero.traj), "top": np.zeros_like(zero.traj)})
    de_zero = score(zero, samples)["planning"]["stp3"]["all"]["l2"]["columns"]["avg"]
    # measured: constant velocity 0.754 m, MLP 0.804 m, zero plan 5.62 m (90 scored samples)
    assert de["constant_velocity"] == pytest.approx(0.754, abs=0.005)
    assert de["ego_mlp"] < 0.2 * de_zero and de["ego_mlp"] < de["constant_velocity"] + 0.15
    assert reps["ego_mlp"]["not_scored"] == {
        "map": "no map output (ego-status baseline)",
        "detection": "no agent detections (ego-status baseline)",
        "motion": "no agent detections (ego-status baseline)",
    }
    model = load_ego_mlp(default_mlp_checkpoint())
    assert isinstance(model, EgoMLP) and sum(p.numel() for p in model.parameters()) < 50_000


def test_missing_or_wrong_mlp_checkpoint_is_one_line(tmp_path):
    with pytest.raises(CheckpointError, match="fit-ego-mlp"):
        load_ego_mlp(tmp_path / "nothing")
    with pytest.raises(CheckpointError, match="ego_mlp"):
        from uncad.demo import repo_root

        load_ego_mlp(repo_root() / "checkpoints" / "vad_base")


def test_fit_ego_mlp_cli_writes_a_loadable_checkpoint(tmp_path):
    import yaml

    from uncad.cli import main

    cfg = tmp_path / "c.yaml"
    data = {"train": ["real-train"], "augment": {"mirror_prob": 0.5}}
    cfg.write_text(yaml.safe_dump({"name": "x", "model": {"name": "vad_base_tiny"}, "data": data}))
    assert main(["fit-ego-mlp", "--out", str(tmp_path / "mlp"), "--config", str(cfg), "--steps", "30"]) == 0
    model = load_ego_mlp(tmp_path / "mlp")
    assert model(torch.zeros(1, 2, 2), torch.tensor([2])).shape == (1, 6, 2)


def test_shipped_mlp_was_fitted_on_the_shipped_configs_mixture():
    """The ego-status row is a fair reference only when it was fitted on the training mixture the
    planners' frozen prior is fitted on: checkpoints/ego_mlp records its data specs, and they must
    be the ones configs/vad_base.yaml trains the shipped planners on. (The specs, not the samples:
    a change to the sample code changes both, and docs/findings.md point 17 measures how much.)"""
    import json

    from uncad.config import load_config
    from uncad.demo import repo_root
    from uncad.train import TrainConfig

    recorded = json.loads((default_mlp_checkpoint() / "state.json").read_text())["config"]["data"]
    cfg = load_config(repo_root() / "configs" / "vad_base.yaml", TrainConfig)
    assert recorded["train"] == list(cfg.data.train) and recorded["mirror_prob"] == cfg.data.augment.mirror_prob
