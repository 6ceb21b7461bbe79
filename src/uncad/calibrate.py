"""``uncad calibrate``: post-hoc temperature of the MUE Laplace scale b, fitted on training data.

A map head trained by the Laplace NLL can end up with the right *shape* of uncertainty but the
wrong width (on real-val the shipped heads cover 84 % of GT coordinates at 1 b, against the
nominal 63.2 %). One factor per map class rescales the reported b: the 63.2 % quantile of
``|error| / b`` over the matched coordinates of that class on the *training* split
(:func:`uncad.metrics.calibration.fit_scale`), stored as the planner setting ``map_b_scale``
(applied to the output b in eval mode; training, the NLL and the uncertainty encoder's input
are untouched, see :class:`uncad.model.families.PlannerConfig`). The checkpoint is rewritten with
the new setting and its weights unchanged::

    uncad calibrate checkpoints/vad_uncad --data real-train

Fitting it on the data a model is evaluated on would be tuning on the test set: the command
refuses the validation split.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from . import checkpoint as ck
from .data.sources import evaluation_perception, load_data
from .data.splits import check_training_spec
from .errors import ConfigError
from .metrics.calibration import fit_scale, match_points
from .scoring import EvalConfig, predict


def fit_checkpoint(folder: str | Path, data: str = "real-train", out: str | Path | None = None, batch_size: int = 16) -> tuple[list, Path]:
    """Fit ``map_b_scale`` (one factor per map class) of the checkpoint ``folder`` on ``data`` and
    write the checkpoint to ``out`` (default: in place). Returns ``(factors, written folder)``;
    they replace any factors the checkpoint had (the fit always starts from the raw b)."""
    check_training_spec(data)
    folder = ck.resolve(folder)
    model, state = ck.load_registered_model(folder)
    if not getattr(model.config, "mue", False):
        raise ConfigError(f"{folder}: expected a model with the MUE Laplace map head (mue=True), got {state['model']['name']}")
    old = list(model.config.map_b_scale)
    model.config = dataclasses.replace(model.config, map_b_scale=(1.0, 1.0, 1.0))  # fit on the raw b
    samples = load_data(data, perception=evaluation_perception("clear", [state]))  # the raster uncad eval scores it on
    pred = predict(model, samples, batch_size)
    cfg = EvalConfig().calibration
    matched = match_points(
        pred.map_points, pred.map_scale, pred.map_scores, [s.targets.map_points for s in samples], [s.targets.map_cls for s in samples], cfg
    )
    scale = [min(4.0, max(0.25, round(v, 4))) for v in fit_scale(matched)]
    model.config = dataclasses.replace(model.config, map_b_scale=scale)
    record = {"data": data, "scale": scale, "previous_scale": old, "matched_coordinates": int(matched.err.size)}
    dest = ck.rewrite_checkpoint(folder, model, state, dest=out, overrides={"map_b_scale": scale}, extra={"b_calibration": record})
    return scale, dest


def _cmd(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    scale, dest = fit_checkpoint(args.checkpoint, args.data, args.out or None)
    print(f"map_b_scale (divider, crossing, boundary) = {scale} (63.2 % quantile of |error| / b on {args.data}); wrote {dest}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit the post-hoc scale of the MUE uncertainty b on training data",
        description=__doc__.split("\n\n")[0] + " Rewrites the checkpoint (or writes --out) with map_b_scale set.",
    )
    p.add_argument("checkpoint", help="checkpoint folder of a model with the MUE head")
    p.add_argument("--data", default="real-train", help="training split to fit on (never the evaluation split)")
    p.add_argument("--out", default="", help="write the calibrated checkpoint here instead of in place")
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=_cmd)


__all__ = ["fit_checkpoint"]
