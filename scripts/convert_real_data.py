#!/usr/bin/env python
"""Convert the raw real-data samples into the project's safe format (``uncad.data.real``).

    python scripts/convert_real_data.py --src /path/to/raw/data --out data/real

``--src`` holds ``av2/sensor_logs/<log_id>/`` folders and ScenarioNet pickles (any depth). Each
log becomes ``<out>/<source>/<scene_id>.json`` + ``.npz`` with its map cropped to the ego's
surroundings (``--radius``). With ``--excerpt`` it also writes
``<out>/raw_excerpt/``: the first seconds of one AV2 log and two ScenarioNet scenes *in their
raw formats* (map cut to the ego's surroundings), so the importers' tests run on real raw
files without the full download. Licence notices are not generated here: they are kept by hand in
``<out>`` (see ``data/real/README.md``).
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import shapely

from uncad.data.av2 import IMPORTER as AV2
from uncad.data.real import CropConfig, crop_scene, save_project_scene
from uncad.data.safe_pickle import safe_load
from uncad.data.scenarionet import IMPORTER as SCENARIONET

# Raw excerpts for the importer tests: which logs, how long, how much map.
EXCERPT_AV2_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
EXCERPT_SCENARIONET = (
    "sd_nuscenes_v1.0-mini_scene-0103.pkl",
    "sd_nuscenes_mini_val_scene-0103_dc762bf1bc694d3e8141bf592f9b1456_747aa46b9a4641fe90db05d97db2acea.pkl",
)
EXCERPT_FRAMES = 30
EXCERPT_RADIUS_M = 40.0


def _near(points: np.ndarray, centres: np.ndarray, radius: float, surface: bool = False) -> bool:
    """Whether a polyline (or, with ``surface``, the polygon it outlines) comes within
    ``radius`` of the ego path: an outline far away can still enclose the ego."""
    pts = np.asarray(points, dtype=np.float64)[:, :2]
    geom = shapely.Polygon(pts) if surface and len(pts) >= 3 else shapely.LineString(pts) if len(pts) >= 2 else shapely.Point(pts[0])
    return bool(shapely.make_valid(geom).distance(shapely.LineString(centres)) <= radius)


def write_av2_excerpt(log: Path, out: Path) -> None:
    """First EXCERPT_FRAMES sweeps of an AV2 log, raw format, map entities near the ego."""
    import pyarrow.compute as pc
    import pyarrow.feather as feather

    ann_name = next(n for n in ("annotations.feather", "annotations_with_ego.feather") if (log / n).is_file())
    ann = feather.read_table(log / ann_name)
    sweeps = np.unique(ann["timestamp_ns"].to_numpy())[:EXCERPT_FRAMES]
    ann = ann.filter(pc.less_equal(ann["timestamp_ns"], int(sweeps[-1])))
    pose = feather.read_table(log / "city_SE3_egovehicle.feather")
    pt = pose["timestamp_ns"].to_numpy()
    # Keep the poses that bracket the sweeps so interpolation is unchanged.
    lo, hi = pt[pt <= sweeps[0]].max(), pt[pt >= sweeps[-1]].min()
    pose = pose.filter(pc.and_(pc.greater_equal(pose["timestamp_ns"], int(lo)), pc.less_equal(pose["timestamp_ns"], int(hi))))
    centres = np.stack([pose["tx_m"].to_numpy(), pose["ty_m"].to_numpy()], -1)
    map_path = next((log / "map").glob("log_map_archive_*.json"))
    m = json.loads(map_path.read_text())

    def pts(lst):
        return np.array([[p["x"], p["y"]] for p in lst])

    keep = {
        "lane_segments": {
            k: v
            for k, v in m["lane_segments"].items()
            if _near(np.concatenate([pts(v["left_lane_boundary"]), pts(v["right_lane_boundary"])]), centres, EXCERPT_RADIUS_M)
        },
        "pedestrian_crossings": {
            k: v
            for k, v in m["pedestrian_crossings"].items()
            if _near(np.concatenate([pts(v["edge1"]), pts(v["edge2"])[::-1]]), centres, EXCERPT_RADIUS_M, surface=True)
        },
        "drivable_areas": {
            k: v for k, v in m["drivable_areas"].items() if _near(pts(v["area_boundary"]), centres, EXCERPT_RADIUS_M, surface=True)
        },
    }
    dst = out / log.name
    (dst / "map").mkdir(parents=True, exist_ok=True)
    feather.write_feather(ann, dst / ann_name)
    feather.write_feather(pose, dst / "city_SE3_egovehicle.feather")
    (dst / "map" / map_path.name).write_text(json.dumps(keep))


def write_scenarionet_excerpt(pkl: Path, out: Path) -> None:
    """First EXCERPT_FRAMES frames of a ScenarioDescription, same structure, map near the ego."""
    sd = safe_load(pkl)
    n = EXCERPT_FRAMES
    sdc = sd["metadata"]["sdc_id"]
    for track in sd["tracks"].values():
        track["state"] = {k: v[:n] for k, v in track["state"].items()}
    sd["tracks"] = {k: v for k, v in sd["tracks"].items() if k == sdc or v["state"]["valid"].any()}
    sd["metadata"]["ts"] = sd["metadata"]["ts"][:n]
    sd["length"] = n
    centres = sd["tracks"][sdc]["state"]["position"][:, :2]
    sd["map_features"] = {
        k: v
        for k, v in sd["map_features"].items()
        if any(
            _near(v[g], centres, EXCERPT_RADIUS_M, surface=g == "polygon" or k.startswith("boundary_"))
            for g in ("polyline", "polygon")
            if g in v and len(v[g])
        )
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / pkl.name).write_bytes(pickle.dumps(sd, protocol=4))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--src", type=Path, required=True, help="folder with the raw logs")
    ap.add_argument("--out", type=Path, required=True, help="output folder (data/real)")
    ap.add_argument("--radius", type=float, default=CropConfig().radius_m, help="keep map content within this many metres of the ego path")
    ap.add_argument("--excerpt", action="store_true", help="also write the raw excerpts used by the importer tests")
    args = ap.parse_args(argv)
    crop = CropConfig(radius_m=args.radius)
    jobs = [("av2", p, AV2) for p in AV2.discover(args.src)] + [("nuscenes", p, SCENARIONET) for p in SCENARIONET.discover(args.src)]
    if not jobs:
        print(f"no logs found under {args.src}", file=sys.stderr)
        return 1
    for folder, path, importer in jobs:
        scene = crop_scene(importer.load(path), crop)
        out_dir = args.out / folder
        out_dir.mkdir(parents=True, exist_ok=True)
        out = save_project_scene(scene, out_dir / f"{scene.metadata.scene_id}.json")
        size = out.stat().st_size + out.with_suffix(".npz").stat().st_size
        n_cls = np.bincount([int(e.cls) for e in scene.map_elements], minlength=3).tolist()
        print(
            f"{out}: {scene.num_frames} frames, {scene.num_agents} agents, "
            f"map (divider, crossing, boundary) = {n_cls}, {size / 1024:.0f} KiB"
        )
    if args.excerpt:
        ex = args.out / "raw_excerpt"
        write_av2_excerpt(next(p for p in AV2.discover(args.src) if p.name == EXCERPT_AV2_LOG), ex / "av2")
        for name in EXCERPT_SCENARIONET:
            write_scenarionet_excerpt(next(p for p in SCENARIONET.discover(args.src) if p.name == name), ex / "scenarionet")
        print(f"{ex}: raw excerpts written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
