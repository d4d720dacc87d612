"""experiments.pretrain end to end on a micro config: outputs, exact resume after SIGKILL, refusals, sharding."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import write_learnable_scenes

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "tests/configs/micro.py"


def _micro_config():
    sys.path.insert(0, str(ROOT))
    from tests.configs.micro import get_config

    return get_config()


@pytest.fixture(scope="module")
def micro_data(tmp_path_factory):
    return write_learnable_scenes(tmp_path_factory.mktemp("micro_data"), _micro_config().data)


def _command(workdir: Path, data: Path, *overrides: str) -> list[str]:
    return [sys.executable, "-m", "experiments.pretrain", f"--config={CONFIG}", f"--workdir={workdir}",
            f"--config.data.dir={data}", *overrides]


def _run(workdir, data, *overrides, check=True):
    result = subprocess.run(_command(workdir, data, *overrides), cwd=ROOT, capture_output=True, text=True,
                            timeout=900, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    if check:
        assert result.returncode == 0, result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def straight(tmp_path_factory, micro_data):
    """An uninterrupted micro run on one device (6 steps)."""
    workdir = tmp_path_factory.mktemp("straight") / "run"
    _run(workdir, micro_data)
    return workdir


def test_outputs_and_exact_resume_after_sigkill(tmp_path, micro_data, straight):
    summary = json.loads((straight / "summary.json").read_text())
    for key in ("final_loss", "steps", "wall_s", "examples_per_sec", "ade_model", "ade_constant_velocity",
                "ade_model_median", "ade_constant_velocity_median", "ade_difference_stderr", "ade_model_better_pct",
                "params_sha256"):
        assert key in summary, key
    # A share of the held-out scenes: a whole number of them (a mean of differences, say, would not be).
    better = summary["ade_model_better_pct"] * summary["ade_num_scenes"] / 100.0
    assert summary["ade_num_scenes"] > 0 and better == pytest.approx(round(better), abs=1e-6)
    assert summary["steps"] == 6 and len(summary["params_sha256"]) == 64
    records = [json.loads(line) for line in (straight / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5, 6]
    for key in ("loss", "ego_loss", "neighbor_loss", "grad_norm", "lr", "examples_per_sec", "train_s"):
        assert np.isfinite(records[-1][key]), key
    assert np.all(np.diff([r["train_s"] for r in records]) > 0)
    assert sorted(int(p.name) for p in (straight / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4, 6]

    killed = tmp_path / "killed"
    proc = subprocess.Popen(_command(killed, micro_data), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    deadline = time.time() + 600
    while not (killed / "checkpoints" / "2").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (killed / "summary.json").exists(), "the run finished before it could be killed"
    resumed = _run(killed, micro_data)
    assert "resumed from" in resumed.stderr
    after = json.loads((killed / "summary.json").read_text())
    assert after["params_sha256"] == summary["params_sha256"]
    lines = [json.loads(line) for line in (killed / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3, 4, 5, 6]
    # Training time accumulates over the interruption: the resumed process counts on from the checkpoint's.
    assert np.all(np.diff([r["train_s"] for r in lines]) > 0)


@pytest.mark.parametrize("name", ["tiny", "small", "paper"])
def test_pretraining_configs_set_only_fields_the_experiment_has(name):
    # A misspelt field in a config file would otherwise become a new field that nothing reads. apply_overrides
    # raises, naming the field, on any field that pretrain_config does not have.
    import importlib

    sys.path.insert(0, str(ROOT))
    from experiments.configs.common import pretrain_config
    from mdiff_jax.training.reproduce_run import apply_overrides

    config = importlib.import_module(f"experiments.configs.{name}").get_config()
    apply_overrides(pretrain_config(), config, name, "pretrain_config")
    assert config.train.num_steps > 0 and config.train.batch_size > 0


def test_unknown_config_key_is_named(tmp_path, micro_data):
    result = _run(tmp_path / "w", micro_data, "--config.train.num_stepz=3", check=False)
    assert result.returncode != 0 and "num_stepz" in result.stderr


def test_unknown_time_sampling_fails_before_the_workdir_is_made(tmp_path):
    from mdiff_jax.training.pretrain import train_and_evaluate

    config = _micro_config()
    config.train.time_sampling = "cosine"
    with pytest.raises(ValueError, match=r"train.time_sampling: 'cosine' is not one of \('uniform', 'log_snr'\)"):
        train_and_evaluate(config, tmp_path / "w")
    assert not (tmp_path / "w").exists()


def _contents(workdir: Path) -> dict:
    return {str(p.relative_to(workdir)): p.read_bytes() for p in sorted(workdir.rglob("*")) if p.is_file()}


def test_refuses_foreign_workdir_and_changed_model(tmp_path, micro_data, straight):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    result = _run(foreign, micro_data, check=False)
    assert result.returncode != 0 and "refusing to overwrite" in result.stderr
    assert (foreign / "notes.txt").read_text() == "keep me"

    before = _contents(straight)
    result = _run(straight, micro_data, "--config.train.num_steps=8", "--config.model.hidden_dim=16", check=False)
    assert result.returncode != 0 and "model.hidden_dim" in result.stderr
    assert _contents(straight) == before  # nothing of the finished run was touched


def test_corrupt_scene_stops_naming_the_file(tmp_path, micro_data):
    data = tmp_path / "data"
    data.mkdir()
    for f in sorted(micro_data.glob("*.npz"))[:12]:
        (data / f.name).write_bytes(f.read_bytes())
    (data / "scene_003.npz").write_bytes(b"broken")
    result = _run(tmp_path / "w", data, check=False)
    assert result.returncode != 0 and "scene_003.npz" in result.stderr and "unreadable" in result.stderr


def test_four_device_data_parallel_matches_one_device(tmp_path, micro_data, straight):
    env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS="--xla_force_host_platform_device_count=4")
    four = subprocess.run(_command(tmp_path / "four", micro_data), cwd=ROOT, capture_output=True, text=True,
                          timeout=900, env=env)
    assert four.returncode == 0, four.stderr[-3000:]
    assert json.loads((tmp_path / "four" / "summary.json").read_text())["num_devices"] == 4
    assert json.loads((straight / "summary.json").read_text())["num_devices"] == 1
    losses = [[json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]
              for run in (straight, tmp_path / "four")]
    assert len(losses[0]) == len(losses[1]) == 6
    np.testing.assert_allclose(losses[1], losses[0], rtol=2e-4, atol=1e-5)


def test_restart_after_a_kill_before_the_first_checkpoint(tmp_path, micro_data, straight):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(straight, run)
    shutil.rmtree(run / "checkpoints")  # as if killed before its first checkpoint
    (run / "summary.json").unlink()
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{"step": 1, "loss": 99.0}\n')
    _run(run, micro_data)
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    assert (json.loads((run / "summary.json").read_text())["params_sha256"]
            == json.loads((straight / "summary.json").read_text())["params_sha256"])


def test_resume_from_a_checkpoint_without_the_data_seed(tmp_path):
    # Checkpoints of older runs and of run_dir.write_params_run hold no data seed: they resume with the config's,
    # the seed those runs drew their order from; a saved seed is continued even if the config's differs.
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    from mdiff_jax.training import checkpoint as ckpt
    from mdiff_jax.training.optim import make_optimizer
    from mdiff_jax.training.distributed import data_mesh, to_host
    from mdiff_jax.training.pretrain import _start_state, init_state

    config = _micro_config()
    config.seed = 5
    tx, _ = make_optimizer(config.train, steps_per_epoch=5)
    state = to_host(init_state(config, tx, jax.random.key(1)))
    state["data_position"] = {"epoch": np.int32(2), "index": np.int32(8)}  # no seed
    state["step"] = np.int32(7)
    saver = ckpt.Checkpointer(tmp_path / "old", async_save=False)
    saver.save(7, state)
    replicated = NamedSharding(data_mesh(), PartitionSpec())
    restored, step = _start_state(config, tx, saver, replicated)
    assert step == 7 and int(restored["step"]) == 7
    assert {k: int(v) for k, v in restored["data_position"].items()} == {"epoch": 2, "index": 8, "seed": 5}
    assert ckpt.tree_sha256(restored["params"]) == ckpt.tree_sha256(state["params"])

    saver = ckpt.Checkpointer(tmp_path / "new", async_save=False)
    saver.save(9, to_host(dict(restored, step=np.int32(9))))
    config.seed = 6
    again, step = _start_state(config, tx, saver, replicated)
    assert step == 9 and int(again["data_position"]["seed"]) == 5
