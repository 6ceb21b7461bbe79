"""``uncad eval`` / ``uncad ablate``: hand-built cases with known table values, and the CLIs on
the shipped real data with tiny planners."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
import torch

from model_fixtures import ego_only_targets

from uncad import checkpoint as ck
from uncad.cli import main
from uncad.metrics.report import calibration_table, comparison_table, mean_spread, planning_results, planning_tables
from uncad.metrics.planning import PlanningTargets
from uncad.model.registry import create_model
from uncad.scene import AgentClass, Command, Targets

T = 6
GT = np.stack([2.5 * np.arange(1, T + 1), np.zeros(T)], 1)


def _targets(drivable, obstacle=None, complete=True) -> Targets:
    """Straight GT at 5 m/s; ``obstacle`` = (step, x, y) puts one 4 x 2 m vehicle there."""
    k = 1 if obstacle else 0
    boxes = np.zeros((T, k, 5), np.float32)
    mask = np.zeros((T, k), bool)
    if obstacle:
        step, x, y = obstacle
        boxes[step - 1, 0] = (x, y, 0.0, 4.0, 2.0)
        mask[step - 1, 0] = True
    fmask = np.ones(T, bool)
    fmask[-1] = complete
    return ego_only_targets(
        GT,
        ego_future_mask=fmask,
        drivable=drivable,
        obstacle_boxes=boxes,
        obstacle_cls=np.full((T, k), int(AgentClass.VEHICLE), np.int64),
        obstacle_mask=mask,
    )


def test_tables_split_turning_and_straight_with_known_values():
    narrow, wide = shapely.box(-50, -3, 50, 3), shapely.box(-50, -10, 50, 10)
    x3, x4 = GT[2, 0], GT[3, 0]
    targets = [
        _targets(narrow),  # A turning: 1 m off every step, leaves the road at step 6
        _targets(narrow),  # B turning: 1 m off every step
        _targets(wide, obstacle=(3, x3 + 0.5, 0.0)),  # S1 straight: obstacle on the GT path (GT hits too: not counted)
        _targets(wide, obstacle=(4, x4 + 0.5, 6.0)),  # S2 straight: swerves into a car at step 4
        _targets(wide, complete=False),  # incomplete: skipped by stp3
    ]
    plans = np.repeat(GT[None], 5, 0).copy()
    plans[0, :, 1] = 1.0
    plans[0, 5, 1] = 5.0
    plans[1, :, 1] = 1.0
    plans[3, 3, 1] = 6.0
    plans[4] += 3.0
    command = np.array([Command.LEFT, Command.RIGHT, Command.STRAIGHT, Command.STRAIGHT, Command.STRAIGHT])
    res = planning_results(plans, PlanningTargets.from_targets(targets))
    tab = planning_tables(res, command, ["stp3"])["stp3"]

    def cols(subset, metric):
        c = tab[subset][metric]["columns"]
        return [c["1s"], c["2s"], c["3s"], c["avg"]]

    def avg(v):
        return v + [sum(v) / 3]

    assert cols("turning", "l2") == pytest.approx(avg([1.0, 1.0, 16 / 12]))
    assert cols("straight", "l2") == pytest.approx(avg([0.0, 6 / 8, 6 / 12]))
    assert cols("all", "l2") == pytest.approx(avg([2 / 4, 14 / 16, 22 / 24]))
    assert cols("turning", "dacr") == pytest.approx(avg([0.0, 0.0, 1 / 12]))
    assert cols("straight", "dacr") == pytest.approx([0.0] * 4)
    assert cols("straight", "collision_grid") == pytest.approx(avg([0.0, 1 / 8, 1 / 12]))
    assert cols("straight", "collision_box") == pytest.approx(avg([0.0, 1 / 8, 1 / 12]))
    assert cols("turning", "collision_grid") == pytest.approx([0.0] * 4)
    assert tab["straight"]["l2"]["num_scored"] == 2 and tab["straight"]["l2"]["num_skipped_incomplete"] == 1
    assert tab["all"]["l2"]["num_scored"] == 4 and tab["turning"]["l2"]["num_scored"] == 2
    md = comparison_table({"hand-built": {"planning": {"stp3": tab}}}, "stp3", "turning")
    assert "| hand-built | 1.00 | 1.00 | 1.33 | 1.11 | 0.00 |" in md and "protocol stp3" in md and "subset turning, 2 scored" in md


def test_mean_spread_over_seeds():
    def rep(v):
        return {"planning": {"stp3": {"all": {"l2": {"columns": {"1s": v, "2s": 2 * v, "3s": None, "avg": v}}}}}}

    out = mean_spread([rep(1.0), rep(3.0), rep(2.0)])
    agg = out["planning"]["stp3"]["all"]["l2"]
    assert agg["columns"] == {"1s": 2.0, "2s": 4.0, "3s": None, "avg": 2.0}
    assert agg["spread"]["1s"] == 1.0 and agg["spread"]["2s"] == 2.0 and out["num_seeds"] == 3


def test_mean_spread_averages_the_map_ap_per_class_the_table_prints():
    from uncad.metrics.report import perception_table

    def rep(mean, boundary, divider):
        return {"planning": {}, "map_ap": {"mean_ap": mean, "ap_class": {"boundary": boundary, "divider": divider, "ped_crossing": 0.1}}}

    out = mean_spread([rep(0.2, 0.10, 0.50), rep(0.3, 0.20, 0.60), rep(0.25, 0.15, 0.40)])
    assert out["map_ap"]["ap_class"]["boundary"] == pytest.approx(0.15) and out["map_ap"]["spread_class"]["divider"] == pytest.approx(0.1)
    row = perception_table({"m": out}).splitlines()[2]
    assert "| 25.0 ± 5.0 | 15.0 ± 5.0 | 50.0 ± 10.0 |" in row


def _save(model, folder, **overrides):
    ident = ck.model_identity(model, model.name, overrides)
    return ck.save_checkpoint(folder, model, ident, step=0, epoch=0)


def test_eval_cli_writes_json_and_markdown(tmp_path, capsys):
    torch.manual_seed(0)
    folder = _save(create_model("vad_uncad_tiny"), tmp_path / "ck")
    rc = main(["eval", str(folder), "--data", "real-val", "--limit", "10", "--out", str(tmp_path / "out"), "--threads", "1"])
    assert rc == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["num_samples"] == 10 and rep["model"]["name"] == "vad_uncad_tiny"
    assert set(rep["planning"]) == {"stp3", "uniad"} and set(rep["planning"]["stp3"]) == {"all", "turning", "straight"}
    assert rep["planning"]["stp3"]["all"]["l2"]["num_scored"] > 0
    md = (tmp_path / "out" / "report.md").read_text()
    assert "DE (m) [stp3]" in md and "[uniad]" in md and "## turning samples" in md
    printed = capsys.readouterr().out
    assert "protocol stp3" in printed
    # an MUE (Laplace) map head: the calibration summary is printed beside the tables, as in the report
    assert rep["calibration"]["coverage"] and "Calibration of the map uncertainty b (Laplace head):" in printed
    row = calibration_table({"m": rep}).splitlines()[3]  # "| m | divider 1·b | ... |": this model's coverage row
    assert "| nominal (Laplace) | 63.2 | 86.5 | 95.0 |" in printed and row[len("| m ") :] in printed
    assert printed.index("Calibration of the map uncertainty") < printed.index("wrote ")


def test_eval_cli_refuses_pickles_in_one_line(tmp_path, capsys):
    (tmp_path / "model.pt").write_bytes(b"\x80\x04K\x01.")
    assert main(["eval", str(tmp_path), "--data", "real-val"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "pickle" in err and "model.pt" in err


def test_ablate_builds_table3_rows_from_three_models(tmp_path):
    torch.manual_seed(0)
    _save(create_model("vad_base_tiny"), tmp_path / "vad_base")
    _save(create_model("vad_tiny", mue=True), tmp_path / "vad_mue", mue=True)
    _save(create_model("vad_uncad_tiny"), tmp_path / "vad_uncad")
    out = tmp_path / "out"
    assert main(["ablate", "--checkpoints", str(tmp_path), "--data", "real-val", "--limit", "8", "--out", str(out), "--threads", "1"]) == 0
    rows = json.loads((out / "ablation.json").read_text())
    assert list(rows) == ["ID-1", "ID-2", "ID-3", "ID-4", "ID-5"]
    for i in ("ID-1", "ID-2", "ID-3"):  # no selection: the top-scored plan is taken
        assert rows[i]["selection"]["changed_fraction"] == 0.0
    md = (out / "ablation.md").read_text().splitlines()
    assert md[2].startswith("| 1 |  |  |  |  |") and md[6].startswith("| 5 | ✓ | ✓ |  | ✓ |")
    # a checkpoint in the wrong slot is named, not silently scored
    _save(create_model("vad_base_tiny"), tmp_path / "vad_mue")
    import argparse

    from uncad.errors import CheckpointError
    from uncad.ablate import _cmd_ablate

    with pytest.raises(CheckpointError, match=r"vad_mue: model: expected mue=True, ugpnp=False for Table 3 row ID-2"):
        _cmd_ablate(
            argparse.Namespace(
                checkpoints=str(tmp_path), data="real-val", limit=4, out=str(out), batch_size=4, seed=0, threads=1, perception="clear"
            )
        )


def test_eval_reads_a_folder_of_raw_logs(tmp_path):
    from uncad.demo import repo_root

    torch.manual_seed(0)
    folder = _save(create_model("sparsedrive_uncad_tiny"), tmp_path / "ck")
    raw = repo_root() / "data" / "real" / "raw_excerpt" / "scenarionet"  # 3 s ScenarioNet excerpts: no complete future
    assert main(["eval", str(folder), "--data", str(raw), "--out", str(tmp_path / "out"), "--threads", "1"]) == 0
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    l2 = rep["planning"]
    assert rep["num_samples"] == 6 and l2["uniad"]["all"]["l2"]["num_scored"] == 6
    assert l2["stp3"]["all"]["l2"]["num_scored"] == 0 and l2["stp3"]["all"]["l2"]["num_skipped_incomplete"] == 6


def test_eval_save_predictions_is_reproduced_exactly_by_evaluate(tmp_path, capsys):
    """`uncad eval --save-predictions` writes plan, candidates, map and agents (boxes, scores,
    motion modes, velocity); `uncad evaluate` on that file gives the eval report's planning, map,
    calibration, detection and motion numbers exactly."""
    torch.manual_seed(0)
    folder = _save(create_model("sparsedrive_uncad_tiny", agent_velocity=True), tmp_path / "ck", agent_velocity=True)
    npz = tmp_path / "pred.npz"
    args = [
        "eval",
        str(folder),
        "--data",
        "real-val",
        "--limit",
        "12",
        "--out",
        str(tmp_path / "out"),
        "--threads",
        "1",
        "--save-predictions",
        str(npz),
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    det = rep["detection"]
    assert det["unit"] == "fraction" and (det["score_threshold"], det["score_inclusive"]) == (
        0.5,
        True,
    )  # the SparseDrive planners' agent threshold
    assert det["num_gt"] > det["num_gt_visible"] > 0 and all(0.0 <= det[k] <= 1.0 for k in ("recall_2m", "recall_2m_all", "precision_2m"))
    assert "recall@2m visible" in printed and "## Agent detection" in (tmp_path / "out" / "report.md").read_text()
    mot = rep["motion"]
    assert mot["unit"] == "m" and mot["has_velocity"] and mot["num_matched"] == det["num_tp"]
    assert mot["all"]["num_agents"] == mot["num_scored"] and mot["num_scored"] > 0 and mot["all"]["velocity_error"] is not None
    assert "## Agent motion" in (tmp_path / "out" / "report.md").read_text()
    with np.load(npz) as f:
        assert f["plan"].shape == (12, 6, 2) and f["candidates"].shape[:2] == (12, 3) and f["agent_scores"].shape[-1] == 4
        assert {"map_points", "map_scores", "map_scale", "agent_boxes", "candidate_logits", "selected", "top_plan"} <= set(f.files)
        # the plan is the selected one of the candidates as the selection scored them (lane keeping moved them)
        scored, rows = f["scored_candidates"], np.arange(12)
        assert scored.shape == f["candidates"].shape[:1] + f["candidates"].shape[2:]
        np.testing.assert_array_equal(scored[rows, f["selected"]], f["plan"])
        a = f["agent_boxes"].shape[1]
        assert f["agent_motion"].shape[:2] == (12, a) and f["agent_motion"].shape[-2:] == (6, 2)
        assert f["agent_motion_logits"].shape == f["agent_motion"].shape[:3] and f["agent_velocity"].shape == (12, a, 2)
    assert main(["evaluate", "--predictions", str(npz), "--data", "real-val", "--allow-missing", "--out", str(tmp_path / "ev")]) == 0
    ev = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert ev["num_evaluated"] == 12
    for section in ("detection", "motion", "map_ap", "calibration"):
        assert ev[section] == rep[section], section
    rows = [m for m in ev["metrics"] if m["metric"] in rep["planning"][m["protocol"]]["all"]]
    assert len(rows) == 10 and all(m == rep["planning"][m["protocol"]]["all"][m["metric"]] for m in rows)


def test_eval_baselines_adds_the_ego_status_rows(tmp_path, capsys):
    torch.manual_seed(0)
    folder = _save(create_model("vad_base_tiny"), tmp_path / "ck")
    args = ["eval", str(folder), "--data", "real-val", "--limit", "10", "--out", str(tmp_path / "out"), "--threads", "1", "--baselines"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert set(rep["baselines"]) == {"constant_velocity", "ego_mlp"}
    for b in rep["baselines"].values():
        assert "detection" not in b and "map_ap" not in b and set(b["not_scored"]) == {"map", "detection", "motion"}
        assert b["planning"]["stp3"]["all"]["l2"]["num_scored"] == rep["planning"]["stp3"]["all"]["l2"]["num_scored"]
    assert "| Constant velocity (ego status) |" in printed and "| Ego-status MLP |" in printed and "no agent detections" in printed
    assert "calibration" not in rep and "Calibration of the map uncertainty" not in printed  # no Laplace head, no summary
    assert "Against the ego-status baselines" in (tmp_path / "out" / "report.md").read_text()
    readers = rep["raster_readers"]  # the no-learning perception references, on the same samples
    assert readers["detection"]["num_gt"] == rep["detection"]["num_gt"] and 0 < readers["detection"]["recall_2m"] <= 1
    assert 0 < readers["map_ap"]["mean_ap"] <= 1 and "| Raster readers (no learning) |" in printed


def test_calibration_table_prints_coverage_beside_the_nominal():
    cov = {
        "divider": {"1.0": {"empirical": 0.6}, "2.0": {"empirical": 0.9}, "3.0": {"empirical": 0.99}},
        "boundary": {"1.0": {"empirical": None}},
    }
    md = calibration_table({"m": {"calibration": {"coverage": cov}}, "baseline": {"not_scored": {"map": "x"}}})
    assert "| nominal (Laplace) | 63.2 | 86.5 | 95.0 |" in md
    assert "| m | 60.0 | 90.0 | 99.0 | – | – | – |" in md and "baseline" not in md
    assert calibration_table({"baseline": {}}) == ""


def test_eval_still_exports_the_names_that_moved_to_the_library():
    """uncad.eval re-exports what lived there before uncad.scoring (scripts import them from it)."""
    from uncad import eval as ev, scoring

    for name in ("EvalConfig", "predict", "score", "evaluate_planner", "map_quality", "report_markdown", "write_report", "load_planner"):
        assert getattr(ev, name) is getattr(scoring, name), name
