"""Upper bound: how much would knowing the lead vehicle (GT, t=0) add to the ego-status MLP?"""

import numpy as np, torch

torch.set_num_threads(1)
from uncad.config import load_config
from uncad.train import TrainConfig
from uncad.data.sources import load_split, load_data
from uncad.model.ego_status import ego_status_arrays, mirror_examples

tc = load_config("configs/vad_base.yaml", TrainConfig)
import sys

SPECS = sys.argv[1].split(",") if len(sys.argv) > 1 else list(dict.fromkeys(tc.data.train))
train = [s for spec in SPECS for s in load_split(spec, tc.data, tc.seed)]
val = load_data("real-val")


def lead(samples):
    out = []
    for s in samples:
        b, v = s.targets.agent_boxes, s.targets.agent_vel
        if len(b):
            m = (b[:, 0] > 2.0) & (b[:, 0] < 40) & (np.abs(b[:, 1]) < 1.8)
        else:
            m = np.zeros(0, bool)
        if m.any():
            j = np.flatnonzero(m)[np.argmin(b[m, 0])]
            out.append([b[j, 0] / 40.0, v[j, 0] / 10.0, 1.0])
        else:
            out.append([1.0, 0.0, 0.0])
    return np.array(out, np.float32)


def arrays(samples, mirror):
    h, c, f, m = ego_status_arrays(samples)
    L = lead(samples)
    if mirror:
        h, c, f, m = mirror_examples(h, c, f, m)
        L = np.concatenate([L, L])
    return h, c, f, m, L


H, C, F, M, L = arrays(train, True)
h, c, f, m, l = arrays(val, False)
print("train", len(H), "val", len(h), "lead present train %.2f val %.2f" % (L[:, 2].mean(), l[:, 2].mean()))


def fit(use_lead, seed=0, steps=3000):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    d = 4 + 3 + (3 if use_lead else 0)
    net = torch.nn.Sequential(
        torch.nn.Linear(d, 128), torch.nn.ReLU(), torch.nn.Linear(128, 128), torch.nn.ReLU(), torch.nn.Linear(128, 12)
    )
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    sch = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, 5e-5)

    def x(h, c, l):
        parts = [torch.as_tensor(h).flatten(1) / 10, torch.nn.functional.one_hot(torch.as_tensor(c), 3).float()]
        if use_lead:
            parts.append(torch.as_tensor(l))
        return torch.cat(parts, 1)

    X, Y, Mk = x(H, C, L), torch.as_tensor(F), torch.as_tensor(M).float()
    for _ in range(steps):
        i = torch.randint(0, len(X), (256,), generator=g)
        e = torch.linalg.vector_norm(net(X[i]).view(-1, 6, 2) * 10 - Y[i], dim=-1)
        loss = (e * Mk[i]).sum() / Mk[i].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sch.step()
    with torch.no_grad():
        p = net(x(h, c, l)).view(-1, 6, 2).numpy() * 10
    comp = m.all(1)
    err = np.linalg.norm(p - f, axis=-1)[comp]
    stp3 = np.mean([err[:, : 2 * k].mean() for k in (1, 2, 3)])
    return stp3, err.mean()


for use in (False, True):
    r = [fit(use, s) for s in (0, 1)]
    print(
        "lead features" if use else "ego status only",
        "stp3 DE %.4f / %.4f" % (r[0][0], r[1][0]),
        "ADE %.4f / %.4f" % (r[0][1], r[1][1]),
        flush=True,
    )
