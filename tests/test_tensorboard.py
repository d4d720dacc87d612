"""TensorBoard event files beside metrics.jsonl (mdiff_jax.training.metrics): the same scalars at the same steps,
after a resume too, in TensorBoard's loader and in the raw records; evaluation scalars; ``plot --curves``."""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mdiff_jax.training.metrics import MetricsLog, evaluation_scalars, write_evaluation_events  # noqa: E402


def _record(step: int, scale: float = 1.0) -> dict:
    """A GRPO-like log line: numpy and Python numbers, a bool, a string, a NaN."""
    return {"step": step, "strategy": "aggressive", "loss": np.float32(scale / step), "reward_mean": scale * step,
            "reward/collision_mean": np.float64(0.5 + step / 100), "clip_fraction": float("nan") if step == 10 else 0.25,
            "old_policy_synced": step % 20 == 0, "strategy_step": step}


def _tensorboard_view(logdir: Path) -> dict[str, list[tuple[int, float]]]:
    """{tag: [(step, value)]} as TensorBoard's Python loader shows the folder (every point kept)."""
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    acc = ea.EventAccumulator(str(logdir), size_guidance={ea.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _jsonl_view(workdir: Path) -> dict[str, list[tuple[int, float]]]:
    """{key: [(step, value)]} of metrics.jsonl's numbers ("nan" as NaN, booleans as 0 / 1)."""
    view: dict[str, list] = {}
    for line in (workdir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        for key, value in record.items() if "step" in record else ():
            if key != "step" and not (isinstance(value, str) and value != "nan"):
                view.setdefault(key, []).append((record["step"], float(value)))
    return view


def _assert_same(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for tag, points in want.items():
        assert [s for s, _ in got[tag]] == [s for s, _ in points], tag
        np.testing.assert_allclose([v for _, v in got[tag]], [v for _, v in points], rtol=1e-6, err_msg=tag)


def _raw_events(path: Path) -> list:
    """The Event records of one file (length, crc, data, crc framing), without TensorBoard."""
    from tensorboardX.proto.event_pb2 import Event

    data, events, at = path.read_bytes(), [], 0
    while at < len(data):
        (length,) = struct.unpack("<Q", data[at:at + 8])
        events.append(Event.FromString(data[at + 12:at + 12 + length]))
        at += 12 + length + 4
    return events


def _event_files(logdir: Path) -> list[Path]:
    return sorted(logdir.glob("events.out.tfevents.*"))


def test_event_file_holds_the_jsonl_scalars(tmp_path):
    log = MetricsLog(tmp_path)
    log.truncate_after(0)  # as a fresh run does
    for step in (10, 20, 30):
        log.write(_record(step))
    log.write({"note": "no step: metrics.jsonl only"})
    assert len(_event_files(tmp_path)) == 1
    view = _tensorboard_view(tmp_path)
    assert "strategy" not in view and "note" not in view
    assert math.isnan(view["clip_fraction"][0][1])
    _assert_same(view, _jsonl_view(tmp_path))
    assert view["old_policy_synced"] == [(10, 0.0), (20, 1.0), (30, 0.0)]


def test_resume_shows_the_kept_steps_then_the_new_ones(tmp_path):
    first = MetricsLog(tmp_path)
    first.truncate_after(0)
    for step in (10, 20, 30, 40):  # killed after step 40; the last checkpoint is 25
        first.write(_record(step))
    resumed = MetricsLog(tmp_path)
    resumed.truncate_after(25)
    for step in (30, 40, 50):
        resumed.write(_record(step, scale=3.0))
    assert [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()] == [
        10, 20, 30, 40, 50]
    view = _tensorboard_view(tmp_path)
    _assert_same(view, _jsonl_view(tmp_path))
    assert view["loss"][2] == (30, pytest.approx(0.1))  # the resumed run's value, not the killed one's 1/30


def test_resume_records_for_a_per_tag_loader(tmp_path):
    """The new file opens with a restart marker at the last kept step and that line again, so a loader that drops a
    tag's points at steps >= one arriving out of order (TensorBoard's Rust data server) shows metrics.jsonl too."""
    from tensorboardX.proto.event_pb2 import SessionLog

    first = MetricsLog(tmp_path)
    for step in (10, 20, 30):
        first.write(_record(step))
    resumed = MetricsLog(tmp_path)
    resumed.truncate_after(25)
    resumed.write(_record(30, scale=3.0))
    old, new = _event_files(tmp_path)
    head = _raw_events(new)[:3]
    assert head[0].file_version == "brain.Event:2"
    assert head[1].session_log.status == SessionLog.START and head[1].step == 20
    assert head[2].step == 20 and {v.tag for v in head[2].summary.value} == set(_jsonl_view(tmp_path))

    view: dict[str, list] = {}
    for event in _raw_events(old) + _raw_events(new):
        for value in event.summary.value:
            points = [p for p in view.get(value.tag, []) if p[0] < event.step]
            view[value.tag] = points + [(event.step, value.simple_value)]
    _assert_same(view, _jsonl_view(tmp_path))


def test_killed_before_the_first_checkpoint_starts_over(tmp_path):
    first = MetricsLog(tmp_path)
    for step in (10, 20):
        first.write(_record(step))
    again = MetricsLog(tmp_path)
    again.truncate_after(0)
    again.write(_record(10, scale=2.0))
    view = _tensorboard_view(tmp_path)
    assert view["loss"] == [(10, pytest.approx(0.2))]
    _assert_same(view, _jsonl_view(tmp_path))


def test_event_files_can_be_turned_off(tmp_path):
    log = MetricsLog(tmp_path, tensorboard=False)
    log.write(_record(10))
    assert _event_files(tmp_path) == [] and len(log.read()) == 1


CLOSED_LOOP = {
    "num_scenarios": 2, "agents": "nonreactive", "scenarios": ["a", "b"],
    "strategies": {"base": {"score": 71.5, "progress": 0.9}, "aggressive": {"score": 65.0, "progress": 0.95}},
    "log_replay": {"score": 93.0, "progress": 1.0},
    "log_replay_at": {"0.9": {"score": 88.0, "progress": 0.9}},
    "per_scenario_score": {"base": [70.0, 73.0]},
    "per_scenario_gates": {"base": {"no_collision": [1.0, 1.0]}},
    "breakdown": {"base": {"all": {"scenarios": 2, "score": 71.5}}},
}


def test_evaluation_scalars_are_the_planner_rows(tmp_path):
    assert evaluation_scalars(CLOSED_LOOP, "cls_nr") == {
        "cls_nr/base/score": 71.5, "cls_nr/base/progress": 0.9, "cls_nr/aggressive/score": 65.0,
        "cls_nr/aggressive/progress": 0.95, "cls_nr/log_replay/score": 93.0, "cls_nr/log_replay/progress": 1.0,
        "cls_nr/log_replay_at_0.9/score": 88.0, "cls_nr/log_replay_at_0.9/progress": 0.9}
    workdir = tmp_path / "run"
    for step in ("8", "12", "tmp"):
        (workdir / "checkpoints" / step).mkdir(parents=True)
    out = tmp_path / "eval" / "cls_nr.json"
    assert write_evaluation_events(out, CLOSED_LOOP, workdir=workdir) == out.parent
    view = _tensorboard_view(out.parent)
    assert view["cls_nr/base/score"] == [(12, pytest.approx(71.5))] and len(view) == 8
    write_evaluation_events(out.with_name("cls_r.json"), CLOSED_LOOP, step=4)
    assert _tensorboard_view(out.parent)["cls_r/log_replay/score"] == [(4, pytest.approx(93.0))]


# -- plot --curves --------------------------------------------------------------------------------------------------

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _grpo_run(workdir: Path) -> Path:
    workdir.mkdir(exist_ok=True)
    log = MetricsLog(workdir, tensorboard=False)
    for step in range(1, 9):
        record = _record(step)
        record.update({"strategy": "aggressive" if step <= 4 else "comfortable", "policy_loss": -0.1 * step,
                       "reward_std": 0.2, "reward/collision_std": 0.1, "reward/collision_valid": 1.0,
                       "reward/progress_mean": step / 8, "grad_norm": 1.0})
        log.write(record)
    return workdir


def test_curve_panels_one_per_key_family(tmp_path):
    from mdiff_jax.eval import training_curves as plot

    records = plot.read_metrics(_grpo_run(tmp_path))
    assert plot.curve_panels(records) == {
        "loss": ["loss", "policy_loss"], "reward": ["reward_mean"], "reward/collision": ["reward/collision_mean"],
        "reward/progress": ["reward/progress_mean"], "clip_fraction": ["clip_fraction"]}
    fig = plot.draw_curves(records)
    assert [ax.get_title() for ax in fig.axes] == ["loss", "reward", "reward/collision", "reward/progress",
                                                   "clip_fraction"]
    assert len(fig.axes[0].get_lines()) == 4  # two keys, two heads
    pretrain = [{"step": s, "loss": 1.0 / s, "ego_loss": 0.5 / s, "lr": 1e-3} for s in (1, 2)]
    assert plot.curve_panels(pretrain) == {"loss": ["loss", "ego_loss"]}
    with pytest.raises(ValueError, match="none of loss"):
        plot.draw_curves([{"step": 1, "lr": 1e-3}])


def _plot(*args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return subprocess.run([sys.executable, "-m", "experiments.plot", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300)


def test_curves_program(tmp_path):
    run = _grpo_run(tmp_path / "run")
    done = _plot("--curves", str(run))
    assert done.returncode == 0, done.stderr[-3000:]
    data = (run / "curves.png").read_bytes()
    assert data.startswith(PNG_SIGNATURE) and len(data) > 20_000
    width, height = struct.unpack(">II", data[16:24])
    assert width > 1000 and height > 500, (width, height)  # a 3 x 2 grid of panels

    empty = tmp_path / "empty"
    empty.mkdir()
    done = _plot("--curves", str(empty), f"--out={tmp_path / 'x.png'}")
    assert done.returncode == 1 and "no metrics.jsonl" in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert not (tmp_path / "x.png").exists()
