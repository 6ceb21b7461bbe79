"""Why visible GT agents are missed at 2 m, and what the kept false positives are (findings point 26).

Reads the predictions file of ``uncad eval --save-predictions FILE`` and the split it was made on.
Each visible GT agent (a pixel in the raster's current occupancy) that the planner's own
class-agnostic 2 m matching leaves unmatched is put in one cause:

- a kept detection stands within 2 m, but another GT took it (``group``: that GT lies within 2 m);
- the nearest detection of any score is 2-4 m away (for these: class, length, the share of the
  box drawn in the raster and how far the drawn pixels' centroid lies from the GT centre);
- a detection stands within 2 m below the score threshold;
- nothing within 4 m.

    python scripts/diagnostics/detection_miss_causes.py runs/pred.npz real-train
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from uncad.data.sources import load_data
from uncad.metrics.detection import gt_visibility
from uncad.prediction_file import load_predictions
from uncad.scene import AgentClass
from uncad.sim.perception import Channel, PerceptionConfig, raster_to_ego


def _match(pb: np.ndarray, ps: np.ndarray, keep: np.ndarray, gb: np.ndarray) -> np.ndarray:
    """Greedy by score, class-agnostic, 2 m: which GT each detection took ([G] bool taken)."""
    taken = np.zeros(len(gb), bool)
    for a in np.argsort(-np.where(keep, ps, -1.0), kind="stable"):
        if not keep[a] or not len(gb):
            continue
        d = np.where(taken, np.inf, np.linalg.norm(gb[:, :2] - pb[a, :2], axis=-1))
        j = int(d.argmin())
        if d[j] <= 2.0:
            taken[j] = True
    return taken


def _pixel_centres(cfg: PerceptionConfig) -> np.ndarray:
    """[H*W, 2] ego-frame centres of the raster's pixels, row-major."""
    _, h, w = cfg.shape
    return raster_to_ego(np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1), cfg).reshape(-1, 2)


def _drawn(raster: np.ndarray, box: np.ndarray, cen: np.ndarray) -> tuple[float, float]:
    """Share of the box's pixels drawn in the current occupancy, and the drawn pixels' centroid
    offset (m); ``cen`` from :func:`_pixel_centres`."""
    occ = raster[int(Channel.AGENTS_T0)] > 0.5
    x, y, yaw, length, width = box
    d = cen - [x, y]
    along, across = d[:, 0] * np.cos(yaw) + d[:, 1] * np.sin(yaw), -d[:, 0] * np.sin(yaw) + d[:, 1] * np.cos(yaw)
    inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    lit = inside & occ.reshape(-1)
    share = lit.sum() / max(inside.sum(), 1)
    return float(share), float(np.linalg.norm(cen[lit].mean(0) - [x, y])) if lit.any() else float("nan")


def main() -> None:  # long: one pass over the samples that fills every counter of the report
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("predictions", help="the .npz of uncad eval --save-predictions")
    p.add_argument("spec", help="the split it was made on (real-train, real-val, ...)")
    a = p.parse_args()
    pred = load_predictions(a.predictions)
    if pred.agent_boxes is None:
        raise SystemExit(f"{a.predictions}: agent_boxes: expected the agents of uncad eval --save-predictions, got none")
    by_id = {s.meta.sample_id: s for s in load_data(a.spec)}
    samples = [by_id[i] for i in pred.sample_id]
    vis = gt_visibility(samples)
    cen = _pixel_centres(PerceptionConfig())
    thr, inclusive = pred.agent_score_threshold, pred.agent_score_inclusive
    cause, miss_cls, all_cls, far = Counter(), Counter(), Counter(), []
    for b, s in enumerate(samples):
        gb, gc = np.asarray(s.targets.agent_boxes).reshape(-1, 5), np.asarray(s.targets.agent_cls)
        pb, ps = pred.agent_boxes[b], pred.agent_scores[b].max(-1)
        valid = np.isfinite(pb[:, 0])
        keep = valid & ((ps >= thr) if inclusive else (ps > thr))
        taken = _match(pb, ps, keep, gb)
        dist = np.linalg.norm(pb[:, None, :2] - gb[None, :, :2], axis=-1)  # [A, G]
        for j in np.flatnonzero(vis[b]):
            name = AgentClass(int(gc[j])).name.lower()
            all_cls[name] += 1
            if taken[j]:
                continue
            miss_cls[name] += 1
            other = np.linalg.norm(gb[:, :2] - gb[j, :2], axis=-1)
            other[j] = np.inf
            nearest = dist[valid, j].min() if valid.any() else np.inf
            if (keep & (dist[:, j] <= 2.0)).any():
                cause["kept detection within 2 m, taken by another GT" + (" (group: GT within 2 m)" if other.min() <= 2.0 else "")] += 1
            elif (valid & (dist[:, j] <= 2.0)).any():
                cause["detection within 2 m below the threshold"] += 1
            elif nearest <= 4.0:
                cause["nearest detection 2-4 m away"] += 1
                far.append((name, gb[j, 3], *_drawn(np.asarray(s.inputs.raster), gb[j], cen)))
            else:
                cause["nothing within 4 m"] += 1
    n_vis = sum(all_cls.values())
    print(f"{a.spec}: {n_vis} visible GT agents, {sum(cause.values())} missed (threshold {thr}, inclusive {inclusive})")
    for k, v in cause.most_common():
        print(f"  {v:5d}  {k}")
    print("  missed / visible by class:", ", ".join(f"{k} {miss_cls[k]}/{all_cls[k]}" for k in all_cls))
    if far:
        arr = np.array([f[1:] for f in far], float)
        print(f"  the 2-4 m misses: {dict(Counter(f[0] for f in far))}")
        print(
            f"    GT length (m) median {np.median(arr[:, 0]):.1f}; share drawn median {np.median(arr[:, 1]):.2f}; "
            f"drawn centroid offset (m) median {np.nanmedian(arr[:, 2]):.2f}"
        )


if __name__ == "__main__":
    main()
