"""Checkpoints (fallback on a damaged latest), metrics log truncation on resume, the lr schedule, EMA, hashing."""

from __future__ import annotations

import json
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mdiff_jax.training import checkpoint as ckpt
from mdiff_jax.training.metrics import MetricsLog, Progress, format_duration, write_json_atomic
from mdiff_jax.training.optim import ema_update, make_optimizer, warmup_then_constant


def _state(value: float):
    params = {"w": jnp.full((3, 2), value, jnp.float32), "b": jnp.zeros((2,), jnp.float32)}
    tx = optax.adam(1e-3)
    return {"params": params, "opt_state": tx.init(params), "step": jnp.int32(value)}


def test_save_restore_round_trip_keeps_optax_structure(tmp_path):
    saver = ckpt.Checkpointer(tmp_path, max_to_keep=2, async_save=False)
    saver.save(5, _state(5.0))
    state, step = saver.restore(_state(0.0))
    assert step == 5
    np.testing.assert_array_equal(state["params"]["w"], np.full((3, 2), 5.0))
    assert type(state["opt_state"][0]).__name__ == "ScaleByAdamState"
    saver.close()


def test_keeps_last_k(tmp_path):
    saver = ckpt.Checkpointer(tmp_path, max_to_keep=2, async_save=False)
    for step in (1, 2, 3):
        saver.save(step, _state(float(step)))
    assert saver.all_steps() == [2, 3]
    saver.close()


def test_corrupt_latest_falls_back_with_warning_naming_it(tmp_path, caplog):
    saver = ckpt.Checkpointer(tmp_path, max_to_keep=3, async_save=False)
    saver.save(1, _state(1.0))
    saver.save(2, _state(2.0))
    saver.close()
    latest = tmp_path / "checkpoints" / "2"
    for f in latest.rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "metadata" not in f.name:
            f.write_bytes(b"\x00garbage" * 3)
    saver = ckpt.Checkpointer(tmp_path, max_to_keep=3, async_save=False)
    state, step = saver.restore(_state(0.0))
    assert step == 1
    np.testing.assert_array_equal(state["params"]["w"], np.full((3, 2), 1.0))
    assert str(latest) in caplog.text and "falling back" in caplog.text
    saver.close()


def test_missing_latest_item_falls_back(tmp_path, caplog):
    saver = ckpt.Checkpointer(tmp_path, max_to_keep=3, async_save=False)
    saver.save(1, _state(1.0))
    saver.save(2, _state(2.0))
    saver.close()
    shutil.rmtree(tmp_path / "checkpoints" / "2" / ckpt.STATE_ITEM)
    saver = ckpt.Checkpointer(tmp_path, async_save=False)
    _, step = saver.restore(_state(0.0))
    assert step == 1 and "checkpoints/2" in caplog.text
    saver.close()


def test_no_checkpoint_returns_none(tmp_path):
    saver = ckpt.Checkpointer(tmp_path, async_save=False)
    assert saver.restore(_state(0.0)) is None and saver.latest_step() is None
    saver.close()


def test_tree_sha256_sees_every_byte_and_ignores_dict_order():
    a = {"x": np.arange(4, dtype=np.float32), "y": {"z": np.ones(2, np.float32)}}
    b = {"y": {"z": np.ones(2, np.float32)}, "x": np.arange(4, dtype=np.float32)}
    assert ckpt.tree_sha256(a) == ckpt.tree_sha256(b)
    c = {"x": np.arange(4, dtype=np.float32), "y": {"z": np.array([1.0, np.nextafter(np.float32(1), np.float32(2))], np.float32)}}
    assert ckpt.tree_sha256(a) != ckpt.tree_sha256(c)
    assert ckpt.tree_sha256(a, a) != ckpt.tree_sha256(a)


def test_metrics_truncate_after_drops_lines_past_the_checkpoint(tmp_path):
    log = MetricsLog(tmp_path)
    for step in (10, 20, 30):
        log.write({"step": step, "loss": np.float32(step / 10)})
    with log.path.open("a") as f:
        f.write('{"step": 40, "lo')  # a line cut by a kill
    log.truncate_after(20)
    assert [r["step"] for r in log.read()] == [10, 20]
    assert log.read()[0]["loss"] == pytest.approx(1.0)


def test_write_json_atomic_and_nonfinite(tmp_path):
    write_json_atomic(tmp_path / "s.json", {"a": np.float32(1.5), "b": float("nan")})
    data = json.loads((tmp_path / "s.json").read_text())
    assert data == {"a": 1.5, "b": "nan"}
    assert not list(tmp_path.glob(".*tmp"))


def test_reference_warmup_schedule_is_per_epoch():
    schedule = warmup_then_constant(5e-4, steps_per_epoch=10, warmup_epochs=5)
    factors = [float(schedule(epoch * 10 + 3)) / 5e-4 for epoch in range(7)]
    np.testing.assert_allclose(factors, [0.1, 0.325, 0.55, 0.775, 1.0, 1.0, 1.0], rtol=1e-6)
    assert float(schedule(0)) == float(schedule(9))


def test_cosine_schedule_warms_up_per_epoch_then_decays_to_its_floor():
    import ml_collections

    train = ml_collections.ConfigDict(dict(learning_rate=1e-3, warmup_epochs=3, num_steps=1000, lr_schedule="cosine",
                                           lr_final_fraction=0.1, grad_clip_norm=1.0, weight_decay=0.0))
    _, schedule = make_optimizer(train, steps_per_epoch=100)
    np.testing.assert_allclose([float(schedule(s)) for s in (0, 150, 200, 600, 1000, 2000)],
                               [1e-4, 5.5e-4, 1e-3, 1e-3 * (0.1 + 0.9 * 0.5), 1e-4, 1e-4], rtol=1e-5)
    assert float(schedule(300)) < float(schedule(250)) < 1e-3
    with pytest.raises(ValueError, match="lr_schedule must be one of .*got 'step'"):
        make_optimizer(ml_collections.ConfigDict(dict(train.to_dict(), lr_schedule="step")), 100)


def test_ema_update():
    ema = ema_update({"w": jnp.zeros(2)}, {"w": jnp.ones(2)}, 0.999)
    np.testing.assert_allclose(ema["w"], [0.001, 0.001], rtol=1e-5)


def test_progress_line_shows_rate_and_eta():
    progress = Progress(total_steps=100, examples_per_step=8)
    progress.line(1, loss=1.0)
    text = progress.line(11, loss=0.5)
    assert text.startswith("step 11/100 (11%) loss 0.5") and "ex/s" in text and "ETA" in text
    assert format_duration(3725) == "1h02m05s" and format_duration(65) == "1m05s"


def test_an_equal_config_view_reuses_the_compiled_program():
    """``static_view`` keys jit's own cache on the contents of the blocks a function reads: a planner called with a
    fresh config that differs only in the training schedule runs the program already compiled, one that differs in
    the model compiles another, and a view is hashable and equal exactly when those blocks are."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from configs import micro

    from experiments.benchmark import dense_scene
    from mdiff_jax.config import static_view
    from mdiff_jax.eval import figures
    from mdiff_jax.model import network

    def config(steps=1, temperature=0.5):
        c = micro.get_config()
        c.train.num_steps, c.diffusion.temperature = steps, temperature
        return c

    assert static_view(config(), "model", "diffusion") == static_view(config(steps=40), "model", "diffusion")
    assert hash(static_view(config(), "model")) == hash(static_view(config(steps=40), "model"))
    assert static_view(config(), "diffusion") != static_view(config(temperature=0.0), "diffusion")
    params = network.random_params(config())
    scenes = dense_scene(config(), 1)
    compiled = figures._plan_all_strategies._cache_size()
    first = figures.plan_strategies(config(), params, scenes)
    again = figures.plan_strategies(config(steps=40), params, scenes)
    assert figures._plan_all_strategies._cache_size() == compiled + 1
    assert all(np.array_equal(first[k], again[k]) for k in first)
    figures.plan_strategies(config(temperature=0.0), params, scenes)
    assert figures._plan_all_strategies._cache_size() == compiled + 2



def test_workdir_check_accepts_fields_added_since_and_refuses_changed_ones(tmp_path):
    """A run saved before the library gained a field (here ``diffusion.guidance``, whose default is the earlier
    behaviour) resumes; a changed field is refused by name."""
    from mdiff_jax.config import get_base_config
    from mdiff_jax.training import run_dir

    config = get_base_config()
    run_dir.write_config(tmp_path, config)
    saved = json.loads((tmp_path / "config.json").read_text())
    del saved["diffusion"]["guidance"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    run_dir.check_workdir(config, tmp_path)
    config.diffusion.guidance = "collision"  # a non-default value the saved run did not have
    with pytest.raises(ValueError, match=r"diffusion\.guidance"):
        run_dir.check_workdir(config, tmp_path)
    config.diffusion.guidance = ""
    config.diffusion.num_steps = 5
    with pytest.raises(ValueError, match=r"diffusion\.num_steps"):
        run_dir.check_workdir(config, tmp_path)


def _saved_with_model_fields(workdir, config, **fields):
    """Writes ``config`` as a run's config.json with extra ``model`` fields (as a run made before they were
    removed holds them)."""
    from mdiff_jax.training import run_dir

    run_dir.write_config(workdir, config)
    saved = json.loads((workdir / "config.json").read_text())
    saved["model"].update(fields)
    (workdir / "config.json").write_text(json.dumps(saved))


def test_removed_fields_at_the_current_behaviour_are_dropped_once_logged(tmp_path, caplog):
    """A run saved with the removed ``model.x0_skip_sigma_data`` = 0 (no x0 preconditioning) and
    ``model.cpu_kernels`` (either value: they never changed the parameters) reads and resumes without them."""
    from mdiff_jax.config import get_base_config
    from mdiff_jax.training import run_dir

    config = get_base_config()
    for cpu_kernels in (True, False):
        workdir = tmp_path / str(cpu_kernels)
        _saved_with_model_fields(workdir, config, x0_skip_sigma_data=0.0, cpu_kernels=cpu_kernels)
        with caplog.at_level("INFO"):
            run_dir.check_workdir(config, workdir)
            for _ in range(2):
                loaded = run_dir.read_config(workdir)
        assert "x0_skip_sigma_data" not in loaded.model and "cpu_kernels" not in loaded.model
        assert loaded.model.to_dict() == config.model.to_dict()
        for field in ("model.x0_skip_sigma_data", "model.cpu_kernels"):
            logged = [r for r in caplog.records if field in r.getMessage() and str(workdir) in r.getMessage()]
            assert len(logged) == 1 and logged[0].levelname == "INFO", field


def test_a_removed_field_at_another_value_is_refused_naming_file_field_and_value(tmp_path):
    """A run trained with x0 preconditioning (sigma_data 0.5) computes something this code cannot: reading it,
    resuming it and loading its model all stop with the file, the field and the value."""
    from mdiff_jax.config import get_base_config
    from mdiff_jax.training import run_dir

    config = get_base_config()
    _saved_with_model_fields(tmp_path, config, x0_skip_sigma_data=0.5, cpu_kernels=True)
    message = re.escape(f"{tmp_path / 'config.json'}: model.x0_skip_sigma_data = 0.5")
    for load in (run_dir.read_config, lambda w: run_dir.check_workdir(config, w), run_dir.load_model):
        with pytest.raises(ValueError, match=message):
            load(tmp_path)
