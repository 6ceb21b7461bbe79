"""Camera configs through ``uncad train`` / ``uncad eval``: a converted miniature nuScenes as a data source.

The miniature dataset is tests/fixtures/mini_nuscenes.py (two scenes, 16 samples, all in no
official split list, six 64 x 36 cameras with fx = fy = 40, cx = 32, cy = 18).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

pytest.importorskip("nuscenes", reason="optional nuscenes-devkit not installed (README: nuScenes with cameras)")
pytest.importorskip("torchvision", reason="optional torchvision not installed (README: nuScenes with cameras)")

from fixtures import mini_nuscenes as mini  # noqa: E402

from uncad.batch import collate  # noqa: E402
from uncad.cli import main  # noqa: E402
from uncad.data import nuscenes as nu  # noqa: E402
from uncad.data import sources  # noqa: E402
from uncad.errors import ConfigError, ContractError, DataError  # noqa: E402
from uncad.data.sources import DataSection  # noqa: E402
from uncad.model.registry import build_model, image_size_of  # noqa: E402

try:
    nu.import_devkit()
except ConfigError as exc:  # installed but not importable (a missing dependency of the extra)
    pytest.skip(str(exc), allow_module_level=True)

CONFIG = str(Path(__file__).resolve().parents[1] / "configs" / "nuscenes" / "toy_vad_uncad.yaml")
NUM_SAMPLES = 16  # scene-0001: 10 keyframes with a 0.5 s history, scene-0002: 8 (see test_nuscenes_convert)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = mini.write_mini_nuscenes(tmp_path_factory.mktemp("nusc"))
    out = root.parent / "converted"
    nu.convert_nuscenes(root, mini.VERSION, out, workers=1)
    return root, out


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_camera_source_batches_carry_the_six_cameras_at_the_models_input_size(converted):
    root, out = converted
    spec = f"nuscenes-converted:{out}:unlisted"
    ds = sources.build_train_set([spec], DataSection(), 0, image_size_of("vad_uncad_cam_toy"))
    assert len(ds) == NUM_SAMPLES and ds.dataroot == root.resolve()  # the dataroot the manifest recorded
    inputs, targets = sources.collate_fn_of(ds)([ds[i] for i in range(3)])
    cams = inputs.cameras
    assert cams.images.shape == (3, 6, 3, 32, 64)  # vad_uncad_cam_toy's camera.image_size
    # 64 x 36 -> 64 x 32: fx unchanged, fy and cy scaled by 32 / 36
    np.testing.assert_allclose(cams.intrinsics[0, 0].numpy(), [[40, 0, 32], [0, 40 * 32 / 36, 16], [0, 0, 1]], rtol=1e-6)
    assert [m.sample_id for m in targets.meta] == [ds[i].meta.sample_id for i in range(3)]
    # a camera model refuses a raster-only batch, so a finished training run was fed cameras
    with pytest.raises(ContractError, match="InputBatch.cameras"):
        build_model("vad_uncad_cam_toy")(collate([ds[0]])[0])


@pytest.mark.parametrize("model", ["vad_uncad_cam_toy", "sparsedrive_uncad_cam_toy"])
def test_train_writes_a_checkpoint_and_eval_reports_on_it(converted, tmp_path, model, one_thread, capsys):
    root, out = converted
    spec = f"nuscenes-converted:{out}:unlisted"
    rc = main(
        [
            "train",
            CONFIG,
            f"model.name={model}",
            f"data.train=[{spec}]",
            f"data.val={spec}",
            f"out_dir={tmp_path}",
            "name=cam",
            "device=cpu",
            "schedule.max_steps=2",
            "checkpoint.every_steps=2",
            "log.every_steps=1",
            "log.progress=false",
        ]
    )
    assert rc == 0
    run = tmp_path / "cam"
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "train/total" in r] == [1, 2]
    val = [r for r in rows if "val/l2" in r]
    assert len(val) == 1 and np.isfinite(val[0]["val/l2"]) and val[0]["val/l2"] > 0
    assert (run / "step-00000002" / "model.safetensors").is_file()

    rc = main(["eval", str(run), "--data", spec, "--out", str(tmp_path / "ev"), "--threads", "1"])
    assert rc == 0
    report = json.loads((tmp_path / "ev" / "report.json").read_text())
    assert report["num_samples"] == NUM_SAMPLES and report["model"]["name"] == model and report["data"] == spec
    assert report["planning"]["stp3"]["all"]["l2"]["num_scored"] > 0
    assert {"nll", "coverage", "num_points"} <= set(report["calibration"])  # both UncAD map heads are Laplace: calibration is reported
    assert (tmp_path / "ev" / "report.md").read_text().startswith(f"# {model}")
    assert model in capsys.readouterr().out


def test_eval_reads_the_images_and_an_explicit_dataroot_overrides_the_recorded_one(converted, tmp_path, one_thread):
    from uncad.scoring import evaluate_planner, predict

    root, out = converted
    planner = build_model("vad_uncad_cam_toy").eval()
    real = sources.load_camera_samples(f"nuscenes-converted:{out}", (32, 64))
    dark_root = tmp_path / "dark"
    shutil.copytree(root, dark_root)
    for jpg in (dark_root / "samples").rglob("*.jpg"):  # same files, every pixel black
        cv2.imwrite(str(jpg), np.zeros((36, 64, 3), np.uint8))
    dark = sources.load_camera_samples(f"nuscenes-converted:{out}:all:{dark_root}", (32, 64))
    assert dark.dataroot == dark_root and len(dark) == len(real) == NUM_SAMPLES
    a, b = predict(planner, real.subset(range(4))), predict(planner, dark.subset(range(4)))
    assert not np.allclose(a.map_points, b.map_points)  # the encoder saw different pictures
    assert evaluate_planner(planner, real.subset(range(4)))["num_samples"] == 4


def test_bad_camera_specs_are_one_line_errors(converted, tmp_path):
    root, out = converted
    data = DataSection()
    with pytest.raises(ConfigError, match="SPLIT one of"):
        sources.parse_camera_spec(f"nuscenes-converted:{out}:everything")
    with pytest.raises(ConfigError, match="expected nuscenes-converted:DIR"):
        sources.parse_camera_spec("nuscenes-converted:")
    with pytest.raises(DataError, match="splits present: unlisted"):  # the fixture's scenes are in no official list
        sources.load_camera_samples(f"nuscenes-converted:{out}:train")
    with pytest.raises(DataError, match="manifest.json.*missing"):
        sources.load_camera_samples(f"nuscenes-converted:{tmp_path}")
    with pytest.raises(DataError, match="dataroot.*no such folder"):
        sources.load_camera_samples(f"nuscenes-converted:{out}:all:{tmp_path / 'gone'}")
    with pytest.raises(ConfigError, match="only camera sources or only raster"):
        sources.build_train_set([f"nuscenes-converted:{out}", "procedural:2:0"], data, 0)
    with pytest.raises(ConfigError, match="data.augment"):
        sources.build_train_set([f"nuscenes-converted:{out}"], DataSection(augment={"mirror_prob": 0.5}), 0)
    with pytest.raises(ConfigError, match="data.sample"):
        sources.build_eval_set(f"nuscenes-converted:{out}", DataSection(sample={"history_steps": 3}), 0)
    # a conversion from before the dataroot was recorded needs it in the spec
    old = tmp_path / "old"
    shutil.copytree(out, old)
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["dataroot"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match="dataroot.*DIR:SPLIT:DATAROOT"):
        sources.load_camera_samples(f"nuscenes-converted:{old}")
    assert len(sources.load_camera_samples(f"nuscenes-converted:{old}:all:{root}")) == NUM_SAMPLES
