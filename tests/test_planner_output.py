"""The one numpy planner output (uncad.planner_output.PlannerOutput): what eval, the closed-loop
rollout and the figures read. Hand-built batches check take / concat / the command's candidates;
a real planner on real samples checks that planner_output keeps what the model produced."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncad.batch import collate
from uncad.errors import ContractError
from uncad.model.registry import create_model
from uncad.planner_output import PlannerOutput, planner_output
from uncad.selection import SelectionConfig, apply_selection

from model_fixtures import make_sample


def _hand_built(n: int = 3) -> PlannerOutput:
    rng = np.random.default_rng(0)
    cand = rng.normal(size=(n, 3, 4, 6, 2)).astype(np.float32)
    command = np.array([2, 0, 1][:n])
    return PlannerOutput(
        traj=cand[np.arange(n), command, 1],
        top=cand[np.arange(n), command, 0],
        command=command,
        selected=np.ones(n, np.int64),
        changed=np.ones(n, bool),
        candidates=cand,
        agent_boxes=np.zeros((n, 2, 5), np.float32),
        agent_scores=np.array([[[0.1, 0.7], [0.3, 0.2]]] * n, np.float32),
        flags={"unc": np.arange(n, dtype=float)},
        sample_ids=[f"s{i}" for i in range(n)],
    )


def test_command_candidates_are_the_candidates_of_each_samples_command():
    out = _hand_built()
    cc = out.command_candidates()
    assert cc.shape == (3, 4, 6, 2)
    for i, c in enumerate(out.command):
        np.testing.assert_array_equal(cc[i], out.candidates[i, c])
    # the selected index 1 of the command is the plan
    np.testing.assert_array_equal(cc[:, 1], out.traj)
    np.testing.assert_allclose(out.agent_max_scores(), [[0.7, 0.3]] * 3, rtol=1e-6)


def test_take_and_concat_round_trip():
    out = _hand_built()
    one = out.take([1])
    assert len(one) == 1 and one.sample_ids == ["s1"] and one.flags["unc"].tolist() == [1.0]
    np.testing.assert_array_equal(one.candidates[0], out.candidates[1])
    back = PlannerOutput.concat([out.take([0]), out.take(slice(1, 3))])
    assert back.sample_ids == out.sample_ids
    for name in ("traj", "top", "command", "candidates", "agent_scores"):
        np.testing.assert_array_equal(getattr(back, name), getattr(out, name))
    np.testing.assert_array_equal(back.flags["unc"], out.flags["unc"])
    with pytest.raises(ContractError, match="batch"):
        out.take(0)


def test_scripted_output_has_only_a_plan():
    out = PlannerOutput(traj=np.zeros((2, 6, 2), np.float32))
    assert out.command_candidates() is None and out.agent_max_scores() is None and len(out) == 2
    assert len(PlannerOutput.concat([out, out])) == 4


def test_bad_shapes_name_the_field():
    with pytest.raises(ContractError, match=r"PlannerOutput\.traj"):
        PlannerOutput(traj=np.zeros((6, 2)))
    with pytest.raises(ContractError, match=r"PlannerOutput\.command"):
        PlannerOutput(traj=np.zeros((2, 6, 2)), command=np.zeros(3, np.int64))
    with pytest.raises(ContractError, match=r"sample_ids"):
        PlannerOutput(traj=np.zeros((2, 6, 2)), sample_ids=["a"])
    with pytest.raises(ContractError, match=r"command"):
        PlannerOutput(traj=np.zeros((1, 6, 2)), candidates=np.zeros((1, 3, 2, 6, 2))).command_candidates()


@pytest.mark.parametrize("name", ["vad_uncad_tiny", "sparsedrive_base_tiny"])
def test_planner_output_keeps_what_the_planner_produced(name):
    torch.manual_seed(0)
    planner = create_model(name).eval()
    samples = [make_sample(i, 3, 4) for i in range(3)]
    inputs, _ = collate(samples[:3])
    with torch.no_grad():
        out = planner(inputs)
        sel = planner.select(out, inputs.command)
    po = planner_output(planner, inputs, [s.meta.sample_id for s in samples[:3]])
    np.testing.assert_array_equal(po.traj, sel.traj.numpy())
    np.testing.assert_array_equal(po.selected, sel.index.numpy())
    np.testing.assert_array_equal(po.candidates, out.plan.traj.numpy())
    np.testing.assert_array_equal(po.map_points, out.map.points.numpy())
    # the selected and the top plan are the command's candidates as the selection scored them
    # (moved into their lane by the planners' lane keeping); the candidates are the head's own
    top_idx = po.candidate_logits[np.arange(3), po.command].argmax(-1)
    scored = sel.candidates.numpy()
    np.testing.assert_array_equal(po.scored_candidates, scored)
    np.testing.assert_array_equal(po.selection_candidates(), scored)
    np.testing.assert_array_equal(scored[np.arange(3), po.selected], po.traj)
    np.testing.assert_array_equal(po.top, scored[np.arange(3), top_idx])
    assert np.abs(scored - po.command_candidates()).max() <= planner.selection_config().lane_keep + 1e-5
    # without lane keeping they are the head's candidates themselves
    apply_selection(planner, SelectionConfig(lane_keep=0.0))
    po = planner_output(planner, inputs, [s.meta.sample_id for s in samples[:3]])
    np.testing.assert_array_equal(po.command_candidates()[np.arange(3), po.selected], po.traj)
    np.testing.assert_array_equal(po.top, po.command_candidates()[np.arange(3), top_idx])
    np.testing.assert_array_equal(po.changed, po.selected != po.candidate_logits[np.arange(3), po.command].argmax(-1))
    assert po.agent_scores.shape[:2] == po.agent_boxes.shape[:2]
    # UCAS and CAS both report their per-candidate checks as shares of the candidates
    assert set(po.flags) == {"unc", "boundary", "agent"}
    assert all(((v >= 0) & (v <= 1)).all() and v.shape == (3,) for v in po.flags.values())
