"""An exponential moving average of a model's weights (``optim.ema_decay``), the weights a run
validates and saves.

The optimiser steps the *online* weights as always; after each step the average moves towards
them, ``avg <- d * avg + (1 - d) * online`` with ``d = min(decay, (1 + step) / (10 + step))`` (the
usual warm-up, so the first steps do not drag the random initialisation along). Integer buffers
are copied, not averaged. Validation and every checkpoint see the average: ``model.safetensors``
holds it, so ``uncad eval`` and every post-step read it like any other weights, and the online
weights travel in ``optim.safetensors`` under ``online/`` so that a resumed run continues
exactly where it stopped.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator, Optional

import torch

ONLINE_PREFIX = "online/"


class WeightAverage:
    """The running average of ``model``'s state dict, started from its current weights."""

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"decay: expected a number in (0, 1), got {decay!r}")
        self.decay = float(decay)
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def rate(self, step: int) -> float:
        """The weight the average keeps at optimiser step ``step`` (1-based)."""
        return min(self.decay, (1.0 + step) / (10.0 + step))

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = self.rate(step)
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if s.dtype.is_floating_point:
                s.mul_(d).add_(v.detach().to(s.dtype), alpha=1.0 - d)
            else:
                s.copy_(v)

    @contextmanager
    def applied(self, model: torch.nn.Module) -> Iterator[dict[str, torch.Tensor]]:
        """Inside the block ``model`` holds the average; it yields the online weights (copies),
        which are put back on leaving, whatever happens inside."""
        online = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.shadow)
        try:
            yield online
        finally:
            model.load_state_dict(online)


def online_tensors(online: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The online weights as the entries :func:`uncad.checkpoint.save_checkpoint` adds to its
    training state."""
    return {ONLINE_PREFIX + k: v for k, v in online.items()}


def online_from(tensors: dict[str, torch.Tensor]) -> Optional[dict[str, torch.Tensor]]:
    """The online weights a training state holds, or None (a run saved without an average)."""
    found = {k[len(ONLINE_PREFIX) :]: v for k, v in tensors.items() if k.startswith(ONLINE_PREFIX)}
    return found or None
