"""Dense (two-stage) query selection of the MUE map head: config, forward contract, loss targets."""

import pytest
import torch

from uncad.batch import collate
from uncad.errors import ConfigError
from uncad.model.encoders import cell_centers
from uncad.model.map_head import DenseMapOutput, MapHeadConfig
from uncad.model.map_loss import dense_map_loss
from uncad.model.registry import create_model
from uncad.scene import ROI_X, ROI_Y, MapClass

from model_fixtures import make_sample, tiny_batch


def _dense_for(points: torch.Tensor, h: int = 15, w: int = 8, c: int = 3) -> DenseMapOutput:
    """A dense output on the 15 x 8 grid of the small raster encoder, every cell predicting ``points``."""
    centres = cell_centers(h, w, (ROI_X, ROI_Y)).reshape(h * w, 2)
    return DenseMapOutput(
        logits=torch.zeros(1, c, h * w),
        points=points.expand(1, h * w, *points.shape[-2:]).clone(),
        centres=centres,
        cell=((ROI_X[1] - ROI_X[0]) / h, (ROI_Y[1] - ROI_Y[0]) / w),
    )


def _one_divider_targets():
    """One sample whose only map element is a divider along x at y = -10 m (model_fixtures)."""
    _, targets = collate([make_sample(0, agents=1, elements=1)])
    assert int(targets.map_cls[0, 0]) == int(MapClass.DIVIDER)
    return targets


def test_bad_query_init_is_refused():
    with pytest.raises(ConfigError, match="query_init"):
        MapHeadConfig(query_init="random")


def test_dense_positive_cells_are_the_ones_the_line_passes():
    targets = _one_divider_targets()
    p = targets.map_points.shape[2]
    dense = _dense_for(targets.map_points[0, 0].view(1, 1, p, 2))
    # The loss is lowest when the logits say exactly the cells near the line, class divider.
    d = (dense.centres[:, 1] + 10.0).abs()  # distance of each cell centre to the line y = -10
    radius = 0.5 * (dense.cell[0] ** 2 + dense.cell[1] ** 2) ** 0.5
    want = torch.zeros(1, 3, dense.centres.shape[0])
    want[0, int(MapClass.DIVIDER)] = (d <= radius).float()
    assert 0 < int(want.sum()) < dense.centres.shape[0]
    right = dense_map_loss(DenseMapOutput(want * 20 - 10, dense.points, dense.centres, dense.cell), targets)
    shifted = dense_map_loss(DenseMapOutput(want.roll(1, 1) * 20 - 10, dense.points, dense.centres, dense.cell), targets)
    assert float(right["cls"]) < 1e-3 < float(shifted["cls"])
    # Regression: exact polyline (either direction) costs 0, a 1 m shift costs more.
    assert float(right["reg"]) < 1e-6
    flipped = dense_map_loss(DenseMapOutput(want, dense.points.flip(-2), dense.centres, dense.cell), targets)
    assert float(flipped["reg"]) < 1e-6
    moved = dense.points + torch.tensor([0.0, 1.0])
    assert float(dense_map_loss(DenseMapOutput(want, moved, dense.centres, dense.cell), targets)["reg"]) > 0.01


def test_dense_loss_without_map_elements_is_finite():
    _, targets = tiny_batch(2)
    fields = {f: getattr(targets, f) for f in targets.__dataclass_fields__}
    fields.update(map_mask=torch.zeros_like(targets.map_mask))
    from uncad.batch import TargetBatch

    empty = TargetBatch(**fields)
    p = targets.map_points.shape[2]
    dense = _dense_for(torch.zeros(1, 1, p, 2))
    out = dense_map_loss(
        DenseMapOutput(dense.logits.expand(2, -1, -1), dense.points.expand(2, -1, -1, -1), dense.centres, dense.cell), empty
    )
    assert torch.isfinite(out["cls"]) and float(out["reg"]) == 0.0


@pytest.mark.parametrize("name", ["vad_uncad_tiny", "sparsedrive_uncad_tiny", "vad_base_tiny"])
def test_dense_planner_trains_a_step(name):
    torch.manual_seed(0)
    model = create_model(name, map_query_init="dense")
    assert model.map_head.anchors is None  # no learned anchors to leave unused under DDP
    inputs, targets = tiny_batch(2)
    out = model(inputs)
    losses = model.loss(out, targets)
    assert {"map_dense_cls", "map_dense_reg"} <= set(losses)
    losses["total"].backward()
    unused = [n for n, p_ in model.named_parameters() if p_.requires_grad and p_.grad is None]
    assert not [n for n in unused if n.startswith("map_head")], unused
    # Initial polylines come from the input: two different samples give different references.
    pts = out.map.points
    assert not torch.allclose(pts[0], pts[1])
