"""Pre-training over two processes on JAX's distributed runtime (CPU, two devices each): equal to one process
with four devices, and a pair resumed after one of its processes was killed equal to an uninterrupted pair.
Closed-loop evaluation and GRPO with their batches sharded over four devices of one process: equal to one device."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import write_learnable_scenes
from mdiff_jax.data.loader import BatchIterator, SceneDataset

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "tests/configs/micro.py"
TIMEOUT = 600


def _micro_config():
    sys.path.insert(0, str(ROOT))
    from tests.configs.micro import get_config

    return get_config()


# The two-process runs compile the train step in four processes (about three minutes on 2 cores), and the GRPO
# runs on four forced devices against one compile the GRPO step in two subprocesses (about a minute with a cold
# cache): CI's second stage runs them (.ci/run sets MDIFF_MULTIPROCESS=1), so the main suite stays within its ten
# minutes.
multiprocess = pytest.mark.skipif(not os.environ.get("MDIFF_MULTIPROCESS"),
                                  reason="multi-process and GRPO multi-device runs: set MDIFF_MULTIPROCESS=1 (CI's "
                                         "second stage does)")


@pytest.fixture(scope="module")
def micro_data(tmp_path_factory):
    return write_learnable_scenes(tmp_path_factory.mktemp("micro_data"), _micro_config().data)


def _env(devices: int) -> dict:
    # The persistent compilation cache set up in conftest.py is inherited: the pairs compile the same programs.
    return dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu",
                XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _command(workdir: Path, data: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "experiments.pretrain", f"--config={CONFIG}", f"--workdir={workdir}",
            f"--config.data.dir={data}", *extra]


def _start_pair(workdir: Path, data: Path, logs: Path) -> list[subprocess.Popen]:
    """Two processes of one run; their output goes to files (two pipes read one after the other can deadlock)."""
    logs.mkdir(parents=True, exist_ok=True)
    address = f"localhost:{_free_port()}"
    procs = []
    for i in range(2):
        args = _command(workdir, data, f"--coordinator_address={address}", "--num_processes=2", f"--process_id={i}")
        procs.append(subprocess.Popen(args, cwd=ROOT, env=_env(2), stdout=(logs / f"{i}.out").open("w"),
                                      stderr=(logs / f"{i}.err").open("w")))
    return procs


def _finish_pair(procs, logs: Path) -> list[dict]:
    """Waits for both processes; returns the JSON each printed last."""
    try:
        for proc in procs:
            proc.wait(timeout=TIMEOUT)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
    for i, proc in enumerate(procs):
        assert proc.returncode == 0, (logs / f"{i}.err").read_text()[-3000:]
    # The last JSON line: the CPU collectives print their connection lines to stdout as well.
    return [json.loads([line for line in (logs / f"{i}.out").read_text().splitlines() if line.startswith("{")][-1])
            for i in range(2)]


def _params(workdir: Path) -> dict:
    from mdiff_jax.training import run_dir

    state, _ = run_dir.load_state_tree(workdir)
    return {"params": state["params"], "ema_params": state["ema_params"]}


def _losses(workdir: Path) -> list[float]:
    return [json.loads(line)["loss"] for line in (workdir / "metrics.jsonl").read_text().splitlines()]


# A per-token constant that every following LayerNorm removes (the residual stream and the token mean carry it
# into the encoder's norm): its gradient is zero up to rounding, and AdamW (eps 1e-8) turns that rounding noise
# into steps of the size of the learning rate. Any other program (four devices against one, in one process, as
# well) draws other noise, so these leaves differ by ~1e-4 between any two different programs.
ROUNDING_DRIVEN = "['token_pre_project']['fc2']['bias']"


def _assert_close_trees(actual, expected, atol=1e-5, skip: str | None = None) -> int:
    """Every leaf of ``actual`` within ``atol`` of ``expected`` but those whose path contains ``skip``; returns how
    many were skipped."""
    import jax

    leaves = jax.tree_util.tree_leaves_with_path(expected)
    assert len(leaves) == len(jax.tree.leaves(actual)) > 0
    skipped = 0
    for (path, want), got in zip(leaves, jax.tree.leaves(actual)):
        name = jax.tree_util.keystr(path)
        if skip is not None and skip in name:
            skipped += 1
            continue
        np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=name)
    return skipped


@pytest.fixture(scope="module")
def one_process(tmp_path_factory, micro_data):
    """The micro run in one process with four devices."""
    workdir = tmp_path_factory.mktemp("one") / "run"
    result = subprocess.run(_command(workdir, micro_data), cwd=ROOT, env=_env(4), capture_output=True, text=True,
                            timeout=TIMEOUT)
    assert result.returncode == 0, result.stderr[-3000:]
    return workdir


@pytest.fixture(scope="module")
def pair(tmp_path_factory, micro_data):
    """The micro run in two processes with two devices each; ``(workdir, [what each process printed])``."""
    base = tmp_path_factory.mktemp("pair")
    printed = _finish_pair(_start_pair(base / "run", micro_data, base / "logs"), base / "logs")
    return base / "run", printed


@multiprocess
def test_two_processes_train_as_one_process_with_as_many_devices(one_process, pair):
    workdir, printed = pair
    summary = json.loads((workdir / "summary.json").read_text())
    assert (summary["num_processes"], summary["num_devices"], summary["steps"]) == (2, 4, 6)
    assert json.loads((one_process / "summary.json").read_text())["num_devices"] == 4
    # Process 0 printed the summary, process 1 only its step count and parameter hash: the same parameters.
    assert printed[0]["params_sha256"] == printed[1]["params_sha256"] == summary["params_sha256"]
    assert printed[1]["process_index"] == 1 and "ade_model" not in printed[1]
    # One metrics line per step (process 0 alone writes the log).
    assert [json.loads(line)["step"] for line in (workdir / "metrics.jsonl").read_text().splitlines()] == list(
        range(1, 7))
    np.testing.assert_allclose(_losses(workdir), _losses(one_process), rtol=0, atol=1e-5)
    # Two programs (cross-process all-reduce or not): equal up to the leaves that only rounding moves (one per
    # encoder with a token mixer, in params and in ema_params).
    skipped = _assert_close_trees(_params(workdir), _params(one_process), skip=ROUNDING_DRIVEN)
    assert 0 < skipped <= 8
    one = json.loads((one_process / "summary.json").read_text())
    for key in ("ade_model", "ade_model_median", "ade_constant_velocity"):
        assert summary[key] == pytest.approx(one[key], abs=1e-5), key


@multiprocess
def test_a_killed_pair_restarted_resumes_as_the_uninterrupted_pair(tmp_path, micro_data, pair):
    workdir, logs = tmp_path / "run", tmp_path / "logs"
    procs = _start_pair(workdir, micro_data, logs)
    deadline = time.time() + TIMEOUT
    while (not (workdir / "checkpoints" / "2").exists() and time.time() < deadline
           and all(p.poll() is None for p in procs)):
        time.sleep(0.05)
    procs[1].send_signal(signal.SIGKILL)
    procs[1].wait()
    # The survivor cannot finish a step without its peer; a cluster scheduler would end it, here we do.
    try:
        procs[0].wait(timeout=20)
    except subprocess.TimeoutExpired:
        procs[0].kill()
        procs[0].wait()
    assert (workdir / "checkpoints" / "2").exists(), (logs / "0.err").read_text()[-3000:]
    assert not (workdir / "summary.json").exists(), "the run finished before it could be killed"

    printed = _finish_pair(_start_pair(workdir, micro_data, tmp_path / "logs2"), tmp_path / "logs2")
    for i in range(2):
        assert "resumed from" in (tmp_path / "logs2" / f"{i}.err").read_text()
    uninterrupted, _ = pair
    assert printed[0]["resumed_from_step"] >= 2 and printed[0]["steps"] == 6
    assert [json.loads(line)["step"] for line in (workdir / "metrics.jsonl").read_text().splitlines()] == list(
        range(1, 7))
    np.testing.assert_allclose(_losses(workdir), _losses(uninterrupted), rtol=0, atol=1e-5)
    _assert_close_trees(_params(workdir), _params(uninterrupted))


def test_the_rows_of_each_process_make_up_the_global_batch(micro_data):
    data = SceneDataset(micro_data, _micro_config().data)
    batches = {}
    for rows in (None, (0, 2), (2, 4)):
        with BatchIterator(data, batch_size=4, seed=3, num_epochs=2, to_device=None, rows=rows) as it:
            batches[rows] = list(it)
    whole, first, second = batches[None], batches[(0, 2)], batches[(2, 4)]
    assert len(whole) == len(first) == len(second) == 2 * (len(data) // 4)
    for (full, at), (a, at_a), (b, at_b) in zip(whole, first, second):
        assert at == at_a == at_b  # every process stands where the one-process run stands
        for key in full:
            np.testing.assert_array_equal(np.concatenate([a[key], b[key]]), full[key])


def test_a_bad_file_in_a_process_rows_repeats_a_good_scene(tmp_path, micro_data):
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    for f in sorted(micro_data.glob("*.npz"))[:8]:
        (data_dir / f.name).write_bytes(f.read_bytes())
    data = SceneDataset(data_dir, _micro_config().data, skip_bad=True)
    order = data.epoch_order(0, 0, shuffle=False)
    (data_dir / data.files[order[1]].name).write_bytes(b"broken")
    with BatchIterator(data, batch_size=4, shuffle=False, num_epochs=1, to_device=None, rows=(0, 2)) as it:
        (batch, position), _ = list(it)
    assert position.index == 4  # the position moves by the whole global batch regardless
    np.testing.assert_array_equal(batch["ego_current_state"][1], batch["ego_current_state"][0])
    assert str(data.files[order[1]]) in data.skipped


def test_one_process_unless_a_multi_process_launch_is_detected(monkeypatch):
    from mdiff_jax.training import distributed

    for key in list(os.environ):
        if key.startswith(("SLURM_", "OMPI_", "TPU_", "MEGASCALE_")):
            monkeypatch.delenv(key)
    assert distributed.detected_cluster() is None
    assert distributed.initialize() is False  # nothing detected: no runtime, no error
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "node1", "SLURM_PROCID": "0", "SLURM_LOCALID": "0"}
    for key, value in slurm.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("SLURM_NTASKS", "1")
    assert distributed.detected_cluster() is None  # a one-task job is one process
    monkeypatch.setenv("SLURM_NTASKS", "2")
    assert distributed.detected_cluster() == "slurm"
    assert distributed.initialize(auto_detect=False) is False


_CLOSED_LOOP_SCRIPT = r"""
import json, sys
import jax
sys.path.insert(0, "tests")
from conftest import small_data_config
from experiments.configs import tiny
from mdiff_jax.config import data_config
from mdiff_jax.data.synthetic import generate_scenes
from mdiff_jax.eval import closed_loop_eval
from mdiff_jax.model import network
from mdiff_jax.sim import scenario

config = tiny.get_config()
config.data = small_data_config()
config.data.future_len = 20  # the LQR needs more than 10 plan steps
config.model.strategies = ("base",)
config.model.hidden_dim = 32
config.model.encoder_depth = config.model.decoder_depth = 1
config.diffusion.num_steps = 2
params = network.random_params(config, seed=0)
scenarios = [scenario.from_scene(s) for s in generate_scenes(0, (0, 1, 5, 9), data_config())]
out = {"sharded_over": [getattr(closed_loop_eval.scenario_sharding(n), "num_devices", 1) for n in (4, 3)]}
for name, devices in (("one", jax.local_devices()[:1]), ("all", None)):
    out[name] = closed_loop_eval.evaluate_closed_loop(
        config, params, scenarios, num_steps=12, plan_interval=5, batch=4, baselines=False,
        log_replay_fractions=(0.7,), devices=devices)
print(json.dumps(out))
"""


def test_closed_loop_evaluation_sharded_over_devices_equals_one_device():
    result = subprocess.run([sys.executable, "-c", _CLOSED_LOOP_SCRIPT], cwd=ROOT, env=_env(4), capture_output=True,
                            text=True, timeout=TIMEOUT)
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["sharded_over"] == [4, 1]  # a batch of 3 does not divide over 4 devices: it runs on one
    one, sharded = out["one"], out["all"]
    assert set(one["per_scenario_score"]) == {"base", "log_replay_at_0.700"}
    for name in one["per_scenario_score"]:
        np.testing.assert_allclose(sharded["per_scenario_score"][name], one["per_scenario_score"][name], atol=1e-3)
        for gate, values in one["per_scenario_gates"][name].items():
            np.testing.assert_allclose(sharded["per_scenario_gates"][name][gate], values, atol=1e-5, err_msg=gate)
    # Means over a float32 rollout (mean_speed ~25 m/s): equal to float32 precision.
    for column, value in one["strategies"]["base"].items():
        assert sharded["strategies"]["base"][column] == pytest.approx(value, rel=1e-5, abs=1e-6), column



# GRPO of one head (the micro run's settings of tests/test_grpo_run.py) for 3 steps of 4 scenes, G 4, two updates a
# step; on four devices one scene and its group per device. One process with several devices first asks for a batch
# of 6. Arguments: init, workdir [, coordinator address, number of processes, process id].
_GRPO_SCRIPT = r"""
import json, logging, sys
import jax
logging.basicConfig(level=logging.INFO)
sys.path.insert(0, "tests")
from mdiff_jax.training import distributed

init, workdir, *cluster = sys.argv[1:]
if cluster:
    distributed.initialize(cluster[0], int(cluster[1]), int(cluster[2]))
from test_grpo_run import _grpo_config
from mdiff_jax.rl import grpo
from mdiff_jax.training.grpo_run import run_grpo

out = {}
if jax.process_count() == 1 and jax.device_count() > 1:
    uneven = _grpo_config("aggressive")
    uneven.train.batch_size = 6
    try:
        run_grpo(uneven, init, workdir + "_uneven")
    except ValueError as e:
        out["uneven"] = str(e)
config = _grpo_config("aggressive")
config.train.batch_size = 4
config.train.checkpoint_every = 3
config.eval.num_scenes = config.eval.batch_size = 2
summary = run_grpo(config, init, workdir)
out.update(num_devices=summary.get("num_devices"), params_sha256=summary["params_sha256"],
           programs=grpo.grpo_step._cache_size())
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def grpo_heads(tmp_path_factory):
    """A random-weights micro run with synthetic scenes, transferred to a base and an aggressive head; two sampler
    steps, so each GRPO program compiles in seconds."""
    from mdiff_jax.model import network
    from mdiff_jax.training import run_dir
    from mdiff_jax.training.pretrain import prepare_data

    root = tmp_path_factory.mktemp("grpo_heads")
    config = _micro_config()
    config.data.num_synthetic = 8
    config.diffusion.num_steps = 2
    prepare_data(config, root / "pre")
    run_dir.write_params_run(root / "pre", config, network.random_params(config, 0))
    run_dir.transfer_heads(root / "pre", root / "heads", ["base", "aggressive"])
    return root / "heads"


def _grpo_run(init: Path, workdir: Path, devices: int) -> dict:
    result = subprocess.run([sys.executable, "-c", _GRPO_SCRIPT, str(init), str(workdir)], cwd=ROOT,
                            env=_env(devices), capture_output=True, text=True, timeout=TIMEOUT)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"is split over {devices} devices" in result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def _named_leaves(tree) -> dict:
    import jax

    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(tree)}


@pytest.fixture(scope="module")
def grpo_four(tmp_path_factory, grpo_heads):
    """GRPO in one process with four devices: (workdir, what it printed)."""
    workdir = tmp_path_factory.mktemp("grpo_four") / "four"
    return workdir, _grpo_run(grpo_heads, workdir, 4)


def _compare_grpo_runs(sharded: Path, one: Path, init: Path) -> None:
    """The trained head within 1e-5 and the step metrics within rounding of each other; every other leaf bitwise."""
    from mdiff_jax.training import run_dir

    # The programs differ in rounding only: rollouts of 1 scene per device instead of 4 round their float32 matmuls
    # differently, and the head's gradient is summed over devices (and processes) in another order. Four devices
    # against one, the reward terms differ by < 4e-6 relative (measured): rel 1e-4. kl_old sums squared gaps of 16
    # coordinates over sigma_MC at its 0.01 floor, which amplifies them (< 5e-5 measured): rel 3e-4. The clip and
    # degenerate fractions count samples, none of them within rounding of the clip boundary or the degenerate
    # threshold: equal. (Advantages of near-constant groups amplify the rounding by mean / std: not compared.)
    records = {run: [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
               for run in (sharded, one)}
    assert [r["step"] for r in records[sharded]] == [r["step"] for r in records[one]] == [1, 2, 3]
    for got, want in zip(records[sharded], records[one]):
        for key in ("reward_mean", "reward_std", "reward/velocity_mean"):
            assert got[key] == pytest.approx(want[key], rel=1e-4), (got["step"], key)
        assert got["kl_old"] == pytest.approx(want["kl_old"], rel=3e-4), got["step"]
        for key in ("clip_fraction", "clip_fraction_mean", "degenerate_fraction", "ratio_dev_first"):
            assert got[key] == want[key], (got["step"], key)

    # The trained head: the rounding above moves it by < 3e-7 (measured), 30 times below atol 1e-5, while the 3 steps
    # move it by > 1e-4 (measured 2e-3), so a gradient reduced over a part of the batch would miss it. Every other
    # leaf is passed through: bitwise.
    (got_state, _), (want_state, _), (init_state, _) = (run_dir.load_state_tree(d) for d in (sharded, one, init))
    head = "['decoder']['heads']['aggressive']"
    for tree in ("params", "ema_params"):
        got, before = _named_leaves(got_state[tree]), _named_leaves(init_state[tree])
        moved = 0.0
        for path, want in _named_leaves(want_state[tree]).items():
            if path.startswith(head):
                np.testing.assert_allclose(got[path], want, rtol=0, atol=1e-5, err_msg=path)
                moved = max(moved, float(np.abs(want - before[path]).max()))
            else:
                assert got[path].tobytes() == want.tobytes(), path
        assert moved > 1e-4, tree


@multiprocess
def test_grpo_sharded_over_devices_equals_one_device(tmp_path, grpo_heads, grpo_four):
    four, sharded = grpo_four
    one = _grpo_run(grpo_heads, tmp_path / "one", 1)
    assert (sharded["num_devices"], one["num_devices"]) == (4, 1)
    # The step's state comes back replicated as it went in (also after the old-policy sync): one program.
    assert sharded["programs"] == one["programs"] == 1
    assert "train.batch_size=6" in sharded["uneven"] and "4 devices" in sharded["uneven"]
    assert not (four.parent / "four_uneven").exists()
    _compare_grpo_runs(four, tmp_path / "one", grpo_heads)


@multiprocess
def test_grpo_two_processes_train_as_one_process_with_as_many_devices(tmp_path, grpo_heads, grpo_four):
    logs, address = tmp_path / "logs", f"localhost:{_free_port()}"
    logs.mkdir()
    procs = [subprocess.Popen([sys.executable, "-c", _GRPO_SCRIPT, str(grpo_heads), str(tmp_path / "pair"), address,
                               "2", str(i)], cwd=ROOT, env=_env(2), stdout=(logs / f"{i}.out").open("w"),
                              stderr=(logs / f"{i}.err").open("w")) for i in range(2)]
    printed = _finish_pair(procs, logs)
    summary = json.loads((tmp_path / "pair" / "summary.json").read_text())
    assert (summary["num_processes"], summary["num_devices"], printed[0]["num_devices"]) == (2, 4, 4)
    assert printed[0]["params_sha256"] == printed[1]["params_sha256"] == summary["params_sha256"]
    assert printed[1]["num_devices"] is None  # process 1 wrote no summary
    _compare_grpo_runs(tmp_path / "pair", grpo_four[0], grpo_heads)


def test_closed_loop_says_once_when_a_batch_runs_on_one_device(caplog):
    import jax  # pylint: disable=import-outside-toplevel

    from mdiff_jax.eval import closed_loop_eval  # pylint: disable=import-outside-toplevel

    two = jax.devices()[:1] * 2  # the check reads only the count; an uneven batch never builds the mesh
    closed_loop_eval._warn_one_device.cache_clear()
    with caplog.at_level("WARNING"):
        assert closed_loop_eval.scenario_sharding(3, two) is None
        assert closed_loop_eval.scenario_sharding(3, two) is None
    warned = [r.getMessage() for r in caplog.records if "does not divide over 2 devices" in r.getMessage()]
    assert len(warned) == 1 and "batch of 3 scenarios" in warned[0]
    assert closed_loop_eval.scenario_sharding(4, jax.devices()[:1]) is None  # one device: nothing to say
