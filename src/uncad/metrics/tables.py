"""Tables whose every row says which protocol produced it ("DE (m) [stp3]")."""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from ..errors import ConfigError
from .registry import get_metric
from .results import RATE, Aggregate, Protocol, ProtocolConfig, aggregate


def aggregate_all(
    results: dict, protocols: Sequence[Protocol | str] = (Protocol.STP3, Protocol.UNIAD), config: ProtocolConfig = ProtocolConfig()
) -> list[Aggregate]:
    """Aggregate every result under every protocol, protocol-major (all stp3 rows first)."""
    return [aggregate(r, p, config) for p in protocols for r in results.values()]


def row_label(agg: Aggregate) -> str:
    """The metric's table label with its protocol, e.g. ``"DE (m) [stp3]"``."""
    try:
        label = get_metric(agg.metric).label
    except ConfigError:  # a result that is not in the registry keeps its own name
        label = agg.metric
    return f"{label} [{agg.protocol.value}]"


def _fmt(value: float, percent: bool) -> str:
    if not np.isfinite(value):
        return "n/a"
    return f"{100 * value:.2f}" if percent else f"{value:.4f}"


def format_table(aggregates: Iterable[Aggregate], labels: Sequence[str] = ("1s", "2s", "3s"), markdown: bool = True) -> str:
    """Render aggregates as a Markdown (or aligned plain-text) table.

    Columns: metric [protocol], the horizon columns, Avg, samples scored, skipped (incomplete
    future) and unscorable (e.g. no drivable polygon). Rates (stored as fractions) are printed in percent.
    """
    header = ["metric [protocol]", *labels, "Avg", "scored", "skipped", "unscorable"]
    rows = []
    for a in aggregates:
        try:
            percent = get_metric(a.metric).percent
        except ConfigError:
            percent = a.unit == RATE
        rows.append(
            [
                row_label(a),
                *(_fmt(a.columns[k], percent) for k in labels),
                _fmt(a.columns["avg"], percent),
                str(a.num_scored),
                str(a.num_skipped_incomplete),
                str(a.num_unscorable),
            ]
        )
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if i == 0 else "---:" for i in range(len(header))) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(x) for x in col) for col in zip(header, *rows)]
    return "\n".join("  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(r, widths))) for r in [header, *rows])
