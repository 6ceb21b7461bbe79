"""The no-learning agent reader (uncad.agent_reader) and the reader proposals of the detector:
rasters drawn by the simulator's own renderer with known boxes, and the shipped real-val logs,
where the reader is the reference a learned detector must beat."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from uncad.agent_reader import AgentReaderConfig, read_agents, read_agents_batch
from uncad.errors import ConfigError, ContractError
from uncad.sim.perception import PerceptionConfig, SceneLayers, render_layers


def _raster(boxes_ego: np.ndarray) -> np.ndarray:
    """The clear raster of an empty road with agent boxes ``[A, 5]`` (ego frame; the ego at the world origin)."""
    from uncad.scene import Scene, SceneMetadata

    scene = Scene(
        metadata=SceneMetadata(source="test", scene_id="reader", licence="test"),
        timestamps=np.arange(2) * 0.1,
        ego_xy=np.zeros((2, 2)),
        ego_yaw=np.zeros(2),
        agent_ids=[],
        agent_cls=np.zeros(0, np.int64),
        agent_size=np.zeros((0, 2)),
        agent_xy=np.zeros((0, 2, 2)),
        agent_yaw=np.zeros((0, 2)),
        agent_vel=np.zeros((0, 2, 2)),
        agent_valid=np.zeros((0, 2), bool),
        map_elements=[],
        drivable=None,
    )
    cfg = PerceptionConfig(occlusion=False)
    empty = np.zeros((0, 5))
    return render_layers(SceneLayers.from_scene(scene), np.zeros(2), 0.0, [boxes_ego, empty, empty], cfg, np.random.default_rng(0))


def test_separate_boxes_are_read_back_at_their_centres_largest_first():
    boxes = np.array([[10.0, 3.0, 0.0, 4.5, 1.9], [-6.0, -4.0, 0.5, 0.5, 0.5], [20.0, -8.0, 0.0, 2.0, 1.0]])
    xy, area, valid = read_agents(_raster(boxes))
    assert valid.sum() == 3
    assert np.all(np.diff(area[valid]) <= 0)  # largest first: the car, the 2 x 1 m box, the cone
    for k, b in enumerate(boxes[[0, 2, 1]]):
        assert np.linalg.norm(xy[k] - b[:2]) < 0.5  # within a pixel
    assert abs(area[0] - 4.5 * 1.9) < 2.5
    assert not valid[3:].any() and (xy[3:] == 0).all()


PLAIN = AgentReaderConfig(split=False)


def test_touching_boxes_are_one_blob_and_separate_pixels_are_separate_agents():
    """The plain blob reader (split off): one detection per 8-connected component."""
    touching = np.array([[10.0, 0.0, 0.0, 4.0, 1.9], [10.0, 1.9, 0.0, 4.0, 1.9]])  # side by side, no gap
    xy, _, valid = read_agents(_raster(touching), PLAIN)
    assert valid.sum() == 1 and abs(xy[0, 1] - 0.95) < 0.3  # one detection between the two cars
    # a row of cones 1 m apart, each on a pixel of its own: three blobs
    cones = np.array([[5.25, y, 0.0, 0.4, 0.4] for y in (0.25, 1.25, 2.25)])
    xy, _, valid = read_agents(_raster(cones), PLAIN)
    assert valid.sum() == 3
    assert np.allclose(np.sort(xy[valid, 1]), [0.25, 1.25, 2.25], atol=0.3)
    # the same row shifted onto pixel edges lights two pixels per cone, and neighbours touch
    xy, _, valid = read_agents(_raster(cones - [0.25, 0.25, 0.0, 0.0, 0.0]), PLAIN)
    assert valid.sum() == 1


def _read_split(boxes) -> tuple[np.ndarray, np.ndarray]:
    """Centres read by the splitting reader (the default) and by the plain one."""
    raster = _raster(np.asarray(boxes, float))
    xy, _, valid = read_agents(raster)
    plain, _, plain_valid = read_agents(raster, PLAIN)
    return xy[valid], plain[plain_valid]


def _each_box_found(found: np.ndarray, boxes, tol: float) -> bool:
    """One centre per box, each within ``tol`` metres of its box's centre."""
    centres = np.asarray(boxes, float)[:, :2]
    d = np.linalg.norm(centres[:, None] - found[None], axis=-1)
    return len(found) == len(centres) and bool((d.min(1) < tol).all()) and len(set(d.argmin(1).tolist())) == len(centres)


def test_boxes_joined_at_a_neck_are_read_apart_at_their_centres():
    """Two 2.5 m squares joined by a 1 m bar, and two 2 m squares overlapping at a corner: one
    component each, two distance-transform peaks each; the split reader finds every square
    within a pixel of its centre, the plain reader one blob."""
    for boxes in (
        [[5.0, 0.0, 0.0, 2.5, 2.5], [5.0, 3.5, 0.0, 2.5, 2.5], [5.0, 1.75, 0.0, 0.5, 1.5]],
        [[5.0, 0.0, 0.0, 2.0, 2.0], [6.75, 1.75, 0.0, 2.0, 2.0]],
    ):
        found, plain = _read_split(boxes)
        assert len(plain) == 1
        assert _each_box_found(found, boxes[:2], 0.5), found


def test_a_small_box_at_a_narrow_neck_comes_apart_even_when_it_barely_rises_above_it():
    """A 1.5 m square touching a 4 m square at a corner: its distance-transform top (2 px) rises
    only 0.6 px above the neck (1.4 px), but the neck lies 3.6 px below the large square's top,
    so it comes apart at every neck height up to 2.5 px. Pressed flat against a bus's side, a
    0.8 m box has no top of its own and stays in the bus's blob."""
    boxes = [[5.0, 0.0, 0.0, 4.0, 4.0], [7.6, 2.6, 0.0, 1.5, 1.5]]
    raster = _raster(np.asarray(boxes))
    for h in (0.9, 2.5):
        xy, _, valid = read_agents(raster, AgentReaderConfig(split_height_px=h))
        assert _each_box_found(xy[valid], boxes, 0.5), (h, xy[valid])
    found, _ = _read_split([[10.0, 0.0, 0.0, 10.0, 2.5], [10.0, 1.6, 0.0, 0.8, 0.8]])
    assert len(found) == 1


def test_a_row_of_cars_parked_bumper_to_bumper_is_cut_into_cars():
    """Two and three 4.5 x 1.9 m cars touching end to end draw one rectangle with no neck; the
    row rule cuts it across its long axis into one piece per car."""
    for n in (2, 3):
        boxes = [[5.0 + 4.5 * k, 0.0, 0.0, 4.5, 1.9] for k in range(n)]
        found, plain = _read_split(boxes)
        assert len(plain) == 1
        assert _each_box_found(found, boxes, 0.6), found


def test_single_objects_are_not_cut():
    """A car (straight and turned five ways), a 7 m van, a 12 x 2.55 m bus (straight and
    turned), a pedestrian: one detection each, at its centre. Side-by-side cars (a wide rectangle, no neck) stay one blob: the
    reader's known limit."""
    cars = [[8.0, 3.0, yaw, 4.5, 1.9] for yaw in (0.2, 0.4, 0.7, 1.0, 1.3)]  # turned: ripples along the spine
    for box in [
        [0.0, 8.0, 0.0, 4.5, 1.9],
        [0.0, 8.0, 0.0, 7.0, 2.3],
        [0.0, 8.0, 0.0, 12.0, 2.55],
        [0.0, 8.0, 0.3, 12.0, 2.55],
        [0.0, 8.0, 0.0, 0.6, 0.6],
    ] + cars:
        found, _ = _read_split([box])
        assert _each_box_found(found, [box], 0.5), (box, found)
    found, _ = _read_split([[10.0, 0.0, 0.0, 4.0, 1.9], [10.0, 1.9, 0.0, 4.0, 1.9]])
    assert len(found) == 1
    for config in (AgentReaderConfig(), PLAIN):  # an empty road: no detection, nothing undefined
        xy, area, valid = read_agents(_raster(np.zeros((0, 5))), config)
        assert not valid.any() and np.isfinite(xy).all() and (area == 0).all()


def test_split_options_are_validated_by_name():
    for kw, name in (
        (dict(split="yes"), "split"),
        (dict(split_height_px=0.0), "split_height_px"),
        (dict(split_length_m=float("nan")), "split_length_m"),
        (dict(split_width_m=-1.0), "split_width_m"),
        (dict(piece_length_m=9.0), "piece_length_m"),
    ):
        with pytest.raises(ConfigError, match=f"AgentReaderConfig.{name}"):
            AgentReaderConfig(**kw)


def test_the_split_reader_is_used_for_proposals_in_eval_mode_only():
    """agent_reader_split cuts the blobs the queries start on in eval mode; training keeps the
    plain blobs (an eval-only switch), and it needs reader proposals to act on."""
    from types import SimpleNamespace

    from uncad.model.families import EVAL_ONLY_SWITCHES, PlannerConfig
    from uncad.model.registry import create_model

    row = [[5.0 + 4.5 * k, 0.0, 0.0, 4.5, 1.9] for k in range(3)]
    inputs = SimpleNamespace(raster=torch.from_numpy(_raster(np.array(row)))[None])
    m = create_model("vad_base_tiny", agent_query_init="dense", agent_reader_proposals_eval=True, agent_reader_split=True)
    assert m.training and int(m._agent_reader_proposals(inputs)[1].sum()) == 1
    m.eval()
    xy, valid = m._agent_reader_proposals(inputs)
    assert int(valid.sum()) == 3 and _each_box_found(xy[0][valid[0]].numpy(), row, 0.6)
    assert EVAL_ONLY_SWITCHES["agent_reader_split"] == (False, True)
    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_split"):
        PlannerConfig(agent_query_init="dense", agent_reader_split=True)


def test_max_agents_keeps_the_largest_and_bad_input_names_the_field():
    boxes = np.array([[float(x), 0.0, 0.0, 1.0 + 0.2 * k, 1.0] for k, x in enumerate(range(-20, 20, 5))])
    xy, area, valid = read_agents(_raster(boxes), AgentReaderConfig(max_agents=3))
    assert valid.all() and xy.shape == (3, 2)
    assert np.allclose(np.sort(xy[:, 0]), [5.0, 10.0, 15.0], atol=0.3)  # the three longest boxes
    with pytest.raises(ContractError, match="read_agents.raster"):
        read_agents(np.zeros((60, 30)))
    with pytest.raises(ConfigError, match="AgentReaderConfig.threshold"):
        AgentReaderConfig(threshold=1.5)
    with pytest.raises(ConfigError, match="AgentReaderConfig.max_agents"):
        AgentReaderConfig(max_agents=0)
    xy, area, valid = read_agents_batch([])
    assert xy.shape == (0, 30, 2) and valid.shape == (0, 30)


def test_reader_proposals_take_the_first_query_slots_and_dense_peaks_on_them_are_dropped():
    """Three reader centres, and a dense heatmap with a strong peak on the first of them and two
    peaks elsewhere: the queries start on the three reader centres (in order), then on the two
    other peaks, and the peak on a reader centre gives no second query."""
    from uncad.model.encoders import SceneFeatures, cell_centers
    from uncad.model.layers import denormalise_xy
    from uncad.model.motion import AgentDecoder, AgentHeadConfig

    roi = ((-30.0, 30.0), (-15.0, 15.0))
    h, w, d = 30, 15, 16
    dec = AgentDecoder(AgentHeadConfig(dim=d, heads=2, ffn=32, layers=1, num_queries=6, query_init="dense", roi=roi))
    with torch.no_grad():
        dec.dense_cls.weight.zero_()
        dec.dense_cls.bias.fill_(-6.0)
        dec.dense_cls.weight[0, 0] = 1.0
        dec.dense_reg.weight.zero_()  # each cell regresses its own centre
    centres = cell_centers(h, w, roi)
    bev = torch.zeros(1, d, h, w)
    peaks = [(20, 7), (5, 3), (25, 12)]
    for r, c in peaks:
        bev[0, 0, r, c] = 9.0
    tokens = bev.flatten(2).transpose(1, 2)
    feats = SceneFeatures(tokens=tokens, pos=torch.zeros_like(tokens), bev=bev, bev_extent=roi)
    reader_xy = torch.stack([centres[20, 7] + 0.3, torch.tensor([2.0, 2.0]), torch.tensor([-12.0, 6.0]), torch.zeros(2)])[None]
    valid = torch.tensor([[True, True, True, False]])
    _, ref_logit, _, _ = dec._dense_init(feats, (reader_xy, valid))
    xy = denormalise_xy(ref_logit.sigmoid(), roi)[0]
    assert torch.allclose(xy[:3], reader_xy[0, :3], atol=1e-3)  # the reader's own centres, first and in order
    others = xy[3:5]
    for r, c in peaks[1:]:
        assert float((others - centres[r, c]).norm(dim=-1).min()) < 1e-3
    assert float((xy[3:] - centres[20, 7]).norm(dim=-1).min()) > 0.2  # no second query on the first blob
    _, ref_plain, _, _ = dec._dense_init(feats, None)
    plain = denormalise_xy(ref_plain.sigmoid(), roi)[0, :3]  # without the reader: the three peaks (equal scores, any order)
    assert all(float((plain - centres[r, c]).norm(dim=-1).min()) < 1e-3 for r, c in peaks)
    with pytest.raises(ContractError, match="AgentDecoder.reader"):
        dec._dense_init(feats, (reader_xy[0], valid))


def test_reader_proposals_keep_their_order_in_bfloat16():
    """Under bf16 autocast the priorities 2e4 - i would round to ties; the merge ranks in float32,
    so slot i is still reader blob i for all 30 blobs (sensor_gate.confirmed relies on it)."""
    from uncad.model.motion import AgentDecoder, AgentHeadConfig

    roi = ((-30.0, 30.0), (-15.0, 15.0))
    a, h, w = 30, 30, 15
    dec = AgentDecoder(AgentHeadConfig(dim=16, heads=2, ffn=32, layers=1, num_queries=a, query_init="dense", roi=roi))
    reader_xy = torch.stack([torch.linspace(-25.0, 25.0, a), torch.linspace(-10.0, 10.0, a)], -1)[None]
    valid = torch.ones(1, a, dtype=torch.bool)
    dense_xy = torch.full((1, a, 2), 29.0, dtype=torch.bfloat16)  # dense peaks far from every blob
    dense_top = torch.arange(a)[None]
    dense_score = torch.zeros(1, a, dtype=torch.bfloat16)
    raw = torch.zeros(1, h * w, dtype=torch.bfloat16)
    xy, _, _ = dec._with_reader((reader_xy, valid), dense_xy, dense_top, dense_score, raw, roi, h, w)
    assert torch.allclose(xy[0].float(), reader_xy[0].to(torch.bfloat16).float())


def test_reader_proposals_need_the_dense_head_and_the_raster():
    from uncad.model.registry import create_model

    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_proposals"):
        create_model("vad_base_tiny", agent_reader_proposals=True)  # learned queries
    m = create_model("vad_base_tiny", agent_query_init="dense", agent_reader_proposals=True)
    assert m.config.agent_reader_proposals


def test_on_real_val_the_reader_is_a_strong_no_learning_detector():
    """On real-val the blobs of the occupancy channel find most visible agents (cones in rows
    too, where they do not touch), cutting touching boxes apart finds more at nearly the same
    precision, and the shipped detector started from the blobs (keeping the ones they confirm,
    dropping their duplicates, moving drifted queries back onto their blobs) finds more than it
    does alone, at a precision above 80 %."""
    from uncad import checkpoint as ck, scoring
    from uncad.baselines import score_raster_readers
    from uncad.data.sources import evaluation_perception, load_data
    from uncad.metrics.detection import detection_metrics, gt_visibility

    model, state = ck.load_registered_model("checkpoints/vad_uncad")
    samples = load_data("real-val", limit=30, perception=evaluation_perception("clear", [state]))
    det = score_raster_readers(samples)["detection"]
    assert det["recall_2m"] > 0.75 and det["precision_2m"] > 0.8
    xy, _, valid = read_agents_batch([s.inputs.raster for s in samples], PLAIN)  # the plain blobs, scored the same way
    boxes = np.concatenate([xy, np.zeros(xy.shape[:2] + (1,)), np.ones(xy.shape[:2] + (2,))], -1)
    scores = np.zeros(xy.shape[:2] + (4,))
    scores[..., 0] = 1.0
    gt = [s.targets.agent_boxes for s in samples], [s.targets.agent_cls for s in samples]
    plain = detection_metrics(boxes, scores, *gt, gt_visibility(samples), scoring.EvalConfig().detection, valid).to_dict()
    assert det["recall_2m"] > plain["recall_2m"] + 0.02 and det["precision_2m"] > plain["precision_2m"] - 0.03
    c = model.config
    assert c.agent_reader_proposals_eval and c.agent_reader_split and c.agent_reader_keep and c.agent_reader_dedup  # as shipped
    assert c.agent_reader_restore
    found = {}
    for on, restore in ((False, False), (True, False), (True, True)):  # the same weights with and without the blobs
        model.config = dataclasses.replace(
            model.config,
            agent_reader_proposals_eval=on,
            agent_reader_split=on,
            agent_reader_keep=on,
            agent_reader_dedup=on,
            agent_reader_restore=restore,
        )
        found[on, restore] = scoring.detection_quality(scoring.predict(model, samples), samples)["detection"]
    assert found[True, False]["recall_2m"] > found[False, False]["recall_2m"] + 0.03
    assert found[True, False]["precision_2m"] > 0.8
    # the drifted queries moved back onto their blobs find more agents at a precision still above 80 %
    assert found[True, True]["recall_2m"] > found[True, False]["recall_2m"] and found[True, True]["precision_2m"] > 0.8


def test_raster_readers_are_not_scored_without_a_raster():
    """Camera sources carry no sensor raster: no readers row instead of a crash."""
    from types import SimpleNamespace

    from uncad.baselines import score_raster_readers

    assert score_raster_readers([SimpleNamespace(inputs=SimpleNamespace(raster=None))]) is None
    assert score_raster_readers([]) is None
