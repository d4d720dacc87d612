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


def test_speed_and_curvature_fits_recover_an_arc_exactly():
    """On an arc of curvature k sampled every v dt of arc length, each plan step is a chord of length
    (2 / k) sin(k v dt / 2) at half the step's turn from the start heading, so the least-squares speed along the
    heading is sin(k v dt) / (k dt), and the heading steps k v dt divided by that speed x dt give a curvature
    k^2 v dt / sin(k v dt). A constant sequence has zero second differences and zero curvature rate, so neither
    penalty biases it. Catches an integrator off by one step, a missing dt, a penalty on the values instead of their
    differences, or headings taken from the wrong end of the step (a cosine of the full turn instead of the half)."""
    kappa, v = 1 / 10.0, 10.0  # 0.1 rad per step: the chord terms (1.7e-3 relative) stand above the tolerance
    plan = _line(v, kappa=kappa)
    speeds = tracker.velocity_profile(plan)
    curvature = tracker.curvature_profile(plan, speeds)
    turn = kappa * v * DT
    # Both fits solve normal equations in float32 whose condition numbers are about 8e3: relative errors up to
    # cond x 6e-8 (float32's unit roundoff), 5e-4.
    np.testing.assert_allclose(speeds, np.sin(turn) / (kappa * DT), rtol=5e-4)
    np.testing.assert_allclose(curvature, kappa * turn / np.sin(turn), rtol=5e-4)


def test_lateral_command_minimises_the_tracker_cost_over_its_horizon():
    """nuPlan's lateral LQR holds one steering rate u over the 10-step horizon and minimises e_N^T Q e_N + R u^2, e
    the (lateral, heading, steering) error propagated by the linearised bicycle at the speeds the longitudinal
    command gives, against the fitted curvatures. That cost is quadratic in u, so its minimiser is -beta / (2 alpha)
    of J(u) = alpha u^2 + beta u + gamma, read off three values of J computed here step by step in float64
    (independently of the tracker's composed matrices). Catches a wrong sign of the curvature term, the speeds
    frozen at the current one, a missing Q or R, or the steering entering the heading one step early or late."""
    plan = _line(10.0, kappa=1 / 40.0)
    pose, speed, steering = np.array([0.3, 0.4, 0.05]), 8.5, 0.02  # off to the side, turned, slower, wheels turned
    accel, rate = tracker.lqr_command(plan, jnp.asarray(pose, jnp.float32), jnp.float32(speed), jnp.float32(steering))
    v_fit = tracker.velocity_profile(plan)
    kappa = np.asarray(tracker.curvature_profile(plan, v_fit), np.float64)
    ref = np.asarray(plan[0], np.float64)  # the plan's pose now: (0, 0, 0) on this arc
    e_lat, e_lon = pose[1] - ref[1], pose[0] - ref[0]
    v_ref = float(v_fit[tracker.HORIZON]) - tracker.ALONG_TRACK_GAIN * e_lon
    a = tracker.Q_LONGITUDINAL / (tracker.Q_LONGITUDINAL + tracker.R_LONGITUDINAL) * (v_ref - speed)
    assert float(accel) == pytest.approx(a, rel=1e-5)

    def cost(u):
        e = np.array([e_lat, pose[2] - ref[2], steering])
        for i in range(tracker.HORIZON):
            v = speed + a * i * DT
            e = np.array([e[0] + v * DT * e[1], e[1] + v * DT / EGO_WHEELBASE * e[2] - v * kappa[i] * DT,
                          e[2] + DT * u])
        return e @ (np.asarray(tracker.Q_LATERAL) * e) + tracker.R_LATERAL * u ** 2

    alpha, beta = (cost(1.0) + cost(-1.0) - 2 * cost(0.0)) / 2, (cost(1.0) - cost(-1.0)) / 2
    # float32 against float64 over ten products of 3 x 3 matrices: a few ulp of a 0.04 rad/s command.
    assert float(rate) == pytest.approx(-beta / (2 * alpha), rel=1e-4)
    assert abs(float(rate)) > 1e-2  # the case is not trivial: the command has to correct something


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
    # 0.25 m of the circle. The bound: a 2.297 m wide ego has 0.60 m to either side in a 3.5 m lane, and the tracker
    # may use under half of it, so that the closed-loop drivable-area checks judge the plan, not the tracker; started
    # with straight wheels (the error from_log avoids) it drifts 0.70 m off.
    kappa, v = 1 / 50.0, 12.0
    poses = _track(np.asarray(_line(v, kappa=kappa, steps=241)),
                   _state(speed=v, steering=float(np.arctan(EGO_WHEELBASE * kappa))), 120)
    assert np.abs(np.linalg.norm(poses[:, :2] - [0.0, 1 / kappa], axis=1) - 1 / kappa).max() < 0.25


def test_tracker_takes_a_junction_turn_within_forty_centimetres():
    # 20 m straight, then a right turn of radius 10 m (90 degrees), then straight, at 4.5 m/s: the curvature jumps at
    # both ends of the arc. Within 0.4 m of the path throughout: a curvature step leaves more lag than a steady arc,
    # and 0.4 m still keeps the ego's corners 0.2 m inside a 3.5 m lane (0.60 m of slack a side); with nuPlan's
    # lateral weight of 1 the tracker cut in and swung out by 0.63 m, off the lane.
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


@jax.jit
def _approach(speed0):
    """Gaps [300] (bumper to bumper) and speeds of one IDM car starting 55.2 m behind a stopped one of the same
    length, integrated as :func:`idm.step` does (position with the old speed, the acceleration clipped to
    ``ACCEL_LIMITS``, no reversing), 30 s at 0.1 s."""
    lead = _obstacles([60.0], [0.0])

    def step(carry, _):
        x, v = carry
        xy, heading, _, size = _agents([0.0], [0.0])
        a = idm.idm_acceleration(xy.at[0, 0].set(x), heading, v[None], size, jnp.array([1e3]), jnp.array([12.0]),
                                 lead)[0]
        x, v = x + v * DT, jnp.maximum(v + jnp.clip(a, *idm.ACCEL_LIMITS) * DT, 0.0)
        return (x, v), (60.0 - x - 4.8, v)

    return jax.lax.scan(step, (jnp.float32(0.0), speed0), None, length=300)[1]


@pytest.mark.parametrize("speed0", [5.0, 10.0, 15.0])
def test_idm_approach_to_a_stopped_car_ends_at_the_minimum_gap_without_overlap(speed0):
    """Near rest at gap s0 + e, IDM's a = 1 - (v / v0)^4 - (s* / s)^2 with s* = s0 + v T linearises (a_max = 1,
    s0 = 1 m, T = 1.5 s) to e'' + 3 e' + 2 e = 0: roots -1 and -2, overdamped, so the car creeps up to s0 from
    above without oscillating and the rest of the gap decays as e^-t. After 30 s it is at s0 to float32 precision
    of positions near 55 m (4e-6 m a step). Catches the standstill gap left out of s* (the car would close to 0 and
    touch) and a gap measured between centres or from one bumper only (the cars would come to rest 4.8 m or 2.4 m
    closer: overlapping)."""
    gap, speed = (np.asarray(a) for a in _approach(jnp.float32(speed0)))
    assert gap.min() > idm.MIN_GAP - 1e-4  # never closer than the standstill gap, let alone overlapping
    assert abs(gap[-1] - idm.MIN_GAP) < 1e-3 and speed[-1] < 1e-3
    assert np.all(np.diff(gap) <= 1e-5)  # it never backs off: the approach is monotone
