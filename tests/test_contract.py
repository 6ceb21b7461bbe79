"""The Scene/Sample contract: validation, frame transforms, the command rule, collate."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from uncad import geometry as g
from uncad.batch import collate, require_inputs
from uncad.errors import ContractError
from uncad.scene import Command, Inputs, Sample, SampleMeta, Targets, command_from_future

finite = st.floats(-1e4, 1e4, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(x=finite, y=finite, yaw=st.floats(-10, 10), px=finite, py=finite)
def test_world_local_round_trip(x, y, yaw, px, py):
    p = np.array([[px, py]])
    local = g.world_to_local(p, np.array([x, y]), yaw)
    back = g.local_to_world(local, np.array([x, y]), yaw)
    np.testing.assert_allclose(back, p, atol=1e-6 * (1 + abs(px) + abs(py) + abs(x) + abs(y)))


@settings(max_examples=100, deadline=None)
@given(px=finite, py=finite, yaw=st.floats(-3, 3))
def test_ego_lidar_round_trip(px, py, yaw):
    p = np.array([px, py])
    np.testing.assert_allclose(g.lidar_to_ego(g.ego_to_lidar(p)), p)
    assert abs(g.wrap_angle(g.lidar_yaw_to_ego(g.ego_yaw_to_lidar(yaw)) - yaw)) < 1e-9
    # ego forward (+x) is lidar +y; ego left (+y) is lidar -x
    np.testing.assert_allclose(g.ego_to_lidar(np.array([1.0, 0.0])), [0.0, 1.0])
    np.testing.assert_allclose(g.ego_to_lidar(np.array([0.0, 1.0])), [-1.0, 0.0])


def test_local_frame_puts_pose_at_origin_facing_x():
    pose_xy, yaw = np.array([10.0, 5.0]), np.pi / 2
    ahead = g.local_to_world(np.array([3.0, 0.0]), pose_xy, yaw)
    np.testing.assert_allclose(ahead, [10.0, 8.0], atol=1e-12)


def test_box_corners_axis_aligned():
    c = g.box_corners(1.0, 2.0, 0.0, 4.0, 2.0)
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]])


def test_resample_polyline_even_spacing():
    p = g.resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 21)
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    np.testing.assert_allclose(d, 1.0, atol=1e-9)
    assert np.allclose(p[0], [0, 0]) and np.allclose(p[-1], [10, 10])


@pytest.mark.parametrize(
    "last, expected",
    [((10.0, -2.0), Command.RIGHT), ((10.0, -1.99), Command.STRAIGHT), ((10.0, 2.0), Command.LEFT), ((10.0, 0.0), Command.STRAIGHT)],
)
def test_command_rule(last, expected):
    fut = np.array([[1.0, 0.0], [2.0, 0.0], list(last)])
    assert command_from_future(fut, np.ones(3, bool)) == expected


def test_command_uses_last_valid_position():
    fut = np.array([[5.0, 5.0], [6.0, 6.0], [7.0, 0.0]])
    assert command_from_future(fut, np.array([True, True, False])) == Command.LEFT


def _targets(a=2, m=3, k=4):
    tf = 6
    return Targets(
        ego_future=np.zeros((tf, 2), np.float32),
        ego_future_yaw=np.zeros(tf, np.float32),
        ego_future_mask=np.ones(tf, bool),
        agent_boxes=np.zeros((a, 5), np.float32),
        agent_cls=np.zeros(a, np.int64),
        agent_vel=np.zeros((a, 2), np.float32),
        agent_future=np.zeros((a, tf, 2), np.float32),
        agent_future_mask=np.ones((a, tf), bool),
        map_points=np.zeros((m, 20, 2), np.float32),
        map_cls=np.zeros(m, np.int64),
        drivable=None,
        gt_conflict=np.zeros(tf, bool),
        obstacle_boxes=np.zeros((tf, k, 5), np.float32),
        obstacle_cls=np.zeros((tf, k), np.int64),
        obstacle_mask=np.ones((tf, k), bool),
        complete=True,
    )


def _sample(a, m, k, i=0):
    inp = Inputs(raster=np.zeros((8, 120, 60), np.float32), ego_history=np.zeros((2, 2), np.float32), command=2)
    return Sample(inp, _targets(a, m, k), SampleMeta(f"s{i}", "scene", "test", 0, 0.0))


def test_validation_names_field():
    with pytest.raises(ContractError, match=r"Inputs.ego_history"):
        Inputs(raster=np.zeros((8, 4, 4), np.float32), ego_history=np.array([[np.nan, 0.0]], np.float32), command=0)
    with pytest.raises(ContractError, match=r"Inputs.command"):
        Inputs(raster=np.zeros((8, 4, 4), np.float32), ego_history=np.zeros((2, 2), np.float32), command=5)


def test_collate_pads_with_masks():
    inputs, targets = collate([_sample(1, 3, 2, 0), _sample(4, 0, 5, 1)])
    assert inputs.raster.shape == (2, 8, 120, 60)
    assert targets.agent_boxes.shape == (2, 4, 5) and targets.agent_mask.tolist() == [[1, 0, 0, 0], [1, 1, 1, 1]]
    assert targets.map_mask.sum().item() == 3
    assert targets.obstacle_boxes.shape == (2, 6, 5, 5) and targets.obstacle_mask[0].sum().item() == 12


def test_models_refuse_ground_truth():
    inputs, targets = collate([_sample(1, 1, 1)])
    assert require_inputs(inputs, "m") is inputs
    with pytest.raises(TypeError, match="InputBatch"):
        require_inputs(targets, "m")
