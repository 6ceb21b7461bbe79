"""Does the calibration of b carry to a log it was not fitted on? (docs/results.md, "Round 16")

``uncad calibrate`` fits one factor per map class on the training logs' ego samples (the 63.2 %
quantile of |error| / b). This diagnostic fits it leaving one training log out at a time, on
the other logs' ego samples (``ego``, as shipped), their vehicle views (``views``) or both, and
pools the coverage of the held-out logs' ego samples at 1 / 2 / 3·b: the deviation from the
nominal 63.2 / 86.5 / 95.0 % for dividers and boundaries. The factors fitted on every log are
printed too (``ego`` reproduces the checkpoint's ``map_b_scale``).

    python scripts/diagnostics/calibration_transfer.py checkpoints/vad_uncad [--views-stride 2]

One thread; ~4 min for real-train and every 2nd training view.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
import torch

from uncad import checkpoint as ck
from uncad.data.real import load_split, scene_log
from uncad.data.sources import evaluation_perception, load_data
from uncad.metrics.calibration import MatchedPoints, fit_scale, match_points
from uncad.scene import MapClass
from uncad.scoring import EvalConfig, predict

KS = (1, 2, 3)
CLASSES = (MapClass.DIVIDER, MapClass.BOUNDARY)


def matched_by_log(model, state: dict, spec: str, stride: int) -> dict[str, MatchedPoints]:
    """The matched points of ``spec`` (every ``stride``-th sample), per training log, raw b."""
    log_of = {s.metadata.scene_id: scene_log(s) for s in load_split("real-train")}
    samples = load_data(spec, perception=evaluation_perception("clear", [state]))[::stride]
    pred = predict(model, samples, 16)
    logs = np.array([log_of[x.meta.scene_id.split("~")[0]] for x in samples])
    cfg = EvalConfig().calibration
    out = {}
    for log in np.unique(logs):
        i = np.where(logs == log)[0]
        gt_pts, gt_cls = [samples[j].targets.map_points for j in i], [samples[j].targets.map_cls for j in i]
        out[str(log)] = match_points(pred.map_points[i], pred.map_scale[i], pred.map_scores[i], gt_pts, gt_cls, cfg)
    return out


def pooled(parts: list[MatchedPoints]) -> MatchedPoints:
    return MatchedPoints(*(np.concatenate([getattr(m, f) for m in parts]) for f in ("err", "scale", "cls")))


def held_out_deviation(ego: dict, views: dict, source: str) -> dict:
    """Per class, the pooled held-out coverage minus nominal (points) at each k of KS."""
    hits = {c: np.zeros(len(KS)) for c in CLASSES}
    total = {c: 0 for c in CLASSES}
    for log in ego:
        rest = [x for x in ego if x != log]
        fit_on = ([ego[x] for x in rest] if source != "views" else []) + ([views[x] for x in rest if x in views] if source != "ego" else [])
        factor = np.asarray(fit_scale(pooled(fit_on)))
        m = ego[log]
        z = np.abs(m.err) / np.maximum(m.scale * factor[m.cls][:, None], 1e-9)
        for c in CLASSES:
            zc = z[m.cls == int(c)].ravel()
            hits[c] += [(zc <= k).sum() for k in KS]
            total[c] += zc.size
    return {c: [100 * h / max(total[c], 1) - 100 * (1 - math.exp(-k)) for h, k in zip(hits[c], KS)] for c in CLASSES}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--views-stride", type=int, default=2, help="every n-th training view (default 2)")
    a = p.parse_args()
    if a.views_stride < 1:
        raise SystemExit(f"--views-stride: expected an integer >= 1, got {a.views_stride}")
    torch.set_num_threads(1)
    model, state = ck.load_registered_model(ck.resolve(a.checkpoint))
    if not getattr(model.config, "mue", False):
        raise SystemExit(f"{a.checkpoint}: expected a model with the MUE Laplace map head (mue=True)")
    model.config = dataclasses.replace(model.config, map_b_scale=(1.0, 1.0, 1.0))  # the fit starts from the raw b
    ego = matched_by_log(model, state, "real-train", 1)
    views = matched_by_log(model, state, "views:real-train", a.views_stride)
    print(
        f"{a.checkpoint}: {len(ego)} training logs held out in turn; coverage deviation (points) at 1 / 2 / 3 b of the held-out ego samples"
    )
    for source in ("ego", "views", "both"):
        dev = held_out_deviation(ego, views, source)
        every = ([ego[x] for x in ego] if source != "views" else []) + ([views[x] for x in views] if source != "ego" else [])
        text = "; ".join(f"{c.name.lower()} " + " / ".join(f"{v:+.1f}" for v in dev[c]) for c in CLASSES)
        print(f"fit on {source:5s}: {text}; factors on every log {[round(v, 4) for v in fit_scale(pooled(every))]}")


if __name__ == "__main__":
    main()
