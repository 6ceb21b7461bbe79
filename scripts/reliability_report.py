"""Run the reliability campaign (tests/reliability) and write its figures.

    python scripts/reliability_report.py                  # CI profile, the whole campaign
    python scripts/reliability_report.py --profile deep   # 40x more fuzz examples
    python scripts/reliability_report.py --only fuzz      # just the fuzz targets

Writes ``<out>/reliability.json`` (tallies + pytest outcome) and ``<out>/reliability.md`` (the
tables docs/reliability.md quotes) and prints the Markdown. The figures come from the tests
themselves (the ``tally`` fixture of tests/reliability/conftest.py): examples run per fuzz
target, fault trials survived, hostile files refused, checkpoints verified and lost. Exit code:
pytest's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SUITE = REPO / "tests" / "reliability"
GROUPS = {
    "fuzz": ("test_fuzz_*.py",),
    "faults": ("test_faults_training.py",),
    "hostile": ("test_hostile_files.py",),
    "numerics": ("test_numerics.py",),
    # round 2 (issue 15): untrusted checkpoints, run folders, resource bombs, frame rates, the CLI table
    "untrusted": (
        "test_untrusted_checkpoints.py",
        "test_run_folders.py",
        "test_resource_bombs.py",
        "test_frame_rates.py",
        "test_cli_no_traceback.py",
    ),
}
HEADINGS = {
    "fuzz": ("Fuzz target", "examples run"),
    "faults": ("Fault injection", "count"),
    "hostile": ("Hostile files refused", "files"),
    "runs": ("Run-folder cases", "cases"),
    "bombs": ("Resource bombs refused under a memory limit", "files"),
    "cli": ("CLI cases without a traceback", "cases"),
    "numerics": ("Numerical robustness (training steps, 4 models)", "steps finite"),
}


def run_campaign(profile: str, only: list[str], out: Path, extra: list[str]) -> dict:
    """Run pytest on the selected groups; returns the tallies and the pytest outcome."""
    out.mkdir(parents=True, exist_ok=True)
    tally_path, junit = out / "tally.json", out / "junit.xml"
    for p in (tally_path, junit):
        if p.exists():
            p.unlink()
    files = sorted({str(f) for g in (only or GROUPS) for pattern in GROUPS[g] for f in SUITE.glob(pattern)})
    env = dict(os.environ, HYPOTHESIS_PROFILE=profile, UNCAD_RELIABILITY_JSON=str(tally_path))
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-W", "ignore", f"--junitxml={junit}", *files, *extra]
    t0 = time.perf_counter()
    rc = subprocess.call(cmd, cwd=REPO, env=env)
    wall = time.perf_counter() - t0
    doc = json.loads(tally_path.read_text()) if tally_path.exists() else {}
    tallies, bombs = doc.get("counts", {}), doc.get("bombs", {})
    suite = ET.parse(junit).getroot() if junit.exists() else None
    if suite is not None and suite.tag == "testsuites":
        suite = suite[0]
    outcome = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")} if suite is not None else {}
    return {
        "profile": profile,
        "groups": only or sorted(GROUPS),
        "returncode": rc,
        "wall_s": round(wall, 1),
        "pytest": outcome,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "counts": tallies,
        "bombs": bombs,
    }


def to_markdown(report: dict) -> str:
    counts = report["counts"]
    t = report["pytest"]
    lines = [
        f"Profile `{report['profile']}`, {report['machine']}: {t.get('tests', 0)} tests, {t.get('failures', 0)} failed, "
        f"{t.get('errors', 0)} errors, {t.get('skipped', 0)} skipped, {report['wall_s']} s wall.",
        "",
    ]
    for group, (title, unit) in HEADINGS.items():
        rows = sorted((k.split("/", 1)[1], v) for k, v in counts.items() if k.startswith(group + "/"))
        if not rows:
            continue
        lines += [f"| {title} | {unit} |", "|---|---:|"]
        lines += [f"| {name} | {n} |" for name, n in rows]
        total = sum(n for name, n in rows if group in ("fuzz", "hostile", "bombs", "runs", "cli"))
        if total:
            lines.append(f"| **total** | **{total}** |")
        lines.append("")
    bombs = report.get("bombs") or {}
    if bombs:
        lines += [
            "| Bomb (each in a fresh interpreter, address space = imports + 1 GiB) | peak RSS growth (MB) | time (s) | outcome |",
            "|---|---:|---:|---|",
        ]
        lines += [f"| {k} | {b['peak_mb']:.1f} | {b['seconds']:.3f} | {b['outcome'][:90]} |" for k, b in sorted(bombs.items())]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", choices=("ci", "deep"), default="ci", help="Hypothesis profile (tests/reliability/_fuzz.py)")
    ap.add_argument("--only", action="append", choices=sorted(GROUPS), default=[], help="run only these groups (repeatable)")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "reliability", help="folder for reliability.json/.md")
    ap.add_argument("pytest_args", nargs="*", help="extra pytest arguments (after --)")
    args = ap.parse_args(argv)
    report = run_campaign(args.profile, args.only, args.out, args.pytest_args)
    md = to_markdown(report)
    (args.out / "reliability.json").write_text(json.dumps(report, indent=1))
    (args.out / "reliability.md").write_text(md + "\n")
    print(md)
    print(f"written to {args.out / 'reliability.md'} and reliability.json")
    return int(report["returncode"])


if __name__ == "__main__":
    sys.exit(main())
