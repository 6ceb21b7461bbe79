"""An allow-list unpickler for dataset pickles (ScenarioNet ``ScenarioDescription`` files).

Unpickling resolves every global a stream names (``GLOBAL``/``STACK_GLOBAL``/``INST``/``OBJ``)
through :meth:`pickle.Unpickler.find_class` before it can call it. Refusing unknown globals
there means a crafted file fails on its first foreign name, before any of its code runs,
including payloads nested inside the arguments of a numpy array reconstruction.

Allowed: builtin containers and scalars, ``collections.defaultdict``/``OrderedDict``,
``_codecs.encode`` (how protocol-2 pickles write bytes) and the
numpy pieces that rebuild arrays, dtypes and scalars (under both the ``numpy.core`` and the
numpy >= 2 ``numpy._core`` module names).

Bounded: a file is read only if it is a regular file of at most :data:`MAX_PICKLE_BYTES`; the
opcode stream is walked first (``pickletools.genops``, nothing built), which refuses length
fields that claim more bytes than the stream holds (the C unpickler allocates a claimed length
before reading it: 2 GiB from 99 bytes) and integers beyond 64 bits (the only keys whose hashes
collide at will: a dict of them costs minutes). The allowed globals are wrapped: ``bytes(n)`` /
``bytearray(n)`` of a size, ``int`` beyond 64 bits and ``complex`` (whose hashes collide too)
are refused, ``numpy.ndarray`` may only be passed to numpy's array reconstruction, never called
(its strides would let 16 bytes pose as a million frames). Every array the stream builds must
then be contiguous, non-empty-itemsize and hold at most :data:`MAX_ARRAY_ELEMENTS` elements.
"""

from __future__ import annotations

import _compat_pickle
import io
import pickle
import pickletools
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError
from ..safe_io import read_bytes

# A ScenarioNet scenario is ~1-20 MB; anything far beyond is not one.
MAX_PICKLE_BYTES = 512 * 1024 * 1024
# Elements of one array, and of all arrays and container items of one stream.
MAX_ARRAY_ELEMENTS = 50_000_000
MAX_TOTAL_ITEMS = 200_000_000
_INT_LIMIT = 2**63  # ints beyond 64 bits are never ScenarioNet data; their hashes collide at will
_LONG_OPS = frozenset({"LONG", "LONG1", "LONG4", "INT"})

# (module, name) pairs a ScenarioDescription pickle may name. Everything else is refused.
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    [("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "int", "float", "complex", "bool", "str", "bytes", "bytearray")]
    + [("collections", "defaultdict"), ("collections", "OrderedDict")]
    # Protocol <= 2 streams spell bytes objects (numpy array buffers) as _codecs.encode(str, enc).
    + [("_codecs", "encode")]
    + [("numpy", "ndarray"), ("numpy", "dtype")]
    + [
        (f"{core}.{sub}", name)
        for core in ("numpy.core", "numpy._core")
        for sub, name in (("multiarray", "_reconstruct"), ("multiarray", "scalar"), ("numeric", "_frombuffer"))
    ]
)


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that resolves only :data:`ALLOWED_GLOBALS`.

    ``path`` is only used to name the file in the error message.
    """

    def __init__(self, file: io.BufferedIOBase, path: str | Path = "<stream>") -> None:
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str) -> Any:
        # Protocol <= 2 streams use Python 2 names (``__builtin__.long``); judge the Python 3
        # name that the base class would resolve them to.
        py3 = _compat_pickle.NAME_MAPPING.get((module, name))
        if py3 is None:
            py3 = (_compat_pickle.IMPORT_MAPPING.get(module, module), name)
        if py3 not in ALLOWED_GLOBALS:
            raise DataError(self._path, "pickle global", "one of the allowed types", f"{module}.{name}")
        if py3 == ("_codecs", "encode"):
            return self._latin1_encode
        guarded = self._GUARDS.get(py3)
        if guarded is not None:
            return getattr(self, guarded)
        if py3[1] == "_reconstruct":
            return self._reconstruct
        if py3[1] == "scalar":
            return self._scalar
        return super().find_class(module, name)

    _GUARDS = {
        ("builtins", "bytes"): "_bytes",
        ("builtins", "bytearray"): "_bytearray",
        ("builtins", "int"): "_int",
        ("builtins", "complex"): "_complex",
        ("numpy", "ndarray"): "_ndarray",
    }

    def _refuse(self, what: str, got: Any) -> DataError:
        return DataError(self._path, "pickle", what, got)

    def _sized(self, kind: type, args: tuple) -> Any:
        if args and isinstance(args[0], int):  # bytes(n) / bytearray(n): n zero bytes, never how data is written
            raise self._refuse(f"{kind.__name__} from data, not a size", f"{kind.__name__}({str(args[0])[:20]})")
        return kind(*args)

    def _bytes(self, *args: Any) -> bytes:
        return self._sized(bytes, args)

    def _bytearray(self, *args: Any) -> bytearray:
        return self._sized(bytearray, args)

    def _int(self, *args: Any) -> int:
        if args and isinstance(args[0], (str, bytes, bytearray)) and len(args[0]) > 40:
            raise self._refuse("integers within 64 bits", f"a {len(args[0])}-character integer")
        v = int(*args)
        if not -_INT_LIMIT <= v < _INT_LIMIT:
            raise self._refuse("integers within 64 bits", "a larger one")
        return v

    def _complex(self, *args: Any) -> complex:
        raise self._refuse("no complex numbers (not ScenarioNet data; their hashes collide at will)", "complex")

    def _ndarray(self, *args: Any) -> Any:
        # numpy's own reduce passes the class to _reconstruct; a stream that calls it chooses shape,
        # buffer and strides (16 bytes posing as a million frames)
        raise self._refuse("numpy arrays as numpy pickles them", "a direct numpy.ndarray(...) call")

    def _reconstruct(self, subtype: Any, shape: Any, dtype: Any) -> Any:
        if (
            getattr(subtype, "__func__", None) is not SafeUnpickler._ndarray
            or not isinstance(shape, tuple)
            or len(shape) > 32
            or not all(type(x) is int and 0 <= x <= 1 for x in shape)
        ):
            raise self._refuse("numpy's array reconstruction as numpy writes it", f"_reconstruct(..., {str(shape)[:30]})")
        return _RECONSTRUCT(np.ndarray, shape, dtype)

    def _scalar(self, dtype: Any, *args: Any) -> Any:
        if isinstance(dtype, np.dtype) and dtype.kind == "c":
            raise self._refuse("no complex numbers (not ScenarioNet data; their hashes collide at will)", f"a {dtype} scalar")
        return _SCALAR(dtype, *args)

    def _latin1_encode(self, obj: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
        # Protocol-2 bytes are written as encode(text, "latin1"); any other codec (zlib, hex,
        # rot13, ...) would only serve to smuggle transformed data past the reader.
        if not isinstance(obj, str) or str(encoding).lower().replace("-", "") not in ("latin1", "iso88591"):
            raise DataError(
                self._path, "pickle _codecs.encode", "text encoded as latin1 (protocol-2 bytes)", f"encoding {str(encoding)[:20]!r}"
            )
        return obj.encode("latin1", errors)

    def persistent_load(self, pid: Any) -> Any:
        raise DataError(self._path, "pickle persistent id", "no persistent references", repr(pid)[:60])


def _prescan(data: bytes, path: str | Path) -> None:
    """Walk the opcodes without building anything: every counted length must be present in the
    stream and every integer literal within 64 bits."""
    try:
        for op, arg, _pos in pickletools.genops(io.BytesIO(data)):
            if op.name in _LONG_OPS and isinstance(arg, int) and not -_INT_LIMIT <= arg < _INT_LIMIT:
                raise DataError(path, "pickle", "integers within 64 bits (larger ones are no ScenarioNet data)", f"{op.name} literal")
    except DataError:
        raise
    except (ValueError, EOFError, OverflowError, MemoryError, IndexError, UnicodeDecodeError) as exc:  # lengths beyond the data
        raise DataError(path, "pickle stream", "a complete, well-formed pickle", f"{type(exc).__name__}: {str(exc)[:80]}") from None


def _check_arrays(obj: Any, path: str | Path) -> None:
    """Every array in the loaded object is contiguous, has a non-zero itemsize (or no elements)
    and at most MAX_ARRAY_ELEMENTS elements; all arrays and containers together at most
    MAX_TOTAL_ITEMS items. Iterative, each object visited once (streams can share and nest)."""
    stack, seen, total = [obj], set(), 0
    while stack:
        x = stack.pop()
        if id(x) in seen:
            continue
        seen.add(id(x))
        if isinstance(x, np.ndarray):
            n = x.size
            if n > MAX_ARRAY_ELEMENTS:
                raise DataError(path, "pickle array", f"at most {MAX_ARRAY_ELEMENTS} elements", f"shape {x.shape}")
            if n and (x.dtype.itemsize == 0 or not (x.flags.c_contiguous or x.flags.f_contiguous)):
                raise DataError(path, "pickle array", "a contiguous array of sized elements", f"strides {x.strides}, {x.dtype}")
            total += n
            if x.dtype.hasobject:
                stack.extend(x.ravel().tolist())
        elif isinstance(x, dict):
            total += len(x)
            stack.extend(x.keys())
            stack.extend(x.values())
        elif isinstance(x, (list, tuple, set, frozenset)):
            total += len(x)
            stack.extend(x)
        if total > MAX_TOTAL_ITEMS:
            raise DataError(path, "pickle", f"at most {MAX_TOTAL_ITEMS} array elements and items", "more")


def safe_load(path: str | Path) -> Any:
    """Load a pickle file with :class:`SafeUnpickler`.

    Raises :class:`DataError` naming the file for a missing file, one that is not a regular file
    (a FIFO, a device) or larger than MAX_PICKLE_BYTES, a refused global or a truncated/corrupt
    stream.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(path, "file", "an existing pickle file", "missing")
    return safe_loads(read_bytes(path, lambda expected, got: DataError(path, "file", expected, got), MAX_PICKLE_BYTES), path)


def safe_loads(data: bytes, path: str | Path = "<bytes>") -> Any:
    """Like :func:`safe_load` for an in-memory byte string."""
    if len(data) > MAX_PICKLE_BYTES:
        raise DataError(path, "pickle", f"at most {MAX_PICKLE_BYTES} bytes", len(data))
    _prescan(data, path)
    try:
        obj = SafeUnpickler(io.BytesIO(data), path).load()
    except DataError:
        raise
    # MemoryError/OverflowError: a corrupt length field claims more bytes than exist or fit.
    # SystemError: numpy/CPython internals tripping over an inconsistent stream.
    except (
        EOFError,
        pickle.UnpicklingError,
        ValueError,
        TypeError,
        LookupError,
        AttributeError,
        MemoryError,
        OverflowError,
        SystemError,
    ) as exc:
        raise DataError(path, "pickle stream", "a complete, well-formed pickle", f"{type(exc).__name__}: {str(exc)[:80]}") from None
    _check_arrays(obj, path)
    return obj


def _numpy_global(name: str) -> Any:
    for core in ("numpy._core.multiarray", "numpy.core.multiarray"):
        try:
            return getattr(__import__(core, fromlist=[name]), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(name)


_RECONSTRUCT = _numpy_global("_reconstruct")
_SCALAR = _numpy_global("scalar")
