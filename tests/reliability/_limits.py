"""Run a snippet in a fresh interpreter under a memory limit and report what it cost.

The snippet runs after ``setup`` (imports: numpy, torch and scipy map hundreds of MB of address
space), with ``RLIMIT_AS`` set to the address space in use then plus ``headroom`` bytes, so a bomb
that allocates fails with MemoryError instead of taking the machine. The child prints a JSON line
``{"out": ..., "peak_mb": ..., "seconds": ...}``: ``peak_mb`` is the resident-set growth over
the setup (``ru_maxrss`` before and after), ``seconds`` the snippet's wall time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

SRC = Path(__file__).resolve().parents[2] / "src"
TESTS = Path(__file__).resolve().parents[1]

_HARNESS = """
import json, resource, time, io, contextlib
{setup}
def _vm():
    for line in open("/proc/self/status"):
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0
_lim = _vm() + {headroom}
resource.setrlimit(resource.RLIMIT_AS, (_lim, _lim))
_rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
_t0 = time.perf_counter()
_buf = io.StringIO()
try:
    with contextlib.redirect_stdout(_buf), contextlib.redirect_stderr(_buf):
{body}
    _out = _buf.getvalue().strip() or "OK"
except MemoryError:
    _out = (_buf.getvalue() + " MemoryError").strip()
except BaseException as exc:
    _out = (_buf.getvalue() + " " + type(exc).__name__ + ": " + " ".join(str(exc).splitlines())).strip()
_dt = time.perf_counter() - _t0
_peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - _rss0) / 1024
print(json.dumps({{"out": _out, "peak_mb": _peak, "seconds": _dt}}))
"""


def run_limited(body: str, setup: str = "", headroom: int = 1024**3, timeout: float = 300) -> dict:
    """Run ``body`` (after ``setup``) under ``RLIMIT_AS`` = setup's address space + ``headroom``."""
    code = _HARNESS.format(setup=textwrap.dedent(setup), headroom=int(headroom), body=textwrap.indent(textwrap.dedent(body), " " * 8))
    env = {
        "PYTHONPATH": f"{SRC}{os.pathsep}{TESTS}",
        "OMP_NUM_THREADS": "1",
        "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
        "OPENBLAS_NUM_THREADS": "1",
    }
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise AssertionError(f"limited run failed (rc {proc.returncode}): {proc.stdout[-2000:]} {proc.stderr[-3000:]}")
    return json.loads(lines[-1])


BOMBS: dict[str, dict] = {}


def record_bomb(name: str, result: dict) -> None:
    """Keep a bomb's cost for the campaign's figures (``bombs`` in the tally JSON)."""
    import re

    outcome = re.sub(r"/\S*/", "", result["out"])  # the test's temporary folder says nothing
    BOMBS[name] = {"peak_mb": round(result["peak_mb"], 1), "seconds": round(result["seconds"], 3), "outcome": outcome[:200]}
