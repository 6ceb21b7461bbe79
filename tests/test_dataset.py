"""Dataset: mirror/rotation augmentation, loaders (incl. DistributedSampler), the atomic cache, specs."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import shapely
import torch

from test_samples import make_scene, parked
from uncad.batch import InputBatch, TargetBatch
from uncad.data import dataset as ds
from uncad.data.dataset import (
    AugmentConfig,
    PlanningDataset,
    cache_key,
    cached_samples,
    make_loader,
    mirror_sample,
    read_cache,
    rotate_sample,
    set_epoch,
)
from uncad.data.samples import SampleConfig, build_samples
from uncad.data.splits import load_samples, load_scenes
from uncad.errors import ConfigError, DataError
from uncad.scene import Command, Sample
from uncad.sim.perception import Channel, PerceptionConfig, ego_to_raster

IDEAL = PerceptionConfig.ideal()


@pytest.fixture(scope="module")
def toy_samples() -> list:
    scene = make_scene(
        speed=8.0, yaw_rate=0.5, agents=[parked(30.0, 4.0), parked(20.0, -3.0)], crossings=[[[20, -6], [23, -6], [23, 6], [20, 6]]]
    )
    return build_samples(scene, SampleConfig(), PerceptionConfig(preset="rain"), seed=1)[0]


def assert_samples_equal(a: Sample, b: Sample) -> None:
    for part in ("inputs", "targets"):
        pa, pb = getattr(a, part), getattr(b, part)
        for name, va in vars(pa).items():
            vb = getattr(pb, name)
            if name == "drivable":
                assert (va is None) == (vb is None)
                if va is not None:
                    assert shapely.equals_exact(va, vb, tolerance=0.0), name
            elif isinstance(va, np.ndarray):
                assert va.dtype == vb.dtype and va.shape == vb.shape, name
                np.testing.assert_array_equal(va, vb, err_msg=name)
            else:
                assert va == vb, name
    assert a.meta == b.meta


def test_mirror_swaps_commands_and_flips_everything(toy_samples):
    s = toy_samples[0]
    assert s.inputs.command == Command.LEFT
    m = mirror_sample(s)
    assert m.inputs.command == Command.RIGHT
    np.testing.assert_array_equal(m.targets.ego_future[:, 1], -s.targets.ego_future[:, 1])
    np.testing.assert_array_equal(m.targets.ego_future_yaw, -s.targets.ego_future_yaw)
    np.testing.assert_array_equal(m.targets.agent_boxes[:, 1:3], -s.targets.agent_boxes[:, 1:3])
    np.testing.assert_array_equal(m.targets.map_points[..., 1], -s.targets.map_points[..., 1])
    np.testing.assert_array_equal(m.inputs.raster, s.inputs.raster[:, :, ::-1])
    # The mirrored sample obeys the command rule and mirroring twice is the identity.
    from uncad.scene import command_from_future

    assert command_from_future(m.targets.ego_future, m.targets.ego_future_mask) == Command.RIGHT
    assert_samples_equal(mirror_sample(m), s)
    # A STRAIGHT command stays STRAIGHT.
    straight = build_samples(make_scene(), SampleConfig(), IDEAL)[0][0]
    assert mirror_sample(straight).inputs.command == Command.STRAIGHT


def test_rotation_moves_targets_and_raster_together():
    scene = make_scene(agents=[parked(25.0, 0.0)], dividers_y=())  # agent at ego-frame (20, 0)
    s = build_samples(scene, SampleConfig(), IDEAL)[0][0]
    angle = 0.2
    r = rotate_sample(s, angle, IDEAL)
    want = np.array([20 * np.cos(angle), 20 * np.sin(angle)])
    np.testing.assert_allclose(r.targets.agent_boxes[0, :3], [*want, angle], atol=1e-5)
    np.testing.assert_allclose(r.targets.ego_future[-1], 15.0 * np.array([np.cos(angle), np.sin(angle)]), atol=1e-4)
    occ = r.inputs.raster[Channel.AGENTS_T0]
    new = tuple(np.round(ego_to_raster(want)).astype(int))
    old = tuple(np.round(ego_to_raster(np.array([20.0, 0.0]))).astype(int))
    assert occ[new] > 0.9 and occ[old] == 0.0
    assert r.inputs.command == s.inputs.command
    back = rotate_sample(r, -angle, IDEAL)
    np.testing.assert_allclose(back.targets.map_points, s.targets.map_points, atol=1e-4)
    np.testing.assert_allclose(back.targets.obstacle_boxes, s.targets.obstacle_boxes, atol=1e-4)
    assert shapely.equals_exact(back.targets.drivable, s.targets.drivable, tolerance=1e-6)


def test_dataset_augmentation_is_deterministic_per_epoch(toy_samples):
    aug = AugmentConfig(rotate_max_rad=0.05, mirror_prob=0.5)
    a, b = PlanningDataset(toy_samples, aug, seed=3), PlanningDataset(toy_samples, aug, seed=3)
    for i in range(len(toy_samples)):
        assert_samples_equal(a[i], b[i])
    epoch0 = [a[i].targets.ego_future for i in range(len(a))]
    a.set_epoch(1)
    epoch1 = [a[i].targets.ego_future for i in range(len(a))]
    assert any(not np.array_equal(x, y) for x, y in zip(epoch0, epoch1))
    mirrored = [a[i].inputs.command != toy_samples[i].inputs.command for i in range(len(a))]
    assert 0 < sum(mirrored) < len(a)  # mirror_prob 0.5 mirrors some, not all
    plain = PlanningDataset(toy_samples)
    assert plain[0] is toy_samples[0]
    with pytest.raises(ConfigError, match="mirror_prob"):
        AugmentConfig(mirror_prob=2.0)


def test_loader_batches_and_workers(toy_samples):
    loader = make_loader(PlanningDataset(toy_samples), batch_size=3, shuffle=True, num_workers=0, seed=0)
    batches = list(loader)
    assert len(batches) == -(-len(toy_samples) // 3)
    inputs, targets = batches[0]
    assert isinstance(inputs, InputBatch) and isinstance(targets, TargetBatch)
    assert inputs.raster.shape == (3, 8, 120, 60)
    ids = [m.sample_id for _, t in batches for m in t.meta]
    assert sorted(ids) == sorted(s.meta.sample_id for s in toy_samples)
    # Two workers give the same batches as none (augmentation does not depend on the worker).
    aug = AugmentConfig(rotate_max_rad=0.05, mirror_prob=0.5)
    single = [b[0].raster for b in make_loader(PlanningDataset(toy_samples, aug), 4, shuffle=False)]
    multi = [b[0].raster for b in make_loader(PlanningDataset(toy_samples, aug), 4, shuffle=False, num_workers=2)]
    for x, y in zip(single, multi):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


# Run in a child process: a stall here must fail this test, not hang the suite.
_OPENCV_THEN_WORKERS = """
import time, cv2, numpy as np, sys
sys.path.insert(0, {tests!r})
cv2.GaussianBlur(np.random.rand(2000, 2000).astype(np.float32), (31, 31), 0)  # starts OpenCV's pool
time.sleep(0.5)  # its threads go idle
from test_samples import make_scene
from uncad.data.dataset import PlanningDataset, AugmentConfig, make_loader
from uncad.data.samples import SampleConfig, build_samples
from uncad.sim.perception import PerceptionConfig
samples = build_samples(make_scene(speed=8.0), SampleConfig(), PerceptionConfig(), seed=1)[0][:6]
loader = make_loader(PlanningDataset(samples, AugmentConfig(rotate_max_rad=0.05)), 3, shuffle=False, num_workers=2)
print(sum(len(t.meta) for _, t in loader))
"""


def test_workers_start_after_opencv_ran_in_the_parent():
    """Forked loader workers must start after the parent used OpenCV's thread pool (every test
    process that rendered a raster has). Resizing that pool in a worker (``cv2.setNumThreads``
    in ``worker_init_fn``, as the loader once did) waited forever at 0 % CPU."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    code = _OPENCV_THEN_WORKERS.format(tests=str(Path(__file__).parent))
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        out, err = child.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        os.killpg(child.pid, signal.SIGKILL)  # the child and its stuck workers
        child.communicate()
        pytest.fail("two loader workers did not deliver 6 samples within 240 s after OpenCV ran in the parent (a stall)")
    assert child.returncode == 0, err[-2000:]
    assert out.split()[-1] == "6"


def test_distributed_loader_shards(toy_samples, tmp_path):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'pg'}", rank=0, world_size=1)
    try:
        loader = make_loader(PlanningDataset(toy_samples), batch_size=2, shuffle=True, distributed=True, seed=5)
        assert isinstance(loader.sampler, torch.utils.data.DistributedSampler)
        first = [m.sample_id for _, t in loader for m in t.meta]
        set_epoch(loader, 1)
        second = [m.sample_id for _, t in loader for m in t.meta]
        assert sorted(first) == sorted(second) and len(first) == len(toy_samples)
        assert first != second  # a new shuffle each epoch
    finally:
        dist.destroy_process_group()


def test_cache_round_trip_exact(toy_samples, tmp_path):
    folder = ds.write_cache(tmp_path / "c", toy_samples, build_samples(make_scene(), SampleConfig(), IDEAL)[1], {})
    back, report = read_cache(folder)
    assert len(back) == len(toy_samples)
    for a, b in zip(toy_samples, back):
        assert_samples_equal(a, b)
    assert report.total == 3
    assert not list(folder.glob("*.tmp")) and not list(folder.glob(".*"))
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["format"] == ds.CACHE_FORMAT and "pickle" not in (folder / "manifest.json").read_text()
    with np.load(folder / manifest["shards"][0]["file"], allow_pickle=False) as z:  # no object arrays
        assert all(z[k].dtype != object for k in z.files)


def test_cache_never_reads_partial_files(toy_samples, tmp_path, monkeypatch):
    calls = []

    def fake_load(spec, sc, pc, seed):
        calls.append(spec)
        return toy_samples, build_samples(make_scene(), SampleConfig(), IDEAL)[1]

    monkeypatch.setattr("uncad.data.splits.load_samples", fake_load)
    folder = tmp_path / cache_key("toy", SampleConfig(), IDEAL, 0)
    # A crash mid-write: a temporary shard and no manifest. It must be rebuilt, not read.
    folder.mkdir(parents=True)
    (folder / ".shard_00000.npz.abc.tmp").write_bytes(b"PK\x03\x04 truncated")
    samples, _ = cached_samples("toy", SampleConfig(), IDEAL, 0, cache_dir=tmp_path)
    assert calls == ["toy"] and len(samples) == len(toy_samples)
    cached_samples("toy", SampleConfig(), IDEAL, 0, cache_dir=tmp_path)
    assert calls == ["toy"]  # the second call reads the cache
    # A shard truncated after the manifest was written is refused by its hash and rebuilt.
    shard = folder / "shard_00000.npz"
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(DataError, match="sha256"):
        read_cache(folder)
    cached_samples("toy", SampleConfig(), IDEAL, 0, cache_dir=tmp_path)
    assert calls == ["toy", "toy"]
    # A write that crashes leaves no manifest and no final file behind.
    crash = tmp_path / "crash"

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError):
        ds.write_cache(crash, toy_samples, build_samples(make_scene(), SampleConfig(), IDEAL)[1], {})
    assert os.listdir(crash) == []


def test_cache_key_depends_on_inputs():
    base = cache_key("real-val", SampleConfig(), PerceptionConfig(), 0)
    assert base == cache_key("real-val", SampleConfig(), PerceptionConfig(), 0)
    assert (
        len(
            {
                base,
                cache_key("real-train", SampleConfig(), PerceptionConfig(), 0),
                cache_key("real-val", SampleConfig(start_offset=1), PerceptionConfig(), 0),
                cache_key("real-val", SampleConfig(), PerceptionConfig(preset="night"), 0),
                cache_key("real-val", SampleConfig(), PerceptionConfig(), 1),
            }
        )
        == 5
    )


def test_cache_key_follows_the_sample_code_not_the_closed_loop_simulator():
    """The key hashes the code that makes samples (importers, builder, sensor simulator, contract);
    the closed-loop simulator under sim/ and the CLIs make no samples and are left out."""
    from uncad.data.cache import fingerprint_files

    names = {p.relative_to(p.parents[1]).as_posix() if p.parent.name in ("sim", "data") else p.name for p in fingerprint_files()}
    assert {"sim/perception.py", "data/samples.py", "data/cache.py", "scene.py", "geometry.py"} <= names
    assert not names & {"sim/rollout.py", "sim/vehicle.py", "sim/agents.py", "data/cli.py"}


def test_cache_key_survives_reformatting_but_not_a_code_change(tmp_path, monkeypatch):
    """The code enters the key as its syntax tree: a formatter's line breaks, parentheses,
    trailing commas and comments keep every cache; a changed expression names a new one."""
    import uncad.data.cache as cache

    src = tmp_path / "uncad" / "data" / "builder.py"
    src.parent.mkdir(parents=True)
    monkeypatch.setattr(cache, "_PACKAGE", tmp_path / "uncad")
    monkeypatch.setattr(cache, "fingerprint_files", lambda: [src])

    def key(text: str) -> str:
        src.write_text(text)
        return cache._code_fingerprint()

    base = key("def f(a, b):\n    return a + 2 * b\n")
    assert key("# a comment\ndef f(a,\n      b,):\n    return (a + (2 * b))  # why\n") == base
    assert key("def f(a, b):\n    return a + 3 * b\n") != base


def test_specs_and_bad_specs(tmp_path):
    with pytest.raises(DataError, match="no-such-dir: data spec"):
        load_scenes("no-such-dir")
    with pytest.raises(ConfigError, match="procedural:N:SEED"):
        load_scenes("procedural:ten:0")
    with pytest.raises(DataError, match="none found"):
        load_scenes(str(tmp_path))
    scenes = load_scenes("procedural:2:0")
    assert len(scenes) == 2 and all(s.metadata.source == "procedural" for s in scenes)
    again = load_scenes("procedural:2:0")
    np.testing.assert_array_equal(scenes[0].ego_xy, again[0].ego_xy)
    sharp = load_scenes("procedural-sharp:3:0")
    assert all(s.metadata.extra["layout"] == "curve" and s.metadata.extra["curve_radius_min"] <= 30.0 for s in sharp)


# ---------------------------------------------------------------- real data (the shipped copies)


@pytest.fixture(scope="module")
def real_val():
    return load_samples("real-val", SampleConfig(), PerceptionConfig(), seed=0)


def test_real_val_mirror_and_cache(real_val, tmp_path):
    samples, report = real_val
    # Mirroring real samples swaps LEFT/RIGHT and agrees with the command rule.
    from uncad.scene import command_from_future

    for s in samples:
        m = mirror_sample(s)
        assert m.inputs.command == command_from_future(m.targets.ego_future, m.targets.ego_future_mask)
    folder = ds.write_cache(tmp_path / "real", samples, report, {"spec": "real-val"})
    back, back_report = read_cache(folder)
    assert back_report.counts == report.counts
    for a, b in zip(samples, back):
        assert_samples_equal(a, b)


def test_real_scene_paths():
    from uncad.data.real import data_dir

    one = load_scenes(str(data_dir() / "nuscenes" / "scene-0061.json"))
    assert [s.metadata.scene_id for s in one] == ["scene-0061"]
    folder = load_scenes(str(data_dir() / "av2"))
    assert len(folder) == 4 and {s.metadata.source for s in folder} == {"av2"}
    assert len(load_scenes("real-all")) == len(load_scenes("real-train")) + len(load_scenes("real-val"))


# ---------------------------------------------------------------- the `uncad data` command line


def test_cli_inspect_and_render(tmp_path, capsys):
    from uncad.cli import main

    assert main(["data", "inspect", "real-val"]) == 0
    out = capsys.readouterr().out
    assert "3 scenes, 558 frames" in out
    assert "not enough history: 6" in out and "commands:" in out and "ped_crossing" in out
    png = tmp_path / "s.png"
    assert main(["data", "render", "real-val", "--index", "40", "--out", str(png), "--preset", "night"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size < 300_000
    assert "scene-0655:00065" in capsys.readouterr().out
    # Bad input: one line on stderr, exit code 2, nothing written.
    n = len(build_samples(load_scenes("procedural:1:0")[0], SampleConfig(), IDEAL)[0])
    assert main(["data", "render", "procedural:1:0", "--index", str(n), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--index" in err and f"below {n}" in err
    assert not (tmp_path / "x.png").exists()
    assert main(["data", "inspect", str(tmp_path / "missing")]) == 2
    assert "data spec" in capsys.readouterr().err


def test_cache_key_follows_the_files_a_path_spec_reads(tmp_path):
    from uncad.data.real import data_dir

    src = data_dir() / "nuscenes" / "scene-0061.json"
    copy = tmp_path / "scene-0061.json"
    copy.write_bytes(src.read_bytes())
    (tmp_path / "scene-0061.npz").write_bytes(src.with_suffix(".npz").read_bytes())
    before = cache_key(str(tmp_path), SampleConfig(), PerceptionConfig(), 0)
    assert before == cache_key(str(tmp_path), SampleConfig(), PerceptionConfig(), 0)
    os.utime(copy, ns=(copy.stat().st_atime_ns, copy.stat().st_mtime_ns + 10**9))  # the log was re-written
    assert cache_key(str(tmp_path), SampleConfig(), PerceptionConfig(), 0) != before


def test_derived_specs_follow_the_files_of_the_spec_they_derive_from(tmp_path):
    """views:PATH and recover:views:PATH read PATH's logs: re-converting a log must miss their
    caches too, not only the plain spec's."""
    from uncad.data.cache import _data_fingerprint

    log = tmp_path / "logs" / "a.json"
    log.parent.mkdir()
    log.write_text("{}")
    root = str(log.parent)
    assert _data_fingerprint(f"views:{root}") == _data_fingerprint(f"recover:views:{root}") == _data_fingerprint(root) != []
    assert _data_fingerprint("recover:views:real-train") == _data_fingerprint("real-train") != []
    assert _data_fingerprint("views:") == [] and _data_fingerprint("recover:") == []  # not the working directory
    keys = {spec: cache_key(spec, SampleConfig(), PerceptionConfig(), 0) for spec in (f"views:{root}", f"recover:views:{root}")}
    log.write_text('{"edited": true}')
    assert all(cache_key(spec, SampleConfig(), PerceptionConfig(), 0) != k for spec, k in keys.items())
