"""uncad's planning metrics against 400 cases run through the published reference code.

The cases are in the nuScenes lidar frame (x right, y forward); they are converted into the
uncad ego frame exactly as a user would (``uncad.geometry.lidar_to_ego``) and must reproduce
every per-step value (see tests/data/planning_metrics_reference.README.md).
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from uncad.geometry import lidar_to_ego, lidar_yaw_to_ego
from uncad.metrics.planning import (
    PlanningMetricConfig,
    PlanningTargets,
    collision_box,
    collision_grid,
    drivable_conflict,
    l2_error,
)
from uncad.metrics.results import aggregate
from uncad.scene import AgentClass

DATA = Path(__file__).parent / "data" / "planning_metrics_reference.json.gz"
CLASSES = {"vehicle": AgentClass.VEHICLE, "pedestrian": AgentClass.PEDESTRIAN, "barrier": AgentClass.OTHER}


def load_cases():
    with gzip.open(DATA, "rt") as f:
        doc = json.load(f)
    return doc["cases"]


def cases_to_ego(cases):
    """(plans [N, 6, 2], PlanningTargets) in the ego frame from the lidar-frame cases."""
    n, t = len(cases), 6
    k = max(1, max(len(c["agents"]) for c in cases))
    boxes = np.zeros((n, t, k, 5))
    cls = np.zeros((n, t, k), np.int64)
    mask = np.zeros((n, t, k), bool)
    gt, plan, drivable = np.zeros((n, t, 2)), np.zeros((n, t, 2)), []
    for i, c in enumerate(cases):
        gt[i] = lidar_to_ego(np.array(c["ego_gt"]))
        plan[i] = lidar_to_ego(np.array(c["ego_pred"]))
        for j, a in enumerate(c["agents"]):
            boxes[i, :, j, :2] = lidar_to_ego(np.array(a["future"]))
            boxes[i, :, j, 2] = lidar_yaw_to_ego(a["yaw"])
            boxes[i, :, j, 3:] = a["length"], a["width"]
            cls[i, :, j] = CLASSES[a["cls"]]
            mask[i, :, j] = True
        drivable.append(shapely.transform(shapely.from_wkt(c["drivable_wkt"]), lidar_to_ego))
    targets = PlanningTargets(
        gt, np.ones((n, t), bool), boxes, cls, mask, np.ones(n, bool), tuple(drivable), tuple(str(c["id"]) for c in cases)
    )
    return plan, targets


@pytest.fixture(scope="module")
def reference():
    cases = load_cases()
    plan, targets = cases_to_ego(cases)
    ref = {key: np.array([c["reference"][key] for c in cases]) for key in cases[0]["reference"]}
    return plan, targets, ref


def _assert_steps_equal(got: np.ndarray, want: np.ndarray, what: str) -> None:
    bad = np.argwhere(got != want)
    assert not len(bad), f"{what}: {len(bad)} steps differ, first (case, step) {bad[:5].tolist()}"


def test_there_are_400_cases_with_positives(reference):
    _, targets, ref = reference
    assert targets.num_samples == 400
    for key in ("collision_grid_vad_per_step", "collision_box_sparsedrive_per_step", "dacr_uncad_axis_aligned_per_step"):
        assert ref[key].sum() > 100, key  # the suite exercises positives, not only zeros


def test_l2_matches_uniad_per_step_and_vad_cumulative(reference):
    plan, targets, ref = reference
    res = l2_error(plan, targets)
    np.testing.assert_allclose(res.value, ref["l2_per_step_uniad"], atol=1e-5)  # reference ran in float32
    per_case = np.array([[aggregate(_one(res, i), "stp3").columns[c] for c in ("1s", "2s", "3s")] for i in range(400)])
    np.testing.assert_allclose(per_case, ref["l2_stp3_vad_1s_2s_3s"], atol=1e-5)


def _one(res, i):
    from uncad.metrics.results import MetricResult

    return MetricResult(res.name, res.value[i : i + 1], res.valid[i : i + 1], res.sample_valid[i : i + 1], res.complete[i : i + 1])


def test_grid_collision_matches_vad(reference):
    plan, targets, ref = reference
    _assert_steps_equal(collision_grid(plan, targets).value, ref["collision_grid_vad_per_step"], "VAD grid")


def test_grid_collision_matches_uniad_vehicle_only(reference):
    plan, targets, ref = reference
    res = collision_grid(plan, targets, variant="uniad")
    _assert_steps_equal(res.value, ref["collision_grid_uniad_vehicle_only_per_step"], "UniAD grid")


def test_box_collision_matches_sparsedrive(reference):
    plan, targets, ref = reference
    res = collision_box(plan, targets)
    _assert_steps_equal(res.value, ref["collision_box_sparsedrive_per_step"], "SparseDrive box")
    # The GT test differs only where the GT ego stands still (the lidar-frame atan2(0, 0) quirk);
    # the compatibility option reproduces SparseDrive there too.
    default_gt = res.extra["gt_collision"].astype(float)
    assert 0 < (default_gt != ref["gt_collision_box_sparsedrive_per_step"]).sum() <= 4
    compat = collision_box(plan, targets, PlanningMetricConfig(box_lidar_zero_motion=True))
    _assert_steps_equal(compat.extra["gt_collision"].astype(float), ref["gt_collision_box_sparsedrive_per_step"], "SparseDrive GT box")
    _assert_steps_equal(compat.value, ref["collision_box_sparsedrive_per_step"], "SparseDrive box (compat)")


def test_dacr_matches_uncad_axis_aligned(reference):
    plan, targets, ref = reference
    _assert_steps_equal(drivable_conflict(plan, targets).value, ref["dacr_uncad_axis_aligned_per_step"], "UncAD DACR")
