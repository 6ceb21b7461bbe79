"""Pinned closed-loop numbers: rollouts and metric rows of scripted policies on procedural scenes,
recorded before ``closed_loop.py`` was split into ``sim/`` / ``metrics/`` modules (issue 14), so
any refactor of the simulator, the controller, the reactive agents or the metrics that changes a
number fails here.

The scenes are ``procedural:3:1``; their own fingerprint is pinned too, so a failure says whether
the scenes (the procedural generator) or the closed loop moved. The policies are numpy-only (log
replay, hurried and drifting variants), so no torch kernel enters the numbers. The tolerance is
1e-9 relative: recorded and re-run bit for bit on one machine, but numpy's SIMD sin/cos/tan paths
and LAPACK builds (the comfort filter) may differ in the last bits elsewhere; a behaviour change
moves these numbers by far more.

The recorded numbers are in ``tests/data/closed_loop_pinned.json``. If a change of behaviour is
intended, rewrite them with ``python tests/test_closed_loop_pinned.py --write`` and say why in
the commit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from uncad import closed_loop as cl

REL = 1e-9
DATA = Path(__file__).parent / "data" / "closed_loop_pinned.json"


class DriftPolicy:
    """The logged ego future (``step_frames`` log frames per 0.5 s plan step: 10 = twice the
    expert's speed) plus a lateral offset growing to ``lateral`` metres at the last waypoint."""

    def __init__(self, lateral: float = 0.0, step_frames: int = 5) -> None:
        self.base, self.lateral = cl.LogReplayPolicy(step_frames=step_frames), lateral

    def __call__(self, inputs, contexts):
        traj = self.base(inputs, contexts).traj.copy()
        traj[..., 1] += self.lateral * np.arange(1, traj.shape[-2] + 1, dtype=np.float32) / traj.shape[-2]
        return cl.PlannerOutput(traj=traj)


# name -> (policy, config): together they reach every term (TTC violations, an at-fault
# collision with a moving and one with a static object, off-road, comfort, reactive agents).
RUNS = {
    "replay": (lambda: cl.LogReplayPolicy(), cl.ClosedLoopConfig(seconds=8.0)),
    "hurry": (lambda: DriftPolicy(step_frames=10), cl.ClosedLoopConfig(seconds=8.0)),
    "hurry_reactive": (lambda: DriftPolicy(step_frames=10), cl.ClosedLoopConfig(seconds=8.0, reactive=True)),
    "drift_right": (lambda: DriftPolicy(-4.0, step_frames=10), cl.ClosedLoopConfig(seconds=8.0)),
    "drift_right_metrics": (
        lambda: DriftPolicy(-4.0, step_frames=10),
        cl.ClosedLoopConfig(seconds=8.0, metrics=cl.MetricConfig(offroad_tolerance=1.0, ttc_horizon=2.0)),
    ),
}


def pinned_scenes():
    from uncad.data.splits import load_scenes

    return load_scenes("procedural:3:1")


def scene_fingerprint(scenes) -> list:
    return [
        [s.metadata.scene_id, s.num_frames, s.num_agents, float(s.ego_xy.sum()), float(s.agent_xy[s.agent_valid].sum())] for s in scenes
    ]


def run_fingerprint(name: str) -> dict:
    """Per scene: every metric column, the collision events, off-road and TTC frames, and sums of
    the rollout's arrays; plus the aggregate row."""
    make, cfg = RUNS[name]
    scenes = pinned_scenes()
    report = cl.evaluate_closed_loop(scenes, make(), cfg)
    rolls = cl.simulate_many(scenes, make(), cfg)
    rows = []
    for row, roll in zip(report["scenes"], rolls):
        rows.append(
            dict(
                metrics={c: row[c] for c in cl.METRIC_COLUMNS},
                events=[(e["frame"], e["agent"], e["cls"], e["at_fault"], e["static"]) for e in row["events"]],
                offroad_frames=row["offroad_frames"],
                ttc_frames=row["ttc_frames"],
                commands=row["commands"],
                plans=row["plans"],
                sums=[float(roll.ego[:, i].sum()) for i in range(4)]
                + [float(roll.accel.sum()), float(roll.steer.sum()), float(roll.agent_xy[roll.agent_valid].sum()), float(roll.plans.sum())],
            )
        )
    return dict(rows=rows, aggregate=report["aggregate"])


def record() -> dict:
    return dict(scenes=scene_fingerprint(pinned_scenes()), runs={name: run_fingerprint(name) for name in RUNS})


def _close(got, want, path):
    if isinstance(want, dict):
        assert set(got) == set(want), path
        for k in want:
            _close(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, (list, tuple)):
        assert len(got) == len(want), path
        for i, (g, w) in enumerate(zip(got, want)):
            _close(g, w, f"{path}[{i}]")
    elif isinstance(want, float) and not isinstance(want, bool):
        assert got == pytest.approx(want, rel=REL, abs=1e-12), path
    else:
        assert got == want, path


def _pinned() -> dict:
    return json.loads(DATA.read_text())


def test_pinned_scenes_are_the_recorded_ones():
    _close(scene_fingerprint(pinned_scenes()), _pinned()["scenes"], "scenes")


@pytest.mark.parametrize("name", sorted(RUNS))
def test_pinned_rollout_numbers(name):
    _close(run_fingerprint(name), _pinned()["runs"][name], name)


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_closed_loop_pinned.py --write   (re-records the pinned numbers)")
    DATA.write_text(json.dumps(record(), indent=1) + "\n")
    print(f"wrote {DATA}")
