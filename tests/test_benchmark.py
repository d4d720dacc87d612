"""The speed benchmarks: the fields they report, the options of what they time, the order in which they time it."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from experiments import benchmark
from mdiff_jax.timing import interleaved_median_ms
from mdiff_jax.xla_options import planning_compiler_options, training_compiler_options

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.configs.micro import get_config  # noqa: E402


def test_interleaved_median_ms_takes_turns_call_by_call():
    calls = []
    medians = interleaved_median_ms({"a": lambda i: calls.append(("a", i)),
                                     "b": lambda i: calls.append(("b", i))}, repeats=3)
    assert calls == [("a", 0), ("b", 0), ("a", 0), ("b", 0), ("a", 1), ("b", 1), ("a", 2), ("b", 2)]
    assert set(medians) == {"a", "b"} and all(m >= 0 for m in medians.values())


def test_plan_benchmark_reports_the_planner_it_times():
    config = get_config()  # one head: the benchmark times the four default strategies instead
    result = benchmark.benchmark_plan(config, repeats=2)
    assert result["num_strategies"] == 4 and result["num_solver_steps"] == config.diffusion.num_steps
    for key in ("plan_ms", "plan_all_heads_ms", "encoder_ms", "denoiser_ms", "compile_s"):
        assert result[key] > 0, key
    assert result["plan_all_over_plan"] == pytest.approx(result["plan_all_heads_ms"] / result["plan_ms"])
    assert result["compiler_options"] == (planning_compiler_options() or {})


def test_train_benchmark_reports_the_step_it_times():
    config = get_config()
    result = benchmark.benchmark_train(config, repeats=2, batch=4)
    assert result["batch"] == 4 and result["train_step_ms"] > 0
    assert result["examples_per_sec"] == pytest.approx(4 / result["train_step_ms"] * 1000.0)
    assert result["compiler_options"] == (training_compiler_options(config.train.ynn_fusion) or {})
