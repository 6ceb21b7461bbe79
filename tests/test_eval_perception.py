"""`--perception`: evaluation under a degraded sensor raster (uncad eval / ablate / demo / closed-loop),
one name, one rule (:func:`uncad.data.sources.evaluation_perception`), typed all the way."""

import json

import numpy as np
import pytest
import yaml

from uncad.cli import main
from uncad.config import load_config
from uncad.data.sources import DataSection, evaluation_perception, load_data
from uncad.errors import ConfigError
from uncad.sim.perception import DEGRADATION_FIELDS, PRESET_NAMES, PRESETS, PerceptionConfig
from uncad.train import TrainConfig


def test_night_preset_degrades_the_raster_and_keeps_the_targets():
    clear = load_data("real-val", limit=4)
    night = load_data("real-val", limit=4, perception=PerceptionConfig(preset="night"))
    assert [s.meta.sample_id for s in clear] == [s.meta.sample_id for s in night]
    for c, n in zip(clear, night):
        np.testing.assert_array_equal(c.targets.ego_future, n.targets.ego_future)  # only the sensor changes
        np.testing.assert_array_equal(c.targets.map_points, n.targets.map_points)
    diff = np.mean([np.abs(c.inputs.raster - n.inputs.raster).mean() for c, n in zip(clear, night)])
    assert diff > 0.01
    # "clear" is the default preset
    explicit = load_data("real-val", limit=4, perception=PerceptionConfig(preset="clear"))
    np.testing.assert_array_equal(explicit[0].inputs.raster, clear[0].inputs.raster)


def test_unknown_preset_is_refused():
    with pytest.raises(ConfigError, match="--perception: expected one of clear, rain, night"):
        evaluation_perception("fog")
    with pytest.raises(ConfigError, match="load_data.perception: expected a PerceptionConfig, got str"):
        load_data("real-val", limit=2, perception="night")  # typed: a name is turned into a config once, at the flag


def test_eval_cli_records_the_preset(tmp_path):
    out = tmp_path / "ev"
    assert (
        main(
            [
                "eval",
                "checkpoints/vad_base",
                "--data",
                "real-val",
                "--limit",
                "6",
                "--perception",
                "rain",
                "--threads",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    import json

    rep = json.loads((out / "report.json").read_text())
    assert rep["perception"] == "rain" and rep["num_samples"] == 6


def test_a_bad_preset_in_a_training_config_fails_at_load(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump({"name": "x", "data": {"perception": {"preset": "fog"}}}))
    with pytest.raises(ConfigError, match=r"run.yaml: data.perception.preset: expected one of"):
        load_config(path, TrainConfig)
    path.write_text(yaml.safe_dump({"name": "x", "data": {"perception": {"preset": "rain", "roi_x": [-20, 20]}}}))
    cfg = load_config(path, TrainConfig)
    assert isinstance(cfg.data.perception, PerceptionConfig) and cfg.data.perception.roi_x == (-20.0, 20.0)
    assert DataSection().perception == PerceptionConfig()


def _state(**perception) -> dict:
    return {"config": {"name": "run", "data": {"perception": perception}}, "model": {"name": "vad_base"}}


def test_one_rule_training_geometry_with_the_asked_preset():
    assert PRESET_NAMES == tuple(PRESETS) and set(DEGRADATION_FIELDS) == set(PRESETS["clear"])
    assert evaluation_perception() == PerceptionConfig() == evaluation_perception("clear", [_state(), _state()])
    # a model trained under rain is evaluated under clear unless asked: the preset is never read from the checkpoint
    rain_trained = _state(preset="rain", noise_std=0.3, resolution=0.25, occlusion=False)
    got = evaluation_perception("clear", [rain_trained])
    assert got == PerceptionConfig(resolution=0.25, occlusion=False)  # its geometry, clear's degradations
    assert evaluation_perception("night", [rain_trained]) == PerceptionConfig(preset="night", resolution=0.25, occlusion=False)
    with pytest.raises(ConfigError, match=r"trained on different rasters \(run and run differ in resolution\)"):
        evaluation_perception("clear", [_state(), _state(resolution=0.25)])
    with pytest.raises(ConfigError, match=r"checkpoint config data.perception: resolution: expected a number"):
        evaluation_perception("clear", [_state(resolution="fine")])


def test_every_command_spells_it_perception_and_data_keeps_preset_as_an_alias(tmp_path, capsys):
    from uncad.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for cmd in ("eval", "ablate", "demo", "closed-loop", "evaluate"):
        flags = {o: a for a in sub.choices[cmd]._actions for o in a.option_strings}
        assert tuple(flags["--perception"].choices) == PRESET_NAMES and flags["--perception"].default == "clear", cmd
    out = tmp_path / "s.png"
    assert main(["data", "render", "procedural:1:0", "--out", str(out), "--preset", "night"]) == 0
    captured = capsys.readouterr()
    assert "--preset is deprecated; use --perception night" in captured.err and out.exists()
    assert main(["data", "render", "procedural:1:0", "--out", str(out), "--perception", "rain"]) == 0
    assert "deprecated" not in capsys.readouterr().err


def test_closed_loop_renders_the_asked_preset_not_the_training_one(tmp_path, monkeypatch):
    from uncad import closed_loop

    seen = []
    monkeypatch.setattr(
        closed_loop,
        "evaluate_closed_loop",
        lambda scenes, policy, cfg, **kw: seen.append(cfg.perception)
        or {
            "scenes": [],
            "aggregate": {
                "scenes": 0,
                **{c: None for c in closed_loop._MD_COLS},  # every column the report's table reads
            },
            "sim_seconds": 0.0,
            "wall_seconds": 1.0,
        },
    )
    for preset in ("clear", "night"):
        assert (
            main(
                [
                    "closed-loop",
                    "log-replay",
                    "--data",
                    "procedural:1:0",
                    "--out",
                    str(tmp_path / preset),
                    "--perception",
                    preset,
                    "--no-figures",
                ]
            )
            == 0
        )
        assert json.loads((tmp_path / preset / "report.json").read_text())["perception"] == preset
    assert seen == [PerceptionConfig(), PerceptionConfig(preset="night")]
