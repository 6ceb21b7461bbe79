"""The training-recipe parts of issue 12: constant-velocity plan prior, dense agent proposals,
segment-distance map positives, encoder stages, and vehicle views of a log."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from uncad.batch import collate
from uncad.data.samples import build_samples
from uncad.data.views import RECORDING_EGO_ID, vehicle_views
from uncad.errors import ConfigError, ContractError
from uncad.geometry import EGO_CENTER_OFFSET
from uncad.model.families import PlannerConfig
from uncad.model.losses import dense_agent_loss
from uncad.model.map_loss import _polyline_distance
from uncad.model.motion import DenseAgentOutput
from uncad.model.planning import constant_velocity
from uncad.model.registry import create_model
from uncad.scene import AgentClass, MapClass, MapElement, Scene, SceneMetadata

RECIPE = dict(encoder_stages=2, map_dense_aux=True, agent_query_init="dense", plan_prior="cv")


def _scene(n_frames: int = 60) -> Scene:
    """Ego driving +x at 5 m/s; agent 0 a car ahead at 8 m/s in the next lane; agent 1 a pedestrian."""
    t = np.arange(n_frames) * 0.1
    ego = np.stack([5.0 * t, np.zeros_like(t)], -1)
    car = np.stack([10.0 + 8.0 * t, np.full_like(t, 3.5)], -1)
    ped = np.stack([np.full_like(t, 20.0), np.full_like(t, -6.0)], -1)
    xy = np.stack([car, ped])
    vel = np.stack([np.tile([8.0, 0.0], (n_frames, 1)), np.zeros((n_frames, 2))])
    lines = [MapElement(MapClass.BOUNDARY, np.array([[-50.0, y], [200.0, y]])) for y in (-2.0, 5.5)]
    return Scene(
        timestamps=t,
        ego_xy=ego,
        ego_yaw=np.zeros(n_frames),
        agent_ids=["car", "ped"],
        agent_cls=np.array([int(AgentClass.VEHICLE), int(AgentClass.PEDESTRIAN)]),
        agent_xy=xy,
        agent_yaw=np.zeros((2, n_frames)),
        agent_size=np.array([[4.5, 1.9], [0.6, 0.6]]),
        agent_vel=vel,
        agent_valid=np.ones((2, n_frames), bool),
        map_elements=lines,
        drivable=None,
        metadata=SceneMetadata(source="procedural", scene_id="hand", licence="test"),
    )


def test_constant_velocity_continues_the_last_displacement():
    hist = torch.tensor([[[-2.0, -0.2], [-1.0, -0.1]]])  # 2 m/s along x, drifting left
    cv = constant_velocity(hist, 6)
    expected = torch.tensor([[[1.0 * k, 0.1 * k] for k in range(1, 7)]])
    assert torch.allclose(cv, expected)


def test_cv_prior_untrained_plan_is_cv_plus_anchor():
    """With prior "cv" and zero anchors, an untrained head (tiny residual init) plans ~ constant velocity."""
    torch.manual_seed(0)
    m = create_model("vad_base_tiny", plan_prior="cv")
    m.set_anchors(np.zeros_like(m.plan_head.anchors.numpy()))
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    out = m(inputs)
    cv = constant_velocity(inputs.ego_history, 6)
    assert (out.plan.traj[:, 2, 0] - cv).abs().max() < 0.2
    # The hand-built ego drives 5 m/s: 2.5 m per 0.5 s step.
    assert torch.allclose(cv[:, -1, 0], torch.full((2,), 15.0), atol=1e-4)


def test_anchor_fit_subtracts_the_prior():
    from uncad.train import SampleList, _init_anchors

    s, _ = build_samples(_scene())
    m = create_model("vad_base_tiny", plan_prior="cv")
    _init_anchors(m, "fit", SampleList(s))
    # Constant-speed ego: the future equals the CV extrapolation, so the fitted offsets are 0.
    assert m.plan_head.anchors[2].abs().max() < 1e-3


def test_dense_agent_loss_is_lowest_for_the_true_heatmap():
    s, _ = build_samples(_scene())
    _, targets = collate(s[3:4])
    h, w = 30, 15
    from uncad.model.encoders import cell_centers

    centres = cell_centers(h, w, ((-30.0, 30.0), (-15.0, 15.0))).reshape(-1, 2)
    gt = targets.agent_boxes[0, targets.agent_mask[0]]
    boxes = torch.zeros(1, h * w, 5)
    boxes[..., 3:] = 1.0

    def loss_with(logit_fn):
        logits = torch.full((1, 4, h * w), -6.0)
        logit_fn(logits)
        return dense_agent_loss(DenseAgentOutput(logits.view(1, 4, h, w), boxes, centres), targets, ((-30.0, 30.0), (-15.0, 15.0)))

    def true_peaks(logits):
        for g, c in zip(gt, targets.agent_cls[0][targets.agent_mask[0]]):
            logits[0, int(c), ((centres - g[:2]) ** 2).sum(-1).argmin()] = 6.0

    def wrong_peaks(logits):
        logits[0, 0, :5] = 6.0

    good, bad, none = loss_with(true_peaks), loss_with(wrong_peaks), loss_with(lambda x: None)
    assert good["cls"] < none["cls"] < bad["cls"]
    assert good["box"] > 0  # boxes are unit squares at the origin, far from the GT


def test_polyline_distance_uses_segments_not_points():
    line = torch.tensor([[[[0.0, 0.0], [10.0, 0.0]]]])  # one 2-point element, 10 m long
    centres = torch.tensor([[5.0, 0.3], [12.0, 0.0], [-1.0, 1.0]])
    d = _polyline_distance(centres, line)[0, :, 0]
    assert torch.allclose(d, torch.tensor([0.3, 2.0, 2.0**0.5]), atol=1e-5)


@pytest.mark.parametrize("family", ["vad", "sparsedrive"])
def test_recipe_model_trains_and_gives_all_losses(family):
    torch.manual_seed(0)
    m = create_model(f"{family}_uncad_tiny", **RECIPE)
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:7])
    out = m(inputs)
    assert out.map.points.shape[1] == m.config.map_queries
    losses = m.loss(out, targets)
    for k in ("det_dense_cls", "det_dense_box", "map_dense_cls", "map_dense_reg"):
        assert torch.isfinite(losses[k]) and losses[k] > 0
    losses["total"].backward()
    assert m.agent_head.dense_cls.weight.grad.abs().sum() > 0
    assert m.map_head.dense_cls.weight.grad.abs().sum() > 0
    assert m.encoder.backbone[-1][0].weight.shape[0] == m.config.dim  # 2 stages -> 30 x 15 tokens
    assert out.aux["agent_dense"].logits.shape[-2:] == (30, 15)


def test_dense_agent_proposals_start_on_the_heatmap_peaks():
    """The queries' initial centres come from the cells with the highest heatmap score."""
    torch.manual_seed(0)
    m = create_model("sparsedrive_base_tiny", agent_query_init="dense", encoder_stages=2)
    with torch.no_grad():
        m.agent_head.dense_cls.weight.zero_()
        m.agent_head.dense_cls.bias.fill_(-5.0)
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:4])
    feats = m.encoder(inputs)
    bev = feats.bev
    # Put a strong peak in cell (row 20, col 7) by hand through a bias image.
    hooked = torch.full((1, 4, 30, 15), -5.0)
    hooked[0, 0, 20, 7] = 5.0
    m.agent_head.dense_cls.forward = lambda x: hooked  # type: ignore[method-assign]
    q, ref_logit, _, dense = m.agent_head._dense_init(feats)
    first = torch.sigmoid(ref_logit[0, 0])
    centre = feats.cell_centers()[20, 7]
    assert bev.shape[-2:] == (30, 15)
    got = torch.stack([first[0] * 60 - 30, first[1] * 30 - 15])
    assert torch.allclose(got, centre + dense.boxes[0, 20 * 15 + 7, :2] - centre, atol=0.05)


def test_bad_recipe_values_name_the_key():
    with pytest.raises(ConfigError, match="plan_prior|PlanHeadConfig.prior"):
        create_model("vad_base_tiny", plan_prior="linear")
    with pytest.raises(ConfigError, match="agent_query_init|AgentHeadConfig.query_init"):
        create_model("vad_base_tiny", agent_query_init="random")
    with pytest.raises(ConfigError, match="encoder_stages"):
        PlannerConfig(encoder_stages=7)
    with pytest.raises(ConfigError, match="map_head_mode"):
        PlannerConfig(map_head_mode="deformable")


def test_vehicle_views_swap_the_ego():
    scene = _scene()
    views = vehicle_views(scene)
    assert [v.metadata.extra["view_of"] for v in views] == ["car"]  # the pedestrian is not a vehicle
    v = views[0]
    assert v.metadata.scene_id == "hand~car" and v.metadata.extra["log"] == "hand"
    # The view's ego is the car's reference point: its box centre shifted back along the heading.
    assert np.allclose(v.ego_xy, scene.agent_xy[0] - [EGO_CENTER_OFFSET, 0.0])
    rec = v.agent_ids.index(RECORDING_EGO_ID)
    assert "car" not in v.agent_ids
    assert np.allclose(v.agent_xy[rec], scene.ego_xy + [EGO_CENTER_OFFSET, 0.0])
    assert np.allclose(v.agent_vel[rec], [5.0, 0.0])
    samples, _ = build_samples(v)
    s = samples[5]
    # The car drives 8 m/s: 4 m per 0.5 s step. At time t the recording ego's box centre
    # (5 t + 0.5) lies 9 + 3 t behind the view's ego point (10 + 8 t - 0.5) and 3.5 m to its right.
    assert np.allclose(s.targets.ego_future[0], [4.0, 0.0], atol=1e-5)
    t = s.meta.timestamp
    assert np.abs(s.targets.agent_boxes[:, :2] - [-9.0 - 3.0 * t, -3.5]).max(-1).min() < 1e-4


def test_vehicle_views_of_a_real_training_log():
    from uncad.data.splits import load_scenes

    base = load_scenes("real-train")[0]
    views = vehicle_views(base)
    assert views, "a real log has tracked vehicles"
    for v in views[:5]:
        assert v.metadata.extra["log"] == str(base.metadata.extra.get("log", base.metadata.scene_id))
        assert len(v.map_elements) == len(base.map_elements)
        assert v.num_frames >= 16


def test_views_spec_is_refused_nested():
    from uncad.data.splits import load_scenes

    with pytest.raises(ConfigError, match="views:SPEC"):
        load_scenes("views:")
    with pytest.raises(ConfigError, match="views:SPEC"):
        load_scenes("views:views:real-train")


def test_offset_field_target_points_to_the_nearest_line():
    """A perfect field (the true vectors) scores 0 loss; a zero field scores the mean distance / range."""
    from uncad.model.map_head import DenseMapOutput
    from uncad.model.map_loss import MapLossConfig, _field_loss

    s, _ = build_samples(_scene())
    _, targets = collate(s[3:4])
    from uncad.model.encoders import cell_centers

    centres = cell_centers(30, 15, ((-30.0, 30.0), (-15.0, 15.0))).reshape(-1, 2)
    gt, gcls, gmask = targets.map_points, targets.map_cls.long(), targets.map_mask
    d, near = _polyline_distance(centres, gt, nearest=True)
    assert torch.allclose((near - centres[None, :, None]).norm(dim=-1), d, atol=2e-3)  # cdist uses the matmul form
    # Two boundaries at y = -2 and y = 5.5 (ego frame): the true field of a cell at y is vertical.
    bd = int(MapClass.BOUNDARY)
    truth = torch.zeros(1, 3, centres.shape[0], 2)
    y = centres[:, 1]
    nearest_y = torch.where((y - (-2.0)).abs() < (y - 5.5).abs(), -2.0, 5.5)
    truth[0, bd, :, 1] = nearest_y - y
    dense = DenseMapOutput(
        logits=torch.zeros(1, 3, centres.shape[0]),
        points=torch.zeros(1, centres.shape[0], 20, 2),
        centres=centres,
        cell=(2.0, 2.0),
        field=truth,
    )
    cfg = MapLossConfig()
    assert float(_field_loss(dense, d, near, gcls, gmask, cfg)) < 0.05  # densified points: the nearest lies <= 0.4 m along x
    zero = DenseMapOutput(dense.logits, dense.points, centres, (2.0, 2.0), torch.zeros_like(truth))
    assert float(_field_loss(zero, d, near, gcls, gmask, cfg)) > 0.2


def test_offset_field_needs_the_dense_head():
    with pytest.raises(ConfigError, match="map_offset_field"):
        PlannerConfig(map_offset_field=True)
    m = create_model("sparsedrive_uncad_tiny", **RECIPE, map_offset_field=True)
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:6])
    losses = m.loss(m(inputs), targets)
    assert torch.isfinite(losses["map_dense_field"]) and losses["map_dense_field"] > 0


def test_plan_ego_skip_reaches_the_output_and_is_off_by_default():
    assert create_model("vad_base_tiny").plan_head.ego_skip is None
    torch.manual_seed(0)
    m = create_model("vad_base_tiny", plan_ego_skip=True)
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:5])
    out = m(inputs)
    m.loss(out, targets)["plan_reg"].backward()
    assert m.plan_head.ego_skip.layers[0].weight.grad.abs().sum() > 0
    # a different history changes the plan through the skip even with attention frozen out
    faster = dataclasses.replace(inputs, ego_history=inputs.ego_history * 2.0)
    with torch.no_grad():
        assert not torch.allclose(m(faster).plan.traj, out.plan.traj)


def _decelerating_examples(n: int = 600, seed: int = 0):
    """Ego status whose future is a known function of it: each car brakes at 1 m/s^2 from its
    speed (2 .. 14 m/s along x); the history is at -1.0 / -0.5 s. Command straight."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(2.0, 14.0, n)
    t = np.arange(1, 7) * 0.5
    fut = np.stack([v[:, None] * t - 0.5 * t**2, np.zeros((n, 6))], -1).astype(np.float32)
    hist = np.stack([np.stack([-2 * 0.5 * v - 0.5, np.zeros(n)], -1), np.stack([-0.5 * v - 0.125, np.zeros(n)], -1)], 1).astype(np.float32)
    return hist, np.full(n, 2, np.int64), fut, np.ones((n, 6), bool)


def test_ego_mlp_prior_is_fitted_then_frozen_and_anchors_are_the_residual():
    """prior "ego_mlp": the fitted prior explains a braking future that constant velocity misses;
    the anchors are fitted on what is left (~0); the prior gets no gradient from the planner loss."""
    from uncad.model.planning import fit_plan_priors

    torch.manual_seed(0)
    m = create_model("vad_base_tiny", plan_prior="ego_mlp")
    hist, cmd, fut, mask = _decelerating_examples()
    info = fit_plan_priors(m.plan_head, hist, cmd, fut, mask, prior_steps=1500)
    org = m.plan_head.origin(torch.from_numpy(hist[:50]))[:, 2].numpy()
    cv = constant_velocity(torch.from_numpy(hist[:50]), 6).numpy()
    err_prior, err_cv = np.abs(org - fut[:50]).max(), np.abs(cv - fut[:50]).max()
    assert err_cv > 3.0 and err_prior < 0.5, (err_prior, err_cv)  # braking 1 m/s^2 over 3 s: CV is 4.5 m long
    assert np.abs(m.plan_head.anchors[2].numpy()).max() < 0.5 and info["prior_train_l2"] < 0.5
    assert not any(p.requires_grad for p in m.plan_head.prior_net.parameters())
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:5])
    m.loss(m(inputs), targets)["total"].backward()
    assert all(p.grad is None for p in m.plan_head.prior_net.parameters())
    assert any(p.grad is not None for p in m.plan_head.traj.parameters())


def test_every_planner_of_one_seed_gets_the_ego_mlp_baselines_prior():
    """The prior's fit depends on the examples and the seed only: two planners of different
    families, built after different amounts of randomness, end with bit-identical prior
    networks, equal to the ego-status MLP baseline fitted on the same examples (so DE
    differences between planners of one seed are not prior-fit noise, and model - MLP is what
    the planner adds to ego status)."""
    from uncad.model.ego_status import train_ego_mlp
    from uncad.model.planning import fit_plan_priors

    hist, cmd, fut, mask = _decelerating_examples(200)
    torch.manual_seed(1)
    a = create_model("vad_base_tiny", plan_prior="ego_mlp")
    torch.randn(1000)  # other random draws before the second model is built
    b = create_model("sparsedrive_base_tiny", plan_prior="ego_mlp")
    for m in (a, b):
        fit_plan_priors(m.plan_head, hist, cmd, fut, mask, seed=3, prior_steps=60)
    baseline, _ = train_ego_mlp(hist, cmd, fut, mask, steps=60, seed=3)
    for pa, pb, pc in zip(a.plan_head.prior_net.parameters(), b.plan_head.prior_net.parameters(), baseline.parameters()):
        assert torch.equal(pa, pb) and torch.equal(pa, pc)
    fit_plan_priors(a.plan_head, hist, cmd, fut, mask, seed=4, prior_steps=60)  # another seed: another prior
    assert not torch.equal(a.plan_head.prior_net.net[0].weight, b.plan_head.prior_net.net[0].weight)


def test_score_prior_prefers_the_commonest_winner_and_survives_a_checkpoint(tmp_path):
    """score_prior: logit_prior is the log-frequency of each anchor winning; an untrained head
    ranks modes by it; the prior and the fitted prior network round-trip through a checkpoint."""
    from uncad import checkpoint as ck
    from uncad.model.planning import fit_plan_priors

    torch.manual_seed(0)
    ov = dict(plan_prior="ego_mlp", plan_score_prior=True, plan_modes=3)
    m = create_model("sparsedrive_base_tiny", **ov)
    hist, cmd, fut, mask = _decelerating_examples(300)
    # Two clusters of residual behind a common one: 200 on the prior, 100 pushed 6 m left.
    fut = fut.copy()
    fut[200:, :, 1] += np.linspace(1.0, 6.0, 6)
    info = fit_plan_priors(m.plan_head, hist, cmd, fut, mask, prior_steps=200)
    lp = m.plan_head.logit_prior[2]
    assert np.isclose(torch.logsumexp(lp, 0).item(), 0.0, atol=1e-5)
    assert sum(info["winner_counts"][2]) == 300 + 3  # add-one smoothing
    assert lp.max() > np.log(0.5)  # the common cluster holds ~2/3 of the winners
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    out = m(inputs)
    assert (out.plan.logits[:, 2].argmax(-1) == lp.argmax()).all()
    folder = ck.save_checkpoint(tmp_path / "ck", m, ck.model_identity(m, "sparsedrive_base_tiny", ov), step=0, epoch=0)
    m2, _ = ck.load_registered_model(folder)
    assert torch.equal(m2.plan_head.logit_prior, m.plan_head.logit_prior)
    assert torch.equal(m2.plan_head.prior_net.net[0].weight, m.plan_head.prior_net.net[0].weight)
    assert torch.allclose(m2(inputs).plan.traj, m.eval()(inputs).plan.traj)


def test_plan_prior_and_score_prior_are_off_by_default_and_checked():
    m = create_model("vad_base_tiny")
    assert m.plan_head.prior_net is None and not hasattr(m.plan_head, "logit_prior")
    with pytest.raises(ConfigError, match="prior"):
        create_model("vad_base_tiny", plan_prior="ego")


def test_reader_queries_start_on_the_lines_the_reader_traces_in_the_input():
    """map_query_init="reader": the first reader_queries references are the reader's elements of
    the *input* raster (normalised), empty reader slots and the other queries keep the learned
    anchors; the proposals come from InputBatch alone."""
    from uncad.map_reader import MapReaderConfig, read_maps
    from uncad.model.layers import normalise_xy

    torch.manual_seed(0)
    m = create_model("vad_uncad_tiny", map_query_init="reader", map_reader_queries=4)
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    pts, scores = m._reader_proposals(inputs)
    ref_pts, ref_scores = read_maps(inputs.raster.numpy(), MapReaderConfig(max_elements=4))
    assert np.allclose(pts.numpy(), ref_pts) and np.allclose(scores.numpy(), ref_scores)
    assert (scores.amax(-1) > 0).any(), "the hand-built scene's boundaries must be read"
    head = m.map_head
    q0 = head.query.weight.unsqueeze(0).expand(2, -1, -1)
    a0 = head.anchors.unsqueeze(0).expand(2, -1, -1, -1)
    q, ref = head._reader_init(q0, a0, (pts, scores))
    used = scores.amax(-1) > 0
    got = ref.sigmoid()[:, :4]
    want = normalise_xy(pts, head.cfg.roi).clamp(0.01, 0.99)
    assert torch.allclose(got[used], want[used], atol=1e-3)
    assert torch.equal(ref[:, :4][~used], a0[:, :4][~used]) and torch.equal(ref[:, 4:], a0[:, 4:])
    assert torch.equal(q[:, 4:], q0[:, 4:]) and not torch.equal(q[:, :4][used], q0[:, :4][used])
    out = m(inputs)  # the full forward runs with the reader
    assert out.map.points.shape[1] == head.cfg.num_queries


def test_reader_init_values_are_checked():
    from uncad.model.camera import CameraEncoderConfig

    with pytest.raises(ConfigError, match="reader_queries"):
        create_model("vad_uncad_tiny", map_query_init="reader", map_reader_queries=0)
    with pytest.raises(ConfigError, match="map_query_init"):
        PlannerConfig(map_query_init="reader", encoder="camera", camera=CameraEncoderConfig())


def _two_peak_heatmap():
    """A 5 x 5 heatmap with a strong cell (2, 2) and a weaker neighbour (2, 3)."""
    score = torch.full((1, 1, 5, 5), -5.0)
    score[0, 0, 2, 2], score[0, 0, 2, 3] = 3.0, 2.0
    return score


def test_centre_suppression_keeps_neighbours_that_point_at_two_agents():
    """Two agents 3 m apart fall in neighbouring 2 m cells: the 3x3 maximum proposes one, the
    centre-aware suppression proposes both; two cells pointing at one agent stay one proposal."""
    from uncad.model.motion import proposal_peaks

    score = _two_peak_heatmap()
    centre = torch.zeros(1, 25, 2)
    centre[0, 2 * 5 + 2], centre[0, 2 * 5 + 3] = torch.tensor([0.0, 0.0]), torch.tensor([0.0, 3.0])
    cell = proposal_peaks(score, centre, "cell")
    both = proposal_peaks(score, centre, "centre", radius=1.0)
    assert bool(cell[0, 0, 2, 2]) and not bool(cell[0, 0, 2, 3])
    assert bool(both[0, 0, 2, 2]) and bool(both[0, 0, 2, 3])
    centre[0, 2 * 5 + 3] = torch.tensor([0.0, 0.4])  # the weaker cell points at the same agent
    one = proposal_peaks(score, centre, "centre", radius=1.0)
    assert bool(one[0, 0, 2, 2]) and not bool(one[0, 0, 2, 3])
    # away from the peaks every cell is its own proposal candidate under both rules
    assert bool(cell[0, 0, 0, 0]) and bool(both[0, 0, 0, 0])


def test_class_suppression_uses_the_stronger_cells_class_radius():
    """Per-class radii (vehicle 1.5 m, cone 0.5 m): two cones 1 m apart in neighbouring cells
    both propose; two cells on one car 1 m apart do not; a cone beside a car both propose, and
    a weaker car cell 2.5 m beside a stronger car cell proposes too (a parked row)."""
    from uncad.model.motion import proposal_peaks

    score = _two_peak_heatmap()
    centre = torch.zeros(1, 25, 2)
    weak = 2 * 5 + 3  # the weaker cell (2, 3); the stronger is (2, 2)
    centre[0, weak] = torch.tensor([0.0, 1.0])

    def peaks(cls_strong: int, cls_weak: int) -> tuple[bool, bool]:
        radius = torch.full((1, 1, 5, 5), 0.5)
        radii = {0: 1.5, 3: 0.5}
        radius[0, 0, 2, 2], radius[0, 0, 2, 3] = radii[cls_strong], radii[cls_weak]
        p = proposal_peaks(score, centre, "class", radius)
        return bool(p[0, 0, 2, 2]), bool(p[0, 0, 2, 3])

    assert peaks(3, 3) == (True, True)  # cones 1 m apart: two proposals
    assert peaks(0, 0) == (True, False)  # one car seen by two cells: one
    assert peaks(3, 0) == (True, True)  # a car 1 m beside a stronger cone: the cone's radius decides
    assert peaks(0, 3) == (True, False)  # a cone within a stronger car's 1.5 m: suppressed
    centre[0, weak] = torch.tensor([0.0, 2.5])
    assert peaks(0, 0) == (True, True)  # two cars parked side by side: two
    with pytest.raises(ContractError, match="nms='class' needs radius"):
        proposal_peaks(score, centre, "class", 1.0)


def test_class_suppression_proposes_a_row_of_cones_the_cell_maximum_does_not():
    """The decoder's dense proposals on a BEV map whose heatmap shows a row of five cones, one per
    2 m cell, and a car two cells beside them: the 3x3 maximum proposes one cone (each cone's
    cell has a stronger neighbour) and the car; the per-class rule proposes all five and the car."""
    from uncad.model.encoders import SceneFeatures
    from uncad.model.motion import AgentDecoder, AgentHeadConfig

    roi = ((-30.0, 30.0), (-15.0, 15.0))
    h, w, d = 30, 15, 16
    cones, car = [(r, 7) for r in range(10, 15)], (12, 10)
    bev = torch.zeros(1, d, h, w)
    for k, (r, c) in enumerate(cones):
        bev[0, 0, r, c] = 3.0 - 0.1 * k
    bev[0, 1, car[0], car[1]] = 3.0
    found = {}
    for nms in ("cell", "class"):
        cfg = AgentHeadConfig(dim=d, heads=2, ffn=32, layers=1, num_queries=8, query_init="dense", roi=roi, proposal_nms=nms)
        dec = AgentDecoder(cfg)
        with torch.no_grad():
            dec.dense_cls.weight.zero_()
            dec.dense_cls.bias.fill_(-6.0)
            dec.dense_cls.weight[int(AgentClass.OTHER), 0] = 1.0
            dec.dense_cls.weight[int(AgentClass.VEHICLE), 1] = 1.0
            dec.dense_reg.weight.zero_()  # every cell regresses its own centre
        tokens = bev.flatten(2).transpose(1, 2)
        _, ref_logit, _, _ = dec._dense_init(SceneFeatures(tokens=tokens, pos=torch.zeros_like(tokens), bev=bev, bev_extent=roi))
        from uncad.model.layers import denormalise_xy

        xy = denormalise_xy(ref_logit.sigmoid(), roi)[0]  # [A, 2] proposed centres, metres
        centres = SceneFeatures(tokens=tokens, pos=tokens, bev=bev, bev_extent=roi).cell_centers()
        found[nms] = [float((xy - centres[r, c]).norm(dim=-1).min()) < 0.1 for r, c in cones + [car]]
    assert sum(found["cell"][:5]) == 1 and found["cell"][5]
    assert all(found["class"])


def test_dense_box_radius_regresses_the_cells_near_an_agent():
    """With boxes right only at the GT peak cells, the box loss is 0 for the peak-only rule and
    positive once the neighbouring cells (within the radius) must regress the agent too."""
    s, _ = build_samples(_scene())
    _, targets = collate(s[3:4])
    h, w = 30, 15
    roi = ((-30.0, 30.0), (-15.0, 15.0))
    from uncad.model.encoders import cell_centers

    centres = cell_centers(h, w, roi).reshape(-1, 2)
    gt = targets.agent_boxes[0, targets.agent_mask[0]]
    boxes = torch.zeros(1, h * w, 5)
    boxes[..., 3:] = 1.0
    for g in gt:
        boxes[0, ((centres - g[:2]) ** 2).sum(-1).argmin()] = g
    dense = DenseAgentOutput(torch.full((1, 4, h, w), -6.0), boxes, centres)
    peak_only = dense_agent_loss(dense, targets, roi)
    near = dense_agent_loss(dense, targets, roi, box_radius=2.5)
    assert peak_only["box"] < 1e-5 and near["box"] > 0.1
    # every cell regressing its nearest GT's box: 0 again
    d2 = ((centres[:, None] - gt[None, :, :2]) ** 2).sum(-1)
    boxes_all = gt[d2.argmin(1)].unsqueeze(0)
    assert dense_agent_loss(DenseAgentOutput(dense.logits, boxes_all, centres), targets, roi, box_radius=2.5)["box"] < 1e-5


def test_bad_proposal_settings_name_the_key():
    with pytest.raises(ConfigError, match="AgentHeadConfig.proposal_nms"):
        create_model("vad_base_tiny", agent_query_init="dense", agent_proposal_nms="soft")
    with pytest.raises(ConfigError, match="AgentHeadConfig.proposal_radius"):
        create_model("vad_base_tiny", agent_proposal_radius=0.0)
    with pytest.raises(ConfigError, match="AgentHeadConfig.proposal_radii"):
        create_model("vad_base_tiny", agent_proposal_radii=[1.5, 0.5, 1.5])
    with pytest.raises(ConfigError, match="AgentHeadConfig.proposal_radii"):
        create_model("vad_base_tiny", agent_proposal_radii=[1.5, 0.5, 1.5, -1.0])
    from uncad.model.motion import AgentHeadConfig

    with pytest.raises(ConfigError, match="AgentHeadConfig.reader_radius"):
        AgentHeadConfig(reader_radius=0.0)
    from uncad.model.losses import LossConfig

    with pytest.raises(ConfigError, match="LossConfig.dense_box_radius"):
        LossConfig(dense_box_radius=-1.0)


def test_fine_dense_head_proposes_agents_three_metres_apart():
    """With agent_dense_fine the heatmap has 1 m cells (60 x 30): two heatmap peaks 3 m apart are
    both proposed (on the 2 m grid they are neighbours and the 3x3 maximum keeps one), and the
    losses train the fused first-stage features."""
    torch.manual_seed(0)
    m = create_model("vad_uncad_tiny", **RECIPE, agent_velocity=True, agent_dense_fine=True)
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:5])
    out = m(inputs)
    dense = out.aux["agent_dense"]
    assert dense.logits.shape[-2:] == (60, 30) and dense.centres.shape == (1800, 2)
    assert torch.allclose(dense.centres[0], torch.tensor([-29.5, -14.5]))
    losses = m.loss(out, targets)
    losses["total"].backward()
    assert m.agent_head.dense_fuse[0].weight.grad.abs().sum() > 0
    assert m.encoder.backbone[1][0].weight.grad.abs().sum() > 0
    feats = m.encoder(inputs)
    hooked = torch.full((2, 4, 60, 30), -5.0)
    hooked[:, 0, 40, 10], hooked[:, 0, 43, 10] = 5.0, 4.0  # cells 3 m apart along x
    m.agent_head.dense_cls.forward = lambda x: hooked  # type: ignore[method-assign]
    _, ref_logit, _, dense = m.agent_head._dense_init(feats)
    first_two = (torch.sigmoid(ref_logit[0, :2, 0]) * 60 - 30).sort().values
    expect = torch.stack([dense.boxes[0, 40 * 30 + 10, 0], dense.boxes[0, 43 * 30 + 10, 0]]).sort().values
    assert torch.allclose(first_two, expect, atol=0.05)


def test_fine_dense_head_needs_the_raster_first_stage():
    with pytest.raises(ConfigError, match="agent_dense_fine"):
        PlannerConfig(agent_dense_fine=True, agent_query_init="dense", encoder_stages=1)
    with pytest.raises(ConfigError, match="agent_dense_fine"):
        PlannerConfig(agent_dense_fine=True, encoder_stages=2)


def test_score_fusion_folds_in_the_heatmap_score():
    """Known by construction: p_dec 0.2 and p_heat 0.8 give 0.8 under "max" and 0.4 under
    "geomean"; the arg-max class never changes; "decoder" is the identity."""
    from uncad.model.motion import fuse_scores

    logit = lambda p: float(np.log(p / (1 - p)))  # noqa: E731
    logits = torch.tensor([[[logit(0.2), logit(0.1), logit(0.05), logit(0.05)]]])
    heat = torch.tensor([[logit(0.8)]])
    assert torch.equal(fuse_scores(logits, heat, "decoder"), logits)
    mx = fuse_scores(logits, heat, "max").sigmoid()[0, 0]
    assert torch.allclose(mx, torch.tensor([0.8, 0.1, 0.05, 0.05]), atol=1e-6)
    gm = fuse_scores(logits, heat, "geomean").sigmoid()[0, 0]
    assert torch.allclose(gm, torch.tensor([0.4, 0.8**0.5 * 0.1**0.5, 0.2, 0.2]), atol=1e-5)
    assert int(gm.argmax()) == int(mx.argmax()) == 0
    low = fuse_scores(logits, torch.tensor([[-1e4]]), "max")  # a suppressed proposal adds nothing
    assert torch.allclose(low, logits)


def test_score_fusion_is_eval_only_and_reads_the_proposals():
    torch.manual_seed(0)
    m = create_model("vad_uncad_tiny", **RECIPE, agent_score_fusion="max")
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    m.eval()
    with torch.no_grad():
        out = m(inputs)
        dense = out.aux["agent_dense"]
        raw = m.agent_head(m.encoder(inputs)).final.logits
    assert dense.proposal_logits.shape == raw.shape[:2]
    assert torch.allclose(
        out.agents.logits.sigmoid().amax(-1), torch.maximum(raw.sigmoid().amax(-1), dense.proposal_logits.sigmoid()), atol=1e-6
    )
    m.train()
    assert torch.allclose(m(inputs).agents.logits, m.agent_head(m.encoder(inputs)).final.logits)
    with pytest.raises(ConfigError, match="agent_score_fusion"):
        PlannerConfig(agent_score_fusion="max")  # learned agent queries have no proposals
    with pytest.raises(ConfigError, match="agent_score_fusion"):
        PlannerConfig(agent_score_fusion="mean", agent_query_init="dense")


def test_reader_proposals_eval_start_the_queries_on_the_blobs_in_eval_mode_only():
    """The eval-only variant: the same queries as agent_reader_proposals in eval mode (the car
    and the pedestrian are blobs of the raster), the dense peaks alone while training, so the
    switch can be set on a checkpoint trained without it (EVAL_ONLY_SWITCHES)."""
    from uncad.model.families import EVAL_ONLY_SWITCHES

    torch.manual_seed(0)
    m = create_model("vad_uncad_tiny", **RECIPE, agent_reader_proposals_eval=True)
    s, _ = build_samples(_scene())
    inputs, _ = collate(s[3:5])
    reader = m._agent_reader_proposals(inputs)
    assert reader[1].sum(-1).tolist() == [2, 2]  # two blobs per sample
    m.eval()
    with torch.no_grad():
        feats = m.encoder(inputs)
        out = m(inputs)
        with_reader, plain = m.agent_head(feats, reader).final.boxes, m.agent_head(feats).final.boxes
    assert torch.allclose(out.agents.boxes, with_reader) and not torch.allclose(with_reader, plain)
    m.train()
    assert torch.allclose(m(inputs).agents.boxes, m.agent_head(m.encoder(inputs)).final.boxes)
    assert EVAL_ONLY_SWITCHES["agent_reader_proposals_eval"] == (False, True)
    assert "agent_reader_proposals" not in EVAL_ONLY_SWITCHES  # it changes what training sees
    with pytest.raises(ConfigError, match="agent_reader_proposals_eval"):
        PlannerConfig(agent_reader_proposals_eval=True)  # learned agent queries have no dense proposals


def _plan_head_on_straight_and_left_paths(**kw):
    """A PlanHead with no prior whose modes are hand-set anchors: command 0 drives 2 m per step
    straight ahead, command 1 drives 2 m per step to the left (+y), command 2 stands still."""
    from uncad.model.planning import PlanHead, PlanHeadConfig

    head = PlanHead(PlanHeadConfig(modes=1, bev_sample=True, **kw))
    k = torch.arange(1, 7, dtype=torch.float32)[:, None] * 2.0
    anchors = torch.stack([torch.cat([k, torch.zeros_like(k)], 1), torch.cat([torch.zeros_like(k), k], 1), torch.zeros(6, 2)])
    head.set_anchors(anchors[:, None])
    return head


def test_plan_bev_sample_points_follow_each_path_and_its_left_normal():
    head = _plan_head_on_straight_and_left_paths(bev_sample_lateral=(-1.0, 0.0, 1.5))
    pts = head.path_points(torch.zeros(1, 2, 2))[0, :, 0]  # [3, T + 1, L, 2]
    assert pts.shape == (3, 7, 3, 2)
    torch.testing.assert_close(pts[0, 3], torch.tensor([[6.0, -1.0], [6.0, 0.0], [6.0, 1.5]]))  # straight: left = +y
    torch.testing.assert_close(pts[1, 3], torch.tensor([[1.0, 6.0], [0.0, 6.0], [-1.5, 6.0]]))  # heading +y: left = -x
    torch.testing.assert_close(pts[1, 0], torch.tensor([[1.0, 0.0], [0.0, 0.0], [-1.5, 0.0]]))  # the pose takes the first step's heading
    torch.testing.assert_close(pts[2, 4], torch.tensor([[0.0, -1.0], [0.0, 0.0], [0.0, 1.5]]))  # standing: x ahead


def test_plan_bev_sample_reads_the_features_on_its_path_only():
    from uncad.model.encoders import SceneFeatures

    torch.manual_seed(0)
    head = _plan_head_on_straight_and_left_paths(bev_sample_lateral=(0.0,)).eval()
    h, w, d = 30, 15, head.cfg.dim
    extent = ((-30.0, 30.0), (-15.0, 15.0))
    hist = torch.zeros(1, 2, 2)
    one = torch.zeros(1, 1, d)  # one zero agent and map query (attention over no keys is undefined)
    args = (hist, one, one, one, one)

    def lit(x: float, y: float) -> SceneFeatures:
        """BEV features that are 0 except the cell holding metric point (x, y)."""
        bev = torch.zeros(1, d, h, w)
        bev[0, :, int((x + 30.0) // 2.0), int((y + 15.0) // 2.0)] = 5.0
        return SceneFeatures(torch.zeros(1, h * w, d), torch.zeros(1, h * w, d), bev, extent)

    def reads(x: float, y: float) -> list:
        """Which commands' path features see the lit cell."""
        return (head.path_features(lit(x, y), hist)[0].abs().amax(1) > 0).tolist()

    assert reads(9.0, 0.0) == [True, False, False]  # 9 m ahead: on the straight path only
    assert reads(0.5, 9.0) == [False, True, False]  # 9 m to the left: the left turn only
    assert reads(0.5, 0.0) == [True, True, True]  # the current pose: every path starts there
    assert reads(-20.0, -12.0) == [False, False, False]  # behind and right of every path
    with torch.no_grad():  # and what a path reads reaches the plans
        on, off = head(*args, bev=lit(9.0, 0.0)).traj, head(*args, bev=lit(-20.0, -12.0)).traj
        assert torch.isfinite(on).all() and torch.isfinite(off).all() and not torch.allclose(on, off)
    with pytest.raises(ContractError, match="bev"):
        head(*args)


def test_plan_bev_sample_is_off_by_default_and_checked():
    from uncad.model.planning import PlanHeadConfig

    assert not hasattr(create_model("vad_base_tiny").plan_head, "bev_in")
    assert hasattr(create_model("vad_base_tiny", plan_bev_sample=True).plan_head, "bev_in")
    for bad in ((), (0.0, 30.0), ("1",)):
        with pytest.raises(ConfigError, match="PlanHeadConfig.bev_sample_lateral"):
            PlanHeadConfig(bev_sample_lateral=bad)
    with pytest.raises(ConfigError, match="plan_bev_sample"):
        create_model("vad_base_tiny", plan_bev_sample="yes")


def test_plan_map_geometry_measures_the_predicted_lines_beside_each_path():
    """Predicted dividers 1.5 m left and 2.0 m right of the x axis and a boundary 5 m left, all
    along x; a score-0.1 divider 0.5 m left that must not count. The straight path reads 1.5 /
    2.0 m to the dividers and 5 m / none (the cap) to the boundaries at every point; the path
    that turns left crosses the 5 m boundary (read at 4 and 6 m, beside it within the window)
    and from 8 m on has no line within 2 m along it: the cap."""
    from uncad.model.planning import MAP_GEOMETRY_CAP
    from uncad.predictions import MapPrediction

    head = _plan_head_on_straight_and_left_paths()
    x = torch.linspace(-10.0, 30.0, 20)
    line = lambda y: torch.stack([x, torch.full_like(x, y)], -1)  # noqa: E731
    pts = torch.stack([line(1.5), line(-2.0), line(5.0), line(0.5)])[None]  # [1, 4, 20, 2]
    logit = lambda p: torch.logit(torch.tensor(p))  # noqa: E731
    logits = torch.full((1, 4, 3), -9.0)
    logits[0, 0, 0] = logits[0, 1, 0] = logit(0.9)  # dividers
    logits[0, 2, 2] = logit(0.8)  # boundary
    logits[0, 3, 0] = logit(0.1)  # a divider the head is not sure of
    g = head.path_geometry(MapPrediction(points=pts, logits=logits), torch.zeros(1, 2, 2))[0, :, 0]  # [3, T + 1, 4]
    torch.testing.assert_close(g[0], torch.tensor([1.5, 2.0, 5.0, MAP_GEOMETRY_CAP]).expand(7, 4), atol=1e-5, rtol=0)
    torch.testing.assert_close(g[2], torch.tensor([1.5, 2.0, 5.0, MAP_GEOMETRY_CAP]).expand(7, 4), atol=1e-5, rtol=0)  # standing
    assert (g[1, 2:4, 2] < 2.0).all() and (g[1, 4:] == MAP_GEOMETRY_CAP).all()
    from uncad.model.planning import PlanHead, PlanHeadConfig

    d = head.cfg.dim
    with pytest.raises(ContractError, match="map_pred"):
        PlanHead(PlanHeadConfig(modes=1, map_geometry=True))(
            torch.zeros(1, 2, 2), torch.zeros(1, 0, d), torch.zeros(1, 0, d), torch.zeros(1, 1, d), torch.zeros(1, 1, d)
        )


def test_plan_head_switches_reach_a_full_planner_forward():
    """All three plan-head trial switches on in one tiny planner: it runs end to end, its plans
    are finite, the GELU reaches the head's MLPs and the loss reaches the new layers."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    m = create_model("vad_base_tiny", plan_activation="gelu", plan_bev_sample=True, plan_map_geometry=True)
    assert m.plan_head.traj.act is F.gelu and m.plan_head.score.act is F.gelu
    s, _ = build_samples(_scene())
    inputs, targets = collate(s[3:5])
    out = m(inputs)
    assert torch.isfinite(out.plan.traj).all()
    m.loss(out, targets)["plan_reg"].backward()
    assert m.plan_head.bev_in[0].weight.grad.abs().sum() > 0 and m.plan_head.geometry_in.layers[0].weight.grad.abs().sum() > 0
