"""The CPU-scale reproduction (``mdiff_jax.training.reproduce_run``, ``experiments.reproduce``) on the micro model:
the whole pipeline end to end, ``results.json`` / ``results.md``, resume without rerunning completed stages, and the
refusals (unknown config key, bad workdir, bad override).

One module-scoped run of the micro profile below serves most tests: 1 pre-training step on 8 synthetic scenes, 1
GRPO step of one head, 2 closed-loop scenarios of 12 steps, Table 3 at epochs 0, 1, 2 of one step (so each design's
GRPO run is extended once), and a trade-off sweep of two variants at 1 step.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import ml_collections
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from experiments.configs.repro_cpu import get_config as repro_config  # noqa: E402
from mdiff_jax.eval import reproduce  # noqa: E402
from mdiff_jax.training import reproduce_run  # noqa: E402

MICRO = {
    "pretrain": {"data": {"num_synthetic": 8, "num_eval": 4}, "train": {"num_steps": 1}},
    "grpo": {"grpo": {"group_size": 4, "mc_samples": 2, "steps_per_epoch": 1},
             "train": {"batch_size": 2, "num_steps": 1, "log_every": 1, "checkpoint_every": 1,
                       "async_checkpoints": False},
             "eval": {"num_scenes": 2, "batch_size": 2, "sde_samples": 0},
             "selection": {"every": 1, "validation_scenes": 2}},  # 6 of the 8 scenes train
    "table1": {"num_scenes": 4, "batch_size": 4},
    "table2": {"num_scenarios": 2, "num_steps": 12, "plan_interval": 5, "batch_size": 2,
               "modes": ("nonreactive", "reactive")},
    "table3": {"epochs": (0, 1, 2), "epoch_steps": 1, "num_scenes": 2, "num_scenarios": 2},
    "tradeoff": {"steps": (1,), "num_scenes": 2, "num_scenarios": 2},
    "figures": {"profile_scenes": 2},
}
# The sweep's reference is Table 3's explicit run (same head and GRPO config: its compilations are shared); the
# other variant draws other rollout noise (the same programs, so it costs no compilation either).
VARIANTS = {"grpo_tiny": {}, "other_noise": {"seed": 1}}


def micro_config() -> ml_collections.ConfigDict:
    """``repro_cpu`` with the micro model (plans long enough for the closed loop), the micro sizes as ``full``, and
    one head trained in stage c (each head costs a GRPO compilation; Table 3 trains its own runs)."""
    c = repro_config()
    c.pretrain_config = str(ROOT / "tests" / "configs" / "micro_closed_loop.py")
    c.trained = ("conservative",)
    c.tradeoff_strategy = "conservative"
    c.tradeoff_variants = ml_collections.ConfigDict(VARIANTS)
    for block, value in MICRO.items():
        c.full[block] = ml_collections.ConfigDict(value)
    return c


def _mtimes(workdir: Path) -> dict:
    return {str(p.relative_to(workdir)): p.stat().st_mtime_ns for p in workdir.rglob(reproduce_run.STAGE_FILE)}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(workdir, results) of one micro reproduction."""
    workdir = tmp_path_factory.mktemp("repro") / "run"
    return workdir, reproduce_run.run_reproduction(micro_config(), workdir)


def test_results_json_has_the_three_tables(run):
    workdir, results = run
    assert json.loads((workdir / "results.json").read_text())["table1"] == results["table1"]
    heads = list(repro_config().strategies)
    assert list(results["table1"]) == heads
    for row in results["table1"].values():
        assert set(row) == set(reproduce.TABLE1_ROW_COLUMNS)
        assert abs(row["low_speed_pct"] + row["mid_speed_pct"] + row["high_speed_pct"] - 100.0) < 1e-3
    assert list(results["table2"]) == ["nonreactive", "reactive"]
    for rows in results["table2"].values():
        assert list(rows) == heads + ["log_replay", "constant_velocity", "pdm_closed"]
        for row in rows.values():
            assert set(row) == set(reproduce.TABLE2_COLUMNS)
        # The expert's own drive, replayed, is the best any planner can do here, and far ahead of driving blind.
        assert rows["log_replay"]["score"] >= 80.0
        assert rows["log_replay"]["score"] > rows["constant_velocity"]["score"]
    assert list(results["table3"]) == ["explicit", "implicit"]
    for points in results["table3"].values():
        assert list(points) == ["0", "1", "2"]
        assert all(set(p) >= {"avg_speed", "score"} for p in points.values())
    # Epoch 0 is the transferred head, shared by the designs; each later epoch continues its design's GRPO run.
    assert results["table3"]["explicit"]["0"] == results["table3"]["implicit"]["0"]
    for points in results["table3"].values():
        assert [points[e]["steps"] for e in ("1", "2")] == [1, 2]
    assert results["table3"]["implicit"]["2"] != results["table3"]["implicit"]["1"]
    assert [c["claim"] for c in results["orderings"]] == [c["claim"] for c in reproduce.orderings(reproduce.PAPER)]
    assert all(isinstance(c["holds"], bool) for c in results["orderings"])
    assert isinstance(results["orderings"][3]["within_noise"], bool)  # the run's scenario count reached the check
    # Every Table 3 point keeps its per-scenario closed-loop scores, whose mean is its score; the claim's paired
    # standard error comes from them.
    for points in results["table3"].values():
        for point in points.values():
            scores = point["scenario_scores"]
            assert len(scores) == results["meta"]["table3_num_scenarios"]
            assert abs(sum(scores) / len(scores) - point["score"]) < 1e-2
    # The claim's margin is explicit fall - implicit fall per scenario where the implicit score falls, else the
    # explicit fall; its paired standard error is that of those per-scenario terms.
    first, explicit, implicit = (np.asarray(results["table3"][d][e]["scenario_scores"])
                                 for d, e in (("explicit", "0"), ("explicit", "2"), ("implicit", "2")))
    terms = implicit - explicit if np.mean(first - implicit) > 0 else first - explicit
    assert results["orderings"][3]["paired_se"] == pytest.approx(reproduce.paired_standard_error(terms), rel=1e-4)
    # The speed change alone, priced with the log's path at each design's speed ratio on the same scenarios.
    cost = results["table3_speed_cost"]
    assert cost["log_replay"] >= 80.0  # the log's path at its own pace drives as the log does
    for design, points in results["table3"].items():
        assert cost[design]["speed_ratio"] == pytest.approx(points["2"]["avg_speed"] / points["0"]["avg_speed"])
        assert cost[design]["cost"] == pytest.approx(cost["log_replay"] - cost[design]["score"])
    assert "the speed change alone costs the log's path" in results["orderings"][3]["detail"]
    meta = results["meta"]
    assert meta["profile"] == "full" and meta["table3_epoch_steps"] == 1 and meta["skipped_stages"] == []
    assert set(meta["stage_wall_s"]) == set(reproduce_run.STAGES)
    for name in ("strategies", "profiles", "tradeoff", "tradeoff_paper", "tradeoff_sweep"):
        assert Path(meta["figures"][name]).read_bytes().startswith(b"\x89PNG")


def test_tradeoff_sweep_scores_each_variant(run):
    workdir, results = run
    sweep = results["tradeoff"]
    assert sorted(sweep) == sorted(VARIANTS)
    for points in sweep.values():
        assert list(points) == ["0", "1"] and [p["steps"] for p in points.values()] == [0, 1]
        assert set(points["1"]) >= {"avg_speed", "score", "jerk", "collision_rate", "offroad_rate", "reward"}
    assert sweep["grpo_tiny"]["0"] == sweep["other_noise"]["0"]  # the transferred head, shared
    # Each variant trains in its own run, with its overrides (the micro model's one-step groups are degenerate, so
    # the points cannot tell the variants apart).
    from mdiff_jax.training.run_dir import load_config_file

    file_seed = load_config_file(str(ROOT / repro_config().grpo_config)).seed
    seeds = {v: json.loads((workdir / "tradeoff" / v / "config.json").read_text())["seed"] for v in VARIANTS}
    assert seeds == {"grpo_tiny": file_seed, "other_noise": 1} and file_seed != 1
    # The reference variant is Table 3's explicit run at epoch 1 (one step per epoch), trained again in its own
    # directory: the same GRPO run, bit for bit.
    assert sweep["grpo_tiny"]["1"]["avg_speed"] == results["table3"]["explicit"]["1"]["avg_speed"]
    last = max(int(n) for n in sweep["grpo_tiny"])
    assert sorted(r["variant"] for r in results["tradeoff_ranking"] if r["budget_steps"] == last) == sorted(VARIANTS)
    assert "## Trade-off sweep (beyond the paper)" in (workdir / "results.md").read_text()


def test_results_md_has_the_tables_beside_the_paper(run):
    workdir, results = run
    text = (workdir / "results.md").read_text()
    for title in reproduce.TITLES.values():
        assert f"## {title}" in text
    assert "| head | source | velocity |" in text and "| conservative | paper | 9.57 |" in text
    assert "| planner | paper score | score |" in text and "| log_replay | - |" in text
    assert "| explicit | 20 |" not in text and "| implicit | 2 |" in text  # our epochs, the paper's at the same
    assert "| explicit | 0 | " in text and "| 5.0160 | " in text
    cost = results["table3_speed_cost"]
    assert (f"scores {cost['explicit']['score']:.2f} (explicit, x{cost['explicit']['speed_ratio']:.3f}), "
            f"{cost['implicit']['score']:.2f} (implicit, x{cost['implicit']['speed_ratio']:.3f}), against "
            f"{cost['log_replay']:.2f} at the log's own pace.") in text
    for check in results["orderings"]:
        noise = ", within noise" if check.get("within_noise") else ""
        verdict = ("holds" if check["holds"] else "does not hold") + noise
        assert f"- {check['claim']}: **{verdict}**" in text


def test_the_orderings_are_computed():
    assert all(c["holds"] for c in reproduce.orderings(reproduce.PAPER))  # the paper's numbers have them
    flipped = json.loads(json.dumps(reproduce.PAPER))
    flipped["table1"]["comfortable"]["jerk"] = 9.0
    flipped["table3"]["implicit"]["20"]["avg_speed"] = 1.0
    holds = {c["claim"]: c["holds"] for c in reproduce.orderings(flipped)}
    assert [holds[c] for c in holds] == [True, False, False, True]
    for design in ("explicit", "implicit"):  # both designs gain score: neither "costs more"
        flipped["table3"][design]["20"]["score"] = 99.0 if design == "explicit" else 99.5
    assert not {c["claim"]: c["holds"] for c in reproduce.orderings(flipped)}[list(holds)[3]]


def test_a_score_margin_below_one_scenario_is_flagged_as_noise():
    results = json.loads(json.dumps({k: reproduce.PAPER[k] for k in ("table1", "table3")}))
    assert "within_noise" not in reproduce.orderings(results)[3]  # no scenario count, no noise estimate
    results["meta"] = {"table3_num_scenarios": 8}  # one scenario = 12.5 points
    explicit, implicit = results["table3"]["explicit"], results["table3"]["implicit"]
    for fall, noisy in ((0.08, True), (20.0, False)):
        explicit["20"]["score"] = explicit["0"]["score"] - fall
        implicit["20"]["score"] = implicit["0"]["score"]
        claim = reproduce.orderings(results)[3]
        assert claim["holds"] and claim["within_noise"] is noisy
        assert ("within noise" in reproduce.results_markdown(results)) is noisy


def test_the_score_claim_noise_is_the_paired_standard_error_over_scenarios():
    results = json.loads(json.dumps({k: reproduce.PAPER[k] for k in ("table1", "table3")}))
    results["meta"] = {"table3_num_scenarios": 100}  # one scenario = 1 point: the paired error decides
    explicit, implicit = results["table3"]["explicit"], results["table3"]["implicit"]
    first = [50.0] * 100
    consistent = [50.0 - 3.0] * 100  # every scenario loses 3 points: margin 3, no spread
    spread = [50.0 - 3.0 + (30.0 if i % 2 else -30.0) for i in range(100)]  # same mean, +-30 per scenario
    for last, noisy in ((consistent, False), (spread, True)):
        for rows, scores in ((explicit, last), (implicit, first)):
            rows["0"].update(score=50.0, scenario_scores=first)
            rows["20"].update(score=sum(scores) / 100, scenario_scores=scores)
        claim = reproduce.orderings(results)[3]
        assert claim["holds"] and claim["within_noise"] is noisy
        expected = float(np.std(np.subtract(first, last), ddof=1) / 10.0)
        assert abs(claim["paired_se"] - expected) < 1e-9 and "paired standard error" in claim["detail"]
    # Where the implicit design loses score too, the margin is the difference of the two falls, scenario by
    # scenario: here implicit loses 1 point with the same +-30 pattern, so the margin of 2 points has no spread.
    implicit["20"]["scenario_scores"] = [s + 2.0 for s in spread]
    implicit["20"]["score"] = sum(implicit["20"]["scenario_scores"]) / 100
    claim = reproduce.orderings(results)[3]
    assert "margin 2.00" in claim["detail"]
    assert claim["paired_se"] < 1e-9 and claim["holds"] and not claim["within_noise"]
    assert reproduce.paired_standard_error([1.0]) is None  # one scenario has no spread estimate


def _sweep_points(*points):
    return {str(steps): {"avg_speed": speed, "score": score} for steps, speed, score in points}


def test_tradeoff_ranking_keeps_the_largest_shift_within_each_reference_score_loss():
    rows = {
        "ref": _sweep_points((0, 9.0, 50.0), (10, 9.5, 45.0), (20, 10.0, 40.0)),  # budgets: losses of 5 and 10
        "far_but_costly": _sweep_points((0, 9.0, 50.0), (10, 9.8, 38.0), (20, 11.0, 30.0)),
        "cheap": _sweep_points((0, 9.0, 50.0), (10, 10.2, 50.0), (20, 10.4, 39.0)),
        "backwards": _sweep_points((0, 9.0, 50.0), (10, 8.0, 50.0)),
        "moderate": _sweep_points((0, 9.0, 50.0), (10, 9.3, 47.0), (20, 10.1, 41.0)),
    }
    ranking = reproduce.tradeoff_ranking(rows, "ref")
    assert [r["budget_steps"] for r in ranking] == [10] * len(rows) + [20] * len(rows)
    by_budget = {n: [r for r in ranking if r["budget_steps"] == n] for n in (10, 20)}
    assert {n: {r["budget"] for r in ranked} for n, ranked in by_budget.items()} == {10: {5.0}, 20: {10.0}}
    # Within the ref's 10-step loss (5): moderate only reaches its 10-step point; within its 20-step loss (10) it
    # reaches its 20-step point and passes the ref, while cheap's 20-step point (loss 11) stays out of both.
    assert [r["variant"] for r in by_budget[10]] == ["cheap", "ref", "moderate", "backwards", "far_but_costly"]
    assert [r["variant"] for r in by_budget[20]] == ["cheap", "moderate", "ref", "backwards", "far_but_costly"]
    cheap = by_budget[20][0]
    assert (cheap["steps"], round(cheap["shift"], 6), cheap["score_loss"]) == (10, 1.2, 0.0)
    moderate = [(r["steps"], round(r["shift"], 6)) for r in ranking if r["variant"] == "moderate"]
    assert moderate == [(10, 0.3), (20, 1.1)]
    assert by_budget[20][3]["shift"] == -1.0 and by_budget[20][3]["within_budget"]
    costly = by_budget[20][4]
    assert not costly["within_budget"] and costly["score_loss"] == 12.0  # its smallest loss
    # A conservative-style reference that slows down: shifts count downwards; a reference that lost no score
    # gives a budget of 0.
    slow = {"ref": _sweep_points((0, 9.0, 50.0), (10, 8.0, 50.0)), "b": _sweep_points((0, 9.0, 50.0), (10, 8.5, 51.0))}
    assert [(r["variant"], r["shift"], r["budget"]) for r in reproduce.tradeoff_ranking(slow, "ref")] == [
        ("ref", 1.0, 0.0), ("b", 0.5, 0.0)]
    with pytest.raises(ValueError, match="no reference variant 'nope'"):
        reproduce.tradeoff_ranking(rows, "nope")


def test_second_invocation_resumes_without_rerunning(run, caplog):
    workdir, results = run
    before = _mtimes(workdir)
    assert len(before) == len(reproduce_run.STAGES)
    with caplog.at_level("INFO"):
        again = reproduce_run.run_reproduction(micro_config(), workdir)
    assert _mtimes(workdir) == before
    assert again["meta"]["skipped_stages"] == list(reproduce_run.STAGES)
    assert sum("complete, skipped" in r.getMessage() for r in caplog.records) == len(reproduce_run.STAGES)
    for key in ("table1", "table2", "table3", "table3_speed_cost", "orderings"):
        assert again[key] == results[key]


def test_refusals_name_the_problem(run, tmp_path):
    workdir, _ = run
    with pytest.raises(ValueError, match=r"table2\.num_scenarios"):
        reproduce_run.run_reproduction(_with(micro_config(), "full.table2.num_scenarios", 3), workdir)
    bad = micro_config()
    bad.full.pretrain.train.no_such_field = 1
    with pytest.raises(ValueError, match=r"full\.pretrain\.train\.no_such_field: .*micro_closed_loop\.py has no "
                                         r"field"):
        reproduce_run.setup(bad, tmp_path / "a")
    assert not (tmp_path / "a").exists()
    with pytest.raises(ValueError, match="'sporty' is not one of the heads"):
        reproduce_run.setup(_with(micro_config(), "table3_strategy", "sporty"), tmp_path / "b")
    with pytest.raises(ValueError, match=r"tradeoff_variants\.typo\.grpo\.kl_weight: .*has no field 'kl_weight'"):
        reproduce_run.setup(_with(micro_config(), "tradeoff_variants.typo", {"grpo": {"kl_weight": 1.0}}),
                            tmp_path / "c")
    with pytest.raises(ValueError, match=r"full\.tradeoff\.steps must be GRPO step counts >= 1"):
        reproduce_run.setup(_with(micro_config(), "full.tradeoff.steps", (0, 2)), tmp_path / "d")
    with pytest.raises(ValueError, match="tradeoff_reference: 'nope' is not one of the tradeoff_variants"):
        reproduce_run.setup(_with(micro_config(), "tradeoff_reference", "nope"), tmp_path / "e")
    with pytest.raises(ValueError, match=r"full\.table3\.epoch_steps must be >= 1, got 0"):
        reproduce_run.setup(_with(micro_config(), "full.table3.epoch_steps", 0), tmp_path / "f")
    assert not any((tmp_path / name).exists() for name in "cdef")
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="is a file"):
        reproduce_run.setup(micro_config(), tmp_path / "file")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        reproduce_run.setup(micro_config(), tmp_path / "foreign")


def test_pretrain_from_copies_a_finished_run_of_the_same_config(run, tmp_path):
    import shutil

    workdir, _ = run
    source = tmp_path / "source"
    shutil.copytree(workdir / "pretrain", source)
    reproduction = reproduce_run.setup(_with(micro_config(), "pretrain_from", str(source)), tmp_path / "w")
    reproduction.stage("pretrain", reproduction.pretrain)
    copy = tmp_path / "w" / "pretrain"
    assert (copy / "summary.json").read_bytes() == (source / "summary.json").read_bytes()
    assert json.loads((copy / reproduce_run.STAGE_FILE).read_text())["result"] == json.loads(
        (source / reproduce_run.STAGE_FILE).read_text())["result"]
    assert sorted(p.name for p in (copy / "checkpoints").iterdir()) == sorted(
        p.name for p in (source / "checkpoints").iterdir())
    with pytest.raises(ValueError, match=r"different train config \(train\.num_steps\)"):
        reproduce_run.setup(_with(_with(micro_config(), "pretrain_from", str(source)),
                                  "full.pretrain.train.num_steps", 2), tmp_path / "x")
    with pytest.raises(FileNotFoundError, match="no config.json there"):
        reproduce_run.setup(_with(micro_config(), "pretrain_from", str(tmp_path)), tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    shutil.rmtree(source)  # a resumed run, its stage a complete, no longer needs the source
    resumed = reproduce_run.setup(_with(micro_config(), "pretrain_from", str(source)), tmp_path / "w")
    assert resumed.pretrain_from is None


def _with(config, key: str, value):
    *blocks, field = key.split(".")
    target = config
    for block in blocks:
        target = target[block]
    target[field] = value
    return config


def _program(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.reproduce", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))


def test_command_line_errors_are_clear(tmp_path):
    result = _program("--config=experiments/configs/repro_cpu.py", f"--workdir={tmp_path / 'w'}",
                      "--config.quick.table2.no_such_key=3", "--quick")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "reproduce: error: unknown config field 'no_such_key' in --config.quick.table2.no_such_key" in result.stderr
    (tmp_path / "file").write_text("x")
    result = _program("--config=experiments/configs/repro_cpu.py", f"--workdir={tmp_path / 'file'}", "--quick")
    assert result.returncode == 1
    assert "reproduce: error: --workdir=" in result.stderr and "is a file, not a directory" in result.stderr


def _results(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.results", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=600, env=dict(os.environ, PYTHONPATH=str(ROOT)))


def test_results_program_writes_every_section_from_the_json_it_saves(run, tmp_path):
    """``experiments.results`` on the reproduction's pre-training: RESULTS.md holds the closed-loop table (its log
    replay score the one in the JSON beside it), the failure breakdown, the worst-rollout figure and Table 1 of the
    held-out scenes; the generated closed-loop scenes are the first ones of ``make_synthetic``'s set; an unknown
    agent model is named."""
    workdir, _ = run
    out = tmp_path / "RESULTS.md"
    done = _results(f"--workdir={workdir / 'pretrain'}", f"--out={out}", "--num_scenes=2", "--sim_steps=12",
                    "--num_held_out=2", "--agents=nonreactive", "--batch=2")
    assert done.returncode == 0, done.stderr[-3000:]
    text, files = out.read_text(), tmp_path / "RESULTS_files"
    closed = json.loads((files / "closed_loop_nonreactive.json").read_text())
    assert closed["num_scenarios"] == 2 and closed["num_steps"] == 12
    assert f"| log_replay | {closed['log_replay']['score']:.2f} |" in text
    for section in ("## Closed loop, nonreactive agents", "share of scenarios each gate zeroed",
                    "## Open loop, held-out scenes", "| expert |"):
        assert section in text, section
    assert (files / "closed_loop_nonreactive_worst.png").stat().st_size > 0
    assert "## Learning curve" not in text  # one checkpoint: no curve
    scenes = workdir / "pretrain" / "closed_loop_scenes" / "s11_n2"
    assert sorted(p.name for p in scenes.glob("*.npz")) == ["scene_000000.npz", "scene_000001.npz"]
    refused = _results(f"--workdir={workdir / 'pretrain'}", f"--out={tmp_path / 'x.md'}", "--agents=sleepy")
    assert refused.returncode != 0 and "--agents: unknown ['sleepy']" in refused.stderr
