r"""Converts reference Diffusion Planner weights (PyTorch) into a run directory of this project.

    python -m experiments.convert_reference --state_dict=diffusion_planner.npz \
        --config=experiments/configs/paper.py --workdir=runs/reference

The state dict is an ``.npz`` of numpy arrays keyed by their PyTorch names, or a ``.pth``/``.pt`` checkpoint where
torch is installed (its ``ema_state_dict`` is preferred over ``model``; a DDP ``module.`` prefix is stripped). The
reference ``final_layer`` is copied into every head of ``config.model.strategies``. The model sizes in the config
must be the checkpoint's; a mismatch stops naming the key and both shapes. The workdir gets ``config.json`` and
``checkpoints/0`` (the pre-training layout), which ``experiments.evaluate``, ``transfer_heads`` and ``grpo`` load.
"""

from __future__ import annotations

import json

from absl import app, flags
from ml_collections import config_flags

from mdiff_jax.convert import load_reference_params
from mdiff_jax.model import network
from mdiff_jax.training.console import quiet_libraries
from mdiff_jax.training.run_dir import write_params_run

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/paper.py", "config of the checkpoint")
_STATE_DICT = flags.DEFINE_string("state_dict", None, "reference weights: state_dict .npz, or .pth / .pt")
_WORKDIR = flags.DEFINE_string("workdir", None, "run directory to create")
flags.mark_flags_as_required(["state_dict", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    quiet_libraries()
    config = _CONFIG.value
    params = load_reference_params(_STATE_DICT.value, config)
    write_params_run(_WORKDIR.value, config, params)
    print(json.dumps({"workdir": _WORKDIR.value, "num_params": network.count_params(params),
                      "heads": list(network.strategy_names(config))}))


if __name__ == "__main__":
    app.run(main)
