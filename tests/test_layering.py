"""The layering rule of issue 14: the library (``data/``, ``model/``, ``sim/``, ``metrics/``, ``viz*``
and the shared top-level modules) never imports the command layer, inside the command layer only
``demo`` (which composes train, eval and the rest) and ``cli`` (which dispatches) use other
commands, and no modules import one another in a circle.

Two checks of the library: importing every library module in a fresh interpreter leaves no
command module in ``sys.modules`` (what really happens at import time), and no import statement of
a library file, function-local ones included, names a command module (what could happen when a
function runs). Every rule on imports reads function-local imports too: they must not be the way
a circle or a command-to-command import is hidden. Beside them, rules of the same issue's target
layout: the library modules a command was split into stay in the library, the command set is the
one ``uncad.cli`` dispatches to, no source file grows past 600 lines and no function past 80
without its reason written above it.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "uncad"
# The command layer: thin commands over the library (README "Architecture"), the top-level modules
# uncad.cli dispatches to, and cli itself.
COMMANDS = frozenset({"train", "eval", "ablate", "demo", "closed_loop", "evaluate_file", "fit_ego_mlp", "cli", "calibrate", "motion_refit"})
COMMAND_MODULES = frozenset(f"uncad.{c}" for c in COMMANDS)
# The command modules that may import other command modules: demo composes them, cli dispatches.
COMPOSERS = frozenset({"uncad.demo", "uncad.cli"})
# Library modules that command modules were split into (issue 14): closed_loop -> the first five,
# eval -> uncad.metrics.report (the tables over several reports) and uncad.scoring (the report of
# one planner), evaluate -> uncad.prediction_file; uncad.baselines kept the baselines when
# `uncad fit-ego-mlp` moved to uncad.fit_ego_mlp, and uncad.oracle (no sub-command) is library.
SPLIT_FROM_COMMANDS = (
    "uncad.sim.vehicle",
    "uncad.sim.agents",
    "uncad.sim.rollout",
    "uncad.metrics.closed_loop",
    "uncad.viz_closed_loop",
    "uncad.metrics.report",
    "uncad.scoring",
    "uncad.prediction_file",
    "uncad.baselines",
    "uncad.oracle",
)
MAX_LINES = 600
# A function longer than this needs a comment ``# long: <reason>`` on the line above its ``def``
# (above its first decorator, if it has any).
MAX_FUNCTION_LINES = 80
LONG_MARK = "# long:"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def library_files() -> list[Path]:
    """Every source file of the library: all of ``uncad`` but the command modules."""
    return sorted(p for p in PACKAGE.rglob("*.py") if _module_name(p) not in COMMAND_MODULES)


def _imports(path: Path) -> list[tuple[str, int, bool]]:
    """``(absolute module name, line, at module level)`` of every import in ``path``; for
    ``from X import a, b`` both ``X.a`` and ``X.b`` (a name may be a submodule)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    top = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            out += [(base, node.lineno, id(node) in top)] + [(f"{base}.{a.name}", node.lineno, id(node) in top) for a in node.names]
    return out


def _command_of(name: str) -> str | None:
    for cmd in COMMAND_MODULES:
        if name == cmd or name.startswith(cmd + "."):
            return cmd
    return None


def test_library_files_name_no_command_module():
    found = sorted(
        {
            f"{p.relative_to(PACKAGE.parent)}:{line} imports {_command_of(name)}"
            for p in library_files()
            for name, line, _ in _imports(p)
            if _command_of(name)
        }
    )
    assert not found, "the library imports the command layer:\n" + "\n".join(found)


def test_importing_the_library_loads_no_command_module():
    names = [_module_name(p) for p in library_files()]
    code = (
        "import importlib, json, sys\n"
        f"names = {names!r}\n"
        f"commands = {sorted(COMMAND_MODULES)!r}\n"
        "pulled = {}\n"
        "for n in names:\n"
        "    importlib.import_module(n)\n"
        "    for c in commands:\n"
        "        if c in sys.modules and c not in pulled:\n"
        "            pulled[c] = n\n"
        "print(json.dumps(pulled))\n"
    )
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(PACKAGE.parent), os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
        "MPLBACKEND": "Agg",
    }
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    pulled = json.loads(res.stdout.strip().splitlines()[-1])
    assert not pulled, "importing these library modules loaded command modules: " + ", ".join(f"{m} -> {c}" for c, m in pulled.items())


def test_command_modules_import_no_other_command_module():
    """Only demo (the composition) and cli (the dispatch) import other command modules; every
    other command reaches shared code through the library."""
    found = sorted(
        {
            f"{p.relative_to(PACKAGE.parent)}:{line} imports {_command_of(name)}"
            for p in sorted(PACKAGE.rglob("*.py"))
            if _module_name(p) in COMMAND_MODULES - COMPOSERS
            for name, line, _ in _imports(p)
            if _command_of(name) not in (None, _module_name(p))
        }
    )
    assert not found, "a command module imports another command (move the shared code to the library):\n" + "\n".join(found)


def test_the_command_set_is_what_the_cli_dispatches_to():
    """COMMANDS above is the real command layer: the top-level modules uncad.cli registers, plus cli."""
    from uncad.cli import COMMAND_MODULES as DISPATCHED

    top = {m for m in DISPATCHED if m.count(".") == 1}
    assert top | {"uncad.cli"} == COMMAND_MODULES


def test_no_import_circles():
    """Imports between any two uncad modules, command or library, form no cycle (a function-local
    import must not be the way a circle is hidden either: those count too)."""
    files = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}
    graph = {m: sorted({n for n, _, _ in _imports(p) if n in files and n != m and not m.startswith(n + ".")}) for m, p in files.items()}
    cycles, state = [], {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in graph[m]:
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n) :] + [n] if n in stack else [m, n])
            elif not state.get(n):
                visit(n, stack + [n])
        state[m] = 2

    for m in graph:
        if not state.get(m):
            visit(m, [m])
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_modules_split_from_commands_are_library_modules():
    names = {_module_name(p) for p in library_files()}
    missing = [m for m in SPLIT_FROM_COMMANDS if m not in names]
    assert not missing, "expected in the library (not the command layer): " + ", ".join(missing)


def test_no_source_file_over_600_lines():
    over = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        rel = p.relative_to(PACKAGE).as_posix()
        n = len(p.read_text(encoding="utf-8").splitlines())
        if n > MAX_LINES:
            over[rel] = n
    assert not over, f"source files over {MAX_LINES} lines (split them): " + ", ".join(f"{k} ({v})" for k, v in over.items())


def long_functions_without_reason(root: Path = PACKAGE) -> list[str]:
    """``path:line name (N lines)`` of every function (methods and nested ones too) under ``root``
    longer than :data:`MAX_FUNCTION_LINES`, from its ``def`` to its last line, whose line above
    the ``def`` (or its first decorator) is not a ``# long: <reason>`` comment."""
    found = []
    for p in sorted(root.rglob("*.py")):
        text = p.read_text(encoding="utf-8")
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            length = node.end_lineno - node.lineno + 1
            if length <= MAX_FUNCTION_LINES:
                continue
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            above = lines[first - 2].strip() if first >= 2 else ""
            if not (above.startswith(LONG_MARK) and above[len(LONG_MARK) :].strip()):
                found.append(f"{p.relative_to(root.parent).as_posix()}:{node.lineno} {node.name} ({length} lines)")
    return found


def test_no_long_function_without_its_reason():
    found = long_functions_without_reason()
    assert not found, (
        f"functions over {MAX_FUNCTION_LINES} lines without a `{LONG_MARK} <reason>` comment above the def (split them, or say why not):\n"
        + "\n".join(found)
    )


def test_the_long_function_rule_reads_the_comment_above_the_def_or_decorator(tmp_path):
    body = "".join(f"    x = {i}\n" for i in range(MAX_FUNCTION_LINES))
    pkg = tmp_path / "uncad"
    pkg.mkdir()
    (pkg / "a.py").write_text(f"def short():\n    pass\n\n\ndef bare():\n{body}")
    (pkg / "b.py").write_text(f"# long: a reason\ndef kept():\n{body}\n\n# long: another\n@staticmethod\ndef decorated():\n{body}")
    (pkg / "c.py").write_text(f"# long:\ndef empty_reason():\n{body}\n\n# long: a blank line away\n\ndef detached():\n{body}")
    assert long_functions_without_reason(pkg) == [
        "uncad/a.py:5 bare (81 lines)",
        "uncad/c.py:2 empty_reason (81 lines)",
        "uncad/c.py:87 detached (81 lines)",
    ]
