"""Simulated perception: a BEV sensor raster rendered from a Scene at one time (DESIGN.md §5).

The raster stands in for cameras so the whole stack trains on a CPU. It shows only what a
sensor could know at the current frame: the map as perceived (misaligned, faded with range,
hidden behind agents, dropped out, blurred, cluttered) and agent occupancy at the current and
two past frames. Future frames are never read.

Layout: ``[C, H, W]`` float32 in ``[0, 1]`` over the 60 x 30 m ROI at 0.5 m -> ``[8, 120, 60]``.
Channels are indexed by :class:`Channel`. Row ``i`` runs along x (forward): row 0 is the front
edge (x = +30 m); column ``j`` runs along y (left): column 0 is the left edge (y = +15 m), so
the image reads like a map with the car driving up. Pixel centres sit at integer (row, col):

    x = x_max - (row + 0.5) * resolution        y = y_max - (col + 0.5) * resolution

(:func:`ego_to_raster` / :func:`raster_to_ego`). The ego is at the raster centre.

Everything is drawn with OpenCV (``cv2.polylines`` / ``cv2.fillPoly`` with sub-pixel shift);
the degradations are array operations, deterministic for a given ``numpy.random.Generator``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass
from enum import IntEnum
from functools import lru_cache
from typing import Sequence

import cv2
import numpy as np

from ..errors import ConfigError
from ..geometry import box_corners
from ..scene import ROI_X, ROI_Y, MapClass, Scene

# Sub-pixel precision of OpenCV drawing: coordinates are passed as round(p * 2**_SHIFT).
_SHIFT = 4
_SCALE = float(1 << _SHIFT)


class Channel(IntEnum):
    """Raster channels. Map layers first, then agent occupancy (now and past), then visibility."""

    DIVIDER = 0
    PED_CROSSING = 1
    BOUNDARY = 2
    DRIVABLE = 3
    AGENTS_T0 = 4  # occupancy now
    AGENTS_T05 = 5  # occupancy 0.5 s ago
    AGENTS_T10 = 6  # occupancy 1.0 s ago
    VISIBILITY = 7  # 1 where the sensor sees (in range, not in an occlusion shadow)


NUM_CHANNELS = len(Channel)
AGENT_CHANNEL_SECONDS = ((Channel.AGENTS_T0, 0.0), (Channel.AGENTS_T05, 0.5), (Channel.AGENTS_T10, 1.0))
MAP_CHANNELS = (Channel.DIVIDER, Channel.PED_CROSSING, Channel.BOUNDARY, Channel.DRIVABLE)
# With PerceptionConfig.memory_channels the memory of each map channel follows VISIBILITY, in this order.
MEMORY_CHANNELS = tuple(range(NUM_CHANNELS, NUM_CHANNELS + len(MAP_CHANNELS)))

# Degradation strength per preset; each value fills the PerceptionConfig field of the same name
# when that field is left as None. Values grow clear -> rain -> night (tested).
PRESETS: dict[str, dict[str, float]] = {
    "clear": dict(
        shift_std_m=0.15,
        rot_std_rad=0.004,
        range_decay_m=150.0,
        dropout=0.02,
        blur_sigma_px=0.0,
        clutter_rate=1.0,
        noise_std=0.02,
        agent_miss_prob=0.0,
    ),
    "rain": dict(
        shift_std_m=0.35,
        rot_std_rad=0.010,
        range_decay_m=80.0,
        dropout=0.12,
        blur_sigma_px=0.6,
        clutter_rate=6.0,
        noise_std=0.06,
        agent_miss_prob=0.05,
    ),
    "night": dict(
        shift_std_m=0.5,
        rot_std_rad=0.015,
        range_decay_m=50.0,
        dropout=0.25,
        blur_sigma_px=0.8,
        clutter_rate=12.0,
        noise_std=0.10,
        agent_miss_prob=0.12,
    ),
}
PRESET_NAMES = tuple(PRESETS)  # the choices of every --perception flag
DEGRADATION_FIELDS = tuple(PRESETS["clear"])  # the fields a preset fills; the others are the raster's geometry
_IDEAL = dict(
    shift_std_m=0.0,
    rot_std_rad=0.0,
    range_decay_m=0.0,
    dropout=0.0,
    blur_sigma_px=0.0,
    clutter_rate=0.0,
    noise_std=0.0,
    agent_miss_prob=0.0,
)


@dataclass(frozen=True)
class PerceptionConfig:
    """How the BEV raster is rendered and degraded.

    Degradation fields left as ``None`` take the value of ``preset`` (see :data:`PRESETS`).

    resolution       metres per pixel
    roi_x, roi_y     raster extent in the ego frame, metres
    preset           ``clear`` | ``rain`` | ``night``
    occlusion        cast shadows from agent boxes (hide map and agents behind them)
    occlusion_range_m only agents closer than this cast shadows
    line_width_px    thickness of divider/boundary lines
    shift_std_m      std of the per-sample localization shift of the perceived map (metres, x and y)
    rot_std_rad      std of its rotation about the ego (radians)
    range_decay_m    map intensity falls as exp(-r / range_decay_m); 0 disables the fall-off
    dropout          fraction of dropout_block_px-sized map patches blanked
    dropout_block_px side of a dropout patch in pixels
    blur_sigma_px    Gaussian blur of the map layers (pixels); 0 disables
    clutter_rate     mean number (Poisson) of spurious blobs on divider/boundary layers
    noise_std        additive Gaussian noise on the map layers
    agent_miss_prob  probability that an agent is missed in a frame's occupancy channel
    memory_seconds   temporal memory: the sensor's own views this many seconds ago (each rendered
                     at the ego pose of then, with the agents of then casting its shadows and its
                     own degradations) are warped into the current frame and fused into the map
                     channels by a pixel-wise maximum; () = the current view only. Never a map the
                     sensor did not see, never a future frame (:func:`render_with_memory`)
    memory_channels  keep the memory apart: instead of fusing it into the current map channels,
                     append :data:`MEMORY_CHANNELS` (the pixel-wise maximum over the past views of
                     divider, crossing, boundary, drivable; zero where no past view lies in the
                     log), so the model sees now and then side by side. Needs ``memory_seconds``
    """

    resolution: float = 0.5
    roi_x: tuple = ROI_X
    roi_y: tuple = ROI_Y
    preset: str = "clear"
    occlusion: bool = True
    occlusion_range_m: float = 50.0
    line_width_px: int = 1
    dropout_block_px: int = 4
    shift_std_m: float | None = None
    rot_std_rad: float | None = None
    range_decay_m: float | None = None
    dropout: float | None = None
    blur_sigma_px: float | None = None
    clutter_rate: float | None = None
    noise_std: float | None = None
    agent_miss_prob: float | None = None
    memory_seconds: tuple = ()
    memory_channels: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.memory_channels, bool):
            raise ConfigError(f"PerceptionConfig.memory_channels: expected true or false, got {self.memory_channels!r}")
        try:
            mem = tuple(float(v) for v in self.memory_seconds)
        except (TypeError, ValueError):
            raise ConfigError(f"PerceptionConfig.memory_seconds: expected a list of seconds > 0, got {self.memory_seconds!r}") from None
        if any(not (v > 0 and np.isfinite(v)) for v in mem) or len(set(mem)) != len(mem):
            raise ConfigError(f"PerceptionConfig.memory_seconds: expected distinct seconds > 0, got {self.memory_seconds!r}")
        object.__setattr__(self, "memory_seconds", tuple(sorted(mem)))
        if self.memory_channels and not mem:
            raise ConfigError("PerceptionConfig.memory_channels: needs memory_seconds (the channels would always be empty)")
        if self.preset not in PRESETS:
            raise ConfigError(f"PerceptionConfig.preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        for name, value in PRESETS[self.preset].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        object.__setattr__(self, "roi_x", tuple(float(v) for v in self.roi_x))
        object.__setattr__(self, "roi_y", tuple(float(v) for v in self.roi_y))
        if self.resolution <= 0:
            raise ConfigError(f"PerceptionConfig.resolution: expected > 0 metres, got {self.resolution}")
        for name in ("roi_x", "roi_y"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ConfigError(f"PerceptionConfig.{name}: expected (min, max) with max > min, got {(lo, hi)}")
        for name in ("shift_std_m", "rot_std_rad", "range_decay_m", "blur_sigma_px", "clutter_rate", "noise_std"):
            if getattr(self, name) < 0:
                raise ConfigError(f"PerceptionConfig.{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("dropout", "agent_miss_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"PerceptionConfig.{name}: expected a probability in [0, 1], got {getattr(self, name)}")
        if self.line_width_px < 1 or self.dropout_block_px < 1:
            raise ConfigError("PerceptionConfig.line_width_px/dropout_block_px: expected >= 1 pixel")

    @classmethod
    def ideal(cls, **overrides) -> "PerceptionConfig":
        """A raster without any degradation (exact map, no occlusion): a baseline and test oracle."""
        return cls(**{**_IDEAL, "occlusion": False, **overrides})

    def with_preset(self, preset: str) -> "PerceptionConfig":
        """The same raster geometry with ``preset``'s degradations (every :data:`DEGRADATION_FIELDS` value from the preset)."""
        return dataclasses.replace(self, preset=preset, **{name: None for name in DEGRADATION_FIELDS})

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(C, H, W)`` of the raster."""
        h = int(round((self.roi_x[1] - self.roi_x[0]) / self.resolution))
        w = int(round((self.roi_y[1] - self.roi_y[0]) / self.resolution))
        return NUM_CHANNELS + (len(MEMORY_CHANNELS) if self.memory_channels else 0), h, w

    def to_dict(self) -> dict:
        return asdict(self)


def ego_to_raster(xy: np.ndarray, config: PerceptionConfig = PerceptionConfig()) -> np.ndarray:
    """Ego-frame metres ``[..., 2]`` (x, y) -> continuous raster indices ``[..., 2]`` (row, col).

    Integer values are pixel centres; ``row = (x_max - x) / res - 0.5``, ``col = (y_max - y) / res - 0.5``.
    """
    p = np.asarray(xy, dtype=np.float64)
    res = config.resolution
    return np.stack([(config.roi_x[1] - p[..., 0]) / res - 0.5, (config.roi_y[1] - p[..., 1]) / res - 0.5], -1)


def raster_to_ego(ij: np.ndarray, config: PerceptionConfig = PerceptionConfig()) -> np.ndarray:
    """Inverse of :func:`ego_to_raster`: (row, col) ``[..., 2]`` -> ego-frame (x, y) metres."""
    q = np.asarray(ij, dtype=np.float64)
    res = config.resolution
    return np.stack([config.roi_x[1] - (q[..., 0] + 0.5) * res, config.roi_y[1] - (q[..., 1] + 0.5) * res], -1)


# ----------------------------------------------------------------------------------------------
# Per-scene preparation: every map element's world points in one array, built once per scene
# ----------------------------------------------------------------------------------------------


def _polygon_rings(geom) -> list[np.ndarray]:
    """Exterior and interior rings of a (Multi)Polygon as ``[N, 2]`` arrays (even-odd fill = holes)."""
    if geom is None or geom.is_empty:
        return []
    polys = geom.geoms if geom.geom_type == "MultiPolygon" else [geom]
    rings = []
    for p in polys:
        rings.append(np.asarray(p.exterior.coords)[:, :2])
        rings.extend(np.asarray(r.coords)[:, :2] for r in p.interiors)
    return rings


@dataclass(frozen=True)
class SceneLayers:
    """A scene's map as the raster draws it (world frame), ready to render at any frame.

    points [N, 2]  every element's points, one element after another
    counts [E]     points per element
    channel [E]    the map :class:`Channel` each element is drawn into
    bbox [E, 4]    (xmin, ymin, xmax, ymax) per element, for culling
    Drivable elements are the rings of the drivable area (filled even-odd, so holes stay empty).
    """

    points: np.ndarray
    counts: np.ndarray
    channel: np.ndarray
    bbox: np.ndarray

    @classmethod
    def from_scene(cls, scene: Scene) -> "SceneLayers":
        arrays, chans = [], []
        has_boundary = False
        for el in scene.map_elements:
            pts = np.asarray(el.points, dtype=np.float64)
            if el.closed and el.cls == MapClass.BOUNDARY:
                pts = np.concatenate([pts, pts[:1]])  # draw a closed boundary as a closed line
            has_boundary |= el.cls == MapClass.BOUNDARY
            arrays.append(pts)
            chans.append(int(_MAP_CHANNEL_OF_CLASS[MapClass(int(el.cls))]))
        rings = _polygon_rings(scene.drivable)
        arrays += rings
        chans += [int(Channel.DRIVABLE)] * len(rings)
        if not has_boundary:  # the outline of the drivable area when the map gives no boundary
            arrays += rings
            chans += [int(Channel.BOUNDARY)] * len(rings)
        if not arrays:
            return cls(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)))
        counts = np.array([len(a) for a in arrays], dtype=np.int64)
        pts = np.concatenate(arrays)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        bbox = np.concatenate([np.minimum.reduceat(pts, first, axis=0), np.maximum.reduceat(pts, first, axis=0)], 1)
        return cls(pts, counts, np.array(chans, dtype=np.int64), bbox)


_PAD = 1  # drawing margin in pixels (see render_layers)
_MAP_CHANNEL_OF_CLASS = {
    MapClass.DIVIDER: Channel.DIVIDER,
    MapClass.PED_CROSSING: Channel.PED_CROSSING,
    MapClass.BOUNDARY: Channel.BOUNDARY,
}
_FILLED = (Channel.PED_CROSSING, Channel.DRIVABLE)


# ----------------------------------------------------------------------------------------------
# Drawing
# ----------------------------------------------------------------------------------------------


def _se2(yaw: float, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, t[0]], [s, c, t[1]], [0.0, 0.0, 1.0]])


def _world_to_ego(origin_xy, origin_yaw: float) -> np.ndarray:
    """3x3 homogeneous transform of world points into the frame of the pose."""
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    o = np.asarray(origin_xy, dtype=np.float64)
    return np.array([[c, s, -(c * o[0] + s * o[1])], [-s, c, s * o[0] - c * o[1]], [0.0, 0.0, 1.0]])


def _ego_to_fixed_point(config: PerceptionConfig, pad: int = 0) -> np.ndarray:
    """3x3 transform: ego metres -> OpenCV fixed-point (col, row) on a canvas padded by ``pad``
    pixels, the affine form of :func:`ego_to_raster`."""
    k = _SCALE / config.resolution
    return np.array(
        [
            [0.0, -k, _SCALE * (config.roi_y[1] / config.resolution - 0.5 + pad)],
            [-k, 0.0, _SCALE * (config.roi_x[1] / config.resolution - 0.5 + pad)],
            [0.0, 0.0, 1.0],
        ]
    )


def _apply(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:2, :2].T + m[:2, 2]


def _fixed(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return np.rint(_apply(m, pts)).astype(np.int32)


@lru_cache(maxsize=8)
def _range_gain(config: PerceptionConfig) -> np.ndarray:
    """``[H, W]`` map intensity left after the range fall-off, ``exp(-r / range_decay_m)``."""
    _, h, w = config.shape
    if config.range_decay_m <= 0:
        return np.ones((h, w), dtype=np.float32)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    xy = raster_to_ego(np.stack([rows, cols], -1), config)
    return np.exp(-np.hypot(xy[..., 0], xy[..., 1]) / config.range_decay_m).astype(np.float32)


_NOISE_BANK_FACTOR = 8  # the bank holds this many rasters' worth of unit Gaussian noise


@lru_cache(maxsize=8)
def _noise_bank(size: int) -> np.ndarray:
    """A fixed bank of unit Gaussian noise; each raster reads a window at a random offset.

    Drawing fresh normals for every pixel costs more than the rest of the rendering; windows of
    a large bank are, for a network, as good as independent noise.
    """
    return np.random.default_rng(0x5EED).standard_normal(size * _NOISE_BANK_FACTOR, dtype=np.float32)


def _shadow_polygons(corners: np.ndarray, far: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Occlusion shadows of boxes seen from the origin.

    corners ``[A, 4, 2]`` ego metres. Returns (quads ``[A, 4, 2]``: the two silhouette corners and
    their projections to distance ``far``; c_min ``[A, 2]``, c_max ``[A, 2]``: the silhouette corners,
    counter-clockwise order).
    """
    centre = corners.mean(1)
    rel = np.arctan2(corners[..., 1], corners[..., 0]) - np.arctan2(centre[:, 1], centre[:, 0])[:, None]
    rel = (rel + np.pi) % (2 * np.pi) - np.pi
    ar = np.arange(len(corners))
    c_min = corners[ar, rel.argmin(1)]
    c_max = corners[ar, rel.argmax(1)]
    scale = lambda p: p * (far / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-6))  # noqa: E731
    quads = np.stack([c_min, c_max, scale(c_max), scale(c_min)], 1)
    return quads, c_min, c_max


def _occluded(points: np.ndarray, c_min: np.ndarray, c_max: np.ndarray) -> np.ndarray:
    """``[P, A]`` True where point p lies in the shadow of box a (inside its wedge, beyond its chord)."""
    cross = lambda a, b: a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]  # noqa: E731
    p = points[:, None, :]
    in_wedge = (cross(c_min[None], p) >= 0) & (cross(p, c_max[None]) >= 0)
    beyond = cross((c_max - c_min)[None], p - c_min[None]) < 0
    return in_wedge & beyond


# long: every layer drawn in order on one padded canvas (map, agents and their shadows, degradations), all sharing its pixel transform
def render_layers(
    layers: SceneLayers,
    origin_xy: np.ndarray,
    origin_yaw: float,
    agent_boxes: list[np.ndarray],
    config: PerceptionConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    """Render the raster at one ego pose (world frame) from prepared layers.

    agent_boxes: per entry of :data:`AGENT_CHANNEL_SECONDS`, ``[A_t, 5]`` world-frame boxes
    (x, y, yaw, length, width) of the agents seen at that past time (empty where before the log).
    Returns ``[C, H, W]`` float32 in [0, 1].
    """
    c_, h, w = config.shape
    # Draw on a canvas one pixel wider on every side, then crop: OpenCV clips lines at the outer
    # pixel *centres*, which would drop the last half pixel of lines leaving the raster.
    pad = _PAD
    out = np.zeros((c_, h + 2 * pad, w + 2 * pad), dtype=np.float32)
    to_ego = _world_to_ego(origin_xy, origin_yaw)
    to_pix = _ego_to_fixed_point(config, pad)
    misalign = rng.normal(0.0, [config.shift_std_m, config.shift_std_m, config.rot_std_rad])
    # The perceived map is the true map moved by one small rigid transform (localization error).
    map_to_pix = to_pix @ _se2(misalign[2], misalign[:2]) @ to_ego

    # Map layers: cull elements by bounding box (drivable rings always drawn: they are large).
    if len(layers.counts):
        o = np.asarray(origin_xy)
        reach = float(np.hypot(max(map(abs, config.roi_x)), max(map(abs, config.roi_y)))) + 1.0
        bb = layers.bbox
        near = (bb[:, 0] <= o[0] + reach) & (bb[:, 2] >= o[0] - reach) & (bb[:, 1] <= o[1] + reach) & (bb[:, 3] >= o[1] - reach)
        near |= layers.channel == int(Channel.DRIVABLE)
        if near.any():
            pix = _fixed(map_to_pix, layers.points[np.repeat(near, layers.counts)])
            pieces = np.split(pix, np.cumsum(layers.counts[near])[:-1])
            chans = layers.channel[near]
            for ch in MAP_CHANNELS:
                polys = [pieces[i] for i in np.flatnonzero(chans == int(ch))]
                if not polys:
                    continue
                if ch in _FILLED:
                    cv2.fillPoly(out[ch], polys, 1.0, cv2.LINE_8, _SHIFT)
                else:
                    cv2.polylines(out[ch], polys, False, 1.0, int(config.line_width_px), cv2.LINE_8, _SHIFT)

    # Agents seen now and in the past, in the current ego frame (never the future). Boxes that
    # cannot touch the ROI are dropped first: they draw nothing and, as the ROI is convex around
    # the ego, cannot shadow it either.
    boxes = np.concatenate([np.asarray(b, dtype=np.float64).reshape(-1, 5) for b in agent_boxes])
    frame_of = np.repeat(np.arange(len(agent_boxes)), [len(np.asarray(b).reshape(-1, 5)) for b in agent_boxes])
    centre = _apply(to_ego, boxes[:, :2])
    margin = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    near = (
        (centre[:, 0] >= config.roi_x[0] - margin)
        & (centre[:, 0] <= config.roi_x[1] + margin)
        & (centre[:, 1] >= config.roi_y[0] - margin)
        & (centre[:, 1] <= config.roi_y[1] + margin)
    )
    boxes, frame_of, centre, margin = boxes[near], frame_of[near], centre[near], margin[near]
    corners = _apply(to_ego, box_corners(*boxes.T))  # [A, 4, 2] ego metres
    keep = rng.random(len(boxes)) >= config.agent_miss_prob
    visibility = np.ones(out.shape[1:], dtype=np.float32)
    now = np.flatnonzero(frame_of == 0)
    if config.occlusion and len(now):
        dist = np.linalg.norm(centre[now], axis=1)
        casts = now[(dist < config.occlusion_range_m) & (dist > margin[now] + 0.1)]  # the ego is not inside it
        if len(casts):
            far = 4.0 * float(np.hypot(np.ptp(config.roi_x), np.ptp(config.roi_y)))
            quads, c_min, c_max = _shadow_polygons(corners[casts], far)
            shadow = np.zeros(out.shape[1:], dtype=np.uint8)
            # One convex fill per box: fillPoly's even-odd rule would cancel overlapping shadows.
            for poly in _fixed(to_pix, np.concatenate([quads, corners[casts]], 0)):
                cv2.fillConvexPoly(shadow, poly, 1, cv2.LINE_8, _SHIFT)
            visibility[shadow > 0] = 0.0
            hidden = _occluded(centre[now], c_min, c_max)  # [A_now, A_casts]
            hidden[np.searchsorted(now, casts), np.arange(len(casts))] = False  # a box never hides itself
            keep[now[hidden.any(1)]] = False
    for poly, k in zip(_fixed(to_pix, corners[keep]), frame_of[keep]):
        cv2.fillConvexPoly(out[AGENT_CHANNEL_SECONDS[k][0]], poly, 1.0, cv2.LINE_8, _SHIFT)

    # Degradations of the perceived map.
    if config.blur_sigma_px > 0:
        for ch in MAP_CHANNELS:
            cv2.GaussianBlur(out[ch], (0, 0), config.blur_sigma_px, dst=out[ch])
    out = np.ascontiguousarray(out[:, pad : pad + h, pad : pad + w])
    visibility = visibility[pad : pad + h, pad : pad + w]
    maps = out[: len(MAP_CHANNELS)]
    maps *= (visibility * _range_gain(config))[None]
    if config.dropout > 0:
        b = config.dropout_block_px
        cells = (rng.random((len(MAP_CHANNELS), -(-h // b), -(-w // b))) >= config.dropout).astype(np.float32)
        maps *= np.repeat(np.repeat(cells, b, 1), b, 2)[:, :h, :w]
    n_clutter = int(rng.poisson(config.clutter_rate)) if config.clutter_rate > 0 else 0
    if n_clutter:
        centres = np.round(rng.uniform([0, 0], [w, h], size=(n_clutter, 2)) * _SCALE).astype(int)
        radii = (rng.uniform(0.5, 2.5, n_clutter) * _SCALE).astype(int)
        chans = rng.choice([int(Channel.DIVIDER), int(Channel.BOUNDARY)], n_clutter)
        levels = rng.uniform(0.3, 1.0, n_clutter)
        for (cx, cy), r, ch, v in zip(centres, radii, chans, levels):
            cv2.circle(maps[ch], (int(cx), int(cy)), int(r), float(v), -1, cv2.LINE_8, _SHIFT)
    if config.noise_std > 0:
        bank = _noise_bank(maps.size)
        start = int(rng.integers(0, len(bank) - maps.size + 1))
        maps += config.noise_std * bank[start : start + maps.size].reshape(maps.shape)
    np.clip(maps, 0.0, 1.0, out=maps)
    out[Channel.VISIBILITY] = visibility
    return out


def _pixel_affine(config: PerceptionConfig) -> np.ndarray:
    """3x3 transform: ego metres -> continuous (col, row) pixel coordinates (no padding): the
    fixed-point transform of the drawing without its sub-pixel scale."""
    return np.diag([1.0 / _SCALE, 1.0 / _SCALE, 1.0]) @ _ego_to_fixed_point(config)


def render_with_memory(
    layers: SceneLayers,
    origin_xy: np.ndarray,
    origin_yaw: float,
    agent_boxes: list[np.ndarray],
    config: PerceptionConfig,
    rng: np.random.Generator,
    past_views: Sequence[tuple[np.ndarray, float, np.ndarray]] = (),
) -> np.ndarray:
    """:func:`render_layers` at the current pose, with the sensor's past views fused into the map
    channels (``config.memory_seconds``).

    past_views: per memory time that lies inside the log, ``(ego xy, ego yaw, [A, 5] world boxes
    of the agents then)``. Each is rendered as the sensor saw it then (its occlusion shadows, its
    degradations), warped into the current ego frame (bilinear) and fused by a pixel-wise maximum
    into the divider, crossing, boundary and drivable channels; agent and visibility channels stay
    those of now. The current view is rendered first, so with no past views the raster is exactly
    :func:`render_layers`'. With ``config.memory_channels`` the current channels stay exactly
    those of :func:`render_layers` and the fused past goes to :data:`MEMORY_CHANNELS` instead."""
    now = render_layers(layers, origin_xy, origin_yaw, agent_boxes, config, rng)
    if not past_views:
        return now
    _, h, w = config.shape
    pix = _pixel_affine(config)
    ego_now_to_world = _se2(float(origin_yaw), np.asarray(origin_xy, dtype=np.float64))
    # (render_layers leaves the MEMORY_CHANNELS of config.shape at zero)
    maps = now[NUM_CHANNELS:] if config.memory_channels else now[: len(MAP_CHANNELS)]
    empty = np.zeros((0, 5))
    for xy, yaw, boxes in past_views:
        then = render_layers(layers, xy, float(yaw), [boxes] + [empty] * (len(AGENT_CHANNEL_SECONDS) - 1), config, rng)
        # current pixel -> current ego metres -> world -> past ego metres -> past pixel
        m = pix @ _world_to_ego(xy, float(yaw)) @ ego_now_to_world @ np.linalg.inv(pix)
        for c in range(len(MAP_CHANNELS)):
            warped = cv2.warpAffine(then[c], m[:2], (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0.0)
            np.maximum(maps[c], warped, out=maps[c])
    return now


def agent_boxes_at(scene: Scene, frame: int, seconds_ago: float) -> np.ndarray:
    """World boxes ``[A_t, 5]`` of agents valid ``seconds_ago`` before ``frame`` (empty before the log)."""
    f = frame - int(round(seconds_ago / scene.dt))
    if f < 0:
        return np.zeros((0, 5))
    valid = scene.agent_valid[:, f]
    return np.concatenate([scene.agent_xy[valid, f], scene.agent_yaw[valid, f, None], scene.agent_size[valid]], 1)


def render_raster(
    scene: Scene,
    frame: int,
    config: PerceptionConfig = PerceptionConfig(),
    rng: np.random.Generator | None = None,
    layers: SceneLayers | None = None,
) -> np.ndarray:
    """Render the BEV sensor raster ``[C, H, W]`` float32 of ``scene`` at ``frame`` (ego frame there).

    Uses the map, the ego pose at ``frame`` and agent boxes at ``frame``, ``frame - 0.5 s`` and
    ``frame - 1.0 s`` only. ``rng`` drives every random degradation (default: seed 0); pass
    ``layers`` (from :meth:`SceneLayers.from_scene`) to reuse the per-scene preparation.
    """
    if not 0 <= frame < scene.num_frames:
        raise IndexError(f"render_raster: frame {frame} outside the scene's {scene.num_frames} frames")
    rng = np.random.default_rng(0) if rng is None else rng
    layers = SceneLayers.from_scene(scene) if layers is None else layers
    boxes = [agent_boxes_at(scene, frame, s) for _, s in AGENT_CHANNEL_SECONDS]
    return render_with_memory(
        layers, scene.ego_xy[frame], float(scene.ego_yaw[frame]), boxes, config, rng, memory_views(scene, frame, config)
    )


def memory_views(scene: Scene, frame: int, config: PerceptionConfig) -> list:
    """The past views of ``config.memory_seconds`` before ``frame`` that lie inside the log:
    ``(ego xy, ego yaw, agent boxes)`` of each (the argument of :func:`render_with_memory`)."""
    out = []
    for sec in config.memory_seconds:
        g = frame - int(round(sec / scene.dt))
        if g >= 0:
            out.append((scene.ego_xy[g], float(scene.ego_yaw[g]), agent_boxes_at(scene, g, 0.0)))
    return out


__all__ = [
    "Channel",
    "NUM_CHANNELS",
    "MEMORY_CHANNELS",
    "PRESETS",
    "PRESET_NAMES",
    "DEGRADATION_FIELDS",
    "PerceptionConfig",
    "SceneLayers",
    "ego_to_raster",
    "raster_to_ego",
    "render_layers",
    "render_with_memory",
    "memory_views",
    "render_raster",
    "agent_boxes_at",
]
