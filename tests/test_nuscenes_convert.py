"""nuScenes converter: the miniature dataset of fixtures/mini_nuscenes.py through the real devkit classes.

Every expected value is worked out by hand from the fixture's design (see its docstring), not
recomputed with the library's own transforms.
"""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
import shapely

pytest.importorskip("nuscenes", reason="optional nuscenes-devkit not installed (README: nuScenes with cameras)")

from fixtures import mini_nuscenes as mini  # noqa: E402

from uncad.cli import main  # noqa: E402
from uncad.data import nuscenes as nu  # noqa: E402
from uncad.errors import ConfigError  # noqa: E402

try:
    nu.import_devkit()  # under rc_context: the devkit's global matplotlib style stays out of other tests
except ConfigError as exc:  # installed but not importable (a missing dependency of the extra)
    pytest.skip(str(exc), allow_module_level=True)
from uncad.data.dataset import make_loader  # noqa: E402
from uncad.data.real import load_project_scene  # noqa: E402
from uncad.data.sources import load_camera_samples  # noqa: E402
from uncad.errors import DataError  # noqa: E402
from uncad.scene import AgentClass, Command, MapClass  # noqa: E402

T = np.arange(1, 7)  # future steps 0.5 ... 3.0 s


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = mini.write_mini_nuscenes(tmp_path_factory.mktemp("nusc"))
    out = root / "converted"
    summary = nu.convert_nuscenes(root, mini.VERSION, out, workers=1)
    return root, out, summary, nu.load_converted(out)


def _sample(conv, sample_id):
    ids = [s.meta.sample_id for s in conv.samples]
    i = ids.index(sample_id)
    return conv.samples[i], conv.cameras[i]


def test_summary_counts_scenes_samples_and_skipped_keyframes(converted):
    _, out, summary, conv = converted
    # 12 + 10 keyframes; the first 2 of each lack 1 s of history, the last has no future.
    assert summary.scenes == 2 and summary.samples == (12 - 3) + (10 - 3) == len(conv.samples)
    assert summary.skipped_samples == {"not enough history": 4, "too few valid future steps": 2}
    assert summary.skipped_scenes == {}
    assert (out / "scenes" / "scene-0001.json").is_file() and (out / "manifest.json").is_file()
    assert any("not enough history" in line for line in summary.lines())


def test_ego_history_future_and_command_straight(converted):
    s, _ = _sample(converted[3], "scene-0001:00004")
    # Due north at 2.5 m per keyframe: the future lies straight ahead on the ego x axis.
    np.testing.assert_allclose(s.targets.ego_future, np.stack([2.5 * T, 0 * T], 1), atol=1e-5)
    np.testing.assert_allclose(s.targets.ego_future_yaw, 0.0, atol=1e-6)
    np.testing.assert_allclose(s.inputs.ego_history, [[-5.0, 0.0], [-2.5, 0.0]], atol=1e-5)
    assert s.inputs.command == Command.STRAIGHT and s.targets.complete
    assert not s.targets.gt_conflict.any()  # the ego stays on the 10 m wide road
    assert s.inputs.raster.shape == nu.EMPTY_RASTER_SHAPE


def test_left_circle_gives_left_command_and_arc_future(converted):
    s, _ = _sample(converted[3], "scene-0002:00002")
    r, w = mini.B_RADIUS, mini.B_DTHETA  # heading gains 0.1 rad per keyframe
    np.testing.assert_allclose(s.targets.ego_future, np.stack([r * np.sin(w * T), r * (1 - np.cos(w * T))], 1), atol=1e-4)
    np.testing.assert_allclose(s.targets.ego_future_yaw, w * T, atol=1e-5)
    # Last lateral offset 20 (1 - cos 0.6) = 3.49 m left: x_lidar = -3.49 <= -2 -> LEFT.
    assert s.inputs.command == Command.LEFT


def test_agent_velocities_follow_the_importers_rule(converted):
    """One velocity-from-a-track helper (issue 14): the converter's agent velocities are
    ``uncad.data.base.track_velocities`` of its tracks (time-weighted central differences), as
    for the AV2 / ScenarioNet importers."""
    from uncad.data.base import track_velocities

    s = load_project_scene(converted[1] / "scenes" / "scene-0001.json")
    assert s.agent_valid.any() and np.abs(s.agent_vel).max() > 1.0
    np.testing.assert_allclose(s.agent_vel, track_velocities(s.agent_xy, s.agent_valid, s.timestamps), atol=1e-6)


def test_map_dividers_boundaries_and_crossing_in_the_ego_frame(converted):
    s, _ = _sample(converted[3], "scene-0001:00004")  # ego at (100, 210) heading north
    pts, cls = s.targets.map_points, s.targets.map_cls
    xs = np.linspace(-30.0, 30.0, 20)

    def lines_at(c):
        out = {}
        for p in pts[cls == c]:
            p = p[np.argsort(p[:, 0])]
            out[round(float(p[0, 1]), 3)] = p
        return out

    div = lines_at(MapClass.DIVIDER)
    # Ego-left is world west: lane divider x = 98.25 -> y = +1.75; road divider x = 102 -> y = -2.
    # The lane divider has only two nodes, 250 m apart (outside any 60 m patch): it is found anyway.
    assert sorted(div) == [-2.0, 1.75]
    for y, p in div.items():
        np.testing.assert_allclose(p, np.stack([xs, np.full(20, y)], 1), atol=1e-4)
    bnd = lines_at(MapClass.BOUNDARY)  # road edges x = 95 / 105 -> y = +5 / -5, across the ROI
    assert sorted(bnd) == [-5.0, 5.0]
    np.testing.assert_allclose(bnd[5.0][:, 0], xs, atol=1e-4)
    (cross,) = pts[cls == MapClass.PED_CROSSING]  # y in [215, 219] -> x in [5, 9]; x in [95, 105] -> y in [-5, 5]
    np.testing.assert_allclose([cross[:, 0].min(), cross[:, 0].max(), cross[:, 1].min(), cross[:, 1].max()], [5, 9, -5, 5], atol=1e-4)


def test_drivable_area_polygon(converted):
    s, _ = _sample(converted[3], "scene-0001:00004")
    # Road x in [95, 105], y in [100, 350] -> ego frame |y| <= 5, clipped to the +-51.2 m patch.
    expected = shapely.box(-51.2, -5.0, 51.2, 5.0)
    assert s.targets.drivable.symmetric_difference(expected).area < 1e-6
    s, _ = _sample(converted[3], "scene-0002:00002")
    th = 2 * mini.B_DTHETA
    ex, ey = mini.B_CENTRE[0] + mini.B_RADIUS * math.sin(th), mini.B_CENTRE[1] - mini.B_RADIUS * math.cos(th)
    dx, dy = 330.0 - ex, 250.0 - ey  # road corner (330, 250), 56 m away: inside the patch
    corner = (math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy)
    coords = np.asarray(s.targets.drivable.exterior.coords)
    assert np.min(np.hypot(*(coords - corner).T)) < 1e-6
    assert s.targets.drivable.contains(shapely.Point(0, 0))


def test_agents_boxes_velocities_and_futures(converted):
    s, _ = _sample(converted[3], "scene-0001:00004")
    t = s.targets
    order = np.argsort(t.agent_cls)
    car, ped = order
    assert t.agent_cls[car] == AgentClass.VEHICLE and t.agent_cls[ped] == AgentClass.PEDESTRIAN
    # Car at (103.5, 230): 20 m ahead, 3.5 m right; heading north = the ego's heading; length 4.5, width 1.9.
    np.testing.assert_allclose(t.agent_boxes[car], [20.0, -3.5, 0.0, 4.5, 1.9], atol=1e-5)
    np.testing.assert_allclose(t.agent_vel[car], [5.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(t.agent_future[car], np.stack([20 + 2.5 * T, np.full(6, -3.5)], 1), atol=1e-5)
    # Pedestrian at (96, 217) facing east (yaw 0 = -pi/2 for a north-facing ego), annotated up to keyframe 7.
    np.testing.assert_allclose(t.agent_boxes[ped], [7.0, 4.0, -math.pi / 2, 0.7, 0.6], atol=1e-5)
    np.testing.assert_allclose(t.agent_vel[ped], 0.0, atol=1e-6)
    assert t.agent_future_mask[ped].tolist() == [True, True, True, False, False, False]
    assert t.obstacle_mask.sum(1).tolist() == [2, 2, 2, 1, 1, 1]


def test_camera_paths_intrinsics_and_motion_compensated_extrinsics(converted):
    root, _, _, conv = converted
    _, cam = _sample(conv, "scene-0001:00004")
    assert cam.paths[0].startswith("samples/CAM_FRONT/") and all((root / p).is_file() for p in cam.paths)
    np.testing.assert_allclose(cam.intrinsics, np.broadcast_to(mini.INTRINSIC, (6, 3, 3)))
    front, back = cam.cam_to_ego[0], cam.cam_to_ego[3]
    # Optical axis (camera z) of the front camera = ego x; camera x (right) = ego -y; camera y (down) = ego -z.
    np.testing.assert_allclose(front[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-9)
    np.testing.assert_allclose(front[:3, 3], [1.7, 0.0, 1.5], atol=1e-9)
    # CAM_BACK fired 20 ms early, when the ego was 0.1 m behind: its mount (-1, 0, 1.6) is at x = -1.1 now.
    np.testing.assert_allclose(back[:3, 3], [-1.1, 0.0, 1.6], atol=1e-6)
    np.testing.assert_allclose(back[:3, 2], [-1.0, 0.0, 0.0], atol=1e-9)


def test_scene_files_and_camera_batches(converted):
    root, out, _, conv = converted
    scene = load_project_scene(out / "scenes" / "scene-0001.json")
    assert scene.num_frames == 12 and scene.num_agents == 2 and scene.dt == 0.5
    assert any(e.element_id.startswith("lane_divider:ld0") for e in scene.map_elements)
    # the production path: the camera source uncad train / eval read, batched by make_loader
    ds = load_camera_samples(f"nuscenes-converted:{out}:unlisted:{root}", (18, 32))
    inputs, targets = ds.collate_fn([ds[0], ds[1]])
    cams = inputs.cameras
    assert cams.images.shape == (2, 6, 3, 18, 32) and 0.0 <= float(cams.images.min()) and float(cams.images.max()) <= 1.0
    np.testing.assert_allclose(cams.intrinsics[0, 0].numpy(), [[20, 0, 16], [0, 20, 9], [0, 0, 1]])  # halved image
    assert targets.ego_future.shape == (2, 6, 2) and inputs.raster.shape[1] == 0
    batches = list(make_loader(ds, batch_size=4, shuffle=False))
    assert [b[0].cameras.images.shape[0] for b in batches] == [4, 4, 4, 4]  # all 16 samples (the fixture's scenes are unlisted)
    assert [m.sample_id for m in batches[0][1].meta] == [s.meta.sample_id for s in conv.samples[:4]]
    np.testing.assert_array_equal(batches[0][0].cameras.images[:2].numpy(), cams.images.numpy())


def test_parallel_workers_give_the_same_samples(converted, tmp_path):
    root, _, _, conv = converted
    nu.convert_nuscenes(root, mini.VERSION, tmp_path / "par", workers=2)
    par = nu.load_converted(tmp_path / "par")
    assert [s.meta.sample_id for s in par.samples] == [s.meta.sample_id for s in conv.samples]
    for a, b in zip(par.samples, conv.samples):
        np.testing.assert_array_equal(a.targets.map_points, b.targets.map_points)
        np.testing.assert_array_equal(a.targets.agent_future, b.targets.agent_future)
    np.testing.assert_array_equal(np.stack([c.cam_to_ego for c in par.cameras]), np.stack([c.cam_to_ego for c in conv.cameras]))


def test_missing_image_or_map_skips_scenes_with_reasons(converted, tmp_path):
    root, _, _, _ = converted
    broken = tmp_path / "broken"
    shutil.copytree(root, broken, ignore=shutil.ignore_patterns("converted", "par"))
    next((broken / "samples" / "CAM_FRONT_LEFT").glob("scene-0002__*")).unlink()
    summary = nu.convert_nuscenes(broken, mini.VERSION, tmp_path / "o1")
    assert summary.scenes == 1 and summary.skipped_scenes == {nu.SKIP_IMAGE: ["scene-0002"]}
    assert any("camera image file missing" in line for line in summary.lines())
    (broken / "maps" / "expansion" / f"{mini.LOCATION}.json").unlink()
    summary = nu.convert_nuscenes(broken, mini.VERSION, tmp_path / "o2")
    assert summary.scenes == 0 and summary.skipped_scenes == {nu.SKIP_MAP: ["scene-0001", "scene-0002"]}


def test_cli_and_bad_input(converted, tmp_path, capsys):
    root, _, _, _ = converted
    assert (
        main(
            [
                "convert",
                "nuscenes",
                "--dataroot",
                str(root),
                "--version",
                mini.VERSION,
                "--out",
                str(tmp_path / "c"),
                "--scenes",
                "scene-0002",
            ]
        )
        == 0
    )
    assert "converted 1 scenes into 7 samples" in capsys.readouterr().out
    assert main(["convert", "nuscenes", "--dataroot", str(tmp_path), "--version", mini.VERSION, "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "v1.0-mini" in err and "tables" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(DataError, match="manifest"):
        nu.load_converted(tmp_path / "nothing")


def test_missing_image_at_load_time_is_a_one_line_error(converted, tmp_path):
    _, _, _, conv = converted
    with pytest.raises(DataError, match=r"CAM_FRONT.*image: expected a readable camera image"):
        nu.load_images(tmp_path, conv.cameras[0], (18, 32))  # a dataroot without the images


def test_importing_the_devkit_leaves_the_matplotlib_style_alone(monkeypatch):
    import sys

    import matplotlib

    # Make the map module import afresh (its import-time plt.style.use runs again), then compare.
    monkeypatch.delitem(sys.modules, "nuscenes.map_expansion.map_api")
    before = dict(matplotlib.rcParams)
    nu.import_devkit()
    assert "nuscenes.map_expansion.map_api" in sys.modules
    assert dict(matplotlib.rcParams) == before


@pytest.mark.parametrize("text", ["[" * 100000 + "]" * 100000, "[1, 2]", "{not json"])
def test_hostile_manifest_is_refused_in_one_line(tmp_path, text):
    # A nesting bomb, a manifest that is not an object, and invalid JSON each give a DataError
    # naming the file (before, the first two escaped as RecursionError / AttributeError).
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(DataError, match="manifest.json") as exc:
        nu.load_converted(tmp_path)
    assert "\n" not in str(exc.value)
