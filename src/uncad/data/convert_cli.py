"""``uncad convert nuscenes``: a nuScenes release (devkit format, with cameras) -> uncad samples."""

from __future__ import annotations

import argparse
import time


def _cmd_nuscenes(args) -> int:
    from .nuscenes import convert_nuscenes

    start = time.perf_counter()
    summary = convert_nuscenes(
        args.dataroot, args.version, args.out, workers=args.workers, scene_names=args.scenes or None, progress=not args.quiet
    )
    for line in summary.lines():
        print(line)
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s (manifest.json lists every scene and skip)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="convert a raw dataset into uncad samples (nuScenes with cameras)",
        description="Convert a raw dataset into uncad's pickle-free scenes, sample cache and camera records.",
    )
    csub = p.add_subparsers(dest="convert_command", metavar="DATASET")
    csub.required = True
    n = csub.add_parser(
        "nuscenes",
        help="nuScenes through the official devkit (optional extra, see README)",
        description="Per keyframe: the six camera paths with intrinsics and ego-motion-compensated extrinsics, ego pose, "
        "history/future and command, agents with futures (instance tokens), map vectors of the 60 x 30 m patch, the "
        "+-51.2 m drivable area and GT footprint conflicts. Writes OUT/scenes, OUT/samples, OUT/cameras.npz and "
        "OUT/manifest.json (last, with the summary of skipped scenes and keyframes).",
    )
    n.add_argument("--dataroot", required=True, metavar="DIR", help="nuScenes root (holds v1.0-*/, samples/, maps/expansion/)")
    n.add_argument("--version", required=True, choices=["v1.0-trainval", "v1.0-mini", "v1.0-test"], help="table version")
    n.add_argument("--workers", type=int, default=1, metavar="N", help="parallel worker processes (default: 1)")
    n.add_argument("--out", required=True, metavar="DIR", help="output folder")
    n.add_argument("--scenes", nargs="*", metavar="NAME", help="only these scene names (default: all)")
    n.add_argument("--quiet", action="store_true", help="no progress bar")
    n.set_defaults(func=_cmd_nuscenes)
