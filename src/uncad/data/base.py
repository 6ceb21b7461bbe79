"""The common importer interface and the registry that picks an importer for a path.

Each source has one module (``uncad.data.av2``, ``uncad.data.scenarionet``, the project's own
format in ``uncad.data.real``) exposing an object that satisfies :class:`Importer`. Importers turn
one raw log into one :class:`~uncad.scene.Scene` in the world frame at the source's native
rate; everything downstream (sample builder, metrics) sees only ``Scene``.

Shared helpers for importers live here too: finite-difference velocities over masked tracks
and map-element construction checks.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import DataError
from ..safe_io import MAX_JSON_BYTES, read_text
from ..scene import MapClass, MapElement, Scene

# Importer modules, tried in this order by :func:`importer_for`. Each exposes ``IMPORTER``.
IMPORTER_MODULES = ("uncad.data.real", "uncad.data.av2", "uncad.data.scenarionet")
IGNORE_MARKER = ".uncad-ignore"


@runtime_checkable
class Importer(Protocol):
    """A reader of one raw data source.

    ``name``                 short source name, e.g. ``"av2"``
    ``can_read(path)``       True when ``path`` is one log of this source (cheap: names only)
    ``discover(root)``       every readable log under ``root``, sorted
    ``load(path)``           the log as a :class:`Scene` (raises :class:`DataError` on bad input)
    """

    name: str

    def can_read(self, path: Path) -> bool: ...

    def discover(self, root: Path) -> list[Path]: ...

    def load(self, path: Path) -> Scene: ...


def importers() -> list[Importer]:
    """All registered importers (modules are imported lazily, on first use)."""
    return [importlib.import_module(m).IMPORTER for m in IMPORTER_MODULES]


def importer_for(path: str | Path) -> Importer:
    """The importer that reads ``path`` (an AV2 log folder, a ScenarioNet ``.pkl``, a project
    scene ``.npz``/``.json``). Raises :class:`DataError` when none does."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "path", "an existing log folder or file", "missing")
    for imp in importers():
        if imp.can_read(path):
            return imp
    names = ", ".join(i.name for i in importers())
    raise DataError(path, "format", f"a log one of the importers reads ({names})", "unrecognised")


def load_scene(path: str | Path) -> Scene:
    """Import one log with the importer :func:`importer_for` picks."""
    return importer_for(path).load(Path(path))


def discover(root: str | Path) -> list[Path]:
    """Every log under ``root`` that some importer reads, sorted and without duplicates.

    Folders that hold an :data:`IGNORE_MARKER` file (test fixtures such as the raw excerpts
    of ``data/real/raw_excerpt``, which repeat the first seconds of shipped logs) are skipped.
    """
    root = Path(root)
    found: set[Path] = set()
    for imp in importers():
        found.update(imp.discover(root))
    ignored = {m.parent for m in root.rglob(IGNORE_MARKER)} if root.is_dir() else set()
    return sorted(p for p in found if not any(d == p or d in p.parents for d in ignored))


def track_velocities(xy: np.ndarray, valid: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Velocities ``[A, T, 2]`` (m/s) of tracks by finite differences of their centres.

    xy ``[A, T, 2]`` metres, valid ``[A, T]`` bool, t ``[T]`` seconds. Central differences where
    both neighbours are valid, one-sided where only one is, zero for an isolated frame (a
    track seen once has no measurable motion). Invalid frames get zero.
    """
    a, n = valid.shape
    vel = np.zeros((a, n, 2))
    if n < 2 or a == 0:
        return vel
    dt = np.diff(t)  # [T-1]
    step_ok = valid[:, 1:] & valid[:, :-1]  # [A, T-1]
    step_v = np.where(step_ok[..., None], np.diff(xy, axis=1) / dt[None, :, None], 0.0)
    back_ok = np.concatenate([np.zeros((a, 1), bool), step_ok], 1)  # step into frame i is valid
    fwd_ok = np.concatenate([step_ok, np.zeros((a, 1), bool)], 1)  # step out of frame i is valid
    back_v = np.concatenate([np.zeros((a, 1, 2)), step_v], 1)
    fwd_v = np.concatenate([step_v, np.zeros((a, 1, 2))], 1)
    # Central difference over the two-step interval (the time-weighted mean of both steps).
    both = back_ok & fwd_ok
    central = np.zeros_like(vel)
    central[:, 1:-1] = (xy[:, 2:] - xy[:, :-2]) / (t[2:] - t[:-2])[None, :, None]
    vel = np.where(both[..., None], central, np.where(back_ok[..., None], back_v, np.where(fwd_ok[..., None], fwd_v, 0.0)))
    return np.where(valid[..., None], vel, 0.0)


def require_finite(path: str | Path, field: str, values: np.ndarray) -> np.ndarray:
    """``values`` as float64, or :class:`DataError` naming ``field`` when any is NaN/inf."""
    arr = np.asarray(values, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise DataError(path, field, "finite coordinates", f"{int((~np.isfinite(arr)).sum())} NaN/inf values")
    return arr


def outline_elements(area, prefix: str = "boundary") -> list[MapElement]:
    """Boundary map elements: every exterior and interior ring of a (Multi)Polygon, as closed
    outlines (first point not repeated). ``area`` may be None or empty (no elements)."""
    if area is None or area.is_empty:
        return []
    polys = list(area.geoms) if area.geom_type == "MultiPolygon" else [area]
    rings = [r for p in polys for r in (p.exterior, *p.interiors)]
    return [
        MapElement(MapClass.BOUNDARY, np.asarray(r.coords, dtype=np.float64)[:-1, :2], closed=True, element_id=f"{prefix}_{i}")
        for i, r in enumerate(rings)
        if len(r.coords) >= 4  # a valid ring has >= 3 distinct points plus the repeated first
    ]


# Scenes are 10 Hz (Scene.dt); each frame step may deviate this much (AV2 sweep jitter is ~1 ms).
FRAME_DT = 0.1
FRAME_DT_TOLERANCE = 0.3


def check_frame_times(path: Path, field: str, t: np.ndarray, dt: float = FRAME_DT) -> None:
    """Refuse frame times that are not ``dt`` apart: a log at another rate (ScenarioNet at
    2 Hz) or with dropped frames (AV2 with half its sweeps) would be read as 10 Hz, so "1 s of
    history" would span 5 s. uncad does not resample; the error says so."""
    steps = np.diff(np.asarray(t, dtype=np.float64))
    if not len(steps):
        return
    bad = np.abs(steps - dt) > FRAME_DT_TOLERANCE * dt
    if bad.any():
        raise DataError(
            path,
            field,
            f"frames {dt:g} s apart ({1 / dt:g} Hz; uncad reads logs at that rate and does not resample)",
            f"{int(bad.sum())} of {len(steps)} steps off, median {float(np.median(steps)):.3g} s, "
            f"range {float(steps.min()):.3g}..{float(steps.max()):.3g} s",
        )


def read_json(path: Path, missing: str):
    """Parse a JSON file; every failure is a one-line :class:`DataError` naming the file.

    ``missing`` says what was expected when the file does not exist (e.g. "an existing map JSON").
    A nesting bomb (``[[[[...]]]]``) exhausts the decoder's stack and is refused the same way.
    """
    if not Path(path).exists():
        raise DataError(path, "file", missing, "missing")
    # regular files of bounded size only: a FIFO would block, a link to /dev/zero read forever
    text = read_text(path, lambda expected, got: DataError(path, "file", expected, got), MAX_JSON_BYTES)
    try:
        return json.loads(text, parse_int=_bounded_int)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(path, "json", "valid JSON", str(exc)[:80]) from None
    except RecursionError:
        raise DataError(path, "json", "valid JSON of plausible nesting depth", "nesting too deep") from None
    except ValueError as exc:  # an integer literal beyond int64
        raise DataError(path, "json", "numbers within 64 bits", str(exc)[:60]) from None


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > 19:
        raise ValueError(f"integer {text[:20]}... out of range")
    return int(text)
