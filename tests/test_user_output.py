"""What a user sees (issue 14): headings that name the data, reasons beside every "–" and every
row a paired table leaves out, report units that agree with their values, the calibration
nominal to one decimal, file names valid on every system, one colour palette.

Hand-built cases (rows, results and samples whose answers follow from their construction) and
one small demo run on samples whose drivable polygon was removed."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from model_fixtures import ego_only_targets

from uncad.cli import main
from uncad.metrics.report import UNITS, calibration_section, comparison_table, perception_table, planning_results, planning_tables
from uncad.config import repo_root
from uncad.scoring import load_data_for, report_markdown
from uncad.metrics.calibration import calibration, match_points
from uncad.metrics.compare import INCOMPLETE, excluded_samples, paired_table
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.registry import NO_DRIVABLE, get_metric
from uncad.metrics.results import RATE
from uncad.outputs import safe_filename

T = 6


SKIP = ("spread", "match_distance_m", "score_threshold", "ap_thresholds_m", "unit", "units")


def _numbers(node):
    if isinstance(node, bool) or node is None:
        return []
    if isinstance(node, (int, float)):
        return [float(node)]
    if isinstance(node, dict):
        return [v for k, x in node.items() if k not in SKIP and not str(k).startswith("num_") for v in _numbers(x)]
    return [v for x in node for v in _numbers(x)] if isinstance(node, list) else []


def _fractions_agree_with_units(node, where="report"):
    """Every ``"unit"`` in a report names what its values hold: a RATE section holds only numbers
    in [0, 1]; no unit says percent. Returns how many rate sections hold values."""
    checked = 0
    if isinstance(node, dict):
        assert node.get("unit") != "%", where
        if node.get("unit") == RATE:
            values = _numbers(node.get("columns", node))
            assert all(0.0 <= v <= 1.0 for v in values), (where, values)
            checked += bool(values)
        for k, v in node.items():
            checked += _fractions_agree_with_units(v, f"{where}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            checked += _fractions_agree_with_units(v, f"{where}[{i}]")
    return checked


def _targets(n: int, drivable: bool, complete_last: bool = True) -> PlanningTargets:
    import shapely

    out = []
    for i in range(n):
        fut = np.stack([2.5 * np.arange(1, T + 1), np.zeros(T)], 1)
        mask = np.ones(T, bool)
        mask[-1] = complete_last or i < n - 1
        out.append(ego_only_targets(fut, ego_future_mask=mask, drivable=shapely.box(-50, -3, 50, 3) if drivable else None))
    return PlanningTargets.from_targets(out, [f"log:{i}" for i in range(n)])


def _report(drivable: bool, n: int = 4) -> dict:
    targets = _targets(n, drivable, complete_last=False)
    plans = np.stack([2.5 * np.arange(1, T + 1), np.full(T, 1.0)], 1)[None].repeat(n, 0)
    results = planning_results(plans, targets)
    return {
        "planning": planning_tables(results, np.full(n, 2), ["stp3"]),
        "num_samples": n,
        "num_turning": 0,
        "num_straight": n,
        "selection": {"changed_fraction": 0.0, "flagged_share": {}},
    }


def test_rates_are_stored_as_fractions_and_say_so():
    assert get_metric("collision_grid").fn is not None
    rep = _report(drivable=True)
    assert {a["unit"] for a in rep["planning"]["stp3"]["all"].values()} == {"m", RATE}
    assert _fractions_agree_with_units(rep) == 8  # CR grid / box, DACR axis / heading; all and straight samples


def test_dacr_dash_says_why_when_the_source_has_no_drivable_polygon():
    rows = {"A": _report(drivable=False), "B": _report(drivable=True)}
    md = comparison_table(rows)
    a_row = next(line for line in md.splitlines() if line.startswith("| A |"))
    assert a_row.endswith("| – | – | – | – |")  # DACR columns
    assert f"DACR (%): 4 of 4 samples not scored in A ({NO_DRIVABLE}); – = no sample left to score." in md
    assert "not scored" not in comparison_table({"B": rows["B"]})  # nothing to explain
    both = comparison_table({"A": rows["A"], "A2": _report(drivable=False)})
    assert "not scored in every row" in both


def test_paired_table_names_the_rows_it_leaves_out_and_the_samples_each_row_lost():
    res = planning_results(np.zeros((3, T, 2)), _targets(3, drivable=False, complete_last=False))
    assert excluded_samples(res["dacr"], NO_DRIVABLE) == {NO_DRIVABLE: 3}
    assert excluded_samples(res["l2"]) == {INCOMPLETE: 1}
    kept = {
        "family": "vad",
        "metric": "l2",
        "base": 1.0,
        "other": 0.9,
        "diff": -0.1,
        "ci95": [-0.2, 0.0],
        "p_lower": 0.9,
        "num_samples": 2,
        "num_blocks": 1,
        "excluded": {INCOMPLETE: 1},
    }
    dropped = {"family": "vad", "metric": "dacr", "left_out": f"no sample both models score (3 of 3 samples: {NO_DRIVABLE})"}
    md = paired_table([kept, dropped], 10, 100)
    assert md.count("| vad |") == 1  # the dropped row is not a table row ...
    assert f"Not in the table: vad DACR (%), no sample both models score (3 of 3 samples: {NO_DRIVABLE})." in md  # ... it is named
    assert f"DE (m) (vad): left out 1 samples ({INCOMPLETE})." in md


def test_demo_on_a_source_without_drivable_area(tmp_path, monkeypatch, capsys):
    """uncad demo --data X: every heading names X, the DACR rows say why they are empty and the
    paired table names the rows it could not compute; figure file names carry no ':'."""
    from uncad import demo

    real = load_data_for([repo_root() / "checkpoints" / "vad_uncad"], "real-val", limit=8)  # the shipped models' raster
    no_drivable = [dataclasses.replace(s, targets=dataclasses.replace(s.targets, drivable=None)) for s in real]
    monkeypatch.setattr(demo, "load_data", lambda *a, **k: no_drivable)
    out = tmp_path / "demo"
    assert (
        main(
            [
                "demo",
                "--data",
                "my-logs",
                "--models",
                "vad_base",
                "vad_uncad",
                "--limit",
                "8",
                "--figures",
                "1",
                "--no-baselines",
                "--threads",
                "1",
                "--boot",
                "200",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    md = (out / "summary.md").read_text()
    headings = [line for line in md.splitlines() if line.startswith("#")]
    assert headings and all("my-logs" in h for h in headings if not h.startswith("### Selection")), headings
    assert "real-val" not in md and "real-val" not in printed
    assert f"samples not scored in every row ({NO_DRIVABLE})" in md
    assert "Not in the table: vad DACR (%), no sample both models score (8 of 8 samples: " in md
    summary = json.loads((out / "summary.json").read_text())
    left = [r for r in summary["paired"] if r.get("left_out")]
    assert [(r["family"], r["metric"]) for r in left] == [("vad", "dacr")]
    for name in ("vad_base", "vad_uncad"):
        assert _fractions_agree_with_units(summary[name]) >= 4 and summary[name]["units"] == UNITS
    figs = list(out.glob("fig_*.png"))
    assert len(figs) == 1 and ":" not in figs[0].name and "real-val" not in figs[0].name


def test_calibration_prints_the_nominal_to_one_decimal_in_every_report(tmp_path):
    rng = np.random.default_rng(0)
    pts = [np.stack([np.linspace(-20, 20, 20), np.full(20, y)], -1)[None] for y in (0.0, 3.0)]
    pred = np.concatenate(pts)[None] + rng.laplace(0, 0.5, (1, 2, 20, 2))
    scale = np.full_like(pred, 0.5)
    scores = np.array([[[0.9, 0.0, 0.0], [0.0, 0.0, 0.9]]])
    gt_pts, gt_cls = [np.concatenate(pts)], [np.array([0, 2])]
    cal = calibration(match_points(pred, scale, scores, gt_pts, gt_cls)).to_dict()
    assert cal["units"]["coverage"] == RATE
    lines = calibration_section(cal)
    assert "| nominal (Laplace 1 - exp(-k)) | | | 63.2 | 86.5 | 95.0 |" in lines
    assert not any(re.search(r"\b86 ?%|0\.865", line) for line in lines)
    md = report_markdown({**_report(True), "calibration": cal}, "t")
    assert "| nominal (Laplace 1 - exp(-k)) | | | 63.2 | 86.5 | 95.0 |" in md and "0.865" not in md
    assert 1 - math.exp(-2) == pytest.approx(cal["coverage"]["all"]["2.0"]["nominal"])


def test_perception_table_prints_percent_like_every_other_table():
    rep = {
        "detection": {
            "recall_2m": 0.692,
            "recall_2m_all": 0.5,
            "precision_2m": 0.75,
            "mean_ap": 0.1234,
            "score_inclusive": False,
            "score_threshold": 0.4,
            "num_gt": 10,
            "num_gt_visible": 8,
            "unit": RATE,
        },
        "map_ap": {"mean_ap": 0.095, "ap_class": {"boundary": 0.113, "divider": 0.103}, "unit": RATE},
    }
    md = perception_table({"m": rep})
    assert "| m | 69.2 | 50.0 | 75.0 | 12.3 | > 0.4 | 10 (8) | 9.5 | 11.3 | 10.3 |  |" in md and "recall@2m visible (%)" in md


@pytest.mark.parametrize(
    "name, safe",
    [
        ("av2:7fab/x:12", "av2_7fab_x_12"),
        ('a<b>c"d|e?f*g\\h', "a_b_c_d_e_f_g_h"),
        (".hidden", "_hidden"),
        ("scène-0655.png", "sc_ne-0655.png"),
    ],
)
def test_file_names_are_valid_on_every_system(name, safe):
    assert safe_filename(name) == safe
    assert not set(safe_filename(name)) & set('<>:"/\\|?*')


def test_one_colour_palette_for_every_figure():
    from uncad import palette, viz, viz_closed_loop, viz_figures

    assert viz.MAP_COLORS is palette.MAP_COLORS is viz_figures.MAP_COLORS is viz_closed_loop.MAP_COLORS
    assert viz.AGENT_COLORS is palette.AGENT_COLORS
    assert (viz_figures.EGO_COLOR, viz_figures.SELECTED_COLOR, viz_figures.GT_COLOR) == (palette.EGO, palette.SELECTED, palette.GT)
    assert len(set(palette.MAP_COLORS.values()) & {palette.EGO, palette.CANDIDATE, palette.SELECTED, palette.GT}) == 0
    for mod in (viz, viz_figures, viz_closed_loop):  # no colour written outside the palette
        src = Path(mod.__file__).read_text()
        assert not re.findall(r"[\"']#[0-9a-fA-F]{6}[\"']|color=\"(?:red|orange|green|blue)\"", src), mod.__name__
