r"""GRPO post-training of strategy heads (paper §3.4, Algorithm 2).

    python -m experiments.grpo --config=experiments/configs/grpo_tiny.py --init=runs/tiny_heads \
        --workdir=runs/tiny_grpo [--config.strategy=aggressive] [--config.train.num_steps=100]

``--init`` is a run directory with the strategy heads (``experiments.transfer_heads``); its model, data layout
and diffusion settings are used. ``--config.strategy`` is a head, comma-separated heads or ``all`` (every head but
base), trained one after another into one workdir. A workdir with checkpoints is resumed (finished strategies are
not rerun). With ``--config.selection.every=N`` (``grpo_tiny``: 20) each strategy keeps the EMA head whose own
reward on ``selection.validation_scenes`` held-back training scenes was the best, scored every N steps
(``--config.selection.every=0``: the last head). Each step samples its groups once with pi_old and takes
``--config.grpo.updates_per_batch`` updates on them. Writes ``config.json``, ``metrics.jsonl`` (per logged step: each
reward term's mean, ratio mean / std / min / max, clip fraction, ``kl_old``, ``kl_ref``), ``results/<strategy>.json``,
``summary.json`` and ``checkpoints/`` (loadable by ``experiments.evaluate --workdir``).

Each batch is split over every device (``train.batch_size`` must be a multiple of their number). Several processes
(hosts) train together as in ``experiments.pretrain``: one per host with the same ``--workdir`` and
``--coordinator_address=HOST0:PORT --num_processes=N --process_id=I`` (detected under SLURM, Open MPI or on a
multi-host Cloud TPU slice); each reads its rows of every batch, process 0 writes the logs, results and summary.
"""

from __future__ import annotations

import json

from absl import app, flags, logging
from ml_collections import config_flags

from experiments import distributed_flags
from mdiff_jax.training.console import quiet_libraries
from mdiff_jax.training.grpo_run import run_grpo

_CONFIG = config_flags.DEFINE_config_file("config", None, "GRPO config file", lock_config=True)
_INIT = flags.DEFINE_string("init", None, "run directory with the strategy heads (experiments.transfer_heads)")
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory (resumed if it holds checkpoints)")
flags.mark_flags_as_required(["config", "init", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    quiet_libraries()
    distributed_flags.initialize()  # before any JAX computation: the runtime decides which devices this process sees
    summary = run_grpo(_CONFIG.value, _INIT.value, _WORKDIR.value)
    if "strategies" not in summary:  # a process other than 0: its step count and parameter hash
        print(json.dumps(summary, sort_keys=True))
        return
    brief = {k: summary[k] for k in ("strategy", "steps", "wall_s", "params_sha256", "num_devices")}
    brief["reward"] = {name: {"before": r["reward_before"], "after": r["reward_after"]}
                       for name, r in summary["strategies"].items()}
    print(json.dumps(brief, sort_keys=True))


if __name__ == "__main__":
    logging.set_verbosity(logging.INFO)
    app.run(main)
