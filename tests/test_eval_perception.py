"""`--perception`: evaluation under a degraded sensor raster (uncad eval / ablate / demo)."""

import numpy as np
import pytest

from uncad.cli import main
from uncad.errors import ConfigError
from uncad.eval import load_data


def test_night_preset_degrades_the_raster_and_keeps_the_targets():
    clear = load_data("real-val", limit=4)
    night = load_data("real-val", limit=4, perception="night")
    assert [s.meta.sample_id for s in clear] == [s.meta.sample_id for s in night]
    for c, n in zip(clear, night):
        np.testing.assert_array_equal(c.targets.ego_future, n.targets.ego_future)  # only the sensor changes
        np.testing.assert_array_equal(c.targets.map_points, n.targets.map_points)
    diff = np.mean([np.abs(c.inputs.raster - n.inputs.raster).mean() for c, n in zip(clear, night)])
    assert diff > 0.01
    # "clear" is the default preset
    explicit = load_data("real-val", limit=4, perception="clear")
    np.testing.assert_array_equal(explicit[0].inputs.raster, clear[0].inputs.raster)


def test_unknown_preset_is_refused():
    with pytest.raises(ConfigError, match="--perception: expected one of clear, rain, night"):
        load_data("real-val", limit=2, perception="fog")


def test_eval_cli_records_the_preset(tmp_path):
    out = tmp_path / "ev"
    assert main(["eval", "checkpoints/vad_base", "--data", "real-val", "--limit", "6", "--perception", "rain", "--threads", "1", "--out", str(out)]) == 0
    import json

    rep = json.loads((out / "report.json").read_text())
    assert rep["perception"] == "rain" and rep["num_samples"] == 6
