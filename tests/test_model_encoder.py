"""Scene encoder: the SceneFeatures convention (bev rows <-> x, columns <-> y) and the raster CNN."""

import pytest
import torch
import torch.nn.functional as F

from uncad.batch import InputBatch
from uncad.model.encoders import RasterBEVEncoder, RasterEncoderConfig, SceneFeatures


def _feats(h=15, w=8, extent=((-30.0, 30.0), (-15.0, 15.0))):
    bev = torch.arange(h * w, dtype=torch.float32).reshape(1, 1, h, w)
    tok = bev.flatten(2).transpose(1, 2)
    return SceneFeatures(tok, tok, bev, extent)


def test_cell_centres_and_grid_sample_agree():
    f = _feats()
    c = f.cell_centers()
    assert c.shape == (15, 8, 2)
    torch.testing.assert_close(c[0, 0], torch.tensor([-28.0, -13.125]))  # rear-right cell
    torch.testing.assert_close(c[14, 7], torch.tensor([28.0, 13.125]))  # front-left cell
    # sampling at each cell centre returns that cell's value
    got = F.grid_sample(f.bev, f.grid_coords(c)[None], align_corners=False)
    torch.testing.assert_close(got, f.bev)
    # a point 2 m ahead of the ego falls in the row whose strip contains x = 2 (row 8: [2, 6) m)
    v = F.grid_sample(f.bev, f.grid_coords(torch.tensor([[[[4.0, 0.1]]]])), mode="nearest", align_corners=False)
    assert int(v) == 8 * 8 + 4


def test_raster_encoder_shapes_and_orientation():
    torch.manual_seed(0)
    cfg = RasterEncoderConfig(dim=32, groups=4)
    enc = RasterBEVEncoder(cfg).eval()
    raster = torch.zeros(2, 8, 120, 60)
    raster[1, :, :8, :8] = 5.0  # raster row 0 = front (x = +30), column 0 = left (y = +15)
    f = enc(InputBatch(raster, torch.zeros(2, 2, 2), torch.zeros(2, dtype=torch.long)))
    assert f.bev.shape == (2, 32, 15, 8) and f.tokens.shape == (2, 120, 32) and f.pos.shape == (2, 120, 32)
    assert f.bev_extent == ((-30.0, 30.0), (-15.0, 15.0))
    torch.testing.assert_close(f.tokens.reshape(2, 15, 8, 32).permute(0, 3, 1, 2), f.bev)
    # the blob at the front-left corner changes the front-left BEV cells (high rows, high columns)
    diff = (f.bev[1] - f.bev[0]).abs().sum(0)
    assert diff.argmax() // 8 == 14
    assert diff[11:, 4:].mean() > 2 * diff[:4, :4].mean()
    assert torch.isfinite(f.tokens).all()


def test_raster_flip_matches_the_perception_pixel_mapping():
    """After the encoder's flips, raster pixel (i, j) has the SceneFeatures cell centre of (i, j)."""
    import numpy as np

    from uncad.model.encoders import cell_centers
    from uncad.sim.perception import ego_to_raster, raster_to_ego

    cfg = RasterEncoderConfig()
    assert cfg.raster_x_descending and cfg.raster_y_descending
    centres = cell_centers(120, 60, cfg.roi).numpy()  # convention after the flips
    xy = np.array([[25.3, 12.1], [-29.9, -14.9], [0.1, -7.6]])
    rc = np.rint(ego_to_raster(xy)).astype(int)  # nearest pixel
    flipped = np.stack([119 - rc[:, 0], 59 - rc[:, 1]], -1)
    np.testing.assert_allclose(centres[flipped[:, 0], flipped[:, 1]], raster_to_ego(rc), atol=1e-5)
    np.testing.assert_allclose(centres[flipped[:, 0], flipped[:, 1]], xy, atol=0.25 + 1e-6)


def test_a_width_below_two_groupnorm_groups_is_refused_in_one_line():
    from uncad.errors import ConfigError
    from uncad.model.registry import create_model

    for dim in (0, 1, 3):  # GroupNorm groups = min(8, dim // 4) = 0
        with pytest.raises(ConfigError, match="RasterEncoderConfig.dim"):
            create_model("vad_tiny", dim=dim)
