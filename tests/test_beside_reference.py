"""experiments.beside_reference: the alternating order, the ratios and their medians, and a failing run's error."""

from __future__ import annotations

import sys

import pytest

# Imported together in one process: the comparison defines its flags only when it runs, so they do not collide with
# the benchmark's (absl's DuplicateFlagError at collection otherwise).
from experiments import benchmark  # noqa: F401
from experiments import beside_reference


def test_pairs_alternate_and_the_summary_takes_medians():
    calls = []
    reference_ms = iter([100.0, 200.0, 100.0])
    ours_ms = iter([30.0, 80.0, 20.0])

    def reference():
        calls.append("reference")
        return {"train_step_ms": next(reference_ms), "jemalloc": True}

    def ours():
        calls.append("ours")
        return {"train_step_ms": next(ours_ms)}

    result = beside_reference.compare("train", 3, reference, ours)
    assert calls == ["reference", "ours", "ours", "reference", "reference", "ours"]
    assert [p["ratio"]["train_step_ms"] for p in result["pairs"]] == [0.3, 0.4, 0.2]
    summary = result["summary"]["train_step_ms"]
    assert summary == {"median_ratio": 0.3, "ours_median": 30.0, "reference_median": 100.0}
    assert result["jemalloc"] is True


def test_a_failing_run_names_its_command():
    command = [sys.executable, "-c", "import sys; print('no json'); sys.exit(3)"]
    with pytest.raises(RuntimeError, match=r"-c import sys.*exit 3"):
        beside_reference.last_json_line(command, {})
    assert beside_reference.last_json_line([sys.executable, "-c", "print('x'); print('{\"a\": 1}')"], {}) == {"a": 1}
