"""``uncad demo``: the main job. Baseline vs UncAD for both families on the shipped real data.

Fast path (no download, a few minutes on 2 cores): evaluate the shipped checkpoints
``checkpoints/{vad_base, vad_uncad, sparsedrive_base, sparsedrive_uncad}`` on ``real-val``,
print the paper's Table 1 layout (all / turning / straight), write Fig. 4-5 style BEV figures
and the reports into ``runs/demo/``.

Below the models, every table has the ego-status baselines of :mod:`uncad.baselines` as rows
(constant velocity and the shipped ego-status MLP ``checkpoints/ego_mlp``; ``--no-baselines``
leaves them out; ``summary.json`` key ``"baselines"``), and a perception table gives each
model's agent detection (recall / precision at 2 m, centre-distance mAP, :mod:`uncad.metrics.detection`)
and map mAP; a motion table gives the final error of each model's top-1 agent motion mode
beside the no-learning "every agent stands still" reference on the same agents, all and moving
ones (:mod:`uncad.metrics.motion`). The baselines have neither ("–" with the reason).

``--train`` first retrains those models from scratch with the committed ``configs/*.yaml``
(one run per model and seed, ``--seeds 0 1 2`` for mean ± spread), runs the recipe's
post-steps on real-train (:func:`finish_recipe`: ``uncad calibrate`` for MUE models, ``uncad
refit-motion`` for velocity heads) and evaluates what it trained instead of the shipped weights;
``--export DIR`` also writes the seed-0 weights as inference checkpoints (how ``checkpoints/``
was made).

Seed tables (mean ± half-range) cannot say whether a difference is real when the spreads
overlap, so the summary also holds a paired statistic per family (``summary.md`` section
"Paired difference", ``summary.json`` key ``"paired"``): on the samples both models score, the
per-sample stp3 Avg of DE, CR and DACR (each model averaged over its seeds), UncAD − baseline,
with a 95 % interval from a block bootstrap that resamples segments of ``--block`` consecutive
frames of a log (``--boot`` draws; consecutive frames are correlated, single samples are not
independent draws), see :mod:`uncad.metrics.compare`.

``--oracle`` (off by default) adds the analysis of :mod:`uncad.oracle`: each model's seed-0
candidates re-selected by UCAS with the ground-truth map and/or agents (``summary.md`` section
"Selection with ground-truth perception (analysis)", ``summary.json`` key ``"oracle"``); models
whose selection is off (the VAD baseline) are listed as not applicable. It is an upper bound
of the selection given perfect perception, never a model result.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from . import checkpoint as ck
from .batch import collate
from .config import load_config, repo_root
from .data.sources import add_perception_argument, evaluation_perception, load_data
from .metrics.compare import (
    PAIRED_METRICS,
    bootstrap_blocks,
    excluded_samples,
    paired_bootstrap,
    paired_table,
    per_sample_stp3_avg,
)
from .metrics.registry import get_metric
from .metrics.report import calibration_table, comparison_table, mean_spread, motion_table, perception_table
from .baselines import RASTER_READERS_LABEL, score_baselines, score_raster_readers
from .metrics.planning import PlanningTargets
from .oracle import check_scale, oracle_markdown, oracle_selection
from .outputs import finish_out, prepare_out, safe_filename
from .planner_output import planner_output
from .scoring import EvalConfig, checkpoint_states, load_planner, predict, score, write_report
from .selection import SelectionConfig, add_selection_arguments, apply_selection, selection_from_args, selection_label, selection_record

DEMO_MODELS = ("vad_base", "vad_uncad", "sparsedrive_base", "sparsedrive_uncad")
FAMILY_PAIRS = (("vad_base", "vad_uncad"), ("sparsedrive_base", "sparsedrive_uncad"))


def export_checkpoint(run_checkpoint: Path, dest: Path) -> Path:
    """Copy a training checkpoint's weights as an inference checkpoint (no optimizer state)."""
    model, state = load_planner(run_checkpoint)
    ident = ck.ModelIdentity(**state["model"])
    return ck.save_checkpoint(
        dest,
        model,
        ident,
        step=state["step"],
        epoch=state["epoch"],
        metrics=state["metrics"],
        config=state["config"],
        extra={"exported_from": str(run_checkpoint)},
    )


def train_models(names: Sequence[str], seeds: Sequence[int], out_dir: Path, configs: Path, threads: int = 0) -> dict[str, list[Path]]:
    """Train each ``configs/{name}.yaml`` once per seed (``threads`` > 0 replaces the config's
    CPU threads); the final checkpoint of each run."""
    from .train import TrainConfig, train

    runs: dict[str, list[Path]] = {}
    for name in names:
        for seed in seeds:
            cfg = load_config(configs / f"{name}.yaml", TrainConfig)
            cfg = replace(cfg, seed=seed, name=f"{name}_seed{seed}", out_dir=str(out_dir), threads=threads or cfg.threads)
            t0 = time.perf_counter()
            res = train(cfg, overwrite=True)  # demo --train trains afresh: a re-run replaces its runs
            print(f"trained {name} seed {seed}: {res.step} steps in {time.perf_counter() - t0:.0f} s")
            latest = ck.find_latest(res.run_dir)
            finish_recipe(latest)
            runs.setdefault(name, []).append(latest)
    return runs


def finish_recipe(checkpoint: Path, data: str = "real-train") -> list[str]:
    """The post-steps of the shipped recipe on a trained checkpoint, in place, both fitted on the
    training split: ``uncad calibrate`` for a MUE map head (the scale of b) and ``uncad
    refit-motion`` for a velocity head (the zero-offset motion mode and its scores). Returns what
    it ran."""
    from .calibrate import fit_checkpoint
    from .motion_refit import refit_checkpoint

    state = ck.read_state(checkpoint)
    model, _ = ck.load_registered_model(checkpoint)
    done = []
    if getattr(model.config, "mue", False):
        fit_checkpoint(checkpoint, data)
        done.append("calibrate")
    if getattr(model.config, "agent_velocity", False) and not state["model"]["overrides"].get("motion_zero_mode"):
        refit_checkpoint(checkpoint, data)
        done.append("refit-motion")
    if done:
        print(f"{checkpoint}: {' + '.join(done)} on {data}")
    return done


def find_checkpoints(roots: Sequence[Path], name: str) -> list[Path]:
    """Checkpoints of model ``name`` under ``roots``, one per seed: ``root/name`` (a shipped
    checkpoint or a run) and runs ``root/name_seed*`` that ``demo --train`` leaves."""
    found = []
    for root in roots:
        if (root / name).exists():
            found.append(ck.resolve(root / name))
        found += [ck.resolve(p) for p in sorted(root.glob(f"{name}_seed*")) if p.is_dir()]
    if not found:
        from .errors import CheckpointError

        raise CheckpointError(f"{', '.join(map(str, roots))}: no checkpoint of {name!r} (expected {name}/ or {name}_seed*/)")
    return found


def pick_figure_samples(preds: dict, samples: Sequence, count: int) -> list[int]:
    """Samples where the planners disagree most (UncAD's selection differs from its baseline's),
    turning samples first: the cases the paper's figures show."""
    disagree = np.zeros(len(samples))
    for base, unc in FAMILY_PAIRS:
        if base in preds and unc in preds:
            disagree += np.linalg.norm(preds[base].traj[:, -1] - preds[unc].traj[:, -1], axis=-1)
    turning = np.array([int(s.inputs.command) != 2 for s in samples])
    order = np.lexsort((-disagree, ~turning))  # turning first, then by disagreement
    turning_first = [int(i) for i in order if turning[i]][: max(1, count // 3)]
    rest = [int(i) for i in np.argsort(-disagree) if int(i) not in turning_first]
    return (turning_first + rest)[:count]


@torch.no_grad()
def write_figures(models: dict, samples: Sequence, indices: Sequence[int], out: Path) -> list[Path]:
    """One PNG per picked sample: every model's panel side by side (Fig. 4-5 style)."""
    from .viz_figures import comparison_figure

    chosen = [samples[i] for i in indices]
    inputs, _ = collate(chosen)
    per_model = {name: planner_output(model, inputs) for name, model in models.items()}
    paths = []
    for j, s in enumerate(chosen):
        panels = [(name, per_model[name].take([j])) for name in models]
        paths.append(comparison_figure(s, panels, out / safe_filename(f"fig_{j:02d}_{s.meta.sample_id}.png")))
    return paths


def paired_comparison(
    per_sample: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]],
    blocks: np.ndarray,
    block: int = 10,
    n_boot: int = 10000,
    seed: int = 0,
    excluded: dict[str, dict[str, int]] | None = None,
) -> list[dict]:
    """Paired block bootstrap (UncAD − baseline) per pair of :data:`FAMILY_PAIRS` present in
    ``per_sample`` (model -> metric -> one ``(values [N], mask [N])`` per seed) and metric of
    :data:`~uncad.metrics.compare.PAIRED_METRICS`. One dict per (family, metric); ``excluded``
    (metric -> reason -> samples, :func:`~uncad.metrics.compare.excluded_samples`) says why
    samples were not scored: each row carries it, and a (family, metric) without a commonly
    scored sample is a row with ``left_out`` (the reason) and no statistics. ``blocks [N]``: the
    bootstrap block of each sample (:func:`~uncad.metrics.compare.bootstrap_blocks`); ``block``
    the segment length recorded in each row."""
    rows = []
    for base, unc in FAMILY_PAIRS:
        if base not in per_sample or unc not in per_sample:
            continue
        for metric in PAIRED_METRICS:
            b, o = per_sample[base][metric], per_sample[unc][metric]
            mask = np.logical_and.reduce([m for _, m in b] + [m for _, m in o])
            why = dict((excluded or {}).get(metric, {}))
            if not mask.any():
                reasons = ", ".join(f"{n} of {len(mask)} samples: {k}" for k, n in why.items()) or "no sample scored by both models"
                rows.append(
                    {
                        "family": base.removesuffix("_base"),
                        "baseline": base,
                        "uncad": unc,
                        "metric": metric,
                        "left_out": f"no sample both models score ({reasons})",
                        "excluded": why,
                    }
                )
                continue
            res = paired_bootstrap(np.stack([v for v, _ in b]), np.stack([v for v, _ in o]), mask, blocks, n_boot=n_boot, seed=seed)
            rows.append(
                {
                    "family": base.removesuffix("_base"),
                    "baseline": base,
                    "uncad": unc,
                    "metric": metric,
                    "seeds": [len(b), len(o)],
                    "block": block,
                    **res,
                    "excluded": why,
                }
            )
    return rows


VERSUS_METRICS = ("l2", "collision_grid")


def versus_baselines(per_sample: dict, base_results: dict, blocks: np.ndarray, n_boot: int = 10000, seed: int = 0) -> list[dict]:
    """Paired block bootstrap of every model (its seeds averaged) against each ego-status baseline
    (``base_results``: baseline name -> per-sample results of :func:`uncad.baselines.score_baselines`),
    for DE and CR: ``diff`` = model − baseline, so a negative DE interval says the model's plans
    are closer to the log than a planner that sees no sensor. One dict per (model, baseline, metric)."""
    rows = []
    for base, res in base_results.items():
        for metric in VERSUS_METRICS:
            bv, bm = per_sample_stp3_avg(res[metric])
            for name, metrics in per_sample.items():
                seeds = metrics[metric]
                mask = np.logical_and.reduce([bm] + [m for _, m in seeds])
                if not mask.any():
                    continue
                stat = paired_bootstrap(bv[None], np.stack([v for v, _ in seeds]), mask, blocks, n_boot=n_boot, seed=seed)
                rows.append({"model": name, "baseline": base, "metric": metric, "seeds": len(seeds), **stat})
    return rows


def versus_table(rows: list[dict]) -> str:
    """Markdown of :func:`versus_baselines`: one line per (model, baseline, metric)."""
    lines = ["| model | vs | metric | model | baseline | difference | 95 % CI | P(model lower) |", "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        label, scale = PAIRED_METRICS[r["metric"]]
        lo, hi = r["ci95"]
        lines.append(
            f"| {r['model']} | {r['baseline']} | {label} | {r['other'] * scale:.3f} | {r['base'] * scale:.3f} | "
            f"{r['diff'] * scale:+.3f} | [{lo * scale:+.3f}, {hi * scale:+.3f}] | {r['p_lower']:.3f} |"
        )
    return "\n".join(lines) + "\n\nSame samples, blocks and draws as the UncAD − baseline rows; each model averaged over its seeds.\n"


def run_demo(
    checkpoints: dict[str, list[Path]],
    data: str,
    out: Path,
    figures: int = 6,
    threads: int = 2,
    limit: int = 0,
    selection: SelectionConfig | None = None,
    block: int = 10,
    n_boot: int = 10000,
    oracle: bool = False,
    oracle_scale: float = 0.5,
    perception: str = "clear",
    with_baselines: bool = True,
    ego_mlp: str | Path | None = None,
) -> dict:
    """Evaluate each model's checkpoints (one per seed) on ``data``; write reports, tables and
    figures into ``out``. ``selection`` changes every model's plan selection on top of its
    checkpoint's (:func:`uncad.selection.apply_selection`, e.g. ``ignore_agents_behind``);
    ``block`` / ``n_boot``: segment length and draws of the
    paired bootstrap (:func:`paired_comparison`); ``oracle``: also re-select each model's seed-0
    candidates with ground-truth perception (:func:`uncad.oracle.oracle_selection`, GT map scale
    ``oracle_scale`` m); ``perception``: degradation preset of the sensor raster (``clear``,
    ``rain``, ``night``) on the checkpoints' raster geometry
    (:func:`uncad.data.sources.evaluation_perception`); ``with_baselines``: add the ego-status baselines of
    :mod:`uncad.baselines` as rows (constant velocity, the MLP of checkpoint ``ego_mlp``, default
    ``checkpoints/ego_mlp``). Returns the summary (per model: mean ± spread report;
    ``"baselines"``: name -> report; ``"paired"``: the paired rows; with ``oracle``, ``"oracle"``:
    model -> analysis), as written to ``summary.json``."""
    torch.set_num_threads(threads)
    out.mkdir(parents=True, exist_ok=True)
    states = checkpoint_states([p for paths in checkpoints.values() for p in paths])
    samples = load_data(data, limit=limit, perception=evaluation_perception(perception, states))
    cfg = EvalConfig()
    sample_ids = [s.meta.sample_id for s in samples]
    targets = PlanningTargets.from_targets([s.targets for s in samples], sample_ids)
    summary, first_models, preds, per_sample, excluded = _evaluate_models(checkpoints, samples, targets, cfg, selection, data, out)
    blocks, block_note = bootstrap_blocks([s.meta for s in samples], block)
    paired = paired_comparison(per_sample, blocks, block, n_boot, excluded=excluded)
    base_results: dict = {}
    baselines = score_baselines(samples, cfg, targets, mlp_checkpoint=ego_mlp, results_out=base_results) if with_baselines else {}
    versus = versus_baselines(per_sample, base_results, blocks, n_boot)
    rows = {**summary, **{rep["baseline"]: rep for rep in baselines.values()}}  # the ego-status rows below the models
    reader = score_raster_readers(samples, cfg) if with_baselines else None
    analyses = (
        {name: oracle_selection(model, samples, oracle_scale, cfg.batch_size) for name, model in first_models.items()} if oracle else {}
    )
    md = _summary_markdown(data, rows, reader, paired, (block, n_boot, block_note), analyses if oracle else None)
    if versus:
        md += f"\n### {data}, paired difference, model − ego-status baseline (stp3 Avg, block bootstrap)\n\n" + versus_table(versus)
    seeds = {n: len(p) for n, p in checkpoints.items()}
    sel = f"; {selection_label(selection)} (every model)" if selection and selection_label(selection) else ""
    md = f"# uncad demo: baseline vs UncAD on {data}\n\nseeds per model: {seeds}; perception: {perception}{sel}\n\n" + md + "\n"
    (out / "summary.md").write_text(md)
    if baselines:
        summary["baselines"] = baselines
    if reader:
        summary["raster_readers"] = reader
    summary["paired"] = paired
    if versus:
        summary["versus_baselines"] = versus
    if oracle:
        summary["oracle"] = analyses
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    figs = write_figures(first_models, samples, pick_figure_samples(preds, samples, figures), out) if figures else []
    print(md)
    print(f"wrote {out / 'summary.md'}, {len(figs)} figures in {out}")
    return summary


def _evaluate_models(checkpoints: dict[str, list[Path]], samples: Sequence, targets, cfg: EvalConfig, selection, data: str, out: Path):
    """Every seed of every model on ``samples``: each report written under ``out/<name>[/seedK]``.
    Returns (summary: name -> report or mean ± spread over seeds, seed-0 models, seed-0
    predictions, per-sample stp3 Avg values per metric for the paired bootstrap, the samples each
    paired metric leaves out)."""
    summary, first_models, preds, per_sample, excluded = {}, {}, {}, {}, {}
    for name, paths in checkpoints.items():
        reports = []
        for k, path in enumerate(paths):
            model, state = load_planner(path)
            apply_selection(model, selection)
            t0 = time.perf_counter()
            pred = predict(model, samples, cfg.batch_size)
            results: dict = {}
            rep = score(pred, samples, cfg, targets=targets, results_out=results)
            rep["selection"].update(selection_record(model))
            rep.update(checkpoint=str(path), model=state["model"], data=data, inference_seconds=time.perf_counter() - t0)
            write_report(rep, out / name / (f"seed{k}" if len(paths) > 1 else ""), name)
            reports.append(rep)
            for metric in PAIRED_METRICS:
                per_sample.setdefault(name, {}).setdefault(metric, []).append(per_sample_stp3_avg(results[metric]))
                excluded.setdefault(metric, excluded_samples(results[metric], get_metric(metric).unscorable or "not scorable"))
            if k == 0:
                first_models[name], preds[name] = model, pred
        summary[name] = mean_spread(reports) if len(reports) > 1 else reports[0]
    return summary, first_models, preds, per_sample, excluded


def _summary_markdown(data: str, rows: dict, reader: Optional[dict], paired: list, bootstrap: tuple, analyses: Optional[dict]) -> str:
    """The demo's tables: planning per subset and protocol, perception, motion, calibration, the
    paired difference (``bootstrap`` = block, draws, blocks note) and, given ``analyses``, the
    ground-truth-perception selection."""
    block, n_boot, block_note = bootstrap
    tables = []
    for subset in ("all", "turning", "straight"):
        tables.append(f"### {data}, {subset} samples\n\n" + comparison_table(rows, "stp3", subset))
    tables.append(f"### {data}, all samples, uniad protocol\n\n" + comparison_table(rows, "uniad", "all"))
    tables.append(
        f"### {data}, perception: agent detection and map (seed 0 of each model unless several seeds: mean ± half-range)\n\n"
        + perception_table({**rows, RASTER_READERS_LABEL: reader} if reader else rows)
    )
    tables.append(
        f"### {data}, agent motion: top-1 mode vs every agent standing still (seed 0 of each model unless several seeds: "
        "mean ± half-range)\n\n" + motion_table(rows)
    )
    cal = calibration_table(rows)
    if cal:
        tables.append(f"### {data}, calibration of the Laplace scale b (MUE models)\n\n" + cal)
    if paired:
        tables.append(
            f"### {data}, paired difference, UncAD − baseline (stp3 Avg, block bootstrap)\n\n"
            + paired_table(paired, block, n_boot, block_note)
        )
    if analyses is not None:
        tables.append(oracle_markdown(analyses, data, level=3).rstrip())
    return "\n\n".join(tables)


def _cmd_demo(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.block < 1 or args.boot < 1:
        from .errors import ConfigError

        raise ConfigError(f"demo: --block and --boot: expected positive integers, got {args.block} and {args.boot}")
    if args.oracle:
        check_scale(args.oracle_scale)
    selection = selection_from_args(args)
    if args.ignore_agents_behind is not None:  # deprecated spelling of --selection ignore_agents_behind=X
        print("uncad demo: note: --ignore-agents-behind X is deprecated; use --selection ignore_agents_behind=X", file=sys.stderr)
        selection = selection.merged(SelectionConfig(ignore_agents_behind=args.ignore_agents_behind))
    torch.set_num_threads(max(1, args.threads))
    root = repo_root()
    out = prepare_out(args.out, "demo", marker=True)  # writable, and marked INCOMPLETE until the end
    names = tuple(args.models)
    if args.train:
        runs = train_models(names, args.seeds, out / "train", Path(args.configs), args.threads)
        if args.export:
            for name, paths in runs.items():
                export_checkpoint(paths[0], Path(args.export) / name)
        checkpoints = runs
    else:
        roots = [Path(r) for r in args.checkpoints] or [root / "checkpoints"]
        checkpoints = {n: find_checkpoints(roots, n) for n in names}
    run_demo(
        checkpoints,
        args.data,
        out,
        figures=args.figures,
        threads=args.threads,
        limit=args.limit,
        selection=selection,
        block=args.block,
        n_boot=args.boot,
        oracle=args.oracle,
        oracle_scale=args.oracle_scale,
        perception=args.perception,
        with_baselines=not args.no_baselines,
        ego_mlp=args.ego_mlp or None,
    )
    finish_out(out)
    print(f"demo finished in {time.perf_counter() - t0:.0f} s")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="the main job: baseline vs UncAD (both families) on the shipped real data, with figures",
        description="Evaluate the shipped checkpoints on --data (default real-val; or retrain them first with "
        "--train), print the "
        "comparison tables (seed mean ± spread, a paired UncAD − baseline difference per family and each model − "
        "ego-status baseline, with block-bootstrap 95 % intervals) and write BEV figures into runs/demo/.",
    )
    p.add_argument(
        "--train",
        action="store_true",
        help=(
            "retrain the models from configs/ first (about 20 CPU-minutes per model, one thread each), then calibrate b "
            "(MUE models) and refit the motion scores (velocity heads) on real-train"
        ),
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds with --train (mean ± spread over them)")
    p.add_argument("--export", default="", help="with --train: write each model's seed-0 weights here (e.g. checkpoints)")
    p.add_argument("--models", nargs="+", default=list(DEMO_MODELS))
    p.add_argument(
        "--checkpoints",
        nargs="*",
        default=[],
        help="folders holding NAME/ checkpoints or NAME_seed*/ runs; several "
        "folders = several seeds, reported as mean ± spread (default: the repository's checkpoints/)",
    )
    p.add_argument("--configs", default=str(repo_root() / "configs"))
    p.add_argument(
        "--data",
        default="real-val",
        help="split spec the models are scored on (default real-val; every heading and " "report names it), as for `uncad eval --data`",
    )
    add_perception_argument(p, "degradation preset of the simulated sensor raster for the evaluation")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--figures", type=int, default=6, help="number of BEV figures")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--limit", type=int, default=0, help="evaluate only this many samples, evenly spaced (0 = all)")
    p.add_argument(
        "--block",
        type=int,
        default=10,
        help="paired UncAD − baseline comparison: bootstrap resamples segments of this many "
        "consecutive frames of a log (consecutive frames are correlated; 1 = per-sample bootstrap)",
    )
    p.add_argument("--boot", type=int, default=10000, help="bootstrap draws of the paired comparison's 95 %% interval")
    add_selection_arguments(p)
    # deprecated spelling of --selection ignore_agents_behind=X
    p.add_argument("--ignore-agents-behind", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument(
        "--oracle",
        action="store_true",
        help="also re-select each model's candidates with ground-truth map/agents "
        '(analysis of the selection given perfect perception, not a model result; summary key "oracle")',
    )
    p.add_argument(
        "--oracle-scale", type=float, default=0.5, metavar="B", help="with --oracle: Laplace scale b (m) of the ground-truth map points"
    )
    p.add_argument(
        "--no-baselines",
        action="store_true",
        help="leave out the ego-status baseline rows (constant velocity and the "
        "ego-status MLP, which see only the ego history and the command; on by default)",
    )
    p.add_argument(
        "--ego-mlp",
        default="",
        metavar="DIR",
        help="ego-status MLP checkpoint of the baseline row (default checkpoints/ego_mlp, " "written by `uncad fit-ego-mlp`)",
    )
    p.set_defaults(func=_cmd_demo)


__all__ = [
    "run_demo",
    "paired_comparison",
    "versus_baselines",
    "train_models",
    "finish_recipe",
    "find_checkpoints",
    "export_checkpoint",
    "write_figures",
    "pick_figure_samples",
    "DEMO_MODELS",
]
