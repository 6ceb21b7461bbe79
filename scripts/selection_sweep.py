"""Which selection setting should a planner ship with? Measured on training data (issue 12).

The planner runs once per batch; its candidates are then selected by every variant (its own
selection with ``--variant NAME:KEY=VALUE,...`` changes on top, the same keys as ``uncad eval
--selection``), and always by ``own`` (the shipped setting) and ``top`` (the top-scored plan, no
selection). Each variant's selected plans are scored with the stp3 Avg metrics (DE = L2 in
metres, CR = grid collision rate, DACR = drivable-area conflict rate) and compared with ``top`` per sample by the demo's paired block
bootstrap (segments of ``--block`` consecutive samples of one log; for ``views:`` specs one block
per log and ``--block`` · 0.5 s window).

Beside the metrics, each row says what the selection did: ``changed`` (share of samples whose
plan is not the top-scored one), ``flagged`` (share of the command's candidates with a nonzero
collision count; then the shares flagged by the uncertain-area term and by any boundary step)
and, for the agent check, ``veto precision``: of the samples whose top plan was vetoed by a
predicted agent, the share whose top plan is also vetoed by the *ground-truth* agents (their
logged futures, :func:`uncad.oracle.oracle_agents`) under the same rule. A low precision means the vetoes come from ghost
detections or wrong predicted motion; a high one means the agents are right and the cost lies in the candidate chosen instead.

    python scripts/selection_sweep.py checkpoints/sparsedrive_base --data real-train views:real-train \\
        --variant s50:agent_score_min=0.5 --variant s70:agent_score_min=0.7 --out /tmp/sweep.json

Only training data should decide a default; pass another spec only to look.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from uncad.data.sources import collate_fn_of
from uncad.scoring import load_data_for, load_planner
from uncad.metrics.compare import bootstrap_blocks, paired_bootstrap
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.report import per_sample_planning
from uncad.oracle import oracle_agents
from uncad.select import UCASConfig, select_plan
from uncad.selection import SelectionConfig, load_selection, own_rule, resolve_selection

METRICS = {"l2": ("DE (m)", 1.0), "collision_grid": ("CR (%)", 100.0), "dacr": ("DACR (%)", 100.0)}


def parse_variant(text: str) -> tuple[str, SelectionConfig]:
    """``NAME:KEY=VALUE,KEY=VALUE`` -> (name, the selection section those ``--selection`` items make)."""
    name, _, body = text.partition(":")
    if not name or not body:
        raise SystemExit(f"--variant {text!r}: expected NAME:KEY=VALUE[,KEY=VALUE...]")
    return name, load_selection(items=body.split(","))


@torch.no_grad()
def run_variants(planner, samples, configs: dict[str, UCASConfig], batch_size: int = 16) -> dict[str, dict[str, np.ndarray]]:
    """Per variant: selected plans ``[N, T, 2]``, changed ``[N]``, flagged share ``[N]``, and the
    top plan's agent veto by predicted / GT agents ``[N]`` (bool)."""
    planner.eval()
    out: dict[str, dict[str, list]] = {
        k: {"traj": [], "changed": [], "flagged": [], "unc": [], "bd": [], "veto": [], "veto_gt": []} for k in configs
    }
    collate = collate_fn_of(samples)
    for start in range(0, len(samples), batch_size):
        inputs, targets = collate(samples[start : start + batch_size])
        pred = planner(inputs)
        gt_agents, gt_mask = oracle_agents(targets)
        traj_all, logits = pred.plan.for_command(inputs.command)
        top = logits.argmax(-1)
        rows = torch.arange(len(top))
        for name, cfg in configs.items():
            sel = select_plan(pred.plan, inputs.command, pred.map, pred.agents, cfg)
            o = out[name]
            o["traj"].append(sel.traj.float().numpy())
            o["changed"].append((sel.index != top).numpy())
            o["flagged"].append((sel.num_col > 0).float().mean(-1).numpy())
            o["unc"].append(sel.unc_flag.float().mean(-1).numpy())
            o["bd"].append(sel.bd_steps.any(-1).float().mean(-1).numpy())
            o["veto"].append((sel.agent_hits[rows, top] > 0).numpy())
            if cfg.use_agents:
                gt = select_plan(pred.plan, inputs.command, pred.map, gt_agents, cfg, agent_mask=gt_mask)
                o["veto_gt"].append((gt.agent_hits[rows, top] > 0).numpy())
            else:
                o["veto_gt"].append(np.zeros(len(top), bool))
    return {k: {kk: np.concatenate(vv) for kk, vv in v.items()} for k, v in out.items()}


def scores(traj: np.ndarray, targets: PlanningTargets) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return per_sample_planning(traj, targets, tuple(METRICS))


def summarise(values: dict, blocks: np.ndarray, n_boot: int) -> list[dict]:
    """One row per variant: its means, its paired difference to ``top``, what it did."""
    top = values["top"]
    rows = []
    for name, v in values.items():
        row = {
            "variant": name,
            "changed": float(v["changed"].mean()),
            "flagged": float(v["flagged"].mean()),
            "flagged_uncertain": float(v["unc"].mean()),
            "flagged_boundary": float(v["bd"].mean()),
            "vetoes": int(v["veto"].sum()),
            "veto_precision": float((v["veto"] & v["veto_gt"]).sum() / max(int(v["veto"].sum()), 1)),
            "gt_vetoes": int(v["veto_gt"].sum()),
        }
        for m in METRICS:
            mask = v[m + "_mask"] & top[m + "_mask"]
            a, b = np.where(mask, top[m], 0.0), np.where(mask, v[m], 0.0)
            row[m] = paired_bootstrap(a, b, mask, blocks, n_boot=n_boot)
        rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    head = "| data | variant | changed | flagged (all / unc / bd) | top vetoed (pred / GT) | veto precision | " + " | ".join(
        f"{lab} | vs top [95 % CI]" for lab, _ in METRICS.values()
    )
    lines = [head + " |", "|---|---|---:|---:|---:|---:|" + "---:|---:|" * len(METRICS)]
    for r in rows:
        cells = []
        for m, (_, s) in METRICS.items():
            d = r[m]
            lo, hi = d["ci95"]
            cells += [f"{d['other'] * s:.3f}", f"{d['diff'] * s:+.3f} [{lo * s:+.3f}, {hi * s:+.3f}]"]
        lines.append(
            f"| {r['data']} | {r['variant']} | {r['changed']:.3f} | "
            f"{r['flagged']:.3f} / {r['flagged_uncertain']:.3f} / {r['flagged_boundary']:.3f} | {r['vetoes']} / {r['gt_vetoes']} | "
            f"{r['veto_precision']:.2f} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--data", nargs="+", default=["real-train"], help="specs; with several, a pooled row too")
    p.add_argument("--variant", action="append", default=[], help="NAME:KEY=VALUE[,KEY=VALUE...] on top of the planner's own selection")
    p.add_argument(
        "--override",
        action="append",
        default=[],
        help="KEY=VALUE model switch that leaves the weights alone (e.g. agent_free_space_gate=true), for every row",
    )
    p.add_argument("--limit", type=int, default=0)
    p.add_argument("--block", type=int, default=10)
    p.add_argument("--boot", type=int, default=5000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    overrides = {k: yaml.safe_load(v) for k, _, v in (o.partition("=") for o in a.override)}
    planner, _ = load_planner(a.checkpoint, **overrides)
    own = planner.selection_config()

    def resolved(sel: SelectionConfig) -> UCASConfig:
        return resolve_selection(planner.family, own_rule(planner.config), planner.selection.merged(sel))

    configs = {"own": own, "top": resolved(SelectionConfig(rule="top"))}
    configs.update((name, resolved(sel)) for name, sel in map(parse_variant, a.variant))
    report = {"checkpoint": a.checkpoint, "overrides": overrides, "own": dataclasses.asdict(own), "variants": a.variant, "rows": []}
    pooled: dict[str, dict[str, list]] = {}
    pooled_blocks, offset = [], 0
    for spec in a.data:
        t0 = time.perf_counter()
        samples = load_data_for([a.checkpoint], spec, limit=a.limit)
        targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
        blocks, _ = bootstrap_blocks([s.meta for s in samples], a.block)
        raw = run_variants(planner, samples, configs)
        values = {}
        for name, v in raw.items():
            sc = scores(v.pop("traj"), targets)
            values[name] = {**v, **{m: np.nan_to_num(s[0]) for m, s in sc.items()}, **{m + "_mask": s[1] for m, s in sc.items()}}
            for k, arr in values[name].items():
                pooled.setdefault(name, {}).setdefault(k, []).append(arr)
        pooled_blocks.append(blocks + offset)
        offset += int(blocks.max()) + 1 if len(blocks) else 0
        for row in summarise(values, blocks, a.boot):
            report["rows"].append({"data": spec, **row})
        print(f"{spec}: {len(samples)} samples, {time.perf_counter() - t0:.0f} s", flush=True)
    if len(a.data) > 1:
        values = {n: {k: np.concatenate(v) for k, v in d.items()} for n, d in pooled.items()}
        for row in summarise(values, np.concatenate(pooled_blocks), a.boot):
            report["rows"].append({"data": " + ".join(a.data), **row})
    print(f"\n{Path(a.checkpoint).name}, stp3 Avg; differences to the top-scored plan with a 95 % block-bootstrap interval\n")
    print(table(report["rows"]))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
