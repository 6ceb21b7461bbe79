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


def test_touching_boxes_are_one_blob_and_separate_pixels_are_separate_agents():
    touching = np.array([[10.0, 0.0, 0.0, 4.0, 1.9], [10.0, 1.9, 0.0, 4.0, 1.9]])  # side by side, no gap
    xy, _, valid = read_agents(_raster(touching))
    assert valid.sum() == 1 and abs(xy[0, 1] - 0.95) < 0.3  # one detection between the two cars
    # a row of cones 1 m apart, each on a pixel of its own: three blobs
    cones = np.array([[5.25, y, 0.0, 0.4, 0.4] for y in (0.25, 1.25, 2.25)])
    xy, _, valid = read_agents(_raster(cones))
    assert valid.sum() == 3
    assert np.allclose(np.sort(xy[valid, 1]), [0.25, 1.25, 2.25], atol=0.3)
    # the same row shifted onto pixel edges lights two pixels per cone, and neighbours touch
    xy, _, valid = read_agents(_raster(cones - [0.25, 0.25, 0.0, 0.0, 0.0]))
    assert valid.sum() == 1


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


def test_reader_proposals_need_the_dense_head_and_the_raster():
    from uncad.model.registry import create_model

    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_proposals"):
        create_model("vad_base_tiny", agent_reader_proposals=True)  # learned queries
    m = create_model("vad_base_tiny", agent_query_init="dense", agent_reader_proposals=True)
    assert m.config.agent_reader_proposals


def test_on_real_val_the_reader_is_a_strong_no_learning_detector():
    """On real-val the blobs of the occupancy channel find most visible agents (cones in rows
    too, where they do not touch), and the shipped detector started from them finds more than
    it does alone."""
    from uncad import checkpoint as ck, scoring
    from uncad.baselines import score_raster_readers
    from uncad.data.sources import evaluation_perception, load_data

    model, state = ck.load_registered_model("checkpoints/vad_uncad")
    samples = load_data("real-val", limit=30, perception=evaluation_perception("clear", [state]))
    det = score_raster_readers(samples)["detection"]
    assert det["recall_2m"] > 0.7 and det["precision_2m"] > 0.8
    assert model.config.agent_reader_proposals_eval  # the shipped checkpoints start on the blobs
    found = {}
    for on in (False, True):  # the same weights with and without the blobs as proposals
        model.config = dataclasses.replace(model.config, agent_reader_proposals_eval=on)
        found[on] = scoring.detection_quality(scoring.predict(model, samples), samples)["detection"]
    assert found[True]["recall_2m"] > found[False]["recall_2m"] + 0.03
    assert found[True]["precision_2m"] > 0.7


def test_raster_readers_are_not_scored_without_a_raster():
    """Camera sources carry no sensor raster: no readers row instead of a crash."""
    from types import SimpleNamespace

    from uncad.baselines import score_raster_readers

    assert score_raster_readers([SimpleNamespace(inputs=SimpleNamespace(raster=None))]) is None
    assert score_raster_readers([]) is None
