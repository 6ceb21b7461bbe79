"""The prediction file: any planner's saved outputs, read, written and scored against a data split.

``uncad evaluate`` (:mod:`uncad.evaluate_file`) is the command over :func:`load_predictions`,
:func:`evaluate_predictions` and :func:`write_evaluation`; ``uncad eval --save-predictions``
writes the file with :func:`save_predictions`.

Prediction file (``.npz``, written e.g. with ``np.savez``)::

    sample_id   [N] str           Sample.meta.sample_id of each row (unique)
    plan        [N, T, 2] float   planned positions at 0.5 ... 3.0 s, metres
    frame       () str, optional  "ego" (default: x forward, y left) or "lidar" (nuScenes
                                  LIDAR_TOP planning frame: x right, y forward)
    map_points  [N, M, P, 2] float, optional  predicted map polylines (same frame as plan)
    map_scores  [N, M, 3] float, optional     class probabilities (divider, ped_crossing, boundary)
    map_scale   [N, M, P, 2] float, optional  Laplace scale b per point, metres (for calibration)
    agent_boxes [N, A, 5] float, optional     detected agents (x, y, yaw, length, width), same frame
    agent_scores [N, A, C] float, optional    their class probabilities in [0, 1] (AgentClass order)
    agent_score_threshold () float, optional  detection score the recall/precision count at
                                              (default 0.4, VAD's UCAS threshold)
    agent_score_inclusive () bool, optional   score >= threshold (True) or > threshold (False, default)
    agent_motion [N, A, K, T, 2] float, optional  their K motion modes: absolute future centres at
                                              0.5 ... 3.0 s, same frame (needs agent_boxes)
    agent_motion_logits [N, A, K] float, optional the modes' logits (top-1 = the highest; with agent_motion)
    agent_velocity [N, A, 2] float, optional  their current velocity, m/s, same frame (needs agent_motion)

Written by ``uncad eval --save-predictions`` (:func:`save_predictions`), which adds fields ``uncad
evaluate`` does not score: ``command`` [N], ``selected`` [N] candidate index, ``top_plan`` [N, T, 2]
(the top-scored candidate, not rescored by the selection's checks), ``candidates`` [N, 3, K, T, 2] and ``candidate_logits``
[N, 3, K] (every plan candidate per command, as the plan head gave them) and ``scored_candidates``
[N, K, T, 2] (the command's candidates as the selection scored them: moved into their lane with
the planners' lane keeping; ``plan`` is ``scored_candidates[i, selected[i]]``, ``top_plan`` one
of them too). With agents, the report gets a ``detection``
section (:mod:`uncad.metrics.detection`; which GT agents are visible is read from the split's
own rasters, so give the same ``--perception`` as the run that made the file). Files without
the agent fields (the older format) are read as before. With agent motion, the report gets a
``motion`` section (:mod:`uncad.metrics.motion`: ADE / FDE of the matched agents beside the
no-learning references; ``velocity_error`` with ``agent_velocity``); files without it are read
as before.

Every sample of the split must have a prediction unless ``allow_missing`` (``--allow-missing``) is given (then the
missing ones are skipped and counted); a prediction whose id is not in the split is an error.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .errors import DataError
from .geometry import lidar_to_ego, lidar_yaw_to_ego
from .metrics.calibration import CalibrationResult, calibration, match_points, plot_reliability
from .metrics.detection import DetectionConfig, detection_metrics, gt_visibility
from .metrics.map import map_ap
from .metrics.motion import gt_motion, motion_metrics
from .metrics.planning import PlanningMetricConfig, PlanningTargets
from .metrics.registry import compute_metrics
from .metrics.report import UNITS, calibration_section, map_ap_section, motion_section, perception_table
from .metrics.results import Protocol
from .metrics.tables import aggregate_all, format_table
from .safe_io import check_npz

FRAMES = ("ego", "lidar")
MAX_ABS_VALUE = 1e4  # no plan point, map point or scale is 10 km away


@dataclass(frozen=True)
class PredictionFile:
    """A validated prediction file, converted to the ego frame (see the module doc for fields)."""

    path: str
    sample_id: tuple
    plan: np.ndarray
    map_points: Optional[np.ndarray] = None
    map_scores: Optional[np.ndarray] = None
    map_scale: Optional[np.ndarray] = None
    agent_boxes: Optional[np.ndarray] = None
    agent_scores: Optional[np.ndarray] = None
    agent_score_threshold: float = 0.4
    agent_score_inclusive: bool = False
    agent_motion: Optional[np.ndarray] = None
    agent_motion_logits: Optional[np.ndarray] = None
    agent_velocity: Optional[np.ndarray] = None


def _field(data, path, name, ndim, last=None, n=None) -> np.ndarray:
    a = np.asarray(data[name])
    if a.ndim != ndim or (last is not None and a.shape[-1] != last) or (n is not None and a.shape[0] != n):
        want = f"{ndim} dims" + (f" ending in {last}" if last is not None else "") + (f" with {n} rows" if n is not None else "")
        raise DataError(path, name, want, a.shape)
    if a.dtype.kind not in "fiu":
        raise DataError(path, name, "a numeric array", a.dtype)
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise DataError(path, name, "finite values", "NaN or inf")
    if a.size and np.abs(a).max() > MAX_ABS_VALUE:  # 1e155 m scored "n/a", 3e38 m a number
        raise DataError(path, name, f"physical values (|x| <= {MAX_ABS_VALUE:g}: metres, scales, probabilities)", f"{np.abs(a).max():.3g}")
    return a


# long: the checks of every field and of the fields against each other, in the order the module doc lists them
def load_predictions(path: str | Path) -> PredictionFile:
    """Read and validate a prediction ``.npz`` (module doc); lidar-frame files become ego frame."""
    path = Path(path)
    if not path.exists():  # a FIFO or device is refused by check_npz below
        raise DataError(path, "predictions", "an existing .npz file", "no such file")
    # Truncated or garbage archives fail on open or on the first read of a member (BadZipFile,
    # zlib.error, EOFError), object arrays on their read (ValueError: no pickle allowed).
    unreadable = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error)
    # sizes from the zip/npy headers, before anything is inflated
    check_npz(
        path,
        lambda expected, got: DataError(path, "predictions", expected, got),
        unreadable="an .npz written by numpy without pickled objects",
    )
    try:
        data = np.load(path, allow_pickle=False)
    except unreadable as exc:
        raise DataError(path, "predictions", "an .npz written by numpy without pickled objects", type(exc).__name__) from None
    try:
        with data:
            for name in ("sample_id", "plan"):
                if name not in data.files:
                    raise DataError(path, name, "a field of the prediction file", "missing")
            ids = data["sample_id"]
            if ids.ndim != 1 or ids.dtype.kind not in "US":
                raise DataError(path, "sample_id", "a 1-D array of strings", f"{ids.dtype} {ids.shape}")
            ids = tuple(str(x) for x in ids)
            if len(set(ids)) != len(ids):
                dup = next(x for x in ids if ids.count(x) > 1)
                raise DataError(path, "sample_id", "unique ids", f"{dup!r} twice")
            n = len(ids)
            plan = _field(data, path, "plan", 3, 2, n)
            frame = str(data["frame"]) if "frame" in data.files else "ego"
            if frame not in FRAMES:
                raise DataError(path, "frame", "'ego' or 'lidar'", repr(frame))
            mp = _field(data, path, "map_points", 4, 2, n) if "map_points" in data.files else None
            ms = _field(data, path, "map_scores", 3, 3, n) if "map_scores" in data.files else None
            mb = _field(data, path, "map_scale", 4, 2, n) if "map_scale" in data.files else None
            ab = _field(data, path, "agent_boxes", 3, 5, n) if "agent_boxes" in data.files else None
            asc = _field(data, path, "agent_scores", 3, None, n) if "agent_scores" in data.files else None
            thr = float(_field(data, path, "agent_score_threshold", 0)) if "agent_score_threshold" in data.files else 0.4
            inclusive = bool(np.asarray(data["agent_score_inclusive"])) if "agent_score_inclusive" in data.files else False
            am = _field(data, path, "agent_motion", 5, 2, n) if "agent_motion" in data.files else None
            aml = _field(data, path, "agent_motion_logits", 3, None, n) if "agent_motion_logits" in data.files else None
            av = _field(data, path, "agent_velocity", 3, 2, n) if "agent_velocity" in data.files else None
    except DataError:
        raise
    except unreadable as exc:
        raise DataError(
            path, "predictions", "an .npz written by numpy without pickled objects", f"{type(exc).__name__}: {str(exc)[:60]}"
        ) from None
    if (mp is None) != (ms is None):
        raise DataError(path, "map_points/map_scores", "both or neither", "only one of them")
    if mp is not None and ms.shape[1] != mp.shape[1]:
        raise DataError(path, "map_scores", f"{mp.shape[1]} queries like map_points", ms.shape)
    if mb is not None and (mp is None or mb.shape != mp.shape):
        raise DataError(path, "map_scale", f"the shape of map_points {None if mp is None else mp.shape}", mb.shape)
    if mb is not None and not (mb > 0).all():
        raise DataError(path, "map_scale", "positive Laplace scales (metres)", "values <= 0")
    if (ab is None) != (asc is None):
        raise DataError(path, "agent_boxes/agent_scores", "both or neither", "only one of them")
    if ab is not None and asc.shape[:2] != ab.shape[:2]:
        raise DataError(path, "agent_scores", f"[N, {ab.shape[1]}, C] like agent_boxes", asc.shape)
    if asc is not None and asc.size and not ((asc >= 0) & (asc <= 1)).all():
        raise DataError(path, "agent_scores", "class probabilities in [0, 1]", "values outside")
    if (am is None) != (aml is None):
        raise DataError(path, "agent_motion/agent_motion_logits", "both or neither", "only one of them")
    if am is not None and ab is None:
        raise DataError(path, "agent_motion", "agent_boxes and agent_scores beside it (the agents it belongs to)", "no agent_boxes")
    if am is not None and am.shape[1] != ab.shape[1]:
        raise DataError(path, "agent_motion", f"[N, {ab.shape[1]}, K, T, 2] like agent_boxes", am.shape)
    if am is not None and aml.shape != am.shape[:3]:
        raise DataError(path, "agent_motion_logits", f"{list(am.shape[:3])} like agent_motion", aml.shape)
    if am is not None and 0 in am.shape[2:4]:
        raise DataError(path, "agent_motion", "at least one mode and one future step", am.shape)
    if av is not None and am is None:
        raise DataError(path, "agent_velocity", "agent_motion beside it (velocity is scored with the motion)", "no agent_motion")
    if av is not None and av.shape[:2] != ab.shape[:2]:
        raise DataError(path, "agent_velocity", f"[N, {ab.shape[1]}, 2] like agent_boxes", av.shape)
    if frame == "lidar":
        plan = lidar_to_ego(plan)
        if mp is not None:
            mp = lidar_to_ego(mp)
        if mb is not None:
            mb = mb[..., ::-1].copy()  # scales are magnitudes: the axes swap, the sign does not matter
        if ab is not None:
            ab = np.concatenate([lidar_to_ego(ab[..., :2]), lidar_yaw_to_ego(ab[..., 2:3]), ab[..., 3:]], -1)
        if am is not None:
            am = lidar_to_ego(am)
        if av is not None:
            av = lidar_to_ego(av)  # a rotation: velocities turn like positions
    return PredictionFile(str(path), ids, plan, mp, ms, mb, ab, asc, thr, inclusive, am, aml, av)


def save_predictions(pred, path: str | Path) -> Path:
    """Write :class:`uncad.planner_output.PlannerOutput` as a prediction ``.npz`` (module doc; ego frame):
    plan, map, agents (boxes, scores, motion modes, velocity) and every candidate, the arrays as
    the planner produced them (float32)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = {
        "sample_id": np.array([str(x) for x in pred.sample_ids]),
        "plan": pred.traj,
        "frame": np.array("ego"),
        "command": pred.command,
        "selected": pred.selected,
        "top_plan": pred.top,
    }
    optional = {
        "map_points": pred.map_points,
        "map_scores": pred.map_scores,
        "map_scale": pred.map_scale,
        "candidates": pred.candidates,
        "candidate_logits": pred.candidate_logits,
        "scored_candidates": pred.scored_candidates,
        "agent_boxes": pred.agent_boxes,
        "agent_scores": pred.agent_scores,
        "agent_motion": pred.agent_motion,
        "agent_motion_logits": pred.agent_motion_logits,
        "agent_velocity": pred.agent_velocity,
    }
    fields.update({k: v for k, v in optional.items() if v is not None})
    if pred.agent_boxes is not None:
        fields["agent_score_threshold"] = np.array(float(pred.agent_score_threshold))
        fields["agent_score_inclusive"] = np.array(bool(pred.agent_score_inclusive))
    with open(path, "wb") as f:  # a file object: np.savez would append ".npz" to a name without it
        np.savez(f, **fields)
    return path


@dataclass(frozen=True)
class Evaluation:
    """What ``uncad evaluate`` computed: ``report`` is JSON-ready; ``aggregates`` are the table
    rows; ``results`` the per-sample :class:`MetricResult` per metric; ``calibration`` the
    :class:`CalibrationResult` when map scales were given."""

    report: dict
    aggregates: list
    results: dict
    calibration: Optional[CalibrationResult] = None


# long: one section per optional field group (plan, map, calibration, agents, motion), each a few lines of matching rows
def evaluate_predictions(
    pred: PredictionFile,
    samples: Sequence,
    protocols: Sequence[str] = ("stp3", "uniad"),
    metrics: Sequence[str] | None = None,
    allow_missing: bool = False,
    cfg: PlanningMetricConfig = PlanningMetricConfig(),
) -> Evaluation:
    """Score ``pred`` against ``samples`` (list of :class:`uncad.scene.Sample`): planning metrics
    under each protocol with their counts, plus map AP and calibration when present."""
    by_id = {s.meta.sample_id: s for s in samples}
    unknown = [x for x in pred.sample_id if x not in by_id]
    if unknown:
        raise DataError(pred.path, "sample_id", "ids of samples in the data split", f"{len(unknown)} unknown, e.g. {unknown[0]!r}")
    row = {x: i for i, x in enumerate(pred.sample_id)}
    kept = [s for s in samples if s.meta.sample_id in row]
    missing = len(samples) - len(kept)
    if missing and not allow_missing:
        first = next(s.meta.sample_id for s in samples if s.meta.sample_id not in row)
        raise DataError(
            pred.path, "sample_id", "a prediction for every sample of the split (or --allow-missing)", f"{missing} missing, e.g. {first!r}"
        )
    if not kept:
        raise DataError(pred.path, "sample_id", "at least one sample of the split", "none")
    idx = np.array([row[s.meta.sample_id] for s in kept])
    targets = PlanningTargets.from_targets([s.targets for s in kept], [s.meta.sample_id for s in kept])
    if pred.plan.shape[1] != targets.num_steps:
        raise DataError(pred.path, "plan", f"{targets.num_steps} future steps like the split's samples", pred.plan.shape[1])
    results = compute_metrics(pred.plan[idx], targets, metrics, cfg)
    aggs = aggregate_all(results, [Protocol(p) for p in protocols])
    report: dict = {
        "units": UNITS,
        "predictions": pred.path,
        "num_samples_in_split": len(samples),
        "num_predictions": len(pred.sample_id),
        "num_evaluated": len(kept),
        "num_missing_predictions": missing,
        "frame": "ego (x forward, y left, metres)",
        "metrics": [a.to_dict() for a in aggs],
    }
    cal = None
    if pred.map_points is not None:
        gt_pts = [s.targets.map_points for s in kept]
        gt_cls = [s.targets.map_cls for s in kept]
        report["map_ap"] = map_ap(pred.map_points[idx], pred.map_scores[idx], gt_pts, gt_cls).to_dict()
        if pred.map_scale is not None:
            cal = calibration(match_points(pred.map_points[idx], pred.map_scale[idx], pred.map_scores[idx], gt_pts, gt_cls))
            report["calibration"] = cal.to_dict()
    if pred.agent_boxes is not None:
        visible = gt_visibility(kept)
        dcfg = DetectionConfig(
            score_threshold=pred.agent_score_threshold, score_inclusive=pred.agent_score_inclusive, num_classes=pred.agent_scores.shape[-1]
        )
        det = detection_metrics(
            pred.agent_boxes[idx],
            pred.agent_scores[idx],
            [s.targets.agent_boxes for s in kept],
            [s.targets.agent_cls for s in kept],
            visible,
            dcfg,
        ).to_dict()
        if visible is None:
            det["recall_2m"], det["num_gt_visible"] = None, None
        report["detection"] = det
        if pred.agent_motion is not None:
            if pred.agent_motion.shape[3] < targets.num_steps:
                raise DataError(
                    pred.path,
                    "agent_motion",
                    f"at least {targets.num_steps} future steps like the split's samples",
                    pred.agent_motion.shape[3],
                )
            report["motion"] = motion_metrics(
                pred.agent_boxes[idx],
                pred.agent_scores[idx],
                pred.agent_motion[idx],
                pred.agent_motion_logits[idx],
                *gt_motion(kept),
                pred_velocity=None if pred.agent_velocity is None else pred.agent_velocity[idx],
                detection=dcfg,
            ).to_dict()
    return Evaluation(report, aggs, results, cal)


def write_evaluation(evaluation: Evaluation, out: str | Path) -> list[Path]:
    """Write ``metrics.json`` and ``metrics.md`` (and ``reliability.png`` with calibration)."""
    report = evaluation.report
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    written.append(out / "metrics.json")
    md = [
        f"# uncad evaluate: {Path(report['predictions']).name}",
        "",
        f"Samples scored: {report['num_evaluated']} of {report['num_samples_in_split']} in the split "
        f"({report['num_missing_predictions']} without a prediction). Frame: ego. CR = ST-P3/VAD occupancy grid, "
        "CR box = SparseDrive oriented boxes; DACR = the UncAD authors' axis-aligned footprint. See docs/metrics.md.",
        "",
        format_table(evaluation.aggregates),
    ]
    if "map_ap" in report:
        md += map_ap_section(report["map_ap"])
    if "calibration" in report:
        md += calibration_section(report["calibration"])
        written.append(plot_reliability(evaluation.calibration, out / "reliability.png"))
        md += ["", "![reliability](reliability.png)"]
    if "detection" in report:
        md += ["", "## Agent detection", "", perception_table({Path(report["predictions"]).name: {"detection": report["detection"]}})]
    if "motion" in report:
        md += motion_section(report["motion"])
    (out / "metrics.md").write_text("\n".join(md) + "\n")
    written.append(out / "metrics.md")
    return written


__all__ = [
    "FRAMES",
    "MAX_ABS_VALUE",
    "PredictionFile",
    "load_predictions",
    "save_predictions",
    "Evaluation",
    "evaluate_predictions",
    "write_evaluation",
]
