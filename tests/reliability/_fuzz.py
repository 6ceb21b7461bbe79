"""Hypothesis profiles of the reliability suite and the strategies several fuzz files share.

``HYPOTHESIS_PROFILE=ci`` (default): a bounded, derandomised number of examples per target, so
the whole reliability suite runs within a few minutes on a 2-core machine and a failure
reproduces on every run. ``HYPOTHESIS_PROFILE=deep``: 40x more examples, randomised, for local
campaigns. The profiles apply only to the tests decorated with :func:`fuzz` (the rest of the
project's Hypothesis tests keep their own settings).
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
_COMMON = dict(
    deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
)
# Shared CPUs make per-example timing meaningless: no deadline. CI keeps no example database so a
# test run writes nothing into the working tree.
settings.register_profile("ci", max_examples=30, derandomize=True, database=None, **_COMMON)
settings.register_profile("deep", max_examples=1200, **_COMMON)
_BASE = settings.get_profile("deep" if PROFILE == "deep" else "ci")


def fuzz(scale: float = 1.0) -> settings:
    """Settings of one fuzz target: the profile's example budget times ``scale`` (>= 5)."""
    return settings(_BASE, max_examples=max(5, int(_BASE.max_examples * scale)))


# Coordinates a log can hold: ordinary values, exact zeros and UTM-sized offsets.
coord = st.one_of(
    st.floats(-60.0, 60.0, allow_nan=False, allow_infinity=False),
    st.sampled_from([0.0, -0.0, 1e-12, 30.0, -15.0]),
    st.floats(-1e7, 1e7, allow_nan=False, allow_infinity=False),
)
bad_float = st.sampled_from([float("nan"), float("inf"), -float("inf")])


@st.composite
def polylines(draw, min_points: int = 1, max_points: int = 8, scale: float = 40.0) -> np.ndarray:
    """Polylines ``[N, 2]`` with adversarial shapes: single points, duplicates, zero length,
    zig-zags that cross themselves, huge offsets."""
    kind = draw(st.sampled_from(["random", "duplicate", "zero", "straight", "huge"]))
    n = draw(st.integers(min_points, max_points))
    if kind == "zero":
        p = np.full((n, 2), draw(st.floats(-scale, scale)))
    elif kind == "straight":
        x0, y0 = draw(st.floats(-scale, scale)), draw(st.floats(-scale, scale))
        p = np.stack([np.linspace(x0, -x0, n), np.full(n, y0)], 1)
    else:
        flat = draw(st.lists(st.floats(-scale, scale, allow_nan=False), min_size=2 * n, max_size=2 * n))
        p = np.asarray(flat, dtype=np.float64).reshape(n, 2)
        if kind == "duplicate":
            p = np.repeat(p, 2, axis=0)
        if kind == "huge":
            p = p + draw(st.sampled_from([1e6, -3e6, 5e7]))
    return p


@st.composite
def polygon_rings(draw, scale: float = 40.0) -> np.ndarray:
    """Rings ``[N, 2]`` (first point not repeated): convex, bow-tie (self-intersecting),
    zero-area (collinear or all one point), and duplicates."""
    kind = draw(st.sampled_from(["box", "bowtie", "collinear", "point", "random"]))
    cx, cy = draw(st.floats(-scale, scale)), draw(st.floats(-scale, scale))
    r = draw(st.floats(0.5, scale))
    if kind == "box":
        return np.array([[cx - r, cy - r], [cx + r, cy - r], [cx + r, cy + r], [cx - r, cy + r]])
    if kind == "bowtie":
        return np.array([[cx - r, cy - r], [cx + r, cy + r], [cx + r, cy - r], [cx - r, cy + r]])
    if kind == "collinear":
        return np.array([[cx, cy], [cx + r, cy], [cx + 2 * r, cy]])
    if kind == "point":
        return np.array([[cx, cy]] * 4)
    return draw(polylines(min_points=3, max_points=8, scale=scale))
