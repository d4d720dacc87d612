"""Open-loop evaluation: plans on held-out scenes compared with the expert's logged future."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mdiff_jax.data.loader import SceneDataset, read_batch
from mdiff_jax.model.network import strategy_names
from mdiff_jax.planner import plan, plan_all_strategies
from mdiff_jax.rl import rewards


def constant_velocity_plan(ego_current_state: jax.Array, future_len: int, dt: float = 0.1) -> jax.Array:
    """The constant-velocity baseline: [B, future_len, 2] positions v * k * dt from the current (vx, vy)."""
    steps = dt * jnp.arange(1, future_len + 1, dtype=jnp.float32)
    return ego_current_state[:, None, 4:6] * steps[None, :, None]


def displacement_errors(predicted_xy: jax.Array, expert_xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-scene (ADE, FDE): mean and final Euclidean distance over the horizon, [B] each."""
    distance = jnp.linalg.norm(predicted_xy - expert_xy, axis=-1)
    return distance.mean(axis=-1), distance[:, -1]


def ego_ade(config, params, dataset: SceneDataset, batch_size: int = 16, seed: int = 0,
            strategy_id: int = 0) -> dict[str, float]:
    """Ego ADE (metres) of the model's plan and of the constant-velocity baseline over ``dataset``
    (:func:`paired_ade_summary` of the per-scene values).

    Scenes are taken in file order; a final partial batch is evaluated too. The initial noise of batch ``i`` is
    ``fold_in(key(seed), i)``, so the figure is reproducible.
    """
    planner = jax.jit(functools.partial(plan, config=config))
    model_ade, cv_ade = [], []
    for start in range(0, len(dataset), batch_size):
        batch = read_batch(dataset, range(start, min(start + batch_size, len(dataset))))
        trajectories = planner(params, batch, jnp.int32(strategy_id),
                               jax.random.fold_in(jax.random.key(seed), start // batch_size))
        expert = jnp.asarray(batch["ego_agent_future"][..., :2])
        model_ade.append(np.asarray(displacement_errors(trajectories[:, 0, :, :2], expert)[0]))
        cv = constant_velocity_plan(jnp.asarray(batch["ego_current_state"]), config.data.future_len)
        cv_ade.append(np.asarray(displacement_errors(cv, expert)[0]))
    return paired_ade_summary(np.concatenate(model_ade), np.concatenate(cv_ade))


def paired_ade_summary(model_ade: np.ndarray, cv_ade: np.ndarray) -> dict[str, float]:
    """Means, medians and the paired comparison of per-scene ADEs of the model and the constant-velocity baseline.

    The per-scene errors are heavy-tailed (a few plans tens of metres off dominate a mean over 100 scenes), so the
    mean alone says little about which planner is better: ``difference_stderr`` is the standard error of the mean
    of the per-scene differences (model - baseline; a difference within about two of them is noise) and
    ``model_better_pct`` the share of scenes where the model's ADE is the lower.

    Returns:
        ``{"model", "constant_velocity", "model_median", "constant_velocity_median", "difference_stderr",
        "model_better_pct", "num_scenes"}``.
    """
    model_ade, cv_ade = np.asarray(model_ade, np.float64), np.asarray(cv_ade, np.float64)
    if model_ade.shape != cv_ade.shape or model_ade.ndim != 1 or not len(model_ade):
        raise ValueError(f"per-scene ADEs must be two equal non-empty vectors, got {model_ade.shape} and "
                         f"{cv_ade.shape}")
    difference = model_ade - cv_ade
    stderr = float(difference.std(ddof=1) / np.sqrt(len(difference))) if len(difference) > 1 else float("nan")
    return {"model": float(model_ade.mean()), "constant_velocity": float(cv_ade.mean()),
            "model_median": float(np.median(model_ade)), "constant_velocity_median": float(np.median(cv_ade)),
            "difference_stderr": stderr, "model_better_pct": float(100.0 * np.mean(difference < 0)),
            "num_scenes": len(model_ade)}


# Paper Table 1 columns (speed bins: low 0-10, mid 10-20, high > 20 m/s), plus accuracy and safety of the plan.
# ``start_offset`` (m, not in the paper): how far the first waypoint lies from the current state carried one step at
# its velocity. The finite-difference acceleration and jerk start from the current state, so an offset of d metres
# along the heading puts d / dt^2 into the first acceleration and d / dt^3 into the first jerks (a sideways one
# much less: it barely changes the first step's length). It shows how much of those columns is the junction
# between the current state and the plan rather than the plan's own motion. ``plan_jerk`` (m/s^3, not in the paper)
# is the jerk column without that junction: the mean |jerk| over the values that read only planned waypoints.
TABLE1_COLUMNS = ("velocity", "acceleration", "jerk", "low_speed_pct", "mid_speed_pct", "high_speed_pct", "ade", "fde",
                  "collision_rate", "offroad_rate", "start_offset", "plan_jerk")
# jerk[k] (k >= 1) reads the positions p_{k-1} .. p_{k+2}, where p_0 is the current position and p_1 the first
# waypoint; jerk[0] reads the current velocity and p_0 .. p_2. So jerk[0] and jerk[1] are the junction, and jerk[2:]
# reads planned waypoints only.
JUNCTION_JERKS = 2


def expert_trajectory(scene) -> jax.Array:
    """The logged ego future as (x, y, cos h, sin h): [B, F, 4]."""
    future = jnp.asarray(scene["ego_agent_future"])
    return jnp.concatenate([future[..., :2], jnp.cos(future[..., 2:]), jnp.sin(future[..., 2:])], axis=-1)


def trajectory_statistics(trajectory: jax.Array, expert: jax.Array, scene,
                          settings: rewards.RewardSettings = rewards.RewardSettings()) -> dict[str, jax.Array]:
    """Table 1 statistics of one ego trajectory [F, 4] against the expert [F, 4] in one (unbatched) raw scene.

    Motion terms are per-trajectory means of the finite-difference speed, |acceleration| and |jerk| from the
    current state (the reward module's kinematics, so rewards and tables measure the same thing); the speed shares
    count waypoints; collision and off-road are 0/1 per trajectory (any step); ``start_offset`` is the distance of
    the first waypoint from ``(x, y) + (vx, vy) * dt`` of ``ego_current_state``; ``plan_jerk`` is the jerk mean
    without the :data:`JUNCTION_JERKS` values that read the current state.
    """
    kin = rewards.kinematics(trajectory, scene, settings)
    ego = jnp.asarray(scene["ego_current_state"], trajectory.dtype)
    speed = kin["speed"]
    ade, fde = displacement_errors(trajectory[None, :, :2], expert[None, :, :2])
    return {
        "velocity": jnp.mean(speed),
        "acceleration": jnp.mean(jnp.abs(kin["accel"])),
        "jerk": jnp.mean(jnp.abs(kin["jerk"])),
        "low_speed_pct": 100.0 * jnp.mean(speed <= 10.0),
        "mid_speed_pct": 100.0 * jnp.mean((speed > 10.0) & (speed <= 20.0)),
        "high_speed_pct": 100.0 * jnp.mean(speed > 20.0),
        "ade": ade[0],
        "fde": fde[0],
        "collision_rate": 100.0 * rewards.collision(trajectory, scene, settings).value,
        "offroad_rate": 100.0 * (rewards.off_road(trajectory, scene, settings).value > 0),
        "start_offset": jnp.linalg.norm(trajectory[0, :2] - (ego[:2] + settings.dt * ego[4:6])),
        "plan_jerk": jnp.mean(jnp.abs(kin["jerk"][JUNCTION_JERKS:])),
    }


def evaluate_open_loop(config, params, dataset: SceneDataset, num: int | None = None, batch_size: int = 16,
                       seed: int = 0) -> dict:
    """Paper Table 1 on ``dataset``: every strategy head's plan and the expert's logged future, averaged over scenes.

    All heads plan from one encoding and one shared initial noise per batch (``plan_all_strategies``); rates and
    speed shares are percentages. Returns ``{"num_scenes", "strategies": {name: {column: value}}, "expert": {...}}``.
    """
    names = strategy_names(config)
    num = len(dataset) if num is None else min(num, len(dataset))
    all_heads = jax.jit(functools.partial(plan_all_strategies, config=config))
    stats = jax.jit(jax.vmap(trajectory_statistics))
    totals = {name: {c: 0.0 for c in TABLE1_COLUMNS} for name in names + ("expert",)}
    for start in range(0, num, batch_size):
        batch = read_batch(dataset, range(start, min(start + batch_size, num)))
        scene = {k: jnp.asarray(v) for k, v in batch.items()}
        expert = expert_trajectory(scene)
        plans = all_heads(params, scene, jax.random.fold_in(jax.random.key(seed), start // batch_size))
        for name, trajectory in zip(names + ("expert",), list(plans[:, :, 0]) + [expert]):
            for column, values in stats(trajectory, expert, scene).items():
                totals[name][column] += float(jnp.sum(values))
    averaged = {name: {c: v / num for c, v in columns.items()} for name, columns in totals.items()}
    return {"num_scenes": num, "strategies": {n: averaged[n] for n in names}, "expert": averaged["expert"]}


def table1_markdown(result: dict) -> str:
    """The open-loop result as a Markdown table like the paper's Table 1 (plus accuracy and safety columns)."""
    rows = dict(result["strategies"], expert=result["expert"])
    lines = [f"Open loop, {result['num_scenes']} scenes; m/s, m/s^2, m/s^3, %, m", "",
             "| head | " + " | ".join(TABLE1_COLUMNS) + " |", "|---|" + "---|" * len(TABLE1_COLUMNS)]
    lines += [f"| {name} | " + " | ".join(f"{row[c]:.2f}" for c in TABLE1_COLUMNS) + " |" for name, row in rows.items()]
    return "\n".join(lines) + "\n"
