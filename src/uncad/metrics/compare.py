"""Paired comparison of two planners on the same samples: per-sample stp3 Avg values and a
block (cluster) bootstrap of their difference.

Seed tables (mean ± half-range) overlap when the seed spread is larger than the effect, yet both
planners are scored on the *same* samples, so the per-sample difference removes the variation
that the samples share. Consecutive frames of one log are strongly correlated, so the bootstrap
resamples segments of ``block`` consecutive frames (a moving-block / cluster bootstrap), not
single samples: a per-sample bootstrap would treat ~10 near-copies as 10 independent draws and
overstate the confidence.

* :func:`per_sample_stp3_avg`: the value each sample contributes to the ``stp3`` Avg column of
  :func:`~uncad.metrics.results.aggregate` (``values[mask].mean()`` is that column);
* :func:`segment_ids`: block id per ``"<log>:<frame>"`` sample id;
* :func:`log_time_segment_ids`: block id per (log, time window), for samples of many egos in one
  log (``views:`` specs): simultaneous views of one street share a block;
* :func:`paired_bootstrap`: mean difference (other − base), its 95 % percentile interval and the
  bootstrap shares of negative / positive differences;
* :func:`paired_table`: Markdown rows (family, metric);
* :func:`paired_closed_loop`: two closed-loop reports paired rollout by rollout (same starts),
  blocked by log.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import ContractError
from .registry import get_metric
from .results import MetricResult, ProtocolConfig

# Metric -> (column label, display scale) of the paired table (the paper's Table 1 columns), from
# the registry's labels.
PAIRED_METRICS = {m: get_metric(m).column for m in ("l2", "collision_grid", "dacr")}


def per_sample_stp3_avg(result: MetricResult, config: ProtocolConfig = ProtocolConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample value of the ``stp3`` Avg column and the mask of samples ``stp3`` scores.

    Avg is the mean of the columns "mean over steps 1..h" for h in ``config.horizon_steps``; each
    column is a mean over the kept samples of equally many steps, so Avg is the mean over kept
    samples of ``mean_h(mean(value[i, :h]))``. Kept = sample_valid, complete and every step up to
    the longest horizon valid (as :func:`~uncad.metrics.results.aggregate`). Values of samples
    outside the mask are NaN."""
    steps = config.horizon_steps
    n, t = result.value.shape
    if max(steps) > t:
        raise ContractError(f"per_sample_stp3_avg[{result.name}]: horizon steps {steps} exceed the {t} future steps of the result")
    mask = result.sample_valid & result.complete & result.valid[:, : max(steps)].all(axis=1)
    v = np.asarray(result.value, np.float64)
    per = np.mean([v[:, :h].mean(axis=1) for h in steps], axis=0) if n else np.zeros(0)
    return np.where(mask, per, np.nan), mask


INCOMPLETE = "incomplete future (stp3 skips it)"


def excluded_samples(
    result: MetricResult, unscorable: str = "the metric cannot score it", config: ProtocolConfig = ProtocolConfig()
) -> dict[str, int]:
    """How many samples :func:`per_sample_stp3_avg` leaves out of ``result``, by reason:
    ``unscorable`` (``sample_valid`` False, e.g. no drivable polygon for DACR) and
    :data:`INCOMPLETE`; reasons with no sample are left out."""
    unscored = ~result.sample_valid
    incomplete = result.sample_valid & ~(result.complete & result.valid[:, : max(config.horizon_steps)].all(axis=1))
    return {k: int(v.sum()) for k, v in ((unscorable, unscored), (INCOMPLETE, incomplete)) if v.any()}


def segment_ids(sample_ids: Sequence[str], block: int) -> np.ndarray:
    """Block id per sample: samples ``"<log_or_scene>:<frame>"`` grouped by log (logs numbered
    in order of first appearance), ordered by frame, each log cut into consecutive runs of
    ``block`` samples (the last run of a log may be shorter; blocks never span two logs). The
    returned ``[N]`` int array follows the input order."""
    if int(block) != block or block < 1:
        raise ContractError(f"segment_ids: block: expected a positive integer, got {block!r}")
    logs: dict[str, list[tuple[int, int]]] = {}
    for i, sid in enumerate(sample_ids):
        log, sep, frame = str(sid).rpartition(":")
        if not sep or not log:
            raise ContractError(f"segment_ids: sample id {sid!r}: expected '<log>:<frame>'")
        try:
            f = int(frame)
        except ValueError:
            raise ContractError(f"segment_ids: sample id {sid!r}: expected an integer frame after the last ':'") from None
        logs.setdefault(log, []).append((f, i))
    out = np.empty(len(sample_ids), np.int64)
    next_id = 0
    for members in logs.values():
        members.sort()  # by frame, then input position (stable for duplicates)
        for j, (_, i) in enumerate(members):
            out[i] = next_id + j // block
        next_id += (len(members) + block - 1) // block
    return out


def log_time_segment_ids(scene_ids: Sequence[str], timestamps: Sequence[float], seconds: float) -> np.ndarray:
    """Block id per sample: one block per (log, window of ``seconds`` of log time). A scene id's
    log is the part before ``~`` (a vehicle view, :mod:`uncad.data.views`, is named
    ``"<scene_id>~<agent_id>"``), so every vehicle seen in one window of a log falls in one
    block: those views share the street, the traffic and the moment, and a bootstrap must not
    draw them as independent. Windows are ``floor(timestamp / seconds)``; ids are numbered by
    sorted (log, window). ``[N]`` int array in input order."""
    if not (isinstance(seconds, (int, float)) and np.isfinite(seconds) and seconds > 0):
        raise ContractError(f"log_time_segment_ids: seconds: expected a finite number > 0, got {seconds!r}")
    t = np.asarray(timestamps, np.float64)
    if t.shape != (len(scene_ids),) or not np.isfinite(t).all():
        raise ContractError(f"log_time_segment_ids: expected {len(scene_ids)} finite timestamps, got shape {t.shape}")
    if not len(t):
        return np.zeros(0, np.int64)
    _, log = np.unique(np.array([str(s).split("~")[0] for s in scene_ids]), return_inverse=True)
    window = np.floor(t / seconds).astype(np.int64)
    _, inv = np.unique(np.stack([log.reshape(-1), window], 1), axis=0, return_inverse=True)
    return inv.reshape(-1).astype(np.int64)


VIEW_WINDOW_SECONDS = 5.0


def bootstrap_blocks(metas: Sequence, block: int, seconds: float = VIEW_WINDOW_SECONDS) -> tuple[np.ndarray, str]:
    """Block id per sample for a paired bootstrap, and a phrase saying what a block is.

    ``metas``: the samples' :class:`uncad.scene.SampleMeta`. Ego samples of logs are cut into runs
    of ``block`` consecutive samples per log (:func:`segment_ids`). As soon as one sample is a
    vehicle view (scene id ``"<scene>~<agent>"``, :mod:`uncad.data.views`), every sample is
    blocked by (log, ``seconds`` window of log time) instead (:func:`log_time_segment_ids`):
    the vehicles of one street at one moment are one draw, not many."""
    scene_ids = [m.scene_id for m in metas]
    if any("~" in str(s) for s in scene_ids):
        ids = log_time_segment_ids(scene_ids, [m.timestamp for m in metas], seconds)
        return ids, f"blocks of one log x {seconds:g} s window (every vehicle or recovery view in it)"
    return segment_ids([m.sample_id for m in metas], block), f"{block}-sample segments of consecutive frames within a log"


def _as_seeds(name: str, a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[0] == 0:
        raise ContractError(f"paired_bootstrap: {name}: expected [S, N] per-seed per-sample values, got shape {a.shape}")
    return a


def paired_bootstrap(base: np.ndarray, other: np.ndarray, mask: np.ndarray, blocks: np.ndarray, n_boot: int = 10000, seed: int = 0) -> dict:
    """Paired block bootstrap of ``mean(other) − mean(base)`` over the samples in ``mask``.

    ``base`` ``[S1, N]`` and ``other`` ``[S2, N]`` are per-seed per-sample values (a ``[N]`` array is
    one seed); each model is first averaged over its seeds. ``mask`` ``[N]`` marks samples both
    score; ``blocks`` ``[N]`` their block ids (:func:`segment_ids`). Each draw resamples the k
    blocks holding a scored sample with replacement and takes the ratio of resampled sums
    (a weighted mean, as the full-sample mean). Returns base / other means, diff, the 95 %
    percentile interval ``ci95``, ``p_lower`` / ``p_higher`` (share of draws with diff < 0 / > 0),
    ``num_samples``, ``num_blocks``, ``n_boot`` and ``relative`` (diff / base; None if base is 0).
    Deterministic for a given ``seed``."""
    b, o = _as_seeds("base", base), _as_seeds("other", other)
    mask = np.asarray(mask)
    blocks = np.asarray(blocks)
    n = b.shape[1]
    if o.shape[1] != n or mask.shape != (n,) or blocks.shape != (n,):
        raise ContractError(
            f"paired_bootstrap: expected base [S, N], other [S, N], mask [N], blocks [N] with one N, got base {b.shape}, "
            f"other {o.shape}, mask {mask.shape}, blocks {blocks.shape}"
        )
    if mask.dtype != bool:
        raise ContractError(f"paired_bootstrap: mask: expected a bool array, got dtype {mask.dtype}")
    if int(n_boot) != n_boot or n_boot < 1:
        raise ContractError(f"paired_bootstrap: n_boot: expected a positive integer, got {n_boot!r}")
    if not mask.any():
        raise ContractError("paired_bootstrap: mask: expected at least one sample scored by both models, got none")
    mb, mo = b[:, mask].mean(axis=0), o[:, mask].mean(axis=0)
    if not (np.isfinite(mb).all() and np.isfinite(mo).all()):
        raise ContractError("paired_bootstrap: expected finite values on every masked sample, got NaN/inf")
    _, inv = np.unique(blocks[mask], return_inverse=True)
    k = int(inv.max()) + 1
    count = np.bincount(inv, minlength=k).astype(np.float64)
    sum_d = np.bincount(inv, weights=mo - mb, minlength=k)
    n_boot = int(n_boot)
    draws = np.random.default_rng(seed).integers(0, k, size=(n_boot, k))
    # times[r, j]: how often draw r picked block j (one bincount over row-offset indices).
    times = np.bincount((draws + k * np.arange(n_boot)[:, None]).ravel(), minlength=n_boot * k).reshape(n_boot, k).astype(np.float64)
    boot = (times @ sum_d) / (times @ count)
    base_mean, other_mean = float(mb.mean()), float(mo.mean())
    diff = float((mo - mb).mean())
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {
        "base": base_mean,
        "other": other_mean,
        "diff": diff,
        "ci95": [float(lo), float(hi)],
        "p_lower": float((boot < 0).mean()),
        "p_higher": float((boot > 0).mean()),
        "num_samples": int(mask.sum()),
        "num_blocks": k,
        "n_boot": n_boot,
        "relative": None if base_mean == 0 else diff / base_mean,
    }


def paired_table(rows: list[dict], block: int | None = None, n_boot: int | None = None, blocks_note: str | None = None) -> str:
    """Markdown: one row per (family, metric) of :func:`paired_bootstrap` results. Each row dict
    holds ``family``, ``metric`` (a key of :data:`PAIRED_METRICS`) and the bootstrap result keys;
    a row with ``left_out`` (no sample both models score) is named below the table with its
    reason instead, and ``excluded`` (reason -> samples) says which samples a row lost and why.
    Rates are shown in %; a note says how the interval was drawn (``blocks_note`` what one
    bootstrap block is, e.g. from :func:`bootstrap_blocks`; default ``block``-sample segments)."""
    dropped = [r for r in rows if r.get("left_out")]
    rows = [r for r in rows if not r.get("left_out")]
    lines = ["| Family | Metric | baseline | UncAD | difference | 95 % CI | P(UncAD lower) |", "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        label, scale = PAIRED_METRICS[r["metric"]]
        lo, hi = r["ci95"]
        lines.append(
            f"| {r['family']} | {label} | {r['base'] * scale:.2f} | {r['other'] * scale:.2f} | {r['diff'] * scale:+.2f} | "
            f"[{lo * scale:+.2f}, {hi * scale:+.2f}] | {r['p_lower']:.3f} |"
        )
    if rows:
        seg = blocks_note or (
            f"{block}-sample segments of consecutive frames within a log" if block else "segments of consecutive frames within a log"
        )
        boots = f"{n_boot} " if n_boot else ""
        counts = sorted({(r["num_samples"], r["num_blocks"]) for r in rows})
        lines += [
            "",
            f"Paired over the samples both models score (stp3 Avg; each model averaged over its seeds first); 95 % CI = "
            f"percentile interval of {boots}bootstrap draws of {seg}; P(UncAD lower) = share "
            f"of draws with difference < 0 (lower is better for DE, CR, DACR); samples/segments: "
            + ", ".join(f"{n}/{k}" for n, k in counts)
            + ".",
        ]
    excluded = {}
    for r in rows:  # one line per (metric, reasons): the samples a row lost
        if r.get("excluded"):
            key = (PAIRED_METRICS[r["metric"]][0], tuple(sorted(r["excluded"].items())))
            excluded.setdefault(key, []).append(r["family"])
    for (label, reasons), families in excluded.items():
        lines.append(f"{label} ({', '.join(families)}): left out " + ", ".join(f"{n} samples ({why})" for why, n in reasons) + ".")
    for r in dropped:
        lines.append(f"Not in the table: {r['family']} {PAIRED_METRICS[r['metric']][0]}, {r['left_out']}.")
    return "\n".join(lines)


# Closed-loop columns paired by default: the score (higher is better), off-road seconds and at-fault collisions (lower).
CLOSED_LOOP_PAIRED = ("score", "offroad_seconds", "at_fault_collisions")


def paired_closed_loop(
    base: dict,
    other: dict,
    metrics: Sequence[str] = CLOSED_LOOP_PAIRED,
    n_boot: int = 10000,
    seed: int = 0,
    block_seconds: float | None = None,
) -> dict:
    """``other − base`` of two ``uncad closed-loop`` reports (``report.json`` dicts), paired
    rollout by rollout: a row's name is its ``rollout`` (a perturbed start,
    :class:`uncad.sim.perturb.RolloutStart`) or else its ``scene_id``. Both reports must hold the
    same rollouts of the same benchmark (``data``, ``benchmark`` spec, ``perception`` preset,
    perception ``seed``, ``reactive`` agents, each rollout's ``seconds``); a
    rollout either one cannot score (a NaN, e.g. DAC without a map) is left out of that metric.

    The interval is :func:`paired_bootstrap` with one block per log (the row's ``log``: real-train
    cuts scene-0103 into three scenes of one log; without it, the scene id before ``~``): the
    perturbed starts of one log share its street and traffic, so they are not independent draws.
    ``block_seconds`` blocks by (log, window of that many seconds of start time) instead
    (:func:`log_time_segment_ids`). Returns ``{"metrics": {column: bootstrap result},
    "rollouts", "logs", "blocks"}``."""

    def setting(report: dict, key: str):
        if key == "benchmark":
            return (report.get("benchmark") or {}).get("spec")
        if key in ("seed", "reactive"):
            return (report.get("config") or {}).get(key)
        return report.get(key)

    for key in ("data", "benchmark", "perception", "seed", "reactive"):
        if setting(base, key) != setting(other, key):
            raise ContractError(
                f"paired_closed_loop: {key}: expected the same in both reports, got {setting(base, key)!r} and {setting(other, key)!r}"
            )

    def rows(report: dict, which: str) -> dict:
        out = {}
        for r in report.get("scenes", []):
            name = r.get("rollout", r["scene_id"])
            if name in out:
                raise ContractError(f"paired_closed_loop: {which} report: rollout {name!r} appears twice")
            out[name] = r
        if not out:
            raise ContractError(f"paired_closed_loop: {which} report: expected rollout rows under 'scenes', got none")
        return out

    a, b = rows(base, "base"), rows(other, "other")
    if set(a) != set(b):
        only = sorted(set(a) ^ set(b))
        raise ContractError(
            f"paired_closed_loop: expected the same rollouts in both reports, got {len(only)} in one only (e.g. {only[0]!r})"
        )
    names = sorted(a)
    for n in names:
        if abs(float(a[n]["seconds"]) - float(b[n]["seconds"])) > 1e-6:
            raise ContractError(
                f"paired_closed_loop: rollout {n!r}: expected the same simulated seconds, got {a[n]['seconds']} and {b[n]['seconds']}"
            )
    scene_ids = [a[n]["scene_id"] for n in names]
    logs = [str(a[n].get("log") or s.split("~")[0]) for n, s in zip(names, scene_ids)]  # older reports: no "log"
    if block_seconds is None:
        _, blocks = np.unique(logs, return_inverse=True)
        blocks = blocks.reshape(-1)
    else:
        blocks = log_time_segment_ids(logs, [float(a[n].get("start_s", 0.0)) for n in names], block_seconds)
    out = {}
    for m in metrics:
        if m not in a[names[0]]:
            raise ContractError(f"paired_closed_loop: metric {m!r}: not a column of the reports")
        va = np.array([np.nan if a[n][m] is None else a[n][m] for n in names], np.float64)
        vb = np.array([np.nan if b[n][m] is None else b[n][m] for n in names], np.float64)
        mask = np.isfinite(va) & np.isfinite(vb)
        out[m] = paired_bootstrap(va, vb, mask, blocks, n_boot=n_boot, seed=seed) if mask.any() else {"left_out": "no rollout both score"}
    return {
        "metrics": out,
        "rollouts": len(names),
        "logs": len(set(logs)),
        "blocks": int(len(set(blocks.tolist()))),
    }


__all__ = [
    "PAIRED_METRICS",
    "CLOSED_LOOP_PAIRED",
    "paired_closed_loop",
    "INCOMPLETE",
    "excluded_samples",
    "per_sample_stp3_avg",
    "segment_ids",
    "log_time_segment_ids",
    "paired_bootstrap",
    "paired_table",
]
