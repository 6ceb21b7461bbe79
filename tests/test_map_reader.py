"""The no-learning raster map reader (uncad.map_reader): hand-drawn rasters with known answers,
and the shipped real-val logs, where it is the reference a learned map head must beat."""

from __future__ import annotations

import cv2
import numpy as np

from uncad.map_reader import MapReaderConfig, read_map, thin
from uncad.scene import MapClass
from uncad.sim.perception import Channel, ego_to_raster


def _draw_line(raster, ch, a, b, value=1.0):
    (r0, c0), (r1, c1) = ego_to_raster(np.array([a, b]))
    cv2.line(raster[int(ch)], (int(round(c0)), int(round(r0))), (int(round(c1)), int(round(r1))), value, 1)


def test_thinning_keeps_a_one_pixel_line():
    m = np.zeros((20, 20), bool)
    m[8:11, 2:18] = True  # a 3-pixel-thick bar
    sk = thin(m)
    assert sk.sum() >= 12 and (sk.sum(0) <= 1).all()  # one pixel per column
    assert sk[9, 5:15].all()


def test_a_straight_divider_is_read_back_where_it_was_drawn():
    raster = np.zeros((8, 120, 60), np.float32)
    _draw_line(raster, Channel.DIVIDER, (-20.0, 3.0), (20.0, 3.0), 0.8)
    pts, scores = read_map(raster)
    best = int(scores[:, int(MapClass.DIVIDER)].argmax())
    line = pts[best]
    assert scores[best, int(MapClass.DIVIDER)] > 0.5 and scores[best, int(MapClass.BOUNDARY)] == 0
    assert np.abs(line[:, 1] - 3.0).max() < 0.5  # on the drawn line
    assert abs(np.ptp(line[:, 0]) - 40.0) < 1.5  # and as long
    assert (scores[:, int(MapClass.BOUNDARY)] == 0).all()


def test_a_crossing_blob_becomes_a_closed_ring():
    raster = np.zeros((8, 120, 60), np.float32)
    raster[int(Channel.PED_CROSSING), 30:40, 10:50] = 1.0
    pts, scores = read_map(raster)
    k = int(scores[:, int(MapClass.PED_CROSSING)].argmax())
    assert scores[k, int(MapClass.PED_CROSSING)] > 0.5
    assert np.allclose(pts[k, 0], pts[k, -1])  # closed as the GT outlines are


def test_clutter_below_the_minimum_length_is_dropped():
    raster = np.zeros((8, 120, 60), np.float32)
    raster[int(Channel.BOUNDARY), 50, 30] = 1.0  # one 0.5 m speck
    _, scores = read_map(raster, MapReaderConfig(min_length_m=2.0))
    assert (scores == 0).all()


def test_on_real_val_it_reads_most_dividers():
    from uncad.data.sources import load_data
    from uncad.map_reader import read_maps
    from uncad.metrics.map import map_ap

    s = load_data("real-val", limit=20)
    pts, sc = read_maps([x.inputs.raster for x in s])
    r = map_ap(pts, sc, [x.targets.map_points for x in s], [x.targets.map_cls for x in s]).to_dict()
    # Measured on all 105 real-val samples: divider AP 0.47, mAP 0.18 (occlusion hides most boundaries).
    assert r["ap_class"]["divider"] > 0.25
    assert r["mean_ap"] > 0.08
