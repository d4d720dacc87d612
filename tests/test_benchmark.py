"""The speed benchmarks: the fields they report, the options of what they time, the order in which they time it."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

import jax
import jax.numpy as jnp

from experiments import benchmark, benchmark_pieces  # both programs' flags load in one process
from mdiff_jax.flops import matmul_flops
from mdiff_jax.timing import interleaved_median_ms
from mdiff_jax.xla_options import planning_compiler_options, training_compiler_options

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.configs.micro import get_config  # noqa: E402


def test_interleaved_median_ms_takes_turns_call_by_call():
    calls = []
    medians = interleaved_median_ms({"a": lambda i: calls.append(("a", i)),
                                     "b": lambda i: calls.append(("b", i))}, repeats=3)
    assert calls == [("a", 0), ("b", 0), ("a", 0), ("b", 0), ("a", 1), ("b", 1), ("a", 2), ("b", 2)]
    assert set(medians) == {"a", "b"}
    # Milliseconds, per name: a sleep lasts at least as long as asked, so these lower bounds hold on any machine.
    slept = interleaved_median_ms({"short": lambda i: time.sleep(0.002), "long": lambda i: time.sleep(0.02)}, 3)
    assert slept["short"] >= 2.0 and slept["long"] >= 20.0


def test_plan_benchmark_reports_the_planner_it_times():
    config = get_config()  # one head: the benchmark times the four default strategies instead
    result = benchmark.benchmark_plan(config, repeats=2)
    assert result["num_strategies"] == 4 and result["num_solver_steps"] == config.diffusion.num_steps
    for key in ("plan_ms", "plan_all_heads_ms", "encoder_ms", "denoiser_ms", "compile_s"):
        assert result[key] > 0, key
    assert result["plan_all_over_plan"] == pytest.approx(result["plan_all_heads_ms"] / result["plan_ms"])
    assert result["compiler_options"] == (planning_compiler_options() or {})


def test_pieces_benchmark_times_each_piece_of_a_plan():
    results = benchmark_pieces.time_interleaved(benchmark_pieces.build(get_config()), rounds=2, repeats=1)
    assert set(results) == {"encode", "precompute_condition", "denoise", "denoise_all_heads", "encode+11xdenoise",
                            "planner.plan"}
    assert all(0 < r["min_ms"] <= r["median_ms"] for r in results.values()), results


@pytest.mark.parametrize("ynn_fusion", ["xla_default", "LIBRARY_FUSION_TYPE_DOT"])  # tiny.py sets the second
def test_train_benchmark_reports_the_step_it_times(ynn_fusion):
    config = get_config()
    config.train.ynn_fusion = ynn_fusion
    result = benchmark.benchmark_train(config, repeats=2, batch=4)
    assert result["batch"] == 4 and result["train_step_ms"] > 0
    assert result["examples_per_sec"] == pytest.approx(4 / result["train_step_ms"] * 1000.0)
    assert result["compiler_options"] == (training_compiler_options(config.train.ynn_fusion) or {})
    assert result["matmul_gflop"] > 0 and result["peak_matmul_gflops"] > 0
    assert result["matmul_floor_ms"] == pytest.approx(result["matmul_gflop"] / result["peak_matmul_gflops"] * 1e3)


def test_matmul_flops_counts_products_through_loops_branches_and_gradients():
    x, w = jnp.ones((8, 16)), jnp.ones((16, 4))
    one = 2 * 8 * 16 * 4
    assert matmul_flops(lambda x, w: x @ w, x, w) == one
    assert matmul_flops(lambda x, w: jnp.tanh(x @ w) + 1.0, x, w) == one  # elementwise work is not counted
    assert matmul_flops(jax.jit(lambda x, w: x @ w), x, w) == one  # inside a pjit
    # A batched product: [3, 8, 16] x [3, 16, 4].
    assert matmul_flops(lambda a, b: jnp.einsum("bij,bjk->bik", a, b), jnp.ones((3, 8, 16)), jnp.ones((3, 16, 4))) == (
        3 * one)
    # A scan's body times its length; a fori_loop with static bounds is a scan.
    scanned = lambda x, w: jax.lax.scan(lambda c, _: (c @ w[:, :16], None), x, None, length=5)[0]  # noqa: E731
    assert matmul_flops(scanned, x, jnp.ones((16, 16))) == 5 * 2 * 8 * 16 * 16
    looped = lambda x, w: jax.lax.fori_loop(0, 7, lambda i, c: c @ w, x)  # noqa: E731
    assert matmul_flops(looped, x, jnp.ones((16, 16))) == 7 * 2 * 8 * 16 * 16
    # Of a switch's branches only the costliest runs.
    switch = lambda i, x, w: jax.lax.switch(i, [lambda: x @ w, lambda: (x @ w) @ jnp.ones((4, 4))])  # noqa: E731
    assert matmul_flops(switch, 0, x, w) == one + 2 * 8 * 4 * 4
    # The gradient with respect to w alone: the forward product and one backward product (x^T g).
    assert matmul_flops(jax.grad(lambda w, x: jnp.sum(x @ w)), w, x) == 2 * one
