"""Ego-status regression: the future from the ego history and the command alone, no sensor.

Two users share one network and one fitter:

* :mod:`uncad.baselines` ships it as the ego-status MLP baseline (AD-MLP style) that keeps every
  learned planner honest;
* the plan head's ``prior="ego_mlp"`` (:mod:`.planning`) uses a copy fitted on the training set
  as the origin of its modes, so the perception-conditioned residual starts where ego status
  alone would put the car.

Why a prior fitted apart from the planner: the ego-status part of the problem needs many
examples (on the shipped training mixture this MLP needs ~3,000 steps x 256 examples to beat
constant velocity on real-val; at the planner's 1,500 x 16 examples it loses to it), while an
example costs microseconds here and a full forward pass of the planner ~0.1 s on one core.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from ..scene import FUTURE_STEPS, Command

NUM_COMMANDS = len(Command)

HOLD_RADIUS = 0.05
"""Metres: a planned waypoint closer than this to the current pose is output exactly at it.

Why (measured, ``docs/training_recipe.md`` "The hold deadband"): the ST-P3 grid collision
truncates ``waypoint / 0.5 m + integer pattern`` to cells, so at a plan of exactly 0 the ego
box edges lie on cell borders and a displacement of a millimetre in the wrong direction adds a
whole row of cells. A stopped ego in a queue, whose neighbour is a cell away, then "collides"
with a plan that moves it 1 mm. A regression output is never exactly 0; constant velocity is.
On real-val this artefact was 16 of the 18 colliding samples of the round-2 VAD baseline. 5 cm
(a tenth of a cell) is below the first 0.5 s of any start from rest above 0.4 m/s^2; chosen on
training data (``scripts/hold_radius.py``): on the vehicle views of the training logs it halves
the grid CR (0.99 -> 0.48 %) for +2 mm of DE.
"""

MAX_HOLD_RADIUS = 0.5  # metres: a larger deadband would hold real starts from rest (one grid cell)


def hold_still(traj, radius: float = HOLD_RADIUS):
    """``traj [..., 2]`` (torch or numpy, metres, ego frame) with every waypoint whose distance to
    the origin is below ``radius`` set to exactly 0 (hold the current pose); ``radius`` 0 returns
    ``traj`` unchanged. See :data:`HOLD_RADIUS` for why."""
    if radius <= 0:
        return traj
    if isinstance(traj, torch.Tensor):
        return traj.masked_fill(torch.linalg.vector_norm(traj, dim=-1, keepdim=True) < radius, 0.0)
    t = np.asarray(traj)
    return np.where(np.linalg.norm(t, axis=-1, keepdims=True) < radius, np.zeros((), t.dtype), t)


class EgoMLP(nn.Module):
    """MLP (history [B, H, 2], command [B]) -> future [B, T, 2]; inputs and outputs in units of
    ``scale`` metres. ``history_steps`` H, ``hidden`` width of the two hidden layers."""

    family = "ego_status"

    def __init__(self, history_steps: int = 2, steps: int = FUTURE_STEPS, hidden: int = 128, scale: float = 10.0) -> None:
        super().__init__()
        self.history_steps, self.steps, self.hidden, self.scale = int(history_steps), int(steps), int(hidden), float(scale)
        self.net = nn.Sequential(
            nn.Linear(2 * self.history_steps + NUM_COMMANDS, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2 * self.steps),
        )

    def forward(self, history: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        x = torch.cat([history.flatten(1) / self.scale, nn.functional.one_hot(command.long(), NUM_COMMANDS).to(history.dtype)], 1)
        return self.net(x).view(-1, self.steps, 2) * self.scale

    def all_commands(self, history: torch.Tensor) -> torch.Tensor:
        """The future for every command: ``[B, 3, T, 2]`` (command order of :class:`Command`)."""
        b = history.shape[0]
        cmd = torch.arange(NUM_COMMANDS, device=history.device).repeat(b)
        return self(history.repeat_interleave(NUM_COMMANDS, 0), cmd).view(b, NUM_COMMANDS, self.steps, 2)


def mirror_examples(hist: np.ndarray, cmd: np.ndarray, fut: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, ...]:
    """Append every example mirrored (y -> -y, LEFT <-> RIGHT), as ``mirror_prob`` augments."""
    flip = np.array([1.0, -1.0], np.float32)
    swap = np.array([int(Command.LEFT), int(Command.RIGHT), int(Command.STRAIGHT)])  # RIGHT(0)->LEFT, LEFT(1)->RIGHT
    return (
        np.concatenate([hist, hist * flip]),
        np.concatenate([cmd, swap[cmd]]),
        np.concatenate([fut, fut * flip]),
        np.concatenate([mask, mask]),
    )


def ego_status_arrays(samples, mirror: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """history [N, H, 2], command [N], future [N, T, 2], future mask [N, T] of ``samples``
    (:class:`uncad.batch.Sample`); ``mirror`` appends every sample mirrored
    (:func:`mirror_examples`)."""
    hist = np.stack([s.inputs.ego_history for s in samples]).astype(np.float32)
    cmd = np.array([int(s.inputs.command) for s in samples], np.int64)
    fut = np.stack([s.targets.ego_future for s in samples]).astype(np.float32)
    mask = np.stack([s.targets.ego_future_mask for s in samples]).astype(bool)
    return mirror_examples(hist, cmd, fut, mask) if mirror else (hist, cmd, fut, mask)


def train_ego_mlp(
    hist: np.ndarray,
    cmd: np.ndarray,
    fut: np.ndarray,
    mask: np.ndarray,
    steps: int = 3000,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    hidden: int = 128,
    model: EgoMLP | None = None,
) -> tuple[EgoMLP, list[float]]:
    """Fit an :class:`EgoMLP` by AdamW on the masked mean L2 distance per waypoint (the DE
    metric), cosine learning-rate decay; batches drawn by a seeded generator. ``model`` fits
    that network in place (its shape must match) instead of a new one; it is first re-initialised
    from ``seed`` exactly as a new network would be, so the fit depends on the examples and the
    seed alone, never on the random state left by whatever built ``model`` (every planner of one
    seed and training mixture gets the same prior). Returns the model and the loss every 100
    steps."""
    if steps < 1 or batch_size < 1 or not len(hist):
        raise ConfigError(f"fit-ego-mlp: expected steps >= 1, batch_size >= 1 and samples, got {steps}, {batch_size}, {len(hist)}")
    if model is not None and (model.history_steps, model.steps) != (hist.shape[1], fut.shape[1]):
        raise ConfigError(
            f"train_ego_mlp: model expects {model.history_steps} past / {model.steps} future steps, "
            f"got {hist.shape[1]} / {fut.shape[1]}"
        )
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    fresh = EgoMLP(hist.shape[1], fut.shape[1], hidden if model is None else model.hidden, 10.0 if model is None else model.scale)
    if model is None:
        model = fresh
    else:
        model.load_state_dict(fresh.state_dict())
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.05)
    h, c, f, m = (torch.as_tensor(x) for x in (hist, cmd, fut, mask))
    m = m.float()
    losses = []
    model.train()
    with torch.enable_grad():
        for step in range(steps):
            idx = torch.randint(0, len(h), (batch_size,), generator=gen)
            pred = model(h[idx], c[idx])
            err = torch.linalg.vector_norm(pred - f[idx], dim=-1)  # [b, T]
            loss = (err * m[idx]).sum() / m[idx].sum().clamp_min(1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if step % 100 == 0 or step == steps - 1:
                losses.append(float(loss.detach()))
    return model.eval(), losses


__all__ = [
    "EgoMLP",
    "HOLD_RADIUS",
    "MAX_HOLD_RADIUS",
    "NUM_COMMANDS",
    "hold_still",
    "ego_status_arrays",
    "mirror_examples",
    "train_ego_mlp",
]
