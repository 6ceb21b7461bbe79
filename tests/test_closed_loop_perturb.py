"""Perturbed closed-loop starts (issue #13): the perturbation's geometry on hand-built scenes,
the benchmark spec and its one-line errors, pairing two planners' reports rollout by rollout,
the comparison strip, and one short real-data run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from uncad import closed_loop as cl
from uncad.errors import ConfigError, ContractError
from uncad.geometry import world_to_local
from uncad.metrics.compare import paired_closed_loop
from uncad.scene import AgentClass, Scene
from uncad.sim.perturb import PRESETS, PerturbationSpec, RolloutStart, StartPerturbation, parse_perturbation, perturb_start

from test_closed_loop import LANE_Y, LaneCentrePolicy, StraightPolicy, road_scene


def _start(scene: Scene, frame: int = 10, **kw) -> RolloutStart:
    return RolloutStart(scene.metadata.scene_id, frame, StartPerturbation(**kw), frame * 0.1)


class Spy:
    """Records the inputs and contexts of every plan step, then plans like ``inner``."""

    def __init__(self, inner):
        self.inner, self.seen = inner, []

    def __call__(self, inputs, contexts):
        self.seen.append((inputs.ego_history.numpy().copy(), [c.pose.copy() for c in contexts], [c.speed for c in contexts]))
        return self.inner(inputs, contexts)


# ----------------------------------------------------------------------------------------------
# The perturbation's geometry
# ----------------------------------------------------------------------------------------------


def test_zero_perturbation_reproduces_the_unperturbed_rollout_exactly():
    scene = road_scene(frames=60)
    plain = cl.simulate(scene, LaneCentrePolicy())
    zero = cl.simulate(scene, LaneCentrePolicy(), start=_start(scene))
    for k in ("frames", "ego", "accel", "steer", "plans", "commands", "agent_xy"):
        np.testing.assert_array_equal(getattr(zero, k), getattr(plain, k), err_msg=k)
    assert plain.name == "road" and zero.name == "road@t1.0_lat+0.00_hdg+0.00_spd1.00"
    # And through the report: a spec of zeros gives the unperturbed rows plus the start's record.
    rows = cl.evaluate_closed_loop([scene], LaneCentrePolicy())["scenes"]
    prow = cl.evaluate_closed_loop([scene], LaneCentrePolicy(), perturb=parse_perturbation(["lateral=0"]))["scenes"]
    assert len(prow) == 1 and prow[0]["perturbation"] == dict(lateral_m=0.0, heading_deg=0.0, speed_scale=1.0)
    assert {k: v for k, v in prow[0].items() if k not in ("rollout", "start_s", "draw", "perturbation")} == rows[0]
    np.testing.assert_array_equal(perturb_start(plain.ego, 0, StartPerturbation()), plain.ego)


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, 2.5])
def test_lateral_offset_moves_the_start_to_the_left_of_the_logged_heading(heading):
    scene = road_scene(frames=40, heading=heading)
    x0, y0 = scene.ego_xy[10]
    spy = Spy(StraightPolicy())
    roll = cl.simulate(scene, spy, start=_start(scene, lateral_m=1.0))
    left = np.array([-math.sin(heading), math.cos(heading)])
    np.testing.assert_allclose(roll.ego[0, :2], [x0, y0] + left, atol=1e-12)
    assert roll.ego[0, 2] == pytest.approx(heading) and roll.ego[0, 3] == pytest.approx(10.0)
    np.testing.assert_allclose(world_to_local(scene.ego_xy[10:11], roll.ego[0, :2], heading), [[0.0, -1.0]], atol=1e-12)
    # The past moved with it: the history (ego frame) is the unperturbed one, the pose the moved one.
    plain = Spy(StraightPolicy())
    cl.simulate(scene, plain)
    np.testing.assert_allclose(spy.seen[0][0], plain.seen[0][0], atol=1e-5)
    np.testing.assert_allclose(spy.seen[0][1][0][:2], [x0, y0] + left, atol=1e-12)


def test_heading_and_speed_perturbations_change_the_initial_state_and_its_history():
    scene = road_scene(frames=40)
    x0, y0 = scene.ego_xy[10]
    spy = Spy(StraightPolicy())
    roll = cl.simulate(scene, spy, start=_start(scene, heading_deg=5.0, speed_scale=0.8))
    np.testing.assert_allclose(roll.ego[0], [x0, y0, math.radians(5.0), 8.0], atol=1e-12)
    assert spy.seen[0][2][0] == pytest.approx(8.0)  # the policy's context sees the scaled speed
    # History of 1 s at 10 m/s, scaled to 8 m/s: (-8, 0) and (-4, 0) in the perturbed ego frame.
    np.testing.assert_allclose(spy.seen[0][0][0], [[-8.0, 0.0], [-4.0, 0.0]], atol=1e-5)
    # A standing start: the history collapses onto the start and the car starts from rest.
    stand = cl.simulate(scene, StraightPolicy(speed=0.0), start=_start(scene, speed_scale=0.0))
    assert stand.ego[0, 3] == 0.0 and stand.ego[:, 3].max() < 0.5


def test_lane_keeping_policy_recovers_from_a_lateral_offset():
    scene = road_scene(frames=100)
    roll = cl.simulate(scene, LaneCentrePolicy(), start=_start(scene, lateral_m=1.5))
    assert roll.ego[0, 1] == pytest.approx(LANE_Y + 1.5)
    assert abs(roll.ego[-1, 1] - LANE_Y) < 0.1  # back on the lane centre
    m = cl.scene_metrics(scene, roll)
    assert m["drivable_compliance"] == 1.0 and m["collisions"] == 0


def test_a_start_of_another_scene_is_refused():
    with pytest.raises(ContractError, match="expected a start of scene 'road'"):
        cl.simulate(road_scene(frames=30), StraightPolicy(), start=RolloutStart("other", 10))


# ----------------------------------------------------------------------------------------------
# The benchmark spec
# ----------------------------------------------------------------------------------------------


def test_designs_give_the_documented_starts():
    scene = road_scene(frames=200)
    grid = parse_perturbation(["lateral=-0.5,0,0.5", "heading=-5,5", "speed=0.8,1.2"])
    starts, left = grid.starts_for(scene, 10)
    assert len(starts) == 12 and not left and len({s.name for s in starts}) == 12
    axes, _ = parse_perturbation(["design=axes lateral=-1,1 heading=-5,5 speed=0.8,1.2"]).starts_for(scene, 10)
    assert [s.perturbation for s in axes] == [
        StartPerturbation(),
        StartPerturbation(lateral_m=-1.0),
        StartPerturbation(lateral_m=1.0),
        StartPerturbation(heading_deg=-5.0),
        StartPerturbation(heading_deg=5.0),
        StartPerturbation(speed_scale=0.8),
        StartPerturbation(speed_scale=1.2),
    ]
    std, left = PRESETS["standard"].starts_for(scene, 10)
    assert len(std) == 21 and [s.start_frame for s in std[::7]] == [10, 70, 130] and not left
    # A 15 s log has 2 s after 13 s: kept; a 14 s log has less: that start time is left out.
    short, left = PRESETS["standard"].starts_for(road_scene(frames=141), 10)
    assert len(short) == 14 and left == ["road from 13.0 s: 1.0 s of log left, expected >= 2 s"]
    assert parse_perturbation(["standard"]) == PRESETS["standard"]
    assert parse_perturbation(["standard", "seconds=4"]).name == "standard+"


def test_same_spec_and_seed_give_the_same_starts_for_two_planners():
    scenes = [road_scene(frames=80, name="s0"), road_scene(frames=80, speed=6.0, name="s1")]
    spec = parse_perturbation(["draws=4", "lateral=-1,1", "heading=-5,5", "speed=0.8,1.2", "seed=7"])
    a, b = cl.benchmark_starts(scenes, spec), cl.benchmark_starts(scenes, spec)
    assert a[1] == b[1] and len(a[1]) == 8
    assert len({s.name for s in a[1]}) == 8 and all("_d0" in s.name for s in a[1])
    p = [s.perturbation for s in a[1]]
    assert all(-1 <= q.lateral_m <= 1 and -5 <= q.heading_deg <= 5 and 0.8 <= q.speed_scale <= 1.2 for q in p)
    assert p[:4] != p[4:]  # each scene its own draws
    other = cl.benchmark_starts(scenes, PerturbationSpec(**{**spec.__dict__, "seed": 8}))
    assert [s.perturbation for s in other[1]] != p
    # Two planners on the same spec: the same rollouts under the same names, pairable.
    r1 = cl.evaluate_closed_loop(scenes, LaneCentrePolicy(), cl.ClosedLoopConfig(seconds=3.0), perturb=spec)
    r2 = cl.evaluate_closed_loop(scenes, StraightPolicy(), cl.ClosedLoopConfig(seconds=3.0), perturb=spec)
    assert [(r["rollout"], r["perturbation"]) for r in r1["scenes"]] == [(r["rollout"], r["perturbation"]) for r in r2["scenes"]]
    assert r1["benchmark"] == r2["benchmark"] and r1["benchmark"]["rollouts"] == 8
    # Driven in lockstep batches of 3 instead of one batch: the same rows.
    r3 = cl.evaluate_closed_loop(scenes, LaneCentrePolicy(), cl.ClosedLoopConfig(seconds=3.0), perturb=spec, batch=3)
    assert json.dumps(r3["scenes"]) == json.dumps(r1["scenes"])
    assert set(r1["by_scene"]) == {"s0", "s1"} and r1["by_perturbation"]["draws"]["scenes"] == 8


def test_starts_in_a_parked_car_or_off_the_road_are_left_out():
    frames = 60
    parked = (AgentClass.VEHICLE, np.tile([0.0, LANE_Y + 2.5], (frames, 1)), np.zeros(frames), (4.5, 1.9))
    scene = road_scene(frames=frames, agents=[parked])  # the ego is at x = 0 at frame 10
    starts, left = parse_perturbation(["lateral=-3,-1,0,2.5"]).starts_for(scene, 10)
    assert [s.perturbation.lateral_m for s in starts] == [-1.0, 0.0]
    assert left == [
        "road@t1.0_lat-3.00_hdg+0.00_spd1.00: the perturbed footprint starts off-road",
        "road@t1.0_lat+2.50_hdg+0.00_spd1.00: the perturbed footprint overlaps agent a0 at the start",
    ]
    report = cl.evaluate_closed_loop([scene], StraightPolicy(), perturb=parse_perturbation(["lateral=-3,-1,0,2.5"]))
    assert report["benchmark"]["left_out"] == left and report["benchmark"]["rollouts"] == 2


@pytest.mark.parametrize(
    "items, message",
    [
        (["lateral=abc"], "--perturb: lateral: expected metres in [-3, 3], got 'abc'"),
        (["lateral=4"], "--perturb: lateral: expected metres in [-3, 3], got 4.0"),
        (["heading=-45"], "--perturb: heading: expected degrees in [-30, 30], got -45.0"),
        (["speed=1,nan"], "--perturb: speed: expected a speed scale in [0, 2], got nan"),
        (["start=-1"], "--perturb: start: expected seconds of log in [0, 3600], got -1.0"),
        (["lateral=1,1"], "--perturb: lateral: expected distinct values, got 1,1"),
        (["lateral="], "--perturb: lateral: expected metres in [-3, 3], got ''"),
        (["lat=1"], "--perturb: unknown key 'lat'; expected one of lateral, heading"),
        (["nuplan"], "--perturb: unknown benchmark spec 'nuplan'; expected a preset (standard, grid)"),
        (["lateral=1", "standard"], "--perturb: preset 'standard': expected it first"),
        (["design=circle"], "--perturb: design: expected one of grid, axes, draws, got 'circle'"),
        (["design=draws"], "--perturb: draws: expected draws=N"),
        (["draws=x"], "--perturb: draws: expected an integer, got 'x'"),
        (["draws=0"], "--perturb: draws: expected a count >= 1 exactly when design=draws"),
        (["seconds=0"], "--perturb: seconds: expected seconds in [0.5, 3600], got 0.0"),
        (["lateral=1", "lateral=2"], "--perturb: lateral: given twice"),
    ],
)
def test_bad_specs_are_one_line_errors_naming_the_key(items, message):
    with pytest.raises(ConfigError) as exc:
        parse_perturbation(items)
    assert str(exc.value).startswith(message) and "\n" not in str(exc.value)


def test_perturbation_values_are_checked_in_the_library_too():
    with pytest.raises(ConfigError, match=r"StartPerturbation.speed_scale: expected a speed scale in \[0, 2\], got -0.5"):
        StartPerturbation(speed_scale=-0.5)
    assert parse_perturbation([]) is None


# ----------------------------------------------------------------------------------------------
# Pairing and the strip
# ----------------------------------------------------------------------------------------------


def _report(values: dict, spec="design=grid lateral=0,1 heading=0 speed=1") -> dict:
    rows = [
        dict(rollout=n, scene_id=n.split("@")[0], start_s=1.0, seconds=4.0, score=v, offroad_seconds=0.0, at_fault_collisions=0)
        for n, v in values.items()
    ]
    return dict(scenes=rows, data="d", benchmark=dict(name="", spec=spec), perception="clear", config=dict(seed=0, reactive=False))


def test_paired_closed_loop_pairs_by_name_and_blocks_by_log():
    names = [f"log{i}@t1.0_{p}" for i in range(4) for p in ("a", "b")]
    base = {n: 0.5 + 0.01 * i for i, n in enumerate(names)}
    other = {n: v + 0.1 for n, v in reversed(list(base.items()))}  # any row order: paired by name
    out = paired_closed_loop(_report(base), _report(other))
    s = out["metrics"]["score"]
    assert (out["rollouts"], out["logs"], out["blocks"]) == (8, 4, 4)
    assert s["diff"] == pytest.approx(0.1) and s["ci95"] == pytest.approx([0.1, 0.1]) and s["p_higher"] == 1.0
    assert out["metrics"]["offroad_seconds"]["diff"] == 0.0
    # One log better, three worse: the interval spans the logs' spread.
    mixed = dict(base, **{n: base[n] + (0.4 if n.startswith("log0") else -0.1) for n in names})
    m = paired_closed_loop(_report(base), _report(mixed))["metrics"]["score"]
    assert m["diff"] == pytest.approx(0.025) and m["ci95"][0] < 0 < m["ci95"][1]
    with pytest.raises(ContractError, match="expected the same rollouts in both reports"):
        paired_closed_loop(_report(base), _report({n: v for n, v in list(base.items())[1:]}))
    with pytest.raises(ContractError, match="benchmark: expected the same in both reports"):
        paired_closed_loop(_report(base), _report(base, spec="design=grid lateral=0,2 heading=0 speed=1"))


def test_paired_closed_loop_blocks_the_scenes_of_one_log_together():
    # real-train cuts nuScenes scene-0103 into three scenes of one log: with the rows' log field
    # they are one block, not three (a report without it falls back to the scene id).
    names = [f"{sc}@t1.0_{p}" for sc in ("scene-0103", "scene-0103_w1", "scene-0103_w2", "scene-0061") for p in ("a", "b")]
    base = {n: 0.5 for n in names}
    other = {n: 0.6 if n.startswith("scene-0103") else 0.4 for n in names}

    def with_log(report):
        for r in report["scenes"]:
            r["log"] = "scene-0103" if r["scene_id"].startswith("scene-0103") else r["scene_id"]
        return report

    out = paired_closed_loop(with_log(_report(base)), with_log(_report(other)))
    assert (out["rollouts"], out["logs"], out["blocks"]) == (8, 2, 2)
    old = paired_closed_loop(_report(base), _report(other))
    assert (old["logs"], old["blocks"]) == (4, 4)
    # Two blocks, +0.1 and -0.1: every draw of the log-blocked bootstrap is a mix of whole logs.
    assert out["metrics"]["score"]["diff"] == pytest.approx(0.05)
    assert out["metrics"]["score"]["ci95"][0] == pytest.approx(-0.1) and out["metrics"]["score"]["ci95"][1] == pytest.approx(0.1)


def test_cli_versus_pairs_two_runs_on_the_same_starts_and_draws_strips(tmp_path, capsys):
    from uncad.cli import main
    from uncad.data.real import save_project_scene

    (tmp_path / "data").mkdir()
    save_project_scene(road_scene(frames=50, name="cli:log"), tmp_path / "data" / "cli.json")
    out = tmp_path / "out"
    argv = ["closed-loop", "log-replay", "--data", str(tmp_path / "data"), "--out", str(out), "--perturb", "lateral=-1,0,1"]
    assert main(argv + ["--versus", "log-replay", "--strips", "2", "--seconds", "3"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert [r["rollout"] for r in report["scenes"]] == [f"cli:log@t1.0_lat{v}_hdg+0.00_spd1.00" for v in ("-1.00", "+0.00", "+1.00")]
    assert report["benchmark"]["spec"] == "design=grid lateral=-1,0,1 heading=0 speed=1"
    paired = json.loads((out / "paired.json").read_text())
    assert paired["rollouts"] == 3 and paired["metrics"]["score"]["diff"] == 0.0  # the same policy on the same starts
    strips = sorted(p.name for p in (out / "strips").iterdir())
    assert len(strips) == 2 and all(":" not in n and n.endswith(".png") for n in strips)
    assert (out / "versus" / "report.json").exists() and "## Mean per perturbation" in (out / "report.md").read_text()
    assert not (out / "rollouts").exists()  # with --versus the strips replace the one-planner pictures
    # An earlier report of the same benchmark pairs with --compare; another benchmark does not.
    assert (
        main(argv + ["--compare", str(out / "versus" / "report.json"), "--no-figures", "--out", str(tmp_path / "c"), "--seconds", "3"]) == 0
    )
    capsys.readouterr()
    assert main(argv + ["--compare", str(out / "versus" / "report.json"), "--no-figures", "--out", str(tmp_path / "d")]) == 2
    assert "seconds" in capsys.readouterr().err  # whole-log rollouts against 3 s ones
    assert main(argv[:-1] + ["lateral=abc", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "uncad closed-loop: error: --perturb: lateral: expected metres in [-3, 3], got 'abc'"
    assert main(argv[:-2] + ["--perturb", "standard", "--seconds", "3", "--out", str(tmp_path / "f")]) == 2
    assert "the --perturb spec sets seconds=6" in capsys.readouterr().err


def test_comparison_figure_checks_its_runs(tmp_path):
    scene = road_scene(frames=40)
    a = cl.simulate(scene, LaneCentrePolicy(), start=_start(scene, lateral_m=1.0))
    b = cl.simulate(scene, StraightPolicy(), start=_start(scene, lateral_m=1.0))
    ra, rb = cl.scene_metrics(scene, a), cl.scene_metrics(scene, b)
    path = cl.comparison_figure(scene, [("lane", a, ra), ("straight", b, rb)], tmp_path / "x.png", title=a.name)
    assert path.stat().st_size > 20_000
    c = cl.simulate(scene, StraightPolicy(), start=_start(scene, lateral_m=-1.0))
    with pytest.raises(ContractError, match="expected rollouts of one start"):
        cl.comparison_figure(scene, [("lane", a, ra), ("other", c, cl.scene_metrics(scene, c))], tmp_path / "y.png")


# ----------------------------------------------------------------------------------------------
# Real data
# ----------------------------------------------------------------------------------------------


def test_log_replay_from_perturbed_starts_on_a_real_log(tmp_path):
    from uncad.cli import main

    out = tmp_path / "real"
    base = ["closed-loop", "log-replay", "--data", "real-val", "--limit", "1", "--seconds", "4", "--no-figures"]
    assert main(base + ["--out", str(out), "--perturb", "lateral=-1,0,1 speed=1,1.2"]) == 0
    report = json.loads((out / "report.json").read_text())
    rows = {(r["perturbation"]["lateral_m"], r["perturbation"]["speed_scale"]): r for r in report["scenes"]}
    assert len(rows) + len(report["benchmark"]["left_out"]) == 6 and (0.0, 1.0) in rows
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    plain = json.loads((tmp_path / "plain" / "report.json").read_text())["scenes"][0]
    assert {k: rows[(0.0, 1.0)][k] for k in cl.METRIC_COLUMNS} == {k: plain[k] for k in cl.METRIC_COLUMNS}
    for (lat, _), r in rows.items():  # the expert's path, steered back onto from every start, stays on the road
        assert r["drivable_compliance"] == 1.0 and r["seconds"] == pytest.approx(4.0), r["rollout"]
