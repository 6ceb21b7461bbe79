"""Paired comparison (uncad.metrics.compare): per-sample stp3 Avg matches aggregate, block ids,
and the block bootstrap on hand-built cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uncad.errors import ContractError
from uncad.metrics.compare import log_time_segment_ids, paired_bootstrap, paired_table, per_sample_stp3_avg, segment_ids
from uncad.metrics.results import MetricResult, ProtocolConfig, aggregate


def _result(value, valid=None, sample_valid=None, complete=None, name="m"):
    v = np.asarray(value, float)
    n = len(v)
    return MetricResult(
        name,
        v,
        np.ones(v.shape, bool) if valid is None else np.asarray(valid, bool),
        np.ones(n, bool) if sample_valid is None else np.asarray(sample_valid, bool),
        np.ones(n, bool) if complete is None else np.asarray(complete, bool),
    )


def test_per_sample_stp3_avg_by_hand_and_matches_aggregate():
    r = _result([[1, 2, 3, 4, 5, 6], [0, 0, 0, 0, 0, 6]])
    values, mask = per_sample_stp3_avg(r)
    # sample 0: mean(1,2)=1.5, mean(1..4)=2.5, mean(1..6)=3.5 -> 2.5; sample 1: 0, 0, 1 -> 1/3
    assert np.allclose(values, [2.5, 1 / 3]) and mask.all()
    assert values[mask].mean() == pytest.approx(aggregate(r, "stp3").columns["avg"], abs=1e-12)


def test_per_sample_stp3_avg_leaves_out_incomplete_unscorable_and_invalid_steps():
    rng = np.random.default_rng(3)
    v = rng.random((7, 6))
    valid = np.ones((7, 6), bool)
    valid[4, 5] = False  # a missing step inside the horizon: stp3 drops the sample
    r = _result(v, valid=valid, sample_valid=[1, 0, 1, 1, 1, 1, 1], complete=[1, 1, 0, 1, 1, 1, 1])
    values, mask = per_sample_stp3_avg(r)
    assert mask.tolist() == [True, False, False, True, False, True, True]
    assert np.isnan(values[~mask]).all()
    assert values[mask].mean() == pytest.approx(aggregate(r, "stp3").columns["avg"], abs=1e-12)
    cfg = ProtocolConfig(horizon_steps=(1, 3), labels=("a", "b"))  # windows come from the config
    values, mask = per_sample_stp3_avg(r, cfg)
    assert values[mask].mean() == pytest.approx(aggregate(r, "stp3", cfg).columns["avg"], abs=1e-12)
    assert values[0] == pytest.approx((v[0, 0] + v[0, :3].mean()) / 2)


def test_per_sample_stp3_avg_on_real_data_matches_aggregate():
    from uncad.data.sources import load_data
    from uncad.metrics.report import planning_results
    from uncad.metrics.planning import PlanningTargets

    torch.set_num_threads(1)
    samples = load_data("real-val")
    targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    rng = np.random.default_rng(0)
    traj = np.stack([s.targets.ego_future for s in samples]) + rng.normal(0, 1.0, (len(samples), 6, 2))
    results = planning_results(traj.astype(np.float32), targets)
    for name in ("l2", "collision_grid", "dacr"):
        values, mask = per_sample_stp3_avg(results[name])
        agg = aggregate(results[name], "stp3")
        assert int(mask.sum()) == agg.num_scored > 0 and agg.columns["avg"] > 0
        assert values[mask].mean() == pytest.approx(agg.columns["avg"], abs=1e-12)
    # the scripts' one-call helper gives the same per-sample values and masks
    from uncad.metrics.report import per_sample_planning

    per = per_sample_planning(traj, targets)
    assert sorted(per) == ["collision_grid", "dacr", "l2"]
    for name, (values, mask) in per.items():
        ref_values, ref_mask = per_sample_stp3_avg(results[name])
        assert np.array_equal(mask, ref_mask) and np.allclose(values[mask], ref_values[mask], rtol=0, atol=1e-12)
    assert list(per_sample_planning(traj, targets, ("l2",))) == ["l2"]
    with pytest.raises(ContractError, match="per_sample_planning.metrics: expected names of .*got \\['speed'\\]"):
        per_sample_planning(traj, targets, ("l2", "speed"))


def test_segment_ids_group_by_log_and_order_by_frame():
    ids = ["a:00010", "a:00005", "b:00001", "a:00020", "a:00015", "b:00003"]
    assert segment_ids(ids, 2).tolist() == [0, 0, 2, 1, 1, 2]  # a: 5,10 | 15,20 ; b: 1,3
    assert segment_ids(ids[:3], 10).tolist() == [0, 0, 1]
    assert segment_ids(ids[:3], 1).tolist() == [1, 0, 2]
    assert segment_ids(["scene-1:2", "scene-1:10", "x:y:3"], 1).tolist() == [0, 1, 2]  # numeric frames, log may hold ':'
    with pytest.raises(ContractError, match="expected '<log>:<frame>'"):
        segment_ids(["nocolon"], 2)
    with pytest.raises(ContractError, match="integer frame"):
        segment_ids(["a:b"], 2)
    with pytest.raises(ContractError, match="positive integer"):
        segment_ids(ids, 0)


def test_segment_ids_on_real_val_make_blocks_of_consecutive_frames():
    from uncad.data.sources import load_data

    ids = [s.meta.sample_id for s in load_data("real-val")]
    blocks = segment_ids(ids, 10)
    for b in np.unique(blocks):
        members = [ids[i] for i in np.flatnonzero(blocks == b)]
        assert 1 <= len(members) <= 10 and len({m.rpartition(":")[0] for m in members}) == 1


def test_identical_models_give_zero_difference():
    rng = np.random.default_rng(1)
    base = rng.random((3, 40))
    res = paired_bootstrap(base, base.copy(), np.ones(40, bool), np.arange(40) // 5, n_boot=500)
    assert res["diff"] == 0 and res["ci95"] == [0.0, 0.0] and res["p_lower"] == 0 and res["p_higher"] == 0
    assert res["num_samples"] == 40 and res["num_blocks"] == 8 and res["relative"] == 0


def test_constant_shift_is_recovered_exactly():
    rng = np.random.default_rng(2)
    base = rng.random((2, 30)) + 1
    other = base[:1] - 0.1  # seeds differ between the models: S=2 vs S=1
    mask = np.ones(30, bool)
    mask[[3, 17]] = False
    res = paired_bootstrap(base, other, mask, np.arange(30) // 10, n_boot=1000)
    assert res["diff"] == pytest.approx(-0.1 + (base[0] - base.mean(0))[mask].mean())
    res = paired_bootstrap(base, base - 0.1, mask, np.arange(30) // 10, n_boot=1000)
    assert res["diff"] == pytest.approx(-0.1) and res["ci95"] == pytest.approx([-0.1, -0.1])
    assert res["p_lower"] == 1 and res["p_higher"] == 0 and res["num_samples"] == 28 and res["num_blocks"] == 3
    assert res["base"] == pytest.approx(base.mean(0)[mask].mean()) and res["relative"] == pytest.approx(-0.1 / res["base"])


def test_one_block_carrying_all_the_difference_is_not_significant_with_few_blocks():
    base = np.zeros(40)
    other = base.copy()
    other[:10] = -1.0  # only block 0 differs
    blocks = np.arange(40) // 10
    res = paired_bootstrap(base, other, np.ones(40, bool), blocks, n_boot=4000)
    assert res["diff"] == pytest.approx(-0.25) and res["relative"] is None  # base mean 0
    lo, hi = res["ci95"]
    assert lo < 0 <= hi  # a draw without block 0 has difference 0: P = (3/4)^4 ≈ 0.32
    assert res["p_lower"] == pytest.approx(1 - 0.75**4, abs=0.03)
    # a per-sample bootstrap (block 1) of the same data overstates the confidence
    per_sample = paired_bootstrap(base, other, np.ones(40, bool), np.arange(40), n_boot=4000)
    assert per_sample["ci95"][1] < 0 and per_sample["p_lower"] > 0.99


def test_bootstrap_is_deterministic_per_seed_and_ignores_masked_values():
    rng = np.random.default_rng(4)
    base, other = rng.random((3, 50)), rng.random((2, 50))
    mask = rng.random(50) > 0.2
    blocks = np.arange(50) // 7
    a = paired_bootstrap(base, other, mask, blocks, seed=5, n_boot=2000)
    assert a == paired_bootstrap(base, other, mask, blocks, seed=5, n_boot=2000)
    assert a["ci95"] != paired_bootstrap(base, other, mask, blocks, seed=6, n_boot=2000)["ci95"]
    base2 = base.copy()
    base2[:, ~mask] = np.nan  # per_sample_stp3_avg leaves NaN there
    assert paired_bootstrap(base2, other, mask, blocks, seed=5, n_boot=2000) == a
    assert a["ci95"][0] <= a["diff"] <= a["ci95"][1] and a["p_lower"] + a["p_higher"] == pytest.approx(1)


def test_bootstrap_contract_errors_are_one_line():
    ok = np.zeros((2, 5))
    mask, blocks = np.ones(5, bool), np.arange(5)
    cases = [
        (dict(base=ok, other=np.zeros((2, 4))), "expected base \\[S, N\\]"),
        (dict(mask=np.ones(4, bool)), "mask \\(4,\\)"),
        (dict(blocks=np.arange(6)), "blocks \\(6,\\)"),
        (dict(mask=np.zeros(5, bool)), "at least one sample"),
        (dict(mask=np.ones(5)), "bool array"),
        (dict(base=np.zeros((0, 5))), "per-seed"),
        (dict(other=np.full((1, 5), np.nan)), "finite"),
        (dict(n_boot=0), "n_boot"),
    ]
    for kw, msg in cases:
        args = dict(base=ok, other=ok, mask=mask, blocks=blocks) | kw
        with pytest.raises(ContractError, match=msg) as e:
            paired_bootstrap(**args)
        assert "\n" not in str(e.value)


def test_paired_table_rows_and_scales():
    res = paired_bootstrap(np.full(20, 0.02), np.full(20, 0.01), np.ones(20, bool), np.arange(20) // 10, n_boot=100)
    l2 = paired_bootstrap(np.full(20, 1.0), np.full(20, 1.25), np.ones(20, bool), np.arange(20) // 10, n_boot=100)
    md = paired_table([{"family": "vad", "metric": "collision_grid", **res}, {"family": "vad", "metric": "l2", **l2}], block=10, n_boot=100)
    lines = md.splitlines()
    assert lines[0] == "| Family | Metric | baseline | UncAD | difference | 95 % CI | P(UncAD lower) |"
    assert lines[2] == "| vad | CR (%) | 2.00 | 1.00 | -1.00 | [-1.00, -1.00] | 1.000 |"
    assert lines[3] == "| vad | DE (m) | 1.00 | 1.25 | +0.25 | [+0.25, +0.25] | 0.000 |"
    assert "10-sample segments" in md and "100 bootstrap draws" in md and "20/2" in md


def test_bootstrap_blocks_switch_to_log_time_windows_once_a_sample_is_a_vehicle_view():
    from uncad.metrics.compare import bootstrap_blocks
    from uncad.scene import SampleMeta

    def meta(scene, frame, t):
        return SampleMeta(sample_id=f"{scene}:{frame:05d}", scene_id=scene, source="test", frame=frame, timestamp=t)

    ego = [meta("log-a", f, f * 0.5) for f in range(0, 60, 5)] + [meta("log-b", f, f * 0.5) for f in range(0, 30, 5)]
    ids, note = bootstrap_blocks(ego, 4)
    assert "4-sample segments" in note and ids.tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4, 4]
    # with vehicle views, each car would otherwise be a "log" of its own: block by log x 5 s instead
    views = [meta("log-a~car1", 0, 1.0), meta("log-a~car2", 0, 2.0), meta("log-a~car3", 0, 7.0), meta("log-b~car1", 0, 1.0)]
    ids, note = bootstrap_blocks(ego[:2] + views, 4)
    assert "5 s window" in note
    assert ids[0] == ids[1] == ids[2] == ids[3]  # log-a 0-5 s: the ego and cars 1, 2
    assert len({ids[0], ids[4], ids[5]}) == 3  # log-a 5-10 s and log-b 0-5 s are blocks of their own


def test_log_time_segments_put_simultaneous_views_of_one_log_together():
    scenes = ["log-a", "log-a~car1", "log-a~car2", "log-a~car1", "log-b~car1", "log-b"]
    times = [0.0, 1.0, 4.9, 5.0, 1.0, 12.0]
    ids = log_time_segment_ids(scenes, times, 5.0)
    # log-a window 0 holds the ego and both cars; log-a 5-10 s, log-b 0-5 s and 10-15 s are blocks of their own
    assert ids[0] == ids[1] == ids[2] and len({ids[0], ids[3], ids[4], ids[5]}) == 4
    assert ids.dtype == np.int64 and ids.shape == (6,)
    assert log_time_segment_ids(["x"], [-0.5], 5.0).tolist() == [0]  # negative times still bin
    with pytest.raises(ContractError, match="seconds"):
        log_time_segment_ids(scenes, times, 0)
    with pytest.raises(ContractError, match="finite timestamps"):
        log_time_segment_ids(scenes, times[:2], 5.0)
