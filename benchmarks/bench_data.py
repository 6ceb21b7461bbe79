"""Samples/s of sample building + perception raster rendering on one core.

Runs on procedural scenes and the shipped real validation logs, and times in the same run:

- build + raster for each preset (clear = the default training input, rain, night);
- build + an undegraded raster (``PerceptionConfig.ideal()``): what the degradations cost;
- the OpenCV raster alone vs a pure NumPy/shapely rasteriser of the same layers (pixel-centre
  point-in-polygon tests of buffered lines, polygons and boxes), the baseline the OpenCV path
  replaces.

Prints the figures; ``--write`` also records them in the "Samples and perception raster" section
of ``benchmarks/RESULTS.md`` (benchmarks print, a person decides what is recorded). Usage::

    python benchmarks/bench_data.py [--procedural 20] [--baseline-samples 40] [--write]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402
import torch  # noqa: E402

from uncad.data.samples import SampleConfig, build_samples  # noqa: E402
from uncad.data.splits import load_scenes  # noqa: E402
from uncad.geometry import box_corners, world_to_local  # noqa: E402
from uncad.safe_io import atomic_write  # noqa: E402
from uncad.scene import MapClass  # noqa: E402
from uncad.sim.perception import Channel, PerceptionConfig, SceneLayers, raster_to_ego, render_raster  # noqa: E402

SECTION = "## Samples and perception raster (`benchmarks/bench_data.py`)"
TARGET = 300.0  # samples/s on one core (issue 2)


def timed(fn) -> tuple[float, float, object]:
    """(CPU seconds, wall seconds, result) of ``fn()``."""
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return time.process_time() - c0, time.perf_counter() - w0, out


def build_all(scenes, pc: PerceptionConfig) -> int:
    return sum(len(build_samples(s, SampleConfig(), pc, seed=0)[0]) for s in scenes)


def numpy_raster(scene, frame: int, config: PerceptionConfig) -> np.ndarray:
    """Baseline: the ideal raster's map and agent channels by point-in-polygon tests (shapely)."""
    _, h, w = config.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    xy = raster_to_ego(np.stack([rows, cols], -1), config).reshape(-1, 2)
    o, yaw = scene.ego_xy[frame], float(scene.ego_yaw[frame])
    out = np.zeros((len(Channel), h * w), dtype=np.float32)
    half_px = config.resolution / 2
    groups = {Channel.DIVIDER: [], Channel.PED_CROSSING: [], Channel.BOUNDARY: []}
    for el in scene.map_elements:
        pts = world_to_local(el.points, o, yaw)
        if el.cls == MapClass.PED_CROSSING:
            groups[Channel.PED_CROSSING].append(shapely.Polygon(pts))
        else:
            groups[Channel(int(el.cls))].append(shapely.LineString(np.concatenate([pts, pts[:1]]) if el.closed else pts).buffer(half_px))
    if scene.drivable is not None:
        groups[Channel.DRIVABLE] = [shapely.transform(scene.drivable, lambda c: world_to_local(c, o, yaw))]
    for ch, geoms in groups.items():
        if geoms:
            g = shapely.union_all(shapely.make_valid(np.array(geoms, dtype=object)))
            shapely.prepare(g)
            out[ch] = shapely.contains_xy(g, xy[:, 0], xy[:, 1])
    for ch, ago in ((Channel.AGENTS_T0, 0), (Channel.AGENTS_T05, 5), (Channel.AGENTS_T10, 10)):
        f = frame - ago
        if f < 0:
            continue
        v = scene.agent_valid[:, f]
        corners = world_to_local(
            box_corners(
                scene.agent_xy[v, f, 0], scene.agent_xy[v, f, 1], scene.agent_yaw[v, f], scene.agent_size[v, 0], scene.agent_size[v, 1]
            ),
            o,
            yaw,
        )
        if len(corners):
            g = shapely.union_all(shapely.polygons(corners))
            shapely.prepare(g)
            out[ch] = shapely.contains_xy(g, xy[:, 0], xy[:, 1])
    out[Channel.VISIBILITY] = 1.0
    return out.reshape(len(Channel), h, w)


def sample_frames(scenes, limit: int) -> list[tuple]:
    frames = [(s, f) for s in scenes for f in range(10, s.num_frames, 5)]
    step = max(1, len(frames) // limit)
    return frames[::step][:limit]


def write_results(text: str, path: Path) -> None:
    old = path.read_text() if path.exists() else "# Benchmark results\n"
    if SECTION in old:
        head, rest = old.split(SECTION, 1)
        nxt = rest.find("\n## ")
        tail = rest[nxt:] if nxt >= 0 else "\n"
        new = head + text + tail
    else:
        new = old.rstrip("\n") + "\n\n" + text
    atomic_write(path, lambda tmp: tmp.write_text(new))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--procedural", type=int, default=20, help="procedural scenes (default 20)")
    ap.add_argument("--baseline-samples", type=int, default=40, help="samples for the raster-only comparison (default 40)")
    ap.add_argument("--write", action="store_true", help="also record the figures in benchmarks/RESULTS.md")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    datasets = {f"procedural:{args.procedural}:0": load_scenes(f"procedural:{args.procedural}:0"), "real-val": load_scenes("real-val")}
    rows = []
    for name, scenes in datasets.items():
        build_all(scenes[:1], PerceptionConfig())  # warm caches (range map, noise bank)
        res = {}
        for label, pc in (
            ("clear", PerceptionConfig()),
            ("rain", PerceptionConfig(preset="rain")),
            ("night", PerceptionConfig(preset="night")),
            ("ideal", PerceptionConfig.ideal()),
        ):
            cpu, wall, n = timed(lambda pc=pc: build_all(scenes, pc))
            res[label] = (n / cpu, n / wall, n)
        rows.append((name, res))

    # Raster alone: OpenCV path vs the NumPy/shapely baseline, same frames, ideal raster.
    scenes = datasets["real-val"] + datasets[f"procedural:{args.procedural}:0"]
    frames = sample_frames(scenes, args.baseline_samples)
    ideal = PerceptionConfig.ideal()
    layers = {id(s): SceneLayers.from_scene(s) for s in scenes}
    cv_cpu, cv_wall, _ = timed(lambda: [render_raster(s, f, ideal, np.random.default_rng(0), layers[id(s)]) for s, f in frames])
    np_cpu, np_wall, _ = timed(lambda: [numpy_raster(s, f, ideal) for s, f in frames])
    agree = np.mean(
        [
            (
                np.abs(
                    render_raster(s, f, ideal, np.random.default_rng(0), layers[id(s)])[
                        [Channel.PED_CROSSING, Channel.DRIVABLE, Channel.AGENTS_T0]
                    ]
                    - numpy_raster(s, f, ideal)[[Channel.PED_CROSSING, Channel.DRIVABLE, Channel.AGENTS_T0]]
                )
                < 0.5
            ).mean()
            for s, f in frames[:10]
        ]
    )
    n = len(frames)

    stamp = time.strftime("%Y-%m-%d %H:%M")
    load = os.getloadavg()[0]
    lines = [
        SECTION,
        "",
        f"Machine: 2-core CPU shared with other jobs (load average {load:.1f} at the end of the run), one thread "
        "(torch, OpenCV, OMP). CPU time is the steadier figure; wall time swings with the load. Samples/s = "
        "samples built per second *including* their raster (map clipping and resampling, agents, obstacles, "
        f"drivable patch, GT conflict, 8x120x60 raster). Target: >= {TARGET:.0f} samples/s on one core. Run {stamp}.",
        "",
        "| data | samples | clear (default) CPU / wall | rain CPU | night CPU | no degradation CPU | clear vs target |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, res in rows:
        c = res["clear"]
        lines.append(
            f"| {name} | {c[2]} | {c[0]:.0f} / {c[1]:.0f} /s | {res['rain'][0]:.0f} /s | "
            f"{res['night'][0]:.0f} /s | {res['ideal'][0]:.0f} /s | {c[0] / TARGET:.2f}x |"
        )
    lines += [
        "",
        f"Raster alone ({n} frames, undegraded): OpenCV {cv_cpu / n * 1e3:.2f} ms CPU ({cv_wall / n * 1e3:.2f} ms wall) per raster; "
        f"NumPy/shapely baseline {np_cpu / n * 1e3:.1f} ms CPU ({np_wall / n * 1e3:.1f} ms wall): OpenCV is {np_cpu / cv_cpu:.1f}x faster. "
        f"The two agree on {agree * 100:.1f} % of crossing/drivable/agent pixels (they differ only on polygon edges).",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_results(text, Path(__file__).resolve().parent / "RESULTS.md")


if __name__ == "__main__":
    main()
