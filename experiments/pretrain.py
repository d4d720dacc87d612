r"""Pre-trains the single-head planner (paper §3.3): ``python -m experiments.pretrain --config=... --workdir=DIR``.

Examples::

    python -m experiments.pretrain --config=experiments/configs/tiny.py --workdir=runs/tiny
    python -m experiments.pretrain --config=experiments/configs/paper.py --workdir=runs/paper \
        --config.data.dir=/data/nuplan_npz --config.train.num_steps=1000

A workdir with checkpoints is resumed; writes ``metrics.jsonl``, ``summary.json`` and ``checkpoints/``.

Several processes (hosts) train together on JAX's distributed runtime: start one per host with the same
``--workdir`` (on a shared file system) and ``--coordinator_address=HOST0:PORT --num_processes=N
--process_id=I``; under SLURM (``srun``), Open MPI (``mpirun``) or on a multi-host Cloud TPU slice the three are
detected and may be left out (``--noauto_distributed`` keeps one process there)::

    python -m experiments.pretrain --config=... --workdir=/shared/run \
        --coordinator_address=10.0.0.1:8476 --num_processes=2 --process_id=0   # and =1 on the second host
"""

from __future__ import annotations

import json

from absl import app, flags, logging
from ml_collections import config_flags

from experiments import distributed_flags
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
    # Before any JAX computation: the runtime decides which devices this process sees.
    distributed_flags.initialize()
    summary = train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
    logging.set_verbosity(logging.INFO)
    app.run(main)
