"""Typed config loading: YAML -> frozen dataclasses, dotted overrides, one-line errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from uncad.config import apply_overrides, dump_yaml, from_dict, load_config, parse_override, to_dict
from uncad.errors import ConfigError
from uncad.train import TrainConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_yaml_and_overrides_build_the_frozen_config(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("name: x\nmodel:\n  name: vad_base_small\n  overrides: {mue: false}\noptim:\n  lr: 0.002\n  betas: [0.8, 0.9]\n")
    cfg = load_config(
        p, TrainConfig, ["optim.lr=3e-4", "data.batch_size=4", "data.train=[real-train, procedural:100:1]", "model.overrides.ugpnp=false"]
    )
    assert cfg.optim.lr == 3e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.optim.betas == (0.8, 0.9) and cfg.data.batch_size == 4
    assert cfg.data.train == ("real-train", "procedural:100:1")
    assert cfg.model.overrides == {"mue": False, "ugpnp": False}
    assert cfg.checkpoint.keep_last == TrainConfig().checkpoint.keep_last  # untouched default
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3  # type: ignore[misc]
    out = tmp_path / "resolved.yaml"
    dump_yaml(cfg, out)
    assert load_config(out, TrainConfig) == cfg == from_dict(TrainConfig, to_dict(cfg))


def test_unknown_keys_list_the_valid_ones(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("optim:\n  learning_rate: 0.1\n")
    with pytest.raises(ConfigError) as err:
        load_config(p, TrainConfig)
    msg = str(err.value)
    assert msg.startswith(f"{p}: optim.learning_rate: unknown key") and "lr, weight_decay, betas" in msg and "\n" not in msg
    with pytest.raises(ConfigError, match="unknown key; valid keys of TrainConfig: name, out_dir, seed"):
        from_dict(TrainConfig, {"sede": 1})


@pytest.mark.parametrize(
    "override, expect",
    [
        ("data.batch_size=abc", "data.batch_size: expected an integer, got 'abc'"),
        ("optim.lr=true", "optim.lr: expected a number, got True"),
        ("optim.betas=[0.9]", "optim.betas: expected a list of 2 items"),
        ("log.tensorboard=maybe", "log.tensorboard: expected true or false"),
        ("device=tpu", "device: expected auto, cpu or cuda"),
        ("optim.ema_decay=1.0", "optim.ema_decay: expected a number in [0, 1. .0 = off., got 1.0"),
        ("optim.ema_decay=-0.5", "optim.ema_decay: expected a number in [0, 1. .0 = off., got -0.5"),
        ("optim=3", "optim: expected a mapping for OptimSection"),
        ("no-equals-sign", "expected key.sub=value"),
    ],
)
def test_bad_values_name_key_and_expectation(tmp_path, override, expect):
    p = tmp_path / "c.yaml"
    p.write_text("name: x\n")
    with pytest.raises(ConfigError, match=expect.replace("[", r"\[").replace("]", r"\]")):
        load_config(p, TrainConfig, [override])


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml", TrainConfig)
    p = tmp_path / "bad.yaml"
    p.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML at line"):
        load_config(p, TrainConfig)
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping at the top level"):
        load_config(p, TrainConfig)


def test_override_parsing():
    assert parse_override("a.b=1e-3") == (["a", "b"], 1e-3)
    assert parse_override("a=[1, 2]") == (["a"], [1, 2])
    assert parse_override("a=procedural:10:2") == (["a"], "procedural:10:2")
    assert apply_overrides({"a": {"b": 1}}, ["a.c=2", "d.e=x"]) == {"a": {"b": 1, "c": 2}, "d": {"e": "x"}}
    with pytest.raises(ConfigError, match="is not a section"):
        apply_overrides({"a": 1}, ["a.b=2"])


def test_shipped_configs_load():
    files = sorted(CONFIGS.rglob("*.yaml"))  # configs/nuscenes/ too: their overrides are checked at load
    assert len(files) >= 9
    for f in files:
        cfg = load_config(f, TrainConfig)
        assert cfg.name == (f.stem if f.parent == CONFIGS else f"{f.parent.name}_{f.stem}")


def test_data_sample_and_augment_are_typed_and_checked_at_load(tmp_path):
    """``data.sample`` / ``data.augment`` are a SampleConfig / AugmentConfig from the moment the
    config is read (issue 14): a bad key or value fails at load, naming it; a mapping given in
    code is converted the same way; the resolved config round-trips."""
    from uncad.data.dataset import AugmentConfig
    from uncad.data.samples import SampleConfig
    from uncad.data.sources import DataSection

    p = tmp_path / "c.yaml"
    p.write_text("data:\n  augment: {mirror_prob: 0.5}\n  sample: {history_steps: 3}\n")
    cfg = load_config(p, TrainConfig)
    assert isinstance(cfg.data.sample, SampleConfig) and cfg.data.sample.history_steps == 3
    assert isinstance(cfg.data.augment, AugmentConfig) and cfg.data.augment.mirror_prob == 0.5
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match=r"data\.augment.*mirror_prb"):
        load_config(p, TrainConfig, ["data.augment.mirror_prb=0.5"])
    with pytest.raises(ConfigError, match=r"data\.sample\.history_steps"):
        load_config(p, TrainConfig, ["data.sample.history_steps=two"])
    assert DataSection(augment={"mirror_prob": 0.5}).augment == AugmentConfig(mirror_prob=0.5)
    with pytest.raises(ConfigError, match=r"data\.augment"):
        DataSection(augment=0.5)


@pytest.mark.parametrize(
    "override, expect",
    [
        (
            "model.overrides.nonsense_key=1",
            "model.overrides.nonsense_key: unknown PlannerConfig field; expected one of agent_dense_fine, agent_free_space_gate",
        ),
        ("model.overrides.mue=notabool", "model.overrides.mue: expected true or false, got 'notabool'"),
        ("model.overrides.dim=many", "model.overrides.dim: expected an integer, got 'many'"),
        ("model.overrides.loss={plan_rg: 1.0}", "model.overrides.loss.plan_rg: unknown key; valid keys of LossConfig"),
        ("model.overrides.ugpnp=true", "model.overrides.ugpnp: expected mue=True"),  # PlannerConfig's own check, vad_base has mue off
        ("model.overrides.dim=100000", "model.overrides.dim: expected a value in [0, 1024]"),  # a checkpoint no loader would read
        ("model.overrides=3", "model.overrides: expected a mapping"),
        ("model.name=vad_hyper", "model.name: expected a registered model (sparsedrive_base,"),
    ],
)
def test_model_overrides_are_checked_at_load(tmp_path, override, expect):
    """A bad ``model.overrides`` key or value fails in ``load_config`` (issue 14), in one line
    naming the file, the dotted key and what was expected, not later when the model is built."""
    p = tmp_path / "c.yaml"
    p.write_text("name: x\nmodel:\n  name: vad_base\n  overrides: {encoder_stages: 2}\n")
    with pytest.raises(ConfigError) as err:
        load_config(p, TrainConfig, [override])
    msg = str(err.value)
    assert msg.startswith(f"{p}: {expect}") and "\n" not in msg


def test_model_overrides_stay_as_written():
    """Checking does not rewrite the mapping: ``config.yaml`` and the checkpoint record what the
    user wrote (a nested ``loss`` stays a mapping; a custom factory's keywords are its own)."""
    from uncad.train import ModelSection

    ov = {"mue": True, "loss": {"plan_cls_loss": "ce"}}
    assert ModelSection(name="vad_small", overrides=ov).overrides == ov
    assert ModelSection(name="my.module:factory", overrides={"width": 8}).overrides == {"width": 8}


def test_memory_channels_need_a_model_that_reads_them():
    # data.perception.memory_channels adds 4 raster channels; a model still reading 8 is refused
    # before any step, naming the key to set. With in_channels: 12 it is accepted.
    from uncad.train import _check_raster_channels

    mem = ["data.perception.memory_seconds=[1.0,2.0]", "data.perception.memory_channels=true"]
    cfg = from_dict(TrainConfig, apply_overrides({"model": {"name": "vad_base"}}, mem))
    with pytest.raises(ConfigError, match=r"model.overrides.in_channels: .* 8 raster channels .* renders 12"):
        _check_raster_channels(cfg)
    _check_raster_channels(from_dict(TrainConfig, apply_overrides({"model": {"name": "vad_base", "overrides": {"in_channels": 12}}}, mem)))
