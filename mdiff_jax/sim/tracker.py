"""nuPlan LQR trajectory tracker (closed_loop_metrics.md §4; ``simulation/controller/tracker/lqr.py``).

Single-scenario functions with static shapes (``vmap`` over scenarios). The plan is a [M + 1, 3] array of rear-axle
poses on the 0.1 s grid whose first pose is at the current time.
"""

from __future__ import annotations

import jax.numpy as jnp

from mdiff_jax.constants import DT, EGO_WHEELBASE, wrap_angle
Q_LONGITUDINAL = 10.0
R_LONGITUDINAL = 1.0
# [dev] nuPlan weighs the lateral error 1: its tracker then leaves a 90-degree junction turn at 4.5 m/s 0.6 m off the
# path and swings 0.9 m past it after a tight turn, off a 3.3 m lane. 20 halves that (BUILD_NOTES, Closed loop).
Q_LATERAL = (20.0, 10.0, 0.0)
R_LATERAL = 1.0
HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2
# [dev] 1/s: the speed reference is lowered by this times how far the ego is ahead of the plan's pose now (raised if
# behind). nuPlan's tracker has no such term: a plan that starts where the ego is (every learned planner) gives 0, but
# the logged pose does not, and without it the log replay overshoots the log's stops by 1.5 m into the car ahead.
ALONG_TRACK_GAIN = 1.0


def _integrator(m: int, dt: float) -> jnp.ndarray:
    """L [m, m] with (L u)_k = u_0 + dt * sum_{j<k} u_{j+1}."""
    k = jnp.arange(m)[:, None]
    j = jnp.arange(m)[None, :]
    return jnp.where(j == 0, 1.0, jnp.where(j <= k, dt, 0.0))


def velocity_profile(plan: jnp.ndarray, dt: float = DT) -> jnp.ndarray:
    """§4.2 regularised least-squares speed fit: [M] speeds v_k from the plan's displacements."""
    m = plan.shape[0] - 1
    dp = jnp.diff(plan[:, :2], axis=0)  # (M, 2)
    theta = plan[:-1, 2]
    lmat = _integrator(m, dt)
    a = jnp.concatenate([dt * jnp.cos(theta)[:, None] * lmat, dt * jnp.sin(theta)[:, None] * lmat], 0)
    y = jnp.concatenate([dp[:, 0], dp[:, 1]])
    r = jnp.zeros((m - 2, m)).at[jnp.arange(m - 2), jnp.arange(1, m - 1)].set(-1.0)
    r = r.at[jnp.arange(m - 2), jnp.arange(2, m)].set(1.0)
    # A^T A = dt^2 L^T L is positive definite (L is triangular with a non-zero diagonal): solve instead of pinv.
    u = jnp.linalg.solve(a.T @ a + JERK_PENALTY * r.T @ r, a.T @ y)
    return lmat @ u


def curvature_profile(plan: jnp.ndarray, speeds: jnp.ndarray, dt: float = DT) -> jnp.ndarray:
    """§4.3 ridge curvature fit: [M] curvatures kappa_k."""
    m = plan.shape[0] - 1
    y = wrap_angle(jnp.diff(plan[:, 2]))
    lmat = _integrator(m, dt)
    a = (speeds * dt)[:, None] * lmat
    ridge = jnp.full((m,), CURVATURE_RATE_PENALTY).at[0].set(INITIAL_CURVATURE_PENALTY)
    w = jnp.linalg.solve(a.T @ a + jnp.diag(ridge), a.T @ y)
    return lmat @ w


def lqr_command(plan: jnp.ndarray, pose: jnp.ndarray, speed, steering, dt: float = DT):
    """§4.4 - §4.8: (acceleration command, steering-rate command) tracking ``plan`` from the current state, with the
    two [dev] departures above (``Q_LATERAL``, ``ALONG_TRACK_GAIN``).

    Args:
      plan: [M + 1, 3] rear-axle poses at t_now + k dt (M > HORIZON).
      pose: [3] current rear-axle pose; speed, steering: current v and delta.
    """
    v_prof = velocity_profile(plan, dt)
    kappa = curvature_profile(plan, v_prof, dt)
    v_ref = v_prof[HORIZON]
    kappa_ref = kappa[:HORIZON]
    ref = plan[0]
    dx, dy = pose[0] - ref[0], pose[1] - ref[1]
    e_lat = -dx * jnp.sin(ref[2]) + dy * jnp.cos(ref[2])
    e_lon = dx * jnp.cos(ref[2]) + dy * jnp.sin(ref[2])
    x0 = jnp.stack([e_lat, wrap_angle(pose[2] - ref[2]), steering])

    stopping = (v_ref <= STOPPING_VELOCITY) & (speed <= STOPPING_VELOCITY)
    # Never backwards to make up a lead, unless the plan itself reverses.
    v_ref = jnp.maximum(v_ref - ALONG_TRACK_GAIN * e_lon, jnp.minimum(v_ref, 0.0))
    accel = (Q_LONGITUDINAL / (Q_LONGITUDINAL + R_LONGITUDINAL)) * (v_ref - speed)  # B = HORIZON * dt = 1
    speeds = speed + accel * jnp.arange(HORIZON) * dt

    amat, bvec, gvec = jnp.eye(3), jnp.zeros(3), jnp.zeros(3)
    b_in = jnp.array([0.0, 0.0, dt])
    for i in range(HORIZON):
        phi = jnp.array([[1.0, speeds[i] * dt, 0.0], [0.0, 1.0, speeds[i] * dt / EGO_WHEELBASE], [0.0, 0.0, 1.0]])
        g_i = jnp.array([0.0, -speeds[i] * kappa_ref[i] * dt, 0.0])
        amat, bvec, gvec = phi @ amat, phi @ bvec + b_in, phi @ gvec + g_i
    e = amat @ x0 + gvec
    e = e.at[1].set(wrap_angle(e[1])).at[2].set(wrap_angle(e[2]))
    q = jnp.array(Q_LATERAL)
    steer_rate = -(bvec @ (q * e)) / (bvec @ (q * bvec) + R_LATERAL)

    accel = jnp.where(stopping, -STOPPING_GAIN * (speed - v_ref), accel)
    steer_rate = jnp.where(stopping, 0.0, steer_rate)
    return accel, steer_rate
