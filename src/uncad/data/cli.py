"""``uncad data ...``: inspect and render datasets."""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError
from ..scene import AgentClass, Command, MapClass
from ..sim.perception import PerceptionConfig
from .samples import SampleConfig, SkipReport, build_samples
from .sources import add_perception_argument
from .splits import SPEC_HELP, load_scenes


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", metavar="PATH_OR_SPEC", help=f"what to read: {SPEC_HELP}")
    add_perception_argument(p, "perception raster preset (--preset: the old name, deprecated)", aliases=("--preset",))
    p.add_argument("--start-offset", type=int, default=0, metavar="F", help="first sample frame, 0-4 at 10 Hz (default: 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the raster degradations (default: 0)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="inspect and render datasets", description="Inspect and render datasets.")
    dsub = p.add_subparsers(dest="data_command", metavar="DATA_COMMAND")
    dsub.required = True

    ins = dsub.add_parser(
        "inspect",
        help="print frames, samples, class counts, commands and skipped samples",
        description="Load the scenes of PATH_OR_SPEC, cut planning samples (2 Hz steps) and print, per scene and in total: "
        "frames, samples (complete / with a partial future), agent tracks by class, map elements by class inside the ROI, "
        "the command histogram and the samples skipped with their reason.",
    )
    _add_common(ins)
    ins.set_defaults(func=cmd_inspect)

    ren = dsub.add_parser(
        "render",
        help="draw one sample and its perception raster to a PNG",
        description="Cut the samples of PATH_OR_SPEC in order (scene by scene, 2 Hz steps) and draw sample number I (--index): "
        "drivable area, map by class, agents with their futures, obstacles, ego history and GT future, and the 8 "
        "simulated raster channels beside it.",
    )
    _add_common(ren)
    ren.add_argument("--index", type=int, default=0, metavar="I", help="sample index over the whole spec (default: 0)")
    ren.add_argument("--out", required=True, metavar="FILE.png", help="output PNG path")
    ren.set_defaults(func=cmd_render)


def _configs(args) -> tuple[SampleConfig, PerceptionConfig]:
    return SampleConfig(start_offset=args.start_offset), PerceptionConfig(preset=args.perception)


def cmd_inspect(args) -> int:
    sc, pc = _configs(args)
    scenes = load_scenes(args.spec)
    totals: dict[str, Counter] = {k: Counter() for k in ("agents", "map", "command")}
    report = SkipReport()
    frames = n = complete = 0
    print(f"{'scene':<44} {'source':<22} {'frames':>6} {'samples':>7} {'complete':>8} {'skipped':>7}")
    for scene in scenes:
        samples, r = build_samples(scene, sc, pc, args.seed)
        report.merge(r)
        frames += scene.num_frames
        n += len(samples)
        c = sum(bool(s.targets.complete) for s in samples)
        complete += c
        totals["agents"].update(AgentClass(int(k)).name.lower() for k in scene.agent_cls)
        if samples:
            totals["map"].update(MapClass(int(k)).name.lower() for k in np.concatenate([s.targets.map_cls for s in samples]))
        totals["command"].update(Command(int(s.inputs.command)).name for s in samples)
        print(
            f"{scene.metadata.scene_id[:44]:<44} {scene.metadata.source[:22]:<22} {scene.num_frames:>6} "
            f"{len(samples):>7} {c:>8} {r.total:>7}"
        )
    print(
        f"\n{len(scenes)} scenes, {frames} frames, {n} samples: {complete} complete, {n - complete} with a partial future (kept, flagged)"
    )
    fmt = lambda cnt, order: ", ".join(f"{k} {cnt.get(k, 0)}" for k in order)  # noqa: E731
    print("agent tracks by class:  " + fmt(totals["agents"], [c.name.lower() for c in AgentClass]))
    print("map elements in ROI:    " + fmt(totals["map"], [c.name.lower() for c in MapClass]))
    print("commands:               " + fmt(totals["command"], [c.name for c in Command]))
    print(
        f"skipped samples:        {report.total}"
        + (" (" + ", ".join(f"{why}: {k}" for why, k in sorted(report.counts.items())) + ")" if report.total else "")
    )
    return 0


def cmd_render(args) -> int:
    sc, pc = _configs(args)
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--out: expected a .png file, got {args.out!r}")
    if args.index < 0:
        raise ConfigError(f"--index: expected >= 0, got {args.index}")
    seen = 0
    for scene in load_scenes(args.spec):
        samples, _ = build_samples(scene, sc, pc, args.seed)
        if args.index < seen + len(samples):
            sample = samples[args.index - seen]
            break
        seen += len(samples)
    else:
        raise DataError(args.spec, "--index", f"a sample index below {seen}", args.index)
    from ..viz import sample_figure

    fig = sample_figure(sample, pc)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out} ({sample.meta.sample_id})")
    return 0
