"""``uncad.oracle``: selection with ground-truth perception. Hand-built scenes with known answers
(a GT boundary or agent on candidate 0's path, masked-out elements, future steps without GT),
the planner only ever seeing its InputBatch, and the shipped ``vad_uncad`` on a few real-val
samples against ``uncad.eval.evaluate_planner``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from uncad.batch import InputBatch, collate
from uncad.cli import main
from uncad.demo import repo_root
from uncad.errors import ConfigError
from uncad.metrics.report import TABLE_METRICS
from uncad.data.sources import load_data
from uncad.scoring import EvalConfig, evaluate_planner, load_data_for, load_planner
from uncad.model.registry import create_model
from uncad.oracle import ORACLE_LOGIT, PARK_DISTANCE, oracle_agents, oracle_map, oracle_markdown, oracle_selection
from uncad.predictions import MapPrediction, PlanCandidates
from uncad.scene import AgentClass, MapClass
from uncad.select import UCASConfig, select_plan

torch.set_num_threads(1)
T = 6
STEPS = torch.arange(1, T + 1, dtype=torch.float32)
# Candidate 0 drives straight ahead (x = 1.5 t) through the wall at x = 4.5 (waypoint 3 lies on it); candidate 1 keeps 8 m to the left.
STRAIGHT = torch.stack([1.5 * STEPS, torch.zeros(T)], -1)
LEFT = torch.stack([1.5 * STEPS, torch.full((T,), 8.0)], -1)
WALL = np.stack([np.full(20, 4.5), np.linspace(-3, 3, 20)], -1).astype(np.float32)  # x = 4.5, |y| <= 3


@pytest.fixture(scope="module")
def real_samples():
    return load_data("real-val", limit=8)  # the default raster, as the tiny test models read it


@pytest.fixture(scope="module")
def shipped_samples():
    return load_data_for([repo_root() / "checkpoints" / "vad_uncad"], "real-val", limit=8)  # the raster the shipped model reads


def _plan(batch: int, n: int = 2) -> PlanCandidates:
    """Every command: candidate 0 = STRAIGHT (best score), 1 = LEFT, the rest copies of STRAIGHT scored lower."""
    traj = torch.stack([STRAIGHT, LEFT, *[STRAIGHT] * (n - 2)])
    logits = torch.tensor([2.0, 1.0, *[0.0] * (n - 2)])
    return PlanCandidates(traj=traj.expand(batch, 3, n, T, 2).clone(), logits=logits.expand(batch, 3, n).clone())


def _scene(samples, map_points=None, map_cls=None, boxes=None, future=None, future_mask=None):
    """The samples with their map and agents replaced (numpy, one element / agent per entry)."""
    out = []
    for s in samples:
        t = s.targets
        repl = {}
        if map_points is not None:
            repl.update(map_points=np.asarray(map_points, np.float32), map_cls=np.asarray(map_cls, np.int64))
        if boxes is not None:
            a = len(boxes)
            repl.update(
                agent_boxes=np.asarray(boxes, np.float32).reshape(a, 5),
                agent_cls=np.full(a, int(AgentClass.VEHICLE), np.int64),
                agent_vel=np.zeros((a, 2), np.float32),
                agent_future=np.asarray(future, np.float32).reshape(a, T, 2),
                agent_future_mask=np.asarray(future_mask, bool).reshape(a, T),
            )
        out.append(dataclasses.replace(s, targets=dataclasses.replace(t, **repl)))
    return out


def _targets(samples, **scene):
    return collate(_scene(samples, **scene))[1]


def _no_agents():
    return dict(boxes=np.zeros((0, 5)), future=np.zeros((0, T, 2)), future_mask=np.zeros((0, T), bool))


def test_oracle_map_is_the_gt_map_with_confident_logits_and_the_given_scale(real_samples):
    tg = _targets(real_samples[:2], map_points=[WALL, WALL + 1], map_cls=[int(MapClass.BOUNDARY), int(MapClass.DIVIDER)])
    pred, mask = oracle_map(tg, 0.7)
    assert torch.equal(pred.points, tg.map_points) and torch.equal(mask, tg.map_mask)
    assert torch.all(pred.scale == 0.7) and pred.scale.shape == pred.points.shape
    assert pred.logits[0, 0].tolist() == [-ORACLE_LOGIT, -ORACLE_LOGIT, ORACLE_LOGIT]
    assert pred.logits[0, 1].tolist() == [ORACLE_LOGIT, -ORACLE_LOGIT, -ORACLE_LOGIT]
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="scale_m"):
            oracle_map(tg, bad)


def test_gt_boundary_on_candidate_0_makes_the_oracle_map_avoid_it(real_samples):
    tg = _targets(real_samples[:2], map_points=[WALL], map_cls=[int(MapClass.BOUNDARY)])
    cmd = tg.command
    plan = _plan(2)
    gt_map, mask = oracle_map(tg, 0.5)
    for cfg in (UCASConfig.vad(), UCASConfig.sparsedrive()):
        assert select_plan(plan, cmd, gt_map, None, dataclasses.replace(cfg, use_agents=False), map_mask=mask).index.tolist() == [1, 1]
        # each map check alone sees it: the boundary step check and the uncertain-area check
        only_bd = dataclasses.replace(cfg, use_agents=False, use_uncertainty=False)
        only_unc = dataclasses.replace(cfg, use_agents=False, use_boundary=False)
        assert select_plan(plan, cmd, gt_map, None, only_bd, map_mask=mask).index.tolist() == [1, 1]
        assert select_plan(plan, cmd, gt_map, None, only_unc, map_mask=mask).index.tolist() == [1, 1]
    # masked out (as padding is), or not a boundary: no effect, the top score wins
    cfg = dataclasses.replace(UCASConfig.vad(), use_agents=False)
    assert select_plan(plan, cmd, gt_map, None, cfg, map_mask=torch.zeros_like(mask)).index.tolist() == [0, 0]
    divider = _targets(real_samples[:2], map_points=[WALL], map_cls=[int(MapClass.DIVIDER)])
    assert select_plan(plan, cmd, *oracle_map(divider, 0.5)[:1], None, cfg, map_mask=divider.map_mask).index.tolist() == [0, 0]


def test_gt_agent_on_candidate_0_makes_the_oracle_agents_avoid_it_and_masked_agents_do_not(real_samples):
    stopped = np.tile([[7.5, 0.0]], (T, 1))  # a car standing on candidate 0's path
    tg = _targets(real_samples[:2], boxes=[[7.5, 0.0, 0.0, 4.0, 2.0]], future=[stopped], future_mask=[np.ones(T, bool)])
    agents, mask = oracle_agents(tg)
    assert agents.motion.shape == (2, 1, 1, T, 2) and agents.motion_logits.shape == (2, 1, 1)
    assert torch.equal(agents.boxes, tg.agent_boxes) and torch.equal(mask, tg.agent_mask)
    assert agents.logits[0, 0].tolist() == [ORACLE_LOGIT, -ORACLE_LOGIT, -ORACLE_LOGIT, -ORACLE_LOGIT]
    plan = _plan(2)
    for cfg in (UCASConfig.cas(UCASConfig.vad()), UCASConfig.cas()):
        sel = select_plan(plan, tg.command, None, agents, cfg, agent_mask=mask)
        assert sel.index.tolist() == [1, 1] and (sel.agent_hits[:, 0] > 0).all() and (sel.agent_hits[:, 1] == 0).all()
        assert select_plan(plan, tg.command, None, agents, cfg, agent_mask=torch.zeros_like(mask)).index.tolist() == [0, 0]


def test_future_steps_without_gt_are_parked_far_away_and_never_collide(real_samples):
    stopped = np.tile([[7.5, 0.0]], (T, 1))
    known = np.zeros(T, bool)
    known[0] = True  # GT only at step 1, where candidate 0 (x = 1.5) is still far from x = 7.5
    tg = _targets(real_samples[:2], boxes=[[7.5, 0.0, 0.0, 4.0, 2.0]], future=[stopped], future_mask=[known])
    agents, mask = oracle_agents(tg)
    motion = agents.motion[:, 0, 0]
    assert torch.equal(motion[:, 0], tg.agent_future[:, 0, 0])
    assert torch.allclose(motion[:, 1:], torch.tensor([7.5 + PARK_DISTANCE, 0.0]).expand(2, T - 1, 2))  # along its heading
    sel = select_plan(_plan(2), tg.command, None, agents, UCASConfig.cas(UCASConfig.vad()), agent_mask=mask)
    assert sel.index.tolist() == [0, 0] and (sel.agent_hits == 0).all()


def _scripted(name: str, seen: list):
    """A tiny planner whose candidates are :func:`_plan` and whose own map/agents detect nothing;
    it records the type of everything it is called with."""
    planner = create_model(name)
    planner.eval()
    forward = planner.forward

    def scripted(inputs):
        seen.append(type(inputs))
        out = forward(inputs)
        m, a = out.map, out.agents
        return dataclasses.replace(
            out,
            map=MapPrediction(m.points, torch.full_like(m.logits, -ORACLE_LOGIT), m.scale),
            agents=dataclasses.replace(a, logits=torch.full_like(a.logits, -ORACLE_LOGIT)),
            plan=_plan(inputs.batch_size, out.plan.traj.shape[2]),
        )

    planner.forward = scripted
    return planner


def test_oracle_selection_rows_on_a_scripted_planner(real_samples):
    seen: list = []
    planner = _scripted("vad_uncad_tiny", seen)
    samples = _scene(real_samples[:5], map_points=[WALL], map_cls=[int(MapClass.BOUNDARY)], **_no_agents())
    res = oracle_selection(planner, samples, batch_size=2)
    assert seen == [InputBatch] * 3  # once per batch, its inputs only
    assert res["applicable"] and res["reason"] is None and res["num_samples"] == 5 and res["num_candidates"] == 6
    rows = res["rows"]
    assert list(rows) == ["planner", "top", "oracle_map", "oracle_agents", "oracle_map_agents"]
    assert [rows[n]["changed_fraction"] for n in rows] == [0.0, 0.0, 1.0, 0.0, 1.0]
    assert rows["oracle_map"]["changed_vs_planner_fraction"] == 1.0
    assert rows["oracle_map"]["checks"] == ["uncertainty", "boundary", "agents"]
    assert (rows["oracle_map"]["map"], rows["oracle_map"]["agents"]) == ("oracle", "predicted")
    for name, row in rows.items():
        assert list(row["planning"]) == ["stp3"] and list(row["planning"]["stp3"]) == ["all", "turning", "straight"]
        assert list(row["planning"]["stp3"]["all"]) == list(TABLE_METRICS)
    assert rows["oracle_agents"]["planning"] == rows["top"]["planning"] == rows["planner"]["planning"]
    assert rows["oracle_map"]["planning"] == rows["oracle_map_agents"]["planning"] != rows["top"]["planning"]
    md = oracle_markdown({"scripted": res}, "real-val")
    assert "## Selection with ground-truth perception (analysis)" in md and "not a model result" in md
    assert "| UCAS, GT map + predicted agents | uncertainty, boundary, agents |" in md


def test_oracle_selection_is_not_applicable_when_the_planner_selects_nothing(real_samples):
    seen: list = []
    res = oracle_selection(_scripted("vad_base_tiny", seen), real_samples[:2])
    assert not res["applicable"] and "selection is off" in res["reason"] and res["rows"] == {} and seen == []
    assert "oracle selection not applicable" in oracle_markdown({"vad_base": res})
    with pytest.raises(ConfigError, match="scale_m"):
        oracle_selection(_scripted("vad_base_tiny", seen), real_samples[:2], scale_m=0.0)


def test_a_deterministic_map_head_runs_the_predicted_map_row_without_the_uncertainty_check(real_samples):
    planner = _scripted("sparsedrive_base_tiny", [])
    res = oracle_selection(planner, real_samples[:2])
    assert planner.selection_config().use_agents and res["applicable"]
    assert res["rows"]["planner"]["checks"] == ["agents"]
    assert res["rows"]["oracle_agents"]["checks"] == ["boundary", "agents"]
    assert res["rows"]["oracle_map_agents"]["checks"] == ["uncertainty", "boundary", "agents"]


def test_shipped_vad_uncad_on_real_val_matches_evaluate(shipped_samples):
    model, _ = load_planner(repo_root() / "checkpoints" / "vad_uncad")
    res = oracle_selection(model, shipped_samples, batch_size=4)
    rep = evaluate_planner(model, shipped_samples, EvalConfig(batch_size=4))  # same batches: bit-identical forward passes
    assert res["applicable"] and res["num_samples"] == 8
    assert json.loads(json.dumps(res)) == res  # plain JSON
    for subset in ("all", "turning", "straight"):
        for m in TABLE_METRICS:
            assert res["rows"]["planner"]["planning"]["stp3"][subset][m] == rep["planning"]["stp3"][subset][m]
    assert {m: res["rows"]["top"]["planning"]["stp3"]["all"][m] for m in TABLE_METRICS} == rep["selection"]["top_plan_stp3"]
    assert res["rows"]["planner"]["changed_fraction"] == pytest.approx(rep["selection"]["changed_fraction"])
    assert res["selection_config"]["nll_threshold"] == model.selection_config().nll_threshold


def test_eval_cli_oracle(tmp_path, capsys):
    out = tmp_path / "eval"
    ckpt = str(repo_root() / "checkpoints" / "vad_uncad")
    assert main(["eval", ckpt, "--limit", "4", "--threads", "1", "--out", str(out), "--oracle", "--oracle-scale", "0.3"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["oracle"]["scale_m"] == 0.3 and rep["oracle"]["applicable"] and len(rep["oracle"]["rows"]) == 5
    assert rep["oracle"]["rows"]["planner"]["planning"]["stp3"]["all"]["l2"] == rep["planning"]["stp3"]["all"]["l2"]
    assert "## Selection with ground-truth perception (analysis)" in (out / "report.md").read_text()
    plain = tmp_path / "plain"
    assert main(["eval", ckpt, "--limit", "4", "--threads", "1", "--out", str(plain)]) == 0
    assert "oracle" not in json.loads((plain / "report.json").read_text())
    assert "ground-truth perception" not in (plain / "report.md").read_text()
    capsys.readouterr()
    assert main(["eval", ckpt, "--limit", "4", "--out", str(tmp_path / "bad"), "--oracle", "--oracle-scale", "-1"]) == 2
    assert "scale_m: expected a finite number > 0" in capsys.readouterr().err and not (tmp_path / "bad").exists()
