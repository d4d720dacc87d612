"""Failure breakdown of closed-loop results (mdiff_jax.eval.failures) and the report experiments.evaluate writes."""

import numpy as np

from mdiff_jax.eval import closed_loop_eval, failures

import road_scenes


def _per(score, **gates):
    per = {"score": np.asarray(score, float)}
    for gate in failures.GATES:
        per[gate] = np.asarray(gates.get(gate, np.ones(len(score))), float)
    for k in ("progress", "ttc", "speed_limit", "comfort"):
        per[k] = np.ones(len(score))
    return per


def test_breakdown_counts_each_gate_per_kind():
    per = _per([0.0, 0.9, 0.0, 0.5], no_collision=[0, 1, 1, 1], drivable=[0, 1, 0, 1])
    tags = [["curve", "stop"], ["straight"], ["curve"], ["straight", "stop"]]
    table = failures.breakdown({"model": per}, tags)["model"]
    assert table["all"]["scenarios"] == 4 and table["all"]["score"] == 100 * np.mean([0.0, 0.9, 0.0, 0.5])
    assert table["curve"]["at-fault collision"] == 0.5 and table["curve"]["drivable area"] == 1.0
    assert table["straight"]["score"] == 70.0 and table["straight"]["drivable area"] == 0.0
    assert table["stop"]["scenarios"] == 2 and table["stop"]["at-fault collision"] == 0.5
    text = failures.breakdown_markdown({"model": table})
    assert "| curve | 2 | 0.0 | 0.50 | 1.00 | 0.00 | 0.00 |" in text


def test_below_names_the_gate_or_else_the_weighted_metric():
    per = _per([0.0, 0.7, 0.95], drivable=[0, 1, 1])
    per["ttc"] = np.array([1.0, 0.0, 1.0])
    rows = failures.below(per, ["a", "b", "c"], 0.8)
    assert rows == [{"scenario": "a", "score": 0.0, "failed": ["drivable area"]},
                    {"scenario": "b", "score": 70.0, "failed": ["ttc"]}]


def _as_scene(scn):
    return {"sim_" + k: v for k, v in scn.items()}


def test_scenario_tags_read_the_log():
    t = np.arange(road_scenes.LOG_STEPS) * 0.1
    turn = road_scenes.road_scenario(road_scenes.arc_path([(40.0, 0.0), (30.0, 1 / 15), (150.0, 0.0)]),
                                     np.full(road_scenes.LOG_STEPS, 8.0))
    path = road_scenes.arc_path([(300.0, 0.0)])
    speeds = np.clip(10.0 - 2.0 * np.maximum(t - 5.0, 0.0), 0.0, None)
    lead = road_scenes.car_following(path, speeds, 20.0, speeds)
    stop = road_scenes.road_scenario(path, speeds, agents=[lead])
    assert failures.scenario_tags(_as_scene(turn), 149) == ["turn"]
    assert failures.scenario_tags(_as_scene(stop), 149) == ["straight", "following", "stop"]
    synthetic = dict(_as_scene(stop), meta_road_type=np.int32(2), meta_ego_maneuver=np.int32(3))
    assert failures.scenario_tags(synthetic, 149) == ["intersection", "turn left", "following", "stop"]


def test_report_lists_the_log_replay_failures_and_the_breakdown():
    row = {c: 1.0 for c in closed_loop_eval.COLUMNS}
    result = {"agents": "nonreactive", "num_scenarios": 2, "strategies": {}, "log_replay": row,
              "log_replay_failures": [{"scenario": "scene_000001", "score": 0.0, "failed": ["drivable area"]}],
              "breakdown": failures.breakdown({"log_replay": _per([1.0, 0.0], drivable=[1, 0])},
                                              [["straight"], ["curve"]])}
    report = closed_loop_eval.markdown_report(result)
    assert "Log replay below 80: 1 of 2 scenarios:\n- scene_000001: 0.0 (drivable area)" in report
    assert "**log_replay**: share of scenarios each gate zeroed" in report
