"""The campaign's Hypothesis profiles and tallies.

Profiles ``ci`` (default) and ``deep`` (``HYPOTHESIS_PROFILE=deep``) are registered by
``_fuzz.py``, imported here so they exist as soon as the suite is collected; they apply to the
fuzz targets decorated with ``_fuzz.fuzz`` only, not to the project's other Hypothesis tests.

Tallies: tests record what they exercised with the session fixture ``tally``
(``tally["fuzz/<target>"] += 1`` per Hypothesis example, ``faults/...`` per fault trial survived,
``hostile/...`` per hostile file refused). The totals are printed in the terminal summary and
written as JSON to ``$UNCAD_RELIABILITY_JSON`` when set, else to ``reliability_tally.json`` in
pytest's temporary base folder (``scripts/reliability_report.py`` reads them from there).
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import pytest

from . import _fuzz  # noqa: F401  (registers the ci/deep Hypothesis profiles)

_TALLY: Counter = Counter()
TALLY_FILE = "reliability_tally.json"


@pytest.fixture(scope="session")
def tally() -> Counter:
    """The session's counter of fuzz examples, fault trials and refused hostile files."""
    return _TALLY


def _tally_path(config) -> Path:
    env = os.environ.get("UNCAD_RELIABILITY_JSON")
    if env:
        return Path(env)
    return Path(config._tmp_path_factory.getbasetemp()) / TALLY_FILE  # type: ignore[attr-defined]


def pytest_sessionfinish(session, exitstatus) -> None:
    from ._limits import BOMBS

    if not _TALLY:
        return
    path = _tally_path(session.config)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "profile": os.environ.get("HYPOTHESIS_PROFILE", "ci"),
        "counts": dict(sorted(_TALLY.items())),
        "bombs": dict(sorted(BOMBS.items())),
    }
    path.write_text(json.dumps(doc, indent=1))


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if not _TALLY:
        return
    tr = terminalreporter
    tr.section("reliability tallies")
    from ._limits import BOMBS

    for key, n in sorted(_TALLY.items()):
        tr.write_line(f"{key:48s} {n}")
    for key, b in sorted(BOMBS.items()):
        tr.write_line(f"bomb {key:43s} peak {b['peak_mb']:.1f} MB, {b['seconds']:.3f} s: {b['outcome'][:60]}")
    tr.write_line(f"written to {_tally_path(config)}")
