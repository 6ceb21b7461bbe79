"""What the map snapping (``map_snap_radius``, eval only) adds to a forward pass.

The shipped vad_uncad (``checkpoints/vad_uncad``, 12-channel raster with memory) is timed in eval
mode at batch 16 on random rasters, with the switch at 0 and at 2 m, interleaved call by call;
``snap_to_raster`` alone on the same batch beside them. CPU time of the calling thread with one
intra-op thread (``time.thread_time``: waiting for a core is not counted), median of the calls::

    python benchmarks/bench_map_snap.py [--calls 15] [--write]

``--write`` replaces the "Map snapping" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_model import _interleaved, write_section  # noqa: E402

from uncad.batch import InputBatch  # noqa: E402
from uncad.model.map_snap import snap_to_raster  # noqa: E402
from uncad.scoring import load_planner  # noqa: E402

HEADING = "## Map snapping (`benchmarks/bench_map_snap.py`)"
CKPT = Path(__file__).resolve().parents[1] / "checkpoints" / "vad_uncad"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=15)
    ap.add_argument("--write", action="store_true", help="update benchmarks/RESULTS.md")
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    raster = (torch.rand(16, 12, 120, 60, generator=g) > 0.9).float()  # sparse lit pixels in every channel
    inputs = InputBatch(raster, torch.randn(16, 2, 2, generator=g), torch.randint(0, 3, (16,), generator=g))
    models = {r: load_planner(CKPT, map_snap_radius=r)[0].eval() for r in (0.0, 2.0)}
    with torch.no_grad():
        m = models[0.0](inputs).map
        pts, cls = m.points, m.logits.argmax(-1)
        fns = {
            "forward, snapping off": lambda: models[0.0](inputs),
            "forward, snapping 2 m": lambda: models[2.0](inputs),
            "snap_to_raster alone": lambda: snap_to_raster(pts, cls, raster, 2.0),
        }
        t = _interleaved(fns, args.calls, clock=time.thread_time)
    base = t["forward, snapping off"][0]
    lines = [
        HEADING,
        "",
        f"Machine: {platform.machine()}, torch {torch.__version__}, 1 intra-op thread; checkpoints/vad_uncad in eval mode, batch 16, "
        f"random 12-channel rasters; CPU time of the calling thread, median of {args.calls} interleaved calls.",
        "",
        "| call | ms per batch of 16 | ratio to the forward without snapping |",
        "|---|---:|---:|",
    ]
    lines += [f"| {k} | {1000 * v[0]:.2f} | {v[0] / base:.3f} |" for k, v in t.items()]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_section(text, Path(__file__).with_name("RESULTS.md"), HEADING)


if __name__ == "__main__":
    main()
