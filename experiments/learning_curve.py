"""Closed-loop score against pre-training minutes: every checkpoint of a run drives the same scenarios.

    python -m experiments.learning_curve --workdir=runs/drive --data=DIR --out=results/curve.json [--num=24]

Writes FILE.json, FILE.md (a table: step, minutes, score and its gates) and FILE.png (the curve, with the log-replay,
constant-velocity and rule-based baselines as reference lines). :mod:`mdiff_jax.training.learning_curve`.
"""

from __future__ import annotations

import json
from pathlib import Path

from absl import app, flags, logging

from mdiff_jax.eval import closed_loop_eval
from mdiff_jax.training import learning_curve

_WORKDIR = flags.DEFINE_string("workdir", None, "pre-training run directory", required=True)
_DATA = flags.DEFINE_string("data", None, "directory of scene npz files with sim_* keys", required=True)
_OUT = flags.DEFINE_string("out", None, "output JSON file (.md and .png beside it)", required=True)
_NUM = flags.DEFINE_integer("num", None, "number of scenarios (default: all)")
_STEPS = flags.DEFINE_list("steps", [], "checkpoint steps (default: every saved one)")
_AGENTS = flags.DEFINE_enum("agents", "nonreactive", ["nonreactive", "reactive"], "CLS-NR or CLS-R agents")
_BATCH = flags.DEFINE_integer("batch", 16, "scenarios per rollout batch")


def main(argv):
    del argv
    scenarios, paths = closed_loop_eval.load_scenarios(_DATA.value, _NUM.value)
    curve = learning_curve.learning_curve(
        _WORKDIR.value, scenarios, paths, steps=[int(s) for s in _STEPS.value], reactive=_AGENTS.value == "reactive",
        batch=_BATCH.value, log=lambda point: logging.info("%s", point))
    out = Path(_OUT.value)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(curve, indent=2) + "\n")
    out.with_suffix(".md").write_text(learning_curve.markdown(curve))
    learning_curve.save_figure(curve, out.with_suffix(".png"), title=f"{Path(_WORKDIR.value).name} on {_DATA.value}")
    print(learning_curve.markdown(curve))


if __name__ == "__main__":
    app.run(main)
