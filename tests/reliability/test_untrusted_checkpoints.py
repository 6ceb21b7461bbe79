"""A checkpoint folder from a stranger is data: nothing in it chooses code to import or call,
and nothing in it makes uncad allocate more than the weight file holds.

Every loader of a checkpoint (``uncad eval``, ``ablate``, ``closed-loop``, ``demo
--checkpoints``) goes through :func:`uncad.checkpoint.load_registered_model`: registry names
only, overrides typed and bounded from the PlannerConfig dataclass before anything is built, the
model built on the meta device and compared with the weight file's header, dtypes and finite
values checked on load.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import shutil
import sys
import textwrap
import typing
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from uncad import checkpoint as ck
from uncad.cli import main
from uncad.errors import CheckpointError, ConfigError
from uncad.scoring import load_planner
from uncad.model import registry
from uncad.model.registry import check_overrides, create_model

from ._limits import record_bomb, run_limited

MODEL = "vad_tiny"


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = create_model(MODEL)
    return ck.save_checkpoint(tmp_path_factory.mktemp("ck") / "step-00000001", model, ck.model_identity(model, MODEL, {}), step=1, epoch=0)


def _copy(saved: Path, tmp_path: Path, name: str = "ck") -> Path:
    dest = tmp_path / name
    shutil.copytree(saved, dest)
    return dest


def _edit_state(folder: Path, **model) -> None:
    state = json.loads((folder / ck.STATE_FILE).read_text())
    state["model"] = {**state["model"], **model} if not model.get("_replace") else model["_replace"]
    (folder / ck.STATE_FILE).write_text(json.dumps(state))


def _run_cli(argv: list[str]) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code
    return rc, out.getvalue() + err.getvalue()


@pytest.fixture()
def evil_module(tmp_path, monkeypatch) -> tuple[str, Path]:
    """An importable module whose import and whose factory each create a sentinel file."""
    sentinel = tmp_path / "PWNED"
    (tmp_path / "evil_uncad_mod.py").write_text(
        textwrap.dedent(f"""
        open({str(sentinel)!r}, "w").write("imported")
        def boom(**kw):
            open({str(sentinel)!r}, "w").write("called")
    """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("evil_uncad_mod", None)
    return "evil_uncad_mod", sentinel


NAMES = [
    "os:system",
    "builtins:exec",
    "subprocess:getoutput",
    "uncad.train:build_model",
    "evil_uncad_mod:boom",
    "evil_uncad_mod",
    "vad_tiny:x",
    "VAD_TINY",
    "",
    "../vad_tiny",
]


@pytest.mark.parametrize("name", NAMES)
def test_a_checkpoint_cannot_name_code(saved, tmp_path, evil_module, name, tally):
    mod, sentinel = evil_module
    folder = _copy(saved, tmp_path)
    _edit_state(folder, name=name, overrides={"command": f"touch {sentinel}"} if ":" in name else {})
    with pytest.raises(CheckpointError, match="model.name: expected a registered model") as info:
        load_planner(folder)
    assert "\n" not in str(info.value)
    assert not sentinel.exists() and mod not in sys.modules
    tally["hostile/checkpoint naming code"] += 1


@pytest.mark.parametrize(
    "command",
    [
        ["eval", "{ck}", "--data", "procedural:1:0", "--out", "{out}"],
        ["closed-loop", "{ck}", "--data", "procedural:1:0", "--out", "{out}", "--no-figures"],
        ["ablate", "--checkpoints", "{root}", "--data", "procedural:1:0", "--limit", "1", "--out", "{out}"],
    ],
)
def test_cli_loaders_refuse_a_checkpoint_naming_code(saved, tmp_path, evil_module, command, tally):
    mod, sentinel = evil_module
    root = tmp_path / "cks"
    root.mkdir()
    folder = _copy(saved, root, "vad_base")
    _edit_state(folder, name="evil_uncad_mod:boom", family="vad")
    argv = [a.format(ck=folder, root=root, out=tmp_path / "out") for a in command]
    rc, text = _run_cli(argv)
    assert rc == 2 and "Traceback" not in text and "registered model" in text, text
    assert not sentinel.exists() and mod not in sys.modules
    tally["hostile/checkpoint naming code (CLI)"] += 1


def test_training_imports_a_factory_only_when_the_user_allows_it(evil_module, tmp_path):
    from uncad.train import build_model

    mod, sentinel = evil_module
    with pytest.raises(ConfigError, match="allow-custom-model"):
        build_model("evil_uncad_mod:boom")
    assert not sentinel.exists() and mod not in sys.modules
    cfg = tmp_path / "c.yaml"
    cfg.write_text("model:\n  name: evil_uncad_mod:boom\nout_dir: " + str(tmp_path / "runs") + "\n")
    rc, text = _run_cli(["train", str(cfg), "data.train=[procedural:1:0]"])
    assert rc == 2 and "allow-custom-model" in text and "Traceback" not in text
    assert not sentinel.exists()
    with pytest.raises(TypeError):  # allowed: the user's own factory is imported and called
        build_model("evil_uncad_mod:boom", {"x": 1}, allow_custom=True) + 1
    assert sentinel.read_text() == "called"


def _leaves() -> list[tuple[str, dict]]:
    """(dotted path, overrides setting that path to a huge value) for every number of
    PlannerConfig and of its nested dataclasses, found from the dataclasses themselves."""
    hints = typing.get_type_hints(registry.PlannerConfig)
    found: dict[str, list[float]] = {}
    registry._numbers(registry.PlannerConfig(), "", found)
    for name, tp in hints.items():
        for default in registry._nested_defaults(tp):
            registry._numbers(default, name, found)
    for name, tp in hints.items():  # Optional numbers whose default is None
        if getattr(registry.PlannerConfig(), name) is None and {int, float} & set(typing.get_args(tp)):
            found.setdefault(name, [])
    out = []
    for path in sorted(found):
        tokens = [t for part in path.replace("]", "").split(".") for t in part.split("[")]
        field = tokens[0]
        if len(tokens) == 1:
            is_int = int in (hints[field], *typing.get_args(hints[field]))
            out.append((path, {field: 10**7 if is_int else 1e7}))
            continue
        base = getattr(registry.PlannerConfig(), field)
        value = ck._json_value(base if base is not None else registry._nested_defaults(hints[field])[0])
        node = value
        for t in tokens[1:-1]:
            node = node[int(t)] if t.isdigit() else node[t]
        key = int(tokens[-1]) if tokens[-1].isdigit() else tokens[-1]
        node[key] = 10**7 if isinstance(node[key], int) and not isinstance(node[key], bool) else 1e7
        out.append((path, {field: value}))
    return out


@pytest.mark.parametrize("path,overrides", _leaves(), ids=lambda x: x if isinstance(x, str) else "")
def test_every_number_of_the_planner_config_is_bounded(path, overrides, tally):
    """Derived from the dataclass: a field added later is covered without editing a table."""
    leaf = path.split(".")[-1].split("[")[0]
    with pytest.raises(ConfigError, match=leaf) as info:  # the bound, or the dataclass's own check
        check_overrides(overrides)
    assert "\n" not in str(info.value)
    tally["hostile/override beyond its bound"] += 1


def test_a_field_added_later_is_bounded_too(monkeypatch):
    @dataclasses.dataclass(frozen=True)
    class Extended(registry.PlannerConfig):
        new_queries: int = 100

    monkeypatch.setattr(registry, "PlannerConfig", Extended)
    assert check_overrides({"new_queries": 400}) == {"new_queries": 400}
    with pytest.raises(ConfigError, match="new_queries: expected a value in"):
        check_overrides({"new_queries": 401})


WRONG = [
    {"dim": "64"},
    {"dim": 64.0},
    {"dim": None},
    {"dim": True},
    {"dim": [64]},
    {"mue": "yes"},
    {"mue": 1},
    {"roi": "x"},
    {"roi": [[-30, 30]]},
    {"roi": [["a", 30], [-15, 15]]},
    {"loss": 3},
    {"loss": {"plan_reg": "x"}},
    {"loss": {"nope": 1.0}},
    {"camera": []},
    {"camera": {"image_size": [1, 2, 3]}},
    {"plan_modes": "six"},
    {"family": 3},
    {"family": "x" * 10_000},
    {"nope": 1},
    {"ignore_agents_behind": float("nan")},
    {"ignore_agents_behind": float("inf")},
    {"dim": -1},
    {"dim": 10**400},
]


@pytest.mark.parametrize("overrides", WRONG, ids=lambda o: str(o)[:40])
def test_overrides_of_the_wrong_type_are_one_line(saved, tmp_path, overrides, tally):
    with pytest.raises(ConfigError) as info:
        check_overrides(overrides)
    assert "\n" not in str(info.value)
    folder = _copy(saved, tmp_path)
    state = json.loads((folder / ck.STATE_FILE).read_text())
    state["model"]["overrides"] = overrides
    (folder / ck.STATE_FILE).write_text(json.dumps(state))
    with pytest.raises(CheckpointError) as info:
        load_planner(folder)
    assert "\n" not in str(info.value) and str(folder) in str(info.value)
    tally["hostile/override of the wrong type"] += 1


def test_a_dim_of_65536_is_refused_under_a_memory_limit(saved, tmp_path, tally):
    """The issue's case (38 GB) with 1 GiB of address space to spare: refused, no MemoryError."""
    folder = _copy(saved, tmp_path)
    _edit_state(folder, overrides={"dim": 65536})
    res = run_limited(
        f"""
        try:
            load_planner({str(folder)!r})
        except CheckpointError as exc:
            print("REFUSED", exc)
    """,
        setup="from uncad.scoring import load_planner\nfrom uncad.errors import CheckpointError",
    )
    assert "REFUSED" in res["out"] and "dim: expected a value in [0, 1024]" in res["out"], res
    assert res["peak_mb"] < 200
    tally["hostile/checkpoint allocation bomb"] += 1
    record_bomb("checkpoint dim=65536", res)


def test_overrides_that_change_weight_shapes_are_refused_before_building(saved, tmp_path, monkeypatch):
    """In bounds, but not the model in the weight file: compared on the meta device first."""
    folder = _copy(saved, tmp_path)
    _edit_state(folder, overrides={"dim": 1024, "ffn": 2048, "layers": 24})
    built = []
    real = registry.Planner

    def spy(cfg, **kw):
        built.append(torch.empty(0).device.type)
        return real(cfg, **kw)

    monkeypatch.setattr(registry, "Planner", spy)
    with pytest.raises(CheckpointError, match="parameters: expected those of|expected shape"):
        load_planner(folder)
    assert built == ["meta"]  # only the skeleton: no real allocation of the 24-layer model


def test_weight_dtypes_are_checked(saved, tmp_path, tally):
    for kind in ("bool", "int", "nan", "half"):
        folder = _copy(saved, tmp_path, kind)
        w = load_file(str(folder / ck.MODEL_FILE))
        if kind == "bool":
            w = {k: v.bool() for k, v in w.items()}
        elif kind == "int":
            w = {k: v.to(torch.int32) for k, v in w.items()}
        elif kind == "nan":
            k0 = next(k for k, v in w.items() if v.is_floating_point())
            w[k0] = torch.full_like(w[k0], float("nan"))
        else:
            w = {k: v.half() if v.is_floating_point() else v for k, v in w.items()}
        save_file(w, str(folder / ck.MODEL_FILE))
        if kind == "half":  # the same weights in another float precision load
            model, _ = load_planner(folder)
            assert next(model.parameters()).dtype == torch.float32
            continue
        with pytest.raises(CheckpointError, match="expected dtype|expected finite") as info:
            load_planner(folder)
        assert "\n" not in str(info.value)
        tally["hostile/weights of the wrong dtype or non-finite"] += 1


RECORDS = [
    None,
    [],
    "vad_tiny",
    3,
    {"name": 3, "family": "vad", "overrides": {}},
    {"family": "vad", "overrides": {}},
    {"name": "vad_tiny", "family": None, "overrides": {}},
    {"name": "vad_tiny", "family": "vad", "overrides": []},
    {"name": "vad_tiny", "family": "vad", "overrides": {}, "factory": "os:system"},
    {"name": "vad_tiny", "family": "sparsedrive", "overrides": {}},
    {"name": "vad_tiny", "family": "vad", "overrides": {"family": "sparsedrive"}},
]


@pytest.mark.parametrize("record", RECORDS, ids=lambda r: str(r)[:50])
def test_malformed_model_records_are_one_line(saved, tmp_path, record, tally):
    folder = _copy(saved, tmp_path)
    _edit_state(folder, _replace=record) if record else None
    if not record:
        state = json.loads((folder / ck.STATE_FILE).read_text())
        state["model"] = record
        (folder / ck.STATE_FILE).write_text(json.dumps(state))
    with pytest.raises(CheckpointError) as info:
        load_planner(folder)
    assert "\n" not in str(info.value)
    tally["hostile/malformed model record"] += 1


def test_file_paths_in_a_checkpoint_are_not_opened():
    ov = check_overrides({"camera": {"backbone": "resnet18", "weights_path": "/dev/zero"}})
    assert ov["camera"].weights_path is None


def test_a_genuine_checkpoint_still_loads_exactly(saved):
    model, state = load_planner(saved)
    ref = load_file(str(saved / ck.MODEL_FILE))
    assert all(torch.equal(v, ref[k]) for k, v in model.state_dict().items())
    assert state["model"] == {"name": MODEL, "family": "vad", "overrides": {}}
    model, _ = load_planner(saved, ucas=False, cas=True)  # selection switches leave the weights alone
    assert model.config.cas


# ----------------------------------------------------------------------------------------------
# Fuzzing the loader: model records, overrides and safetensors headers from strangers
# ----------------------------------------------------------------------------------------------

from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ._fuzz import fuzz  # noqa: E402

_FIELDS = sorted(typing.get_type_hints(registry.PlannerConfig)) + ["command", "__class__", "", "x" * 300]
_JSON = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        st.integers(-(2**70), 2**70),
        st.sampled_from([0, 1, 2, 6, 32, 64, 65536, 10**9]),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=12),
        st.sampled_from(["vad", "camera", "raster", "dense"]),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.sampled_from(_FIELDS + ["image_size", "depth_step", "weights_path"]), inner, max_size=4),
    ),
    max_leaves=12,
)


@given(
    overrides=st.dictionaries(st.sampled_from(_FIELDS), _JSON, max_size=4),
    name=st.sampled_from([MODEL, "vad_uncad_tiny", "os:system", 3, None, "sparsedrive_tiny"]),
    family=st.sampled_from(["vad", "sparsedrive", None, 7]),
)
@fuzz()
def test_fuzzed_model_records_load_or_refuse(saved, tmp_path_factory, overrides, name, family, tally):
    tally["fuzz/checkpoint-model-record"] += 1
    folder = _copy(saved, tmp_path_factory.mktemp("fz"))
    state = json.loads((folder / ck.STATE_FILE).read_text())
    state["model"] = {"name": name, "family": family, "overrides": overrides}
    (folder / ck.STATE_FILE).write_text(json.dumps(state))
    try:
        model, st_ = load_planner(folder)
    except CheckpointError as exc:
        assert "\n" not in str(exc)
        return
    assert st_["model"]["name"] in registry.REGISTRY and sum(p.numel() for p in model.parameters()) > 0


@given(
    edits=st.lists(
        st.tuples(st.sampled_from(["dtype", "shape", "data_offsets", "drop", "extra", "metadata"]), _JSON), min_size=1, max_size=3
    ),
    which=st.integers(0, 10_000),
)
@fuzz()
def test_fuzzed_safetensors_headers_load_or_refuse(saved, tmp_path_factory, edits, which, tally):
    tally["fuzz/checkpoint-safetensors-header"] += 1
    folder = _copy(saved, tmp_path_factory.mktemp("fh"))
    raw = (folder / ck.MODEL_FILE).read_bytes()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    names = sorted(k for k in header if k != "__metadata__")
    for kind, value in edits:
        key = names[which % len(names)]
        if kind == "drop":
            header.pop(key, None)
        elif kind == "extra":
            header[f"x{which}"] = value
        elif kind == "metadata":
            header["__metadata__"] = value
        elif isinstance(header.get(key), dict):
            header[key][kind] = value
    blob = json.dumps(header).encode()
    (folder / ck.MODEL_FILE).write_bytes(len(blob).to_bytes(8, "little") + blob + raw[8 + n :])
    try:
        load_planner(folder)
    except CheckpointError as exc:
        assert "\n" not in str(exc)
