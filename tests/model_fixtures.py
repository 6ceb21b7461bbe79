"""Hand-built samples for the tests (random rasters, known geometry), and :func:`ego_only_targets`,
the targets of an ego future with nothing around it that many tests start from. Test files
import them as ``from model_fixtures import ...`` (pytest puts ``tests/`` on the path)."""

import numpy as np

from uncad.batch import collate
from uncad.scene import Inputs, Sample, SampleMeta, Targets, command_from_future


def ego_only_targets(ego_future, **fields) -> Targets:
    """:class:`Targets` of an ego future ``[T, 2]`` and nothing else: zero yaw, every step
    valid, no agents, no map, no obstacles, no drivable area, no GT conflict. ``fields`` replace
    any Targets field (e.g. ``drivable=``, ``map_points=`` with ``map_cls=``, the three
    ``obstacle_*``); ``complete`` defaults to whether every future step is valid."""
    fut = np.asarray(ego_future, np.float32)
    t = len(fut)
    values = dict(
        ego_future=fut,
        ego_future_yaw=np.zeros(t, np.float32),
        ego_future_mask=np.ones(t, bool),
        agent_boxes=np.zeros((0, 5), np.float32),
        agent_cls=np.zeros(0, np.int64),
        agent_vel=np.zeros((0, 2), np.float32),
        agent_future=np.zeros((0, t, 2), np.float32),
        agent_future_mask=np.zeros((0, t), bool),
        map_points=np.zeros((0, 20, 2), np.float32),
        map_cls=np.zeros(0, np.int64),
        drivable=None,
        gt_conflict=np.zeros(t, bool),
        obstacle_boxes=np.zeros((t, 0, 5), np.float32),
        obstacle_cls=np.zeros((t, 0), np.int64),
        obstacle_mask=np.zeros((t, 0), bool),
    )
    values.update(fields)
    values.setdefault("complete", bool(np.all(values["ego_future_mask"])))
    return Targets(**values)


def make_sample(i: int, agents: int, elements: int, complete: bool = True, seed: int = 0) -> Sample:
    rng = np.random.default_rng(seed + i)
    tf = 6
    t = np.arange(1, tf + 1, dtype=np.float32) * 0.5
    speed, lateral = 4.0 + i, [-4.0, 0.0, 4.0][i % 3]
    fut = np.stack([speed * t, lateral * (t / 3.0) ** 2], -1).astype(np.float32)
    fmask = np.ones(tf, bool)
    if not complete:
        fmask[4:] = False
    boxes = np.zeros((agents, 5), np.float32)
    boxes[:, 0] = rng.uniform(-25, 25, agents)
    boxes[:, 1] = rng.uniform(-12, 12, agents)
    boxes[:, 2] = rng.uniform(-3, 3, agents)
    boxes[:, 3:] = [4.5, 1.9]
    vel = rng.uniform(-5, 5, (agents, 2)).astype(np.float32)
    afut = (boxes[:, None, :2] + vel[:, None] * t[None, :, None]).astype(np.float32)
    amask = np.ones((agents, tf), bool)
    amask[::2, 3:] = False  # some agents leave the log early
    xs = np.linspace(-30, 30, 20, dtype=np.float32)
    pts = (
        np.stack([np.stack([xs, np.full(20, y, np.float32)], -1) for y in np.linspace(-10, 10, elements)])
        if elements
        else np.zeros((0, 20, 2), np.float32)
    )
    cls = (np.arange(elements) % 3).astype(np.int64)
    k = 3
    targets = Targets(
        ego_future=fut,
        ego_future_yaw=np.zeros(tf, np.float32),
        ego_future_mask=fmask,
        agent_boxes=boxes,
        agent_cls=(np.arange(agents) % 4).astype(np.int64),
        agent_vel=vel,
        agent_future=afut,
        agent_future_mask=amask,
        map_points=pts.astype(np.float32),
        map_cls=cls,
        drivable=None,
        gt_conflict=np.zeros(tf, bool),
        obstacle_boxes=np.zeros((tf, k, 5), np.float32),
        obstacle_cls=np.zeros((tf, k), np.int64),
        obstacle_mask=np.zeros((tf, k), bool),
        complete=complete,
    )
    hist = np.array([[-2 * speed * 0.5, 0.0], [-speed * 0.5, 0.0]], np.float32)
    inputs = Inputs(
        raster=rng.standard_normal((8, 120, 60)).astype(np.float32), ego_history=hist, command=int(command_from_future(fut, fmask))
    )
    return Sample(inputs, targets, SampleMeta(f"s{i}", "scene", "test", i, 0.0))


def tiny_batch(n: int = 3, seed: int = 0):
    """Samples with different agent/map counts (padding), one without agents, one incomplete future."""
    spec = [(3, 4, True), (0, 2, True), (2, 5, False), (4, 3, True)]
    return collate([make_sample(i, *spec[i % 4], seed=seed) for i in range(n)])
