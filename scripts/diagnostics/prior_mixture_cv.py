"""Leave-logs-out CV on real-train: does fitting the ego-status MLP without procedural scenes transfer better to unseen real logs?"""

import numpy as np, torch

torch.set_num_threads(1)
from uncad.config import load_config
from uncad.train import TrainConfig
from uncad.data.real import load_split as load_real_split
from uncad.data.sources import load_split
from uncad.model.ego_status import ego_status_arrays, train_ego_mlp

tc = load_config("configs/vad_base.yaml", TrainConfig)
real = load_split("real-train", tc.data, 0)
views = load_split("views:real-train", tc.data, 0)
proc = load_split("procedural:150:1", tc.data, 0)


# A sample's log: its scene id (before "~<agent>" of a vehicle view and ":<frame>") mapped to the
# scene's log, so the windows cut from one log (real-train cuts nuScenes scene-0103 into three
# scenes) are held out together: folds over logs, not scenes.
LOG = {sc.metadata.scene_id: sc.metadata.log for sc in load_real_split("real-train")}


def log_of(s):
    scene = s.meta.sample_id.rpartition(":")[0].split("~")[0]
    if scene not in LOG:
        raise SystemExit(f"prior_mixture_cv: sample {s.meta.sample_id!r}: scene {scene!r} is no real-train scene")
    return LOG[scene]


logs = sorted({log_of(s) for s in real})
print("logs", logs)
rng = np.random.default_rng(0)
order = rng.permutation(len(logs))
folds = [set(np.array(logs)[order[i::3]]) for i in range(3)]


def de(model, samples):
    h, c, f, m = ego_status_arrays(samples)
    comp = m.all(1)
    with torch.no_grad():
        p = model(torch.from_numpy(h), torch.from_numpy(c)).numpy()
    e = np.linalg.norm(p - f, axis=-1)[comp]
    return np.mean([e[:, : 2 * k].mean() for k in (1, 2, 3)]), comp.sum()


res = {}
for k, held in enumerate(folds):
    tr_real = [s for s in real if log_of(s) not in held]
    tr_views = [s for s in views if log_of(s) not in held]
    test = [s for s in real if log_of(s) in held]
    for name, mix in (
        ("real x4 + views + procedural (shipped mixture)", tr_real * 4 + tr_views + proc),
        ("real x4 + views", tr_real * 4 + tr_views),
        ("real + views", tr_real + tr_views),
    ):
        arr = ego_status_arrays(mix, mirror=True)
        mdl, _ = train_ego_mlp(*arr, steps=3000, seed=0)
        d, n = de(mdl, test)
        res.setdefault(name, []).append((d, n))
        print(f"fold {k} ({n} test samples) {name:48s} DE {d:.4f}", flush=True)
for name, v in res.items():
    d = np.array([x[0] for x in v])
    n = np.array([x[1] for x in v])
    print(f"{name:48s} sample-weighted DE {np.sum(d*n)/n.sum():.4f}  per fold {np.round(d, 3).tolist()}")
