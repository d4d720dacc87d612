"""Figures of a planner on scenes (program: ``experiments/plot.py``).

* :func:`save_strategies_plot`: one scene with every strategy head's plan overlaid (one colour per head) and the
  expert's logged future, over :func:`mdiff_jax.eval.plot_scene.draw_scene`.
* :func:`save_profiles_plot`: speed and acceleration over the plan horizon for each head against the expert (the
  paper's Fig. 4, two stacked panels), from :func:`strategy_profiles`, which uses the reward module's finite
  differences (:func:`mdiff_jax.rl.rewards.kinematics`, also behind the open-loop Table 1), so a figure, a reward and
  a table column measure the same speed and acceleration.
* :func:`save_tradeoff_plot`: the reward-design trade-off of the paper's Table 3 (or the reproduction's sweep): the
  change of a head's mean speed against its closed-loop score, one line per reward design (or GRPO variant), points
  labelled by GRPO epoch (or step); from the table's numbers, no model.
* :func:`save_rollout_filmstrip` / :func:`save_rollout_gif`: a closed-loop episode (:func:`simulate`,
  :func:`mdiff_jax.sim.rollout.make_rollout` with the model planning every step) as k frames or an animated GIF: the
  simulator's map, agents, the ego box, its driven path and the logged expert path.

Plans come from :func:`mdiff_jax.planner.plan_all_strategies` (one encoding, one shared initial noise for all heads).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.lines import Line2D

from mdiff_jax.config import MODEL_BLOCKS, static_view
from mdiff_jax.data.scene import INPUT_KEYS, SCENE_KEYS
from mdiff_jax.eval import plot_scene
from mdiff_jax.eval.plot_scene import new_figure
from mdiff_jax.model import network
from mdiff_jax.planner import plan_all_strategies
from mdiff_jax.rl import rewards

STRATEGY_COLORS = {"base": "#607d8b", "aggressive": "#d62728", "conservative": "#1f77b4", "comfortable": "#2ca02c"}
_EXTRA_COLORS = ("#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#000080", "#556b2f",
                 "#ff1493")  # ten: the trade-off sweep draws one line per GRPO variant
EXPERT = "expert"
EXPERT_COLOR = "black"
PNG_SUFFIX, GIF_SUFFIX = ".png", ".gif"


def strategy_color(name: str, index: int = 0) -> str:
    """The colour of a head: fixed for the paper's four, else from a spare palette by strategy id."""
    return STRATEGY_COLORS.get(name, _EXTRA_COLORS[index % len(_EXTRA_COLORS)])


# ----------------------------------------------------------------------------------------------------------------
# Inputs.


def load_scene_file(path, config) -> dict:
    """One scene file (validated against ``config.data``) with its ``sim_*`` / ``meta_*`` keys.

    Raises:
        mdiff_jax.data.io.SceneFileError: naming the file (missing, unreadable, or a bad key).
    """
    from mdiff_jax.data.io import load_scene

    return load_scene(path, config.data, extra_prefixes=("sim_", "meta_"))


# One compilation per model config and batch shape (``config`` a :func:`mdiff_jax.config.static_view`).
_plan_all_strategies = jax.jit(plan_all_strategies, static_argnames="config")


def plan_strategies(config, params, scenes: Mapping[str, np.ndarray], seed: int = 0) -> dict[str, np.ndarray]:
    """Every head's ego plan for a batch of scenes: {name: [B, F, 4]} (x, y, cos h, sin h) in metres, ego frame.

    All heads share one encoding and one initial noise (``key(seed)``), so they differ by their head only.
    """
    batch = {k: jnp.asarray(scenes[k]) for k in INPUT_KEYS}
    plans = _plan_all_strategies(params, batch, jax.random.key(seed),
                                 config=static_view(config, *MODEL_BLOCKS))  # [K, B, P, F, 4]
    ego = np.asarray(jax.device_get(plans[:, :, 0]))
    return {name: ego[k] for k, name in enumerate(network.strategy_names(config))}


def expert_plans(scenes: Mapping[str, np.ndarray]) -> np.ndarray:
    """The logged ego futures [B, F, 4] in the plans' (x, y, cos h, sin h) layout."""
    from mdiff_jax.eval.open_loop import expert_trajectory

    return np.asarray(expert_trajectory({"ego_agent_future": jnp.asarray(scenes["ego_agent_future"])}))


# ----------------------------------------------------------------------------------------------------------------
# Strategies on one scene.


def draw_strategies(scene: Mapping[str, np.ndarray], plans: Mapping[str, np.ndarray], ax=None,
                    radius: float | None = None, title: str | None = None):
    """A scene (``plot_scene.draw_scene``) with each head's ego plan [F, 4] overlaid and the expert future.

    Args:
      scene: one scene (no batch axis).
      plans: {head name: [F, 4]} in strategy-id order.
      ax: Axes (a new figure if None).
      radius: view half-width (default: fitted to the expert future, 40-120 m).
      title: default ``"<scene title> | every strategy head"``.
    """
    expert = np.asarray(scene["ego_agent_future"])[:, :2]
    if radius is None:
        radius = float(np.clip(0.75 * np.abs(expert).max(initial=0.0) + 15.0, 40.0, 120.0))
    ax = plot_scene.draw_scene(scene, ax=ax, radius=radius, title=title)
    scene_legend = ax.get_legend()
    if title is None:
        ax.set_title(ax.get_title() + " | every strategy head", fontsize=10)
    handles = []
    line = np.concatenate([np.zeros((1, 2)), expert])
    handles += ax.plot(line[:, 0], line[:, 1], "--", color=EXPERT_COLOR, lw=1.4, zorder=10, label=EXPERT)
    stride = max(1, len(expert) // 8)  # a dot per second at 10 Hz
    for k, (name, plan) in enumerate(plans.items()):
        path = np.concatenate([np.zeros((1, 2)), np.asarray(plan)[:, :2]])
        color = strategy_color(name, k)
        handles += ax.plot(path[:, 0], path[:, 1], "-", color=color, lw=2.0, alpha=0.9, zorder=11, label=name)
        ax.plot(path[stride::stride, 0], path[stride::stride, 1], "o", ms=3.5, color=color, mec="white", mew=0.5,
                zorder=11.5)
    if scene_legend is not None:
        ax.add_artist(scene_legend)
    ax.legend(handles=handles, loc="upper right", fontsize=8, framealpha=0.9, title="plans (dot every 1 s)",
              title_fontsize=7)
    return ax


def save_strategies_plot(scene, plans, path, radius: float | None = None, title: str | None = None) -> None:
    """Draws :func:`draw_strategies` and writes the image (format by suffix)."""
    fig, ax = new_figure(figsize=(11, 7), dpi=110)
    draw_strategies(scene, plans, ax=ax, radius=radius, title=title)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    fig.set_size_inches(11, float(np.clip(9.0 * (y1 - y0) / (x1 - x0) + 1.3, 4.5, 11.0)))
    fig.tight_layout()
    fig.savefig(path)


# ----------------------------------------------------------------------------------------------------------------
# Speed and acceleration profiles (paper Fig. 4).


@functools.lru_cache(maxsize=4)
def _kinematics_fn(settings: rewards.RewardSettings):
    def one(trajectory, ego_current_state):
        kin = rewards.kinematics(trajectory, {"ego_current_state": ego_current_state}, settings)
        return kin["speed"], kin["accel"]

    return jax.jit(jax.vmap(one))


def profiles(trajectories: np.ndarray, scenes: Mapping[str, np.ndarray],
             settings: rewards.RewardSettings = rewards.RewardSettings()) -> dict[str, np.ndarray]:
    """Speed [B, F] and longitudinal acceleration [B, F] of trajectories [B, F, 4] from each scene's current state
    (``rewards.kinematics``: finite differences at ``settings.dt``)."""
    speed, accel = _kinematics_fn(settings)(jnp.asarray(trajectories, jnp.float32),
                                            jnp.asarray(scenes["ego_current_state"], jnp.float32))
    return {"speed": np.asarray(speed), "accel": np.asarray(accel)}


def strategy_profiles(config, params, batches, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Per-scene speed and acceleration of every head and the expert over scene batches.

    Args:
      batches: an iterable of stacked scene batches (raw Diffusion Planner keys with a leading axis).
      seed: the planning noise of batch i is ``seed + i``.

    Returns:
      {name: {"speed": [N, F], "accel": [N, F]}} for the heads in strategy-id order, then ``"expert"``.
    """
    out: dict[str, dict[str, list]] = {}
    for i, batch in enumerate(batches):
        trajectories = dict(plan_strategies(config, params, batch, seed=seed + i))
        trajectories[EXPERT] = expert_plans(batch)
        for name, trajectory in trajectories.items():
            for key, value in profiles(trajectory, batch).items():
                out.setdefault(name, {}).setdefault(key, []).append(value)
    return {name: {k: np.concatenate(v) for k, v in d.items()} for name, d in out.items()}


def save_profiles_plot(result: Mapping[str, Mapping[str, np.ndarray]], path, dt: float = 0.1,
                       title: str | None = None) -> None:
    """Two stacked panels, speed and acceleration against time over the horizon, one line per head (mean over
    scenes, a band of +-1 std when there are several) and the expert dashed in black.

    Args:
      result: :func:`strategy_profiles` output.
      path: the image file.
      dt: waypoint spacing (s).
      title: default ``"Speed and acceleration profiles (N scenes)"``.
    """
    fig, (ax_v, ax_a) = new_figure(2, 1, figsize=(8, 6.5), dpi=110, sharex=True)
    count = next(iter(result.values()))["speed"].shape[0]
    for k, (name, d) in enumerate(result.items()):
        expert = name == EXPERT
        color = EXPERT_COLOR if expert else strategy_color(name, k)
        for ax, key in ((ax_v, "speed"), (ax_a, "accel")):
            values = np.asarray(d[key])
            t = dt * np.arange(1, values.shape[1] + 1)
            mean = values.mean(axis=0)
            ax.plot(t, mean, "--" if expert else "-", color=color, lw=1.8 if expert else 1.6, label=name,
                    zorder=3 if expert else 2)
            if values.shape[0] > 1:
                std = values.std(axis=0)
                ax.fill_between(t, mean - std, mean + std, color=color, alpha=0.08 if expert else 0.12, lw=0)
    ax_a.axhline(0.0, color="#9e9e9e", lw=0.6)
    ax_v.set_ylabel("speed (m/s)")
    ax_a.set_ylabel("acceleration (m/s$^2$)")
    ax_a.set_xlabel("time into the plan (s)")
    for ax in (ax_v, ax_a):
        ax.grid(True, lw=0.3, alpha=0.5)
    ax_v.legend(loc="best", fontsize=8, framealpha=0.9, ncol=min(len(result), 5))
    scenes = f"{count} scene{'s' if count != 1 else ''}"
    suffix = ", mean +- 1 std" if count > 1 else ""
    ax_v.set_title(title or f"Speed and acceleration profiles ({scenes}{suffix})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


# ----------------------------------------------------------------------------------------------------------------
# The reward-design trade-off (paper Table 3).

DESIGN_COLORS = {"explicit": "#d62728", "implicit": "#1f77b4"}


def save_tradeoff_plot(curves: Mapping[str, Mapping[str, Mapping[str, float]]], path,
                       title: str | None = None, legend: str = "reward design (points: epoch)") -> None:
    """Behaviour shift (mean speed minus the first point's, m/s) against the closed-loop score, one line per reward
    design (or sweep variant), each point labelled with its GRPO epoch (or step).

    Args:
      curves: ``{design: {"<epoch>": {"avg_speed", "score"}}}`` (``results.json``'s ``table3``), or its
        ``tradeoff``: ``{variant: {"<steps>": ...}}``.
      path: the image file.
      title: default ``"Reward design trade-off"``.
      legend: the legend's title.
    """
    fig, ax = new_figure(figsize=(7, 5), dpi=110)
    for k, (design, points) in enumerate(curves.items()):
        epochs = sorted(points, key=int)
        shift = np.array([points[e]["avg_speed"] - points[epochs[0]]["avg_speed"] for e in epochs])
        score = np.array([points[e]["score"] for e in epochs])
        color = DESIGN_COLORS.get(design, _EXTRA_COLORS[k % len(_EXTRA_COLORS)])
        ax.plot(shift, score, "-o", color=color, lw=1.6, ms=5, label=design)
        for e, x, y in zip(epochs, shift, score):
            ax.annotate(f"{e}", (x, y), textcoords="offset points", xytext=(4, 4 - 12 * (k % 3)), fontsize=8,
                        color=color)  # one label row per design: coinciding points stay readable
    ax.axvline(0.0, color="#9e9e9e", lw=0.6)
    ax.set_xlabel("behaviour shift: mean speed - the first point's (m/s)")
    ax.set_ylabel("closed-loop score")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(title=legend, fontsize=8, title_fontsize=8)
    ax.set_title(title or "Reward design trade-off", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


# ----------------------------------------------------------------------------------------------------------------
# Closed-loop rollouts.


def simulate(config, params, scene: Mapping[str, np.ndarray], strategy: str | None = None, num_steps: int = 149,
             seed: int = 0, reactive: bool = False, plan_interval: int = 1) -> dict:
    """One closed-loop episode of the model under one head (the ``experiments.evaluate --mode=closed_loop`` loop).

    Args:
      scene: one scene with its ``sim_*`` keys.
      strategy: head name (default: the first head).
      num_steps: simulated 0.1 s steps (at most the log's length after the current step, minus one).

    Returns:
      The episode (``mdiff_jax.sim.metrics`` layout) without the batch axis, numpy.

    Raises:
      mdiff_jax.sim.scenario.ScenarioError: a missing ``sim_*`` key (named). ValueError: unknown head or too many steps.
    """
    from mdiff_jax.sim import rollout, scenario

    scn = scenario.from_scene(scene)
    strategy_id = network.strategy_index(config, strategy or network.strategy_names(config)[0])
    current = int(scn["current_index"])
    most = int(scn["ego_state"].shape[0]) - current - 1
    if not 1 <= num_steps <= most:
        raise ValueError(f"num_steps must be in 1..{most} (the scene's log after the current step), got {num_steps}")
    fn = rollout.make_rollout(rollout.model_planner(params, config), data_config=config.data, current=current,
                              num_steps=num_steps, plan_interval=plan_interval, reactive=reactive)
    episode = fn(scenario.stack([scn]), jnp.full((num_steps,), strategy_id, jnp.int32), jax.random.key(seed))
    return {k: np.asarray(v)[0] for k, v in jax.device_get(episode).items()}


def frame_steps(num_steps: int, frames: int) -> list[int]:
    """``frames`` steps spread evenly over 0 .. num_steps - 1, first and last included."""
    return sorted({int(round(x)) for x in np.linspace(0, num_steps - 1, max(1, min(frames, num_steps)))})


def draw_rollout_frame(scene: Mapping[str, np.ndarray], episode: Mapping[str, np.ndarray], step: int, ax,
                       radius: float = 35.0, title: str | None = None) -> None:
    """One step of an episode in the scenario frame, centred on the ego: map, agents, the driven path so far
    (solid), the logged expert path (dashed), and the ego box."""
    plot_scene.draw_sim_map(scene, ax)
    pose = episode["ego_pose"]
    if "sim_ego_state" in scene:  # the whole logged future, not only the simulated span
        expert = np.asarray(scene["sim_ego_state"])[int(scene["sim_current_index"]):, :2]
    else:
        expert = episode["expert_pose"]
    ax.plot(expert[:, 0], expert[:, 1], "--", color=EXPERT_COLOR, lw=1.0, alpha=0.6, zorder=6)
    ax.plot(pose[: step + 1, 0], pose[: step + 1, 1], "-", color=plot_scene.EGO_COLOR, lw=2.0, zorder=7)
    plot_scene.draw_sim_agents(ax, episode["agent_state"][:, step], episode["agent_valid"][:, step],
                               episode["agent_size"], episode["agent_type"])
    width, length = scene.get("sim_ego_size", (plot_scene.EGO_WIDTH, plot_scene.EGO_LENGTH))
    offset = float(scene.get("sim_ego_rear_axle_to_center", plot_scene.EGO_REAR_AXLE_TO_CENTER))
    x, y, heading = (float(v) for v in pose[step])
    plot_scene.draw_ego(ax, x, y, heading, width, length, offset)
    cx, cy = x + offset * np.cos(heading), y + offset * np.sin(heading)
    ax.set_xlim(cx - radius, cx + radius)
    ax.set_ylim(cy - radius, cy + radius)
    ax.set_aspect("equal")
    ax.set_facecolor("#fafafa")
    ax.tick_params(labelsize=6)
    ax.grid(True, lw=0.3, alpha=0.5)
    speed = float(episode["ego_speed"][step])
    ax.set_title(title if title is not None else f"t = {0.1 * step:.1f} s, {speed:.1f} m/s", fontsize=8)


def _rollout_legend(fig, ncol: int | None = None) -> None:
    handles = plot_scene.legend_handles(("vehicle", "pedestrian", "bicycle", "ego", "route lanes"))
    handles += [Line2D([], [], color=plot_scene.EGO_COLOR, lw=2, label="driven path"),
                Line2D([], [], color=EXPERT_COLOR, lw=1, ls="--", label="expert (log)")]
    fig.legend(handles=handles, loc="lower center", ncol=ncol or len(handles), fontsize=7, framealpha=0.9)


def save_rollout_filmstrip(scene, episode, path, frames: int = 6, radius: float = 35.0, title: str = "") -> None:
    """``frames`` panels (two rows beyond four) of :func:`draw_rollout_frame` at evenly spread steps."""
    steps = frame_steps(len(episode["ego_pose"]), frames)
    cols = len(steps) if len(steps) <= 4 else int(np.ceil(len(steps) / 2))
    rows = int(np.ceil(len(steps) / cols))
    fig, axes = new_figure(rows, cols, figsize=(3.2 * cols, 3.5 * rows + 0.9), dpi=110, squeeze=False)
    for ax, step in zip(axes.flat, steps):
        draw_rollout_frame(scene, episode, step, ax, radius=radius)
    for ax in list(axes.flat)[len(steps):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    _rollout_legend(fig)
    fig.tight_layout(rect=(0, 0.06, 1, 0.97))
    fig.savefig(path)


def _episode_map(episode: Mapping[str, np.ndarray]) -> dict:
    """The ``sim_*`` map keys :func:`draw_rollout_frame` draws, from an episode's lane and junction tables."""
    return {"sim_" + k: v for k, v in episode.items() if k.startswith("lane_") or k.startswith("intersection_")}


def save_worst_rollouts(worst: Mapping[str, list], names, per_scenario_gates: Mapping[str, Mapping], path,
                        radius: float = 30.0) -> None:
    """Each planner's lowest-scoring rollouts, one row per planner: the frame of the first at-fault collision or
    off-road corner (:func:`mdiff_jax.eval.failures.failure_step`), the driven path and the logged one.

    Args:
      worst: ``{planner: [(score, scenario index, episode)]}`` (``closed_loop_eval.evaluate_closed_loop``'s).
      names: the scenarios' names; per_scenario_gates: the result's ``per_scenario_gates``.
    """
    from mdiff_jax.eval import failures

    rows = [(name, entries) for name, entries in worst.items() if entries]
    cols = max((len(entries) for _, entries in rows), default=1)
    fig, axes = new_figure(max(len(rows), 1), cols, figsize=(3.3 * cols, 3.5 * max(len(rows), 1) + 0.6), dpi=100,
                             squeeze=False)
    for r, (name, entries) in enumerate(rows):
        for c, (score, index, episode) in enumerate(entries):
            gates = failures.failing_gates(per_scenario_gates[name], index) or ["no gate"]
            step = failures.failure_step(episode)
            title = f"{name}: {names[index]}\n{100 * score:.0f}, {', '.join(gates)}, t = {0.1 * step:.1f} s"
            draw_rollout_frame(_episode_map(episode), episode, step, axes[r, c], radius=radius, title=title)
        for c in range(len(entries), cols):
            axes[r, c].axis("off")
    _rollout_legend(fig, ncol=4)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path)


def gif_writer_available() -> bool:
    """Whether matplotlib can write GIFs here (its Pillow writer)."""
    from matplotlib import animation

    return animation.writers.is_available("pillow")


def _no_gif_writer(path) -> RuntimeError:
    return RuntimeError(f"writing {path} needs Pillow (matplotlib's GIF writer), which is not installed: "
                        "`pip install pillow`, or write a PNG filmstrip instead (--out=FILE.png)")


def save_rollout_gif(scene, episode, path, stride: int = 2, radius: float = 35.0, title: str = "") -> None:
    """An animated GIF of the episode, one frame every ``stride`` steps (played at real time).

    Raises:
      RuntimeError: Pillow (matplotlib's GIF writer) is not installed; the message suggests a PNG filmstrip.
    """
    from matplotlib import animation

    if not gif_writer_available():
        raise _no_gif_writer(path)
    steps = list(range(0, len(episode["ego_pose"]), max(1, stride)))
    fig, ax = new_figure(figsize=(6, 6.4), dpi=80)

    def draw(step):
        ax.clear()
        draw_rollout_frame(scene, episode, step, ax, radius=radius,
                           title=f"{title}\nt = {0.1 * step:.1f} s, {float(episode['ego_speed'][step]):.1f} m/s")
        return []

    _rollout_legend(fig, ncol=4)
    fig.subplots_adjust(left=0.1, right=0.97, top=0.9, bottom=0.14)
    movie = animation.FuncAnimation(fig, draw, frames=steps, blit=False)
    movie.save(path, writer=animation.PillowWriter(fps=max(1, round(10 / max(1, stride)))))


# ----------------------------------------------------------------------------------------------------------------
# The program's entry point.

KINDS = ("strategies", "profiles", "rollout")


def _one(scene: Mapping[str, np.ndarray]) -> dict:
    """A batch of one scene (the Diffusion Planner keys)."""
    return {k: np.asarray(scene[k])[None] for k in SCENE_KEYS}


def check_figure_request(kind: str, out, file: str | None = None, data: str | None = None) -> Path:
    """Checks a figure request before any model is loaded or work is done; returns ``out`` as a Path.

    Raises:
      ValueError: bad arguments (named). mdiff_jax.data.io.SceneFileError: a missing scene file (named).
      RuntimeError: a GIF asked for where no GIF writer is installed.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown figure kind {kind!r}; choose one of {KINDS}")
    out = Path(out)
    if kind == "rollout" and out.suffix.lower() not in (PNG_SUFFIX, GIF_SUFFIX):
        raise ValueError(f"a rollout is written as .png (filmstrip) or .gif (animation), got {out}")
    if kind == "profiles" and (file is None) == (data is None):
        raise ValueError("profiles need exactly one of --file (one scene) and --data (a folder, with --num)")
    if kind != "profiles" and file is None:
        raise ValueError(f"--kind={kind} needs --file=SCENE.npz")
    if kind == "rollout" and out.suffix.lower() == GIF_SUFFIX and not gif_writer_available():
        raise _no_gif_writer(out)
    if file is not None and not Path(file).is_file():
        from mdiff_jax.data.io import SceneFileError

        raise SceneFileError(file, "no such scene file")
    return out


def make_figure(kind: str, out, config, params, *, model_name: str, file: str | None = None,
                data: str | None = None, num: int | None = None, strategy: str | None = None, num_steps: int = 149,
                frames: int = 6, gif_stride: int = 2, reactive: bool = False, plan_interval: int = 1,
                seed: int = 0, batch_size: int = 16, radius: float | None = None) -> Path:
    """Writes one figure of a model (``experiments/plot.py``); returns its path.

    Args:
      kind: 'strategies' (one scene, every head's plan), 'profiles' (speed / acceleration of every head and the
        expert, one scene or the mean over ``num`` scenes of ``data``), 'rollout' (closed loop under ``strategy``:
        a PNG filmstrip of ``frames`` frames, or a GIF when ``out`` ends in .gif).
      out: the image file (its folder is created).
      config, params: the model (``mdiff_jax.training.run_dir.load_model``); model_name: its name in titles.
      file: the scene file (strategies, rollout; profiles unless ``data``).
      data, num: a folder of scene files and how many to average (profiles).
      strategy, num_steps, frames, gif_stride, reactive, plan_interval: the rollout (head, 0.1 s steps, filmstrip
        frames, GIF frame stride, IDM agents, planner call interval).
      seed: planning noise. batch_size: scenes per planning call (profiles). radius: view half-width (strategies).

    Raises:
      As :func:`check_figure_request`; mdiff_jax.data.io.SceneFileError also for a bad scene file.
    """
    from mdiff_jax.data.loader import SceneDataset, read_batch

    out = check_figure_request(kind, out, file, data)
    out.parent.mkdir(parents=True, exist_ok=True)
    scene = load_scene_file(file, config) if file is not None else None

    if kind == "strategies":
        plans = {name: p[0] for name, p in plan_strategies(config, params, _one(scene), seed=seed).items()}
        save_strategies_plot(scene, plans, out, radius=radius)
    elif kind == "profiles":
        if scene is not None:
            batches, label = [_one(scene)], Path(file).name
        else:
            dataset = SceneDataset(data, config.data)
            count = len(dataset) if num is None else min(num, len(dataset))
            if count == 0:
                raise ValueError(f"no scene files in {data}")
            batches = (read_batch(dataset, range(s, min(s + batch_size, count))) for s in range(0, count, batch_size))
            label = f"{count} scenes of {data}"
        result = strategy_profiles(config, params, batches, seed=seed)
        save_profiles_plot(result, out, title=f"Speed and acceleration over the plan: {label} ({model_name})")
    else:
        name = strategy or network.strategy_names(config)[0]
        episode = simulate(config, params, scene, name, num_steps=num_steps, seed=seed, reactive=reactive,
                           plan_interval=plan_interval)
        agents = "reactive" if reactive else "log-replay"
        title = f"{Path(file).name}: closed loop, head '{name}' ({model_name}, {agents} agents)"
        if out.suffix.lower() == GIF_SUFFIX:
            save_rollout_gif(scene, episode, out, stride=gif_stride, title=title)
        else:
            save_rollout_filmstrip(scene, episode, out, frames=frames, title=title)
    return out
