"""Planning: scene -> encoder (once) -> DPM-Solver++ over the DiT with a strategy head -> trajectories in metres.

Paper Appendix Algorithm 1 (deterministic trajectory sampling): x_T = [current states, temperature * N(0, I)], ten
DPM-Solver++ 2M steps plus denoise-to-zero with the current state held fixed, inverse normalisation, index 0 dropped.

The strategy id is a traced integer, so one compiled ``plan`` serves every head: switching strategies at run time
costs neither a recompilation nor a reload. ``plan_all_strategies`` encodes once and runs the K solvers as one
sequence of K plans per scene through the shared trunk, each plan finished by its own head.
"""

from __future__ import annotations

import functools
from typing import Mapping

import jax
import jax.numpy as jnp

from mdiff_jax.data.normalization import denormalize_state, normalize_observation
from mdiff_jax.data.scene import INPUT_KEYS
from mdiff_jax.diffusion import dpm_solver, guidance
from mdiff_jax.diffusion.sde import VPSDE
from mdiff_jax.model import network
from mdiff_jax.xla_options import planning_compiler_options


def normalized_inputs(scene: Mapping) -> dict:
    """The model's inputs from a raw scene (metres, ego frame), normalised as the reference's ObservationNormalizer."""
    return normalize_observation({k: jnp.asarray(scene[k]) for k in INPUT_KEYS if k in scene})


def network_evaluation_times(config) -> jax.Array:
    """The 11 times at which the solver calls the network: the grid's first ``num_steps`` points, then ``t_eps``."""
    grid = dpm_solver.time_grid(VPSDE.from_config(config.diffusion), config.diffusion.num_steps,
                                t_0=config.diffusion.t_eps)
    return jnp.concatenate([grid[:-1], jnp.full((1,), config.diffusion.t_eps, jnp.float32)])


def encode_and_condition(params, config, scene: Mapping):
    """Encoder once, then everything of the DiT that the solver steps share (route encoding, cross-attention K/V and
    the time-dependent adaLN terms at the known evaluation times)."""
    enc = network.encode(params, config, normalized_inputs(scene))
    return enc, network.precompute_condition(params, config, enc, times=network_evaluation_times(config))


def _solve(config, denoise_fn, current_states, rng):
    """Initial noise, the solver, and the inverse normalisation: [B, P, F, 4] metres (x, y, cos h, sin h)."""
    x_T = dpm_solver.initial_noise(rng, current_states, config.data.future_len, config.diffusion.temperature)
    x0 = dpm_solver.sample(denoise_fn, x_T, current_states, VPSDE.from_config(config.diffusion),
                           num_steps=config.diffusion.num_steps, t_0=config.diffusion.t_eps)
    return denormalize_state(x0)[:, :, 1:]


def plan(params, scene: Mapping, strategy_id, rng: jax.Array, *, config) -> jax.Array:
    """Plans with one strategy head.

    Args:
      params: the model parameters (``network.init_params`` layout).
      scene: raw scene inputs with a batch axis (``scene.INPUT_KEYS``; futures are ignored).
      strategy_id: int32 scalar (traced) or [B]: the index into ``config.model.strategies``.
      rng: key for the initial noise.
      config: the base config (static: bind it with functools.partial before jax.jit, as :class:`Planner` does).

    Returns:
      [B, P, future_len, 4] (x, y, cos h, sin h) in metres: agent 0 is the ego plan, 1.. the neighbour predictions.
    """
    enc, cond = encode_and_condition(params, config, scene)
    denoise_fn = network.make_denoise_fn(params, config, cond, strategy_id)
    return _solve(config, guidance.guided_denoise(denoise_fn, scene, config.diffusion), enc.current_states, rng)


def plan_all_strategies(params, scene: Mapping, rng: jax.Array, *, config) -> jax.Array:
    """Plans with every strategy head from one encoding and one shared initial noise.

    The K plans of a scene travel through the solver as one token sequence of K x P agents (``plans_per_scene``):
    a block-diagonal self-attention mask keeps each plan to itself, so every plan is the one :func:`plan` gives with
    the same key, while the trunk's matmuls see K times the rows and the scene's cross-attention keys and values are
    read once for all K instead of being copied per head. Each head then finishes its own slice of the tokens.

    Returns:
      [K, B, P, future_len, 4] in strategy-id order.
    """
    enc, cond = encode_and_condition(params, config, scene)
    heads = network.heads_in_order(params, config)
    k, (batch, agents) = len(heads), enc.current_states.shape[:2]

    def denoise_fn(x_t, t):
        trunk = network.trunk_forward(params, config, cond, x_t, t, plans_per_scene=k)
        return jnp.concatenate([
            network.apply_head(head, trunk.agents(i * agents, (i + 1) * agents))
            for i, head in enumerate(heads)
        ], axis=1)

    denoise_fn = guidance.guided_denoise(denoise_fn, scene, config.diffusion, plans_per_scene=k)

    x_T = dpm_solver.initial_noise(rng, enc.current_states, config.data.future_len, config.diffusion.temperature)
    x0 = dpm_solver.sample(denoise_fn, jnp.tile(x_T, (1, k, 1, 1)), jnp.tile(enc.current_states, (1, k, 1)),
                           VPSDE.from_config(config.diffusion), num_steps=config.diffusion.num_steps,
                           t_0=config.diffusion.t_eps)
    out = denormalize_state(x0)[:, :, 1:]  # [B, K x P, future_len, 4]
    return jnp.swapaxes(out.reshape((batch, k, agents) + out.shape[2:]), 0, 1)


def ego_poses(trajectories: jax.Array) -> jax.Array:
    """(x, y, heading) of agent 0 from [..., P, F, 4] (x, y, cos, sin) trajectories: [..., F, 3]."""
    ego = trajectories[..., 0, :, :]
    return jnp.concatenate([ego[..., :2], jnp.arctan2(ego[..., 3], ego[..., 2])[..., None]], axis=-1)


class Planner:
    """Jitted ``plan`` and ``plan_all_strategies`` bound to one config, compiled with
    ``xla_options.planning_compiler_options`` (Eigen dots on CPU).

    Example::

        planner = Planner(config)
        trajectories = planner.plan(params, scene, strategy_id=jnp.int32(1), rng=jax.random.key(0))
    """

    def __init__(self, config):
        self.config = config
        options = planning_compiler_options()
        self.plan = jax.jit(functools.partial(plan, config=config), compiler_options=options)
        self.plan_all_strategies = jax.jit(functools.partial(plan_all_strategies, config=config),
                                           compiler_options=options)

    def strategy_id(self, name: str) -> jnp.ndarray:
        """The int32 id of a strategy name; an unknown name raises naming the known ones."""
        return jnp.int32(network.strategy_index(self.config, name))
