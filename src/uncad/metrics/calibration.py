"""Calibration of the map head's per-point Laplace uncertainty, on matched elements.

For a Laplace(mu, b) prediction of one coordinate with error ``e = x_gt - mu``:

* NLL per coordinate: ``log(2 b) + |e| / b`` (nats), reported per class;
* coverage: ``P(|e| <= k b) = 1 - exp(-k)`` for a calibrated head; the empirical fraction is
  reported for k = 1, 2, 3 beside the nominal 0.632 / 0.865 / 0.950;
* reliability: points binned by predicted ``b`` (quantile bins over x and y coordinates pooled);
  for a calibrated head the mean ``|e|`` in a bin equals the mean ``b`` (``E|e| = b``).

Matching: per sample and class, predictions (score >= ``min_score``) are assigned to GT elements
one-to-one by the Hungarian algorithm on the mean point-wise L1 distance, minimised over the GT's
equivalent point orders (both directions; for closed outlines also every start point), the order
MUE's loss is trained with. Pairs farther than ``max_match_distance`` (mean per-point Euclidean
distance, metres) are dropped. Errors are then taken point by point in that order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import ContractError
from ..scene import MapClass
from .results import RATE, json_float


@dataclass(frozen=True)
class CalibrationConfig:
    """min_score: class probability a prediction needs to take part; max_match_distance: metres;
    ks: coverage multiples of b; num_bins: reliability bins; closed_classes: classes whose GT
    elements are closed outlines (every start point is an equivalent order)."""

    min_score: float = 0.3
    max_match_distance: float = 1.5
    ks: tuple = (1.0, 2.0, 3.0)
    num_bins: int = 10
    closed_classes: tuple = (int(MapClass.PED_CROSSING),)


def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def equivalent_orders(points: np.ndarray, closed: bool) -> np.ndarray:
    """All point orders ``[S, P, 2]`` of a GT element ``[P, 2]`` that describe the same shape.

    Open polylines: forward and reversed. Closed outlines: every start point in both directions
    (when the first point is repeated at the end, as :func:`uncad.geometry.resample_polyline`
    makes them, the orders keep that closing point).
    """
    if not closed:
        return np.stack([points, points[::-1]])
    repeated = bool(np.allclose(points[0], points[-1]))
    ring = points[:-1] if repeated else points
    n = len(ring)
    idx = (np.arange(n)[:, None] + np.arange(n)[None, :]) % n  # [n starts, n]
    out = np.concatenate([ring[idx], ring[::-1][idx]])
    return np.concatenate([out, out[:, :1]], axis=1) if repeated else out


@dataclass(frozen=True)
class MatchedPoints:
    """Errors and scales of matched points: err, scale [N_pts, 2] metres; cls [N_pts]."""

    err: np.ndarray
    scale: np.ndarray
    cls: np.ndarray


def match_points(
    pred_points: Any,
    pred_scale: Any,
    pred_scores: Any,
    gt_points: Sequence[np.ndarray],
    gt_cls: Sequence[np.ndarray],
    config: CalibrationConfig = CalibrationConfig(),
) -> MatchedPoints:
    """Match predictions to GT (see module doc) and return point-wise errors and scales.

    pred_points, pred_scale [B, M, P, 2] metres; pred_scores [B, M, C] probabilities;
    gt_points: B arrays [G_b, P, 2]; gt_cls: B arrays [G_b].
    """
    pts, scale, scores = (_np(x).astype(np.float64) for x in (pred_points, pred_scale, pred_scores))
    if pts.shape != scale.shape or pts.ndim != 4 or scores.shape[:2] != pts.shape[:2]:
        raise ContractError(
            "calibration: expected pred_points/pred_scale [B, M, P, 2] and pred_scores [B, M, C], "
            f"got {pts.shape}, {scale.shape}, {scores.shape}"
        )
    if not (np.isfinite(pts).all() and np.isfinite(scale).all() and (scale > 0).all()):
        raise ContractError("calibration: pred_scale: expected finite positive Laplace scales b (metres), got NaN, inf or <= 0")
    errs, scs, cls_out = [], [], []
    for i in range(len(pts)):  # per sample; matching itself is a small assignment problem
        g_pts = np.asarray(gt_points[i], dtype=np.float64)
        g_cls = np.asarray(gt_cls[i], dtype=np.int64)
        if g_pts.ndim != 3 or (len(g_pts) and g_pts.shape[1] != pts.shape[2]):
            raise ContractError(f"calibration: gt_points[{i}]: expected [G, {pts.shape[2]}, 2], got {g_pts.shape}")
        for c in np.unique(g_cls):
            q = np.flatnonzero(scores[i, :, c] >= config.min_score)
            g = np.flatnonzero(g_cls == c)
            if not len(q):
                continue
            orders = [equivalent_orders(g_pts[j], int(c) in config.closed_classes) for j in g]  # each [S, P, 2]
            s_max = max(len(o) for o in orders)
            orders = np.stack([np.concatenate([o, np.repeat(o[:1], s_max - len(o), 0)]) for o in orders])  # [G, S, P, 2]
            l1 = np.abs(pts[i, q][:, None, None] - orders[None]).sum(-1).mean(-1)  # [Q, G, S]
            best = l1.argmin(-1)  # [Q, G]
            cost = np.take_along_axis(l1, best[..., None], -1)[..., 0]
            rows, cols = linear_sum_assignment(cost)
            for r, col in zip(rows, cols):
                gt_ordered = orders[col, best[r, col]]
                e = gt_ordered - pts[i, q[r]]
                if np.linalg.norm(e, axis=-1).mean() <= config.max_match_distance:
                    errs.append(e)
                    scs.append(scale[i, q[r]])
                    cls_out.append(np.full(len(e), int(c)))
    if not errs:
        return MatchedPoints(np.zeros((0, 2)), np.ones((0, 2)), np.zeros(0, np.int64))
    return MatchedPoints(np.concatenate(errs), np.concatenate(scs), np.concatenate(cls_out))


@dataclass(frozen=True)
class CalibrationResult:
    """nll[class] (nats per coordinate), coverage[class][k] = (empirical, nominal),
    reliability rows (b_lo, b_hi, mean_b, mean_abs_err, count), num_points[class]."""

    nll: dict
    coverage: dict
    reliability: list
    num_points: dict

    def to_dict(self) -> dict:
        return {
            "units": {"nll": "nats per coordinate", "coverage": RATE, "reliability": "m"},
            "nll": {c: json_float(v) for c, v in self.nll.items()},
            "coverage": {
                c: {str(k): {"empirical": json_float(e), "nominal": float(n)} for k, (e, n) in d.items()} for c, d in self.coverage.items()
            },
            "reliability": [
                dict(zip(("b_lo", "b_hi", "mean_b", "mean_abs_err", "count"), (float(a), float(b), float(m), float(e), int(n))))
                for a, b, m, e, n in self.reliability
            ],
            "num_points": dict(self.num_points),
        }


def calibration(
    matched: MatchedPoints, config: CalibrationConfig = CalibrationConfig(), num_classes: int = len(MapClass)
) -> CalibrationResult:
    """NLL, coverage and reliability of matched points (see module doc); "all" pools classes."""
    e, b = np.abs(matched.err), matched.scale
    nll, cov, counts = {}, {}, {}
    groups = {MapClass(c).name.lower(): matched.cls == c for c in range(num_classes)}
    groups["all"] = np.ones(len(e), bool)
    for name, sel in groups.items():
        counts[name] = int(sel.sum())
        if not sel.any():
            nll[name] = float("nan")
            cov[name] = {k: (float("nan"), 1 - np.exp(-k)) for k in config.ks}
            continue
        nll[name] = float((np.log(2 * b[sel]) + e[sel] / b[sel]).mean())
        cov[name] = {k: (float((e[sel] <= k * b[sel]).mean()), float(1 - np.exp(-k))) for k in config.ks}
    rel = []
    if len(e):
        fb, fe = b.ravel(), e.ravel()
        edges = np.unique(np.quantile(fb, np.linspace(0, 1, config.num_bins + 1)))
        which = np.clip(np.searchsorted(edges, fb, side="right") - 1, 0, len(edges) - 2) if len(edges) > 1 else np.zeros(len(fb), int)
        for j in range(max(len(edges) - 1, 1)):
            sel = which == j
            if sel.any():
                rel.append((edges[j], edges[min(j + 1, len(edges) - 1)], fb[sel].mean(), fe[sel].mean(), int(sel.sum())))
    return CalibrationResult(nll, cov, rel, counts)


def plot_reliability(result: CalibrationResult, path: str | Path) -> Path:
    """Save the reliability curve (mean |error| vs mean predicted b per bin) as an image."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(4, 4))
    if result.reliability:
        mb = [r[2] for r in result.reliability]
        me = [r[3] for r in result.reliability]
        top = max(max(mb), max(me)) * 1.1
        ax.plot([0, top], [0, top], "k--", lw=1, label="calibrated (E|e| = b)")
        ax.plot(mb, me, "o-", label="uncad map head")
        ax.legend(loc="upper left", fontsize=8)
    else:  # no matched point: an empty plot that says so, not an empty legend
        ax.text(0.5, 0.5, "no matched map points", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("predicted Laplace scale b (m)")
    ax.set_ylabel("mean |error| (m)")
    ax.set_title("Map uncertainty reliability")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def fit_scale(
    matched: MatchedPoints, classes: Sequence[int] = tuple(int(c) for c in MapClass), target: float = 1.0 - math.exp(-1.0)
) -> tuple[float, ...]:
    """One factor per class of ``classes`` for the predicted scales: the ``target`` quantile of
    ``|err| / b`` over the matched coordinates of that (GT) class, so that ``|err| <= s b`` holds
    for a ``target`` share of them (63.2 %, the Laplace coverage at 1 b). Post-hoc temperature
    scaling of b; fit it on training data, never on the data it is evaluated on. 1.0 for a class
    with no matched point."""
    z_all = np.abs(matched.err) / np.maximum(matched.scale, 1e-9)
    out = []
    for c in classes:
        z = z_all[matched.cls == c].ravel()
        out.append(float(np.quantile(z, target)) if z.size else 1.0)
    return tuple(out)
