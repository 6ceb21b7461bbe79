"""Registry-level facts users rely on: UncAD's parameter overhead, selection per switch, the CLIs."""

import numpy as np
import pytest
import torch

from uncad.cli import main
from uncad.model.anchors import load_anchors
from uncad.model.cli import count, summary
from uncad.model.registry import create_model
from uncad.predictions import AgentPrediction, MapPrediction, ModelOutput, PlanCandidates
from uncad.selection import SelectionConfig, apply_selection


@pytest.mark.parametrize("family", ["vad", "sparsedrive"])
def test_uncad_parameter_overhead_at_paper_size_is_at_most_two_percent(family):
    with torch.device("meta"):
        base, unc = create_model(f"{family}_base_paper"), create_model(f"{family}_uncad_paper")
    nb, nu = count(base), count(unc)
    assert nb > 5_000_000  # really the full-size configuration
    assert 0 < (nu - nb) / nb <= 0.02


def _output(n_agents_hit: bool):
    """Two STRAIGHT candidates: 0 (preferred, logit 1) drives along y = 0, 1 (logit 0) along y = 6."""
    t = torch.arange(1, 7, dtype=torch.float32) * 1.5
    c0 = torch.stack([t, torch.zeros(6)], -1)
    c1 = torch.stack([t, torch.full((6,), 6.0)], -1)
    traj = torch.full((1, 3, 2, 6, 2), 0.0)
    traj[0, 2, 0], traj[0, 2, 1] = c0, c1
    logits = torch.zeros(1, 3, 2)
    logits[0, 2, 0] = 1.0
    # a confident agent parked on candidate 0's path (or far away)
    pos = torch.tensor([6.0, 0.0]) if n_agents_hit else torch.tensor([-25.0, -12.0])
    boxes = torch.cat([pos, torch.tensor([0.0, 4.5, 1.9])])[None, None]
    agents = AgentPrediction(boxes, torch.full((1, 1, 4), 5.0), pos.expand(1, 1, 1, 6, 2).clone(), torch.zeros(1, 1, 1))
    # a confident boundary along y = -0.4: candidate 0 runs within VAD's planner boundary distance (0.5 m)
    s = torch.linspace(-30, 30, 20)
    pts = torch.stack([s, torch.full_like(s, -0.4)], -1)[None, None]
    logits_map = torch.tensor([[[-5.0, -5.0, 5.0]]])
    mp = MapPrediction(points=pts, logits=logits_map, scale=torch.full_like(pts, 2.0))
    return ModelOutput(map=mp, agents=agents, plan=PlanCandidates(traj, logits), aux={})


def test_selection_follows_the_switches():
    cmd = torch.tensor([2])
    hit = _output(True)
    # VAD baseline: no selection, the top-scored plan even if it hits the agent
    assert create_model("vad_base_tiny").select(hit, cmd).index.item() == 0
    # SparseDrive baseline: agent-only CAS avoids the agent
    sel = create_model("sparsedrive_base_tiny").select(hit, cmd)
    assert sel.index.item() == 1 and sel.agent_hits[0, 0] > 0
    torch.testing.assert_close(sel.traj[0], hit.plan.traj[0, 2, 1])
    # no agent in the way: CAS keeps the top plan, UCAS still leaves the uncertain boundary area
    free = _output(False)
    assert create_model("sparsedrive_base_tiny").select(free, cmd).index.item() == 0
    model = create_model("vad_uncad_tiny")
    apply_selection(model, SelectionConfig(lane_keep=0.0))
    sel = model.select(free, cmd)
    assert sel.index.item() == 1 and bool(sel.unc_flag_raw[0, 0] | sel.bd_steps[0, 0].any())
    # With the planners' lane keeping (on by default), candidate 0 first moves away from the
    # boundary it runs 0.4 m beside (one side only: towards 1.7 m from it, at most 1 m, growing
    # over 3 s), leaves the 0.5 m band and is kept.
    sel = create_model("vad_uncad_tiny").select(free, cmd)
    assert sel.index.item() == 0 and not bool(sel.bd_steps[0, 0].any())
    t = torch.arange(1, 7, dtype=torch.float32) * 0.5
    torch.testing.assert_close(sel.traj[0], torch.stack([t * 3.0, (t / 3.0).clamp(max=1.0)], -1))


def test_model_summary_and_list(capsys):
    text = summary("sparsedrive_uncad_tiny")
    assert "uncertainty" in text and "UncAD overhead over sparsedrive base" in text and "total" in text
    assert main(["model", "summary", "vad_base_small"]) == 0
    out = capsys.readouterr().out
    assert "+0 parameters" not in out and "encoder" in out
    assert main(["model", "list"]) == 0
    names = capsys.readouterr().out
    assert "vad_uncad_paper" in names and "sparsedrive_base_tiny" in names
    assert main(["model", "summary", "vad_huge"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "vad_huge" in err


def test_anchors_cli_fits_loadable_anchors(tmp_path, capsys):
    out = tmp_path / "anchors.npz"
    assert main(["anchors", "--data", "real-val", "--out", str(out), "--modes", "3"]) == 0
    a = load_anchors(out)
    assert a.shape == (3, 3, 6, 2) and np.isfinite(a).all()
    model = create_model("vad_tiny", mue=True, ugpnp=True, plan_modes=3)
    model.set_anchors(out)
    torch.testing.assert_close(model.plan_head.anchors, torch.from_numpy(a))
    assert main(["anchors", "--data", str(tmp_path / "nothing"), "--out", str(out)]) == 2
