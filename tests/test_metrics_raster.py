"""The integer cell test must paint exactly the cells OpenCV's fillPoly paints."""

from __future__ import annotations

import cv2
import numpy as np

from uncad.metrics.raster import cells_filled

SIZE = 48
ROWS, COLS = np.mgrid[0:SIZE, 0:SIZE]
CELLS = np.stack([ROWS.ravel(), COLS.ravel()], -1)


def _cv2_fill(verts: np.ndarray) -> np.ndarray:
    img = np.zeros((SIZE, SIZE), np.uint8)
    cv2.fillPoly(img, [verts.astype(np.int32)], 1)
    return img.astype(bool)


def _rotated_boxes(rng, n):
    out = []
    for _ in range(n):
        cx, cy = rng.uniform(10, 38, 2)
        length, width, yaw = rng.uniform(0.5, 14), rng.uniform(0.5, 6), rng.uniform(-np.pi, np.pi)
        local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        out.append(np.round(local @ rot.T + [cx, cy]))
    return np.array(out, dtype=np.int64)


def test_rotated_boxes_match_fillpoly_cell_for_cell():
    rng = np.random.default_rng(0)
    polys = _rotated_boxes(rng, 300)
    got = cells_filled(polys, np.broadcast_to(CELLS, (len(polys),) + CELLS.shape))
    for p, g in zip(polys, got):
        np.testing.assert_array_equal(g.reshape(SIZE, SIZE), _cv2_fill(p), err_msg=str(p.tolist()))


def test_arbitrary_quads_lines_and_points_match_fillpoly():
    # Non-convex, self-intersecting, degenerate (collinear, repeated) vertices: all inside the image.
    rng = np.random.default_rng(1)
    polys = list(rng.integers(0, SIZE, (200, 4, 2)))
    polys += [
        np.array([[5, 5], [5, 5], [5, 5], [5, 5]]),
        np.array([[3, 4], [20, 4], [20, 4], [3, 4]]),
        np.array([[7, 2], [7, 30], [8, 30], [8, 2]]),
    ]
    polys = np.array(polys, dtype=np.int64)
    got = cells_filled(polys, np.broadcast_to(CELLS, (len(polys),) + CELLS.shape))
    for p, g in zip(polys, got):
        np.testing.assert_array_equal(g.reshape(SIZE, SIZE), _cv2_fill(p), err_msg=str(p.tolist()))


def test_only_requested_cells_are_answered():
    square = np.array([[10, 10], [14, 10], [14, 14], [10, 14]])  # (col, row)
    cells = np.array([[12, 12], [10, 10], [14, 14], [15, 12], [12, 9]])  # (row, col)
    np.testing.assert_array_equal(cells_filled(square, cells), [True, True, True, False, False])
