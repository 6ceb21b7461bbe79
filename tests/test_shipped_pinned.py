"""Pinned outputs of the shipped checkpoints: what each one selects and scores on real-val.

Every refactor of the data path, the model code, UCAS or the metrics must leave these numbers as
they are (issue 14: "selections and metrics are bit-identical on the shipped checkpoints before
and after"). For each shipped planner, on 24 evenly spaced real-val samples: the selected
candidate index and whether selection changed the plan, per sample; sums of the selected plans,
map points and detection boxes; and the stp3 Avg DE / CR, detection and motion summaries of
``uncad eval``'s report. Indices must match exactly; floats to 1e-5 relative (one CPU build of
torch reproduces them bit for bit; another may differ in the last bits, a behaviour change moves
them by far more). The motion summary is compared to 5e-3 relative: the raster velocity match
(:mod:`uncad.model.raster_velocity`) picks the best of a grid of shifts, and two shifts whose
scores differ in the last bits can swap. That happens under another torch version (torch 2.16
against the recording: one agent, 0.1 % of the FDE) and on another CPU with the same torch build
(an AMD EPYC machine against the recording's: sparsedrive_uncad 2.2058 against 2.2037 m, 0.09 %).
A behaviour change of the motion moves it by 1 % and more. The file records the torch version
that wrote it.

The recorded values are in ``tests/data/shipped_pinned.json``. When the shipped checkpoints are
retrained, or a change of behaviour is intended, rewrite them with
``python tests/test_shipped_pinned.py --write`` and say why in the commit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from uncad.demo import repo_root
from uncad.scoring import EvalConfig, load_data_for, load_planner, predict, score

DATA = Path(__file__).parent / "data" / "shipped_pinned.json"
MODELS = ("vad_base", "vad_mue", "vad_uncad", "sparsedrive_base", "sparsedrive_uncad")
LIMIT = 24
REL = 1e-5
REL_MOTION = 5e-3  # near-tie shifts of the raster velocity match (module docstring)


def fingerprint(name: str, samples) -> dict:
    torch.manual_seed(0)
    planner, _ = load_planner(repo_root() / "checkpoints" / name)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the file was written: the thread count changes float sums, and so near-ties
    try:
        pred = predict(planner, samples, batch_size=8)
    finally:
        torch.set_num_threads(threads)
    report = score(pred, samples, EvalConfig())
    stp3 = report["planning"]["stp3"]["all"]
    out = {
        "selected": pred.selected.astype(int).tolist(),
        "changed": pred.changed.astype(bool).tolist(),
        "traj_sum": float(np.float64(pred.traj).sum()),
        "traj_abs_sum": float(np.abs(np.float64(pred.traj)).sum()),
        "map_points_sum": float(np.float64(pred.map_points).sum()),
        "agent_boxes_sum": float(np.float64(pred.agent_boxes).sum()),
        "de_avg": stp3["l2"]["columns"]["avg"],
        "cr_avg": stp3["collision_grid"]["columns"]["avg"],
        "detection": {k: report["detection"][k] for k in ("num_tp", "num_pred_kept", "recall_2m_all", "precision_2m")},
        "motion_top1_fde": report["motion"]["all"]["top1_fde"],
    }
    return out


def _samples():
    return load_data_for([repo_root() / "checkpoints" / "vad_base"], "real-val", limit=LIMIT)  # the raster the checkpoints read


def _close(a, b, where: str, rel: float = REL) -> None:
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            _close(a[k], b[k], f"{where}.{k}", rel)
    elif isinstance(a, list):
        assert a == b, f"{where}: {b} != pinned {a}"
    elif isinstance(a, float) or isinstance(b, float):
        assert b == pytest.approx(a, rel=rel, abs=1e-9), f"{where}: {b} != pinned {a}"
    else:
        assert a == b, f"{where}: {b} != pinned {a}"


@pytest.mark.parametrize("name", MODELS)
def test_shipped_checkpoint_outputs_are_pinned(name):
    pinned = json.loads(DATA.read_text())
    got = fingerprint(name, _samples())
    motion = got.pop("motion_top1_fde"), pinned[name]["motion_top1_fde"]
    _close({k: v for k, v in pinned[name].items() if k != "motion_top1_fde"}, got, name)
    _close(motion[1], motion[0], f"{name}.motion_top1_fde", REL_MOTION)


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit("usage: python tests/test_shipped_pinned.py --write")
    torch.set_num_threads(1)
    s = _samples()
    DATA.write_text(json.dumps({"_torch": torch.__version__, **{m: fingerprint(m, s) for m in MODELS}}, indent=1) + "\n")
    print(f"wrote {DATA}")
