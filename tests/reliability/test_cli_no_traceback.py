"""Every subcommand over a table of bad arguments and files: the output never holds a traceback,
the exit code is 2 (argparse's usage errors included) and uncad's own error is one line.

Runs ``uncad.cli.main`` in process; each case fails before any real work (that is part of what is
checked: a bad ``--out`` or ``--batch-size`` is reported before minutes of evaluation).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from uncad import checkpoint as ck
from uncad.cli import main
from uncad.model.registry import create_model


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    f: dict[str, Path] = {}
    torch.manual_seed(0)
    model = create_model("vad_tiny")
    good = ck.save_checkpoint(d / "good" / "step-00000001", model, ck.model_identity(model, "vad_tiny", {}), step=1, epoch=0)
    f["good_ck"] = good

    def ck_variant(name: str, edit) -> None:
        dest = d / name
        shutil.copytree(good, dest)
        state = json.loads((dest / ck.STATE_FILE).read_text())
        text = edit(state)
        (dest / ck.STATE_FILE).write_text(text if isinstance(text, str) else json.dumps(state))
        f[name] = dest

    ck_variant("ck_code", lambda s: s["model"].update(name="os:system", overrides={"command": "true"}))
    ck_variant("ck_dim", lambda s: s["model"]["overrides"].update(dim=65536))
    ck_variant("ck_types", lambda s: s["model"]["overrides"].update(dim="64", mue="yes"))
    ck_variant("ck_record", lambda s: s.update(model=["vad_tiny"]))
    ck_variant("ck_bigint", lambda s: json.dumps(s).replace('"step": 1', '"step": ' + "9" * 400))
    ck_variant("ck_overflow", lambda s: json.dumps(s).replace('"epoch": 0', '"epoch": 1e999'))
    run = d / "run_best"
    shutil.copytree(good, run / "step-00000001")
    (run / "best.json").write_text('{"metric": "val/l2", "mode": "min", "x": ' + "9" * 5000 + "}")
    state = json.loads((run / "step-00000001" / ck.STATE_FILE).read_text())
    state["metrics"] = {"val/l2": 1e308}
    (run / "step-00000001" / ck.STATE_FILE).write_text(json.dumps(state).replace("1e+308", "1e999"))
    f["run_best"] = run
    boolw = d / "ck_bool"
    shutil.copytree(good, boolw)
    from safetensors.torch import load_file, save_file

    save_file({k: v.bool() for k, v in load_file(str(good / ck.MODEL_FILE)).items()}, str(boolw / ck.MODEL_FILE))
    f["ck_bool"] = boolw
    fifo = d / "fifo"
    os.mkfifo(fifo)
    f["fifo"] = fifo
    zero = d / "zero.npz"
    zero.symlink_to("/dev/zero")
    f["zero"] = zero
    (d / "garbage.npz").write_bytes(b"PK\x03\x04garbage")
    f["garbage"] = d / "garbage.npz"
    (d / "pickle.pkl").write_bytes(pickle.dumps({"a": 1}))
    f["pickle"] = d / "pickle.pkl"
    (d / "bigint.json").write_text('{"lane_segments": {"1": {"id": ' + "9" * 400 + "}}}")
    f["bigint_json"] = d / "bigint.json"
    np.savez(d / "huge.npz", sample_id=np.array(["a"]), plan=np.full((1, 6, 2), 1e155))
    f["huge_pred"] = d / "huge.npz"
    cfg = d / "c.yaml"
    cfg.write_text(f"name: r\nout_dir: {d / 'runs'}\ndevice: cpu\n")
    f["cfg"] = cfg
    f["ro"] = Path("/proc/uncad-read-only/out")  # mkdir fails: a read-only file system
    f["notdir"] = cfg / "out"  # under a file
    f["dir"] = d
    return f


# (argv template, what the error must mention); {name} is a path from ``files``
CASES = [
    (["eval", "{ck_code}", "--out", "{dir}/o"], "registered model"),
    (["eval", "{ck_dim}", "--out", "{dir}/o"], "dim"),
    (["eval", "{ck_types}", "--out", "{dir}/o"], "overrides"),
    (["eval", "{ck_record}", "--out", "{dir}/o"], "model"),
    (["eval", "{ck_bigint}", "--out", "{dir}/o"], "integer out of range"),
    (["eval", "{ck_overflow}", "--out", "{dir}/o"], "out of range"),
    (["eval", "{ck_bool}", "--out", "{dir}/o"], "dtype"),
    (["eval", "{fifo}", "--out", "{dir}/o"], "FIFO"),
    (["eval", "{zero}", "--out", "{dir}/o"], "device"),
    (["eval", "{good_ck}", "--batch-size", "0", "--out", "{dir}/o"], "--batch-size"),
    (["eval", "{good_ck}", "--batch-size", "-3", "--out", "{dir}/o"], "--batch-size"),
    (["eval", "{good_ck}", "--out", "{ro}"], "--out"),
    (["eval", "{good_ck}", "--out", "{notdir}"], "--out"),
    (["eval", "{run_best}", "--batch-size", "0", "--out", "{dir}/o"], "--batch-size"),
    (["eval", "{good_ck}", "--batch-size", "x"], None),
    (["ablate", "--checkpoints", "{dir}", "--batch-size", "0", "--out", "{dir}/o"], "--batch-size"),
    (["ablate", "--checkpoints", "{fifo}", "--out", "{ro}"], "--out"),
    (["closed-loop", "{ck_code}", "--data", "procedural:1:0", "--out", "{dir}/o"], "registered model"),
    (["closed-loop", "{fifo}", "--data", "procedural:1:0", "--out", "{dir}/o"], "FIFO"),
    (["closed-loop", "{ck_dim}", "--data", "procedural:1:0", "--out", "{dir}/o"], "dim"),
    (["demo", "--checkpoints", "{dir}", "--out", "{ro}"], "--out"),
    (["demo", "--checkpoints", "{dir}", "--block", "0", "--out", "{dir}/o"], "--block"),
    (["train", "{cfg}", "checkpoint.keep_last=0"], "keep_last"),
    (["train", "{cfg}", "checkpoint.keep_last=-2"], "keep_last"),
    (["train", "{cfg}", "optim.lr=-1e-3"], "optim.lr"),
    (["train", "{cfg}", "optim.betas=[0.9,1.0]"], "optim.betas"),
    (["train", "{cfg}", "optim.betas=[-0.1,0.9]"], "optim.betas"),
    (["train", "{cfg}", "data.num_workers=-1"], "num_workers"),
    (["train", "{cfg}", "log.every_steps=0"], "every_steps"),
    (["train", "{cfg}", "data.batch_size=0"], "batch_size"),
    (["train", "{cfg}", "model.overrides={{dim: x}}"], None),
    (["train", "{cfg}", "model.name=os:system"], "allow-custom-model"),
    (["train", "{cfg}", "seed=" + "9" * 400], None),
    (["train", "{fifo}"], None),
    (["train", "{cfg}", "--resume", "--overwrite"], "at most one"),
    (["evaluate", "--predictions", "{fifo}", "--data", "procedural:1:0", "--out", "{dir}/o"], "FIFO"),
    (["evaluate", "--predictions", "{zero}", "--data", "procedural:1:0", "--out", "{dir}/o"], "device"),
    (["evaluate", "--predictions", "{garbage}", "--data", "procedural:1:0", "--out", "{dir}/o"], "npz"),
    (["evaluate", "--predictions", "{huge_pred}", "--data", "procedural:1:0", "--out", "{dir}/o"], "physical"),
    (["evaluate", "--predictions", "{huge_pred}", "--data", "procedural:1:0", "--out", "{ro}"], "--out"),
    (["data", "inspect", "{fifo}"], None),
    (["data", "inspect", "{pickle}"], None),
    (["data", "inspect", "{bigint_json}"], None),
    (["data", "render", "{fifo}", "--out", "{dir}/x.png"], None),
    (["anchors", "--data", "{fifo}", "--out", "{dir}/a.npz"], None),
    (["model", "summary", "os:system"], None),
    (["convert", "nuscenes", "--dataroot", "{fifo}", "--version", "v1.0-mini", "--out", "{dir}/c"], None),
    (["nonsense"], None),
]


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse usage errors
            rc = exc.code
    return rc, out.getvalue(), err.getvalue()


@pytest.mark.parametrize("case", CASES, ids=lambda c: " ".join(c[0])[:70])
def test_no_subcommand_prints_a_traceback(files, case, tally):
    template, mention = case
    argv = [a.format(**{k: str(v) for k, v in files.items()}) for a in template]
    rc, out, err = _run(argv)
    text = out + err
    assert "Traceback" not in text, text
    assert rc == 2, (rc, text[-2000:])
    if mention is not None:
        lines = [x for x in err.splitlines() if x.startswith("uncad ")]
        assert len(lines) == 1 and mention in lines[0], err
    tally["cli/bad argument or file, one line"] += 1
