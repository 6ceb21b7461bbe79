"""``uncad.selection``: one typed ``selection`` section and one flag form for every command.

Hand-built cases: the section's keys are UCASConfig's, bad values fail in one line naming the
key, the planners' own selections resolve to what the switches always gave (pinned against the
formula written out here, and on the shipped checkpoints), older checkpoints that stored
``ignore_agents_behind`` as a model setting still load, and ``eval``, ``demo``, ``ablate`` and
``closed-loop`` take the same flags and record the selection they ran."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import yaml

from uncad import checkpoint as ck
from uncad.cli import build_parser, main
from uncad.config import load_config
from uncad.demo import repo_root
from uncad.errors import CheckpointError, ConfigError
from uncad.scoring import load_data_for, load_planner, predict
from uncad.model.families import PlannerConfig
from uncad.model.registry import create_model
from uncad.select import UCASConfig
from uncad.selection import (
    PLANNER_DEFAULTS,
    SelectionConfig,
    apply_selection,
    checkpoint_selection,
    load_selection,
    resolve_selection,
    selection_label,
    selection_record,
)
from uncad.train import TrainConfig

SHIPPED = repo_root() / "checkpoints"


def _old_rule(family: str, cas: bool, ucas: bool, ignore_behind=None) -> UCASConfig:
    """What ``Planner.selection_config`` returned before the selection section (the formula, written
    out), with the planners' departures from the authors' presets (``PLANNER_DEFAULTS``)."""
    base = UCASConfig.vad() if family == "vad" else UCASConfig.sparsedrive()
    base = dataclasses.replace(base, ignore_agents_behind=ignore_behind, **PLANNER_DEFAULTS[family])
    if ucas:
        return base
    if cas:
        return dataclasses.replace(base, use_uncertainty=False, use_boundary=False)
    return dataclasses.replace(base, use_uncertainty=False, use_boundary=False, use_agents=False)


def test_the_section_has_every_ucas_field_and_nothing_is_declared_twice():
    keys = [f.name for f in dataclasses.fields(SelectionConfig)]
    assert keys == ["rule", *(f.name for f in dataclasses.fields(UCASConfig))]
    assert "ignore_agents_behind" not in {f.name for f in dataclasses.fields(PlannerConfig)}  # a selection setting, not a model one


@pytest.mark.parametrize(
    "items, key",
    [
        (["nll_threshold=-1"], "selection.nll_threshold"),
        (["nll_threshold=abc"], "selection.nll_threshold"),
        (["use_agents=2"], "selection.use_agents"),
        (["rule=fastest"], "selection.rule"),
        (["clear_all_flagged=sometimes"], "selection.clear_all_flagged"),
        (["ignore_agents_behind=.nan"], "selection.ignore_agents_behind"),
        (["penalty=5"], "selection.penalty"),
        (["lane_keep=-0.5"], "selection.lane_keep"),
        (["lane_keep=wide"], "selection.lane_keep"),
        (["lane_keep_ramp=0"], "selection.lane_keep_ramp"),
        (["lane_keep_max_b=-1"], "selection.lane_keep_max_b"),
        (["nope=1"], "selection.nope"),
        (["fastest"], "selection.rule"),
    ],
)
def test_a_bad_value_fails_in_one_line_naming_its_key(items, key):
    with pytest.raises(ConfigError) as info:
        load_selection("", items)
    assert str(info.value).startswith(key + ":") and "\n" not in str(info.value)


def test_a_bad_value_in_a_training_config_fails_at_load(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump({"name": "x", "selection": {"agent_score_min": "high"}}))
    with pytest.raises(ConfigError, match=r"run.yaml: selection.agent_score_min: expected a number, got 'high'"):
        load_config(path, TrainConfig)
    path.write_text(yaml.safe_dump({"name": "x", "selection": {"rule": "cas", "agent_score_min": 0.5}}))
    assert load_config(path, TrainConfig).selection == SelectionConfig(rule="cas", agent_score_min=0.5)


def test_one_flag_may_hold_several_items_separated_by_commas():
    # The form docs/ucas.md gives for the authors' rules.
    assert load_selection("", ["added_contact_only=false,boundary_distance=1.65"]) == load_selection(
        "", ["added_contact_only=false", "boundary_distance=1.65"]
    )
    assert load_selection("", ["cas", "agent_score_min=0.4,nll_threshold=3"]) == SelectionConfig(
        rule="cas", agent_score_min=0.4, nll_threshold=3.0
    )
    for bad in ("agent_score_min=0.4,top", "agent_score_min=0.4,"):
        with pytest.raises(ConfigError) as info:
            load_selection("", [bad])
        assert str(info.value).startswith(f"--selection {bad!r}: expected KEY=VALUE items") and "\n" not in str(info.value)
    with pytest.raises(ConfigError, match=r"^selection.boundary_distance: "):  # each item keeps its own check
        load_selection("", ["agent_score_min=0.4,boundary_distance=-1"])


def test_file_then_flags_later_wins(tmp_path):
    path = tmp_path / "sel.yaml"
    path.write_text(yaml.safe_dump({"name": "run", "selection": {"rule": "cas", "nll_threshold": 3.0, "agent_score_min": 0.5}}))
    sel = load_selection(str(path), ["agent_score_min=0.6", "top"])
    assert sel == SelectionConfig(rule="top", nll_threshold=3.0, agent_score_min=0.6)
    path.write_text(yaml.safe_dump({"boundary_distance": 2}))  # a bare mapping works too
    assert load_selection(str(path)) == SelectionConfig(boundary_distance=2.0)
    path.write_text(yaml.safe_dump({"boundary_distance": -2}))
    with pytest.raises(ConfigError, match=r"sel.yaml: selection.boundary_distance: expected a finite number >= 0"):
        load_selection(str(path))
    assert selection_label(sel) == "selection: top, nll_threshold=3.0, agent_score_min=0.6" and selection_label(SelectionConfig()) == ""


@pytest.mark.parametrize("name", ["vad_base_tiny", "vad_uncad_tiny", "sparsedrive_base_tiny", "sparsedrive_uncad_tiny"])
@pytest.mark.parametrize(
    "switches", [dict(), dict(cas=True, ucas=False), dict(cas=False, ucas=False), dict(ucas=True, cas=False, mue=True)]
)
def test_own_selection_is_what_the_switches_always_gave(name, switches):
    model = create_model(name, **switches)
    c = model.config
    assert model.selection_config() == _old_rule(c.family, c.cas, c.ucas)
    apply_selection(model, SelectionConfig(ignore_agents_behind=-2.0))
    assert model.selection_config() == _old_rule(c.family, c.cas, c.ucas, -2.0)


def test_rules_and_settings_resolve_on_the_family_thresholds():
    assert resolve_selection("sparsedrive", "ucas", SelectionConfig(rule="cas")) == UCASConfig.cas(
        UCASConfig.sparsedrive(**PLANNER_DEFAULTS["sparsedrive"])
    )
    # Lane keeping is on in every rule of both families, the top-scored plan included (the authors' presets: off).
    for fam in ("vad", "sparsedrive"):
        assert all(resolve_selection(fam, rule).lane_keep == 1.0 for rule in ("ucas", "cas", "top"))
    assert UCASConfig.vad().lane_keep == 0 and UCASConfig.sparsedrive().lane_keep == 0
    assert resolve_selection("vad", "ucas").boundary_distance == 0.5 and resolve_selection("sparsedrive", "ucas").boundary_distance == 0.5
    # SparseDrive's planners keep agents at score >= 0.5 (docs/ucas.md), the authors' 0.35 one setting away.
    assert resolve_selection("sparsedrive", "cas").agent_score_min == 0.5 and UCASConfig.sparsedrive().agent_score_min == 0.35
    # Their map terms read the boundary probability (>= 0.4, 0.5 m), not the authors' raw logit >= 0.5 at 1.4 m.
    sd = resolve_selection("sparsedrive", "ucas")
    assert (sd.boundary_score_is_logit, sd.boundary_score_min, sd.boundary_top_class_only) == (False, 0.4, True)
    # The authors' rules in the one-flag form docs/ucas.md gives: every planner default undone.
    vad_authors = load_selection("", ["added_contact_only=false,boundary_distance=1.65,lane_keep=0"])
    authors = load_selection(
        "",
        [
            "added_contact_only=false,agent_score_min=0.35,boundary_score_is_logit=true,"
            "boundary_score_min=0.5,boundary_distance=1.4,lane_keep=0"
        ],
    )
    assert set(vad_authors.changes()) == set(PLANNER_DEFAULTS["vad"]) and set(authors.changes()) == set(PLANNER_DEFAULTS["sparsedrive"])
    assert resolve_selection("vad", "ucas", vad_authors) == UCASConfig.vad()
    assert resolve_selection("sparsedrive", "ucas", authors) == UCASConfig.sparsedrive()
    top = resolve_selection("vad", "ucas", SelectionConfig(rule="top", nll_threshold=3.0))
    assert not (top.use_uncertainty or top.use_boundary or top.use_agents) and top.nll_threshold == 3.0
    boundary_only = resolve_selection("vad", "top", SelectionConfig(use_boundary=True))  # a use_* key wins over the rule
    assert boundary_only.use_boundary and not boundary_only.use_agents
    model = create_model("vad_uncad_tiny")
    apply_selection(model, SelectionConfig(nll_threshold=3.0))
    apply_selection(model, SelectionConfig(rule="cas"))  # merges: the threshold stays
    assert model.selection == SelectionConfig(rule="cas", nll_threshold=3.0)
    rec = selection_record(model)
    assert rec["rule"] == "cas" and rec["settings"] == {"nll_threshold": 3.0} and rec["ucas"]["use_boundary"] is False


def test_ucas_on_a_model_without_mue_fails_in_one_line():
    model = create_model("vad_base_tiny")
    with pytest.raises(
        ConfigError, match=r"^selection.rule: the uncertain-area check \(UCAS\) needs the MUE Laplace scale b; vad_base_tiny has mue=False"
    ):
        apply_selection(model, SelectionConfig(rule="ucas"))
    with pytest.raises(ConfigError, match=r"^selection.use_uncertainty:"):
        apply_selection(model, SelectionConfig(use_uncertainty=True))
    assert model.selection == SelectionConfig()  # a refused selection leaves the planner's alone


def _save(model, folder, overrides=None, config=None):
    return ck.save_checkpoint(folder, model, ck.model_identity(model, model.name, overrides or {}), step=0, epoch=0, config=config)


def test_old_checkpoints_with_ignore_agents_behind_as_a_model_setting_still_load(tmp_path):
    torch.manual_seed(0)
    folder = _save(create_model("sparsedrive_base_tiny"), tmp_path / "old", overrides={"ignore_agents_behind": -2.0})
    model, state = load_planner(folder)
    assert model.selection_config() == _old_rule("sparsedrive", True, False, -2.0)
    assert state["model"]["overrides"] == {} and state["config"]["selection"]["ignore_agents_behind"] == -2.0  # read as a selection setting
    again = _save(model, tmp_path / "resaved", overrides=state["model"]["overrides"], config=state["config"])  # what calibrate/export do
    assert load_planner(again)[0].selection == model.selection
    for bad in (float("nan"), "far"):
        _save(create_model("sparsedrive_base_tiny"), tmp_path / "bad", overrides={"ignore_agents_behind": bad})
        with pytest.raises(CheckpointError) as info:
            load_planner(tmp_path / "bad")
        assert "model.overrides.ignore_agents_behind" in str(info.value) or "selection.ignore_agents_behind" in str(info.value)


def test_a_checkpoint_runs_the_selection_its_run_config_names(tmp_path):
    torch.manual_seed(0)
    folder = _save(
        create_model("vad_uncad_tiny"), tmp_path / "ck", config={"name": "r", "selection": {"rule": "top", "nll_threshold": 2.0}}
    )
    model, _ = load_planner(folder)
    assert model.selection == SelectionConfig(rule="top", nll_threshold=2.0)
    assert checkpoint_selection({"config": {}, "model": {"overrides": {}}}) == SelectionConfig()
    ucas_on_base = _save(create_model("vad_base_tiny"), tmp_path / "bad", config={"selection": {"rule": "ucas"}})
    with pytest.raises(CheckpointError, match=r"state.json: selection.rule: the uncertain-area check"):
        load_planner(ucas_on_base)


def test_shipped_checkpoints_select_exactly_as_before():
    samples = load_data_for([SHIPPED / "vad_base"], "real-val", limit=12)
    for name in ("vad_base", "vad_uncad", "sparsedrive_base", "sparsedrive_uncad", "vad_mue"):
        model, _ = load_planner(SHIPPED / name)
        c = model.config
        assert model.selection_config() == _old_rule(c.family, c.cas, c.ucas), name
        pred = predict(model, samples, 12)
        with torch.no_grad():
            from uncad.batch import collate
            from uncad.select import select_plan

            inputs, _ = collate(samples)
            out = model(inputs)
            ref = select_plan(out.plan, inputs.command, out.map, out.agents, _old_rule(c.family, c.cas, c.ucas))
        np.testing.assert_array_equal(pred.selected, ref.index.numpy())
        np.testing.assert_array_equal(pred.traj, ref.traj.float().numpy())


def test_every_evaluating_command_takes_the_same_flags():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for cmd in ("eval", "demo", "ablate", "closed-loop"):
        flags = {o for a in sub.choices[cmd]._actions for o in a.option_strings}
        assert {"--selection", "--selection-config"} <= flags, cmd


def test_eval_and_ablate_record_and_apply_the_selection(tmp_path):
    torch.manual_seed(0)
    folder = _save(create_model("vad_uncad_tiny"), tmp_path / "ck")
    out = tmp_path / "ev"
    assert (
        main(
            [
                "eval",
                str(folder),
                "--data",
                "real-val",
                "--limit",
                "6",
                "--out",
                str(out),
                "--threads",
                "1",
                "--selection",
                "top",
                "--selection",
                "nll_threshold=3",
            ]
        )
        == 0
    )
    rep = json.loads((out / "report.json").read_text())
    assert rep["selection"]["rule"] == "top" and rep["selection"]["settings"] == {"nll_threshold": 3.0}
    assert rep["selection"]["changed_fraction"] == 0.0 and "(selection: top, nll_threshold=3.0)" in (out / "report.md").read_text()
    assert main(["eval", str(folder), "--data", "real-val", "--limit", "2", "--out", str(out), "--selection", "nll_threshold=x"]) == 2
    _save(create_model("vad_base_tiny"), tmp_path / "abl" / "vad_base")
    _save(create_model("vad_tiny", mue=True), tmp_path / "abl" / "vad_mue", overrides={"mue": True})
    _save(create_model("vad_uncad_tiny"), tmp_path / "abl" / "vad_uncad")
    out = tmp_path / "ab"
    assert (
        main(
            [
                "ablate",
                "--checkpoints",
                str(tmp_path / "abl"),
                "--data",
                "real-val",
                "--limit",
                "4",
                "--out",
                str(out),
                "--threads",
                "1",
                "--selection",
                "agent_score_min=0.9",
            ]
        )
        == 0
    )
    rows = json.loads((out / "ablation.json").read_text())
    assert [rows[i]["selection"]["rule"] for i in rows] == ["top", "top", "top", "cas", "ucas"]
    assert all(r["selection"]["ucas"]["agent_score_min"] == 0.9 for r in rows.values())
    assert main(["ablate", "--checkpoints", str(tmp_path / "abl"), "--out", str(out), "--selection", "top"]) == 2  # rows set the rule


def test_demo_applies_the_selection_to_every_model_and_keeps_the_old_flag(tmp_path, capsys):
    out = tmp_path / "demo"
    assert (
        main(
            [
                "demo",
                "--models",
                "vad_uncad",
                "sparsedrive_base",
                "--limit",
                "4",
                "--figures",
                "0",
                "--no-baselines",
                "--threads",
                "1",
                "--out",
                str(out),
                "--selection",
                "top",
                "--ignore-agents-behind",
                "-2",
            ]
        )
        == 0
    )
    assert "--ignore-agents-behind X is deprecated" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    for name in ("vad_uncad", "sparsedrive_base"):
        sel = summary[name]["selection"]
        assert sel["rule"] == "top" and sel["settings"] == {"ignore_agents_behind": -2.0} and sel["changed_fraction"] == 0.0
    assert "selection: top, ignore_agents_behind=-2.0 (every model)" in (out / "summary.md").read_text()


def test_training_runs_and_stores_its_selection_section(tmp_path):
    from uncad.train import DataSection, LogSection, ModelSection, ScheduleSection, train

    cfg = TrainConfig(
        name="sel",
        out_dir=str(tmp_path),
        threads=1,
        model=ModelSection(name="vad_uncad_tiny"),
        data=DataSection(train=("procedural:2:0",), batch_size=2),
        schedule=ScheduleSection(max_steps=1),
        log=LogSection(progress=False, tensorboard=False),
        selection=SelectionConfig(rule="cas", agent_score_min=0.5),
    )
    res = train(cfg)
    model, _ = load_planner(ck.find_latest(res.run_dir))
    assert model.selection == SelectionConfig(rule="cas", agent_score_min=0.5)
    assert model.selection_config() == dataclasses.replace(UCASConfig.cas(UCASConfig.vad(**PLANNER_DEFAULTS["vad"])), agent_score_min=0.5)


def test_every_shipped_config_has_a_valid_selection_section():
    paths = sorted((repo_root() / "configs").rglob("*.yaml"))
    assert paths
    for path in paths:
        assert "selection" in yaml.safe_load(path.read_text()), path
        assert load_config(path, TrainConfig).selection == SelectionConfig(), path


def test_sparsedrive_uncad_map_terms_fire_on_the_probability_rule_and_not_on_the_authors_logit():
    """The shipped SparseDrive+UncAD on real training samples: under the authors' SparseDrive
    boundary test (raw logit >= 0.5, 1.4 m) no candidate is flagged by a map term, so UCAS would
    be CAS; under the planners' rule (probability >= 0.4, 0.5 m) some are (docs/ucas.md,
    "SparseDrive's map terms")."""
    from uncad.batch import collate
    from uncad.select import select_plan

    model, _ = load_planner(SHIPPED / "sparsedrive_uncad")
    samples = load_data_for([SHIPPED / "sparsedrive_uncad"], "real-train", limit=64)
    own = model.selection_config()
    authors = dataclasses.replace(own, boundary_score_is_logit=True, boundary_score_min=0.5, boundary_distance=1.4)
    flagged = {}
    with torch.no_grad():
        inputs, _ = collate(samples)
        out = model(inputs)
        for name, cfg in (("own", own), ("authors", authors)):
            maps_only = dataclasses.replace(cfg, use_agents=False)  # the map terms' own count
            sel = select_plan(out.plan, inputs.command, out.map, out.agents, maps_only)
            flagged[name] = int((sel.num_col > 0).sum())
    assert flagged["authors"] == 0
    assert flagged["own"] > 0, flagged
