r"""Converts reference Diffusion Planner weights (PyTorch) to this project's parameter tree.

Examples::

    python -m experiments.convert_reference --checkpoint=model_epoch_500.pth --output=runs/reference/params.npz
    python -m experiments.convert_reference --checkpoint=../shared/reference_parity/A/params.npz \
        --output=/tmp/fixture_params.npz --config.model.hidden_dim=64 --config.model.encoder_depth=2 \
        --config.model.decoder_depth=2 --config.model.num_heads=4

The checkpoint may be a ``.pth`` / ``.pt`` (needs torch; a training checkpoint's ``ema_state_dict`` is preferred over
``model``, a DDP ``module.`` prefix is stripped) or an ``.npz`` of state_dict arrays. The reference ``final_layer`` is
copied into every head of ``config.model.strategies``. The model sizes in ``--config.model.*`` must be the ones the
checkpoint was trained with; a mismatch stops with the offending key and shapes.

Output (for now): one ``.npz`` with the parameters under ``/``-joined tree paths (``encoder/pos_emb/kernel``, ...)
and the config as JSON under ``__config__``.
"""

from __future__ import annotations

import json
import os

import numpy as np
from absl import app, flags
from flax import traverse_util
from ml_collections import config_flags

from mdiff_jax.config import get_base_config
from mdiff_jax.convert import load_reference_params
from mdiff_jax.model import network

_CONFIG = config_flags.DEFINE_config_dict("config", get_base_config(), "model / data config of the checkpoint")
_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "reference weights: .pth / .pt / .ckpt or state_dict .npz")
_OUTPUT = flags.DEFINE_string("output", None, "output .npz")
flags.mark_flags_as_required(["checkpoint", "output"])

CONFIG_KEY = "__config__"


def write_converted(path: str, params, config) -> None:
    """Writes converted parameters and their config to one npz (the only place that knows the output layout)."""
    arrays = {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(params).items()}
    arrays[CONFIG_KEY] = np.asarray(config.to_json())
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    np.savez(path, **arrays)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    config = _CONFIG.value
    params = load_reference_params(_CHECKPOINT.value, config)
    write_converted(_OUTPUT.value, params, config)
    print(json.dumps({
        "output": _OUTPUT.value,
        "num_params": network.count_params(params),
        "heads": list(network.strategy_names(config)),
    }))


if __name__ == "__main__":
    app.run(main)
