"""Per-function XLA options: what the CPU gets, and the fallback when this jaxlib's XLA does not know an option."""

from __future__ import annotations

import logging

import jax

from mdiff_jax import xla_options


def test_cpu_options_are_accepted_by_this_xla():
    if jax.default_backend() != "cpu":
        assert xla_options.planning_compiler_options() is None
        return
    assert xla_options.planning_compiler_options() == xla_options.CPU_PLANNING
    assert xla_options.training_compiler_options() is None  # "xla_default"
    dots_only = "LIBRARY_FUSION_TYPE_DOT"
    assert xla_options.training_compiler_options(dots_only) == {"xla_cpu_experimental_ynn_fusion_type": dots_only}


def test_an_option_xla_does_not_know_falls_back_to_the_defaults_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING):
        options = xla_options._on_cpu({"xla_cpu_experimental_ynn_fusion_type": "NOT_A_FUSION_TYPE"})
    assert options is None
    if jax.default_backend() == "cpu":
        assert "xla_cpu_experimental_ynn_fusion_type='NOT_A_FUSION_TYPE'" in caplog.text
        assert "using its defaults" in caplog.text


def test_another_backend_gets_no_cpu_options(monkeypatch):
    monkeypatch.setattr(xla_options, "_on_cpu_backend", lambda: False)
    assert xla_options.planning_compiler_options() is None
    assert xla_options.training_compiler_options("LIBRARY_FUSION_TYPE_DOT") is None
