r"""CPU latency of the model's pieces at batch 1: ``python -m experiments.benchmark_pieces [--rounds=10]
[--calls_per_round=5]``.

Times (ms, jit-compiled, ``block_until_ready``) the encoder, the per-plan condition, one denoiser call (traced
strategy id), all heads on one trunk pass, 11 denoiser calls in a ``lax.scan`` after the encoder (the network part of
a plan), and ``Planner.plan``, all compiled with the planner's XLA options
(``xla_options.planning_compiler_options``). The paper-size model with random weights and an all-valid scene (the
cost is the same for any scene: every slot is computed).

The variants run interleaved, round after round, and the minimum and the median over all repetitions are reported:
on a shared machine the minimum is the figure to compare, the median shows the noise.
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from mdiff_jax import planner
from mdiff_jax.config import get_base_config
from mdiff_jax.model import network
from mdiff_jax.timing import time_in_turn
from mdiff_jax.xla_options import planning_compiler_options

_ROUNDS = flags.DEFINE_integer("rounds", 10, "interleaved rounds")
# Not "repeats": experiments.benchmark defines that flag, and both load in one process (the tests).
_CALLS = flags.DEFINE_integer("calls_per_round", 5, "timed calls per variant and round")
_SOLVER_CALLS = 11  # DPM-Solver++ 2M, 10 steps + denoise-to-zero


def random_scene(config, seed: int = 0) -> dict:
    """Batch-1 normalised scene with every slot occupied."""
    rng = np.random.default_rng(seed)
    scene = {}
    for key, value in network.dummy_scene(config).items():
        scene[key] = (jnp.ones(value.shape, bool) if value.dtype == bool
                      else jnp.asarray(rng.normal(size=value.shape).astype(np.float32)))
    return scene


def time_interleaved(functions: dict, rounds: int, repeats: int) -> dict:
    """name -> {'min_ms', 'median_ms'} over rounds x repeats calls of ``fn(*args)``, variants alternating."""
    times = time_in_turn({name: (lambda _, fn=fn, args=args: jax.block_until_ready(fn(*args)))
                          for name, (fn, args) in functions.items()}, rounds, repeats)
    return {name: {"min_ms": round(1e3 * min(t), 3), "median_ms": round(1e3 * float(np.median(t)), 3)}
            for name, t in times.items()}


def build(config):
    """The timed functions and their arguments."""
    params, scene = network.random_params(config), random_scene(config)
    jit = functools.partial(jax.jit, compiler_options=planning_compiler_options())  # as the Planner
    encode = jit(lambda p, s: network.encode(p, config, s))
    condition = jit(lambda p, e: network.precompute_condition(p, config, e))
    denoise = jit(lambda p, c, x, t, sid: network.denoise(p, config, c, x, t, sid))
    all_heads = jit(lambda p, c, x, t: network.denoise_all_heads(p, config, c, x, t))
    enc = encode(params, scene)
    cond = condition(params, enc)
    agents, points = 1 + config.data.predicted_neighbor_num, 1 + config.data.future_len
    x_t = jnp.asarray(np.random.default_rng(1).normal(size=(1, agents, points, 4)).astype(np.float32))
    t = jnp.full((1,), 0.5, jnp.float32)
    sid = jnp.int32(len(config.model.strategies) - 1)

    times = jnp.linspace(1.0, config.diffusion.t_eps, _SOLVER_CALLS, dtype=jnp.float32)

    @jit
    def network_plan(p, s, x, sid):
        """Encoder, condition (with the solver times) and 11 denoiser calls; the solver's few vector ops are left
        out."""
        c = network.precompute_condition(p, config, network.encode(p, config, s), times=times)

        def step(x, time_):
            return 0.5 * (x + network.denoise(p, config, c, x, jnp.full((1,), time_), sid)), None

        return jax.lax.scan(step, x, times)[0]

    functions = {
        "encode": (encode, (params, scene)),
        "precompute_condition": (condition, (params, enc)),
        "denoise": (denoise, (params, cond, x_t, t, sid)),
        "denoise_all_heads": (all_heads, (params, cond, x_t, t)),
        "encode+11xdenoise": (network_plan, (params, scene, x_t, sid)),
    }
    raw_scene = dict(scene)  # plan() normalises raw inputs; the cost does not depend on the values
    functions["planner.plan"] = (planner.Planner(config).plan, (params, raw_scene, sid, jax.random.key(0)))
    return functions


def main(argv):
    del argv
    config = get_base_config()
    results = time_interleaved(build(config), _ROUNDS.value, _CALLS.value)
    for name, r in results.items():
        print(f"{name:24s} min {r['min_ms']:8.3f} ms   median {r['median_ms']:8.3f} ms")
    print(json.dumps({"device": str(jax.devices()[0]), "results": results}))


if __name__ == "__main__":
    app.run(main)
