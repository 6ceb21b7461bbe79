"""Power of the paired UncAD − baseline comparison (issue 13, item 1; docs/power_analysis.md).

What it takes for the demo's paired block bootstrap (``uncad.metrics.compare.paired_bootstrap``,
segments of ``--block`` consecutive samples of one log) to resolve a given CR / DACR
difference, measured on the shipped checkpoints (vad_base vs vad_uncad, sparsedrive_base vs
sparsedrive_uncad).

1. ``measure``: each checkpoint on each data spec; the per-sample stp3 Avg values of DE, CR
   (grid) and DACR are cached as ``<cache>/<spec>/<checkpoint>.npz`` (a rerun reads them).
2. Per (spec, family, metric): the paired differences, the bootstrap interval, and the
   cluster (segment) standard error ``se = sqrt(k/(k-1) * sum_j r_j^2) / N`` with
   ``r_j = sum of d over segment j − mean(d) · n_j``. The between-segment SD of a segment's mean
   difference is ``sd_seg = se · sqrt(k)``, so a set of k' similar segments has
   ``half-width(k') = 1.96 · sd_seg / sqrt(k')``. From it: the segments (and samples, at the
   set's samples per segment) for the 95 % interval's half-width to equal the target effect
   (an effect of that size then excludes 0 about half the time), and for 80 % power
   (``(1.96 + 0.84) · sd_seg / sqrt(k')`` = effect); and the effects the current set resolves.
3. ``verify``: subsample k' segments (without replacement, ``--draws`` times), run the bootstrap
   on each subset, and compare its half-width with ``1.96 · sd_seg / sqrt(k')``; and extrapolate
   from each subset to the full set (``hw_sub · sqrt(k'/k)``) against the full set's own interval.

Segments: for the ego's own samples (real-val, procedural sets) the demo's
:func:`~uncad.metrics.compare.segment_ids`. For ``views:`` specs, whose samples are other
vehicles of the same logs at the same times, a segment is one log's ``--block`` · 0.5 s time
window holding every vehicle seen in it (``log_time_segment_ids``); cutting per vehicle would
treat simultaneous views of one street as independent. Both are reported for views.

    python scripts/power_analysis.py --data real-val views:real-val procedural-sharp:12:4242 \\
        --cache /tmp/power --out /tmp/power/power.json

Prints Markdown tables. CPU: about 1-2 minutes per checkpoint on real-val, ~10x that on
views:real-val (``--limit`` thins a spec, evenly spaced).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from uncad.scoring import load_data_for, load_planner, predict
from uncad.metrics.compare import log_time_segment_ids, paired_bootstrap, per_sample_stp3_avg, segment_ids
from uncad.metrics.planning import PlanningMetricConfig, PlanningTargets
from uncad.metrics.report import planning_results

PAIRS = {
    "vad": ("checkpoints/vad_base", "checkpoints/vad_uncad"),
    "sparsedrive": ("checkpoints/sparsedrive_base", "checkpoints/sparsedrive_uncad"),
}
METRICS = {"collision_grid": ("CR", 100.0), "dacr": ("DACR", 100.0), "l2": ("DE", 1.0)}
TARGETS = {"collision_grid": 0.01, "dacr": 0.005, "l2": 0.05}  # CR 1 point, DACR 0.5 point, DE 0.05 m
# The paper's relative effects (VAD: CR −26 %, DACR −42 %): the absolute effect they mean on a set
# is this share of the baseline's rate there.
PAPER_RELATIVE = {"collision_grid": 0.26, "dacr": 0.42}
Z95, Z80 = 1.959964, 0.841621
SAMPLE_SECONDS = 0.5  # the sample builder's default stride: one sample per 0.5 s of log


def measure(spec: str, checkpoint: str, cache: Path, limit: int, samples_cache: dict) -> dict:
    """Per-sample stp3 Avg values ``{metric: values [N]}``, ``mask``, ``ids``, ``scene``, ``time``."""
    path = cache / spec.replace(":", "_").replace("/", "_") / (Path(checkpoint).name + ".npz")
    if path.exists():
        z = np.load(path, allow_pickle=False)
        return {k: z[k] for k in z.files}
    if spec not in samples_cache:
        samples_cache[spec] = load_data_for([checkpoint], spec, limit=limit)
    samples = samples_cache[spec]
    t0 = time.perf_counter()
    planner, _ = load_planner(checkpoint)
    pred = predict(planner, samples, 16)
    ids = [s.meta.sample_id for s in samples]
    res = planning_results(pred.traj, PlanningTargets.from_targets([s.targets for s in samples], ids), PlanningMetricConfig())
    out: dict = {
        "ids": np.array(ids),
        "scene": np.array([s.meta.scene_id for s in samples]),
        "time": np.array([s.meta.timestamp for s in samples], np.float64),
    }
    mask = np.ones(len(samples), bool)
    for metric in METRICS:
        v, m = per_sample_stp3_avg(res[metric])
        out[metric], mask = np.where(m, v, 0.0), mask & m
    out["mask"] = mask
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **out)
    print(f"  {spec} {checkpoint}: {len(samples)} samples, {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def cluster_stats(d: np.ndarray, blocks: np.ndarray) -> dict:
    """Mean difference, cluster standard error and between-segment SD of paired differences ``d``."""
    _, inv = np.unique(blocks, return_inverse=True)
    k, n = int(inv.max()) + 1, len(d)
    cnt = np.bincount(inv, minlength=k).astype(np.float64)
    s = np.bincount(inv, weights=d, minlength=k)
    mean = float(d.mean())
    r = s - mean * cnt
    se = float(np.sqrt(k / (k - 1) * np.sum(r**2)) / n) if k > 1 else float("nan")
    sd_iid = float(d.std(ddof=1)) if n > 1 else float("nan")
    return {
        "n": n,
        "k": k,
        "per_segment": n / k,
        "mean": mean,
        "se": se,
        "sd_seg": se * np.sqrt(k),
        "sd_sample": sd_iid,
        "design_effect": (se**2) / (sd_iid**2 / n) if sd_iid > 0 else None,
        "events_base_or_uncad": None,
    }


def analyse(base: dict, unc: dict, metric: str, blocks: np.ndarray, n_boot: int) -> dict:
    mask = base["mask"] & unc["mask"]
    d = (unc[metric] - base[metric])[mask]
    st = cluster_stats(d, blocks[mask])
    st["events_base_or_uncad"] = int(((base[metric][mask] > 0) | (unc[metric][mask] > 0)).sum())
    boot = paired_bootstrap(base[metric], unc[metric], mask, blocks, n_boot=n_boot)
    lo, hi = boot["ci95"]
    st.update(ci95=[lo, hi], hw_boot=(hi - lo) / 2, hw_analytic=Z95 * st["se"], base=boot["base"], uncad=boot["other"])
    rel = PAPER_RELATIVE.get(metric)
    paper = rel * boot["base"] if rel is not None else None
    st["paper_effect"] = paper
    st["segments_hw_eq_paper"] = (Z95 * st["sd_seg"] / paper) ** 2 if paper and st["sd_seg"] > 0 else None
    target = TARGETS[metric]
    if st["sd_seg"] > 0:
        k50 = (Z95 * st["sd_seg"] / target) ** 2
        k80 = ((Z95 + Z80) * st["sd_seg"] / target) ** 2
        st.update(
            target=target,
            segments_hw_eq_target=k50,
            samples_hw_eq_target=k50 * st["per_segment"],
            segments_80_power=k80,
            samples_80_power=k80 * st["per_segment"],
            resolvable_now=Z95 * st["se"],
            resolvable_now_80_power=(Z95 + Z80) * st["se"],
        )
    else:
        st.update(
            target=target,
            segments_hw_eq_target=None,
            samples_hw_eq_target=None,
            segments_80_power=None,
            samples_80_power=None,
            resolvable_now=None,
            resolvable_now_80_power=None,
        )
    return st


def verify(base: dict, unc: dict, metric: str, blocks: np.ndarray, draws: int, n_boot: int, seed: int = 0) -> list[dict]:
    """Subsample k' segments: bootstrap half-width vs the 1/sqrt(k') prediction from the full set,
    and the extrapolation from each subset to the full set."""
    mask = base["mask"] & unc["mask"]
    full = analyse(base, unc, metric, blocks, n_boot)
    seg = np.unique(blocks[mask])
    k = len(seg)
    rng = np.random.default_rng(seed)
    # Subsets of at most half the set: larger ones share most of their segments with the full set.
    grid = sorted(
        {g for g in (3, 5, 10, 20, 40, 80, 160) if g <= k // 2} | ({k // 2} if k >= 6 else set()) | ({k - 1} if k < 20 else set())
    )
    rows = []
    for kk in grid:
        hws, extrap = [], []
        for r in range(draws):
            pick = rng.choice(seg, size=kk, replace=False)
            m = mask & np.isin(blocks, pick)
            b = paired_bootstrap(base[metric], unc[metric], m, blocks, n_boot=n_boot, seed=r)
            hw = (b["ci95"][1] - b["ci95"][0]) / 2
            hws.append(hw)
            extrap.append(hw * np.sqrt(kk / k))
        rows.append(
            {
                "k": kk,
                "hw_mean": float(np.mean(hws)),
                "hw_predicted": Z95 * full["sd_seg"] / np.sqrt(kk),
                "extrap_full_median": float(np.median(extrap)),
                "extrap_full_q10": float(np.quantile(extrap, 0.1)),
                "extrap_full_q90": float(np.quantile(extrap, 0.9)),
                "hw_full": full["hw_boot"],
                "k_full": k,
            }
        )
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", nargs="+", default=["real-val", "views:real-val", "procedural-sharp:12:4242"])
    p.add_argument("--limit", type=int, default=0, help="evenly spaced samples per spec (0 = all)")
    p.add_argument("--block", type=int, default=10)
    p.add_argument("--boot", type=int, default=10000)
    p.add_argument("--draws", type=int, default=100, help="subsets per k' in the verification")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cache", type=Path, default=Path("/tmp/uncad_power"))
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    report: dict = {"block": a.block, "targets": TARGETS, "specs": {}}
    samples_cache: dict = {}
    for spec in a.data:
        per = {ck: measure(spec, ck, a.cache, a.limit, samples_cache) for pair in PAIRS.values() for ck in pair}
        samples_cache.pop(spec, None)
        any_ = next(iter(per.values()))
        schemes = {"segments": segment_ids(list(any_["ids"]), a.block)}
        if spec.startswith("views:"):
            schemes = {
                "log-time segments": log_time_segment_ids(list(any_["scene"]), any_["time"], a.block * SAMPLE_SECONDS),
                "per-vehicle segments": schemes["segments"],
            }
        rep = report["specs"][spec] = {"num_samples": int(len(any_["ids"])), "schemes": {}}
        for scheme, blocks in schemes.items():
            rows = rep["schemes"][scheme] = {}
            for fam, (b, u) in PAIRS.items():
                for metric in METRICS:
                    rows[f"{fam}/{metric}"] = analyse(per[b], per[u], metric, blocks, a.boot)
            if scheme != "per-vehicle segments":
                rep.setdefault("verify", {})
                for fam, (b, u) in PAIRS.items():
                    if rows[f"{fam}/collision_grid"]["sd_seg"] > 0:
                        rep["verify"][f"{fam}/collision_grid"] = verify(per[b], per[u], "collision_grid", blocks, a.draws, 2000)
                    if rows[f"{fam}/dacr"]["sd_seg"] > 0:
                        rep["verify"][f"{fam}/dacr"] = verify(per[b], per[u], "dacr", blocks, a.draws, 2000)
    print(markdown(report))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1, default=float))


def _f(v, scale=1.0, fmt="{:.2f}"):
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v * scale)


def markdown(report: dict) -> str:
    out = []
    for spec, rep in report["specs"].items():
        for scheme, rows in rep["schemes"].items():
            out += [
                f"### {spec} ({rep['num_samples']} samples; {scheme})",
                "",
                "| pair | metric | scored / segments | samples with an event | baseline / UncAD | diff | 95 % CI (bootstrap) "
                "| half-width: bootstrap / 1.96·se | SD per sample | SD of a segment mean | design effect "
                "| resolvable now (hw) / at 80 % power | target | segments (samples) for hw = target | for 80 % power "
                "| paper's relative effect here | segments for hw = it |",
                "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
            ]
            for key, r in rows.items():
                fam, metric = key.split("/")
                lab, sc = METRICS[metric]
                unit = " m" if metric == "l2" else " pt"

                def seg(k, s):
                    return "–" if k is None else f"{np.ceil(k):.0f} ({np.ceil(s):.0f})"

                paper = "–" if r.get("paper_effect") is None else f"{_f(r['paper_effect'], sc)}{unit}"
                k_paper = "–" if r.get("segments_hw_eq_paper") is None else f"{np.ceil(r['segments_hw_eq_paper']):.0f}"
                out.append(
                    f"| {fam} | {lab} | {r['n']} / {r['k']} | {r['events_base_or_uncad']} | {_f(r['base'], sc)} / {_f(r['uncad'], sc)} | "
                    f"{_f(r['mean'], sc, '{:+.2f}')} | "
                    f"[{_f(r['ci95'][0], sc, '{:+.2f}')}, {_f(r['ci95'][1], sc, '{:+.2f}')}] | {_f(r['hw_boot'], sc)} / "
                    f"{_f(r['hw_analytic'], sc)} | {_f(r['sd_sample'], sc)} | {_f(r['sd_seg'], sc)} | "
                    f"{_f(r['design_effect'], 1.0, '{:.1f}')} | {_f(r['resolvable_now'], sc)} / {_f(r['resolvable_now_80_power'], sc)}"
                    f"{unit} | {_f(r['target'], sc)}{unit} | {seg(r['segments_hw_eq_target'], r['samples_hw_eq_target'] or 0)} | "
                    f"{seg(r['segments_80_power'], r['samples_80_power'] or 0)} | {paper} | {k_paper} |"
                )
            out.append("")
        for key, rows in rep.get("verify", {}).items():
            fam, metric = key.split("/")
            lab, sc = METRICS[metric]
            out += [
                f"#### {spec}, {fam} {lab}: subsampled segments (verification)",
                "",
                (
                    "| k' | mean bootstrap half-width | predicted 1.96·sd_seg/√k' | "
                    "extrapolated to the full set: median [10 %, 90 %] | full set's own |"
                ),
                "|---:|---:|---:|---:|---:|",
            ]
            for r in rows:
                out.append(
                    f"| {r['k']} | {_f(r['hw_mean'], sc)} | {_f(r['hw_predicted'], sc)} | {_f(r['extrap_full_median'], sc)} "
                    f"[{_f(r['extrap_full_q10'], sc)}, {_f(r['extrap_full_q90'], sc)}] | {_f(r['hw_full'], sc)} (k = {r['k_full']}) |"
                )
            out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    main()
