"""``uncad fit-ego-mlp``: train the ego-status MLP baseline and write its checkpoint.

A thin command over :func:`uncad.baselines.fit_ego_mlp` (the baselines themselves, and how
``uncad eval --baselines`` and ``uncad demo`` score them, are :mod:`uncad.baselines`).
"""

from __future__ import annotations

import argparse

import torch

from .baselines import default_mlp_checkpoint, fit_ego_mlp
from .config import repo_root


def _cmd_fit(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    fit_ego_mlp(args.out, args.config, args.steps, args.seed, args.batch_size, args.lr, args.hidden)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fit-ego-mlp",
        help="train the ego-status MLP baseline (ego history + command -> plan) and save it",
        description="Train the ego-status-only MLP baseline (AD-MLP style: no sensor input) on the training mixture "
        "of a config's data section and write it as a checkpoint folder; `uncad eval --baselines` and `uncad demo` "
        "read checkpoints/ego_mlp.",
    )
    p.add_argument(
        "--out", default=str(default_mlp_checkpoint()), help="checkpoint folder to write (default: the shipped checkpoints/ego_mlp)"
    )
    p.add_argument("--config", default=str(repo_root() / "configs" / "vad_base.yaml"), help="training config whose data section is used")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=_cmd_fit)
