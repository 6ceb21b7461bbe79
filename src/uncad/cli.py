"""The ``uncad`` command line.

Each sub-command lives beside the code it drives and exposes ``register(subparsers)``, which
adds its parser and sets ``func`` (called with the parsed namespace, returns an exit code).
Errors that users can fix (bad files, bad config) are printed as one line and exit with 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that provide sub-commands, in the order they appear in --help.
COMMAND_MODULES = [
    "uncad.data.cli",
    "uncad.data.convert_cli",
    "uncad.train",
    "uncad.eval",
    "uncad.ablate",
    "uncad.demo",
    "uncad.fit_ego_mlp",
    "uncad.model.cli",  # `uncad model` and `uncad anchors`
    "uncad.evaluate_file",
    "uncad.calibrate",
    "uncad.motion_refit",
    "uncad.closed_loop",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uncad",
        description="Uncertainty-aware end-to-end driving planning (UncAD): data, models, UCAS selection and metrics.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .errors import UncadError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UncadError, FileNotFoundError) as exc:
        print(f"uncad {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a read-only folder, a permission: one line, not a traceback
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"uncad {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"uncad {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
