"""Numerical parity with the reference PyTorch model on a recorded fixture (``shared/reference_parity/<set>``).

A fixture holds the reference's weights (``params.npz``, state_dict names), normalised inputs, and what the
reference computed from them: the encoder output, one denoiser call, a full DPM-Solver++ plan from a recorded
initial noise, and the training loss for recorded (t, z). We run the same computations and report the maximum
absolute error of each.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.config import get_base_config
from mdiff_jax.convert import load_reference_params
from mdiff_jax.data.normalization import denormalize_state
from mdiff_jax.diffusion import dpm_solver
from mdiff_jax.diffusion.loss import diffusion_loss, prepare_targets
from mdiff_jax.diffusion.sde import VPSDE
from mdiff_jax.model import network

# The solver amplifies float32 rounding (~150x at t = 1), so the plan gets a tolerance in metres of its own.
TOLERANCES = {"encoder": 1e-4, "denoiser": 1e-4, "sample": 5e-3, "loss": 1e-4}


def fixture_config(fixture: Path):
    """The base config with the fixture's model and data sizes (``meta.json``)."""
    meta = json.loads((fixture / "meta.json").read_text())["config"]
    config = get_base_config()
    for key in ("hidden_dim", "encoder_depth", "decoder_depth", "num_heads",
                "encoder_drop_path_rate", "decoder_drop_path_rate"):
        config.model[key] = type(config.model[key])(meta[key])
    for key in ("agent_num", "time_len", "agent_state_dim", "static_objects_num", "static_objects_state_dim",
                "lane_num", "lane_len", "lane_state_dim", "route_num", "route_len", "route_state_dim", "future_len",
                "predicted_neighbor_num"):
        config.data[key] = int(meta[key])
    if meta.get("diffusion_model_type", "x_start") != "x_start":
        raise ValueError(f"{fixture / 'meta.json'}: diffusion_model_type {meta['diffusion_model_type']!r}, "
                         "only 'x_start' is supported")
    return config


def _load(fixture: Path, name: str) -> dict:
    path = fixture / name
    try:
        with np.load(path) as npz:
            return {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable fixture file ({e})") from e


def _max_error(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def run_parity(fixture) -> dict[str, float]:
    """Maximum absolute errors ``{"encoder", "denoiser", "sample", "loss"}`` of our model against the fixture."""
    fixture = Path(fixture)
    config = fixture_config(fixture)
    params = load_reference_params(str(fixture / "params.npz"), config)
    inputs = _load(fixture, "inputs_normalized.npz")
    encoder_out = _load(fixture, "encoder_out.npz")
    denoiser_io = _load(fixture, "denoiser_io.npz")
    sample_io = _load(fixture, "sample_io.npz")
    loss_io = _load(fixture, "loss_io.npz")
    sde = VPSDE.from_config(config.diffusion)
    scene = {k: jnp.asarray(v) for k, v in inputs.items()}
    strategy = jnp.int32(0)

    @jax.jit
    def encode_and_condition(params, scene):
        enc = network.encode(params, config, scene)
        return enc, network.precompute_condition(params, config, enc)

    enc, cond = encode_and_condition(params, scene)
    errors = {"encoder": _max_error(enc.encoding, encoder_out["encoding"])}

    batch, agents = denoiser_io["x_t"].shape[:2]
    x_t = jnp.asarray(denoiser_io["x_t"]).reshape(batch, agents, -1, 4)
    denoise = jax.jit(functools.partial(network.denoise, config=config))
    output = denoise(params, cond=cond, x_t=x_t, t=jnp.asarray(denoiser_io["t"]), strategy_id=strategy)
    errors["denoiser"] = _max_error(output.reshape(batch, agents, -1), denoiser_io["output"])

    x_T = jnp.asarray(sample_io["x_T"]).reshape(batch, agents, -1, 4)

    @jax.jit
    def solve(params, cond, x_T):
        x0 = dpm_solver.sample(network.make_denoise_fn(params, config, cond, strategy), x_T, cond.current_states,
                               sde, num_steps=config.diffusion.num_steps, t_0=config.diffusion.t_eps)
        return denormalize_state(x0)[:, :, 1:]

    errors["sample"] = _max_error(solve(params, cond, x_T), sample_io["prediction"])

    @jax.jit
    def loss(params, enc):
        targets = prepare_targets(jnp.asarray(loss_io["ego_agent_future"]),
                                  jnp.asarray(loss_io["neighbor_agents_future"]), enc.current_states,
                                  config.data.predicted_neighbor_num)

        def denoise_fn(x, t):
            return network.denoise(params, config, enc, x, t, strategy)

        value, _ = diffusion_loss(denoise_fn, targets.all_gt, targets.neighbor_future_mask,
                                  jnp.asarray(loss_io["t"]), jnp.asarray(loss_io["z"]),
                                  config.diffusion.alpha_planning_loss, sde)
        return value

    errors["loss"] = _max_error(loss(params, enc), loss_io["loss"])
    return errors


def failures(errors: dict[str, float]) -> dict[str, float]:
    """The entries of ``errors`` above their tolerance."""
    return {k: v for k, v in errors.items() if not v <= TOLERANCES[k]}
