"""The free-space gate (``agent_free_space_gate``): detections on visible, unoccupied raster pixels
are suppressed; real agents, agents in occlusion shadows and agents seen only in a past frame
are not. Hand-built rasters, and every GT agent of the shipped real data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from uncad.batch import collate
from uncad.data.samples import build_samples
from uncad.errors import ConfigError, ContractError
from uncad.data.sources import collate_fn_of, load_data
from uncad.model.families import PlannerConfig
from uncad.model.registry import create_model
from uncad.model.sensor_gate import (
    CLAIM_SCORE,
    DEDUP_RADIUS,
    KEEP_FLOOR,
    SUPPRESS,
    confirmed,
    contradicted,
    keep_confirmed,
    restore_unclaimed,
    suppress_contradicted,
    suppress_duplicates,
)
from uncad.sim.perception import Channel, PerceptionConfig, ego_to_raster

from test_recipe import _scene


def _pixel(x: float, y: float) -> tuple[int, int]:
    r, c = ego_to_raster(np.array([x, y]), PerceptionConfig())
    return int(round(r)), int(round(c))


def _raster() -> torch.Tensor:
    """All visible, nothing occupied, except: a car now at (10, 0); a car seen only 1 s ago at
    (20, -5); an occlusion shadow over x in [-10, -5]."""
    r = torch.zeros(1, *PerceptionConfig().shape)
    r[0, int(Channel.VISIBILITY)] = 1.0
    i, j = _pixel(10.0, 0.0)
    r[0, int(Channel.AGENTS_T0), i - 4 : i + 5, j - 2 : j + 3] = 1.0
    r[0, int(Channel.VISIBILITY), i - 4 : i + 5, j - 2 : j + 3] = 0.0  # an occupant casts its own shadow
    i, j = _pixel(20.0, -5.0)
    r[0, int(Channel.AGENTS_T10), i - 4 : i + 5, j - 2 : j + 3] = 1.0
    i0, _ = _pixel(-5.0, 0.0)
    i1, _ = _pixel(-10.0, 0.0)
    r[0, int(Channel.VISIBILITY), i0:i1] = 0.0
    return r


def _score_low(model, centre_push: float = 0.0) -> None:
    """Every class of every agent-decoder layer scored low (class biases at -6); with
    ``centre_push`` each layer's centre correction also moves the queries (logit units)."""
    with torch.no_grad():
        for mod in model.agent_head.modules():
            if hasattr(mod, "cls") and isinstance(mod.cls, torch.nn.Linear):
                mod.cls.bias.fill_(-6.0)
                if centre_push:
                    mod.reg.layers[-1].bias[0] = centre_push


def _boxes(*xy: tuple[float, float]) -> torch.Tensor:
    b = torch.zeros(1, len(xy), 5)
    b[0, :, :2] = torch.tensor(xy)
    b[0, :, 3:] = torch.tensor([4.0, 1.8])
    return b


def test_only_claims_on_visible_free_space_are_contradicted():
    boxes = _boxes((10.0, 0.0), (10.6, 0.4), (20.0, -5.0), (-7.5, 3.0), (0.0, 8.0), (45.0, 0.0), (12.8, 0.0))
    got = contradicted(_raster(), boxes)[0].tolist()
    # the car; 0.7 m off it; seen 1 s ago; in the shadow; visible free space; outside the raster;
    # 2.8 m ahead of the car's centre, 0.8 m past its occupied pixels: within the 1 m window
    assert got == [False, False, False, False, True, False, False]
    assert contradicted(_raster(), _boxes((14.0, 0.0)))[0].tolist() == [True]  # 2 m past the car's pixels
    assert contradicted(_raster(), _boxes((12.8, 0.0)), radius=0.0)[0].tolist() == [True]


def test_suppressed_logits_drop_by_the_constant_for_contradicted_detections_only():
    boxes = _boxes((10.0, 0.0), (0.0, 8.0))
    logits = torch.zeros(1, 2, 4)
    out = suppress_contradicted(logits, _raster(), boxes)
    assert torch.equal(out[0, 0], logits[0, 0]) and torch.equal(out[0, 1], logits[0, 1] - SUPPRESS)


def test_bad_shapes_name_the_argument():
    with pytest.raises(ContractError, match="contradicted.raster"):
        contradicted(torch.zeros(1, 3, 120, 60), _boxes((0.0, 0.0)))
    with pytest.raises(ContractError, match="contradicted.boxes"):
        contradicted(_raster(), torch.zeros(2, 1, 5))


def test_no_gt_agent_of_the_real_data_is_contradicted():
    """Every GT agent of real-val stands on occupancy or in a shadow (measured on real-train too:
    0 of 5,608), so the gate never removes an agent detected at its true place."""
    samples = load_data("real-val")
    n = 0
    for start in range(0, len(samples), 32):
        inputs, targets = collate_fn_of(samples)(samples[start : start + 32])
        gate = contradicted(inputs.raster, targets.agent_boxes.float())
        assert not (gate & targets.agent_mask.bool()).any()
        n += int(targets.agent_mask.sum())
    assert n > 1000


def test_gate_acts_in_eval_mode_only_and_needs_the_raster():
    torch.manual_seed(0)
    m = create_model("sparsedrive_base_tiny", agent_free_space_gate=True)
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    m.train()
    raw = m(inputs).agents.logits
    m.eval()
    with torch.no_grad():
        out = m(inputs)
    gated = out.agents.logits
    gate = contradicted(inputs.raster, out.agents.boxes)
    assert gate.any()  # an untrained head's queries stand in the scene's free space
    assert torch.allclose(gated, raw.detach() - SUPPRESS * gate[..., None].float(), atol=1e-4)
    assert PlannerConfig().agent_free_space_gate is False
    with pytest.raises(ConfigError, match="agent_free_space_gate"):
        PlannerConfig(agent_free_space_gate=True, encoder="camera", camera=object())


def test_confirmed_detections_are_raised_to_the_floor_and_nothing_else_moves():
    """Queries 0 and 1 started on reader blobs 0 and 1; query 0 stayed on its blob (raised to
    the floor), query 1 drifted 2 m away (unchanged), query 2 is a dense peak (unchanged), and
    query 3 is confirmed but already above the floor (unchanged). The arg-max class and the other
    classes never change."""
    logits = torch.tensor([[[-3.0, -1.0, -4.0, -5.0], [-2.0, -3.0, -3.0, -3.0], [-2.5, -6.0, -6.0, -6.0], [-6.0, -6.0, 2.0, -6.0]]])
    boxes = torch.zeros(1, 4, 5)
    boxes[0, :, :2] = torch.tensor([[10.0, 0.0], [7.0, 5.0], [0.0, 3.0], [-4.0, -4.0]])
    reader_xy = torch.tensor([[[10.3, 0.2], [5.0, 5.0], [0.0, 0.0], [-4.2, -4.0]]])
    reader_valid = torch.tensor([[True, True, False, True]])
    out = keep_confirmed(logits, boxes, reader_xy, reader_valid)
    p = out.sigmoid()
    assert float(p[0, 0, 1]) == pytest.approx(KEEP_FLOOR, abs=1e-5)  # raised, its best class only
    assert torch.equal(out[0, 0, [0, 2, 3]], logits[0, 0, [0, 2, 3]])
    assert torch.equal(out[0, 1:], logits[0, 1:])
    assert torch.equal(out.argmax(-1), logits.argmax(-1))
    with pytest.raises(ContractError, match="keep_confirmed"):
        keep_confirmed(logits[0], boxes, reader_xy, reader_valid)


def test_keep_acts_in_eval_mode_only_and_needs_reader_proposals():
    """With every class scored low (biases at -6), the eval-mode output is keep_confirmed applied
    to the plain output, and some detections on the scene's blobs are raised; in train mode the
    switch changes nothing."""
    torch.manual_seed(0)
    m = create_model("vad_base_tiny", agent_query_init="dense", agent_reader_proposals_eval=True, agent_reader_keep=True)
    _score_low(m)
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    m.eval()
    with torch.no_grad():
        out = m(inputs)
        m.config = dataclasses.replace(m.config, agent_reader_keep=False)
        plain = m(inputs).agents.logits
        expected = keep_confirmed(plain, out.agents.boxes, *m._agent_reader_proposals(inputs))
    assert torch.allclose(out.agents.logits, expected)
    assert bool((out.agents.logits.sigmoid().amax(-1) >= KEEP_FLOOR - 1e-6).any()) and not torch.equal(out.agents.logits, plain)
    m.config = dataclasses.replace(m.config, agent_reader_keep=True, agent_reader_dedup=True)  # the duplicate rule comes after the keep
    with torch.no_grad():
        both = m(inputs).agents.logits
    assert torch.allclose(both, suppress_duplicates(expected, out.agents.boxes, *m._agent_reader_proposals(inputs)))
    # in training the reader proposals run only with agent_reader_proposals; the rules must not act there
    m = create_model(
        "vad_base_tiny", agent_query_init="dense", agent_reader_proposals=True, agent_reader_keep=True, agent_reader_dedup=True
    )
    _score_low(m)
    m.train()
    outs = []
    for keep in (True, False):
        m.config = dataclasses.replace(m.config, agent_reader_keep=keep, agent_reader_dedup=keep)
        torch.manual_seed(1)
        with torch.no_grad():
            outs.append(m(inputs).agents.logits)
    assert torch.equal(*outs)
    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_keep"):
        PlannerConfig(agent_query_init="dense", agent_reader_keep=True)


def test_duplicates_of_confirmed_detections_are_suppressed_and_nothing_else():
    """Query 0 is confirmed by its blob; query 2 (a dense peak) stands 1.5 m from it: a
    duplicate, suppressed. Query 3 (a dense peak) stands 5 m away: kept. Query 1 started on a
    blob but drifted 3 m off it (unconfirmed) and stands 2.5 m from query 0: kept."""
    logits = torch.zeros(1, 4, 4)
    boxes = torch.zeros(1, 4, 5)
    boxes[0, :, :2] = torch.tensor([[10.0, 0.0], [10.0, 2.5], [11.5, 0.0], [15.0, 0.0]])
    reader_xy = torch.tensor([[[10.2, 0.0], [10.0, 5.5]]])
    reader_valid = torch.tensor([[True, True]])
    assert confirmed(boxes, reader_xy, reader_valid).tolist() == [[True, False, False, False]]
    out = suppress_duplicates(logits, boxes, reader_xy, reader_valid)
    assert torch.equal(out[0, 2], logits[0, 2] - SUPPRESS) and torch.equal(out[0, [0, 1, 3]], logits[0, [0, 1, 3]])
    assert DEDUP_RADIUS == 2.0
    with pytest.raises(ContractError, match="suppress_duplicates"):
        suppress_duplicates(logits[0], boxes, reader_xy, reader_valid)
    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_dedup"):
        PlannerConfig(agent_query_init="dense", agent_reader_dedup=True)
    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_dedup.*agent_reader_keep"):
        PlannerConfig(agent_query_init="dense", agent_reader_proposals_eval=True, agent_reader_dedup=True)  # a confirmed one must be kept


def test_restore_moves_a_drifted_query_back_onto_its_unclaimed_blob_only():
    """Four queries started on four blobs. Query 0 stayed on its blob (confirmed: unchanged).
    Query 1 drifted 3 m off its blob and nothing else stands there: moved back, its yaw and size
    as decoded. Query 2 drifted off, but query 4 (a dense peak, probability 0.6) stands on its
    blob: left alone. Query 3 drifted off and only a weak detection (query 5, probability 0.1)
    stands on its blob: moved back. Invalid blob slots and the dense peaks never move."""
    boxes = torch.zeros(1, 6, 5)
    boxes[0, :, :2] = torch.tensor([[10.0, 0.0], [13.0, 5.0], [0.0, 9.0], [-5.0, 3.0], [0.2, 6.1], [-8.0, 0.1]])
    boxes[0, :, 2:] = torch.tensor([0.3, 4.5, 1.9])
    logit = float(torch.logit(torch.tensor(0.6)))
    logits = torch.full((1, 6, 4), -6.0)
    logits[0, 4, 0] = logit
    logits[0, 5, 3] = float(torch.logit(torch.tensor(0.1)))
    reader_xy = torch.tensor([[[10.2, 0.0], [10.0, 5.0], [0.0, 6.0], [-8.0, 0.0], [0.0, 0.0]]])
    reader_valid = torch.tensor([[True, True, True, True, False]])
    out = restore_unclaimed(boxes, logits, reader_xy, reader_valid)
    assert torch.equal(out[0, 1, :2], reader_xy[0, 1]) and torch.equal(out[0, 3, :2], reader_xy[0, 3])
    assert torch.equal(out[0, [0, 2, 4, 5]], boxes[0, [0, 2, 4, 5]])
    assert torch.equal(out[..., 2:], boxes[..., 2:])
    assert confirmed(out, reader_xy, reader_valid).tolist() == [[True, True, False, True, False, False]]
    # the claim reads the probability: just above 0.4 query 4 still claims blob 2, just below it no longer
    assert CLAIM_SCORE == 0.4
    for p_claim, kept in ((0.41, True), (0.39, False)):
        other = logits.clone()
        other[0, 4, 0] = float(torch.logit(torch.tensor(p_claim)))
        moved = restore_unclaimed(boxes, other, reader_xy, reader_valid)[0, 2, :2]
        assert torch.equal(moved, boxes[0, 2, :2] if kept else reader_xy[0, 2])


def test_only_detections_that_stay_put_claim_a_blob():
    """Two blobs 3 m apart. Query 0 drifted off blob 0; query 1 (strong) drifted off blob 1 onto
    blob 0. Query 1 may itself go back, so it claims nothing: both return to their own blobs. A
    strong query its own blob confirms does claim a neighbouring blob within 1 m: then the
    drifted query of that blob stays where it is."""
    boxes = torch.zeros(1, 2, 5)
    boxes[0, :, :2] = torch.tensor([[0.0, 5.0], [0.2, 0.0]])
    logits = torch.full((1, 2, 4), -6.0)
    logits[0, 1, 0] = 3.0
    reader_xy = torch.tensor([[[0.0, 0.0], [3.0, 0.0]]])
    valid = torch.tensor([[True, True]])
    out = restore_unclaimed(boxes, logits, reader_xy, valid)
    assert torch.equal(out[0, :, :2], reader_xy[0])
    assert confirmed(out, reader_xy, valid).all()
    # query 1 confirmed on its blob at (0.8, 0), within 1 m of blob 0: it accounts for blob 0
    near_xy = torch.tensor([[[0.0, 0.0], [0.8, 0.0]]])
    boxes[0, 1, :2] = torch.tensor([0.7, 0.0])
    out = restore_unclaimed(boxes, logits, near_xy, valid)
    assert torch.equal(out, boxes)
    logits[0, 1, 0] = -6.0  # a weak confirmed neighbour does not account for it
    assert torch.equal(restore_unclaimed(boxes, logits, near_xy, valid)[0, 0, :2], near_xy[0, 0])
    with pytest.raises(ContractError, match="restore_unclaimed"):
        restore_unclaimed(boxes[0], logits, reader_xy, valid)
    with pytest.raises(ContractError, match="restore_unclaimed.claim"):
        restore_unclaimed(boxes, logits, reader_xy, valid, claim=1.0)


def test_restore_acts_in_eval_mode_before_the_keep_and_needs_it():
    """In eval mode the boxes are restore_unclaimed of the plain boxes (and the keep then sees
    the restored queries as confirmed); the motion modes follow the moved boxes; in train mode
    the switch changes nothing; without agent_reader_keep it is refused."""
    torch.manual_seed(0)
    kw = dict(agent_query_init="dense", agent_reader_proposals_eval=True, agent_reader_keep=True, agent_reader_dedup=True)
    m = create_model("vad_base_tiny", agent_reader_restore=True, **kw)
    _score_low(m, centre_push=0.5)  # no detection claims a blob it did not start on, and the queries leave their blobs
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    m.eval()
    with torch.no_grad():
        out = m(inputs)
        m.config = dataclasses.replace(m.config, agent_reader_restore=False)
        plain = m(inputs)
        # the restore reads the logits before the keep and the dedup (no score fusion in this model)
        m.config = dataclasses.replace(m.config, agent_reader_keep=False, agent_reader_dedup=False)
        raw_logits = m(inputs).agents.logits
        m.config = dataclasses.replace(m.config, agent_reader_keep=True, agent_reader_dedup=True)
        reader = m._agent_reader_proposals(inputs)
    expected = restore_unclaimed(plain.agents.boxes, raw_logits, *reader)
    assert not torch.equal(expected, plain.agents.boxes)  # an untrained decoder drifts off some blobs
    assert torch.allclose(out.agents.boxes, expected)
    moved = (out.agents.boxes[..., :2] - plain.agents.boxes[..., :2]).norm(dim=-1) > 0  # [B, A]
    assert bool(confirmed(out.agents.boxes, *reader)[moved].all())
    assert bool((out.agents.logits.sigmoid().amax(-1)[moved] >= KEEP_FLOOR - 1e-6).all())
    assert not torch.allclose(out.agents.motion[moved], plain.agents.motion[moved])
    m.config = dataclasses.replace(m.config, agent_reader_restore=True)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):  # bf16 boxes under autocast
        low = m(inputs).agents.boxes
    assert torch.isfinite(low.float()).all() and bool(confirmed(low.float(), *reader)[moved].all())
    m = create_model("vad_base_tiny", agent_reader_restore=True, **{**kw, "agent_reader_proposals": True})
    m.train()
    outs = []
    for on in (True, False):
        m.config = dataclasses.replace(m.config, agent_reader_restore=on)
        torch.manual_seed(1)
        with torch.no_grad():
            outs.append(m(inputs).agents.boxes)
    assert torch.equal(*outs)
    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_restore.*agent_reader_keep"):
        PlannerConfig(agent_query_init="dense", agent_reader_proposals_eval=True, agent_reader_restore=True)
    with pytest.raises(ConfigError, match="PlannerConfig.agent_reader_restore"):
        PlannerConfig(agent_query_init="dense", agent_reader_restore=True)
