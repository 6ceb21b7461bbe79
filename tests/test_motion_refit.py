"""The zero-offset motion mode and ``uncad refit-motion``: mode 0 is the constant-velocity
extrapolation by construction, the refit moves only the mode scores, and on real data the
refitted top-1 mode is closer to the logged futures (docs/findings.md, point 20)."""

from __future__ import annotations

import pytest
import torch

from uncad.errors import ConfigError
from uncad.model.motion import AgentHeadConfig, MotionHead
from uncad.motion_refit import RefitConfig, refit_checkpoint, refit_scores
from uncad.scene import STEP_SECONDS


def _head_inputs(a: int = 3):
    torch.manual_seed(0)
    cfg = AgentHeadConfig(velocity=True)
    q = torch.randn(1, a, cfg.dim)
    boxes = torch.cat([torch.tensor([[[5.0, 2.0], [-3.0, 1.0], [10.0, -4.0]]])[:, :a], torch.rand(1, a, 3)], -1)
    vel = torch.tensor([[[8.0, 0.0], [0.0, 0.0], [-2.0, 1.0]]])[:, :a]
    return cfg, q, boxes, vel, torch.randn(1, 4, cfg.dim), torch.randn(1, 4, cfg.dim)


def test_zero_mode_is_the_extrapolation_and_leaves_the_other_modes():
    cfg, q, boxes, vel, map_q, map_pos = _head_inputs()
    plain = MotionHead(cfg)
    zero = MotionHead(AgentHeadConfig(velocity=True, zero_mode=True))
    zero.load_state_dict(plain.state_dict())
    with torch.no_grad():
        m0, s0, q0 = plain(q, boxes, map_q, map_pos, vel)
        m1, s1, q1 = zero(q, boxes, map_q, map_pos, vel)
    t = STEP_SECONDS * torch.arange(1, cfg.steps + 1)
    expected = boxes[0, :, None, :2] + vel[0, :, None] * t[:, None]  # [A, T, 2]
    torch.testing.assert_close(m1[0, :, 0], expected)  # the standing pedestrian stays where it is
    assert not torch.allclose(m0[0, :, 0], expected)  # the learned mode 0 had an offset
    torch.testing.assert_close(m1[:, :, 1:], m0[:, :, 1:])
    torch.testing.assert_close(s1, s0)
    torch.testing.assert_close(q1, q0)
    with pytest.raises(ConfigError, match="AgentHeadConfig.zero_mode"):
        AgentHeadConfig(zero_mode=True, motion_modes=1)


def test_refit_scores_learns_a_mode_that_the_features_tell():
    """Winner = the mode whose feature 0 is largest: a rule a score read off each mode's own
    features can learn (as the head scores modes); the loss falls, top-1 accuracy nears 1."""
    torch.manual_seed(0)
    feats = torch.randn(400, 4, 8)
    winners = feats[:, :, 0].argmax(-1)
    score = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 1, bias=False))
    before = float((score(feats).squeeze(-1).argmax(-1) == winners).float().mean())
    ce = refit_scores(score, feats, winners, RefitConfig(iterations=300, lr=1e-2))
    after = float((score(feats).squeeze(-1).argmax(-1) == winners).float().mean())
    assert ce[1] < 0.5 * ce[0] and after > 0.9 > 0.5 > before
    for bad in (dict(iterations=0), dict(lr=0.0), dict(weight_decay=float("nan"))):
        with pytest.raises(ConfigError, match="RefitConfig"):
            RefitConfig(**bad)


def _with_untrained_scores(src: str, dest):
    """The checkpoint ``src`` with its mode-score MLP re-initialised and the zero mode off: a
    head whose scores know nothing of mode 0, as a model trained without it."""
    from uncad import checkpoint as ck

    model, state = ck.load_registered_model(src, motion_zero_mode=False)
    torch.manual_seed(1)
    for layer in model.motion_head.score:
        if hasattr(layer, "reset_parameters"):
            layer.reset_parameters()
    overrides = {**state["model"]["overrides"], "motion_zero_mode": False}
    ident = ck.ModelIdentity(name=state["model"]["name"], family=state["model"]["family"], overrides=overrides)
    return ck.save_checkpoint(dest, model, ident, step=state["step"], epoch=state["epoch"], config=state.get("config"))


def test_refit_on_real_train_moves_only_the_mode_scores(tmp_path):
    """The shipped SparseDrive baseline with untrained mode scores, refitted on 80 real-train
    samples: every weight but the score MLP byte-identical, the detections and the plan
    candidates on real-val unchanged, and the top-1 motion closer to the logged futures than
    before. The validation split is refused."""
    from safetensors.torch import load_file

    from uncad import checkpoint as ck
    from uncad.scoring import load_data_for, load_planner, motion_quality, predict

    with pytest.raises(ConfigError, match="evaluation split"):
        refit_checkpoint("checkpoints/sparsedrive_base", "views:real-val", tmp_path / "x")
    start = _with_untrained_scores("checkpoints/sparsedrive_base", tmp_path / "start")
    stats, dest = refit_checkpoint(start, "real-train", tmp_path / "refit", limit=80)
    assert stats["matched_agents"] > 500 and 0.2 < stats["zero_mode_wins"] < 0.9
    assert stats["top1_is_winner_after"] > stats["top1_is_winner_before"] + 0.1
    old, new = load_file(str(start / ck.MODEL_FILE)), load_file(str(dest / ck.MODEL_FILE))
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.startswith("motion_head.score.") for k in changed)
    samples = load_data_for([start], "real-val", limit=40)
    before, after = (predict(load_planner(p)[0], samples) for p in (start, dest))
    assert load_planner(dest)[0].config.motion_zero_mode and not load_planner(start)[0].config.motion_zero_mode
    torch.testing.assert_close(torch.as_tensor(after.agent_boxes), torch.as_tensor(before.agent_boxes))
    torch.testing.assert_close(torch.as_tensor(after.candidates), torch.as_tensor(before.candidates))  # the plans (the selection may move)
    fde = [motion_quality(p, samples)["motion"]["all"]["top1_fde"] for p in (before, after)]
    assert fde[1] < fde[0] - 0.1


def test_refit_motion_command_refuses_bad_input_in_one_line(tmp_path, capsys):
    """A bad iteration count, the evaluation split or a model without a velocity head: one line
    naming it, exit status 2, nothing written."""
    from uncad.cli import main

    out = tmp_path / "out"
    cases = (
        (["checkpoints/vad_base", "--iterations", "0"], "RefitConfig.iterations"),
        (["checkpoints/vad_base", "--data", "recover:real-val"], "evaluation split"),
    )
    for args, expect in cases:
        assert main(["refit-motion", *args, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expect in err[0]
    assert not out.exists()


def test_matched_agents_errors_agree_with_the_winner_and_name_their_samples():
    """On real training samples: each matched agent's winner-takes-all mode is its mode of least
    final error, and its sample index points at a sample holding a GT agent that a kept detection
    lies within 2 m of (what the refit and scripts/diagnostics/motion_mode_transfer.py read)."""
    from uncad.motion_refit import matched_agents, mode_features
    from uncad.scoring import load_data_for, load_planner

    model, _ = load_planner("checkpoints/sparsedrive_base")
    samples = load_data_for(["checkpoints/sparsedrive_base"], "real-train", limit=24)
    m = matched_agents(model, samples, batch_size=7)  # batches that do not divide the samples
    n = len(m["winner"])
    assert n > 100 and m["feats"].shape[:2] == m["fde"].shape == (n, model.motion_head.cfg.motion_modes)
    torch.testing.assert_close(m["fde"].gather(1, m["winner"][:, None]).squeeze(1), m["fde"].min(1).values)
    assert m["sample"].min() >= 0 and m["sample"].max() < len(samples) and len(m["sample"].unique()) > 12
    assert (m["sample"].diff() >= 0).all()  # in sample order, across batches
    feats, winner, top = mode_features(model, samples, batch_size=7)
    torch.testing.assert_close(feats, m["feats"])
    assert torch.equal(winner, m["winner"]) and torch.equal(top, m["top"])
