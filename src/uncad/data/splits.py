"""Named data sources: one string ("spec") names a list of scenes, and the samples cut from them.

Specs:
    real-train, real-val     the project's shipped real logs, split by whole logs (docs/data.md)
    real-all                 both
    procedural:N:SEED        N procedural scenes, deterministic per SEED (e.g. procedural:200:0)
    procedural-sharp:N:SEED  N procedural scenes that are all sharp curves (radius 8-30 m)
    views:SPEC               every tracked vehicle of SPEC's scenes as the ego (:mod:`.views`),
                             e.g. views:real-train; the recording ego's own samples are not in it
    recover:SPEC             SPEC's scenes with the ego displaced sideways and driving back to its
                             logged path (:mod:`.recovery`), e.g. recover:views:real-train
    PATH                     a raw log (AV2 log folder, ScenarioNet .pkl), a project-format
                             scene (.json/.npz), or a folder holding any number of those
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..errors import ConfigError, DataError
from ..scene import Scene
from ..sim.perception import PerceptionConfig
from . import procedural
from .base import discover, importer_for, load_scene
from .cache import cache_key, read_cache, write_cache
from .real import REAL_SPECS
from .real import load_split as load_real_split
from .samples import SampleConfig, SkipReport, build_samples
from .recovery import recovery_views
from .views import vehicle_views

SPEC_HELP = "real-train | real-val | real-all | procedural:N:SEED | procedural-sharp:N:SEED | views:SPEC | recover:SPEC | a path to logs"


def _procedural(spec: str) -> list[Scene]:
    kind, _, rest = spec.partition(":")
    try:
        n_text, seed_text = rest.split(":")
        n, seed = int(n_text), int(seed_text)
    except ValueError:
        raise ConfigError(f"data spec {spec!r}: expected {kind}:N:SEED with integers N >= 1 and SEED") from None
    if n < 1:
        raise ConfigError(f"data spec {spec!r}: expected N >= 1 scenes, got {n}")
    config = procedural.ProceduralConfig()
    if kind == "procedural-sharp":
        # Only curves, always drawn from the sharp radius range.
        config = dataclasses.replace(config, layout_probs=(0.0, 1.0, 0.0, 0.0), sharp_curve_prob=1.0)
    return procedural.generate_scenes(n, seed, config)


def load_scenes(spec: str) -> list[Scene]:
    """The scenes named by ``spec`` (see the module docstring), in a deterministic order."""
    spec = str(spec)
    if spec.startswith("views:"):
        inner = spec[len("views:") :]
        if not inner or inner.startswith("views:"):
            raise ConfigError(f"data spec {spec!r}: expected views:SPEC with SPEC one of {SPEC_HELP.replace(' | views:SPEC', '')}")
        return [v for scene in load_scenes(inner) for v in vehicle_views(scene)]
    if spec.startswith("recover:"):
        inner = spec[len("recover:") :]
        if not inner or inner.startswith("recover:"):
            raise ConfigError(f"data spec {spec!r}: expected recover:SPEC with SPEC one of {SPEC_HELP.replace(' | recover:SPEC', '')}")
        return [v for scene in load_scenes(inner) for v in recovery_views(scene)]
    if spec in REAL_SPECS:
        if spec == "real-all":
            return load_real_split("real-train") + load_real_split("real-val")
        return load_real_split(spec)
    if spec.split(":")[0] in ("procedural", "procedural-sharp"):
        return _procedural(spec)
    path = Path(spec)
    if not path.exists():
        raise DataError(spec, "data spec", f"{SPEC_HELP} (no such file or folder)")
    try:
        importer = importer_for(path)  # the path is one log (an AV2 log is a folder too)
    except DataError:
        if not path.is_dir():
            raise
        importer = None
    if importer is not None:
        return [importer.load(path)]
    logs = discover(path)
    if not logs:
        raise DataError(spec, "data spec", "a folder containing AV2 logs, ScenarioNet .pkl files or project scenes", "none found")
    return [load_scene(p) for p in logs]


EVALUATION_SPECS = ("real-val", "real-all")  # specs that hold the validation logs


def check_training_spec(spec: str, key: str = "--data") -> None:
    """ConfigError unless ``spec`` is training data: a post-hoc fit (``uncad calibrate``, ``uncad
    refit-motion``) on the split a model is evaluated on would be tuning on the test set.
    ``views:`` / ``recover:`` of a split stay in that split."""
    base = spec
    while base.startswith(("views:", "recover:")):
        base = base.split(":", 1)[1]
    if base in EVALUATION_SPECS:
        raise ConfigError(f"{key}: expected training data (e.g. real-train), got the evaluation split {spec!r}")


def load_samples(
    spec: str,
    sample_config: SampleConfig = SampleConfig(),
    perception_config: PerceptionConfig = PerceptionConfig(),
    seed: int = 0,
    cache_dir: str | Path | None = None,
) -> tuple[list, SkipReport]:
    """Samples of every scene named by ``spec`` and the merged :class:`SkipReport`.

    With ``cache_dir`` the built samples are read from (or written to) the on-disk cache of
    :mod:`uncad.data.dataset`, keyed by the spec, both configs, the seed and the code version.
    """
    if cache_dir is not None:
        return cached_samples(spec, sample_config, perception_config, seed, cache_dir)
    samples: list = []
    report = SkipReport()
    for scene in load_scenes(spec):
        s, r = build_samples(scene, sample_config, perception_config, seed)
        samples.extend(s)
        report.merge(r)
    return samples, report


def cached_samples(
    spec: str,
    sample_config: SampleConfig = SampleConfig(),
    perception_config: PerceptionConfig = PerceptionConfig(),
    seed: int = 0,
    cache_dir: str | Path = ".uncad_cache",
) -> tuple[list, SkipReport]:
    """The samples of ``spec``, read from the cache under ``cache_dir`` or built and cached there."""
    folder = Path(cache_dir) / cache_key(spec, sample_config, perception_config, seed)
    try:
        return read_cache(folder)
    except DataError:
        pass  # absent, partial or stale: rebuild
    samples, report = load_samples(spec, sample_config, perception_config, seed)
    info = {
        "spec": str(spec),
        "seed": int(seed),
        "sample_config": sample_config.to_dict(),
        "perception_config": perception_config.to_dict(),
    }
    write_cache(folder, samples, report, info)
    return samples, report


__all__ = ["load_scenes", "load_samples", "cached_samples", "check_training_spec", "EVALUATION_SPECS", "REAL_SPECS", "SPEC_HELP"]
