"""The ego's vehicle model and tracker (closed_loop_metrics.md §4, §5) and the IDM of the reactive agents (§6.2), each
against a closed form or a property a wrong implementation breaks."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mdiff_jax.sim import bicycle, idm, tracker
from mdiff_jax.sim.geometry import EGO_WHEELBASE

DT = 0.1


def _state(x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0):
    z = jnp.float32(0.0)
    return bicycle.EgoState(jnp.float32(x), jnp.float32(y), jnp.float32(heading), jnp.float32(speed), z,
                            jnp.float32(steering), z, z)


def _drive(state, steps, accel=0.0, steer_rate=0.0):
    def step(s, _):
        s = bicycle.step(s, jnp.float32(accel), jnp.float32(steer_rate))
        return s, s.pose

    return jax.lax.scan(step, state, None, length=steps)


def test_constant_steering_drives_the_circle_of_the_forward_euler_polygon():
    # Forward Euler moves v dt along the heading and then turns by w dt, w = v tan(delta) / L: the rear axle visits
    # the vertices of a regular polygon with side v dt, whose circumradius is v dt / (2 sin(w dt / 2)); it tends to
    # the continuous circle L / tan(delta) as dt -> 0 (15.25 m here, 15.26 for the polygon).
    v, delta = 5.0, 0.2
    _, poses = _drive(_state(speed=v, steering=delta), 120)
    poses = np.asarray(jnp.concatenate([jnp.zeros((1, 3)), poses]), np.float64)
    w = v * np.tan(delta) / EGO_WHEELBASE
    rho = v * DT / (2 * np.sin(w * DT / 2))
    centre = np.array([v * DT / 2, rho * np.cos(w * DT / 2)])
    np.testing.assert_allclose(np.linalg.norm(poses[:, :2] - centre, axis=1), rho, rtol=2e-5)
    np.testing.assert_allclose(np.diff(np.unwrap(poses[:, 2])), w * DT, rtol=1e-4)
    assert abs(rho - EGO_WHEELBASE / np.tan(delta)) < 0.02


def test_a_car_at_rest_stays_where_it_is_whatever_it_steers():
    final, poses = _drive(_state(x=3.0, y=-2.0, heading=0.7), 30, steer_rate=0.4)
    np.testing.assert_allclose(np.asarray(poses), np.broadcast_to([3.0, -2.0, 0.7], (30, 3)), atol=1e-6)
    assert float(final.steering) > 0.5  # the wheels turned; the car did not move


def test_actuator_lags_have_the_first_order_gains():
    # a_f = a + dt / (dt + 0.2) (a_cmd - a): a third of a step command per 0.1 s; steering: two thirds.
    s = bicycle.step(_state(speed=5.0), jnp.float32(3.0), jnp.float32(1.0))
    assert float(s.accel) == pytest.approx(1.0, rel=1e-5)
    assert float(s.steering) == pytest.approx(2.0 / 3.0 * DT * 1.0, rel=1e-5)


def test_initial_state_turns_at_the_logged_yaw_rate():
    # Three rows of a car on a 20 m circle at 10 m/s: yaw rate 0.5 rad/s, steering atan(L / R).
    heading = np.array([-0.05, 0.0, 0.05])
    rows = np.zeros((3, 7), np.float32)
    rows[:, 2], rows[:, 3] = heading, 10.0
    state = bicycle.from_log(jnp.asarray(rows))
    assert float(state.yaw_rate) == pytest.approx(0.5, rel=1e-4)
    assert float(state.steering) == pytest.approx(np.arctan(EGO_WHEELBASE / 20.0), rel=1e-4)
    rows[:, 3] = 0.1  # below 0.2 m/s the reference's input clip holds the wheels straight
    assert float(bicycle.from_log(jnp.asarray(rows)).steering) == 0.0


def _line(speed, offset=0.0, heading=0.0, kappa=0.0, steps=81):
    """Plan poses on the 0.1 s grid: a line (or arc of curvature kappa) driven at ``speed`` from ``offset`` along x."""
    s = offset + speed * DT * np.arange(steps)
    if kappa == 0.0:
        return jnp.asarray(np.stack([s, np.zeros(steps), np.full(steps, heading)], -1), jnp.float32)
    return jnp.asarray(np.stack([np.sin(kappa * s) / kappa, (1 - np.cos(kappa * s)) / kappa, kappa * s], -1),
                       jnp.float32)


def test_longitudinal_command_is_the_one_step_lqr_with_the_along_track_term():
    # a = q / (q + r) (v_ref - v) with q = 10, r = 1 and B = 1 s; the ego 1 m ahead of the plan's pose now lowers
    # v_ref by ALONG_TRACK_GAIN x 1 m.
    plan = _line(10.0)
    accel, steer = tracker.lqr_command(plan, jnp.array([0.0, 0.0, 0.0]), jnp.float32(8.0), jnp.float32(0.0))
    assert float(accel) == pytest.approx(10.0 / 11.0 * 2.0, rel=1e-3)
    assert abs(float(steer)) < 1e-5
    ahead, _ = tracker.lqr_command(plan, jnp.array([1.0, 0.0, 0.0]), jnp.float32(8.0), jnp.float32(0.0))
    assert float(accel - ahead) == pytest.approx(10.0 / 11.0 * tracker.ALONG_TRACK_GAIN, rel=1e-3)


def test_lateral_command_steers_towards_the_plan_and_holds_a_matching_curve():
    plan = _line(10.0)
    _, to_right = tracker.lqr_command(plan, jnp.array([0.0, 0.5, 0.0]), jnp.float32(10.0), jnp.float32(0.0))
    _, to_left = tracker.lqr_command(plan, jnp.array([0.0, -0.5, 0.0]), jnp.float32(10.0), jnp.float32(0.0))
    assert float(to_right) < 0.0 < float(to_left) and float(to_right) == pytest.approx(-float(to_left), rel=1e-4)
    # On an arc with the wheels already at its steering and no error, the feed-forward leaves nothing to correct.
    kappa = 1 / 50.0
    _, hold = tracker.lqr_command(_line(10.0, kappa=kappa), jnp.zeros(3), jnp.float32(10.0),
                                  jnp.float32(np.arctan(EGO_WHEELBASE * kappa)))
    _, straight = tracker.lqr_command(_line(10.0, kappa=kappa), jnp.zeros(3), jnp.float32(10.0), jnp.float32(0.0))
    assert abs(float(hold)) < 0.05 * abs(float(straight))


def _track(reference: np.ndarray, start: bicycle.EgoState, steps: int) -> np.ndarray:
    """Rear-axle poses [steps, 3] of the tracker and bicycle replanning every step from ``reference`` (poses on the
    0.1 s grid), the plan's pose now being the reference's pose at that step (as log replay plans)."""
    def step(state, t):
        plan = jax.lax.dynamic_slice_in_dim(jnp.asarray(reference, jnp.float32), t, 81, 0)
        accel, rate = tracker.lqr_command(plan, state.pose, state.speed, state.steering)
        state = bicycle.step(state, accel, rate)
        return state, state.pose

    return np.asarray(jax.lax.scan(step, start, jnp.arange(steps))[1])


def test_tracker_follows_an_arc_within_a_quarter_metre():
    # R = 50 m at 12 m/s (2.9 m/s^2 lateral) for 12 s, starting on the arc at its steering as from_log starts: within
    # 0.25 m of the circle (0.16 m measured). With straight wheels at the start it drifts 0.70 m off.
    kappa, v = 1 / 50.0, 12.0
    poses = _track(np.asarray(_line(v, kappa=kappa, steps=241)),
                   _state(speed=v, steering=float(np.arctan(EGO_WHEELBASE * kappa))), 120)
    assert np.abs(np.linalg.norm(poses[:, :2] - [0.0, 1 / kappa], axis=1) - 1 / kappa).max() < 0.25


def test_tracker_takes_a_junction_turn_within_forty_centimetres():
    # 20 m straight, then a right turn of radius 10 m (90 degrees), then straight, at 4.5 m/s: the curvature jumps at
    # both ends of the arc. Within 0.4 m of the path throughout (0.27 m measured); with nuPlan's lateral weight of 1
    # the tracker cut in and swung out by 0.63 m.
    v, radius = 4.5, 10.0
    s = v * DT * np.arange(250)
    arc = radius * np.pi / 2
    on_arc, after = (s >= 20.0) & (s < 20.0 + arc), s >= 20.0 + arc
    angle = (s - 20.0) / radius
    x = np.where(on_arc, 20.0 + radius * np.sin(angle), np.where(after, 20.0 + radius, s))
    y = np.where(on_arc, -radius * (1 - np.cos(angle)), np.where(after, -radius - (s - 20.0 - arc), 0.0))
    h = np.where(on_arc, -angle, np.where(after, -np.pi / 2, 0.0))
    reference = np.stack([x, y, h], -1)
    poses = _track(reference, _state(speed=v), 150)
    ref = reference[1:151]
    lateral = -(poses[:, 0] - ref[:, 0]) * np.sin(ref[:, 2]) + (poses[:, 1] - ref[:, 1]) * np.cos(ref[:, 2])
    assert np.abs(lateral).max() < 0.4


def _agents(xs, speeds, width=2.0, length=4.8):
    """IDM inputs of vehicles on the x axis heading +x."""
    n = len(xs)
    return (jnp.stack([jnp.asarray(xs, jnp.float32), jnp.zeros(n)], -1), jnp.zeros(n), jnp.asarray(speeds, jnp.float32),
            jnp.tile(jnp.array([[width, length]], jnp.float32), (n, 1)))


def _obstacles(xs, speeds, width=2.0, length=4.8, n_agents=1):
    n = len(xs)
    return idm.Obstacles(jnp.stack([jnp.asarray(xs, jnp.float32), jnp.zeros(n)], -1), jnp.zeros(n), jnp.full(n, width),
                         jnp.full(n, length), jnp.asarray(speeds, jnp.float32), jnp.ones(n, bool),
                         jnp.ones((n_agents, n), bool))


def test_idm_is_at_rest_at_its_equilibrium_gap():
    # s_e = (s0 + v T) / sqrt(1 - (v / v0)^4): behind a lead at the same speed IDM neither brakes nor accelerates.
    v, v0 = 8.0, 12.0
    gap = (idm.MIN_GAP + v * idm.HEADWAY) / np.sqrt(1 - (v / v0) ** 4)
    xy, heading, speed, size = _agents([0.0], [v])
    lead = _obstacles([gap + 4.8], [v])  # centre to centre: the gap plus half of each length
    acc = idm.idm_acceleration(xy, heading, speed, size, jnp.array([1e3]), jnp.array([v0]), lead)
    assert abs(float(acc[0])) < 1e-4
    closer = _obstacles([0.8 * gap + 4.8], [v])
    assert float(idm.idm_acceleration(xy, heading, speed, size, jnp.array([1e3]), jnp.array([v0]), closer)[0]) < 0
