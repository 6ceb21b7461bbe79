import numpy as np, torch

torch.set_num_threads(1)
from uncad.data.sources import load_data
from uncad.scoring import load_planner, predict
from uncad.selection import SelectionConfig, apply_selection
from uncad.model.ego_status import ego_status_arrays

val = load_data("real-val")
h, c, f, m = ego_status_arrays(val)
comp = m.all(1)
for name in ("vad_base", "vad_mue", "vad_uncad", "sparsedrive_base", "sparsedrive_uncad"):
    pl, _ = load_planner(f"checkpoints/{name}", plan_hold_radius=0.0)
    apply_selection(pl, SelectionConfig(lane_keep=0.0))  # the plan head's own top candidate, not moved into its lane
    pr = predict(pl, val)
    with torch.no_grad():
        prior = pl.plan_head.origin(torch.from_numpy(h))[np.arange(len(c)), c].numpy()
    d = np.linalg.norm(pr.top - prior, axis=-1)
    ep = lambda p: np.mean([np.linalg.norm(p - f, axis=-1)[comp][:, : 2 * k].mean() for k in (1, 2, 3)])
    print(
        f"{name:18s} |top-prior| mean {d.mean():.3f} max {d.max():.2f}  "
        f"DE top {ep(pr.top):.4f} prior {ep(prior):.4f} selected {ep(pr.traj):.4f}",
        flush=True,
    )
