"""Batched closed-loop rollouts as ONE ``lax.scan`` over time (closed_loop_metrics.md §2, §7).

Per step (§2 order, §7): observe -> planner (every ``plan_interval`` steps; the plan is kept in the carry in
between) -> record the sample BEFORE the update -> LQR (§4) -> kinematic bicycle (§5) -> agents (§6: log replay, or
IDM seeing the ego at t). Scenario-level functions are ``vmap``ped over the batch inside the scan body; the planner
is called once per planning step on the whole batch.

A planner is a pure function ``planner(observation, strategy_id, rng) -> [B, P, F, 4]`` (x, y, cos, sin in the
ego frame of the observation; agent 0 is the ego) closed over its parameters: the poses of the next F steps, the plan
starting where the ego is. A planner that tracks a path of its own returns F + 1 poses, the first its pose now (log
replay: the logged pose, so that the tracker steers back to the log, as nuPlan's ``LogFuturePlanner`` does).
``observation`` holds the model's ``scene.INPUT_KEYS`` plus, for the log-replay baselines, the expert's log in the same
frame: ``log_future`` [B, F + 1, 3] (F = ``data_config.future_len``: the logged poses of this step and the next F) and
``log_poses`` [B, T + 2F, 3]
(the logged poses from the first simulated step on, T = the steps the log holds after it, extended at the last
logged velocity), and for the rule-based planner the route's centre line ``route_path`` [B, N, 3]
(:func:`mdiff_jax.sim.route.route_path`). The strategy id at step t is ``schedule[t]`` (a traced int array:
changing it mid-episode needs no recompilation).
"""

from __future__ import annotations

import functools
import time
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.data.scene import INPUT_KEYS
from mdiff_jax.sim import bicycle, geometry, idm, observation, route, tracker

NUM_STEPS = 149  # §2: T = N - 1 history samples for N = 150 iterations
PEDESTRIAN, BICYCLE, STATIC = 1, 2, 3
Planner = Callable[[Mapping, jax.Array, jax.Array], jax.Array]


# ----------------------------------------------------------------------------------------------------------------
# Planners.


def log_replay_planner(obs, strategy_id, rng):
    """Baseline: the expert's log from the current step on as the plan (§13 'log replay', tracked by the LQR)."""
    del strategy_id, rng
    f = obs["log_future"]
    return jnp.concatenate([f[..., :2], jnp.cos(f[..., 2:3]), jnp.sin(f[..., 2:3])], -1)[:, None]


def _project_origin(path):
    """(fractional index, arc length) of the point of polyline ``path`` [L, 2] nearest to the origin (the ego), and
    the arc length at each vertex."""
    start, segment = path[:-1], path[1:] - path[:-1]
    squared = jnp.sum(segment * segment, -1)
    along = jnp.clip(jnp.sum(-start * segment, -1) / jnp.maximum(squared, 1e-12), 0.0, 1.0)
    nearest = jnp.argmin(jnp.sum((start + along[:, None] * segment) ** 2, -1))
    length = jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.sqrt(squared))])
    return nearest + along[nearest], length[nearest] + along[nearest] * jnp.sqrt(squared[nearest]), length


def log_replay_at(fraction: float) -> Planner:
    """Baseline: the expert's logged drive at ``fraction`` of its pace, from wherever the ego is.

    The plan starts where the ego projects onto the logged path (``log_poses``, the log from the first simulated
    step on) and waypoint k lies ``fraction`` times as far along that path as the expert drove in the k steps after
    passing the same point (waypoint 0 is that point itself, the plan's pose now). So the ego keeps the expert's path
    and its speed profile scaled by ``fraction``, and a
    slower ego, lagging behind the log, still plans from its own position. At 1 and with the ego on the log it plans
    the log's own future, but unlike log replay, which plans by the log's time, it never pulls a lagging ego ahead.
    It prices a speed change alone: what
    driving slower or faster costs a planner that otherwise drives as the log does (the reproduction's Table 3
    reference). Past the log's end the path goes on at the last logged velocity.

    Raises:
        ValueError: ``fraction`` is not positive.
    """
    if not fraction > 0.0:
        raise ValueError(f"log_replay_at: the fraction of the expert's pace must be positive, got {fraction}")

    def one_scene(poses, horizon):
        xy = poses[:, :2]
        direction = jnp.stack([jnp.cos(poses[:, 2]), jnp.sin(poses[:, 2])], -1)
        index, at, length = _project_origin(xy)
        steps = jnp.arange(poses.shape[0], dtype=jnp.float32)
        ahead = jnp.interp(index + jnp.arange(horizon + 1), steps, length) - at
        targets = at + fraction * ahead  # the first is the ego's own place on the path: the tracker steers back to it
        along = jax.vmap(lambda values: jnp.interp(targets, length, values), in_axes=1, out_axes=1)
        heading = along(direction)
        heading = heading / jnp.maximum(jnp.linalg.norm(heading, axis=-1, keepdims=True), 1e-6)
        return jnp.concatenate([along(xy), heading], -1)

    def planner(obs, strategy_id, rng):
        del strategy_id, rng
        horizon = obs["log_future"].shape[1] - 1
        return jax.vmap(lambda poses: one_scene(poses, horizon))(obs["log_poses"])[:, None]

    return planner


def constant_velocity_planner(obs, strategy_id, rng):
    """Baseline: straight ahead at the current speed."""
    del strategy_id, rng
    v = obs["ego_current_state"][:, 4]
    t = jnp.arange(1, obs["log_future"].shape[1]) * tracker.DT
    x = v[:, None] * t[None]
    z = jnp.zeros_like(x)
    return jnp.stack([x, z, z + 1, z], -1)[:, None]


def model_planner(params, config) -> Planner:
    """The diffusion planner (``mdiff_jax.planner.plan``) closed over its parameters and config."""
    from mdiff_jax import planner as planner_lib

    def fn(obs, strategy_id, rng):
        return planner_lib.plan(params, {k: obs[k] for k in INPUT_KEYS}, strategy_id, rng, config=config)

    return fn


# ----------------------------------------------------------------------------------------------------------------
# Rollout.


def _plan_to_world(traj, pose, horizon):
    """Ego plan [F, 4] or [F + 1, 4] (module docstring) in the frame of ``pose`` -> [F + 1, 3] scenario-frame rear-axle
    poses, the pose now first (the ego's own for an F-pose plan)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x = pose[0] + c * traj[:, 0] - s * traj[:, 1]
    y = pose[1] + s * traj[:, 0] + c * traj[:, 1]
    h = geometry.wrap_angle(jnp.arctan2(traj[:, 3], traj[:, 2]) + pose[2])
    poses = jnp.stack([x, y, h], -1)
    if traj.shape[0] == horizon + 1:
        return poses
    if traj.shape[0] != horizon:
        raise ValueError(f"a planner returns {horizon} or {horizon + 1} poses per plan, got {traj.shape[0]}")
    return jnp.concatenate([pose[None], poses], 0)


def _log_future(scn, pose, t_log, length):
    """The expert's logged rear-axle poses at t_log + 1 .. t_log + length in the frame of pose; past the end of the log
    the last logged state is extrapolated at constant velocity."""
    ego = scn["ego_state"]
    want = t_log + 1 + jnp.arange(length)
    idx = jnp.minimum(want, ego.shape[0] - 1)
    rows = ego[idx]
    extra = (want - idx).astype(jnp.float32) * tracker.DT
    xy = observation.to_frame(rows[:, :2] + extra[:, None] * ego[-1, 3:5], pose)
    return jnp.concatenate([xy, geometry.wrap_angle(rows[:, 2] - pose[2])[:, None]], -1)


def _path_in_frame(path, pose):
    """Poses [N, 3] (x, y, heading) in the frame of the rear-axle ``pose``."""
    return jnp.concatenate([observation.to_frame(path[:, :2], pose), geometry.wrap_angle(path[:, 2:] - pose[2])], -1)


def _track(plan, offset, state: bicycle.EgoState, interval):
    padded = jnp.concatenate([plan, jnp.repeat(plan[-1:], interval, 0)], 0)
    window = jax.lax.dynamic_slice_in_dim(padded, offset, plan.shape[0], 0)
    accel, steer_rate = tracker.lqr_command(window, state.pose, state.speed, state.steering)
    return bicycle.step(state, accel, steer_rate)


# Names of the map arrays an episode carries over from its scenario for the metrics.
_MAP_KEYS = ("lane_centerline", "lane_left", "lane_right", "lane_valid", "lane_speed_limit", "lane_has_speed_limit",
             "lane_successors", "lane_is_connector", "intersection_polygon", "intersection_valid")


def _agents_at(scn, paths, istate, t_log, open_loop, reactive):
    """The agents' states [B, A, 5] and validity [B, A] at log step ``t_log``: the log itself, or for CLS-R the IDM
    vehicles where they are alive, pedestrians and statics replayed, and every other agent dropped."""
    log_st = jax.lax.dynamic_index_in_dim(scn["agent_state"], t_log, axis=2, keepdims=False)
    log_ok = jax.lax.dynamic_index_in_dim(scn["agent_valid"], t_log, axis=2, keepdims=False)
    if not reactive:
        return log_st, log_ok
    live = paths.is_idm & istate.alive
    st = jnp.where(live[..., None], jax.vmap(idm.states)(paths, istate), log_st)
    return st, jnp.where(paths.is_idm, live, log_ok & open_loop)


def _initial_history(scn, paths, open_loop, current, time_len, reactive):
    """The agents' logged history [B, A, time_len, 5] up to the first simulated step and its validity; for CLS-R only
    the agents it keeps (IDM vehicles, pedestrians, statics) are valid."""
    hist = jax.lax.dynamic_slice_in_dim(scn["agent_state"], current - time_len + 1, time_len, axis=2)
    hvalid = jax.lax.dynamic_slice_in_dim(scn["agent_valid"], current - time_len + 1, time_len, axis=2)
    if reactive:
        hvalid = hvalid & (paths.is_idm | open_loop)[..., None]
    return hist, hvalid


def _plan_in_world(planner, scn, ego: bicycle.EgoState, hist, hvalid, route_path, t, t_log, *, schedule, rng,
                   current, data_config):
    """Observes the scene from the ego at step ``t`` (log step ``t_log``), calls the planner on the whole batch and
    returns its ego plan as [B, F + 1, 3] scenario-frame rear-axle poses (:func:`_plan_to_world`)."""
    horizon = data_config.future_len
    observe = jax.vmap(functools.partial(observation.observe, data_config=data_config),
                       in_axes=(0, 0, 0, 0, 0, None))
    cur = jax.vmap(observation.ego_current_state)(ego.speed, ego.accel, ego.steering, ego.yaw_rate)
    obs = observe(scn, hist, hvalid, ego.pose, cur, t_log)
    log = jax.vmap(_log_future, in_axes=(0, 0, None, None))
    obs["log_future"] = log(scn, ego.pose, t_log - 1, horizon + 1)
    # Unused by a planner that does not read them, so XLA drops them from the program.
    obs["log_poses"] = log(scn, ego.pose, current - 1, scn["ego_state"].shape[1] - current + 2 * horizon)
    obs["route_path"] = jax.vmap(_path_in_frame)(route_path, ego.pose)
    traj = planner(obs, schedule[t], jax.random.fold_in(rng, t))
    to_world = jax.vmap(functools.partial(_plan_to_world, horizon=horizon))
    return to_world(traj[:, 0], ego.pose)


def _record(ego: bicycle.EgoState, lat, agents, agents_ok) -> dict:
    """One step's metric sample, taken before the update: the ego's pose, speed and accelerations (``lat``: the
    lateral one, known only at the first step), and the agents seen at that step."""
    lon = ego.center_accel_lon()
    return {
        "ego_pose": ego.pose, "ego_speed": ego.speed, "ego_accel_lon": lon, "ego_accel_lat": lat,
        "ego_accel_rear": jnp.hypot(ego.accel, lat), "agent_state": agents, "agent_valid": agents_ok,
    }


def _idm_step(scn, paths, istate, ego: bicycle.EgoState, t_log, open_loop):
    """Advances the IDM agents by one step; they see the ego at this step (before its update), the logged agents of
    the next step and the logged ego."""
    nxt, nxt_ok = _agents_at(scn, paths, istate, t_log + 1, open_loop, True)
    centre = geometry.ego_center(ego.pose)
    ego_size = jnp.array([geometry.EGO_WIDTH, geometry.EGO_LENGTH])
    logged = jax.lax.dynamic_index_in_dim(scn["ego_state"], t_log, axis=1, keepdims=False)
    return jax.vmap(idm.step, in_axes=(0, 0, 0, 0, 0, None, 0, 0, 0, 0))(
        paths, istate, scn["agent_size"], centre, ego.speed, ego_size, nxt, nxt_ok & open_loop,
        geometry.ego_center(logged[:, :3]), jnp.hypot(logged[:, 3], logged[:, 4]))


def _episodes(rec, scn, *, current, num_steps, reactive) -> dict:
    """The scan's time-major records as ``sim.metrics`` episodes: batch first, the agents' time axis after the agent
    axis, with the expert's log, the agents' sizes and types (CLS-R drops the bicycles) and the map."""
    ep = {k: jnp.moveaxis(v, 0, 1) for k, v in rec.items()}  # [B, T, ...]
    ep["agent_state"] = jnp.moveaxis(ep["agent_state"], 1, 2)  # [B, A, T, 5]
    ep["agent_valid"] = jnp.moveaxis(ep["agent_valid"], 1, 2)
    batch = scn["ego_state"].shape[0]
    ep["valid"] = jnp.ones((batch, num_steps), bool)
    ep["expert_pose"] = scn["ego_state"][:, current:current + num_steps + 1, :3]
    ep["agent_size"] = scn["agent_size"]
    kind = scn["agent_type"]
    ep["agent_type"] = jnp.where(reactive & (kind == BICYCLE), -1, kind)
    for k in _MAP_KEYS:
        ep[k] = scn[k]
    return ep


def rollout(planner: Planner, scn: Mapping, schedule: jax.Array, rng: jax.Array, *, data_config, current: int,
            num_steps: int = NUM_STEPS, plan_interval: int = 1, reactive: bool = False) -> dict:
    """Simulates a batch of scenarios (§2, §7) and returns the metric episodes (``sim.metrics`` layout).

    Args:
      planner: see the module docstring.
      scn: batched scenario pytree (:func:`mdiff_jax.sim.scenario.stack`), leading axis B.
      schedule: [num_steps] int32 strategy id per step.
      rng: key (folded with the step index for each planning call).
      data_config: ``config.data`` (observation sizes).
      current: the log index of the first simulated step (``sim_current_index``; static).
      num_steps: T recorded samples (<= log length - current - 1).
      plan_interval: call the planner every this many steps (1 = 10 Hz, 5 = every 0.5 s).
      reactive: CLS-R (IDM vehicles, replayed pedestrians / statics, bicycles dropped) instead of CLS-NR.
    """
    ego0 = bicycle.from_log(scn["ego_state"][:, current - 1:current + 2])
    paths, idm_state = jax.vmap(functools.partial(idm.build_paths, current=current))(scn)
    route_path = jax.vmap(route.route_path)(scn, ego0.pose)
    kind = scn["agent_type"]
    open_loop = (kind == PEDESTRIAN) | (kind == STATIC)
    hist0, hvalid0 = _initial_history(scn, paths, open_loop, current, data_config.time_len, reactive)
    horizon = data_config.future_len
    if horizon <= tracker.HORIZON:
        raise ValueError(f"the LQR needs plans longer than {tracker.HORIZON} steps, got future_len={horizon}")
    plan0 = jnp.repeat(ego0.pose[:, None], horizon + 1, 1)
    log0 = scn["ego_state"][:, current]
    # The first sample is the logged state, with its lateral acceleration; the kinematic bicycle's states after it
    # carry none (as nuPlan's do).
    lat0 = -log0[:, 5] * jnp.sin(log0[:, 2]) + log0[:, 6] * jnp.cos(log0[:, 2])
    plan_at = functools.partial(_plan_in_world, planner, scn, schedule=schedule, rng=rng, current=current,
                                data_config=data_config)

    def body(carry, t):
        ego, istate, hist, hvalid, plan, plan_t = carry
        t_log = current + t
        agents, agents_ok = _agents_at(scn, paths, istate, t_log, open_loop, reactive)
        hist = jnp.concatenate([hist[:, :, 1:], agents[:, :, None]], 2)
        hvalid = jnp.concatenate([hvalid[:, :, 1:], agents_ok[:, :, None]], 2)
        # Between planning steps the plan and its start step stay in the carry.
        plan, plan_t = jax.lax.cond(t % plan_interval == 0,
                                    lambda _: (plan_at(ego, hist, hvalid, route_path, t, t_log), t),
                                    lambda _: (plan, plan_t), None)
        record = _record(ego, jnp.where(t == 0, lat0, 0.0), agents, agents_ok)
        new_ego = jax.vmap(functools.partial(_track, interval=plan_interval), in_axes=(0, None, 0))(
            plan, t - plan_t, ego)
        if reactive:
            istate = _idm_step(scn, paths, istate, ego, t_log, open_loop)
        return (new_ego, istate, hist, hvalid, plan, plan_t), record

    init = (ego0, idm_state, hist0, hvalid0, plan0, jnp.int32(0))
    _, rec = jax.lax.scan(body, init, jnp.arange(num_steps, dtype=jnp.int32))
    return _episodes(rec, scn, current=current, num_steps=num_steps, reactive=reactive)


def make_rollout(planner: Planner, *, data_config, current: int, num_steps: int = NUM_STEPS, plan_interval: int = 1,
                 reactive: bool = False):
    """A jitted ``(scn, schedule, rng) -> episodes`` for one planner and static settings."""
    return jax.jit(functools.partial(rollout, planner, data_config=data_config, current=current, num_steps=num_steps,
                                     plan_interval=plan_interval, reactive=reactive))


def sim_seconds_per_wall_second(planner: Planner, scn: Mapping, *, data_config, current: int,
                                num_steps: int = NUM_STEPS, plan_interval: int = 1, reactive: bool = False,
                                repeats: int = 1) -> dict:
    """Benchmark: simulated seconds per wall-clock second of a jitted batched rollout.

    Returns:
      {"sim_seconds_per_wall_second": per-scenario simulated time / wall time, "scenario_seconds_per_wall_second":
      the same times the batch size, "compile_s", "run_s", "batch"}.
    """
    fn = make_rollout(planner, data_config=data_config, current=current, num_steps=num_steps,
                      plan_interval=plan_interval, reactive=reactive)
    schedule = jnp.zeros(num_steps, jnp.int32)
    rng = jax.random.key(0)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(scn, schedule, rng))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(scn, schedule, rng))
    run_s = (time.perf_counter() - t0) / repeats
    batch = int(np.shape(scn["ego_state"])[0])
    sim_s = num_steps * tracker.DT
    return {"sim_seconds_per_wall_second": sim_s / run_s, "scenario_seconds_per_wall_second": batch * sim_s / run_s,
            "compile_s": compile_s, "run_s": run_s, "batch": batch}
