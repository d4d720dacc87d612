r"""M-Diffusion's weight-sharing initialisation (paper §3.3): copy the single pre-trained head into K heads.

    python -m experiments.transfer_heads --init=runs/tiny --workdir=runs/tiny_heads \
        [--strategies=base,aggressive,conservative,comfortable]

Reads the latest checkpoint of ``--init`` (raw and EMA parameters) and writes a run directory in the same layout
whose every head is a copy of the pre-trained one, so right after transfer every head plans exactly what the single
head planned.
"""

from __future__ import annotations

import json

from absl import app, flags

from mdiff_jax.config import DEFAULT_STRATEGIES
from mdiff_jax.training.console import quiet_libraries
from mdiff_jax.training.run_dir import transfer_heads

_INIT = flags.DEFINE_string("init", None, "pre-trained run directory")
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory to create")
_STRATEGIES = flags.DEFINE_list("strategies", list(DEFAULT_STRATEGIES), "head names, in strategy-id order")
flags.mark_flags_as_required(["init", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    quiet_libraries()
    print(json.dumps(transfer_heads(_INIT.value, _WORKDIR.value, _STRATEGIES.value)))


if __name__ == "__main__":
    app.run(main)
