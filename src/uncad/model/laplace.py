"""The Laplace map-point likelihood of MUE (UncAD §3.2): the scale activation and the NLL.

Each predicted map coordinate is a Laplace distribution ``Laplace(mu, b)``; the head predicts a
pre-activation ``h`` per coordinate and ``b = clamp(softplus(h), b_min, b_max)``. The head works
in normalised ROI units (``[0, 1]`` along each axis) and converts to metres only at its output.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def laplace_scale(h: Tensor, b_min: float, b_max: float) -> Tensor:
    """``b = clamp(softplus(h), b_min, b_max)``, element-wise, same shape as ``h``.

    ``softplus`` is linear above its threshold, so huge ``h`` stays finite; outside the clamp
    range the gradient is exactly zero (never NaN).
    """
    return F.softplus(h).clamp(b_min, b_max)


def inverse_softplus(b: float) -> float:
    """Pre-activation ``h`` with ``softplus(h) = b`` (to initialise the scale head's bias)."""
    if b <= 0:
        raise ValueError(f"inverse_softplus.b: expected > 0, got {b}")
    return b + math.log(-math.expm1(-b))


def laplace_nll(x: Tensor, mu: Tensor, b: Tensor) -> Tensor:
    """Element-wise negative log-likelihood ``log(2 b) + |x - mu| / b`` (broadcasting shapes).

    Equals ``-torch.distributions.Laplace(mu, b).log_prob(x)``; sum it over coordinates and
    points yourself. Units of ``x``, ``mu`` and ``b`` must agree; the value shifts by
    ``log(scale)`` per coordinate when the units change; gradients w.r.t. network parameters
    do not.
    """
    return torch.log(2.0 * b) + (x - mu).abs() / b


__all__ = ["laplace_scale", "laplace_nll", "inverse_softplus"]
