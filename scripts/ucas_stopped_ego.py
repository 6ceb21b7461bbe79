"""Does UCAS's ``added_contact_only`` option help? Measured on training data (issue 13, item 3).

For each checkpoint the planner runs once per batch; its candidates are then selected twice by
its own selection config (``planner.selection_config()``), once with the reference agent check
(``added_contact_only=False``) and once with the option on. Both selected plans are scored with
the stp3 Avg metrics (DE = L2 in metres, CR = grid collision rate) and compared per sample with
the demo's paired block bootstrap (``uncad.metrics.compare.paired_bootstrap``, segments of
``--block`` consecutive samples of one log; for ``views:`` specs one segment per log and
``--block`` · 0.5 s window, holding every vehicle seen in it). Each checkpoint is also compared
with the ground-truth agents in place of the predicted ones (``uncad.oracle.oracle_agents``,
predicted map; ``--no-gt-agents`` skips it): the setting in which the stopped-ego effect was
found.

    python scripts/ucas_stopped_ego.py                                   # real-train, the shipped checkpoints
    python scripts/ucas_stopped_ego.py --data real-train views:real-train --out /tmp/ucas.json   # + a pooled row

Only training data decides the default (the shipped models trained on real-train and
views:real-train); pass another spec only to look. Prints a Markdown table and writes the JSON
(``--out``). About a minute per checkpoint on real-train, 5-15 on views:real-train (2 CPU threads).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from uncad.data.sources import collate_fn_of
from uncad.scoring import load_data_for, load_planner
from uncad.metrics.compare import log_time_segment_ids, paired_bootstrap, per_sample_stp3_avg, segment_ids
from uncad.metrics.planning import PlanningMetricConfig, PlanningTargets
from uncad.metrics.report import planning_results
from uncad.oracle import oracle_agents
from uncad.select import select_plan

CHECKPOINTS = ("checkpoints/vad_uncad", "checkpoints/sparsedrive_uncad", "checkpoints/sparsedrive_base")
METRICS = {"l2": ("DE (m)", 1.0), "collision_grid": ("CR (%)", 100.0)}


@torch.no_grad()
def selected_plans(planner, samples, batch_size: int, gt_agents: bool) -> dict[str, np.ndarray]:
    """Selected plan ``[N, T, 2]`` per rule ("off", "on"; with ``gt_agents`` also "gt_off", "gt_on")."""
    planner.eval()
    base = planner.selection_config()
    cfgs = {"off": dataclasses.replace(base, added_contact_only=False), "on": dataclasses.replace(base, added_contact_only=True)}
    out: dict[str, list] = {k: [] for k in (list(cfgs) + (["gt_off", "gt_on"] if gt_agents else []))}
    collate = collate_fn_of(samples)
    for start in range(0, len(samples), batch_size):
        inputs, targets = collate(samples[start : start + batch_size])
        pred = planner(inputs)
        for name, cfg in cfgs.items():
            out[name].append(select_plan(pred.plan, inputs.command, pred.map, pred.agents, cfg).traj.float().numpy())
            if gt_agents:
                ag, mask = oracle_agents(targets)
                sel = select_plan(pred.plan, inputs.command, pred.map, ag, cfg, agent_mask=mask)
                out["gt_" + name].append(sel.traj.float().numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def per_sample(plans: dict[str, np.ndarray], targets: PlanningTargets, prefix: str) -> dict:
    """Per-sample stp3 Avg values of the plans selected off / on, the mask, and which plans moved."""
    res = {k: planning_results(plans[prefix + k], targets, PlanningMetricConfig()) for k in ("off", "on")}
    out = {"changed": np.abs(plans[prefix + "on"] - plans[prefix + "off"]).max(axis=(1, 2)) > 0}
    mask = np.ones(len(out["changed"]), bool)
    for metric in METRICS:
        for k in ("off", "on"):
            v, m = per_sample_stp3_avg(res[k][metric])
            out[f"{metric}_{k}"], mask = np.where(m, v, 0.0), mask & m
    out["mask"] = mask
    return out


def compare(values: dict, blocks: np.ndarray, n_boot: int) -> dict:
    """Per metric: the paired bootstrap of (on − off); the share of samples whose plan moved."""
    row = {"changed": float(values["changed"].mean())}
    for metric in METRICS:
        row[metric] = paired_bootstrap(values[f"{metric}_off"], values[f"{metric}_on"], values["mask"], blocks, n_boot=n_boot)
    return row


def segments(samples, block: int) -> np.ndarray:
    """The demo's segments of ``block`` consecutive samples of one log; for a views spec (other
    vehicles of the same logs) one block per log and ``block`` · 0.5 s window, every vehicle in it."""
    if any("~" in s.meta.scene_id for s in samples):
        return log_time_segment_ids([s.meta.scene_id for s in samples], [s.meta.timestamp for s in samples], block * 0.5)
    return segment_ids([s.meta.sample_id for s in samples], block)


def table(rows: list[dict]) -> str:
    lines = [
        "| data | checkpoint | agents | plans changed | "
        + " | ".join(f"{lab} off | {lab} on | {lab} on − off [95 % CI]" for lab, _ in METRICS.values())
        + " | scored / segments |",
        "|---|---|---|---:|" + "---:|" * (3 * len(METRICS)) + "---:|",
    ]
    for r in rows:
        cells = []
        for metric, (_, scale) in METRICS.items():
            m = r[metric]
            lo, hi = m["ci95"]
            cells += [
                f"{m['base'] * scale:.3f}",
                f"{m['other'] * scale:.3f}",
                f"{m['diff'] * scale:+.3f} [{lo * scale:+.3f}, {hi * scale:+.3f}]",
            ]
        m = r["collision_grid"]
        lines.append(
            f"| {r['data']} | {Path(r['checkpoint']).name} | {r['agents']} | {r['changed']:.3f} | "
            + " | ".join(cells)
            + f" | {m['num_samples']} / {m['num_blocks']} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", nargs="+", default=["real-train"], help="training specs; with several, a pooled row too")
    p.add_argument("--checkpoints", nargs="+", default=list(CHECKPOINTS))
    p.add_argument("--limit", type=int, default=0, help="evenly spaced samples per spec (0 = all)")
    p.add_argument("--block", type=int, default=10)
    p.add_argument("--boot", type=int, default=10000)
    p.add_argument("--no-gt-agents", dest="gt_agents", action="store_false")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    report = {"data": a.data, "block": a.block, "rows": []}
    pooled: dict = {}
    offset = 0
    for spec in a.data:
        samples = load_data_for(a.checkpoints, spec, limit=a.limit)
        ids = [s.meta.sample_id for s in samples]
        targets = PlanningTargets.from_targets([s.targets for s in samples], ids)
        blocks = segments(samples, a.block)
        for path in a.checkpoints:
            t0 = time.perf_counter()
            planner, _ = load_planner(path)
            plans = selected_plans(planner, samples, 16, a.gt_agents)
            for prefix, agents in (("", "predicted"), ("gt_", "GT")):
                if prefix + "off" not in plans:
                    continue
                values = per_sample(plans, targets, prefix)
                report["rows"].append({"data": spec, "checkpoint": path, "agents": agents, **compare(values, blocks, a.boot)})
                pool = pooled.setdefault((path, agents), {"blocks": []})
                pool["blocks"].append(blocks + offset)
                for k, v in values.items():
                    pool.setdefault(k, []).append(v)
            print(f"{spec} {path}: {len(samples)} samples, {time.perf_counter() - t0:.0f} s", flush=True)
        offset += int(blocks.max()) + 1 if len(blocks) else 0
    if len(a.data) > 1:
        for (path, agents), pool in pooled.items():
            values = {k: np.concatenate(v) for k, v in pool.items()}
            report["rows"].append(
                {"data": " + ".join(a.data), "checkpoint": path, "agents": agents, **compare(values, values.pop("blocks"), a.boot)}
            )
    print(
        "stp3 Avg; on − off with a 95 % block-bootstrap interval "
        f"({a.block}-sample segments; views: {a.block * 0.5:g} s windows of a log)\n"
    )
    print(table(report["rows"]))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
