"""The GRPO experiment (``mdiff_jax.training.grpo_run``, ``experiments.grpo``) on the micro model: outputs, the
head-only guarantee across strategies, resume without rerunning finished strategies, and the refusals.

One module-scoped run (aggressive then conservative, 3 steps each, G 4, B 2) serves most tests; the init is a
random-weights micro run with synthetic scenes, transferred to four heads.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import ml_collections
import numpy as np
import pytest

from mdiff_jax.data.loader import SceneDataset
from mdiff_jax.model import network
from mdiff_jax.training import checkpoint, run_dir
from mdiff_jax.training.grpo_run import run_grpo, split_validation
from mdiff_jax.training.pretrain import prepare_data

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from experiments.configs.grpo_tiny import get_config as grpo_tiny_config  # noqa: E402
from tests.configs.micro import get_config as micro_config  # noqa: E402

HEADS = ["base", "aggressive", "conservative", "comfortable"]
TRAINED = ("aggressive", "conservative")
# The micro settings, as config overrides (used in-process and on the command line alike).
OVERRIDES = {
    "grpo.group_size": 4, "grpo.mc_samples": 2, "grpo.learning_rate": 1e-2, "grpo.steps_per_epoch": 2,
    "train.batch_size": 2, "train.num_steps": 3, "train.log_every": 1, "train.checkpoint_every": 1,
    "train.keep_checkpoints": 10, "train.async_checkpoints": False,
    "eval.num_scenes": 4, "eval.batch_size": 4, "eval.sde_samples": 0,  # the command-line test covers it
    "selection.every": 0,  # grpo_tiny selects; test_the_selected_head_* covers it
}


def _grpo_config(strategy: str) -> ml_collections.ConfigDict:
    c = grpo_tiny_config()
    c.strategy = strategy
    for key, value in OVERRIDES.items():
        block, field = key.split(".")
        c[block][field] = value
    return c


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{'pre', 'heads', 'grpo'}: a micro run with synthetic scenes, its 4-head transfer, and GRPO of two heads."""
    root = tmp_path_factory.mktemp("grpo_run")
    config = micro_config()
    config.data.num_synthetic = 8
    prepare_data(config, root / "pre")  # the scenes a pre-training run would have generated
    run_dir.write_params_run(root / "pre", config, network.random_params(config, 0))
    run_dir.transfer_heads(root / "pre", root / "heads", HEADS)
    run_grpo(_grpo_config(",".join(TRAINED)), root / "heads", root / "grpo")
    return {"pre": root / "pre", "heads": root / "heads", "grpo": root / "grpo"}


def _leaves(tree) -> dict:
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(tree)}


def _in_head(path: str, heads) -> bool:
    return any(path.startswith(f"['decoder']['heads']['{h}']") for h in heads)


def test_outputs_name_every_figure_and_the_data_is_reused(runs):
    work = runs["grpo"]
    records = [json.loads(line) for line in (work / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5, 6]
    assert [(r["strategy"], r["strategy_step"]) for r in records] == [
        (s, k) for s in TRAINED for k in (1, 2, 3)]
    assert [r["old_policy_synced"] for r in records[:3]] == [False, True, False]  # steps_per_epoch = 2
    for key in ("reward_mean", "reward_std", "adv_mean", "adv_std", "adv_abs_mean", "ratio_mean", "ratio_std",
                "ratio_min", "ratio_max", "ratio_dev_first", "clip_fraction", "clip_fraction_mean", "kl_old",
                "kl_ref", "degenerate_fraction", "head_grad_norm", "loss", "examples_per_sec"):
        assert all(np.isfinite(r[key]) for r in records), key
    for term in ("velocity", "acceleration", "following_distance", "collision", "off_road", "speeding"):
        assert f"reward/{term}_mean" in records[0] and f"reward/{term}_std" in records[0], term
    # Each step samples once with pi_old and updates grpo_tiny's updates_per_batch times on those groups: its first
    # update is on-policy when pi_old was synchronised before it (steps 1 and 3 of each strategy), not otherwise.
    assert [r["ratio_dev_first"] <= 1e-5 for r in records[:3]] == [True, False, True]
    assert all(max(r["ratio_max"] - 1.0, 1.0 - r["ratio_min"]) > 1e-5 for r in records)  # the later updates'
    assert records[0]["kl_ref"] == pytest.approx(records[0]["kl_old"], rel=1e-5)  # pi_ref == pi_old at step 1
    assert all(r["kl_old"] > 0 for r in records)

    summary = json.loads((work / "summary.json").read_text())
    assert summary["strategy"] == "aggressive,conservative" and list(summary["strategies"]) == list(TRAINED)
    assert summary["steps"] == 6 and len(summary["params_sha256"]) == 64
    for name in TRAINED:
        result = summary["strategies"][name]
        assert result["strategy"] == name and result["steps"] == 3
        for when in ("before", "after"):
            for key in ("velocity", "acceleration", "jerk", "following_distance", "collision_rate",
                        "offroad_rate", "reward"):
                assert key in result[when], (name, when, key)
        assert result["reward_before"] == result["before"]["reward"]
        assert result["reward_after"] == result["after"]["reward"]
    assert json.loads((work / "results" / "aggressive.json").read_text()) == summary["strategies"]["aggressive"]
    # The scenes are the pre-training run's, found through the transfer's init.json: nothing was generated.
    assert not (work / "data").exists()
    assert json.loads((work / "init.json").read_text())["init"] == str(runs["heads"].absolute())


def test_only_the_trained_heads_change(runs):
    init_config, init_ema = run_dir.load_params(runs["heads"])
    config, ema = run_dir.load_params(runs["grpo"])
    _, raw = run_dir.load_params(runs["grpo"], ema=False)
    assert tuple(config.model.strategies) == tuple(HEADS)
    assert config.model.to_dict() == init_config.model.to_dict()
    before = _leaves(init_ema)
    for tree in (_leaves(raw), _leaves(ema)):
        assert tree.keys() == before.keys()
        for path, value in tree.items():
            if _in_head(path, TRAINED):
                continue
            assert value.dtype == before[path].dtype
            assert value.tobytes() == before[path].tobytes(), path  # bitwise, base and comfortable included
        for head in TRAINED:
            changed = [p for p in tree if _in_head(p, (head,)) and not np.array_equal(tree[p], before[p])]
            assert changed, head


def test_resume_mid_strategy_does_not_rerun_finished_ones(runs, tmp_path):
    work = tmp_path / "grpo"
    shutil.copytree(runs["grpo"], work)
    # As if killed after the first step of 'conservative' had been checkpointed (global step 4).
    for step in (5, 6):
        shutil.rmtree(work / "checkpoints" / str(step))
    (work / "results" / "conservative.json").unlink()
    (work / "summary.json").unlink()
    aggressive_result = (work / "results" / "aggressive.json").read_bytes()
    lines = (work / "metrics.jsonl").read_text().splitlines()
    with (work / "metrics.jsonl").open("a") as f:
        f.write('{"step": 5, "strategy": "conservative", "reward_mean": 99.0}\n')  # a line of the killed run

    summary = run_grpo(_grpo_config(",".join(TRAINED)), runs["heads"], work)
    assert summary["resumed_from_step"] == 4
    assert (work / "results" / "aggressive.json").read_bytes() == aggressive_result  # not rerun
    after = (work / "metrics.jsonl").read_text().splitlines()
    assert after[:4] == lines[:4] and [json.loads(line)["step"] for line in after] == [1, 2, 3, 4, 5, 6]
    # The resumed strategy continued from its step, data position, old head and optimizer state: bit-identical.
    original = json.loads((runs["grpo"] / "summary.json").read_text())
    assert summary["params_sha256"] == original["params_sha256"]

    # A finished run run again trains nothing and changes nothing.
    again = run_grpo(_grpo_config(",".join(TRAINED)), runs["heads"], work)
    assert again["params_sha256"] == original["params_sha256"] and again["resumed_from_step"] == 6
    assert (work / "metrics.jsonl").read_text().splitlines() == after


def test_a_larger_num_steps_extends_the_run(runs, tmp_path):
    """``run_grpo`` again with more steps continues the checkpoint's strategy as one longer run (Table 3's epochs)."""
    work = tmp_path / "cons"
    shorter = _grpo_config("conservative")
    shorter.train.num_steps = 2
    first = run_grpo(shorter, runs["heads"], work)
    assert first["steps"] == 2 and first["strategies"]["conservative"]["steps"] == 2
    longer = run_grpo(_grpo_config("conservative"), runs["heads"], work)  # 3 steps
    assert longer["resumed_from_step"] == 2 and longer["steps"] == 3 and longer["after"] != first["after"]
    assert [json.loads(line)["strategy_step"] for line in (work / "metrics.jsonl").read_text().splitlines()] == [
        1, 2, 3]
    # Bitwise the head of an uninterrupted 3-step run (conservative after aggressive in the module's run).
    _, extended = run_dir.load_params(work, ema=False)
    _, both = run_dir.load_params(runs["grpo"], ema=False)
    assert checkpoint.tree_sha256(extended["decoder"]["heads"]["conservative"]) == checkpoint.tree_sha256(
        both["decoder"]["heads"]["conservative"])

    # Only the checkpoint's strategy can be extended: the earlier ones' optimizer and old head are gone.
    copy = tmp_path / "both"
    shutil.copytree(runs["grpo"], copy)
    more = _grpo_config(",".join(TRAINED))
    more.train.num_steps = 4
    with pytest.raises(ValueError, match="'aggressive' finished at 3 steps.*can extend only the last strategy"):
        run_grpo(more, runs["heads"], copy)


def test_refusals_name_the_problem(runs, tmp_path):
    with pytest.raises(ValueError, match=r"'sporty' is not a head of the init run.*aggressive"):
        run_grpo(_grpo_config("aggressive,sporty"), runs["heads"], tmp_path / "a")
    assert not (tmp_path / "a").exists()

    mismatch = _grpo_config("aggressive")
    mismatch.model = ml_collections.ConfigDict({"hidden_dim": 16})
    with pytest.raises(ValueError, match="model.hidden_dim"):
        run_grpo(mismatch, runs["heads"], tmp_path / "b")

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        run_grpo(_grpo_config("aggressive"), runs["heads"], foreign)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]

    with pytest.raises(ValueError, match="strategy"):  # the workdir's run trained other heads
        run_grpo(_grpo_config("comfortable"), runs["heads"], runs["grpo"])


def _selecting_config() -> ml_collections.ConfigDict:
    c = _grpo_config("conservative")
    c.selection.every, c.selection.validation_scenes = 1, 2  # 6 of the 8 scenes train, 2 validate
    return c


def test_split_validation_keeps_the_last_scenes_apart(runs):
    train = SceneDataset(runs["pre"] / "data" / "train", micro_config().data)
    kept, validation = split_validation(train, 2)
    assert kept.files == train.files[:-2] and validation.files == train.files[-2:]
    with pytest.raises(ValueError, match="selection.validation_scenes = 8 must leave training scenes: the run has 8"):
        split_validation(train, 8)


def test_the_selected_head_is_the_best_scored_and_resumes_exactly(runs, tmp_path):
    work = tmp_path / "sel"
    summary = run_grpo(_selecting_config(), runs["heads"], work)
    result = summary["strategies"]["conservative"]
    scores = result["validation_rewards"]
    assert sorted(scores, key=int) == ["0", "1", "2", "3"] and all(np.isfinite(v) for v in scores.values())
    best = max(scores.values())
    assert result["selected_step"] == min(int(k) for k, v in scores.items() if v == best)
    # The run's EMA head is the EMA head of the selected step (step 0: the transferred head); the trained tree keeps
    # the last step's head.
    _, final = run_dir.load_params(work)
    if result["selected_step"] == 0:
        _, chosen = run_dir.load_params(runs["heads"])
    else:
        _, chosen = run_dir.load_params(work, step=result["selected_step"])
    heads = lambda tree: tree["decoder"]["heads"]["conservative"]  # noqa: E731
    assert checkpoint.tree_sha256(heads(final)) == checkpoint.tree_sha256(heads(chosen))

    # Killed after step 2's checkpoint: the resumed run scores and selects as the uninterrupted one.
    resumed = tmp_path / "resumed"
    shutil.copytree(work, resumed)
    shutil.rmtree(resumed / "checkpoints" / "3")
    (resumed / "results" / "conservative.json").unlink()
    (resumed / "summary.json").unlink()
    again = run_grpo(_selecting_config(), runs["heads"], resumed)
    assert again["resumed_from_step"] == 2 and again["params_sha256"] == summary["params_sha256"]
    assert again["strategies"]["conservative"]["validation_rewards"] == scores

    # A finished selecting run cannot be extended (its EMA head is the selected one), nor resumed without selection.
    longer = _selecting_config()
    longer.train.num_steps = 4
    with pytest.raises(ValueError, match="'conservative' finished at 3 steps with its EMA head selected"):
        run_grpo(longer, runs["heads"], work)
    plain = _selecting_config()
    plain.selection.every = 0
    with pytest.raises(ValueError, match="different selection config"):
        run_grpo(plain, runs["heads"], work)
    uneven = _selecting_config()
    uneven.selection.every = 2
    with pytest.raises(ValueError, match="train.num_steps = 3 must be a multiple of selection.every = 2"):
        run_grpo(uneven, runs["heads"], tmp_path / "uneven")


def _python(*args: str) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=900,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_command_line_one_head_and_evaluate(runs, tmp_path):
    work = tmp_path / "cons"
    flags = [f"--config.{k}={v}" for k, v in OVERRIDES.items() if k not in ("train.checkpoint_every",
                                                                             "eval.sde_samples")]
    result = _python("experiments.grpo", "--config=experiments/configs/grpo_tiny.py", f"--init={runs['heads']}",
                     f"--workdir={work}", "--config.strategy=conservative", "--config.train.checkpoint_every=2",
                     "--config.eval.sde_samples=2", *flags)
    assert "conservative step 3/3" in result.stderr and "ETA" in result.stderr
    assert sorted(int(p.name) for p in (work / "checkpoints").iterdir() if p.name.isdigit()) == [2, 3]
    summary = json.loads((work / "summary.json").read_text())
    assert summary["strategy"] == "conservative"
    for key in ("reward_before", "reward_after", "before", "after", "reward_sde_before", "reward_sde_after"):
        assert key in summary, key
    assert np.isfinite(summary["reward_sde_after"])
    # A head's result does not depend on the heads trained before it in the same run.
    _, alone = run_dir.load_params(work, ema=False)
    _, both = run_dir.load_params(runs["grpo"], ema=False)
    assert checkpoint.tree_sha256(alone["decoder"]["heads"]["conservative"]) == checkpoint.tree_sha256(
        both["decoder"]["heads"]["conservative"])

    out = tmp_path / "table1.json"
    _python("experiments.evaluate", "--mode=open_loop", f"--workdir={work}",
            f"--data={runs['pre'] / 'data' / 'eval'}", f"--out={out}")
    assert set(json.loads(out.read_text())["strategies"]) == set(HEADS)
