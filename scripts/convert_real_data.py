#!/usr/bin/env python
"""Convert the raw real-data samples into the project's safe format (``uncad.data.real``).

    python scripts/convert_real_data.py --src /path/to/raw/data --out data/real

``--src`` holds ``av2/sensor_logs/<log_id>/`` folders and ScenarioNet pickles (any depth). Each
log becomes ``<out>/<source>/<scene_id>.json`` + ``.npz`` with its map cropped to the ego's
surroundings (``--radius``). Licence notices are not generated here: they are kept by hand in
``<out>`` (see ``data/real/README.md``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from uncad.data.av2 import IMPORTER as AV2
from uncad.data.real import CropConfig, crop_scene, save_project_scene
from uncad.data.scenarionet import IMPORTER as SCENARIONET


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--src", type=Path, required=True, help="folder with the raw logs")
    ap.add_argument("--out", type=Path, required=True, help="output folder (data/real)")
    ap.add_argument("--radius", type=float, default=CropConfig().radius_m, help="keep map content within this many metres of the ego path")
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
        print(f"{out}: {scene.num_frames} frames, {scene.num_agents} agents, map (divider, crossing, boundary) = {n_cls}, {size / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
