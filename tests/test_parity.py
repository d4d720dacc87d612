"""experiments.parity on the recorded reference fixture A, and its failure exit on a perturbed copy."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from conftest import requires_shared
from mdiff_jax.eval.parity import TOLERANCES, failures, run_parity

ROOT = Path(__file__).resolve().parents[1]


def _run(fixture: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.parity", f"--fixture={fixture}"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def test_parity_on_fixture_a_within_tolerances():
    fixture = requires_shared("reference_parity", "A")
    result = _run(fixture)
    assert result.returncode == 0, result.stderr[-2000:]
    errors = json.loads(result.stdout.strip().splitlines()[-1])
    assert set(errors) == set(TOLERANCES)
    assert not failures(errors), errors


def test_parity_fails_loudly_on_a_wrong_weight(tmp_path):
    fixture = requires_shared("reference_parity", "A")
    copy = tmp_path / "A"
    shutil.copytree(fixture, copy)
    with np.load(copy / "params.npz") as npz:
        params = {k: npz[k] for k in npz.files}
    params["decoder.decoder.dit.final_layer.proj.4.bias"] = params["decoder.decoder.dit.final_layer.proj.4.bias"] + 0.01
    np.savez(copy / "params.npz", **params)
    errors = run_parity(copy)
    assert errors["encoder"] <= TOLERANCES["encoder"]  # the encoder does not read the head
    assert errors["denoiser"] > TOLERANCES["denoiser"] and errors["sample"] > TOLERANCES["sample"]
    result = _run(copy)
    assert result.returncode == 1 and "parity FAILED" in result.stderr and "denoiser" in result.stderr
