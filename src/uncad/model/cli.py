"""``uncad model list`` and ``uncad model summary NAME``: the registered planners and their size;
``uncad anchors``: K-means planning anchors (:mod:`uncad.model.anchors`) fitted on a data spec."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..data.splits import SPEC_HELP, load_samples
from ..errors import DataError
from ..scene import Command
from .anchors import NUM_COMMANDS, fit_anchors, save_anchors
from .families import Planner
from .registry import REGISTRY, create_model, list_models, variant_of


def count(module: nn.Module) -> int:
    """Number of parameters of ``module``."""
    return sum(p.numel() for p in module.parameters())


def _build(config) -> Planner:
    # Meta tensors: counting the full-size configs costs no memory and no initialisation time.
    with torch.device("meta"):
        return Planner(config)


def summary(name: str) -> str:
    """Parameters per module of ``name`` and the UncAD overhead over its same-size baseline."""
    with torch.device("meta"):
        model = create_model(name)
    c = model.config
    lines = [
        f"{name}: family {c.family}, mue={c.mue} ugpnp={c.ugpnp} cas={c.cas} ucas={c.ucas}, "
        f"D={c.dim}, {c.layers} layers, {c.heads} heads, {c.map_queries} map x {c.map_points} points, "
        f"{c.agent_queries} agents, N_e={c.num_plan_modes}"
    ]
    total = count(model)
    for child, mod in model.named_children():
        lines.append(f"  {child:<12} {count(mod):>12,d}  {100 * count(mod) / total:5.1f}%")
    b_head = sum(count(h.scale) for h in model.map_head.heads if h.scale is not None)
    if b_head:
        lines.append(f"  {'(b-heads)':<12} {b_head:>12,d}  inside map_head")
    lines.append(f"  {'total':<12} {total:>12,d}")
    base, unc = count(_build(variant_of(c, "base"))), count(_build(variant_of(c, "uncad")))
    lines.append(
        f"UncAD overhead over {c.family} base at this size: {unc - base:+,d} parameters ({100 * (unc - base) / base:+.2f}%; paper: +1.9%)"
    )
    return "\n".join(lines)


def _list(args) -> int:
    for n in list_models():
        cfg = REGISTRY[n]
        switches = ",".join(k for k in ("mue", "ugpnp", "cas", "ucas") if cfg[k]) or "-"
        print(f"{n:<28} family={cfg['family']:<12} D={cfg['dim']:<4} switches={switches}")
    return 0


def _summary(args) -> int:
    print(summary(args.name))
    return 0


def _anchors(args) -> int:
    samples, _ = load_samples(args.data, seed=args.seed)
    if not samples:
        raise DataError(args.data, "samples", "at least one sample", 0)
    fut = np.stack([s.targets.ego_future for s in samples])
    mask = np.stack([s.targets.ego_future_mask for s in samples])
    cmds = np.array([int(s.inputs.command) for s in samples])
    anchors = fit_anchors(fut, cmds, args.modes, mask=mask, seed=args.seed)
    save_anchors(args.out, anchors)
    counts = [int(((cmds == c) & mask.all(1)).sum()) for c in range(NUM_COMMANDS)]
    names = ", ".join(f"{Command(c).name} {counts[c]}" for c in range(NUM_COMMANDS))
    print(f"anchors {tuple(anchors.shape)} from {len(samples)} samples (complete futures per command: {names}) -> {args.out}")
    return 0


def _register_anchors(subparsers) -> None:
    """Add ``uncad anchors``."""
    p = subparsers.add_parser(
        "anchors",
        help="fit K-means planning anchors [3, N_e, T_f, 2] on ground-truth ego futures",
        description="Cluster the complete GT ego futures of each driving command (RIGHT, LEFT, STRAIGHT) "
        "with K-means and write the centres to an .npz file for Planner.set_anchors.",
    )
    p.add_argument("--data", required=True, help=f"training data: {SPEC_HELP}")
    p.add_argument("--out", required=True, help="output .npz file")
    p.add_argument("--modes", type=int, default=6, help="anchors per command, N_e (default 6)")
    p.add_argument("--seed", type=int, default=0, help="k-means++ and sample-building seed (default 0)")
    p.set_defaults(func=_anchors)


def register(subparsers) -> None:
    """Add ``uncad model {list, summary}`` and ``uncad anchors``."""
    p = subparsers.add_parser("model", help="list registered planners or summarise one (parameters per module, UncAD overhead)")
    sub = p.add_subparsers(dest="model_command", metavar="ACTION")
    sub.required = True
    lp = sub.add_parser("list", help="registered model names with family, width and switches")
    lp.set_defaults(func=_list)
    sp = sub.add_parser("summary", help="parameters per module and the UncAD overhead over the same-size baseline")
    sp.add_argument("name", help="a registered model name (see `uncad model list`)")
    sp.set_defaults(func=_summary)
    _register_anchors(subparsers)
