"""MUE: Laplace scale/NLL, map decoder (global and sampling), uncertainty encoder, map losses."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model_fixtures import ego_only_targets

from uncad.batch import collate
from uncad.config import from_dict
from uncad.errors import ConfigError, ContractError
from uncad.geometry import resample_polyline
from uncad.model.encoders import SceneFeatures
from uncad.model.families import PlannerConfig
from uncad.model.laplace import inverse_softplus, laplace_nll, laplace_scale
from uncad.model.layers import DecoderLayer, denormalise_xy, inverse_sigmoid, metric_encoding, normalise_xy, sigmoid_focal_loss
from uncad.model.map_head import MapDecoder, MapHeadConfig
from uncad.model.map_loss import MapLossConfig, map_loss
from uncad.model.matching import match_map
from uncad.model.uncertainty import UncertaintyConfig, UncertaintyEncoder
from uncad.predictions import MapPrediction
from uncad.scene import Inputs, MapClass, Sample, SampleMeta

torch.set_num_threads(1)
ROI = ((-30.0, 30.0), (-15.0, 15.0))
P = 20


def tiny_cfg(**kw) -> MapHeadConfig:
    base = dict(num_queries=8, num_points=P, dim=32, layers=2, heads=2, ffn=64)
    base.update(kw)
    return MapHeadConfig(**base)


def features(b: int, d: int = 32, seed: int = 0) -> SceneFeatures:
    g = torch.Generator().manual_seed(seed)
    return SceneFeatures(
        tokens=torch.randn(b, 120, d, generator=g),
        pos=torch.randn(b, 120, d, generator=g),
        bev=torch.randn(b, d, 15, 8, generator=g),
        bev_extent=ROI,
    )


def line(x0, y0, x1, y1) -> np.ndarray:
    return resample_polyline(np.array([[x0, y0], [x1, y1]]), P).astype(np.float32)


def sample(elements: list[tuple[np.ndarray, MapClass]], i: int = 0) -> Sample:
    tf, m = 6, len(elements)
    pts = np.stack([e[0] for e in elements]) if m else np.zeros((0, P, 2), np.float32)
    targets = ego_only_targets(np.zeros((tf, 2)), map_points=pts, map_cls=np.array([int(e[1]) for e in elements], np.int64))
    inputs = Inputs(raster=np.zeros((8, 4, 4), np.float32), ego_history=np.zeros((2, 2), np.float32), command=2)
    return Sample(inputs, targets, SampleMeta(f"s{i}", "scene", "test", 0, 0.0))


DIVIDER = (line(-25, 1.75, 25, 1.75), MapClass.DIVIDER)
BOUNDARY = (line(-25, -5.0, 25, -5.0), MapClass.BOUNDARY)


# ---------------------------------------------------------------------------------------------
# Laplace scale and NLL
# ---------------------------------------------------------------------------------------------


def test_laplace_nll_equals_torch_log_prob():
    g = torch.Generator().manual_seed(1)
    x, mu = torch.randn(4, 7, 2, generator=g), torch.randn(4, 7, 2, generator=g)
    b = torch.rand(4, 7, 2, generator=g) * 3 + 1e-3
    ref = -torch.distributions.Laplace(mu, b).log_prob(x)
    assert torch.allclose(laplace_nll(x, mu, b), ref, atol=1e-5)
    assert torch.allclose(laplace_nll(x, mu, b).sum(), ref.sum(), rtol=1e-6)


def test_scale_is_clamped_and_gradients_finite_at_bounds():
    b_min, b_max = 1e-5, 10.0
    h = torch.tensor([-1e30, -1e4, -50.0, inverse_softplus(b_min), 0.0, inverse_softplus(b_max), 50.0, 1e4, 1e30], requires_grad=True)
    b = laplace_scale(h, b_min, b_max)
    assert torch.isfinite(b).all() and (b >= b_min).all() and (b <= b_max).all()
    assert b[0].item() == pytest.approx(b_min) and b[-1].item() == pytest.approx(b_max)
    nll = laplace_nll(torch.ones_like(b), torch.zeros_like(b), b).sum()
    nll.backward()
    assert torch.isfinite(h.grad).all()
    assert h.grad[4] != 0  # inside the clamp range the scale learns
    assert inverse_softplus(0.3) == pytest.approx(float(torch.log(torch.expm1(torch.tensor(0.3)))), rel=1e-5)


def test_head_gradients_finite_with_extreme_scale_preactivations():
    for bias in (-1e6, 1e6):
        dec = MapDecoder(tiny_cfg())
        for head in dec.heads:
            torch.nn.init.constant_(head.scale.bias, bias)
        _, tg = collate([sample([DIVIDER, BOUNDARY])])
        out = dec(features(1))
        loss = map_loss(out.layers, tg)["map_total"]
        loss.backward()
        assert torch.isfinite(loss)
        assert all(torch.isfinite(p.grad).all() for p in dec.parameters() if p.grad is not None)


def test_focal_loss_reduces_to_bce_without_focusing():
    g = torch.Generator().manual_seed(2)
    logits, targets = torch.randn(5, 3, generator=g), (torch.rand(5, 3, generator=g) > 0.5).float()
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    assert torch.allclose(sigmoid_focal_loss(logits, targets, alpha=-1, gamma=0.0), bce)
    # Focusing down-weights confident correct predictions more than wrong ones.
    fl = sigmoid_focal_loss(torch.tensor([4.0, -4.0]), torch.tensor([1.0, 1.0]), alpha=-1, gamma=2.0)
    ce = F.binary_cross_entropy_with_logits(torch.tensor([4.0, -4.0]), torch.tensor([1.0, 1.0]), reduction="none")
    assert (fl / ce)[0] < 1e-3 < (fl / ce)[1]


def test_layers_coordinates_encodings_and_attention_masks():
    xy = torch.tensor([[-30.0, -15.0], [30.0, 15.0], [0.0, 0.0], [12.3, -4.5]])
    u = normalise_xy(xy, ROI)
    assert torch.allclose(u[:3], torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]]))
    assert torch.allclose(denormalise_xy(u, ROI), xy)
    enc = metric_encoding(xy, ROI, 16)
    assert enc.shape == (4, 16) and enc.abs().max() <= 1.0
    assert torch.cdist(enc, enc)[~torch.eye(4, dtype=torch.bool)].min() > 0.1  # distinct places
    with pytest.raises(ValueError, match="sine_encoding.dim"):
        metric_encoding(xy, ROI, 6)
    # Masked keys are ignored: changing them leaves the output unchanged.
    torch.manual_seed(0)
    layer = DecoderLayer(16, 2, 32)
    x, mem = torch.randn(1, 3, 16), torch.randn(1, 5, 16)
    mask = torch.tensor([[False, False, True, True, True]])
    other = mem.clone()
    other[:, 2:] += 10.0
    assert torch.allclose(layer(x, mem, key_padding_mask=mask), layer(x, other, key_padding_mask=mask), atol=1e-6)
    assert not torch.allclose(layer(x, mem), layer(x, other))
    with pytest.raises(ValueError, match="cross-attention"):
        DecoderLayer(16, 2, 32, cross_attn=False)(x, mem)
    assert torch.allclose(inverse_sigmoid(torch.tensor([0.2, 0.9])).sigmoid(), torch.tensor([0.2, 0.9]))


# ---------------------------------------------------------------------------------------------
# Map decoder
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["global", "sampling"])
def test_decoder_forward_backward_every_parameter_learns(mode):
    torch.manual_seed(0)
    cfg = tiny_cfg(mode=mode)
    dec, unc = MapDecoder(cfg), UncertaintyEncoder(UncertaintyConfig(dim=32, hidden=8))
    _, tg = collate([sample([DIVIDER, BOUNDARY], 0), sample([DIVIDER], 1)])
    out = dec(features(2))
    assert len(out.layers) == cfg.layers
    final = out.final
    assert final.points.shape == (2, 8, P, 2) and final.scale.shape == (2, 8, P, 2) and final.logits.shape == (2, 8, 3)
    assert out.queries.shape == (2, 8, 32) and out.point_queries.shape == (2, 8, P, 32)
    # Means lie inside the ROI (sigmoid of normalised coordinates), scales are positive metres.
    assert final.points[..., 0].abs().max() <= 30 and final.points[..., 1].abs().max() <= 15
    assert (final.scale > 0).all()
    q_prime = unc(out.point_queries, final)
    loss = map_loss(out.layers, tg)["map_total"] + q_prime.square().mean()
    loss.backward()
    for name, p in list(dec.named_parameters()) + list(unc.named_parameters()):
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_sampling_mode_reads_bev_and_global_mode_reads_tokens():
    torch.manual_seed(0)
    f = features(1)
    for mode, field in (("sampling", "bev"), ("global", "tokens")):
        dec = MapDecoder(tiny_cfg(mode=mode))
        a = dec(f).final.points
        changed = SceneFeatures(**{**f.__dict__, field: getattr(f, field) + 1.0})
        assert not torch.allclose(a, dec(changed).final.points), mode


def test_same_seed_same_outputs():
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        dec = MapDecoder(tiny_cfg(mode="sampling"))
        outs.append(dec(features(2)).final)
    assert torch.equal(outs[0].points, outs[1].points) and torch.equal(outs[0].scale, outs[1].scale)
    torch.manual_seed(124)
    assert not torch.equal(MapDecoder(tiny_cfg(mode="sampling"))(features(2)).final.points, outs[0].points)


def test_scale_is_in_metres_by_roi_size():
    """b = b_init in normalised units at initialisation, i.e. b_init x (60 m, 30 m)."""
    dec = MapDecoder(tiny_cfg(b_init=0.02))
    scale = dec(features(1)).final.scale
    assert torch.allclose(scale[..., 0], torch.full_like(scale[..., 0], 0.02 * 60), rtol=1e-4)
    assert torch.allclose(scale[..., 1], torch.full_like(scale[..., 1], 0.02 * 30), rtol=1e-4)


def test_baseline_head_has_no_scale_and_uses_l1():
    dec = MapDecoder(tiny_cfg(laplace=False))
    assert all(h.scale is None for h in dec.heads)
    out = dec(features(1))
    assert all(layer.scale is None for layer in out.layers)
    _, tg = collate([sample([DIVIDER])])
    losses = map_loss(out.layers, tg)
    assert "map_l1" in losses and "map_nll" not in losses
    with pytest.raises(ContractError, match="scale"):
        UncertaintyEncoder(UncertaintyConfig(dim=32))(out.queries, out.final)


def test_bad_config_is_a_config_error():
    with pytest.raises(ConfigError, match="MapHeadConfig.mode"):
        MapHeadConfig(mode="dense")
    with pytest.raises(ConfigError, match="MapHeadConfig.dim"):
        MapHeadConfig(dim=30, heads=8)
    with pytest.raises(ContractError, match="MapHeadConfig.dim"):
        MapDecoder(tiny_cfg())(features(1, d=16))


# ---------------------------------------------------------------------------------------------
# Map loss, with values known by construction
# ---------------------------------------------------------------------------------------------


def _prediction(points: torch.Tensor, classes: list[int], scale: torch.Tensor | None) -> MapPrediction:
    logits = torch.full((1, points.shape[1], 3), -6.0)
    for i, c in enumerate(classes):
        logits[0, i, c] = 6.0
    return MapPrediction(points=points, logits=logits, scale=scale)


def test_l1_and_nll_values_by_construction():
    gt = torch.from_numpy(DIVIDER[0])
    pred_pts = (gt + torch.tensor([1.0, 0.0])).unsqueeze(0).unsqueeze(0)  # 1 m forward of the GT
    _, tg = collate([sample([DIVIDER])])
    cfg = MapLossConfig(cls_weight=0.0, dir_weight=0.0, l1_weight=1.0, nll_weight=1.0)
    l1 = map_loss([_prediction(pred_pts, [0], None)], tg, cfg)["map_l1"]
    assert l1.item() == pytest.approx(P * 1.0 / 60.0, rel=1e-5)  # normalised x error, 1 element
    b = torch.tensor([0.6, 0.3]).expand(1, 1, P, 2)  # 1% of the ROI along each axis
    nll = map_loss([_prediction(pred_pts, [0], b)], tg, cfg)["map_nll"]
    expected = P * ((np.log(2 * 0.01) + (1 / 60) / 0.01) + np.log(2 * 0.01))
    assert nll.item() == pytest.approx(expected, rel=1e-5)
    # Per layer the terms add up.
    two = map_loss([_prediction(pred_pts, [0], b)] * 2, tg, cfg)["map_nll"]
    assert two.item() == pytest.approx(2 * expected, rel=1e-5)


def _beta_grads(beta: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A divider predicted with b = 0.3 m and a boundary with b = 3 m, both 1 m forward of their GT:
    (the NLL, d NLL / d mu and d NLL / d b) under ``nll_beta = beta``."""
    pts = torch.stack([torch.from_numpy(DIVIDER[0]), torch.from_numpy(BOUNDARY[0])]) + torch.tensor([1.0, 0.0])
    pts = pts.unsqueeze(0).requires_grad_(True)
    b = torch.ones(1, 2, P, 2)
    b[:, 0] *= 0.3
    b[:, 1] *= 3.0
    b.requires_grad_(True)
    _, tg = collate([sample([DIVIDER, BOUNDARY])])
    cfg = MapLossConfig(cls_weight=0.0, dir_weight=0.0, nll_weight=1.0, nll_beta=beta)
    nll = map_loss([_prediction(pts, [0, 2], b)], tg, cfg)["map_nll"]
    g_mu, g_b = torch.autograd.grad(nll, [pts, b])
    return nll.detach(), g_mu, g_b


def test_nll_beta_gives_every_point_the_same_pull_and_keeps_b_optimum():
    nll0, g_mu0, _ = _beta_grads(0.0)
    nll1, g_mu1, g_b1 = _beta_grads(1.0)
    # The paper's NLL: the confident divider's mean is pulled 10 times harder than the boundary's.
    assert float(g_mu0[0, 0, :, 0].abs().mean() / g_mu0[0, 1, :, 0].abs().mean()) == pytest.approx(10.0, rel=1e-4)
    # beta = 1: both means get the same pull, towards their GT (the prediction is 1 m forward: +x).
    assert torch.allclose(g_mu1[0, 0, :, 0], g_mu1[0, 1, :, 0], rtol=1e-5)
    assert bool((g_mu1[..., 0] > 0).all())
    # The weight carries no gradient, so the b optimum is |x - mu| for each coordinate: at the
    # boundary's b = 3 m > 1 m error the NLL wants b smaller, at the divider's 0.3 m larger;
    # the y coordinates (no error) want b smaller everywhere.
    assert bool((g_b1[0, 1, :, 0] > 0).all()) and bool((g_b1[0, 0, :, 0] < 0).all()) and bool((g_b1[..., 1] > 0).all())
    assert nll1.item() != pytest.approx(nll0.item())
    # With one b everywhere the weights are all 1 and the loss is the paper's.
    gt = torch.from_numpy(DIVIDER[0])
    pred = (gt + torch.tensor([1.0, 0.0])).unsqueeze(0).unsqueeze(0)
    _, tg = collate([sample([DIVIDER])])
    b = torch.tensor([0.6, 0.3]).expand(1, 1, P, 2)  # 1 % of the ROI along each axis
    plain, weighted = (map_loss([_prediction(pred, [0], b)], tg, MapLossConfig(nll_beta=beta))["map_nll"].item() for beta in (0.0, 1.0))
    assert weighted == pytest.approx(plain, rel=1e-6)


@pytest.mark.parametrize("bad", [-0.1, 1.5, True, "one"])
def test_bad_nll_beta_is_refused_naming_the_key(bad):
    with pytest.raises(ConfigError, match="MapLossConfig.nll_beta"):
        MapLossConfig(nll_beta=bad)
    with pytest.raises(ConfigError, match="nll_beta"):
        from_dict(PlannerConfig, {"mue": True, "map_loss": {"nll_beta": bad}}, source="model.overrides")


def test_real_sample_loss_is_zero_for_reordered_copy_and_grows_by_construction():
    """Real GT map: a perfect copy with reversed / rotated orders has zero L1 and direction
    loss; shifting every point by (0.6 m, 0.3 m) costs P * (0.01 + 0.01) per element."""
    from test_matching import _real_sample_with_crossings

    s = _real_sample_with_crossings()
    _, tg = collate([s])
    gt, cls = tg.map_points[0], tg.map_cls[0]
    ring = cls == int(MapClass.PED_CROSSING)
    copy = torch.where(ring[:, None, None], gt.roll(-4, 1), gt.flip(1))
    cfg = MapLossConfig(cls_weight=0.0, l1_weight=1.0, dir_weight=1.0)
    pred = _prediction(copy[None], cls.tolist(), None)
    exact = map_loss([pred], tg, cfg)
    assert exact["map_l1"].item() == pytest.approx(0.0, abs=1e-5)
    assert exact["map_dir"].item() == pytest.approx(0.0, abs=1e-4)
    # Shift inside the ROI (the matcher compares the shifted copy with the unshifted GT).
    shifted = _prediction((copy + torch.tensor([0.6, 0.3]))[None], cls.tolist(), None)
    assert map_loss([shifted], tg, cfg)["map_l1"].item() == pytest.approx(P * 0.02, rel=1e-3)


def test_direction_loss_sees_reversed_segments_only_when_not_matched_that_way():
    gt = torch.from_numpy(DIVIDER[0])
    _, tg = collate([sample([DIVIDER])])
    cfg = MapLossConfig(cls_weight=0.0, l1_weight=0.0)
    # A prediction drawn backwards matches the reversed GT order: no direction penalty.
    back = map_loss([_prediction(gt.flip(0)[None, None], [0], None)], tg, cfg)["map_dir"]
    assert back.item() == pytest.approx(0.0, abs=1e-6)
    # A zig-zag along the GT has perpendicular-ish segments: positive penalty.
    zig = gt.clone()
    zig[1::2, 1] += 2.0
    assert map_loss([_prediction(zig[None, None], [0], None)], tg, cfg)["map_dir"].item() > 0.0


def test_classification_loss_prefers_right_class():
    gt = torch.from_numpy(DIVIDER[0])[None, None]
    _, tg = collate([sample([DIVIDER])])
    right = map_loss([_prediction(gt, [0], None)], tg)["map_cls"]
    wrong = map_loss([_prediction(gt, [2], None)], tg)["map_cls"]
    assert right < wrong


@pytest.mark.parametrize("laplace", [True, False])
def test_empty_ground_truth_gives_finite_loss_and_class_gradients(laplace):
    dec = MapDecoder(tiny_cfg(laplace=laplace))
    for batch in ([sample([], 0), sample([], 1)], [sample([], 0), sample([DIVIDER, BOUNDARY], 1)]):
        dec.zero_grad()
        _, tg = collate(batch)
        out = dec(features(len(batch)))
        losses = map_loss(out.layers, tg)
        assert all(torch.isfinite(v) for v in losses.values())
        losses["map_total"].backward()
        cls_grad = dec.heads[-1].cls.weight.grad
        assert cls_grad is not None and cls_grad.abs().sum() > 0


def test_mixed_laplace_layers_are_refused():
    gt = torch.from_numpy(DIVIDER[0])[None, None]
    _, tg = collate([sample([DIVIDER])])
    with pytest.raises(ContractError, match="map_loss.layers"):
        map_loss([_prediction(gt, [0], None), _prediction(gt, [0], torch.ones_like(gt))], tg)


# ---------------------------------------------------------------------------------------------
# Uncertainty encoder
# ---------------------------------------------------------------------------------------------


def test_uncertainty_branch_receives_gradients_through_q_prime():
    """A loss on Q_m' alone trains the encoder and the b-head: betas are not detached."""
    torch.manual_seed(0)
    dec, unc = MapDecoder(tiny_cfg()), UncertaintyEncoder(UncertaintyConfig(dim=32, hidden=8))
    out = dec(features(2))
    q_prime = unc(out.point_queries, out.final)
    assert q_prime.shape == (2, 8, 32)
    (q_prime * torch.randn_like(q_prime)).sum().backward()
    for name, p in unc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    b_head = dec.heads[-1].scale
    assert b_head.weight.grad.abs().sum() > 0 and b_head.bias.grad.abs().sum() > 0


def test_detached_scale_keeps_q_prime_from_training_the_b_head():
    """With detach_scale, the same loss on Q_m' trains the encoder and the point queries but
    leaves the b-head without a gradient; Q_m' itself is the same value."""
    torch.manual_seed(0)
    dec = MapDecoder(tiny_cfg())
    attached, detached = (
        UncertaintyEncoder(UncertaintyConfig(dim=32, hidden=8)),
        UncertaintyEncoder(UncertaintyConfig(dim=32, hidden=8, detach_scale=True)),
    )
    detached.load_state_dict(attached.state_dict())
    out = dec(features(2))
    q_prime = detached(out.point_queries, out.final)
    assert torch.allclose(q_prime, attached(out.point_queries, out.final))
    (q_prime * torch.randn_like(q_prime)).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in detached.parameters())
    b_head = dec.heads[-1].scale
    assert b_head.weight.grad is None or float(b_head.weight.grad.abs().sum()) == 0.0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in dec.named_parameters() if "scale" not in n)
    with pytest.raises(ConfigError, match="UncertaintyConfig.detach_scale"):
        UncertaintyConfig(detach_scale="yes")
    # detaching the point queries as well: the loss on Q_m' reaches no map-decoder parameter at all
    dec.zero_grad(set_to_none=True)
    both = UncertaintyEncoder(UncertaintyConfig(dim=32, hidden=8, detach_scale=True, detach_queries=True))
    out = dec(features(2))
    (both(out.point_queries, out.final) * torch.randn(2, 8, 32)).sum().backward()
    assert all(p.grad is None for p in dec.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in both.parameters())
    with pytest.raises(ConfigError, match="UncertaintyConfig.detach_queries"):
        UncertaintyConfig(detach_queries=1)
    for key in ("unc_detach_scale", "unc_detach_queries"):  # nothing to detach without the UGPnP encoder
        with pytest.raises(ConfigError, match=f"PlannerConfig.{key}.*ugpnp"):
            PlannerConfig(mue=True, **{key: True})


def test_uncertainty_encoder_output_depends_on_scale_and_accepts_instance_queries():
    torch.manual_seed(0)
    unc = UncertaintyEncoder(UncertaintyConfig(dim=32, hidden=8))
    pts = torch.zeros(1, 3, P, 2)
    small = MapPrediction(points=pts, logits=torch.zeros(1, 3, 3), scale=torch.full((1, 3, P, 2), 0.1))
    large = MapPrediction(points=pts, logits=torch.zeros(1, 3, 3), scale=torch.full((1, 3, P, 2), 5.0))
    q = torch.randn(1, 3, 32)
    assert not torch.allclose(unc(q, small), unc(q, large))
    assert torch.allclose(unc(q, small), unc(q.unsqueeze(2).expand(-1, -1, P, -1), small), atol=1e-6)
    with pytest.raises(ContractError, match="UncertaintyEncoder.queries"):
        unc(torch.randn(1, 4, 32), small)


def test_uncertainty_parameters_are_a_small_fraction_at_paper_size():
    """b-head + encoder <= 2% of the paper-size map decoder alone (the planner is larger still)."""
    dec = MapDecoder(MapHeadConfig())
    unc = UncertaintyEncoder(UncertaintyConfig(dim=256))
    mue = sum(p.numel() for p in unc.parameters()) + sum(p.numel() for h in dec.heads for p in h.scale.parameters())
    total = sum(p.numel() for p in dec.parameters()) + sum(p.numel() for p in unc.parameters())
    assert mue / total <= 0.02


# ---------------------------------------------------------------------------------------------
# Learning: the head can fit a simple map
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["global", "sampling"])
def test_overfits_one_sample_below_one_metre(mode):
    torch.manual_seed(0)
    cfg = tiny_cfg(mode=mode, num_queries=6)
    dec = MapDecoder(cfg)
    _, tg = collate([sample([DIVIDER, BOUNDARY])])
    feats = features(1)
    opt = torch.optim.AdamW(dec.parameters(), lr=3e-3)
    for _ in range(200):
        opt.zero_grad()
        out = dec(feats)
        map_loss(out.layers, tg)["map_total"].backward()
        opt.step()
    final = dec(feats).final
    m = match_map(final.points, final.logits, tg.map_points, tg.map_cls, tg.map_mask, ROI)
    err = (final.points[m.batch, m.pred] - m.target).norm(dim=-1).mean()
    assert err < 1.0, f"mean matched point error {err:.2f} m"
    # The matched queries are the confident ones: each beats every unmatched query on its class.
    scores = final.scores[0]
    unmatched = torch.ones(cfg.num_queries, dtype=torch.bool)
    unmatched[m.pred] = False
    for q, g in zip(m.pred.tolist(), m.gt.tolist()):
        c = int(tg.map_cls[0, g])
        assert scores[q, c] > scores[unmatched, c].max()


def test_scale_learns_where_the_ground_truth_is_noisy():
    """The boundary's GT jitters sideways by N(0, 1 m) from step to step, the divider's never:
    the NLL-trained b_y of the boundary grows towards E|noise| = 0.8 m, the divider's stays small."""
    torch.manual_seed(0)
    dec = MapDecoder(tiny_cfg(num_queries=6))
    feats = features(1)
    _, clean = collate([sample([DIVIDER, BOUNDARY])])
    opt = torch.optim.AdamW(dec.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(200):
        pts = clean.map_points.clone()
        pts[0, 1, :, 1] += torch.randn(1, generator=g)
        opt.zero_grad()
        map_loss(dec(feats).layers, dataclasses.replace(clean, map_points=pts))["map_total"].backward()
        opt.step()
    with torch.no_grad():
        final = dec(feats).final
    m = match_map(final.points, final.logits, clean.map_points, clean.map_cls, clean.map_mask, ROI)
    b_y = {int(gt): float(final.scale[0, q, :, 1].mean()) for q, gt in zip(m.pred, m.gt)}
    assert b_y[1] > 3.0 * b_y[0]
    assert 0.3 < b_y[1] < 2.0
