"""Camera BEV encoder: geometry by hand (a bright patch lands in the BEV cell it should), and a
training step with both planner families behind it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

pytest.importorskip("torchvision", reason="optional camera extra not installed (pip install 'uncad[camera]')")

from model_fixtures import make_sample  # noqa: E402

from uncad.batch import CameraInputs, InputBatch, collate  # noqa: E402
from uncad.config import from_dict, to_dict  # noqa: E402
from uncad.errors import CheckpointError, ContractError  # noqa: E402
from uncad.model.camera import CameraBEVEncoder, CameraEncoderConfig, frustum_points, splat  # noqa: E402
from uncad.model.families import PlannerConfig  # noqa: E402
from uncad.model.registry import create_model, model_config  # noqa: E402

EXTENT = ((-30.0, 30.0), (-15.0, 15.0))
# Base camera rotation: columns are the camera x (right), y (down), z (forward) axes in the ego frame.
BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rig(yaws, translations):
    """cam_to_ego [1, N, 4, 4] for optical axes at ``yaws`` (rad, ego frame) and ``translations``."""
    out = []
    for yaw, t in zip(yaws, translations):
        c, s = math.cos(yaw), math.sin(yaw)
        m = np.eye(4)
        m[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ BASE
        m[:3, 3] = t
        out.append(m)
    return torch.tensor(np.stack(out)[None], dtype=torch.float32)


def toy_encoder(**kw):
    cfg = CameraEncoderConfig(
        backbone="resnet18",
        stages=1,
        depth_min=1.0,
        depth_max=21.0,
        depth_step=1.0,
        context_dim=4,
        bev_cell=0.5,
        bev_stride=1,
        num_cameras=2,
        **kw,
    )
    return CameraBEVEncoder(cfg, dim=8, roi=EXTENT)


def test_bright_patch_at_known_depth_lands_in_the_expected_bev_cell():
    enc = toy_encoder()  # stride 4: a 32 x 64 image gives an 8 x 16 feature grid
    # Camera 0 looks forward, camera 1 looks left (optical axis = ego +y) from (0.6, 1.1, 1.5).
    cam_to_ego = rig([0.0, math.pi / 2], [(1.7, 0.0, 1.5), (0.6, 1.1, 1.5)])
    # Principal point at the centre of feature cell (row 3, col 7): (7.5 * 4 - 0.5, 3.5 * 4 - 0.5).
    k = torch.tensor([[32.0, 0.0, 29.5], [0.0, 32.0, 13.5], [0.0, 0.0, 1.0]]).expand(1, 2, 3, 3)
    images = torch.zeros(1, 2, 3, 32, 64)
    images[0, 1, :, 12:16, 28:32] = 1.0  # on the optical axis of the left camera -> feature cell (3, 7)
    images[0, 1, :, 12:16, 44:48] = 1.0  # 16 px right of it -> feature cell (3, 11): x_cam = 16/32 * depth
    context = F.avg_pool2d(images.flatten(0, 1).mean(1, keepdim=True), 4).view(1, 2, 1, 8, 16)
    depth = torch.zeros(1, 2, 20, 8, 16)
    depth[:, :, 9] = 1.0  # every pixel at bin 9 = 10 m along the optical axis
    bev = splat(context, depth, frustum_points(k, cam_to_ego, enc.depths, (32, 64), (8, 16)), EXTENT, 0.5, (-5.0, 3.0))
    assert bev.shape == (1, 1, 120, 60)
    # On-axis patch: (0.6, 1.1) + 10 m along ego +y = (0.6, 11.1) -> row floor(30.6 / 0.5) = 61, col floor(26.1 / 0.5) = 52.
    # Off-axis patch: camera right is ego +x, 0.5 * 10 = 5 m -> (5.6, 11.1) -> row 71, col 52.
    lit = sorted(map(tuple, torch.nonzero(bev[0, 0] > 0).tolist()))
    assert lit == [(61, 52), (71, 52)]
    np.testing.assert_allclose(bev[0, 0, 61, 52].item(), 1.0, atol=1e-6)  # the whole patch, all its depth mass


def test_points_outside_the_roi_or_height_band_are_dropped_and_mass_is_kept_inside():
    enc = toy_encoder()
    cam_to_ego = rig([0.0, math.pi], [(1.7, 0.0, 1.5), (-1.0, 0.0, 1.6)])
    k = torch.tensor([[32.0, 0.0, 31.5], [0.0, 32.0, 15.5], [0.0, 0.0, 1.0]]).expand(1, 2, 3, 3)
    context = torch.ones(1, 2, 1, 8, 16)
    depth = torch.full((1, 2, 20, 8, 16), 1.0 / 20)
    pts = frustum_points(k, cam_to_ego, enc.depths, (32, 64), (8, 16))
    bev = splat(context, depth, pts, EXTENT, 0.5, (-5.0, 3.0))
    inside = (pts[..., 0] >= -30) & (pts[..., 0] < 30) & (pts[..., 1] >= -15) & (pts[..., 1] < 15) & (pts[..., 2] >= -5) & (pts[..., 2] < 3)
    np.testing.assert_allclose(bev.sum().item(), inside.float().sum().item() / 20, rtol=1e-5)
    assert inside.float().mean() < 1.0  # the 20 m bins of the side rays do leave the 30 m wide ROI
    # Nothing lands behind a forward camera: the front camera's points all have x > 1.7.
    assert bool((pts[0, 0, ..., 0] > 1.7).all())


def test_encoder_forward_gives_scene_features_in_the_bev_convention(monkeypatch):
    enc = toy_encoder()
    cam_to_ego = rig([0.0, math.pi / 2], [(1.7, 0.0, 1.5), (0.6, 1.1, 1.5)])
    k = torch.tensor([[32.0, 0.0, 29.5], [0.0, 32.0, 13.5], [0.0, 0.0, 1.0]]).expand(1, 2, 3, 3)
    images = torch.zeros(1, 2, 3, 32, 64)
    images[0, 1, :, 12:16, 28:32] = 1.0

    def patch_features(imgs):  # brightness as context, all depth at 10 m: isolates the geometry
        ctx = F.avg_pool2d(imgs.flatten(0, 1).mean(1, keepdim=True), 4).view(1, 2, 1, 8, 16).repeat(1, 1, 4, 1, 1)
        logits = torch.full((1, 2, 20, 8, 16), -1e4)
        logits[:, :, 9] = 0.0
        return ctx, logits

    monkeypatch.setattr(enc, "image_features", patch_features)
    ctx, logits = enc.image_features(images)
    raw = enc.lift_splat(ctx, logits, k, cam_to_ego, (32, 64))
    cell = divmod(int(raw[0, 0].argmax()), raw.shape[-1])
    x0, y0 = EXTENT[0][0] + (cell[0] + 0.5) * 0.5, EXTENT[1][0] + (cell[1] + 0.5) * 0.5
    assert abs(x0 - 0.6) <= 0.25 and abs(y0 - 11.1) <= 0.25
    feats = enc(
        InputBatch(
            torch.zeros(1, 0, 1, 1), torch.zeros(1, 2, 2), torch.zeros(1, dtype=torch.long), CameraInputs(images, k.clone(), cam_to_ego)
        )
    )
    assert feats.bev.shape == (1, 8, 120, 60) and feats.tokens.shape == (1, 7200, 8) and feats.pos.shape == (1, 7200, 8)
    centres = feats.cell_centers()
    np.testing.assert_allclose(centres[cell].tolist(), [x0, y0], atol=1e-5)


def test_real_resnet_features_have_the_configured_stride_and_depth_bins():
    enc = toy_encoder()
    ctx, logits = enc.image_features(torch.rand(1, 2, 3, 32, 64))
    assert ctx.shape == (1, 2, 4, 8, 16) and logits.shape == (1, 2, 20, 8, 16)


def test_missing_cameras_and_bad_weight_files_are_one_line_errors(tmp_path):
    enc = toy_encoder()
    with pytest.raises(ContractError, match="InputBatch.cameras"):
        enc(InputBatch(torch.zeros(1, 8, 4, 4), torch.zeros(1, 2, 2), torch.zeros(1, dtype=torch.long)))
    with pytest.raises(CheckpointError, match="weights_path"):
        toy_encoder(weights_path=str(tmp_path / "none.pth"))
    bad = tmp_path / "other.pth"
    torch.save({"conv1.weight": torch.zeros(3)}, bad)
    with pytest.raises(CheckpointError, match="resnet18 weights"):
        toy_encoder(weights_path=str(bad))


def test_camera_inputs_contract():
    cams = CameraInputs(torch.zeros(2, 6, 3, 8, 16), torch.zeros(2, 6, 3, 3), torch.zeros(2, 6, 4, 4))
    with pytest.raises(ContractError, match="InputBatch.cameras"):
        InputBatch(torch.zeros(1, 0, 1, 1), torch.zeros(1, 2, 2), torch.zeros(1, dtype=torch.long), cams)
    with pytest.raises(ContractError, match="CameraInputs.intrinsics"):
        CameraInputs(torch.zeros(2, 6, 3, 8, 16), torch.zeros(2, 5, 3, 3), torch.zeros(2, 6, 4, 4))
    moved = InputBatch(torch.zeros(2, 0, 1, 1), torch.zeros(2, 2, 2), torch.zeros(2, dtype=torch.long), cams).to("cpu")
    assert isinstance(moved.cameras, CameraInputs) and moved.cameras.images.shape == (2, 6, 3, 8, 16)


def test_local_weights_file_is_loaded(tmp_path):
    import torchvision

    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(ref.state_dict(), path)
    enc = toy_encoder(weights_path=str(path))
    assert torch.equal(enc.trunk[0].weight, ref.conv1.weight)


def _camera_batch(cfg: CameraEncoderConfig, n: int = 2):
    inputs, targets = collate([make_sample(i, agents=3, elements=4) for i in range(n)])
    h, w = cfg.image_size
    yaws = [0.0, -0.96, 0.96, math.pi, 1.92, -1.92]
    tr = [(1.7, 0, 1.5), (1.5, -0.5, 1.5), (1.5, 0.5, 1.5), (-1.0, 0, 1.6), (0, 0.8, 1.5), (0, -0.8, 1.5)]
    k = torch.tensor([[w / 2, 0, w / 2 - 0.5], [0, w / 2, h / 2 - 0.5], [0, 0, 1.0]])
    g = torch.Generator().manual_seed(0)
    cams = CameraInputs(torch.rand(n, 6, 3, h, w, generator=g), k.expand(n, 6, 3, 3).clone(), rig(yaws, tr).expand(n, 6, 4, 4).clone())
    return dataclasses.replace(inputs, cameras=cams), targets


@pytest.fixture
def one_thread():
    # On a shared 2-core machine a second intra-op thread mostly spins: one is several times faster.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("name", ["vad_uncad_cam_toy", "sparsedrive_base_cam_toy"])
def test_a_training_step_with_both_families(name, one_thread):
    torch.manual_seed(0)
    model = create_model(name)
    assert model.config.encoder == "camera" and isinstance(model.encoder, CameraBEVEncoder)
    inputs, targets = _camera_batch(model.config.camera)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.encoder.trunk.parameters()]
    out = model(inputs)
    loss = model.loss(out, targets)["total"]
    assert torch.isfinite(loss)
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None]
    assert not dead, dead[:5]
    opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, model.encoder.trunk.parameters()))
    n_e = model.config.num_plan_modes
    assert out.plan.traj.shape == (2, 3, n_e, 6, 2)


def test_paper_camera_configs_are_the_papers_setting():
    for name in ("vad_uncad_cam_paper", "sparsedrive_base_cam_paper"):
        c = model_config(name)
        assert c.camera.backbone == "resnet50" and c.map_queries == 100 and c.map_points == 20 and c.steps == 6
        assert c.num_plan_modes == 6 and c.camera.num_cameras == 6
        assert from_dict(PlannerConfig, to_dict(c)) == c  # the YAML / checkpoint round trip keeps the camera config
