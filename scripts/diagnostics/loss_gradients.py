"""How large is each loss group's gradient, and which modules does it reach?

Builds the training run of a config (its data mixture, model and loss), optionally loads a
checkpoint's weights, and for the first N training batches back-propagates each loss group alone
(map, its point term, detection, motion, planning, and the total) and prints the mean gradient
L2 norm per module (encoder, map head, agent decoder, motion head, plan head, uncertainty encoder)
and over all parameters. The global gradient clipping of training (``optim.grad_clip``) scales the
whole update by ``clip / norm of "total"``.

    python scripts/diagnostics/loss_gradients.py configs/vad_uncad.yaml checkpoints/vad_uncad [--batches 4]
"""

from __future__ import annotations

import argparse
import itertools
import tempfile

import torch

from uncad import checkpoint as ck
from uncad import train as T
from uncad.config import load_config
from uncad.train_config import TrainConfig

GROUPS = {
    "map": ("map_total",),
    "map points": ("map_reg",),
    "detection": ("det_cls", "det_box", "det_vel", "det_dense_cls", "det_dense_box", "det_dense_vel"),
    "motion": ("motion_reg", "motion_cls"),
    "planning": ("plan_reg", "plan_cls", "plan_boundary", "plan_collision", "plan_direction"),
    "total": ("total",),
}


def _norm(params) -> float:
    return sum(float(p.grad.pow(2).sum()) for p in params if p.grad is not None) ** 0.5


def gradient_norms(config: str, weights: str | None, batches: int) -> tuple[list[str], dict[str, list[float]]]:
    """``(module names, {loss group: mean gradient norm per module and over all parameters})``."""
    with tempfile.TemporaryDirectory() as out:
        cfg = load_config(config, TrainConfig, [f"out_dir={out}", "data.val=", "threads=1"])
        t = T._prepare(cfg, resume=False, train_set=None, val_set=None)
        model = t.model
        if weights:
            ck.load_weights(model, weights)
        model.train()
        modules = {"encoder": model.encoder, "map head": model.map_head, "agents": model.agent_head}
        modules.update({"motion": model.motion_head, "plan": model.plan_head})
        if getattr(model, "uncertainty", None) is not None:
            modules["uncertainty"] = model.uncertainty
        sums = {g: [0.0] * (len(modules) + 1) for g in GROUPS}
        for inputs, targets in itertools.islice(T._epoch_loader(t, 0), batches):
            losses = t.net(inputs, targets)  # one forward pass; each group back-propagated through its graph
            for group, keys in GROUPS.items():
                terms = [losses[k] for k in keys if torch.is_tensor(losses.get(k)) and losses[k].requires_grad]
                model.zero_grad(set_to_none=True)
                if terms:
                    sum(terms).backward(retain_graph=True)
                norms = [_norm(m.parameters()) for m in modules.values()] + [_norm(model.parameters())]
                sums[group] = [a + b / batches for a, b in zip(sums[group], norms)]
    return list(modules) + ["all"], sums


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint", nargs="?", default=None, help="weights to load (default: the config's fresh initialisation)")
    ap.add_argument("--batches", type=int, default=4)
    a = ap.parse_args()
    torch.set_num_threads(1)
    names, norms = gradient_norms(a.config, a.checkpoint, a.batches)
    print(f"{a.config} {a.checkpoint or '(initialisation)'}: mean gradient L2 norm over {a.batches} training batches")
    print(f"{'loss group':12s}" + "".join(f"{n:>13s}" for n in names))
    for group, row in norms.items():
        print(f"{group:12s}" + "".join(f"{v:13.2f}" for v in row))


if __name__ == "__main__":
    main()
