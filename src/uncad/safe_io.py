"""Bounded reading of files from outside: regular files only, sizes checked before they are read.

Every reader of a file a user did not write themselves (dataset files, checkpoints, prediction
files) goes through these, so a FIFO never blocks, a link to ``/dev/zero`` is never read without
end, and an archive whose members inflate to gigabytes is refused from its headers, before any
byte of it is decompressed. Each failure is one line from the caller's ``error(expected, got)``.
"""

from __future__ import annotations

import math
import os
import stat
import tempfile
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import UncadError

Error = Callable[[str, object], Exception]

# Dataset files (a ScenarioNet scenario is ~1-20 MB, an AV2 map JSON a few MB).
MAX_DATA_FILE_BYTES = 512 * 1024 * 1024
# JSON documents (maps, scene descriptions, state.json, manifests).
MAX_JSON_BYTES = 256 * 1024 * 1024
# Uncompressed bytes of one .npz archive and of one of its members, and how many members.
MAX_NPZ_BYTES = 4 * 1024**3
MAX_NPZ_MEMBER_BYTES = 2 * 1024**3
MAX_NPZ_MEMBERS = 4096
# Deflate of ordinary arrays shrinks them a few times; a member that inflates more than this (and
# beyond a few MB) is a decompression bomb, not data (2.4 MB inflating to 3 GB is 1250:1).
MAX_NPZ_RATIO = 200
_RATIO_FREE_BYTES = 16 * 1024 * 1024


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISDIR, "a folder"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_regular(path: str | Path, error: Error, max_bytes: int = MAX_DATA_FILE_BYTES) -> int:
    """Size of ``path`` after checking it is a regular file (links followed) of at most
    ``max_bytes``; ``stat`` never blocks, so a FIFO is refused without being opened."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error("an existing file", "missing") from None
    except OSError as exc:
        raise error("a readable file", f"{type(exc).__name__}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise error("a regular file", _kind(st.st_mode))
    if st.st_size > max_bytes:
        raise error(f"a file of at most {max_bytes} bytes", f"{st.st_size} bytes")
    return st.st_size


def read_bytes(path: str | Path, error: Error, max_bytes: int = MAX_DATA_FILE_BYTES) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (checked again on the open file, so
    a file swapped for a FIFO between the checks still cannot block or run on)."""
    check_regular(path, error, max_bytes)
    try:
        fd = os.open(str(path), os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise error("a readable file", f"{type(exc).__name__}: {exc.strerror}") from None
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fh.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise error("a regular file", _kind(st.st_mode))
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise error(f"a file of at most {max_bytes} bytes", "more")
    return data


def read_text(path: str | Path, error: Error, max_bytes: int = MAX_JSON_BYTES) -> str:
    try:
        return read_bytes(path, error, max_bytes).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error("UTF-8 text", str(exc)[:60]) from None


def check_npz(
    path: str | Path,
    error: Error,
    max_total: int = MAX_NPZ_BYTES,
    max_member: int = MAX_NPZ_MEMBER_BYTES,
    unreadable: str = "a complete numpy .npz archive without pickled objects",
) -> None:
    """Refuse an ``.npz`` from its zip and ``.npy`` headers alone: too many members, members or
    archive that inflate beyond the limits, ``.npy`` headers whose shape claims more data than the
    member holds (a header claiming 10¹² rows), object arrays. Reads no array data."""
    check_regular(path, error, MAX_DATA_FILE_BYTES)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_NPZ_MEMBERS:
                raise error(f"an archive of at most {MAX_NPZ_MEMBERS} arrays", f"{len(infos)} members")
            total = sum(i.file_size for i in infos)
            if total > max_total:
                raise error(f"arrays of at most {max_total} bytes uncompressed", f"{total} bytes claimed by the zip headers")
            for info in infos:
                if info.file_size > max_member:
                    raise error(f"arrays of at most {max_member} bytes uncompressed", f"{info.filename[:40]}: {info.file_size} bytes")
                if info.file_size > _RATIO_FREE_BYTES and info.file_size > MAX_NPZ_RATIO * max(1, info.compress_size):
                    raise error(
                        f"members that inflate at most {MAX_NPZ_RATIO}:1 (a decompression bomb otherwise)",
                        f"{info.filename[:40]}: {info.compress_size} -> {info.file_size} bytes",
                    )
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fh)
                    else:
                        shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fh)
                    header_end = fh.tell()
                if dtype.hasobject:
                    raise error("arrays without pickled objects", f"{info.filename[:40]}: dtype {dtype}")
                need = math.prod(int(x) for x in shape) * dtype.itemsize
                if need > info.file_size - header_end:
                    raise error(
                        "array headers that match their data",
                        f"{info.filename[:40]}: shape {tuple(shape)} of {dtype} "
                        f"needs {need} bytes, the member holds {info.file_size - header_end}",
                    )
    except UncadError:  # our own refusals above (a DataError is a ValueError too)
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError, EOFError, NotImplementedError) as exc:
        raise error(unreadable, f"{type(exc).__name__}: {str(exc)[:60]}") from None


def load_npz(path: str | Path, error: Error, max_total: int = MAX_NPZ_BYTES, max_member: int = MAX_NPZ_MEMBER_BYTES):
    """``np.load(path, allow_pickle=False)`` of an archive :func:`check_npz` accepted."""
    check_npz(path, error, max_total, max_member)
    return np.load(path, allow_pickle=False)


def atomic_write(path: str | Path, write: Callable[[Path], object], tmp: str | Path | None = None) -> None:
    """Write ``path`` whole or not at all: ``write(tmp_path)`` fills a temporary file beside
    ``path`` (``tmp``, or a fresh ``.NAME.XXXX.tmp``), which is synced to disk and moved into place
    with ``os.replace``; a failed write leaves no temporary file behind."""
    path = Path(path)
    if tmp is None:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        tmp = name
    tmp = Path(tmp)
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


__all__ = [
    "atomic_write",
    "check_regular",
    "read_bytes",
    "read_text",
    "check_npz",
    "load_npz",
    "MAX_DATA_FILE_BYTES",
    "MAX_JSON_BYTES",
    "MAX_NPZ_BYTES",
]
