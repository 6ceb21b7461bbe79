"""Output folders of the commands: checked before the work, marked while they are incomplete,
and the one way a command turns an id into a file name (:func:`safe_filename`).

``prepare_out(out, command)`` creates the folder and writes a probe there, so a read-only or full
file system is one line *before* minutes of work, and refuses a disk with less than
:data:`MIN_FREE_BYTES` free. With ``marker=True`` it also writes ``INCOMPLETE`` (what is writing
and since when), which ``finish_out`` removes when the command has written everything: a folder
interrupted while re-run mixes new and old reports, and the marker says so.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from .errors import ConfigError

MARKER = "INCOMPLETE"
MIN_FREE_BYTES = 64 * 1024 * 1024


def prepare_out(out: str | Path, command: str, marker: bool = False) -> Path:
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"x")
        probe.unlink()
        free = shutil.disk_usage(out).free
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write there ({exc.strerror or type(exc).__name__})") from None
    if free < MIN_FREE_BYTES:
        raise ConfigError(f"--out {out}: expected at least {MIN_FREE_BYTES // 2**20} MB free on its disk, got {free // 2**20} MB")
    if marker:
        when = time.strftime("%Y-%m-%d %H:%M:%S")
        (out / MARKER).write_text(
            f"uncad {command} (PID {os.getpid()}) started writing this folder at {when}; "
            "until this file is gone its reports may be a mix of this run and an earlier one\n"
        )
    return out


def safe_filename(name: str) -> str:
    """``name`` as a file name that is valid on every system: only letters, digits, ``-``, ``_``
    and ``.`` are kept, anything else (``:`` of sample ids, ``/``, the characters Windows refuses)
    becomes ``_``; no leading dot."""
    out = "".join(c if (c.isascii() and c.isalnum()) or c in "-_." else "_" for c in str(name))
    return ("_" + out[1:] if out.startswith(".") else out) or "_"


def finish_out(out: str | Path) -> None:
    try:
        (Path(out) / MARKER).unlink()
    except FileNotFoundError:
        pass


__all__ = ["prepare_out", "finish_out", "safe_filename", "MARKER"]
