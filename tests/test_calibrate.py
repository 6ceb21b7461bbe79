"""Post-hoc calibration of the MUE scale b (uncad calibrate): the fit recovers a known scale
error, the planner applies it per class in eval mode only, and the evaluation split is refused."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncad.batch import collate
from uncad.calibrate import fit_checkpoint
from uncad.errors import ConfigError
from uncad.metrics.calibration import MatchedPoints, fit_scale
from uncad.model.registry import create_model


def test_fit_scale_recovers_a_known_width_error():
    rng = np.random.default_rng(0)
    n = 20000
    true_b = rng.uniform(0.2, 2.0, (n, 2))
    err = rng.laplace(0.0, true_b)
    cls = np.repeat([0, 2], n // 2)
    pred_b = true_b * np.where(cls == 0, 2.0, 0.5)[:, None]  # dividers 2x too wide, boundaries 2x too narrow
    s = fit_scale(MatchedPoints(err=err, scale=pred_b, cls=cls))
    assert s[0] == pytest.approx(0.5, rel=0.05) and s[2] == pytest.approx(2.0, rel=0.05)
    assert s[1] == 1.0  # no crossing matched
    # after scaling, the Laplace coverage holds at 1, 2 and 3 b
    z = np.abs(err) / (pred_b * np.array(s)[cls][:, None])
    for k, nominal in ((1, 0.632), (2, 0.865), (3, 0.950)):
        assert np.mean(z <= k) == pytest.approx(nominal, abs=0.01)


def test_scale_applies_in_eval_only_and_by_top_class():
    from uncad.data.sources import load_data

    torch.manual_seed(0)
    m = create_model("vad_uncad_tiny", map_b_scale=(0.5, 1.0, 2.0))
    raw = create_model("vad_uncad_tiny")
    raw.load_state_dict(m.state_dict())
    inputs, _ = collate(load_data("real-val", limit=2))
    m.eval(), raw.eval()
    with torch.no_grad():
        a, b = m(inputs), raw(inputs)
    top = b.map.logits.argmax(-1)
    factor = torch.tensor([0.5, 1.0, 2.0])[top][..., None, None]
    assert torch.allclose(a.map.scale, b.map.scale * factor)
    assert torch.allclose(a.plan.traj, b.plan.traj)  # the planner saw the raw b (Q_m' unchanged)
    m.train()
    assert torch.allclose(m(inputs).map.scale, raw.train()(inputs).map.scale)  # training: raw b for the NLL


def test_calibrate_refuses_the_evaluation_split_and_models_without_mue(tmp_path):
    with pytest.raises(ConfigError, match="evaluation split"):
        fit_checkpoint("checkpoints/vad_uncad", "real-val", tmp_path / "x")
    with pytest.raises(ConfigError, match="mue"):
        fit_checkpoint("checkpoints/vad_base", "real-train", tmp_path / "y")


def test_bad_scale_names_the_key():
    with pytest.raises(ConfigError, match="map_b_scale"):
        create_model("vad_uncad_tiny", map_b_scale=(0.1, 1.0, 1.0))
    with pytest.raises(ConfigError, match="map_b_scale"):
        create_model("vad_uncad_tiny", map_b_scale=(1.0, 1.0))


def test_shipped_uncad_checkpoints_carry_a_training_fit():
    from uncad import checkpoint as ck

    for name in ("vad_uncad", "sparsedrive_uncad", "vad_mue"):
        state = ck.read_state(f"checkpoints/{name}")
        scale = state["model"]["overrides"]["map_b_scale"]
        assert len(scale) == 3 and all(0.25 <= v <= 4.0 for v in scale)
        assert state["extra"]["b_calibration"]["data"] == "real-train"  # fitted on training data, never on real-val
