"""``uncad demo``: the fast path end to end on the shipped checkpoints and real-val data, and the
``--train`` path (retrain, export, evaluate) with tiny configs."""

from __future__ import annotations

import json

import pytest
import yaml

from uncad import checkpoint as ck
from uncad.cli import main
from uncad.demo import DEMO_MODELS, repo_root
from uncad.errors import CheckpointError

SHIPPED = repo_root() / "checkpoints"


def test_shipped_checkpoints_are_small_safe_and_match_their_configs():
    total = 0
    for name in (*DEMO_MODELS, "vad_mue"):
        folder = SHIPPED / name
        state = ck.read_state(folder)
        cfg = yaml.safe_load((repo_root() / "configs" / f"{name}.yaml").read_text())
        assert state["config"]["model"]["name"] == cfg["model"]["name"] and state["config"]["seed"] == 0
        # trained with exactly the file's recipe (the switches; the resolved config adds defaults)
        assert state["config"]["model"]["overrides"] == cfg["model"]["overrides"], name
        assert (
            state["config"]["data"]["train"] == cfg["data"]["train"]
            and state["config"]["schedule"]["max_steps"] == cfg["schedule"]["max_steps"]
        )
        assert {p.name for p in folder.iterdir()} <= {ck.MODEL_FILE, ck.STATE_FILE, ck.CONFIG_FILE}
        total += sum(p.stat().st_size for p in folder.iterdir())
    assert total <= 20 * 2**20


def test_demo_fast_path_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--limit", "16", "--figures", "2", "--threads", "1"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert list(summary) == [*DEMO_MODELS, "baselines", "raster_readers", "paired", "versus_baselines"]
    assert 0 < summary["raster_readers"]["map_ap"]["mean_ap"] <= 1  # the no-learning map reference, same samples
    assert 0 < summary["raster_readers"]["detection"]["recall_2m"] <= 1  # and the no-learning detection reference
    assert "| Raster readers (no learning) |" in printed
    assert set(summary["baselines"]) == {"constant_velocity", "ego_mlp"}  # ego-status rows, scored on the same samples
    for name in DEMO_MODELS:  # detection beside planning, at the family's UCAS agent threshold
        det = summary[name]["detection"]
        assert det["unit"] == "fraction" and det["score_threshold"] == (0.5 if name.startswith("sparsedrive") else 0.4)
        mot = summary[name]["motion"]  # motion beside detection, matched the same way
        assert mot["unit"] == "m" and mot["num_matched"] == det["num_tp"] and mot["score_threshold"] == det["score_threshold"]
    assert "agent motion: top-1 mode vs every agent standing still" in printed and "| static FDE (m) |" in printed
    assert "| Constant velocity (ego status) |" in printed and "| Ego-status MLP |" in printed and "recall@2m visible" in printed
    paired = summary["paired"]
    assert [(r["family"], r["metric"]) for r in paired] == [
        (f, m) for f in ("vad", "sparsedrive") for m in ("l2", "collision_grid", "dacr")
    ]
    for r in paired:  # the paired means are the seed table's stp3 Avg (same scored samples)
        assert r["ci95"][0] <= r["diff"] <= r["ci95"][1] and r["n_boot"] == 10000 and r["block"] == 10
        assert r["base"] == pytest.approx(summary[r["baseline"]]["planning"]["stp3"]["all"][r["metric"]]["columns"]["avg"])
        assert r["num_samples"] == summary[r["uncad"]]["planning"]["stp3"]["all"][r["metric"]]["num_scored"]
    versus = summary["versus_baselines"]  # every model against each ego-status baseline, DE and CR
    assert sorted((r["model"], r["baseline"], r["metric"]) for r in versus) == sorted(
        (n, b, m) for n in DEMO_MODELS for b in ("constant_velocity", "ego_mlp") for m in ("l2", "collision_grid")
    )
    for r in versus:  # model − baseline, the means those of the tables
        assert r["ci95"][0] <= r["diff"] <= r["ci95"][1] and r["diff"] == pytest.approx(r["other"] - r["base"])
        assert r["other"] == pytest.approx(summary[r["model"]]["planning"]["stp3"]["all"][r["metric"]]["columns"]["avg"])
        assert r["base"] == pytest.approx(summary["baselines"][r["baseline"]]["planning"]["stp3"]["all"][r["metric"]]["columns"]["avg"])
    for name in DEMO_MODELS:
        rep = json.loads((out / name / "report.json").read_text())
        assert rep["num_samples"] == 16 and rep["data"] == "real-val"
        assert rep["planning"]["stp3"]["all"]["dacr"]["num_scored"] > 0
        assert f"| {name} |" in printed
    assert "calibration" in summary["vad_uncad"] and "calibration" not in summary["vad_base"]  # only MUE has b
    figs = sorted(out.glob("fig_*.png"))
    assert len(figs) == 2 and all(f.stat().st_size > 10_000 for f in figs)
    md = (out / "summary.md").read_text()
    assert "turning samples" in md and "straight samples" in md and "protocol stp3" in md
    assert "### real-val, paired difference, UncAD − baseline (stp3 Avg, block bootstrap)" in md
    assert "bootstrap draws of 10-sample segments of consecutive frames within a log" in md
    assert "| vad | CR (%) |" in md and "P(UncAD lower)" in printed
    assert "paired difference, model − ego-status baseline" in md and "| vad_uncad | ego_mlp | DE (m) |" in md


def test_demo_train_path_retrains_exports_and_evaluates(tmp_path):
    configs = tmp_path / "configs"
    configs.mkdir()
    # the baseline with a velocity head, so the motion refit runs too
    for name, model, over in (("vad_base", "vad_base_tiny", {"agent_velocity": True}), ("vad_uncad", "vad_uncad_tiny", {})):
        (configs / f"{name}.yaml").write_text(
            yaml.safe_dump(
                {
                    "name": name,
                    "threads": 1,
                    "model": {"name": model, "overrides": over},
                    "data": {"train": ["real-train"], "batch_size": 4},
                    "schedule": {"max_steps": 2},
                    "log": {"progress": False, "tensorboard": False},
                }
            )
        )
    out = tmp_path / "demo"
    args = [
        "demo",
        "--train",
        "--seeds",
        "0",
        "1",
        "--models",
        "vad_base",
        "vad_uncad",
        "--configs",
        str(configs),
        "--export",
        str(tmp_path / "exported"),
        "--out",
        str(out),
        "--limit",
        "6",
        "--figures",
        "1",
        "--threads",
        "1",
    ]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["vad_uncad"]["num_seeds"] == 2 and "spread" in summary["vad_uncad"]["planning"]["stp3"]["all"]["l2"]
    assert all(r["family"] == "vad" and r["seeds"] == [2, 2] for r in summary["paired"])
    assert ck.read_state(tmp_path / "exported" / "vad_uncad")["model"]["name"] == "vad_uncad_tiny"
    # the recipe's post-step: the MUE model's b calibrated on real-train, the baseline not
    from uncad.run_folder import find_latest

    assert "b_calibration" in ck.read_state(find_latest(out / "train" / "vad_uncad_seed0"))["extra"]
    base = ck.read_state(find_latest(out / "train" / "vad_base_seed0"))
    assert "b_calibration" not in (base.get("extra") or {})
    # and the velocity head's zero-offset motion mode, its scores refitted on real-train
    assert base["extra"]["motion_refit"]["data"] == "real-train" and base["model"]["overrides"]["motion_zero_mode"] is True
    assert "motion_refit" not in ck.read_state(find_latest(out / "train" / "vad_uncad_seed0"))["extra"]
    assert not (tmp_path / "exported" / "vad_uncad" / ck.OPTIM_FILE).exists()  # inference-only export
    assert (out / "train" / "vad_base_seed1" / "config.yaml").exists()
    with pytest.raises(CheckpointError, match="inference-only"):
        ck.load_training_state(tmp_path / "exported" / "vad_base", None)


def test_demo_oracle_adds_the_ground_truth_perception_analysis(tmp_path):
    out = tmp_path / "demo"
    args = [
        "demo",
        "--out",
        str(out),
        "--limit",
        "8",
        "--figures",
        "0",
        "--threads",
        "1",
        "--boot",
        "100",
        "--models",
        "vad_base",
        "vad_uncad",
        "sparsedrive_base",
        "--oracle",
    ]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (
        list(summary)
        == ["vad_base", "vad_uncad", "sparsedrive_base", "baselines", "raster_readers", "paired", "versus_baselines", "oracle"]
        and summary["paired"]
    )
    oracle = summary["oracle"]
    assert not oracle["vad_base"]["applicable"] and oracle["vad_base"]["rows"] == {}
    for name in ("vad_uncad", "sparsedrive_base"):  # UCAS and CAS: the planner's own row is its report
        assert oracle[name]["applicable"] and oracle[name]["scale_m"] == 0.5
        assert oracle[name]["rows"]["planner"]["planning"]["stp3"]["all"]["dacr"] == summary[name]["planning"]["stp3"]["all"]["dacr"]
    md = (out / "summary.md").read_text()
    assert "### Selection with ground-truth perception (analysis)" in md and "oracle selection not applicable" in md
    assert "### real-val, paired difference" in md
