"""Registry and table printer: names resolve, errors are one line, headers name the protocol."""

from __future__ import annotations

import numpy as np
import pytest

from uncad.errors import ConfigError
from uncad.metrics.registry import get_metric, metric_names, register_metric
from uncad.metrics.results import MetricResult, aggregate
from uncad.metrics.tables import format_table


def _result(name, value, complete=(True, True)):
    v = np.asarray(value, float)
    return MetricResult(name, v, np.ones(v.shape, bool), np.ones(len(v), bool), np.array(complete))


def test_registry_names_and_errors():
    assert metric_names()[:6] == ["l2", "collision_grid", "collision_grid_uniad", "collision_box", "dacr", "dacr_heading"]
    with pytest.raises(ConfigError, match="unknown metric 'l3'; expected one of l2, collision_grid"):
        get_metric("l3")
    with pytest.raises(ConfigError, match="'l2' is already registered"):
        register_metric("l2", "x", "y")(lambda p, t, c: None)


def test_one_label_table_the_registry():
    """Every table names a metric as the registry does (issue 14: "DE (m)" everywhere, not "L2
    (m)" in one table); the reports' and the paired table's columns are read from it."""
    from uncad.metrics.compare import PAIRED_METRICS
    from uncad.metrics.report import PLANNING_METRICS

    assert get_metric("l2").label == "DE (m)" and get_metric("dacr").column == ("DACR (%)", 100.0)
    labels = [get_metric(m).label for m in metric_names()[:6]]
    assert len(set(labels)) == len(labels)  # one label per metric
    for table in (PLANNING_METRICS, PAIRED_METRICS):
        assert table and all(table[m] == (get_metric(m).label, 100.0 if get_metric(m).percent else 1.0) for m in table)
    assert list(PAIRED_METRICS) == ["l2", "collision_grid", "dacr"]


def test_table_rows_name_metric_unit_and_protocol_and_rates_are_percent():
    l2 = _result("l2", [[1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5, 6]])
    box = _result("collision_box", [[0, 0, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0]], complete=(True, False))
    rows = [aggregate(l2, "stp3"), aggregate(box, "stp3"), aggregate(box, "uniad")]
    md = format_table(rows).splitlines()
    assert md[0] == "| metric [protocol] | 1s | 2s | 3s | Avg | scored | skipped | unscorable |"
    assert md[2] == "| DE (m) [stp3] | 1.5000 | 2.5000 | 3.5000 | 2.5000 | 2 | 0 | 0 |"
    # stp3 keeps only the complete sample: 1 of its 6 steps collides -> 16.67 % at 3 s.
    assert md[3] == "| CR box (%) [stp3] | 0.00 | 0.00 | 16.67 | 5.56 | 1 | 1 | 0 |"
    # uniad: both samples, value at step 6 -> 1 of 2 = 50 %.
    assert md[4] == "| CR box (%) [uniad] | 0.00 | 0.00 | 50.00 | 16.67 | 2 | 0 | 0 |"
    text = format_table(rows, markdown=False).splitlines()
    assert text[0].startswith("metric [protocol]") and "DE (m) [stp3]" in text[1]


def test_protocol_with_nothing_to_score_prints_na():
    empty = _result("l2", [[1, 2, 3, 4, 5, 6]], complete=(False,))
    agg = aggregate(empty, "stp3")
    assert agg.num_scored == 0 and np.isnan(agg.columns["1s"])
    assert "| n/a | n/a | n/a | n/a | 0 | 1 | 0 |" in format_table([agg])
    assert agg.to_dict()["columns"]["1s"] is None
