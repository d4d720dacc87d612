r"""Pre-trains the single-head planner (paper §3.3): ``python -m experiments.pretrain --config=... --workdir=DIR``.

Examples::

    python -m experiments.pretrain --config=experiments/configs/tiny.py --workdir=runs/tiny
    python -m experiments.pretrain --config=experiments/configs/paper.py --workdir=runs/paper \
        --config.data.dir=/data/nuplan_npz --config.train.num_steps=1000

A workdir with checkpoints is resumed; writes ``metrics.jsonl``, ``summary.json`` and ``checkpoints/``.
"""

from __future__ import annotations

import json

from absl import app, flags, logging
from ml_collections import config_flags

from mdiff_jax.host_memory import retain_freed_memory
from mdiff_jax.training.console import quiet_libraries
from mdiff_jax.training.pretrain import train_and_evaluate

_CONFIG = config_flags.DEFINE_config_file("config", None, "experiment config file", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (resumed if it holds checkpoints)")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    retain_freed_memory()  # before JAX starts its threads: no per-step page faults (mdiff_jax.host_memory)
    quiet_libraries()
    summary = train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    logging.set_verbosity(logging.INFO)
    app.run(main)
