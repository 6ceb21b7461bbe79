"""An allow-list unpickler for dataset pickles (ScenarioNet ``ScenarioDescription`` files).

Unpickling resolves every global a stream names (``GLOBAL``/``STACK_GLOBAL``/``INST``/``OBJ``)
through :meth:`pickle.Unpickler.find_class` before it can call it. Refusing unknown globals
there means a crafted file fails on its first foreign name, before any of its code runs,
including payloads nested inside the arguments of a numpy array reconstruction.

Allowed: builtin containers and scalars, ``collections.defaultdict``/``OrderedDict``,
``_codecs.encode`` (how protocol-2 pickles write bytes) and the
numpy pieces that rebuild arrays, dtypes and scalars (under both the ``numpy.core`` and the
numpy >= 2 ``numpy._core`` module names).
"""

from __future__ import annotations

import _compat_pickle
import io
import pickle
from pathlib import Path
from typing import Any

from ..errors import DataError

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
        return super().find_class(module, name)

    def _latin1_encode(self, obj: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
        # Protocol-2 bytes are written as encode(text, "latin1"); any other codec (zlib, hex,
        # rot13, ...) would only serve to smuggle transformed data past the reader.
        if not isinstance(obj, str) or str(encoding).lower().replace("-", "") not in ("latin1", "iso88591"):
            raise DataError(self._path, "pickle _codecs.encode", "text encoded as latin1 (protocol-2 bytes)", f"encoding {str(encoding)[:20]!r}")
        return obj.encode("latin1", errors)

    def persistent_load(self, pid: Any) -> Any:
        raise DataError(self._path, "pickle persistent id", "no persistent references", repr(pid)[:60])


def safe_load(path: str | Path) -> Any:
    """Load a pickle file with :class:`SafeUnpickler`.

    Raises :class:`DataError` naming the file for a missing file, a refused global or a
    truncated/corrupt stream.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "file", "an existing pickle file", "missing")
    return safe_loads(path.read_bytes(), path)


def safe_loads(data: bytes, path: str | Path = "<bytes>") -> Any:
    """Like :func:`safe_load` for an in-memory byte string."""
    try:
        return SafeUnpickler(io.BytesIO(data), path).load()
    except DataError:
        raise
    # MemoryError/OverflowError: a corrupt length field claims more bytes than exist or fit.
    # SystemError: numpy/CPython internals tripping over an inconsistent stream.
    except (EOFError, pickle.UnpicklingError, ValueError, TypeError, LookupError, AttributeError, MemoryError, OverflowError, SystemError) as exc:
        raise DataError(path, "pickle stream", "a complete, well-formed pickle", f"{type(exc).__name__}: {str(exc)[:80]}") from None
