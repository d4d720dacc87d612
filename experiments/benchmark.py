r"""Speed benchmarks; one JSON line per run, medians over repeated calls.

    python -m experiments.benchmark --what=plan --config=experiments/configs/paper.py
    python -m experiments.benchmark --what=train --config=experiments/configs/paper.py
    python -m experiments.benchmark --what=grpo --config=experiments/configs/tiny.py
    python -m experiments.benchmark --what=all --config=experiments/configs/tiny.py   # every figure, with the backend

``plan``: batch 1, every input slot valid, 10 solver steps: ``plan_ms`` (one strategy), ``plan_all_heads_ms`` (all
K heads from one encoding), ``encoder_ms``, ``denoiser_ms`` (one DiT call incl. the head), ``compile_s`` (first
``plan`` call), ``plan_all_over_plan`` (their ratio; the four are timed in turn, call by call) and
``compiler_options`` (the planner's XLA options, ``xla_options.planning_compiler_options``). ``train``:
``train_step_ms`` at ``--batch`` (default 32), dropout on, every slot valid, ``examples_per_sec``, the step's
matrix products (``matmul_gflop``, counted from its jaxpr), this machine's rate on a 2048^3 product
(``peak_matmul_gflops``) and the products' time at that rate (``matmul_floor_ms``; :mod:`mdiff_jax.flops`), the
step's ``compiler_options`` (``config.train.ynn_fusion``) and ``host_memory_retained`` (``mdiff_jax.host_memory``,
set for ``train`` as ``experiments.pretrain`` sets it). ``sim``: ``sim_seconds_per_wall_second`` of a closed-loop
rollout of ``--batch`` (default 16) synthetic scenarios with the (randomly initialised) model planning at every step.
``grpo``: ``grpo_step_ms`` of one GRPO step (``config.grpo``, default G = 16) on ``--batch`` (default 8) scenes,
``sampling_ms`` of the G x B rollouts alone (one call, encoder included) and ``grpo_over_sampling``, the median
per-round ratio of the two, and ``rewards_ms`` / ``rewards_over_sampling``: the reward terms alone on those plans
(``mdiff_jax.rl.grpo.benchmark``).
"""

from __future__ import annotations

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags
from ml_collections import config_flags

from mdiff_jax import flops, host_memory
from mdiff_jax.config import DEFAULT_STRATEGIES
from mdiff_jax.data.scene import scene_spec
from mdiff_jax.model import network
from mdiff_jax.planner import Planner, encode_and_condition
from mdiff_jax.timing import interleaved_median_ms
from mdiff_jax.xla_options import XLA_DEFAULT, planning_compiler_options, training_compiler_options

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/paper.py", "model config")
BENCHMARKS = ("plan", "train", "sim", "grpo")
_WHAT = flags.DEFINE_enum("what", "plan", [*BENCHMARKS, "all"], "what to time ('all': each in turn, a JSON line each)")
_SIM_STEPS = flags.DEFINE_integer("sim_steps", 149, "sim: rollout length in 0.1 s steps")
_REPEATS = flags.DEFINE_integer("repeats", 30, "timed calls (the median is reported)")
_BATCH = flags.DEFINE_integer("batch", None, "batch size (plan: 1, train: 32, sim: 16, grpo: 8)")
_GRPO_CONFIG = flags.DEFINE_string(
    "grpo_config", "experiments/configs/grpo_tiny.py", "grpo: the GRPO experiment config whose `grpo` block is "
    "timed (the group size stays the benchmark's 16); empty: the library defaults (rl.config.grpo_config)")


def dense_scene(config, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A raw scene with every agent, static object, lane and route slot valid (the worst case for a masked model)."""
    rng = np.random.default_rng(seed)
    scene = {}
    for key, spec in scene_spec(config.data).items():
        shape = (batch,) + spec.shape
        scene[key] = np.ones(shape, bool) if spec.dtype == np.bool_ else rng.uniform(0.5, 20.0, shape).astype(
            np.float32)
    scene["ego_current_state"][:, :4] = (0.0, 0.0, 1.0, 0.0)
    return scene


def median_ms(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` (which must block until its result is ready), after one warm-up call."""
    return interleaved_median_ms({"fn": lambda _: fn()}, repeats)["fn"]


def benchmark_plan(config, repeats: int, batch: int = 1) -> dict:
    if len(config.model.strategies) == 1:
        config = config.copy_and_resolve_references()
        config.model.strategies = DEFAULT_STRATEGIES
    params = network.random_params(config)
    scene = {k: jnp.asarray(v) for k, v in dense_scene(config, batch).items()}
    rng = jax.random.key(1)

    planner = Planner(config)  # the jitted functions (and XLA options) a user of the planner gets
    plan_fn = planner.plan
    start = time.perf_counter()
    jax.block_until_ready(plan_fn(params, scene, jnp.int32(0), rng))
    compile_s = time.perf_counter() - start
    num_strategies = len(config.model.strategies)
    options = planning_compiler_options()
    encode_fn = jax.jit(lambda p, s: encode_and_condition(p, config, s)[1], compiler_options=options)
    cond = encode_fn(params, scene)
    x_t = jnp.zeros(cond.current_states.shape[:2] + (config.data.future_len + 1, 4), jnp.float32)
    denoise_fn = jax.jit(lambda p, c, x, t: network.denoise(p, config, c, x, t, jnp.int32(0)),
                         compiler_options=options)
    t = jnp.full((batch,), 0.5, jnp.float32)
    medians = interleaved_median_ms({
        # Every call switches the strategy: switching costs nothing (a traced id).
        "plan_ms": lambda i: jax.block_until_ready(plan_fn(params, scene, jnp.int32(i % num_strategies), rng)),
        "plan_all_heads_ms": lambda i: jax.block_until_ready(planner.plan_all_strategies(params, scene, rng)),
        "encoder_ms": lambda i: jax.block_until_ready(encode_fn(params, scene)),
        "denoiser_ms": lambda i: jax.block_until_ready(denoise_fn(params, cond, x_t, t)),
    }, repeats)
    return {"what": "plan", "batch": batch, "num_strategies": num_strategies, **medians,
            "plan_all_over_plan": medians["plan_all_heads_ms"] / medians["plan_ms"], "compile_s": compile_s,
            "num_solver_steps": int(config.diffusion.num_steps), "compiler_options": options or {}}


def benchmark_train(config, repeats: int, batch: int = 32) -> dict:
    from mdiff_jax.training.optim import make_optimizer
    from mdiff_jax.training.pretrain import init_state, make_train_step

    config = config.copy_and_resolve_references()
    config.train.dropout = True
    tx, schedule = make_optimizer(config.train, steps_per_epoch=1000)
    state = init_state(config, tx, jax.random.key(0))
    scene = {k: jnp.asarray(v) for k, v in dense_scene(config, batch).items()}
    step = make_train_step(config, tx, schedule)
    start = time.perf_counter()
    state, metrics = step(state, scene)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start
    holder = {"state": state}

    def one_step():
        holder["state"], m = step(holder["state"], scene)
        jax.block_until_ready(m)

    step_ms = median_ms(one_step, repeats)
    # Counted on the same step built without compiler options: a jit that carries them cannot be traced inside
    # another (make_jaxpr); the products are the same.
    counted = config.copy_and_resolve_references()
    counted.train.ynn_fusion = XLA_DEFAULT
    matmul_gflop = flops.matmul_flops(make_train_step(counted, tx, schedule), holder["state"], scene) / 1e9
    peak = flops.peak_matmul_gflops()
    return {"what": "train", "batch": batch, "train_step_ms": step_ms, "examples_per_sec": batch / step_ms * 1000.0,
            "matmul_gflop": matmul_gflop, "peak_matmul_gflops": peak, "matmul_floor_ms": matmul_gflop / peak * 1e3,
            "compile_s": compile_s, "augment": bool(config.train.augment), "dropout": True,
            "host_memory_retained": host_memory.retained(),
            "compiler_options": training_compiler_options(config.train.ynn_fusion) or {}}


def benchmark_sim(config, repeats: int, batch: int = 16, num_steps: int = 149) -> dict:
    import tempfile

    from mdiff_jax.data.synthetic import write_dataset
    from mdiff_jax.sim import rollout, scenario

    params = network.init_params(config, jax.random.key(0))
    with tempfile.TemporaryDirectory() as tmp:
        write_dataset(tmp, batch, seed=0, data_config=config.data)
        raw, _ = scenario.load_dir(tmp, batch)
    scenarios = [scenario.from_scene(s) for s in raw]
    result = rollout.sim_seconds_per_wall_second(
        rollout.model_planner(params, config), scenario.stack(scenarios), data_config=config.data,
        current=int(scenarios[0]["current_index"]), num_steps=num_steps, plan_interval=1, repeats=max(1, repeats))
    return {"what": "sim", "num_steps": num_steps, "plan_interval": 1, **result}


def benchmark_grpo(config, repeats: int, batch: int = 8, grpo_config: str | None = None,
                   group_size: int = 16) -> dict:
    from mdiff_jax.rl import grpo
    from mdiff_jax.rl.config import with_grpo
    from mdiff_jax.training.run_dir import load_config_file

    config = with_grpo(config)
    if grpo_config:
        config.grpo = load_config_file(grpo_config).grpo
    config.grpo.group_size = group_size
    if len(config.model.strategies) == 1:
        config.model.strategies = DEFAULT_STRATEGIES
    params = network.random_params(config)
    scenes = {k: jnp.asarray(v) for k, v in dense_scene(config, batch).items()}
    result = grpo.benchmark(config, config.model.strategies[1], params, scenes, repeats=repeats)
    return {"what": "grpo", "batch": batch, "group_size": int(config.grpo.group_size), "ratio": config.grpo.ratio,
            "mc_samples": int(config.grpo.mc_samples), "mc_resim_steps": int(config.grpo.mc_resim_steps),
            "eta": float(config.grpo.eta), "trajectory_basis": config.grpo.trajectory_basis,
            "grpo_step_ms": result["grpo_step_ms"], "sampling_ms": result["sampling_ms"],
            "grpo_over_sampling": result["step_over_sampling"],
            "grpo_over_sequential_sampling": result["step_over_sequential_sampling"],
            "rewards_ms": result["rewards_ms"], "rewards_over_sampling": result["rewards_over_sampling"]}


def _run(what: str, config) -> dict:
    """One benchmark's figures, tagged with the backend and device that produced them."""
    if what == "plan":
        result = benchmark_plan(config, _REPEATS.value, _BATCH.value or 1)
    elif what == "train":
        result = benchmark_train(config, _REPEATS.value, _BATCH.value or 32)
    elif what == "grpo":
        result = benchmark_grpo(config, min(_REPEATS.value, 7), _BATCH.value or 8, _GRPO_CONFIG.value)
    else:
        result = benchmark_sim(config, _REPEATS.value, _BATCH.value or 16, _SIM_STEPS.value)
    return {**result, "backend": jax.default_backend(), "device": jax.devices()[0].device_kind}


def main(argv):
    del argv
    if _WHAT.value in ("train", "all"):
        host_memory.retain_freed_memory()  # as experiments.pretrain does, before the first computation
    for what in (BENCHMARKS if _WHAT.value == "all" else (_WHAT.value,)):
        print(json.dumps(_run(what, _CONFIG.value)), flush=True)


if __name__ == "__main__":
    app.run(main)
