"""Fuzzing the sample builder, the perception simulator and the training augmentations with
adversarial scenes: a standing ego (zero-length trajectories), agents exactly on the ego,
degenerate map elements, invalid / holed / zero-area drivable polygons, UTM-sized coordinates.

Allowed outcomes: samples that satisfy the Sample contract with finite values (rasters in
[0, 1]) or an ``uncad.errors`` error; never another exception.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st

from uncad.batch import collate
from uncad.data import real
from uncad.data.dataset import mirror_sample, rotate_sample
from uncad.data.samples import SampleConfig, build_samples
from uncad.errors import UncadError
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.registry import compute_metrics
from uncad.scene import AgentClass, MapClass, MapElement, Scene, SceneMetadata
from uncad.sim.perception import PerceptionConfig, render_raster

from ._fuzz import fuzz, polygon_rings, polylines


@st.composite
def scenes(draw) -> Scene:
    t = draw(st.integers(1, 45))
    origin = np.array(draw(st.sampled_from([(0.0, 0.0), (3.5e5, 4.1e6), (-1e6, 2e6)])))  # UTM-like offsets
    kind = draw(st.sampled_from(["still", "straight", "turn", "jitter"]))
    time = np.arange(t) * 0.1
    speed = draw(st.floats(0.0, 30.0))
    if kind == "still":
        local = np.zeros((t, 2))
    elif kind == "straight":
        local = np.stack([speed * time, np.zeros(t)], 1)
    elif kind == "turn":
        r = draw(st.floats(2.0, 60.0))
        ang = speed * time / r
        local = np.stack([r * np.sin(ang), r * (1 - np.cos(ang))], 1)
    else:
        local = np.cumsum(np.array(draw(st.lists(st.floats(-2, 2), min_size=2 * t, max_size=2 * t))).reshape(t, 2), 0)
    ego_xy = origin + local
    d = np.diff(local, axis=0, prepend=local[:1] - [1e-3, 0])
    ego_yaw = np.arctan2(d[:, 1], d[:, 0]) + draw(st.sampled_from([0.0, np.pi, -np.pi / 2]))

    a = draw(st.integers(0, 3))
    agent_xy = np.zeros((a, t, 2))
    for i in range(a):
        where = draw(st.sampled_from(["on-ego", "near", "far"]))
        offset = {"on-ego": 0.0, "near": draw(st.floats(-20, 20)), "far": 5e3}[where]
        agent_xy[i] = ego_xy + offset
    agent_valid = np.array(draw(st.lists(st.booleans(), min_size=a * t, max_size=a * t)), dtype=bool).reshape(a, t)
    agent_xy = np.where(agent_valid[..., None], agent_xy, 0.0)
    size = np.array(draw(st.lists(st.sampled_from([0.01, 0.6, 4.5, 30.0]), min_size=2 * a, max_size=2 * a))).reshape(a, 2)

    elements = []
    for _ in range(draw(st.integers(0, 6))):
        cls = draw(st.sampled_from(list(MapClass)))
        closed = cls == MapClass.PED_CROSSING or draw(st.booleans())
        pts = draw(polygon_rings() if closed else polylines(min_points=2, max_points=8))
        if len(pts) < 2:
            pts = np.concatenate([pts, pts])
        elements.append(MapElement(cls, origin + pts, closed=closed))
    dkind = draw(st.sampled_from(["none", "ring", "hole", "multi", "empty"]))
    drivable = None
    if dkind == "ring":  # may be a bow-tie (invalid) or zero-area
        drivable = shapely.Polygon(origin + draw(polygon_rings()))
    elif dkind == "hole":
        drivable = shapely.Polygon(
            origin + [(-60, -60), (60, -60), (60, 60), (-60, 60)], holes=[origin + [(-5, -5), (5, -5), (5, 5), (-5, 5)]]
        )
    elif dkind == "multi":
        drivable = shapely.MultiPolygon([shapely.Polygon(origin + draw(polygon_rings())) for _ in range(2)])
    elif dkind == "empty":
        drivable = shapely.Polygon()
    return Scene(
        timestamps=time,
        ego_xy=ego_xy,
        ego_yaw=ego_yaw,
        agent_ids=[f"a{i}" for i in range(a)],
        agent_cls=np.array(draw(st.lists(st.sampled_from([int(c) for c in AgentClass]), min_size=a, max_size=a)), dtype=np.int64),
        agent_xy=agent_xy,
        agent_yaw=np.zeros((a, t)),
        agent_size=size,
        agent_vel=np.zeros((a, t, 2)),
        agent_valid=agent_valid,
        map_elements=elements,
        drivable=drivable,
        metadata=SceneMetadata("fuzz", "fuzz-scene", "test"),
    )


def _finite_sample(s, in_roi: bool = True) -> None:
    r = s.inputs.raster
    assert np.isfinite(r).all() and r.min() >= 0.0 and r.max() <= 1.0
    tg = s.targets
    assert tg.map_points.shape[1:] == (20, 2)
    # the map is clipped to the ROI (metres, ego frame); a little slack for resampling round-off
    assert not in_roi or (np.abs(tg.map_points[..., 0]) <= 30.0 + 1e-3).all() and (np.abs(tg.map_points[..., 1]) <= 15.0 + 1e-3).all()
    if tg.drivable is not None:
        assert tg.drivable.geom_type in ("Polygon", "MultiPolygon")


@given(scene=scenes(), preset=st.sampled_from(["clear", "rain", "night"]), min_future=st.integers(0, 6))
@fuzz(0.7)
def test_sample_builder_gives_finite_samples_or_a_documented_error(scene, preset, min_future, tally):
    tally["fuzz/sample-builder"] += 1
    try:
        samples, report = build_samples(scene, SampleConfig(min_future_steps=min_future), PerceptionConfig(preset=preset), seed=1)
    except UncadError:
        return
    # every candidate frame is either a sample or a counted skip
    assert len(samples) + report.total == len(range(0, scene.num_frames, 5))
    for s in samples:  # the Sample contract already checked shapes, dtypes and finiteness
        _finite_sample(s)
        assert s.targets.ego_future_mask.sum() >= min_future
        if (scene.ego_xy == scene.ego_xy[0]).all():  # a standing ego plans zero-length futures
            assert np.abs(s.targets.ego_future[s.targets.ego_future_mask]).max(initial=0.0) < 1e-3
    if samples:  # downstream of the builder: padding, and the metrics of the GT plan itself
        inputs, targets = collate(samples)
        assert targets.map_mask.sum(1).tolist() == [len(s.targets.map_cls) for s in samples]
        assert targets.agent_mask.sum(1).tolist() == [len(s.targets.agent_cls) for s in samples]
        pt = PlanningTargets.from_batch(targets)
        for name, res in compute_metrics(pt.ego_future, pt).items():
            assert np.isfinite(res.value).all() and (res.value == 0).all(), name


@given(scene=scenes(), frame=st.integers(0, 44), preset=st.sampled_from(["clear", "rain", "night"]), seed=st.integers(0, 3))
@fuzz(0.7)
def test_perception_raster_is_finite_and_bounded(scene, frame, preset, seed, tally):
    tally["fuzz/perception"] += 1
    frame = min(frame, scene.num_frames - 1)
    raster = render_raster(scene, frame, PerceptionConfig(preset=preset), np.random.default_rng(seed))
    assert raster.shape == PerceptionConfig().shape and raster.dtype == np.float32
    assert np.isfinite(raster).all() and raster.min() >= 0.0 and raster.max() <= 1.0


@given(scene=scenes(), angle=st.sampled_from([0.0, 1e-9, 0.3, -np.pi, np.pi / 2]))
@fuzz(0.5)
def test_augmentations_keep_samples_finite(scene, angle, tally):
    tally["fuzz/augmentation"] += 1
    try:
        samples, _ = build_samples(scene, SampleConfig(min_future_steps=0), PerceptionConfig.ideal(), seed=0)
    except UncadError:
        return
    for s in samples[:2]:
        _finite_sample(mirror_sample(s))
        _finite_sample(rotate_sample(s, angle), in_roi=False)  # documented: rotated points may leave the ROI
        twice = mirror_sample(mirror_sample(s))  # mirroring is an involution
        np.testing.assert_allclose(twice.targets.ego_future, s.targets.ego_future, atol=1e-5)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("roundtrip")


@given(scene=scenes())
@fuzz(0.7)
def test_project_format_round_trips_adversarial_scenes(scene, scratch, tally):
    """Whatever a Scene may hold (degenerate elements, invalid or holed drivable areas, UTM
    offsets) is written by save_project_scene and read back unchanged."""
    tally["fuzz/project-roundtrip"] += 1
    path = real.save_project_scene(scene, scratch / f"s{tally['fuzz/project-roundtrip']}.json")
    back = real.load_project_scene(path)
    for name in real.SCENE_ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(scene, name), err_msg=name)
    assert [(e.cls, e.closed) for e in back.map_elements] == [(e.cls, e.closed) for e in scene.map_elements]
    for a, b in zip(back.map_elements, scene.map_elements):
        np.testing.assert_array_equal(a.points, b.points)
    if scene.drivable is None:
        assert back.drivable is None
    else:
        assert back.drivable.equals_exact(scene.drivable, 0.0) or (back.drivable.is_empty and scene.drivable.is_empty)
