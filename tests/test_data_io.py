"""Scene files: round trip, normalisation, and one test per kind of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import random_scene, requires_shared
from mdiff_jax.data import io, normalization
from mdiff_jax.data.io import SceneFileError
from mdiff_jax.data.scene import SCENE_KEYS, scene_spec


def test_round_trip_preserves_every_array_and_extra_keys(tmp_path, small_cfg):
    scene = random_scene(np.random.default_rng(0), small_cfg)
    scene["sim_dt"] = np.float32(0.1)
    for compress in (True, False):
        path = tmp_path / f"s{compress}.npz"
        io.save_scene(path, scene, small_cfg, compress=compress)
        back = io.load_scene(path, small_cfg, extra_prefixes=("sim_",))
        assert set(back) == set(scene)
        for k in scene:
            np.testing.assert_array_equal(back[k], scene[k])
            assert back[k].dtype == np.asarray(scene[k]).dtype


def test_other_past_length_loads_with_matching_config(tmp_path, small_cfg):
    scene = random_scene(np.random.default_rng(1), small_cfg)
    io.save_scene(tmp_path / "a.npz", scene, small_cfg)
    longer = small_cfg.copy_and_resolve_references()
    longer.time_len = small_cfg.time_len + 10
    with pytest.raises(SceneFileError, match="neighbor_agents_past"):
        io.load_scene(tmp_path / "a.npz", longer)
    scene2 = random_scene(np.random.default_rng(1), longer)
    io.save_scene(tmp_path / "b.npz", scene2, longer)
    assert io.load_scene(tmp_path / "b.npz", longer)["neighbor_agents_past"].shape[1] == longer.time_len


def _write_raw(path, scene):
    np.savez(path, **scene)
    return path


@pytest.mark.parametrize(
    "corrupt, key, message",
    [
        (lambda s: s.pop("lanes"), "lanes", r"missing .*expected shape \(5, 4, 12\)"),
        (lambda s: s.__setitem__("lanes", s["lanes"][:, :3]), "lanes", r"shape \(5, 3, 12\), expected \(5, 4, 12\)"),
        (lambda s: s.__setitem__("static_objects", s["static_objects"].astype(np.float64)), "static_objects",
         "dtype float64, expected float32"),
        (lambda s: s.__setitem__("lanes_has_speed_limit", s["lanes_has_speed_limit"].astype(np.float32)),
         "lanes_has_speed_limit", "dtype float32, expected bool"),
        (lambda s: s["ego_agent_future"].__setitem__((3, 1), np.nan), "ego_agent_future",
         r"non-finite value nan at index \(3, 1\)"),
        (lambda s: s["neighbor_agents_past"].__setitem__((0, 0, 0), np.inf), "neighbor_agents_past",
         r"non-finite value inf at index \(0, 0, 0\)"),
    ],
    ids=["missing_key", "wrong_shape", "wrong_float_dtype", "wrong_bool_dtype", "nan", "inf"],
)
def test_bad_field_names_file_key_found_and_expected(tmp_path, small_cfg, corrupt, key, message):
    scene = random_scene(np.random.default_rng(2), small_cfg)
    corrupt(scene)
    path = _write_raw(tmp_path / "bad.npz", scene)
    with pytest.raises(SceneFileError, match=message) as info:
        io.load_scene(path, small_cfg)
    assert str(path) in str(info.value) and f"key '{key}'" in str(info.value)
    assert info.value.key == key


@pytest.mark.parametrize("content", [b"not a zip file at all", b""], ids=["garbage", "empty"])
def test_unreadable_file_is_named(tmp_path, small_cfg, content):
    path = tmp_path / "broken.npz"
    path.write_bytes(content)
    with pytest.raises(SceneFileError, match="unreadable npz") as info:
        io.load_scene(path, small_cfg)
    assert str(path) in str(info.value)


def test_truncated_file_is_named(tmp_path, small_cfg):
    path = tmp_path / "cut.npz"
    io.save_scene(path, random_scene(np.random.default_rng(3), small_cfg), small_cfg)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(SceneFileError, match="unreadable npz") as info:
        io.load_scene(path, small_cfg)
    assert "cut.npz" in str(info.value)


def test_concurrent_reads_equal_sequential_ones(tmp_path, small_cfg):
    """The loader reads scenes from a thread pool; np.load's header parse (compile()) is not thread-safe on CPython
    3.11, so ``load_scene`` serialises it. Many threads at once must read exactly what one thread reads."""
    from concurrent.futures import ThreadPoolExecutor

    paths = []
    for i in range(6):
        paths.append(tmp_path / f"s{i}.npz")
        io.save_scene(paths[-1], random_scene(np.random.default_rng(i), small_cfg), small_cfg)
    sequential = [io.load_scene(p, small_cfg) for p in paths]
    with ThreadPoolExecutor(8) as pool:
        concurrent = list(pool.map(lambda p: io.load_scene(p, small_cfg), paths * 20))
    for i, scene in enumerate(concurrent):
        for k, v in sequential[i % len(paths)].items():
            np.testing.assert_array_equal(scene[k], v)


def test_corrupt_member_is_named(tmp_path, small_cfg):
    path = tmp_path / "flipped.npz"
    io.save_scene(path, random_scene(np.random.default_rng(4), small_cfg), small_cfg)
    data = bytearray(path.read_bytes())
    middle = len(data) // 3
    data[middle:middle + 64] = bytes(64)  # inside a deflated member: a zlib / CRC error, not a missing key
    path.write_bytes(bytes(data))
    with pytest.raises(SceneFileError, match="unreadable npz") as info:
        io.load_scene(path, small_cfg)
    assert "flipped.npz" in str(info.value)


def test_missing_file(tmp_path, small_cfg):
    with pytest.raises(SceneFileError, match="no such file"):
        io.load_scene(tmp_path / "nope.npz", small_cfg)


def test_save_refuses_invalid_scene_and_keeps_existing_file(tmp_path, small_cfg):
    path = tmp_path / "keep.npz"
    good = random_scene(np.random.default_rng(4), small_cfg)
    io.save_scene(path, good, small_cfg)
    before = path.read_bytes()
    bad = dict(good, lanes=good["lanes"][:1])
    with pytest.raises(SceneFileError, match="lanes"):
        io.save_scene(path, bad, small_cfg)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep.npz"]


def test_normalisation_inverse_and_padding_rows_stay_zero(small_cfg):
    rng = np.random.default_rng(5)
    scene = random_scene(rng, small_cfg)
    scene["lanes"][2] = 0.0  # a padded lane
    scene["neighbor_agents_past"][1, :3] = 0.0  # missing past frames
    norm = normalization.normalize_observation(scene)
    assert not norm["lanes"][2].any() and not norm["neighbor_agents_past"][1, :3].any()
    back = normalization.denormalize_observation(norm)
    for key in SCENE_KEYS:
        np.testing.assert_allclose(back[key], scene[key], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(norm["ego_current_state"][:4], [-0.5, 0.0, 1.0, 0.0])
    traj = rng.normal(size=(3, 8, 4)).astype(np.float32)
    np.testing.assert_allclose(normalization.denormalize_state(normalization.normalize_state(traj)), traj, atol=1e-5)


def test_normalisation_matches_reference_fixture():
    fixture = requires_shared("reference_parity", "A")
    raw = dict(np.load(fixture / "inputs.npz"))
    expected = dict(np.load(fixture / "inputs_normalized.npz"))
    ours = normalization.normalize_observation(raw)
    for key, value in expected.items():
        np.testing.assert_array_equal(ours[key], value, err_msg=key)


def test_spec_covers_the_reference_layout():
    from mdiff_jax.config import data_config

    spec = scene_spec(data_config())
    assert spec["neighbor_agents_past"].shape == (32, 21, 11)
    assert spec["lanes"].shape == (70, 20, 12)
    assert spec["route_lanes"].shape == (25, 20, 12)
    assert spec["neighbor_agents_future"].shape == (32, 80, 3)
    assert spec["lanes_has_speed_limit"].dtype == np.bool_
