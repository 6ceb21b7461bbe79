"""The data contract: ``Scene`` (a timeline in the world frame) and ``Sample = (Inputs, Targets)``.

Data flows one way (DESIGN.md §1)::

    importer -> Scene (world frame, 10 Hz) -> sample builder -> Sample(Inputs, Targets, meta)

``Inputs`` holds only what a car could know at the current time (a perception raster, its own
past, the route command). ``Targets`` holds the ground truth. They are different types on
purpose: models take ``Inputs`` (batched: :class:`uncad.batch.InputBatch`), losses and metrics take
``Targets``; a model handed ground truth raises ``TypeError``.

Every dataclass validates shapes, dtypes and finiteness in ``__post_init__`` and raises
:class:`ContractError` with a one-line message naming the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

from .errors import ContractError

# Horizons and regions (DESIGN.md §2-3); change them only through configuration objects.
FUTURE_STEPS = 6  # T_f, at 2 Hz: 0.5 s ... 3.0 s
HISTORY_STEPS = 2  # 1 s of history at 2 Hz
STEP_SECONDS = 0.5
MAP_POINTS = 20  # N_p
ROI_X = (-30.0, 30.0)  # 60 m along x (forward)
ROI_Y = (-15.0, 15.0)  # 30 m along y (left)
DRIVABLE_HALF_EXTENT = 51.2  # drivable polygon patch: +-51.2 m around the ego


class MapClass(IntEnum):
    """Vectorised map classes, in VAD order."""

    DIVIDER = 0
    PED_CROSSING = 1
    BOUNDARY = 2


class AgentClass(IntEnum):
    """Road-user classes. Collision metrics decide which count as obstacles."""

    VEHICLE = 0
    PEDESTRIAN = 1
    CYCLIST = 2
    OTHER = 3  # barriers, cones, animals, unknown


class Command(IntEnum):
    """High-level driving command, nuScenes one-hot order ``[RIGHT, LEFT, STRAIGHT]``."""

    RIGHT = 0
    LEFT = 1
    STRAIGHT = 2


def _check(cond: bool, owner: str, name: str, expected: str, got: Any) -> None:
    if not cond:
        raise ContractError(f"{owner}.{name}: expected {expected}, got {got}")


def check_array(
    owner: str,
    name: str,
    value: Any,
    shape: tuple,
    dtype: str | type,
    finite: bool = True,
) -> np.ndarray:
    """Validate ``value`` as an ndarray with ``shape`` (ints fixed, ``None`` free) and dtype kind.

    ``dtype`` is ``"float"``, ``"int"``, ``"bool"`` or a numpy dtype. Returns the array.
    """
    _check(isinstance(value, np.ndarray), owner, name, "a numpy array", type(value).__name__)
    _check(value.ndim == len(shape), owner, name, f"{len(shape)} dims {shape}", value.shape)
    for i, (want, got) in enumerate(zip(shape, value.shape)):
        _check(want is None or want == got, owner, name, f"shape {shape} (dim {i} = {want})", value.shape)
    kinds = {"float": "f", "int": "iu", "bool": "b"}
    if isinstance(dtype, str):
        _check(value.dtype.kind in kinds[dtype], owner, name, f"{dtype} dtype", value.dtype)
    else:
        _check(value.dtype == np.dtype(dtype), owner, name, f"dtype {np.dtype(dtype)}", value.dtype)
    if finite and value.dtype.kind == "f" and value.size:
        _check(bool(np.isfinite(value).all()), owner, name, "finite values", "NaN or inf")
    return value


# ----------------------------------------------------------------------------------------------
# Scene: world frame, native 10 Hz timeline
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MapElement:
    """One vectorised map element in the world frame.

    points: ``[N, 2]`` float64 metres, N >= 2. Closed outlines (crossings) do not repeat the first
    point; ``closed`` says how to treat them.
    """

    cls: MapClass
    points: np.ndarray
    closed: bool = False
    element_id: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "cls", MapClass(int(self.cls)))
        check_array("MapElement", "points", self.points, (None, 2), "float")
        _check(len(self.points) >= 2, "MapElement", "points", ">= 2 points", len(self.points))


@dataclass(frozen=True)
class SceneMetadata:
    """Where a scene came from. ``licence`` is mandatory for real data."""

    source: str  # "av2", "scenarionet-nuscenes", "procedural", ...
    scene_id: str
    licence: str
    city: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def log(self) -> str:
        """The log the scene was cut from (``extra["log"]``, set by the importers: a nuScenes log
        may be cut into several windows), else the scene itself; splits are made of whole logs."""
        return str(self.extra.get("log", self.scene_id))


@dataclass(frozen=True)
class Scene:
    """A driving log in the world frame, sampled at ``dt`` seconds (10 Hz by default).

    Shapes (T frames, A agents):
        timestamps   [T]        float64 seconds, strictly increasing
        ego_xy       [T, 2]     float64 world metres (rear-axle / log reference point)
        ego_yaw      [T]        float64 radians
        agent_ids    list[str]  length A
        agent_cls    [A]        int64 AgentClass
        agent_xy     [A, T, 2]  float64 box centres (0 where invalid)
        agent_yaw    [A, T]     float64
        agent_size   [A, 2]     float64 (length, width) metres
        agent_vel    [A, T, 2]  float64 world m/s
        agent_valid  [A, T]     bool
        map_elements list[MapElement]  dividers, crossings and boundaries, world frame
        drivable     shapely Polygon/MultiPolygon (world frame) or None when unknown
    """

    timestamps: np.ndarray
    ego_xy: np.ndarray
    ego_yaw: np.ndarray
    agent_ids: list
    agent_cls: np.ndarray
    agent_xy: np.ndarray
    agent_yaw: np.ndarray
    agent_size: np.ndarray
    agent_vel: np.ndarray
    agent_valid: np.ndarray
    map_elements: list
    drivable: Any
    metadata: SceneMetadata
    dt: float = 0.1

    def __post_init__(self) -> None:
        o = "Scene"
        ts = check_array(o, "timestamps", self.timestamps, (None,), "float")
        t = len(ts)
        _check(t >= 1, o, "timestamps", ">= 1 frame", t)
        _check(bool(np.all(np.diff(ts) > 0)), o, "timestamps", "strictly increasing times", "non-increasing")
        check_array(o, "ego_xy", self.ego_xy, (t, 2), "float")
        check_array(o, "ego_yaw", self.ego_yaw, (t,), "float")
        a = len(self.agent_ids)
        check_array(o, "agent_cls", self.agent_cls, (a,), "int")
        check_array(o, "agent_xy", self.agent_xy, (a, t, 2), "float")
        check_array(o, "agent_yaw", self.agent_yaw, (a, t), "float")
        check_array(o, "agent_size", self.agent_size, (a, 2), "float")
        check_array(o, "agent_vel", self.agent_vel, (a, t, 2), "float")
        check_array(o, "agent_valid", self.agent_valid, (a, t), "bool")
        if a:
            _check(
                bool(np.isin(self.agent_cls, [int(c) for c in AgentClass]).all()),
                o,
                "agent_cls",
                "AgentClass values",
                np.unique(self.agent_cls),
            )
            _check(bool((self.agent_size > 0).all()), o, "agent_size", "positive sizes", self.agent_size.min())
        for i, el in enumerate(self.map_elements):
            _check(isinstance(el, MapElement), o, f"map_elements[{i}]", "MapElement", type(el).__name__)
        if self.drivable is not None:
            _check(
                getattr(self.drivable, "geom_type", "") in ("Polygon", "MultiPolygon"),
                o,
                "drivable",
                "a shapely Polygon or MultiPolygon",
                type(self.drivable).__name__,
            )
        _check(isinstance(self.metadata, SceneMetadata), o, "metadata", "SceneMetadata", type(self.metadata).__name__)
        _check(self.dt > 0, o, "dt", "positive seconds", self.dt)

    @property
    def num_frames(self) -> int:
        return len(self.timestamps)

    @property
    def num_agents(self) -> int:
        return len(self.agent_ids)


# ----------------------------------------------------------------------------------------------
# Sample: ego frame at the current frame, split into Inputs and Targets
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleMeta:
    """Identity of a sample; carries no ground truth."""

    sample_id: str
    scene_id: str
    source: str
    frame: int  # index of the current frame in the Scene timeline
    timestamp: float
    licence: str = ""


@dataclass(frozen=True)
class Inputs:
    """What the planner may see at the current time (ego frame at that time).

    raster       [C, H, W] float32 perception raster (see :mod:`uncad.sim.perception`)
    ego_history  [HISTORY_STEPS, 2] float32 past ego positions, oldest first (t = -1.0, -0.5 s)
    command      int, a :class:`Command`
    """

    raster: np.ndarray
    ego_history: np.ndarray
    command: int

    def __post_init__(self) -> None:
        o = "Inputs"
        check_array(o, "raster", self.raster, (None, None, None), np.float32)
        check_array(o, "ego_history", self.ego_history, (None, 2), np.float32)
        _check(int(self.command) in (0, 1, 2), o, "command", "0 (RIGHT), 1 (LEFT) or 2 (STRAIGHT)", self.command)


@dataclass(frozen=True)
class Targets:
    """Ground truth for one sample, ego frame at the current time (x fwd, y left, metres).

    ego_future        [T_f, 2] float32 positions at 0.5 ... 3.0 s
    ego_future_yaw    [T_f] float32
    ego_future_mask   [T_f] bool (False where the log ends)
    agent_boxes       [A, 5] float32 (x, y, yaw, length, width) at the current time, inside the ROI
    agent_cls         [A] int64 AgentClass
    agent_vel         [A, 2] float32 m/s in the ego frame
    agent_future      [A, T_f, 2] float32 centre positions
    agent_future_mask [A, T_f] bool
    map_points        [M, N_p, 2] float32, resampled, inside the 60 x 30 m ROI
    map_cls           [M] int64 MapClass
    drivable          shapely (Multi)Polygon over +-51.2 m (ego frame), or None when unknown
    gt_conflict       [T_f] bool: the GT ego footprint leaves the drivable area at that step
    obstacle_boxes    [T_f, K, 5] float32 every annotated box of each future frame (padded)
    obstacle_cls      [T_f, K] int64
    obstacle_mask     [T_f, K] bool
    complete          bool: the full T_f future exists (metrics skip incomplete samples)
    """

    ego_future: np.ndarray
    ego_future_yaw: np.ndarray
    ego_future_mask: np.ndarray
    agent_boxes: np.ndarray
    agent_cls: np.ndarray
    agent_vel: np.ndarray
    agent_future: np.ndarray
    agent_future_mask: np.ndarray
    map_points: np.ndarray
    map_cls: np.ndarray
    drivable: Any
    gt_conflict: np.ndarray
    obstacle_boxes: np.ndarray
    obstacle_cls: np.ndarray
    obstacle_mask: np.ndarray
    complete: bool

    def __post_init__(self) -> None:
        o = "Targets"
        tf = check_array(o, "ego_future", self.ego_future, (None, 2), np.float32).shape[0]
        check_array(o, "ego_future_yaw", self.ego_future_yaw, (tf,), np.float32)
        check_array(o, "ego_future_mask", self.ego_future_mask, (tf,), "bool")
        a = check_array(o, "agent_boxes", self.agent_boxes, (None, 5), np.float32).shape[0]
        check_array(o, "agent_cls", self.agent_cls, (a,), np.int64)
        check_array(o, "agent_vel", self.agent_vel, (a, 2), np.float32)
        check_array(o, "agent_future", self.agent_future, (a, tf, 2), np.float32)
        check_array(o, "agent_future_mask", self.agent_future_mask, (a, tf), "bool")
        m = check_array(o, "map_points", self.map_points, (None, None, 2), np.float32).shape[0]
        check_array(o, "map_cls", self.map_cls, (m,), np.int64)
        if m:
            _check(bool(np.isin(self.map_cls, [0, 1, 2]).all()), o, "map_cls", "MapClass values 0..2", np.unique(self.map_cls))
        check_array(o, "gt_conflict", self.gt_conflict, (tf,), "bool")
        k = check_array(o, "obstacle_boxes", self.obstacle_boxes, (tf, None, 5), np.float32).shape[1]
        check_array(o, "obstacle_cls", self.obstacle_cls, (tf, k), np.int64)
        check_array(o, "obstacle_mask", self.obstacle_mask, (tf, k), "bool")
        if self.drivable is not None:
            _check(
                getattr(self.drivable, "geom_type", "") in ("Polygon", "MultiPolygon"),
                o,
                "drivable",
                "a shapely Polygon or MultiPolygon",
                type(self.drivable).__name__,
            )
        _check(isinstance(self.complete, (bool, np.bool_)), o, "complete", "bool", type(self.complete).__name__)


@dataclass(frozen=True)
class Sample:
    """One planning sample: what the model sees, what it is scored against, and who it is."""

    inputs: Inputs
    targets: Targets
    meta: SampleMeta

    def __post_init__(self) -> None:
        _check(isinstance(self.inputs, Inputs), "Sample", "inputs", "Inputs", type(self.inputs).__name__)
        _check(isinstance(self.targets, Targets), "Sample", "targets", "Targets", type(self.targets).__name__)
        _check(isinstance(self.meta, SampleMeta), "Sample", "meta", "SampleMeta", type(self.meta).__name__)


def command_from_future(future_xy_ego: np.ndarray, mask: np.ndarray, threshold: float = 2.0) -> Command:
    """The nuScenes driving-command rule (DESIGN.md §2).

    Takes the last *valid* future position; in the lidar frame (x right) ``x >= 2`` -> RIGHT,
    ``x <= -2`` -> LEFT, else STRAIGHT. In the ego frame x_lidar = -y_ego. No valid future ->
    STRAIGHT.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return Command.STRAIGHT
    last = np.asarray(future_xy_ego)[np.flatnonzero(mask)[-1]]
    x_lidar = -float(last[1])
    if x_lidar >= threshold:
        return Command.RIGHT
    if x_lidar <= -threshold:
        return Command.LEFT
    return Command.STRAIGHT
