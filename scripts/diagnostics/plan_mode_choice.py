"""Can the plan modes be chosen from the map? (docs/findings.md, point 24, round 16)

Finding 23 left the turns with most of the drivable-area conflicts, and there the conflict-free
candidate was also nearer the logged path. This diagnostic asks whether a mode score that reads
the map would pick it, on one checkpoint with several plan modes per command (its own
selection, lane keeping included; the candidates are the ones the selection's checks score):

1. **The shipped choice.** Per group (turn commands / STRAIGHT): how often each mode is the
   top-scored one, how often the top mode is the winner (the candidate nearest the logged path,
   mean displacement), DE of the selected plan against the winner's (an oracle), and the
   selected plan's final error split along / across the logged path.
2. **A map-aware re-scorer, one log held out at a time.** A linear score on per-candidate
   features, added to the checkpoint's own log-softmax, fitted full-batch (AdamW) to minimise
   the expected displacement (softmax-weighted ADE) on the other training logs (a log with all
   its vehicle views; :func:`uncad.data.real.scene_log`), scored on the held-out one with the
   selection's own checks (a candidate they reject stays rejected); the score also reads the
   command (one-hot). Feature sets: ``map`` reads the predicted map (for boundaries and
   dividers, class score >= 0.4: the step segments that cross one, the share of the path after
   the first crossing, the least and mean distance from the waypoints to one, waypoints within
   0.5 m, how far the path's heading is from the nearest element's, the share of waypoints with
   an element within 3 m and the mean b there: 8 per class) and the candidate's end point and
   heading (3), 19 in all;
   ``map+queries`` adds the plan head's mode queries (the score MLP's input); ``gt-map`` is
   ``map`` on the ground-truth map, a bound (no model sees it).
3. **On the validation split** (``--val``): ``map`` fitted on every training log.
4. **Road-following candidates, a bound** (``--warp``): in each turning sample, the selected
   plan bent along a ground-truth divider or boundary (its arc length kept, at its lateral offset
   from the element at the current pose), the best such bend against the plan itself (ADE).

    python scripts/diagnostics/plan_mode_choice.py checkpoints/vad_uncad --val views:real-val --warp

(defaults: training spec ``views:real-train`` every 2nd sample; one thread; ~8 min for 3,760
training views and 3,292 val views).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from uncad.batch import collate
from uncad.data.real import load_split, scene_log
from uncad.metrics.planning import PlanningTargets
from uncad.metrics.report import per_sample_planning
from uncad.scene import Command, MapClass
from uncad.scoring import load_data_for, load_planner
from uncad.lane_keep import _cross
from uncad.select import _segments_cross, select_plan

SCORE_MIN = 0.4  # class probability an element needs to count (the selection's boundary threshold)
NEAR = 3.0  # metres: an element this close to a waypoint gives its heading and b
CAP = 6.0  # metres: distances are capped here


def collect(ckpt: str, spec: str, stride: int, queries: bool) -> dict:
    """Per sample: lane-kept candidates, own logits, the checks' kept mask, selected index,
    command, predicted map, GT, per-candidate stp3 DE/CR/DACR, and the plan head's mode queries."""
    planner, _ = load_planner(ckpt)
    planner.eval()
    samples = load_data_for([ckpt], spec)[::stride]
    cfg = planner.selection_config()
    seen: list[torch.Tensor] = []
    hook = planner.plan_head.score.register_forward_hook(lambda _m, args, _o: seen.append(args[0])) if queries else None
    acc: dict[str, list] = {k: [] for k in ("cand", "logits", "kept", "index", "cmd", "pts", "scale", "prob", "q")}
    with torch.no_grad():
        for st in range(0, len(samples), 16):
            seen.clear()
            inputs, _ = collate(samples[st : st + 16])
            out = planner(inputs)
            sel = select_plan(out.plan, inputs.command, out.map, out.agents, cfg)
            acc["cand"].append(sel.candidates)
            acc["logits"].append(out.plan.for_command(inputs.command)[1])
            acc["kept"].append(sel.kept)
            acc["index"].append(sel.index)
            acc["cmd"].append(inputs.command.long())
            acc["pts"].append(out.map.points)
            acc["scale"].append(out.map.scale.amax(-1) if out.map.scale is not None else torch.ones_like(out.map.points[..., 0]))
            acc["prob"].append(out.map.logits.sigmoid())
            if queries:
                q = seen[-1]  # [B, 3, N, D]
                acc["q"].append(q[torch.arange(q.shape[0]), inputs.command.long()])
    if hook is not None:
        hook.remove()
    d = {k: torch.cat(v) for k, v in acc.items() if v}
    d["gt"] = torch.from_numpy(np.stack([x.targets.ego_future[:, :2] for x in samples])).float()
    targets = PlanningTargets.from_targets([x.targets for x in samples], [x.meta.sample_id for x in samples])
    per = [per_sample_planning(d["cand"][:, k].numpy(), targets) for k in range(d["cand"].shape[1])]
    for metric, name in (("l2", "de"), ("collision_grid", "cr"), ("dacr", "dacr")):
        d[name] = torch.from_numpy(np.stack([p[metric][0] for p in per], 1))
    log_of = {s.metadata.scene_id: scene_log(s) for split in ("real-train", "real-val") for s in load_split(split)}
    d["log"] = [log_of.get(x.meta.scene_id.split("~")[0], x.meta.scene_id.split("~")[0]) for x in samples]
    d["samples"] = samples
    return d


def gt_map(d: dict) -> dict:
    """``d`` with the predicted map replaced by the GT map (class probability 1, b = 1)."""
    samples = d["samples"]
    m = max(len(x.targets.map_cls) for x in samples)
    p = samples[0].targets.map_points.shape[1]
    pts, prob = torch.zeros(len(samples), m, p, 2), torch.zeros(len(samples), m, len(MapClass))
    for i, x in enumerate(samples):
        n = len(x.targets.map_cls)
        pts[i, :n] = torch.from_numpy(np.asarray(x.targets.map_points, np.float32))
        prob[i, torch.arange(n), torch.as_tensor(x.targets.map_cls).long()] = 1.0
    return {**d, "pts": pts, "prob": prob, "scale": torch.ones(pts.shape[:3])}


def _class_features(cand, path, heading, pts, prob, scale, cls) -> torch.Tensor:  # long: one feature block, kept together
    """``[n, K, 8]`` features of candidates ``[n, K, T, 2]`` against the map elements of ``cls``."""
    n, k, t, _ = cand.shape
    keep = prob[..., cls] >= SCORE_MIN  # [n, M]
    a0, a1 = pts[:, :, :-1].reshape(n, 1, 1, -1, 2), pts[:, :, 1:].reshape(n, 1, 1, -1, 2)
    seg_ok = keep[:, :, None].expand(-1, -1, pts.shape[2] - 1).reshape(n, 1, 1, -1)
    crossing = (_segments_cross(path[:, :, :-1, None], path[:, :, 1:, None], a0, a1) & seg_ok).any(-1)  # [n, K, T], UCAS's test
    pt_ok = keep[:, :, None].expand(-1, -1, pts.shape[2]).reshape(n, 1, 1, -1)
    dist = torch.linalg.vector_norm(cand[:, :, :, None] - pts.reshape(n, 1, 1, -1, 2), dim=-1)
    dmin, arg = torch.where(pt_ok, dist, torch.full_like(dist, 1e3)).min(-1)  # [n, K, T]
    dmin = dmin.clamp(max=CAP)
    b_near = scale.reshape(n, -1).gather(1, arg.reshape(n, -1)).reshape(n, k, t)
    tang = torch.diff(pts, dim=2)
    tang = torch.cat([tang, tang[:, :, -1:]], 2).reshape(n, -1, 2)
    tang = tang / torch.linalg.vector_norm(tang, dim=-1, keepdim=True).clamp_min(1e-6)
    t_near = tang.gather(1, arg.reshape(n, -1, 1).expand(-1, -1, 2)).reshape(n, k, t, 2)
    near = dmin < NEAR
    misalign = torch.where(near, 1 - (t_near * heading).sum(-1).abs(), torch.zeros_like(dmin))
    b_mean = torch.where(near, b_near.clamp(max=3.0), torch.zeros_like(dmin)).mean(-1)
    first = crossing.float().cumsum(-1).clamp(max=1).mean(-1)  # share of the path after the first crossing
    feats = [crossing.float().sum(-1), first, dmin.amin(-1), dmin.mean(-1), (dmin < 0.5).float().sum(-1)]
    return torch.stack(feats + [misalign.mean(-1), near.float().mean(-1), b_mean], -1)


def features(d: dict, chunk: int = 128) -> torch.Tensor:
    """``[N, K, F]``: own log-softmax first (the offset), then map and kinematic features."""
    cand = d["cand"]
    n, k, t, _ = cand.shape
    path = torch.cat([cand.new_zeros(n, k, 1, 2), cand], 2)
    step = torch.diff(path, dim=2)
    heading = step / torch.linalg.vector_norm(step, dim=-1, keepdim=True).clamp_min(1e-3)
    blocks = []
    for s in range(0, n, chunk):
        sl = slice(s, s + chunk)
        per = [
            _class_features(cand[sl], path[sl], heading[sl], d["pts"][sl], d["prob"][sl], d["scale"][sl], c)
            for c in (MapClass.BOUNDARY, MapClass.DIVIDER)
        ]
        blocks.append(torch.cat(per, -1))
    yaw = torch.atan2(step[:, :, -1, 1], step[:, :, -1, 0])
    kin = torch.stack([cand[:, :, -1, 0] / 10, cand[:, :, -1, 1] / 5, yaw], -1)
    return torch.cat([F.log_softmax(d["logits"], -1)[..., None], torch.cat(blocks), kin], -1)


def ade_to_log(d: dict) -> torch.Tensor:
    """``[N, K]`` mean displacement of each candidate from the logged path."""
    return torch.linalg.vector_norm(d["cand"] - d["gt"][:, None], dim=-1).mean(-1)


def fit(f: torch.Tensor, cmd: torch.Tensor, ade: torch.Tensor, iters: int = 400, lr: float = 1e-2, seed: int = 0):
    """A linear score on standardised features + one-hot command, added to the own log-softmax
    (``f[..., 0]``), minimising the softmax-weighted ADE. Returns the scoring function."""
    torch.manual_seed(seed)
    flat = f.reshape(-1, f.shape[-1])
    mu, sd = flat.mean(0), flat.std(0).clamp_min(1e-3)
    lin = torch.nn.Linear(f.shape[-1] + len(Command), 1)
    opt = torch.optim.AdamW(lin.parameters(), lr=lr, weight_decay=1e-3)

    def score(g: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        onehot = F.one_hot(c, len(Command)).float()[:, None].expand(-1, g.shape[1], -1)
        return g[..., 0] + lin(torch.cat([(g - mu) / sd, onehot], -1)).squeeze(-1)

    for _ in range(iters):
        loss = (score(f, cmd).softmax(-1) * ade).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return lambda g, c: score(g, c).detach()


def chosen(d: dict, logits: torch.Tensor, rows) -> dict:
    """DE (m), CR and DACR (%) of the kept candidate with the highest ``logits`` over ``rows``."""
    idx = torch.where(d["kept"], logits, torch.full_like(logits, -torch.inf)).argmax(-1)
    r = torch.arange(len(idx))
    return {m: float(np.nanmean(d[m][r, idx][rows].numpy())) * (1 if m == "de" else 100) for m in ("de", "cr", "dacr")}


def fmt(x: dict) -> str:
    return f"DE {x['de']:.3f} CR {x['cr']:.3f} DACR {x['dacr']:.3f}"


def groups(d: dict) -> dict:
    turn = d["cmd"] != int(Command.STRAIGHT)
    return {"all": torch.ones_like(turn), "turn": turn, "straight": ~turn}


def shipped_choice(d: dict) -> None:
    """Section 1 of the docstring."""
    ade = ade_to_log(d)
    win, top = ade.argmin(-1), d["logits"].argmax(-1)
    r = torch.arange(len(win))
    for name, g in groups(d).items():
        hist = torch.bincount(top[g], minlength=ade.shape[1]).tolist()
        sel = d["cand"][r, d["index"]][g]
        gt = d["gt"][g]
        tang = torch.diff(torch.cat([gt.new_zeros(len(gt), 1, 2), gt], 1), dim=1)
        tang = tang / torch.linalg.vector_norm(tang, dim=-1, keepdim=True).clamp_min(1e-6)
        err, gap = sel - gt, d["cand"][r, win][g] - sel  # the selected plan's error; the winner's offset from it

        def split(v: torch.Tensor) -> str:  # mean |.| at 3 s along and across the logged path
            along, across = (v[:, -1] * tang[:, -1]).sum(-1).abs().mean(), _cross(tang[:, -1], v[:, -1]).abs().mean()
            return f"along {float(along):.2f} m, across {float(across):.2f} m"

        print(
            f"{name:8s} {int(g.sum()):5d} samples; top mode histogram {hist}; top = winner {float((top[g] == win[g]).float().mean()):.3f};",
            f"DE selected {np.nanmean(d['de'][r, d['index']][g].numpy()):.3f} winner {np.nanmean(d['de'][r, win][g].numpy()):.3f};",
            f"final error {split(err)}; winner - selected {split(gap)}",
        )


def held_out(d: dict, f: torch.Tensor, label: str) -> None:
    """Section 2: leave one log out."""
    ade, logits = ade_to_log(d), d["logits"].clone()
    logs = np.array(d["log"])
    for name in np.unique(logs):
        test = torch.from_numpy(logs == name)
        score = fit(f[~test], d["cmd"][~test], ade[~test])
        logits[test] = score(f[test], d["cmd"][test])
    own = {g: chosen(d, d["logits"], m) for g, m in groups(d).items()}
    new = {g: chosen(d, logits, m) for g, m in groups(d).items()}
    print(f"re-scorer {label:12s} ({len(np.unique(logs))} logs held out in turn)")
    for g in own:
        print(f"  {g:8s} own {fmt(own[g])}  ->  re-scored {fmt(new[g])}")


def warp_along(traj: np.ndarray, ref: np.ndarray):
    """``traj [T, 2]`` bent along the polyline ``ref`` (dense), or None where ``ref`` does not
    run along the current heading (|cos| < 0.7) within 10 m of the current pose."""
    dist = np.linalg.norm(ref, axis=1)
    i = int(dist.argmin())
    tang = np.gradient(ref, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True) + 1e-9
    if tang[i, 0] < 0:
        ref, tang, i = ref[::-1], -tang[::-1], len(ref) - 1 - i
    if dist[i] > 10 or tang[i, 0] < 0.7:
        return None
    normal = np.stack([-tang[:, 1], tang[:, 0]], 1)
    offset = float(-(ref[i] * normal[i]).sum())
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))]
    arc = np.cumsum(np.linalg.norm(np.diff(np.vstack([[0.0, 0.0], traj]), axis=0), axis=1)) + s[i]
    j = np.minimum(np.searchsorted(s, arc, side="right") - 1, len(s) - 1)
    return ref[j] + (arc - s[j])[:, None] * tang[j] + offset * normal[j]


def warp_bound(d: dict) -> None:
    """Section 4 (GT map)."""
    base, best = [], []
    r = torch.arange(len(d["index"]))
    sel_all = d["cand"][r, d["index"]].numpy()
    for i in np.where((d["cmd"] != int(Command.STRAIGHT)).numpy())[0]:
        sel, gt = sel_all[i], d["gt"][i].numpy()
        tg = d["samples"][i].targets
        own = float(np.linalg.norm(sel - gt, axis=1).mean())
        errs = [own]
        for pts, cls in zip(tg.map_points, tg.map_cls):
            if int(cls) == int(MapClass.PED_CROSSING):
                continue
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            s = np.r_[0, np.cumsum(seg)]
            if s[-1] < 1.0:
                continue
            q = np.arange(0, s[-1], 0.5)
            ref = np.stack([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])], 1)
            bent = warp_along(sel, ref)
            if bent is not None:
                errs.append(float(np.linalg.norm(bent - gt, axis=1).mean()))
        base.append(own)
        best.append(min(errs))
    print(f"road-following bound, GT map, {len(base)} turning samples: ADE selected {np.mean(base):.3f} m, best bend {np.mean(best):.3f} m")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--train", default="views:real-train", help="training spec (default views:real-train)")
    p.add_argument("--stride", type=int, default=2, help="every n-th training sample (default 2)")
    p.add_argument("--val", default="", help="also fit on every training log and score this spec")
    p.add_argument("--warp", action="store_true", help="the road-following bound with the GT map")
    a = p.parse_args()
    torch.set_num_threads(1)
    if a.stride < 1:
        raise SystemExit(f"--stride: expected an integer >= 1, got {a.stride}")
    d = collect(a.checkpoint, a.train, a.stride, queries=True)
    if d["cand"].shape[1] < 2:
        raise SystemExit(f"{a.checkpoint}: one plan mode per command, nothing to choose (expected a multi-mode planner)")
    print(f"{a.checkpoint} on {a.train}, stride {a.stride} ({len(d['index'])} samples)")
    shipped_choice(d)
    f_map = features(d)
    held_out(d, f_map, "map")
    held_out(d, torch.cat([f_map, d["q"]], -1), "map+queries")
    held_out(d, features(gt_map(d)), "gt-map")
    if a.warp:
        warp_bound(d)
    if a.val:
        v = collect(a.checkpoint, a.val, 1, queries=False)
        score = fit(f_map, d["cmd"], ade_to_log(d))
        logits = score(features(v), v["cmd"])
        print(f"{a.val} ({len(v['index'])} samples), re-scorer map fitted on every training log:")
        shipped_choice(v)
        for g, m in groups(v).items():
            print(f"  {g:8s} own {fmt(chosen(v, v['logits'], m))}  ->  re-scored {fmt(chosen(v, logits, m))}")


if __name__ == "__main__":
    main()
