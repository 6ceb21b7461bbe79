"""Turn an eval-only planner switch on or off in existing checkpoints, weights untouched.

Some PlannerConfig switches act only in eval mode (``EVAL_ONLY``: they post-process what the
network outputs and are never read while training), so a checkpoint trained without one is
exactly the checkpoint trained with it. This rewrites each checkpoint's model record and its
run config's ``model.overrides`` with the switch (atomically, as every checkpoint write), so the
checkpoint still matches a config file that lists it:

    python scripts/set_eval_switch.py checkpoints/vad_uncad checkpoints/vad_base agent_velocity_from_raster=true
"""

from __future__ import annotations

import argparse
import json

import yaml

from uncad import checkpoint as ck

EVAL_ONLY = ("agent_free_space_gate", "agent_velocity_from_raster")


def set_switch(folder, key: str, value: bool) -> None:
    if key not in EVAL_ONLY:
        raise SystemExit(f"{key}: expected an eval-only switch, one of {', '.join(EVAL_ONLY)}")
    folder = ck.resolve(folder)
    model, state = ck.load_registered_model(folder, **{key: value})
    overrides = {**state["model"]["overrides"], key: value}
    config = json.loads(json.dumps(state.get("config") or {}))
    if config.get("model") is not None:
        config["model"]["overrides"] = {**(config["model"].get("overrides") or {}), key: value}
    ident = ck.ModelIdentity(name=state["model"]["name"], family=state["model"]["family"], overrides=overrides)
    extra = dict(state.get("extra") or {})
    ck.save_checkpoint(
        folder, model, ident, step=state["step"], epoch=state["epoch"], metrics=state.get("metrics", {}), config=config, extra=extra
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("items", nargs="+", help="checkpoint folders, then KEY=VALUE")
    a = p.parse_args()
    *folders, item = a.items
    key, _, raw = item.partition("=")
    value = yaml.safe_load(raw)
    if not folders or not isinstance(value, bool):
        raise SystemExit("expected one or more checkpoint folders and KEY=true|false last")
    for f in folders:
        set_switch(f, key, value)
        print(f"{f}: {key}={value}")


if __name__ == "__main__":
    main()
