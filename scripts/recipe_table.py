"""Ablation table and learning curves from ``scripts/recipe_study.py`` JSON lines.

    python scripts/recipe_table.py runs/study/*.jsonl --figure docs/img/recipe_curves.png

Prints one markdown row per run (its last evaluation) and draws real-val map mAP, boundary AP,
detection recall at 2 m and DE (stp3 Avg, selected plan) against training CPU-minutes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read_run(path: Path) -> tuple[dict, list[dict]]:
    head, rows = {}, []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if "step" in r:
            rows.append(r)
        else:
            head, rows = r, []  # a re-run appends a new header: keep the latest run only
    return head, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--at", type=float, default=0.0, help="report each run's evaluation nearest this many CPU-minutes (0 = its last)")
    a = ap.parse_args()
    runs = {p.stem: read_run(p) for p in a.runs}
    print(
        "| run | CPU-min | steps | mAP (%) | boundary AP (%) | divider AP (%) | "
        "recall 2 m, all GT in ROI (%) | precision 2 m (%) | DE avg (m) | CR avg (%) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, (_, rows) in runs.items():
        if not rows:
            continue
        r = min(rows, key=lambda x: abs(x["cpu_minutes"] - a.at)) if a.at else rows[-1]
        print(
            f"| {name} | {r['cpu_minutes']:.1f} | {r['step']} | {100 * r['map_ap']:.1f} | {100 * r['ap_class']['boundary']:.1f} | "
            f"{100 * r['ap_class']['divider']:.1f} | {100 * r.get('recall_roi_2m', r['recall_2m']):.1f} | {100 * r['precision_2m']:.1f} | "
            f"{r['selected']['l2']:.2f} | {100 * r['selected']['collision_grid']:.2f} |"
        )
    if a.figure:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
        keys = [
            ("mAP (%)", lambda r: 100 * r["map_ap"]),
            ("boundary AP (%)", lambda r: 100 * r["ap_class"]["boundary"]),
            ("detection recall at 2 m, GT in ROI (%)", lambda r: 100 * r.get("recall_roi_2m", r["recall_2m"])),
            ("DE stp3 Avg (m)", lambda r: r["selected"]["l2"]),
        ]
        for ax, (label, fn) in zip(axes, keys):
            for name, (_, rows) in runs.items():
                if rows:
                    ax.plot([r["cpu_minutes"] for r in rows], [fn(r) for r in rows], marker="o", label=name)
            ax.set_xlabel("training CPU-minutes (1 thread)")
            ax.set_title(label)
            ax.grid(alpha=0.3)
        axes[-1].axhline(0.75, color="gray", ls="--", lw=1, label="constant velocity")
        axes[-1].set_yscale("log")
        axes[0].legend(fontsize=7)
        axes[-1].legend(fontsize=7)
        fig.tight_layout()
        a.figure.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(a.figure, dpi=90)


if __name__ == "__main__":
    main()
