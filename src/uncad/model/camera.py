"""Camera BEV encoder: multi-view images -> :class:`~uncad.model.encoders.SceneFeatures` (lift-splat).

Pure PyTorch, no custom ops, so it installs with pip and runs on CPU or GPU alike:

1. **Image features**: a torchvision ResNet trunk (stem + the first ``stages`` stages, stride
   ``4 * 2**(stages - 1)``) on every camera image. Weights come only from a local file
   (``weights_path``); otherwise the trunk starts from random initialisation. Nothing is ever
   downloaded.
2. **Lift**: a 1x1 convolution predicts, per feature pixel, a categorical distribution over
   ``D`` depth bins (``depth_min, depth_min + depth_step, ... < depth_max`` metres along the
   optical axis) and a ``context_dim`` feature; their outer product places the feature at every
   depth, weighted by its probability (Lift-Splat-Shoot, Philion & Fidler 2020).
3. **Splat**: each frustum point is taken to the ego frame with the camera's intrinsics and
   camera-to-ego extrinsics and its weighted feature is summed into the BEV cell it falls in
   (``index_add_``), dropping points outside the ROI or the height band ``z_range``.
4. **BEV head**: stride-2 conv stages reduce the ``bev_cell`` grid by ``bev_stride`` to the token
   grid the heads attend to / sample; tokens carry the metric sine position like the raster
   encoder's.

Frames: camera x right, y down, z forward (OpenCV / nuScenes); ego x forward, y left, z up.
Pixel centres are at integer coordinates, so a feature cell ``j`` of stride ``s`` is centred at
input pixel ``(j + 0.5) * s - 0.5``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch
from torch import Tensor, nn

from ..batch import InputBatch, require_inputs
from ..errors import CheckpointError, ConfigError, ContractError
from ..scene import ROI_X, ROI_Y
from .encoders import SceneEncoder, SceneFeatures, cell_centers
from .layers import metric_encoding

BACKBONES = ("resnet18", "resnet34", "resnet50", "resnet101")


@dataclass(frozen=True)
class CameraEncoderConfig:
    """Everything the camera encoder needs besides the planner width and ROI.

    backbone      torchvision ResNet name (``BACKBONES``)
    weights_path  local ``state_dict`` file of that ResNet (``.pth``/``.pt`` via
                  ``torch.load(weights_only=True)``, or ``.safetensors``); None = random init
    stages        ResNet stages kept (1-4); 3 = stride 16, as BEVDet / VAD's single-scale use
    image_size    (H, W) network input the configs and ``scripts/gpu_check.py`` use; ``forward``
                  accepts any size (the intrinsics must match the images it gets)
    num_cameras   cameras per sample (6 on nuScenes)
    depth_min / depth_max / depth_step  depth bins along the optical axis, metres
    context_dim   lifted feature width C
    bev_cell      splat grid cell, metres (the ROI is split into cells of this size)
    bev_stride    token grid = splat grid / bev_stride (a power of two; stride-2 conv stages)
    z_range       (zmin, zmax) metres in the ego frame; points outside are dropped
    groups        GroupNorm groups of the BEV head
    mean / std    per-channel RGB normalisation of [0, 1] images (ImageNet, what ResNet weights expect)
    """

    backbone: str = "resnet50"
    weights_path: Optional[str] = None
    stages: int = 3
    image_size: tuple[int, int] = (256, 704)
    num_cameras: int = 6
    depth_min: float = 1.0
    depth_max: float = 60.0
    depth_step: float = 1.0
    context_dim: int = 64
    bev_cell: float = 0.5
    bev_stride: int = 2
    z_range: tuple[float, float] = (-5.0, 3.0)
    groups: int = 8
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self) -> None:
        for name in ("image_size", "z_range", "mean", "std"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.backbone not in BACKBONES:
            raise ConfigError(f"CameraEncoderConfig.backbone: expected one of {BACKBONES}, got {self.backbone!r}")
        if not 1 <= self.stages <= 4:
            raise ConfigError(f"CameraEncoderConfig.stages: expected 1..4, got {self.stages}")
        if not 0 < self.depth_min < self.depth_max or self.depth_step <= 0:
            raise ConfigError(
                "CameraEncoderConfig.depth_*: expected 0 < depth_min < depth_max and depth_step > 0, "
                f"got {self.depth_min}, {self.depth_max}, {self.depth_step}"
            )
        if self.bev_stride < 1 or self.bev_stride & (self.bev_stride - 1):
            raise ConfigError(f"CameraEncoderConfig.bev_stride: expected a power of two >= 1, got {self.bev_stride}")
        if self.bev_cell <= 0 or self.context_dim < 1 or self.num_cameras < 1:
            raise ConfigError(
                "CameraEncoderConfig: expected bev_cell > 0, context_dim >= 1, num_cameras >= 1, "
                f"got {self.bev_cell}, {self.context_dim}, {self.num_cameras}"
            )

    @property
    def depths(self) -> Tensor:
        """Depth bin values ``[D]`` metres."""
        return torch.arange(self.depth_min, self.depth_max - 1e-9, self.depth_step, dtype=torch.float64).float()

    @property
    def stride(self) -> int:
        """Image-to-feature stride of the kept ResNet trunk."""
        return 4 * 2 ** (self.stages - 1)


def _load_state_dict(path: Path) -> dict:
    if not path.is_file():
        raise CheckpointError(f"{path}: weights_path: expected an existing ResNet state_dict file, got missing")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise CheckpointError(f"{path}: weights_path: expected a readable state_dict, got {type(exc).__name__}: {str(exc)[:80]}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: weights_path: expected a state_dict mapping, got {type(state).__name__}")
    return state


def resnet_trunk(cfg: CameraEncoderConfig) -> tuple[nn.Sequential, int]:
    """The ResNet stem + first ``cfg.stages`` stages and its output channels (no download, ever)."""
    try:
        import torchvision
    except ImportError as exc:
        raise ConfigError(
            f"CameraEncoderConfig.backbone: expected torchvision to be installed (pip install 'uncad[camera]'), got {exc}"
        ) from None
    net = getattr(torchvision.models, cfg.backbone)(weights=None)
    if cfg.weights_path:
        path = Path(cfg.weights_path)
        state = _load_state_dict(path)
        try:
            missing, unexpected = net.load_state_dict(state, strict=False)
        except RuntimeError as exc:  # shape mismatches
            raise CheckpointError(
                f"{path}: weights_path: expected {cfg.backbone} weights, got {str(exc).splitlines()[-1].strip()[:100]}"
            ) from None
        wanted = [k for k in missing if not k.startswith("fc.")]
        if wanted or unexpected:
            raise CheckpointError(
                f"{path}: weights_path: expected {cfg.backbone} weights, "
                f"got {len(wanted)} missing / {len(unexpected)} unexpected keys (e.g. {(wanted + unexpected)[0]})"
            )
    layers = [net.layer1, net.layer2, net.layer3, net.layer4][: cfg.stages]
    last = layers[-1][-1]
    channels = (last.conv3 if hasattr(last, "conv3") else last.conv2).out_channels
    return nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, *layers), channels


def frustum_points(intrinsics: Tensor, cam_to_ego: Tensor, depths: Tensor, image_hw: tuple, feat_hw: tuple) -> Tensor:
    """Ego-frame points ``[B, N, D, fh, fw, 3]`` of every (depth bin, feature pixel) of every camera.

    intrinsics ``[B, N, 3, 3]`` and cam_to_ego ``[B, N, 4, 4]`` for images of ``image_hw = (H, W)``
    pixels; ``feat_hw = (fh, fw)`` is the feature grid; ``depths [D]`` metres along the optical axis.
    """
    (h, w), (fh, fw) = image_hw, feat_hw
    dev, dt = intrinsics.device, intrinsics.dtype
    u = (torch.arange(fw, device=dev, dtype=dt) + 0.5) * (w / fw) - 0.5
    v = (torch.arange(fh, device=dev, dtype=dt) + 0.5) * (h / fh) - 0.5
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)  # [fh, fw, 3]
    rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(intrinsics), pix)  # z = 1 on the optical axis
    cam = rays.unsqueeze(2) * depths.to(dev, dt).view(1, 1, -1, 1, 1, 1)  # [B, N, D, fh, fw, 3]
    rot, trans = cam_to_ego[..., :3, :3], cam_to_ego[..., :3, 3]
    return torch.einsum("bnij,bndhwj->bndhwi", rot, cam) + trans.view(*trans.shape[:2], 1, 1, 1, 3)


def splat(context: Tensor, depth_prob: Tensor, points: Tensor, extent: tuple, cell: float, z_range: tuple) -> Tensor:
    """Sum lifted features into a BEV grid: ``[B, C, H, W]`` with ``H = (xmax-xmin)/cell`` rows.

    context ``[B, N, C, fh, fw]``, depth_prob ``[B, N, D, fh, fw]``, points ``[B, N, D, fh, fw, 3]``
    (ego frame). Row ``i`` covers x in ``[xmin + i*cell, xmin + (i+1)*cell)``, column ``j`` y likewise
    (the :class:`SceneFeatures` convention). Points outside the extent or ``z_range`` are dropped.
    """
    (x0, x1), (y0, y1) = extent
    hb, wb = int(round((x1 - x0) / cell)), int(round((y1 - y0) / cell))
    b, n, c = context.shape[:3]
    row = torch.floor((points[..., 0] - x0) / cell).long()
    col = torch.floor((points[..., 1] - y0) / cell).long()
    z = points[..., 2]
    keep = (row >= 0) & (row < hb) & (col >= 0) & (col < wb) & (z >= z_range[0]) & (z < z_range[1])
    batch = torch.arange(b, device=context.device).view(b, 1, 1, 1, 1).expand_as(row)
    flat = (batch * hb + row) * wb + col
    feats = depth_prob.unsqueeze(-1) * context.permute(0, 1, 3, 4, 2).unsqueeze(2)  # [B, N, D, fh, fw, C]
    out = context.new_zeros(b * hb * wb, c).index_add_(0, flat[keep], feats[keep])
    return out.view(b, hb, wb, c).permute(0, 3, 1, 2)


def _block(cin: int, cout: int, stride: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(groups, cout), nn.ReLU(inplace=True))


class CameraBEVEncoder(SceneEncoder):
    """``InputBatch.cameras`` -> :class:`SceneFeatures` over ``roi`` with width ``dim`` (module docstring)."""

    def __init__(self, cfg: CameraEncoderConfig, dim: int, roi: tuple = (ROI_X, ROI_Y)) -> None:
        super().__init__()
        self.cfg, self.dim, self.extent = cfg, int(dim), tuple(tuple(map(float, r)) for r in roi)
        (x0, x1), (y0, y1) = self.extent
        for span, name in ((x1 - x0, "x"), (y1 - y0, "y")):
            if abs(span / cfg.bev_cell - round(span / cfg.bev_cell)) > 1e-6:
                raise ConfigError(f"CameraEncoderConfig.bev_cell: expected to divide the ROI {name} span {span} m, got {cfg.bev_cell}")
        groups = min(cfg.groups, max(1, cfg.context_dim // 4))
        if cfg.context_dim % groups or self.dim % groups:
            raise ConfigError(
                f"CameraEncoderConfig.context_dim / dim: expected multiples of {groups} GroupNorm groups, got {cfg.context_dim}, {self.dim}"
            )
        self.trunk, channels = resnet_trunk(cfg)
        self.num_depths = len(cfg.depths)
        self.depth_net = nn.Conv2d(channels, self.num_depths + cfg.context_dim, 1)
        self.register_buffer("depths", cfg.depths, persistent=False)
        self.register_buffer("mean", torch.tensor(cfg.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.std).view(1, 3, 1, 1), persistent=False)
        stages = int(math.log2(cfg.bev_stride))
        head, cin = [_block(cfg.context_dim, cfg.context_dim, 1, groups)], cfg.context_dim
        for _ in range(stages):
            head.append(_block(cin, self.dim, 2, groups))
            cin = self.dim
        self.bev_head = nn.Sequential(*head)
        self.proj = nn.Conv2d(cin, self.dim, 1)
        self.norm = nn.LayerNorm(self.dim)

    def image_features(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """images ``[B, N, 3, H, W]`` in [0, 1] -> (context ``[B, N, C, fh, fw]``, depth logits ``[B, N, D, fh, fw]``)."""
        b, n = images.shape[:2]
        x = (images.flatten(0, 1) - self.mean) / self.std
        out = self.depth_net(self.trunk(x))
        out = out.view(b, n, *out.shape[1:])
        return out[:, :, self.num_depths :], out[:, :, : self.num_depths]

    def lift_splat(self, context: Tensor, depth_logits: Tensor, intrinsics: Tensor, cam_to_ego: Tensor, image_hw: tuple) -> Tensor:
        """Image features -> splatted BEV ``[B, C, H_cell, W_cell]`` (before the BEV head)."""
        points = frustum_points(intrinsics, cam_to_ego, self.depths, image_hw, context.shape[-2:])
        return splat(context, depth_logits.softmax(2), points, self.extent, self.cfg.bev_cell, self.cfg.z_range)

    def forward(self, inputs: InputBatch) -> SceneFeatures:
        """``inputs.cameras`` (images, intrinsics, cam_to_ego) -> tokens/pos ``[B, h*w, D]``, bev ``[B, D, h, w]``."""
        cams = require_inputs(inputs, "CameraBEVEncoder.forward").cameras
        if cams is None:
            raise ContractError("InputBatch.cameras: expected CameraInputs for a camera encoder, got None (raster-only batch)")
        if cams.images.shape[1] != self.cfg.num_cameras:
            raise ContractError(f"CameraInputs.images: expected {self.cfg.num_cameras} cameras, got {tuple(cams.images.shape)}")
        context, depth_logits = self.image_features(cams.images)
        bev = self.lift_splat(context, depth_logits, cams.intrinsics, cams.cam_to_ego, tuple(cams.images.shape[-2:]))
        x = self.proj(self.bev_head(bev))
        b, d, h, w = x.shape
        tokens = self.norm(x.flatten(2).transpose(1, 2))
        bev_out = tokens.transpose(1, 2).reshape(b, d, h, w)
        centres = cell_centers(h, w, self.extent, device=x.device, dtype=x.dtype).reshape(1, h * w, 2)
        pos = metric_encoding(centres, self.extent, d).expand(b, -1, -1)
        return SceneFeatures(tokens=tokens, pos=pos, bev=bev_out, bev_extent=self.extent)


__all__ = ["BACKBONES", "CameraEncoderConfig", "CameraBEVEncoder", "resnet_trunk", "frustum_points", "splat"]
