"""experiments.torch_reference, the PyTorch port of the reference used for the CPU speed baseline: it loads the
reference weights of fixture A by name and reproduces the recorded encoder, denoiser, loss and plan."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="the PyTorch baseline needs torch (not a project dependency)")

from conftest import requires_shared  # noqa: E402
from experiments import torch_reference as tr  # noqa: E402
from experiments import benchmark  # noqa: E402,F401  (one process with both: their flags must not collide)

# One thread: these tests check numbers, not speed, and on a busy 2-core machine two spin-waiting OpenMP threads
# made a tiny training step 20x slower. The fixture was recorded with one thread too.
torch.set_num_threads(1)

TOLERANCE = 1e-4
SAMPLE_TOLERANCE_M = 5e-3  # the plan is compared in metres; the solver amplifies float32 rounding ~150x at t = 1


def _load(fixture, name: str) -> dict:
    with np.load(fixture / name) as npz:
        return {k: torch.from_numpy(npz[k]) for k in npz.files}


def _max_error(a, b) -> float:
    return float((a.detach().double() - b.double()).abs().max())


def _tiny_config() -> tr.ReferenceConfig:
    return tr.ReferenceConfig(hidden_dim=32, encoder_depth=1, decoder_depth=1, num_heads=2)


@pytest.fixture(scope="module")
def fixture_a():
    fixture = requires_shared("reference_parity", "A")
    meta = json.loads((fixture / "meta.json").read_text())["config"]
    config = tr.ReferenceConfig(**{k: meta[k] for k in ("hidden_dim", "encoder_depth", "decoder_depth",
                                                        "num_heads")})
    model = tr.DiffusionPlanner(config)
    model.load_state_dict(_load(fixture, "params.npz"), strict=True)
    model.eval()
    return fixture, model


def _shapes(path) -> list[tuple[str, list[int]]]:
    rows = [line.split(maxsplit=1) for line in path.read_text().splitlines() if line.strip()]
    return [(name, json.loads(shape)) for name, shape in rows]


@pytest.mark.parametrize("config_file, config", [
    ("param_shapes.txt", tr.ReferenceConfig(hidden_dim=64, encoder_depth=2, decoder_depth=2, num_heads=4)),
    ("param_shapes_default_config.txt", tr.ReferenceConfig()),
])
def test_state_dict_keys_and_shapes_are_the_reference_ones(config_file, config):
    expected = _shapes(requires_shared("reference_parity", "A", config_file))
    ours = [(k, list(v.shape)) for k, v in tr.DiffusionPlanner(config).state_dict().items()]
    assert ours == expected


def test_parameter_count_at_the_default_config():
    assert tr.count_params(tr.DiffusionPlanner()) == 6_042_628


def test_encoder_matches_fixture(fixture_a):
    fixture, model = fixture_a
    expected = _load(fixture, "encoder_out.npz")
    with torch.no_grad():
        encoding = model.encoder(_load(fixture, "inputs_normalized.npz"))["encoding"]
    assert _max_error(encoding, expected["encoding"]) <= TOLERANCE


def test_denoiser_matches_fixture(fixture_a):
    fixture, model = fixture_a
    io = _load(fixture, "denoiser_io.npz")
    with torch.no_grad():
        output = model.decoder.decoder.dit(io["x_t"], io["t"], io["cross_c"], io["route_lanes"],
                                           io["neighbor_current_mask"])
    assert _max_error(output, io["output"]) <= TOLERANCE


def test_loss_and_gradients_match_fixture(fixture_a):
    fixture, model = fixture_a
    io = _load(fixture, "loss_io.npz")
    inputs = _load(fixture, "inputs_normalized.npz")
    futures = tr.prepare_futures(io["ego_agent_future"], io["neighbor_agents_future"],
                                 model.config.predicted_neighbor_num)
    assert _max_error(futures[1], io["neighbors_future_prepared"]) == 0.0
    assert torch.equal(futures[2], io["neighbor_future_mask"])
    # As the fixture was recorded: dropout off everywhere, only the Decoder's own flag set to take its training branch.
    model.zero_grad()
    model.decoder.decoder.training = True
    try:
        losses = tr.diffusion_loss(model, inputs, *futures, t=io["t"], z=io["z"])
        losses["loss"].backward()
    finally:
        model.eval()
    for key in ("loss", "ego_planning_loss", "neighbor_prediction_loss", "score"):
        assert _max_error(losses[key], io[key]) <= TOLERANCE, key
    grads = dict(model.named_parameters())
    for key in io:
        if key.startswith("grad__"):
            assert _max_error(grads[key[len("grad__"):]].grad, io[key]) <= TOLERANCE, key
    norm = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in model.parameters()))
    assert float(norm) == pytest.approx(float(io["grad_global_norm"]), rel=1e-3)
    model.zero_grad()


def test_plan_from_recorded_noise_matches_fixture(fixture_a):
    fixture, model = fixture_a
    io = _load(fixture, "sample_io.npz")
    prediction = tr.plan(model, _load(fixture, "inputs_normalized.npz"), noise=io["randn_draw"])
    assert prediction.shape == io["prediction"].shape
    assert _max_error(prediction, io["prediction"]) <= SAMPLE_TOLERANCE_M


def test_train_mode_draws_dropout():
    torch.manual_seed(0)
    config = _tiny_config()
    model = tr.DiffusionPlanner(config)
    data = tr.dense_inputs(config, batch=2)
    model.train()
    first, second = (model.encoder(data)["encoding"] for _ in range(2))
    assert not torch.equal(first, second)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model.encoder(data)["encoding"], model.encoder(data)["encoding"])


def test_training_step_updates_parameters_and_ema():
    torch.manual_seed(0)
    config = _tiny_config()
    model = tr.DiffusionPlanner(config)
    trainer = tr.ReferenceTrainer(model)
    data = tr.dense_inputs(config, batch=2)
    futures = (data.pop("ego_agent_future"), data.pop("neighbor_agents_future"))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    ema = trainer.model_ema.ema.state_dict()
    assert all(torch.equal(ema[k], before[k]) for k in before)

    losses = trainer.step(data, *futures)

    assert all(np.isfinite(v) and v > 0 for v in losses.values())
    after = model.state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    # A fresh model predicts x0 = 0 (adaLN-Zero), so at step 1 only the output layer has a non-zero gradient and
    # weight decay moves the other non-zero parameters.
    assert {"decoder.decoder.dit.final_layer.proj.4.weight", "decoder.decoder.dit.final_layer.proj.4.bias",
            "encoder.encoder.pos_emb.weight"} <= set(changed)
    ema = trainer.model_ema.ema.state_dict()
    for k in before:
        torch.testing.assert_close(ema[k], 0.999 * before[k] + 0.001 * after[k])
    assert any(not torch.equal(ema[k], before[k]) for k in changed)
    assert not any(p.requires_grad for p in trainer.model_ema.ema.parameters())


def test_timing_functions_report_medians_and_environment():
    sizes = dict(hidden_dim=32, encoder_depth=1, decoder_depth=1, num_heads=2, repeats=1)
    plan = tr.time_plan(**sizes)
    assert {"plan_ms", "encoder_ms", "denoiser_ms"} <= set(plan)
    assert plan["plan_ms"] > plan["denoiser_ms"] > 0
    train = tr.time_train_step(batch=1, **sizes)
    assert train["train_step_ms"] > 0 and train["examples_per_sec"] > 0
    for result in (plan, train):
        assert result["torch"] == torch.__version__
        assert result["num_threads"] == torch.get_num_threads()
        assert isinstance(result["jemalloc"], bool)
