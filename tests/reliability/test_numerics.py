"""Numerical robustness of training steps, for both families (VAD-style and SparseDrive-style):
Laplace scales pinned at the clamp bounds, empty ground truth (no map elements, no agents),
huge regression errors, and bf16 autocast on CPU. Every loss term and every gradient must be
finite, and one optimiser step must leave a model whose outputs are finite.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from uncad.batch import collate
from uncad.data import procedural
from uncad.data.samples import SampleConfig, build_samples
from uncad.model.laplace import laplace_nll, laplace_scale
from uncad.model.map_head import MapHeadConfig
from uncad.model.registry import create_model
from uncad.sim.perception import PerceptionConfig

MODELS = ["vad_uncad_tiny", "sparsedrive_uncad_tiny", "vad_tiny", "sparsedrive_tiny"]
B_MIN, B_MAX = MapHeadConfig.b_min, MapHeadConfig.b_max


@pytest.fixture(scope="module")
def samples():
    scene = procedural.generate_scenes(1, 3)[0]
    out, _ = build_samples(scene, SampleConfig(), PerceptionConfig(), seed=0)
    assert len(out) >= 4
    return out[:4]


def _empty_gt(sample):
    """The same sample with no map elements and no agents (and no obstacles) in its targets."""
    t = sample.targets
    tf = len(t.ego_future)
    targets = dataclasses.replace(
        t,
        agent_boxes=np.zeros((0, 5), np.float32),
        agent_cls=np.zeros(0, np.int64),
        agent_vel=np.zeros((0, 2), np.float32),
        agent_future=np.zeros((0, tf, 2), np.float32),
        agent_future_mask=np.zeros((0, tf), bool),
        map_points=np.zeros((0, t.map_points.shape[1], 2), np.float32),
        map_cls=np.zeros(0, np.int64),
        obstacle_boxes=np.zeros((tf, 0, 5), np.float32),
        obstacle_cls=np.zeros((tf, 0), np.int64),
        obstacle_mask=np.zeros((tf, 0), bool),
    )
    return dataclasses.replace(sample, targets=targets)


def _pin_scales(model: torch.nn.Module, h: float) -> int:
    """Set every Laplace scale pre-activation to ``h`` (weights 0, bias h); returns how many heads."""
    n = 0
    for name, mod in model.named_modules():
        if name.endswith(".scale") and isinstance(mod, torch.nn.Linear):
            with torch.no_grad():
                mod.weight.zero_()
                mod.bias.fill_(h)
            n += 1
    return n


def _step(model, batch, amp: bool = False) -> dict:
    inputs, targets = batch
    model.train()
    model.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        out = model(inputs)
        losses = model.loss(out, targets)
    losses["total"].backward()
    return {"out": out, "losses": losses}


def _assert_finite(model, result, what: str) -> None:
    for k, v in result["losses"].items():
        if isinstance(v, torch.Tensor):
            assert torch.isfinite(v).all(), f"{what}: loss term {k} = {v}"
    for name, p in model.named_parameters():
        if p.grad is not None:
            assert torch.isfinite(p.grad).all(), f"{what}: gradient of {name} is not finite"
    mp = result["out"].map
    if mp.scale is not None:
        assert torch.isfinite(mp.scale).all() and (mp.scale > 0).all()


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize(
    "case", ["pinned-low", "pinned-high", "empty-gt", "empty-gt-pinned-low", "huge-errors", "bf16", "bf16-empty-gt-pinned-high"]
)
def test_training_step_stays_finite(name, case, samples, tally):
    torch.manual_seed(0)
    torch.set_num_threads(1)
    model = create_model(name)
    batch_samples = [_empty_gt(s) for s in samples] if "empty-gt" in case else list(samples)
    inputs, targets = collate(batch_samples)
    if case == "huge-errors":  # GT far from anything the head can reach (clamped in normalised units)
        targets = dataclasses.replace(targets, map_points=targets.map_points * 1e3, ego_future=targets.ego_future * 1e3)
    heads = 0
    if "pinned-low" in case:
        heads = _pin_scales(model, -1e4)  # softplus -> 0: b clamps at b_min
    elif "pinned-high" in case:
        heads = _pin_scales(model, 1e4)  # softplus -> 1e4: b clamps at b_max
    if "pinned" in case and "uncad" in name:
        assert heads > 0, "no Laplace scale head found to pin"
    result = _step(model, (inputs, targets), amp="bf16" in case)
    _assert_finite(model, result, f"{name}/{case}")
    if "pinned" in case and result["out"].map.scale is not None:
        roi = torch.tensor([60.0, 30.0])
        b = result["out"].map.scale / roi  # back to normalised units
        target = B_MIN if "low" in case else B_MAX
        assert torch.allclose(b.float(), torch.full_like(b.float(), target), rtol=1e-2)
    # one optimiser step on those gradients keeps the model finite
    torch.optim.AdamW(model.parameters(), lr=1e-3).step()
    model.eval()
    with torch.no_grad():
        out = model(inputs)
    for t in (out.map.points, out.map.logits, out.plan.traj, out.plan.logits, out.agents.boxes, out.agents.motion):
        assert torch.isfinite(t).all()
    chosen = model.select(out, inputs.command)  # the family's selection (UCAS / CAS) on those outputs
    assert torch.isfinite(chosen.traj).all()
    tally["numerics/" + case] += 1


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_laplace_scale_and_nll_at_the_clamp_bounds(dtype):
    """The scale activation and the NLL themselves: finite values and gradients from -1e4 to
    +1e4 pre-activations and errors up to 1e4 ROI units; zero gradient outside the clamp."""
    h = torch.tensor([-1e4, -30.0, 0.0, 30.0, 1e4], dtype=dtype, requires_grad=True)
    b = laplace_scale(h, B_MIN, B_MAX)
    assert torch.isfinite(b).all() and (b >= B_MIN * 0.99).all() and (b <= B_MAX * 1.01).all()
    mu = torch.zeros(5, dtype=dtype, requires_grad=True)
    x = torch.tensor([1e4, -1.0, 0.0, 1.0, -1e4], dtype=dtype)
    nll = laplace_nll(x, mu, b)
    nll.sum().backward()
    assert torch.isfinite(nll.float()).all() and torch.isfinite(h.grad.float()).all() and torch.isfinite(mu.grad.float()).all()
    assert h.grad[0] == 0 and h.grad[-1] == 0  # clamped: no gradient, never NaN
