"""Every tracked vehicle of a log as an ego: more real views of the same roads.

A log records one ego, but the simulated sensor raster renders from any pose, and a tracked
vehicle's logged track is its own future. :func:`vehicle_views` turns a :class:`Scene` into one
scene per tracked vehicle: that vehicle becomes the ego (over the longest stretch of frames its
track is valid), and the recording ego becomes an ordinary agent. Maps, drivable area and every
other agent stay as logged, so each view is a real road seen from another car.

The views come from the same logs as their base scene, so a whole-log train/val split stays a
whole-log split: ``views:real-train`` holds only training logs (:mod:`uncad.data.splits`).

Frames: a tracked box is centred on the vehicle; the ego track is the reference point
:data:`~uncad.geometry.EGO_CENTER_OFFSET` behind the footprint centre, so the view's ego point is
shifted back by that much along the vehicle's heading, and the recording ego, now an agent, is
a box of the ego's size centred that far ahead of its track.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH
from ..scene import AgentClass, Scene, SceneMetadata

RECORDING_EGO_ID = "recording-ego"


def _longest_run(valid: np.ndarray) -> tuple[int, int]:
    """``(start, stop)`` of the longest run of True in ``valid [T]`` (``(0, 0)`` if none)."""
    if not valid.any():
        return 0, 0
    v = np.concatenate([[False], valid, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(v))
    starts, stops = edges[0::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def vehicle_views(scene: Scene, min_frames: int = 16, classes: tuple = (AgentClass.VEHICLE,)) -> list[Scene]:
    """One scene per tracked agent of ``classes`` valid for at least ``min_frames`` consecutive frames.

    Each view keeps ``scene``'s map, drivable area and ``dt``; its timeline is the agent's
    longest valid run. Its ``metadata.scene_id`` is ``"<scene_id>~<agent_id>"`` and
    ``metadata.extra`` records ``view_of`` (the agent id) and the base scene's ``log``.
    """
    out = []
    want = np.isin(scene.agent_cls, [int(c) for c in classes])
    for i in np.flatnonzero(want):
        t0, t1 = _longest_run(scene.agent_valid[i])
        if t1 - t0 < min_frames:
            continue
        out.append(_view(scene, int(i), t0, t1))
    return out


def _view(scene: Scene, i: int, t0: int, t1: int) -> Scene:
    sl = slice(t0, t1)
    yaw = scene.agent_yaw[i, sl].astype(np.float64)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    ego_xy = scene.agent_xy[i, sl] - EGO_CENTER_OFFSET * heading
    # The recording ego becomes an agent: its footprint box, velocity by finite differences.
    rec_yaw = scene.ego_yaw[sl]
    rec_xy = scene.ego_xy[sl] + EGO_CENTER_OFFSET * np.stack([np.cos(rec_yaw), np.sin(rec_yaw)], -1)
    rec_vel = np.gradient(rec_xy, scene.dt, axis=0) if t1 - t0 > 1 else np.zeros_like(rec_xy)
    keep = np.array([k for k in range(scene.num_agents) if k != i], dtype=np.int64)
    meta = scene.metadata
    extra = dict(meta.extra)
    extra.pop("sample_frames", None)  # a recovery window's sample frames are about its ego, not this one
    extra.setdefault("log", str(meta.extra.get("log", meta.scene_id)))
    extra.update(view_of=str(scene.agent_ids[i]), base_scene=meta.scene_id, frame_offset=t0)
    return dataclasses.replace(
        scene,
        timestamps=scene.timestamps[sl].copy(),
        ego_xy=ego_xy,
        ego_yaw=yaw,
        agent_ids=[str(scene.agent_ids[k]) for k in keep] + [RECORDING_EGO_ID],
        agent_cls=np.concatenate([scene.agent_cls[keep], [int(AgentClass.VEHICLE)]]).astype(np.int64),
        agent_xy=np.concatenate([scene.agent_xy[keep, sl], rec_xy[None]]),
        agent_yaw=np.concatenate([scene.agent_yaw[keep, sl], rec_yaw[None]]),
        agent_size=np.concatenate([scene.agent_size[keep], [[EGO_LENGTH, EGO_WIDTH]]]),
        agent_vel=np.concatenate([scene.agent_vel[keep, sl], rec_vel[None]]),
        agent_valid=np.concatenate([scene.agent_valid[keep, sl], np.ones((1, t1 - t0), bool)]),
        metadata=SceneMetadata(
            source=meta.source, scene_id=f"{meta.scene_id}~{scene.agent_ids[i]}", licence=meta.licence, city=meta.city, extra=extra
        ),
    )


__all__ = ["vehicle_views", "RECORDING_EGO_ID"]
