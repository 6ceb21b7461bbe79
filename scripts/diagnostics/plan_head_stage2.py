"""Prototype: stage-2 plan-head training on frozen, cached perception (SparseDrive trains in two stages)."""

import sys, time, numpy as np, torch

torch.set_num_threads(1)
from torch.utils.data import DataLoader
from uncad.train import TrainConfig
from uncad.config import load_config
from uncad.data.sources import build_train_set, collate_fn_of, load_data
from uncad.scoring import load_planner, predict, score
from uncad.model.losses import plan_loss

ckpt, cfgfile, epochs_list, lr = sys.argv[1], sys.argv[2], [int(x) for x in sys.argv[3].split(",")], float(sys.argv[4])
passes = int(sys.argv[5]) if len(sys.argv) > 5 else 2
TERMS = sys.argv[6].split(",") if len(sys.argv) > 6 else ["plan_reg", "plan_cls", "plan_boundary", "plan_collision", "plan_direction"]
tc = load_config(cfgfile, TrainConfig)
specs = list(dict.fromkeys(tc.data.train))
t0 = time.process_time()
ds = build_train_set(specs, tc.data, 0)
print("train samples", len(ds), flush=True)
model, state = load_planner(ckpt)
from uncad.selection import SelectionConfig, apply_selection

apply_selection(model, SelectionConfig(lane_keep=0.0))  # the plan head's own top candidate, not moved into its lane
model.eval()
import os

cpath = f"/tmp/diag/cache_{ckpt.strip('/').split('/')[-1]}.pt"
cache = torch.load(cpath, weights_only=False) if os.path.exists(cpath) else []
captured = {}
h = model.plan_head.register_forward_hook(lambda m, a, o: captured.__setitem__("args", tuple(x.detach() for x in a)))
for p_ in range(0 if cache else passes):
    if hasattr(ds, "set_epoch"):
        ds.set_epoch(p_)
    dl = DataLoader(ds, batch_size=16, shuffle=False, collate_fn=collate_fn_of(ds))
    with torch.no_grad():
        for inputs, targets in dl:
            out = model(inputs)
            cache.append((captured["args"], out.map, out.agents, targets))
h.remove()
if not os.path.exists(cpath):
    torch.save(cache, cpath)
print("cached", len(cache), "batches in %.0f CPU-s" % (time.process_time() - t0), flush=True)
val = load_data("real-val")


def evaluate(m, tag):
    pr = predict(m, val)
    r = score(pr, val)["planning"]["stp3"]["all"]
    print(
        f"{tag:24s} DE {r['l2']['columns']['avg']:.4f} CR {100*r['collision_grid']['columns']['avg']:.2f}  top-DE",
        "%.4f"
        % np.mean(
            np.linalg.norm(pr.top - np.stack([s.targets.ego_future for s in val]), axis=-1)[[s.targets.ego_future_mask.all() for s in val]]
        ),
        "cpu %.0f s" % (time.process_time() - t0),
        flush=True,
    )


evaluate(model, "shipped")
head = model.plan_head
params = [p for n, p in head.named_parameters() if not n.startswith("prior_net")]
for p in params:
    p.requires_grad_(True)
print("trainable", sum(p.numel() for p in params), flush=True)
opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
lc = model.config.loss
total_steps = max(epochs_list) * len(cache)
sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=total_steps, pct_start=0.05)
gen = torch.Generator().manual_seed(0)
step = 0
for ep in range(1, max(epochs_list) + 1):
    head.train()
    tot = 0.0
    parts = {}
    for i in torch.randperm(len(cache), generator=gen).tolist():
        args, mp, ag, tg = cache[i]
        plan = head(*args)
        terms = plan_loss(plan, mp, ag, tg, lc)
        loss = sum(terms[k] for k in TERMS)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        sched.step()
        step += 1
        tot += float(loss.detach())
        for k in ("plan_reg", "plan_cls", "plan_boundary", "plan_collision", "plan_direction"):
            parts[k] = parts.get(k, 0) + float(terms[k].detach()) / len(cache)
    print(f"epoch {ep} loss {tot/len(cache):.4f}", {k: round(v, 4) for k, v in parts.items()}, flush=True)
    if ep in epochs_list:
        head.eval()
        evaluate(model, f"stage2 ep{ep}")
