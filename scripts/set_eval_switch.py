"""Turn an eval-only planner switch on or off in existing checkpoints, weights untouched.

Some PlannerConfig switches act only in eval mode (``uncad.model.families.EVAL_ONLY_SWITCHES``:
they post-process what the network outputs and are never read while training), so a checkpoint
trained without one is exactly the checkpoint trained with it. This rewrites each checkpoint's
model record and its run config's ``model.overrides`` with the switch
(:func:`uncad.checkpoint.set_eval_switch`), so the checkpoint still matches a config file that
lists it:

    python scripts/set_eval_switch.py checkpoints/vad_uncad checkpoints/vad_base agent_velocity_from_raster=true
    python scripts/set_eval_switch.py checkpoints/vad_uncad agent_score_fusion=geomean agent_free_space_gate=true
    python scripts/set_eval_switch.py checkpoints/vad_uncad agent_reader_proposals_eval=true
    python scripts/set_eval_switch.py checkpoints/vad_uncad map_snap_radius=2.0   # then uncad calibrate (b)

Which switches the shipped checkpoints carry was measured on training data with
``scripts/eval_switch_study.py`` (the map snapping: docs/training_recipe.md, "Map points snapped
to the raster").
"""

from __future__ import annotations

import argparse

import yaml

from uncad import checkpoint as ck


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("items", nargs="+", help="checkpoint folders, then one or more KEY=VALUE")
    a = p.parse_args()
    folders = [i for i in a.items if "=" not in i]
    switches = [i.partition("=") for i in a.items if "=" in i]
    if not folders or not switches or a.items[: len(folders)] != folders:
        raise SystemExit(
            "expected one or more checkpoint folders, then one or more KEY=VALUE (true|false, a rule name, or a radius such as 2.0)"
        )
    values = {key: yaml.safe_load(raw) for key, _, raw in switches}
    for key, value in values.items():  # every switch checked before any folder is written
        ck.check_eval_switch(key, value)
    for f in folders:
        ck.set_eval_switches(f, values)  # applied together: their order does not matter
        print(f"{f}: " + ", ".join(f"{key}={raw}" for key, _, raw in switches))


if __name__ == "__main__":
    main()
