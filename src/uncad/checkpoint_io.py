"""The files of a checkpoint folder, read and written safely.

The folder's file names (:mod:`uncad.checkpoint` has the layout), then the reading of files a
user did not write: a safetensors file is checked from its header (regular file, plausible
header, known dtypes, shapes that fill their byte offsets, complete) before any tensor is read;
pickles (``torch.save`` zips, ``.pt``/``.pth``/``.ckpt``) are refused by their first bytes and
never unpickled; ``state.json`` is bounded JSON of the numbers uncad writes. Tensor files are
written with an fsync. Every failure is one :class:`CheckpointError` line naming the file.
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .errors import CheckpointError
from .safe_io import check_regular, read_text

MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optim.safetensors"
STATE_FILE = "state.json"
CONFIG_FILE = "config.yaml"
STEP_PREFIX = "step-"
# A safetensors header is JSON; anything far beyond this is garbage, not a header.
_MAX_HEADER_BYTES = 100 * 1024 * 1024
_PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin")
# state.json holds scalars and the run config; a few MB at most in any real run.
MAX_STATE_BYTES = 32 * 1024 * 1024
MAX_TENSOR_FILE_BYTES = 64 * 1024**3
_DTYPE_BYTES = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E5M2": 1,
    "F8_E4M3": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}
_TORCH_DTYPE = {
    torch.bool: "BOOL",
    torch.uint8: "U8",
    torch.int8: "I8",
    torch.int16: "I16",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.int32: "I32",
    torch.float32: "F32",
    torch.int64: "I64",
    torch.float64: "F64",
}


# ----------------------------------------------------------------------------------------------
# Safe reading of tensor files
# ----------------------------------------------------------------------------------------------


def _refuse_pickle(path: Path, head: bytes) -> None:
    if head[:4] == b"PK\x03\x04":
        raise CheckpointError(f"{path}: a torch.save/zip pickle archive; refused without unpickling (uncad reads only safetensors)")
    # A pickle starts with PROTO (0x80); so does a safetensors file whose header length has 0x80
    # as its low byte, but there the ninth byte opens the JSON header ('{', not a pickle opcode).
    if (head[:1] == b"\x80" and head[8:9] != b"{") or path.suffix in _PICKLE_SUFFIXES:
        raise CheckpointError(f"{path}: a pickle file; refused without unpickling (uncad reads only safetensors)")


def _tensor_error(p: Path):
    return lambda expected, got: CheckpointError(f"{p}: expected {expected}, got {got}")


def read_header(path: str | Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    """``{name: (dtype, shape)}`` of a safetensors file from its header alone, after checking the
    file is a regular, complete safetensors file (no pickle, no tensor data read)."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: file not found")
    size = check_regular(p, _tensor_error(p), MAX_TENSOR_FILE_BYTES)
    with p.open("rb") as fh:
        head = fh.read(9)
        _refuse_pickle(p, head)
        if len(head) < 8:
            raise CheckpointError(f"{p}: truncated (expected a safetensors header, file has {size} bytes)")
        (n,) = struct.unpack("<Q", head[:8])
        if n > _MAX_HEADER_BYTES:
            raise CheckpointError(f"{p}: not a safetensors file (header length {n} is not plausible)")
        if size < 8 + n:
            raise CheckpointError(f"{p}: truncated (header says {n} bytes, file has {size})")
        fh.seek(8)
        raw = fh.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):  # RecursionError: a nesting bomb
        raise CheckpointError(f"{p}: corrupt safetensors header (not JSON)") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{p}: corrupt safetensors header (expected a mapping)")
    ends, out = [], {}
    for k, v in header.items():
        if k == "__metadata__" or not isinstance(v, dict):
            continue
        off = v.get("data_offsets", [0, 0])
        if not (isinstance(off, list) and len(off) == 2 and all(type(x) is int and x >= 0 for x in off)):
            raise CheckpointError(
                f"{p}: corrupt safetensors header ({str(k)[:40]}.data_offsets: expected [begin, end] byte offsets, got {str(off)[:40]})"
            )
        shape, dtype = v.get("shape"), v.get("dtype")
        if (
            not (isinstance(shape, list) and len(shape) <= 16 and all(type(x) is int and 0 <= x < 2**48 for x in shape))
            or not isinstance(dtype, str)
            or dtype not in _DTYPE_BYTES
        ):
            raise CheckpointError(
                f"{p}: corrupt safetensors header ({str(k)[:40]}: expected a known dtype and a shape, "
                f"got {str(dtype)[:12]} {str(shape)[:40]})"
            )
        if off[1] - off[0] != math.prod(shape) * _DTYPE_BYTES[dtype]:
            raise CheckpointError(f"{p}: corrupt safetensors header ({str(k)[:40]}: {dtype} {shape} does not fill data_offsets {off})")
        ends.append(off[1])
        out[k] = (dtype, tuple(shape))
    need = 8 + n + max(ends, default=0)
    if size < need:
        raise CheckpointError(f"{p}: truncated (expected {need} bytes, file has {size})")
    return out


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """Load a safetensors file after checking it is one and complete (never unpickles)."""
    p = Path(path)
    read_header(p)
    try:
        return load_file(str(p))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{p}: corrupt safetensors data ({str(exc).splitlines()[0]})") from None


def _write_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path))
    _fsync(path)


def _fsync(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _file_kind(p: Path) -> str:
    import stat

    mode = p.stat().st_mode
    kinds = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))
    for test, name in kinds:
        if test(mode):
            return name
    return "not a regular file"


def _read_json(sp: Path) -> Any:
    """A checkpoint's JSON file: regular, at most MAX_STATE_BYTES, no nesting bomb, and numbers
    uncad writes (an integer beyond int64 or ``1e999`` is refused, not turned into inf)."""
    text = read_text(sp, lambda expected, got: CheckpointError(f"{sp}: expected {expected}, got {got}"), MAX_STATE_BYTES)

    def finite(x: str) -> float:
        v = float(x)
        if not math.isfinite(v):
            raise ValueError(f"number out of range: {x[:20]}")
        return v

    def small_int(x: str) -> int:
        if len(x.lstrip("-")) > 19:  # beyond int64 (and float64 exactness): not a value uncad writes
            raise ValueError(f"integer out of range: {x[:20]}...")
        return int(x)

    try:
        return json.loads(text, parse_float=finite, parse_int=small_int)  # NaN/Infinity literals: metrics uncad wrote
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:  # RecursionError: a nesting bomb
        why = f" ({str(exc)[:60]})" if not isinstance(exc, (json.JSONDecodeError, RecursionError)) else ""
        raise CheckpointError(f"{sp}: corrupt or truncated JSON{why}") from None


__all__ = [
    "MODEL_FILE",
    "OPTIM_FILE",
    "STATE_FILE",
    "CONFIG_FILE",
    "STEP_PREFIX",
    "MAX_STATE_BYTES",
    "MAX_TENSOR_FILE_BYTES",
    "read_header",
    "read_tensors",
]
