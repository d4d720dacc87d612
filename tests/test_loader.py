"""The scene loader: determinism, epochs without loss or repetition, resume, bad files, list files (text and
Diffusion Planner's JSON ``--train_set_list``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import random_scene
from mdiff_jax.data import io
from mdiff_jax.data.io import SceneFileError
from mdiff_jax.data.loader import BatchIterator, DataPosition, SceneDataset, SceneListError, list_scene_files


def _make_dir(path, cfg, n):
    for i in range(n):
        scene = random_scene(np.random.default_rng(i), cfg)
        scene["ego_current_state"][4] = i  # identifies the scene in a batch
        io.save_scene(path / f"scene_{i:03d}.npz", scene, cfg)
    return path


def _ids(batch):
    return [int(round(v)) for v in np.asarray(batch["ego_current_state"])[:, 4]]


def _take(iterator, n):
    return [next(iterator) for _ in range(n)]


def test_epoch_covers_every_scene_once_and_order_depends_on_seed_and_epoch(tmp_path, small_cfg):
    ds = SceneDataset(_make_dir(tmp_path, small_cfg, 12), small_cfg)
    with BatchIterator(ds, batch_size=4, seed=7, num_epochs=2) as it:
        batches = list(it)
    assert len(batches) == 6
    epoch0 = sum((_ids(b) for b, _ in batches[:3]), [])
    epoch1 = sum((_ids(b) for b, _ in batches[3:]), [])
    assert sorted(epoch0) == list(range(12)) and sorted(epoch1) == list(range(12))
    assert epoch0 != epoch1
    with BatchIterator(ds, batch_size=4, seed=7, num_epochs=1) as again:
        assert sum((_ids(b) for b, _ in again), []) == epoch0
    with BatchIterator(ds, batch_size=4, seed=8, num_epochs=1) as other:
        assert sum((_ids(b) for b, _ in other), []) != epoch0


def test_drop_last_and_batch_dtypes(tmp_path, small_cfg):
    ds = SceneDataset(_make_dir(tmp_path, small_cfg, 10), small_cfg)
    with BatchIterator(ds, batch_size=4, seed=0, num_epochs=1) as it:
        batches = list(it)
    assert len(batches) == 2
    batch, position = batches[-1]
    assert position == DataPosition(0, 8)
    assert batch["lanes"].shape == (4, 5, 4, 12) and batch["lanes"].dtype == np.float32
    assert batch["lanes_has_speed_limit"].dtype == np.bool_
    assert type(batch["lanes"]).__module__.startswith("jax")


def test_resume_from_position_continues_the_same_stream(tmp_path, small_cfg):
    ds = SceneDataset(_make_dir(tmp_path, small_cfg, 9), small_cfg)
    with BatchIterator(ds, batch_size=2, seed=3) as it:
        full = _take(it, 9)  # crosses two epoch boundaries
    _, resume_at = full[4]
    with BatchIterator(ds, batch_size=2, seed=3, start=resume_at) as it:
        rest = _take(it, 4)
    assert [_ids(b) for b, _ in rest] == [_ids(b) for b, _ in full[5:9]]
    assert [p for _, p in rest] == [p for _, p in full[5:9]]


def test_bad_file_fails_fast_naming_it(tmp_path, small_cfg):
    _make_dir(tmp_path, small_cfg, 6)
    (tmp_path / "scene_003.npz").write_bytes(b"corrupt")
    ds = SceneDataset(tmp_path, small_cfg)
    with pytest.raises(SceneFileError, match="scene_003.npz"):
        with BatchIterator(ds, batch_size=2, seed=0, num_epochs=1) as it:
            list(it)


def test_skip_switch_reports_bad_files_and_keeps_batch_size(tmp_path, small_cfg, caplog):
    _make_dir(tmp_path, small_cfg, 8)
    (tmp_path / "scene_002.npz").write_bytes(b"corrupt")
    scene = random_scene(np.random.default_rng(99), small_cfg)
    scene["lanes"][0, 0, 0] = np.nan
    np.savez(tmp_path / "scene_005.npz", **scene)
    ds = SceneDataset(tmp_path, small_cfg, skip_bad=True)
    with BatchIterator(ds, batch_size=3, seed=0, num_epochs=1) as it:
        batches = list(it)
    assert [len(_ids(b)) for b, _ in batches] == [3, 3]
    seen = sum((_ids(b) for b, _ in batches), [])
    assert sorted(seen) == [0, 1, 3, 4, 6, 7]
    assert sorted(p.rsplit("/", 1)[-1] for p in ds.skipped) == ["scene_002.npz", "scene_005.npz"]
    assert "2 bad scene files skipped" in caplog.text
    assert "non-finite" in ds.skipped[str(tmp_path / "scene_005.npz")]


def test_all_bad_raises_instead_of_spinning(tmp_path, small_cfg):
    for i in range(3):
        (tmp_path / f"s{i}.npz").write_bytes(b"x")
    ds = SceneDataset(tmp_path, small_cfg, skip_bad=True)
    with pytest.raises(SceneFileError, match="fewer readable scene files"):
        with BatchIterator(ds, batch_size=2, seed=0) as it:
            next(it)


def test_list_file_and_errors(tmp_path, small_cfg):
    data = _make_dir(tmp_path / "d", small_cfg, 3)
    listing = tmp_path / "train.txt"
    listing.write_text("# scenes\nd/scene_002.npz\n\n" + str(data / "scene_000.npz") + "\n")
    assert [p.name for p in list_scene_files(listing)] == ["scene_002.npz", "scene_000.npz"]
    with pytest.raises(FileNotFoundError, match="no such directory"):
        list_scene_files(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no scene files"):
        list_scene_files(tmp_path / "empty")
    with pytest.raises(ValueError, match="batch_size 5 exceeds the 3 scenes"):
        BatchIterator(SceneDataset(data, small_cfg), batch_size=5)


def test_resume_exactly_at_an_epoch_end(tmp_path, small_cfg):
    ds = SceneDataset(_make_dir(tmp_path, small_cfg, 4), small_cfg)
    with BatchIterator(ds, batch_size=2, seed=1) as it:
        full = _take(it, 4)
    assert full[1][1] == DataPosition(0, 4)
    with BatchIterator(ds, batch_size=2, seed=1, start=full[1][1]) as it:
        assert [_ids(b) for b, _ in _take(it, 2)] == [_ids(b) for b, _ in full[2:]]


def test_json_train_set_list_as_the_reference_reads_it(tmp_path, small_cfg):
    data = _make_dir(tmp_path / "npz", small_cfg, 4)
    listing = tmp_path / "lists" / "diffusion_planner_training.json"  # kept apart from the data, as the reference's
    listing.parent.mkdir()
    listing.write_text(json.dumps(["scene_003.npz", "scene_001.npz", str(data / "scene_000.npz")]))
    expected = ["scene_003.npz", "scene_001.npz", "scene_000.npz"]  # the list's order, not sorted
    assert [p.name for p in list_scene_files(listing, root=data)] == expected
    assert [p.name for p in list_scene_files(f"{data}:{listing}")] == expected  # one string, as config.data.dir
    ds = SceneDataset(f"{data}:{listing}", small_cfg)
    with BatchIterator(ds, batch_size=3, seed=0, shuffle=False, num_epochs=1) as it:
        (batch, _), = list(it)
    assert _ids(batch) == [3, 1, 0]
    beside = data / "train.json"  # a list inside the data folder needs no folder
    beside.write_text(json.dumps(["scene_002.npz"]))
    assert [p.name for p in list_scene_files(beside)] == ["scene_002.npz"]


@pytest.mark.parametrize("content, error, message", [
    (None, FileNotFoundError, r"missing.json: no such list file"),
    ("[\"scene_000.npz\", ", SceneListError, r"bad.json: not valid JSON"),
    ('{"files": []}', SceneListError, r"bad.json: expected a JSON list of npz file names, got a dict"),
    ('["scene_000.npz", 7]', SceneListError, r"bad.json: entry 1 is 7, expected an npz file name"),
    ('["scene_000.npz", "scene_404.npz", "gone.npz"]', FileNotFoundError,
     r"bad.json: entry 1 'scene_404.npz' -> .*npz/scene_404.npz: no such file \(1 more of the 3 entries missing\)"),
])
def test_json_list_errors_name_the_list_and_the_entry(tmp_path, small_cfg, content, error, message):
    data = _make_dir(tmp_path / "npz", small_cfg, 1)
    listing = tmp_path / ("missing.json" if content is None else "bad.json")
    if content is not None:
        listing.write_text(content)
    with pytest.raises(error, match=message):
        SceneDataset(listing, small_cfg, root=data)
