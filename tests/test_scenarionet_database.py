"""ScenarioNet database directories (summary + mapping + worker subfolders) and the converter's --validate report."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mdiff_jax.data import scenarionet as sn
from test_scenarionet import make_scene

REPO = Path(__file__).resolve().parents[1]


def _dump(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(value, f)


def _glitched(raw: dict) -> dict:
    raw["tracks"]["ego"]["state"]["position"][55, 1] += 0.7  # one impossible ego pose, repairable
    raw["tracks"]["ego"]["state"]["position"][112:117, 1] += 0.8  # five: windows reaching them dropped
    return raw


def make_database(root: Path) -> list[str]:
    """A database laid out as ScenarioNet's converters write it with two workers: each worker folder holds its
    scenes with its own summary and mapping, and the root's summary / mapping name them all (file name -> metadata,
    file name -> worker folder relative to the root). Returns the scene file names in summary order."""
    scenes = {
        "sd_nuscenes_v1.0-mini_test_nuscenes.pkl": ("worker_0", _glitched(make_scene("nuscenes"))),
        "sd_waymo_v1.2_test_waymo.pkl": ("worker_1", make_scene("waymo", steps=91, current_time_index=10)),
        "sd_waymo_v1.2_test_long.pkl": ("worker_0", make_scene("waymo")),
    }
    summary, mapping = {}, {}
    for name, (worker, raw) in scenes.items():
        raw["metadata"]["scenario_id"] = name[:-4]
        _dump(root / worker / name, raw)
        meta = {k: v for k, v in raw["metadata"].items() if k != "ts"}
        summary[name] = dict(meta, number_summary={"num_objects": len(raw["tracks"])})
        mapping[name] = worker
    for worker in ("worker_0", "worker_1"):
        names = [n for n, (w, _) in scenes.items() if w == worker]
        _dump(root / worker / sn.SUMMARY_FILE, {n: summary[n] for n in names})
        _dump(root / worker / sn.MAPPING_FILE, {n: "" for n in names})
    _dump(root / sn.SUMMARY_FILE, summary)
    _dump(root / sn.MAPPING_FILE, mapping)
    return list(scenes)


def test_database_is_read_through_summary_and_mapping(tmp_path):
    names = make_database(tmp_path / "db")
    files = sn.source_files([tmp_path / "db"])
    assert [f.name for f in files] == names  # the summary's order, not the summary / mapping pickles themselves
    assert [f.parent.name for f in files] == ["worker_0", "worker_1", "worker_0"]
    worker = sn.source_files([tmp_path / "db" / "worker_1"])  # a worker folder is a database of its own
    assert [f.name for f in worker] == ["sd_waymo_v1.2_test_waymo.pkl"]
    loose = tmp_path / "loose"  # a plain folder of pickles, as before
    _dump(loose / "b.pkl", make_scene("waymo"))
    _dump(loose / "a.pkl", make_scene("nuscenes"))
    assert [f.name for f in sn.source_files([loose])] == ["a.pkl", "b.pkl"]
    (tmp_path / "db" / sn.MAPPING_FILE).unlink()  # no mapping: ScenarioNet takes every scene to lie beside it
    with pytest.raises(FileNotFoundError, match=r"dataset_summary.pkl: entry 'sd_nuscenes_v1.0-mini_test_nuscenes"
                                                r".pkl' -> .*db/sd_nuscenes.*: no such file \(2 more of the 3"):
        sn.source_files([tmp_path / "db"])


@pytest.mark.parametrize("edit, error, message", [
    (lambda db: (db / sn.SUMMARY_FILE).write_bytes(b"garbage"), sn.DatabaseError, r"dataset_summary.pkl: unreadable"),
    (lambda db: _dump(db / sn.SUMMARY_FILE, ["a.pkl"]), sn.DatabaseError,
     r"dataset_summary.pkl: expected a dict keyed by scene file name, got list"),
    (lambda db: _dump(db / sn.MAPPING_FILE, {"sd_waymo_v1.2_test_waymo.pkl": "worker_1"}), sn.DatabaseError,
     r"dataset_mapping.pkl: no entry for 'sd_nuscenes_v1.0-mini_test_nuscenes.pkl'"),
    (lambda db: (db / "worker_1" / "sd_waymo_v1.2_test_waymo.pkl").unlink(), FileNotFoundError,
     r"entry 'sd_waymo_v1.2_test_waymo.pkl' -> .*worker_1/sd_waymo_v1.2_test_waymo.pkl: no such file$"),
])
def test_database_errors_name_the_file_and_the_entry(tmp_path, edit, error, message):
    make_database(tmp_path / "db")
    edit(tmp_path / "db")
    with pytest.raises(error, match=message):
        sn.source_files([tmp_path / "db"])


def test_validate_reports_kept_repaired_and_dropped_per_scene(tmp_path):
    make_database(tmp_path / "db")
    (tmp_path / "db" / "worker_1" / "broken.pkl").write_bytes(b"not a pickle")  # not in the summary: not read
    out, report = tmp_path / "out", tmp_path / "report.json"
    out.mkdir()
    (out / "keep.npz").write_bytes(b"saved before")
    result = subprocess.run([sys.executable, "-m", "experiments.convert_scenarionet", f"--src={tmp_path / 'db'}",
                             f"--out={out}", f"--report={report}", "--validate"], cwd=REPO, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["keep.npz"]  # nothing written, nothing lost
    lines = result.stdout.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["files"] == 3 and summary["windows_kept"] == 5 and summary["windows_written"] == 0
    assert summary["skipped_by_reason"]["glitch"] == 2 and summary["windows_short_past"] == 1
    assert summary["frames_repaired"]["ego"] == {"position": 1} and summary["frames_dropped"]["ego"]["position"] >= 5
    table = {line.split()[0]: line for line in lines if line.startswith("sd_")}
    assert "glitch 2" in table["sd_nuscenes_v1.0-mini_test_nuscenes.pkl"]
    assert "ego: position 1" in table["sd_nuscenes_v1.0-mini_test_nuscenes.pkl"]
    files = {Path(f["path"]).name: f for f in json.loads(report.read_text())["files"]}
    nuscenes = files["sd_nuscenes_v1.0-mini_test_nuscenes.pkl"]
    assert nuscenes["kept"] == [20] and [s["step"] for s in nuscenes["skipped"]] == [30, 40]
    repaired = [g for g in nuscenes["glitches"] if g["action"] == "repaired"]
    (dropped,) = [g for g in nuscenes["glitches"] if g["action"] == "dropped"]
    assert [(g["track"], g["field"], g["start"], g["end"]) for g in repaired] == [("ego", "position", 55, 55)]
    assert dropped["start"] <= 112 and dropped["end"] >= 116 and dropped["end"] - dropped["start"] < 16
    assert dropped["description"] in nuscenes["skipped"][0]["detail"]  # the window names the glitch dropping it
    waymo = files["sd_waymo_v1.2_test_waymo.pkl"]
    assert waymo["kept"] == [10] and waymo["short_past_windows"] == 1 and not waymo["skipped"]
    assert np.all([f["failure"] is None for f in files.values()])
