"""Physically impossible frames (mdiff_jax.data.glitches): isolated ones repaired, long ones dropped, clean tracks
untouched; and what the ScenarioNet conversion does with each."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from mdiff_jax.config import data_config
from mdiff_jax.data import glitches, scenarionet as sn
from test_scenarionet import make_scene

DT = 0.1
T = 80


def _turning_track(speed=10.0, accel=-3.0, radius=20.0):
    """A car braking through a 20 m radius bend: speed, acceleration and yaw rate all change smoothly."""
    t = np.arange(T) * DT
    s = speed * t + 0.5 * accel * t ** 2
    angle = s / radius
    xy = np.stack([radius * np.sin(angle), radius * (1 - np.cos(angle))], -1) + [500.0, -200.0]
    heading = angle
    v = (speed + accel * t)[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    return xy[None], heading[None], v[None]


def _check(xy, heading, velocity, kind=glitches.VEHICLE, measured=False):
    valid = np.ones(xy.shape[:2], bool)
    return glitches.check_tracks(["car"], xy, heading, velocity, valid, np.array([kind]), np.array([measured]), DT)


def test_clean_tracks_are_returned_bit_for_bit():
    xy, heading, v = _turning_track()
    for measured in (False, True):
        result = _check(xy, heading, v, measured=measured)
        assert not result.glitches and not result.dropped.any()
        assert result.xy is xy and result.heading is heading and result.velocity is v
    # Hard braking (0.9 g) and a tight slow turn (1.2 rad/s) are within the limits.
    xy, heading, v = _turning_track(speed=20.0, accel=-9.0, radius=80.0)
    assert not _check(xy[:, :20], heading[:, :20], v[:, :20]).glitches
    xy, heading, v = _turning_track(speed=6.0, accel=0.0, radius=5.0)
    assert not _check(xy, heading, v).glitches


# A quadratic through two neighbours a side follows a 20 m bend at 10 m/s to a few millimetres (the arc's third
# derivative v^3 / R^2 = 2.5 m/s^3 over 0.2 s): interpolated frames must come back that close. At a track's end the
# quadratic through the next three frames is extrapolated up to two steps, which misses by a few centimetres.
REPAIR_TOLERANCE = 0.01  # m
END_TOLERANCE = 0.05  # m


@pytest.mark.parametrize("frames, offset", [((40,), (0.6, -0.4)), ((40, 41), (0.5, 0.5)), ((0,), (0.8, 0.0)),
                                            ((T - 2, T - 1), (-0.7, 0.3))])
def test_an_isolated_position_glitch_is_interpolated(frames, offset):
    xy, heading, v = _turning_track()
    bad = xy.copy()
    bad[0, list(frames)] += offset
    result = _check(bad, heading, v)
    (glitch,) = result.glitches
    assert (glitch.field, glitch.action, glitch.start, glitch.end) == ("position", "repaired", frames[0], frames[-1])
    assert glitch.value > glitches.MAX_ACCEL
    interior = 0 < frames[0] and frames[-1] < T - 1
    np.testing.assert_allclose(result.xy, xy, atol=REPAIR_TOLERANCE if interior else END_TOLERANCE, rtol=0)
    untouched = np.setdiff1d(np.arange(T), frames)
    np.testing.assert_array_equal(result.xy[0, untouched], bad[0, untouched])
    assert bad[0, frames[0], 0] != xy[0, frames[0], 0]  # the caller's array is not modified


def test_heading_flips_and_velocity_spikes_are_repaired():
    xy, heading, v = _turning_track()
    flipped = heading.copy()
    flipped[0, 30] += np.pi  # the tracker confused front and back for one frame
    result = _check(xy, flipped, v)
    assert [(g.field, g.action, g.start) for g in result.glitches] == [("heading", "repaired", 30)]
    np.testing.assert_allclose(result.heading, heading, atol=1e-3)
    spiky = v.copy()
    spiky[0, 50] *= 1.6  # a measured velocity 6 m/s off for one frame
    result = _check(xy, heading, spiky, measured=True)
    assert [(g.field, g.quantity, g.start) for g in result.glitches] == [("velocity", "acceleration", 50)]
    np.testing.assert_allclose(result.velocity, v, atol=0.05)
    assert not _check(xy, heading, spiky, measured=False).glitches  # derived velocities are not judged


def test_a_long_glitch_is_dropped_not_smoothed():
    xy, heading, v = _turning_track()
    bad = xy.copy()
    bad[0, 40:46] += (0.0, 0.8)  # six frames displaced alike
    result = _check(bad, heading, v)
    assert [g.action for g in result.glitches] == ["dropped"]
    assert result.dropped[0, 40:46].all() and result.dropped.sum() <= 12
    assert not result.dropped[0, :30].any() and not result.dropped[0, 56:].any()


def test_pedestrians_are_held_to_their_own_limits():
    t = np.arange(T) * DT
    xy = np.stack([21.0 * t, np.zeros(T)], -1)[None]  # 21 m/s: a car may, no person runs so fast
    heading, v = np.zeros((1, T)), np.broadcast_to([21.0, 0.0], (1, T, 2)).copy()
    result = _check(xy, heading, v, kind=glitches.PEDESTRIAN)
    assert result.dropped.all() and {(g.quantity, g.action) for g in result.glitches} == {("speed", "dropped")}
    assert not _check(xy, heading, v, kind=glitches.VEHICLE).glitches
    assert not _check(xy, heading, v, kind=sn.STATIC).glitches  # statics are not judged


# ----------------------------------------------------------------------------------------------------------------
# Through the conversion.


@pytest.fixture(scope="module")
def cfg():
    return data_config()


def _windows(raw, cfg, check=True):
    src = sn.read_scenario(raw, "glitch.pkl", check_kinematics=check)
    written, skipped = sn.convert_scenario(src, cfg)
    return src, dict(written), skipped


def _shift(raw, track, steps, offset):
    raw = copy.deepcopy(raw)
    position = raw["tracks"][track]["state"]["position"]
    position[list(steps), :2] += np.asarray(offset, position.dtype)
    return raw


@pytest.mark.parametrize("variant", ["nuscenes", "waymo"])
def test_a_clean_scene_converts_bit_for_bit(cfg, variant):
    raw = make_scene(variant)
    _, checked, _ = _windows(raw, cfg)
    _, unchecked, _ = _windows(raw, cfg, check=False)
    assert sorted(checked) == sorted(unchecked) == [20, 30, 40]
    for step, scene in checked.items():
        for key, value in scene.items():
            np.testing.assert_array_equal(value, unchecked[step][key], err_msg=key)


@pytest.mark.parametrize("variant", ["nuscenes", "waymo"])
def test_an_ego_pose_glitch_is_repaired_in_the_scenes(cfg, variant):
    clean = make_scene(variant)
    _, reference, _ = _windows(clean, cfg)
    src, scenes, skipped = _windows(_shift(clean, "ego", [55], (0.0, 0.7)), cfg)  # 140 m/s^2 for one step
    assert not skipped and sorted(scenes) == [20, 30, 40]
    assert [(g.track, g.field, g.action, g.start) for g in src.glitches] == [("ego", "position", "repaired", 55)]
    for step in (30, 40):  # the windows holding step 55
        for key in ("ego_agent_future", "neighbor_agents_past", "neighbor_agents_future"):
            np.testing.assert_allclose(scenes[step][key], reference[step][key], atol=2e-3, err_msg=key)  # m
        ego, ego_reference = scenes[step]["sim_ego_state"], reference[step]["sim_ego_state"]
        np.testing.assert_allclose(ego[:, :3], ego_reference[:, :3], atol=2e-3)  # m, rad
        # Velocities and accelerations: a repaired measured velocity (Waymo) trades its 0.01 m/s noise for the
        # neighbours' fit.
        np.testing.assert_allclose(ego[:, 3:], ego_reference[:, 3:], atol=0.05)  # m/s, m/s^2


def test_a_long_ego_glitch_drops_its_windows_only(cfg):
    src, scenes, skipped = _windows(_shift(make_scene("nuscenes"), "ego", range(112, 117), (0.0, 0.8)), cfg)
    assert sorted(scenes) == [20]  # windows at 30 and 40 reach step 112 (current + 80)
    assert [(s.step, s.reason) for s in skipped] == [(30, "glitch"), (40, "glitch")]
    assert "ego position" in skipped[0].detail and "not isolated" in skipped[0].detail
    assert src.ego_dropped[112:117].all()


def test_a_long_neighbour_glitch_marks_its_frames_unobserved(cfg):
    src, scenes, skipped = _windows(_shift(make_scene("nuscenes"), "car_ahead", range(45, 50), (0.0, 1.0)), cfg)
    assert sorted(scenes) == [20, 30, 40] and not skipped
    row = src.ids.index("car_ahead")
    assert not src.valid[row, 45:50].any() and src.valid[row, :40].all()
    future = scenes[30]["neighbor_agents_future"]  # window 30: steps 31-110 of the future, so 45-49 at 14-18
    ahead = 5.0 + 8.0 * 3.0 - (-20.0 + 10.0 * 3.0)  # car_ahead's lead over the ego's rear axle at step 30
    car = int(np.argmin(np.linalg.norm(scenes[30]["neighbor_agents_past"][:, -1, :2] - [ahead, 0.0], axis=-1)))
    assert not future[car, 14:19].any() and future[car, 10:14].any() and future[car, 19:].any()
