"""Exact, vectorised cell-membership tests for polygons filled the way ST-P3/VAD fill them.

The ST-P3/VAD collision grid paints every obstacle with OpenCV's ``fillPoly`` (8-connected,
integer vertices). Building a 200 x 200 raster per sample and step and then looking up ~32 ego
cells wastes almost all of the work, so this module answers the question directly: *would
fillPoly have painted cell (row, col)?* It evaluates the two parts of OpenCV's scan conversion in
integer arithmetic:

1. the outline: each edge drawn as an 8-connected Bresenham line (endpoints swapped so the line
   runs left to right, the minor coordinate steps when the error term turns negative), and
2. the interior: for each scanline ``y``, edges with ``y0 <= y < y1`` hold an x position in 16.16
   fixed point (``x0 << 16`` plus ``(y - y0)`` increments of ``trunc((x1 - x0 << 16) / (y1 - y0))``);
   after sorting, consecutive pairs of edges bound a span ``[x_left >> 16, x_right >> 16]``.

The result is tested cell by cell against ``cv2.fillPoly`` in ``tests/test_metrics_raster.py``.
Only the image border is not modelled (OpenCV clips outline segments that leave the image, which
can move an outline pixel near the border); callers keep their cells inside the image.
"""

from __future__ import annotations

import numpy as np

_SHIFT = 16  # OpenCV's XY_SHIFT: fixed-point fraction bits of polygon edge x positions
_INACTIVE = np.int64(1) << 60  # sentinel x for edges that do not cross a scanline


def _trunc_div(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Integer division rounding toward zero (C semantics); ``b`` must be non-zero."""
    q = np.abs(a) // np.abs(b)
    return np.where((a < 0) ^ (b < 0), -q, q)


def _on_lines(x1, y1, x2, y2, col, row) -> np.ndarray:
    """Whether (col, row) lies on the 8-connected line between integer endpoints.

    Endpoints broadcast against the cells; all int64. Lines run left to right (OpenCV swaps
    the endpoints when ``x2 < x1``), so the pixel set does not depend on the edge direction.
    """
    swap = x2 < x1
    xa, ya = np.where(swap, x2, x1), np.where(swap, y2, y1)
    xb, yb = np.where(swap, x1, x2), np.where(swap, y1, y2)
    dx = xb - xa  # >= 0
    dy = yb - ya
    sy = np.where(dy < 0, -1, 1)
    ady = np.abs(dy)
    steep = ady > dx
    major = np.where(steep, ady, dx)
    minor = np.where(steep, dx, ady)
    # Position along the major axis and the observed minor offset of the cell.
    j = np.where(steep, (row - ya) * sy, col - xa)
    off = np.where(steep, col - xa, (row - ya) * sy)
    # Minor offset after j major steps: ceil((2 j minor - major) / (2 major)); ties round down,
    # which is what the error-term update err = major - 2 minor (step when err < 0) produces.
    denom = np.maximum(2 * major, 1)
    expected = -((major - 2 * j * minor) // denom)
    return (j >= 0) & (j <= major) & (off == expected)


def cells_filled(vertices: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Whether ``cv2.fillPoly(img, [poly], 1)`` (lineType 8, shift 0) paints each cell.

    vertices: ``[..., V, 2]`` int64 polygon vertices as OpenCV points ``(col, row)``
    cells:    ``[..., P, 2]`` int64 cells ``(row, col)``; leading dims broadcast with vertices'
    returns:  ``[..., P]`` bool
    """
    v = np.asarray(vertices, dtype=np.int64)
    c = np.asarray(cells, dtype=np.int64)
    row, col = c[..., :, None, 0], c[..., :, None, 1]  # [..., P, 1]
    x2, y2 = v[..., None, :, 0], v[..., None, :, 1]  # [..., 1, V] edge end points
    prev = np.roll(v, 1, axis=-2)
    x1, y1 = prev[..., None, :, 0], prev[..., None, :, 1]  # edge start points
    outline = _on_lines(x1, y1, x2, y2, col, row).any(-1)

    # Interior spans: x of every non-horizontal edge on the cell's scanline.
    top_first = y1 < y2
    ytop, ybot = np.where(top_first, y1, y2), np.where(top_first, y2, y1)
    xtop = np.where(top_first, x1, x2)
    horizontal = y1 == y2
    step = _trunc_div((x2 - x1) << _SHIFT, np.where(horizontal, 1, y2 - y1))
    active = ~horizontal & (ytop <= row) & (row < ybot)
    xs = np.where(active, (xtop << _SHIFT) + (row - ytop) * step, _INACTIVE)
    xs = np.sort(xs, axis=-1)  # [..., P, V]
    inside = np.zeros(outline.shape, dtype=bool)
    for k in range(0, xs.shape[-1] - 1, 2):  # V/2 span pairs (2 for boxes); inactive pairs never match
        left = (xs[..., k] + (1 << _SHIFT) - 1) >> _SHIFT  # span starts at the ceiling of the left edge
        right = xs[..., k + 1] >> _SHIFT  # and ends at the floor of the right edge
        inside |= (xs[..., k + 1] < _INACTIVE) & (left <= col[..., 0]) & (col[..., 0] <= right)
    return outline | inside
