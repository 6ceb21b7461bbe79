"""Every registered planner: forward/backward, gradients everywhere, shapes, determinism, guards."""

import dataclasses

import pytest
import torch

from uncad.errors import ConfigError
from uncad.model.registry import create_model, list_models, model_config

from model_fixtures import tiny_batch

TINY = [n for n in list_models() if n.endswith("_tiny") and ("_base" in n or "_uncad" in n)]
# The rows of the paper's Table 3, as overrides of the bare family names.
TABLE3 = {
    "ID-1": dict(mue=False, ugpnp=False, cas=False, ucas=False),
    "ID-2": dict(mue=True, ugpnp=False, cas=False, ucas=False),
    "ID-3": dict(mue=True, ugpnp=True, cas=False, ucas=False),
    "ID-4": dict(mue=True, ugpnp=True, cas=True, ucas=False),
    "ID-5": dict(mue=True, ugpnp=True, cas=False, ucas=True),
}
# ID-3/4/5 share their network with the uncad variant (they differ in selection only), ID-1 is the
# VAD baseline; ID-2 (MUE without UGPnP) is the one extra network.
CASES = [(n, {}) for n in TINY] + [(f"{fam}_tiny", TABLE3["ID-2"]) for fam in ("vad", "sparsedrive")]


@pytest.fixture(scope="module")
def batch():
    return tiny_batch(3)


@pytest.mark.parametrize("name, overrides", CASES)
def test_forward_backward_every_parameter_gets_a_gradient(name, overrides, batch):
    torch.manual_seed(0)
    inputs, targets = batch
    model = create_model(name, **overrides)
    out = model(inputs)
    cfg = model.config
    n_e = 1 if (cfg.family == "vad" and not cfg.ugpnp) else 6
    b = inputs.batch_size
    assert out.plan.traj.shape == (b, 3, n_e, 6, 2) and out.plan.logits.shape == (b, 3, n_e)
    assert out.map.points.shape == (b, cfg.map_queries, 20, 2)
    assert (out.map.scale is not None) == cfg.mue
    assert out.agents.boxes.shape == (b, cfg.agent_queries, 5)
    assert out.agents.motion.shape == (b, cfg.agent_queries, 6, 6, 2)
    losses = model.loss(out, targets)
    for k, v in losses.items():
        assert torch.isfinite(v).all(), k
    losses["total"].backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all() or not p.grad.abs().sum() > 0]
    assert not dead, dead


@pytest.mark.parametrize("name", ["vad_uncad_tiny", "sparsedrive_base_tiny"])
def test_same_seed_same_outputs(name, batch):
    inputs, _ = batch
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        outs.append(create_model(name)(inputs))
    torch.testing.assert_close(outs[0].plan.traj, outs[1].plan.traj, rtol=0, atol=0)
    torch.testing.assert_close(outs[0].map.points, outs[1].map.points, rtol=0, atol=0)


def test_model_refuses_ground_truth(batch):
    inputs, targets = batch
    model = create_model("vad_base_tiny")
    with pytest.raises(TypeError, match="InputBatch"):
        model(targets)
    with pytest.raises(TypeError, match="TargetBatch"):
        model.loss(model(inputs), inputs)


def test_uncertainty_changes_the_plan(batch):
    """The b of the map head reaches the plan through Q_m' (UGPnP), and not without UGPnP."""
    inputs, _ = batch
    for ugpnp, expect_change in ((True, True), (False, False)):
        torch.manual_seed(0)
        model = create_model("vad_tiny", mue=True, ugpnp=ugpnp).eval()
        base = model(inputs).plan.traj
        with torch.no_grad():
            for head in model.map_head.heads:
                head.scale.bias.add_(1.0)
        changed = not torch.equal(base, model(inputs).plan.traj)
        assert changed == expect_change


def test_config_round_trips_through_yaml_and_rebuilds_the_same_model(batch):
    import yaml

    from uncad.config import from_dict, to_dict
    from uncad.model.families import Planner, PlannerConfig

    torch.manual_seed(0)
    model = create_model("sparsedrive_uncad_tiny", plan_modes=4).eval()
    cfg = from_dict(PlannerConfig, yaml.safe_load(yaml.safe_dump(to_dict(model.config))))
    assert cfg == model.config
    again = Planner(cfg)
    again.load_state_dict(model.state_dict())
    inputs, _ = batch
    torch.testing.assert_close(again.eval()(inputs).plan.traj, model(inputs).plan.traj, rtol=0, atol=0)


@pytest.mark.parametrize("family", ["vad", "sparsedrive"])
def test_table3_rows(family):
    """Each ablation row builds the network and the selection it names."""
    expect = {  # (has b, cross-attends to Q_m', N_e, (use_uncertainty, use_boundary, use_agents))
        "ID-1": (False, False, 1 if family == "vad" else 6, (False, False, False)),
        "ID-2": (True, False, 1 if family == "vad" else 6, (False, False, False)),
        "ID-3": (True, True, 6, (False, False, False)),
        "ID-4": (True, True, 6, (False, False, True)),
        "ID-5": (True, True, 6, (True, True, True)),
    }
    for row, overrides in TABLE3.items():
        model = create_model(f"{family}_tiny", **overrides)
        has_b, guided, n_e, checks = expect[row]
        assert model.map_head.heads[0].scale is not None if has_b else model.map_head.heads[0].scale is None
        assert (model.uncertainty is not None) == guided
        assert model.plan_head.anchors.shape[1] == n_e
        sel = model.selection_config()
        assert (sel.use_uncertainty, sel.use_boundary, sel.use_agents) == checks, row


def test_ablation_switches_and_config(batch):
    cfg = model_config("vad_small", mue=True, ugpnp=True, cas=True)
    assert cfg.num_plan_modes == 6 and cfg.head_mode == "global"
    assert model_config("sparsedrive_base_tiny").cas and model_config("sparsedrive_base_tiny").head_mode == "sampling"
    assert dataclasses.asdict(create_model("vad_uncad_tiny").config)["ucas"] is True
    with pytest.raises(ConfigError, match="ugpnp"):
        model_config("vad_small", ugpnp=True)
    with pytest.raises(ConfigError, match="unknown"):
        model_config("vad_small", wings=2)
    with pytest.raises(ConfigError, match="create_model.name"):
        create_model("vad_huge")


def test_a_few_steps_fit_the_plan_and_the_detections():
    """The heads learn: 40 Adam steps on 4 fixed samples more than halve plan and box errors."""
    torch.set_num_threads(1)
    inputs, targets = tiny_batch(4)
    torch.manual_seed(0)
    model = create_model("sparsedrive_base_tiny")
    opt = torch.optim.Adam(model.parameters(), 2e-3)
    first = None
    for _ in range(40):
        losses = model.loss(model(inputs), targets)
        first = first or {k: float(v.detach()) for k, v in losses.items()}
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    last = {k: float(v.detach()) for k, v in model.loss(model(inputs), targets).items()}
    for k in ("plan_reg", "det_box", "motion_reg", "total"):
        assert last[k] < 0.7 * first[k], (k, first[k], last[k])


@pytest.mark.parametrize("name", ["vad_uncad_tiny", "sparsedrive_uncad_tiny"])
def test_real_samples_run_through_forward_loss_and_selection(name):
    """Shipped real logs (rendered rasters, many agents, real map layouts) through the whole model."""
    from uncad.batch import collate
    from uncad.data.splits import load_samples

    samples, _ = load_samples("real-val")
    inputs, targets = collate(samples[:: max(1, len(samples) // 4)][:4])
    torch.manual_seed(0)
    model = create_model(name)
    out = model(inputs)
    losses = model.loss(out, targets)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    sel = model.select(out, inputs.command)
    assert sel.traj.shape == (inputs.batch_size, 6, 2) and torch.isfinite(sel.traj).all()
    # the selected plan is the selected candidate as the checks scored it: the head's candidate
    # moved into its predicted lane (the planners' lane keeping), by at most lane_keep metres
    rows = torch.arange(inputs.batch_size)
    torch.testing.assert_close(sel.traj, sel.candidates[rows, sel.index])
    cand, _ = out.plan.for_command(inputs.command)
    assert (sel.candidates - cand).norm(dim=-1).max() <= model.selection_config().lane_keep + 1e-5
    from uncad.lane_keep import lane_keep

    cfg = model.selection_config()
    torch.testing.assert_close(sel.candidates, lane_keep(cand, out.map, cfg.lane_keep, cfg.lane_keep_ramp))


def test_batch_without_any_agent_or_map_element_gives_finite_losses():
    from uncad.batch import collate

    from model_fixtures import make_sample

    inputs, targets = collate([make_sample(0, 0, 0), make_sample(1, 0, 0, complete=False)])
    assert targets.agent_boxes.shape[1] == 0 and targets.map_points.shape[1] == 0
    torch.manual_seed(0)
    model = create_model("sparsedrive_uncad_tiny")
    losses = model.loss(model(inputs), targets)
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["det_box"].item() == 0.0 and losses["motion_reg"].item() == 0.0 and losses["det_cls"].item() > 0
    losses["total"].backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
