"""Closed-loop evaluation of every strategy head and the baselines on a scenario set (the paper's Table 2).

Each planner drives every scenario (:func:`mdiff_jax.sim.rollout.make_rollout`: log-replay or IDM agents) and each
episode is scored with the nuPlan metrics (:mod:`mdiff_jax.sim.metrics`). :func:`evaluate_closed_loop` returns
one row per head plus the ``log_replay`` and ``constant_velocity`` baselines; :func:`markdown_table` renders it.
Each batch of scenarios is sharded over the local devices (:func:`scenario_sharding`): the episodes are
independent, so every device rolls out its share. Used by ``experiments.evaluate --mode=closed_loop`` and
``experiments.reproduce``.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mdiff_jax.config import MODEL_BLOCKS, static_view
from mdiff_jax.eval import failures
from mdiff_jax.sim import metrics, pdm, rollout, scenario

COLUMNS = ("score", "no_collision", "drivable", "direction", "progress", "ttc", "speed_limit", "comfort", "mean_speed")
BASELINES = (("log_replay", rollout.log_replay_planner), ("constant_velocity", rollout.constant_velocity_planner),
             ("pdm_closed", pdm.pdm_closed_planner))
LOG_REPLAY_FAILURE = 0.8  # log-replay scenarios scoring below this are listed with the metric that failed


def load_scenarios(source, num: int | None = None) -> tuple[list[dict], list[str]]:
    """The scenario pytrees of the first ``num`` scene files of ``source`` and their paths: a directory (its npz
    files, sorted) or a sequence of files (in that order).

    Raises:
        FileNotFoundError: no scene files. mdiff_jax.sim.scenario.ScenarioError: a file without the sim_ keys.
    """
    if isinstance(source, (str, Path)):
        raw, paths = scenario.load_dir(source, num)
    else:
        paths = [str(p) for p in list(source)[:num]]
        if not paths:
            raise FileNotFoundError("no scene files to evaluate")
        raw = scenario.load_files(paths)
    return [scenario.from_scene(s) for s in raw], paths


def available_steps(scenarios) -> int:
    """The simulated steps every scenario's log holds after its current step (the most a rollout can take)."""
    return min(s["ego_state"].shape[0] - int(s["current_index"]) - 1 for s in scenarios)


def resolve_num_steps(scenarios, steps: int | None = None) -> int:
    """``steps``, or by default a 15 s rollout (149 steps) or the logs' length if shorter.

    Raises:
        ValueError: ``steps`` exceeds what the scenarios' logs hold.
    """
    available = available_steps(scenarios)
    num_steps = min(rollout.NUM_STEPS, available) if steps is None else int(steps)
    if num_steps > available:
        raise ValueError(f"steps={num_steps}, but the scenes' sim_ logs hold {available} steps after the current one")
    return num_steps


@functools.partial(jax.jit, static_argnames=("config", "current", "num_steps", "plan_interval", "reactive"))
def _jitted_model_rollout(params, scn, schedule, rng, *, config, current: int, num_steps: int, plan_interval: int,
                          reactive: bool):
    return rollout.rollout(rollout.model_planner(params, config), scn, schedule, rng, data_config=config.data,
                           current=current, num_steps=num_steps, plan_interval=plan_interval, reactive=reactive)


def model_rollout(config, *, current: int, num_steps: int, plan_interval: int, reactive: bool):
    """The model's jitted rollout ``fn(params, scn, schedule, rng) -> episodes``.

    The parameters are an argument (not constants of the program), so one compilation serves every head (the
    strategy id is traced) and every parameter tree of ``config``'s model; jit keys it on the config's model,
    data and diffusion blocks and the settings.
    """
    return functools.partial(_jitted_model_rollout, config=static_view(config, *MODEL_BLOCKS),
                             current=current, num_steps=num_steps, plan_interval=plan_interval, reactive=reactive)


EPISODE_FIGURE_KEYS = ("ego_pose", "ego_speed", "ego_accel_lon", "ego_accel_lat", "ego_accel_rear", "valid",
                       "agent_state", "agent_valid", "agent_size", "agent_type", "expert_pose")


def _keep_worst(worst: list, ep, scores, start: int, count: int, keep: int) -> list:
    """``worst`` [(score, scenario index, episode)] updated with a batch's ``count`` scenarios, the ``keep`` lowest."""
    host = None
    for i in np.argsort(scores[:count], kind="stable")[:keep]:
        if len(worst) < keep or scores[i] < worst[-1][0]:
            host = host if host is not None else {k: np.asarray(ep[k]) for k in EPISODE_FIGURE_KEYS + tuple(
                k for k in ep if k.startswith("lane_") or k.startswith("intersection_"))}
            worst.append((float(scores[i]), start + int(i), {k: v[i] for k, v in host.items()}))
            worst.sort(key=lambda w: (w[0], w[1]))
            del worst[keep:]
    return worst


def _local_devices(devices=None) -> list:
    """``devices``, or every local device: what closed-loop batches are spread over."""
    return list(jax.local_devices() if devices is None else devices)


def _mesh(devices: list) -> Mesh:
    return Mesh(np.array(devices), ("data",))


def scenario_sharding(batch: int, devices=None) -> NamedSharding | None:
    """A batch of ``batch`` scenarios split over ``devices`` (default: the local devices) on its leading axis, or
    None where one device runs it whole: a single device, or a batch that does not divide evenly (padding it would
    change the shapes, and with them the planner's noise)."""
    devices = _local_devices(devices)
    if len(devices) > 1 and batch % len(devices):
        _warn_one_device(batch, len(devices))
    if len(devices) == 1 or batch % len(devices):
        return None
    return NamedSharding(_mesh(devices), PartitionSpec("data"))


@functools.lru_cache(maxsize=None)
def _warn_one_device(batch: int, num_devices: int) -> None:
    """Says once per shape that a batch runs on one device (pre-training and GRPO refuse such a batch instead)."""
    logging.warning("closed loop: a batch of %d scenarios does not divide over %d devices; it runs on one device "
                    "(choose a batch size that is a multiple of %d to use them all)", batch, num_devices, num_devices)


def evaluate_planner(planner, scenarios, *, data_config, strategy_id=0, reactive=False, num_steps=rollout.NUM_STEPS,
                     plan_interval=1, batch=16, seed=0, rollout_fn=None, keep_worst: int = 0, devices=None):
    """Rolls ``planner`` out on every scenario (in batches, the last one padded) and scores it.

    ``rollout_fn``: the planner's jitted rollout for these settings (``rollout.make_rollout``), to score several
    heads with one compilation (the strategy id is traced); built here when None. ``devices``: what each batch is
    sharded over (:func:`scenario_sharding`; default every local device).

    Returns:
      (summary over scenarios, per-scenario metric arrays), and with ``keep_worst`` > 0 a third item: the episodes of
      the ``keep_worst`` lowest-scoring scenarios, ``[(score, scenario index, episode)]`` lowest first.
    """
    current = int(scenarios[0]["current_index"])
    fn = rollout_fn or rollout.make_rollout(planner, data_config=data_config, current=current, num_steps=num_steps,
                                            plan_interval=plan_interval, reactive=reactive)
    schedule = jnp.full((num_steps,), strategy_id, jnp.int32)
    per, worst = [], []
    for start in range(0, len(scenarios), batch):
        chunk = scenarios[start:start + batch]
        n = len(chunk)
        chunk = chunk + [chunk[-1]] * (batch - n) if len(scenarios) > batch else chunk
        stacked = scenario.stack(chunk)
        sharding = scenario_sharding(len(chunk), devices)
        ep = fn(stacked if sharding is None else jax.device_put(stacked, sharding), schedule,
                jax.random.key(seed + start))
        res = jax.device_get(metrics.score_batch(ep))
        per.append({k: np.asarray(v)[:n] for k, v in res.items()})
        if keep_worst:
            worst = _keep_worst(worst, ep, per[-1]["score"], start, n, keep_worst)
    per_scenario = {k: np.concatenate([p[k] for p in per]) for k in per[0]}
    if keep_worst:
        return metrics.summarize(per_scenario), per_scenario, worst
    return metrics.summarize(per_scenario), per_scenario


def log_replay_at_name(fraction: float) -> str:
    """The key of :func:`mdiff_jax.sim.rollout.log_replay_at`'s row in ``result["log_replay_at"]``."""
    return f"{float(fraction):.3f}"


def evaluate_closed_loop(config, params, scenarios, *, reactive: bool = False, num_steps: int | None = None,
                         plan_interval: int = 1, batch: int = 16, seed: int = 0, baselines: bool = True,
                         strategies=None, paths=(), log=None, log_replay_fractions=(), tags=None,
                         worst: dict | None = None, devices=None) -> dict:
    """Table 2 on ``scenarios``: the score and its components for each head and (``baselines``) the baselines.

    Args:
      config, params: the model (every head of ``config.model.strategies``, or only ``strategies``).
      scenarios: :func:`load_scenarios` output.
      reactive: IDM agents (CLS-R) instead of log replay (CLS-NR).
      num_steps: simulated 0.1 s steps (:func:`resolve_num_steps`).
      plan_interval: model planner call interval in 0.1 s steps (the baselines plan every step).
      batch, seed: scenarios per rollout batch; planner noise.
      paths: the scenarios' files (their stems are recorded).
      log: called as ``log(name, row)`` after each planner.
      log_replay_fractions: also the log's path driven at these fractions of the log's pace
        (:func:`mdiff_jax.sim.rollout.log_replay_at`), each planning every step as the baselines do.
      tags: each scenario's kinds (:func:`mdiff_jax.eval.failures.scenario_tags`): adds the ``breakdown``.
      worst: a dict to receive each planner's three lowest-scoring episodes (``evaluate_planner``'s third item).
      devices: the devices each batch of scenarios is sharded over (default: every local device).

    Returns:
      ``{"num_scenarios", "agents", "plan_interval", "num_steps", "scenarios", "strategies": {head: row},
      "log_replay": row, "constant_velocity": row, "pdm_closed": row, "log_replay_at": {fraction name: row},
      "per_scenario_score": {name: [score x 100]}, "per_scenario_gates": {name: {gate: [0 / 1]}},
      "log_replay_failures": [...], "breakdown": {...}}`` with rows of :data:`COLUMNS` (``log_replay_at`` only with
      fractions, its per-scenario scores named ``log_replay_at_<fraction>``; ``log_replay_failures``
      (:func:`mdiff_jax.eval.failures.below`) with the baselines; ``breakdown`` with ``tags``).
    """
    from mdiff_jax.model import network

    num_steps = resolve_num_steps(scenarios, num_steps)
    common = dict(data_config=config.data, reactive=reactive, num_steps=num_steps, batch=batch, seed=seed,
                  devices=devices)
    keep = lambda s: {k: s[k] for k in COLUMNS}  # noqa: E731
    result = {"num_scenarios": len(scenarios), "agents": "reactive" if reactive else "nonreactive",
              "plan_interval": plan_interval, "num_steps": num_steps, "scenarios": [Path(p).stem for p in paths],
              "strategies": {}, "per_scenario_score": {}}
    names = network.strategy_names(config) if strategies is None else tuple(strategies)
    runs = []
    local = _local_devices(devices)
    if names and len(local) > 1:
        # Parameters committed to one device (a trainer's) cannot meet scenarios sharded over several.
        params = jax.device_put(params, NamedSharding(_mesh(local), PartitionSpec()))
    if names:
        model = rollout.model_planner(params, config)
        model_fn = functools.partial(model_rollout(config, current=int(scenarios[0]["current_index"]),
                                                   num_steps=num_steps, plan_interval=plan_interval,
                                                   reactive=reactive), params)
        runs += [(name, model, network.strategy_index(config, name), plan_interval, model_fn) for name in names]
    runs += [(name, planner, 0, 1, None) for name, planner in (BASELINES if baselines else ())]
    at = {f"log_replay_at_{log_replay_at_name(f)}": rollout.log_replay_at(float(f)) for f in log_replay_fractions}
    runs += [(name, planner, 0, 1, None) for name, planner in at.items()]
    names_of = [Path(p).stem for p in paths] or [str(i) for i in range(len(scenarios))]
    gates = {}
    for name, planner, strategy_id, interval, fn in runs:
        summary, per, *kept = evaluate_planner(planner, scenarios, strategy_id=strategy_id, plan_interval=interval,
                                               rollout_fn=fn, keep_worst=3 if worst is not None else 0, **common)
        if worst is not None:
            worst[name] = kept[0]
        gates[name] = {k: per[k] for k in ("score",) + tuple(failures.GATES)}
        row = keep(summary)
        if name in names:
            result["strategies"][name] = row
        elif name in at:
            result.setdefault("log_replay_at", {})[name.removeprefix("log_replay_at_")] = row
        else:
            result[name] = row
        result["per_scenario_score"][name] = [round(100.0 * float(v), 3) for v in per["score"]]
        if name == "log_replay":
            result["log_replay_failures"] = failures.below(per, names_of, LOG_REPLAY_FAILURE)
        if log is not None:
            log(name, row)
    result["per_scenario_gates"] = {name: {g: [float(v) for v in per[g]] for g in failures.GATES}
                                    for name, per in gates.items()}
    if tags is not None:
        result["breakdown"] = failures.breakdown(gates, tags)
    return result


def markdown_report(result: dict) -> str:
    """:func:`markdown_table`, then the log-replay scenarios below 80 with the metric that failed, then the
    failure breakdown by scenario kind (where the result has them)."""
    parts = [markdown_table(result)]
    if "log_replay_failures" in result:
        rows = result["log_replay_failures"]
        lines = [f"Log replay below {100 * LOG_REPLAY_FAILURE:.0f}: {len(rows)} of {result['num_scenarios']} "
                 "scenarios" + (":" if rows else ".")]
        lines += [f"- {r['scenario']}: {r['score']:.1f} ({', '.join(r['failed'])})" for r in rows]
        parts.append("\n".join(lines) + "\n")
    if "breakdown" in result:
        parts.append(failures.breakdown_markdown(result["breakdown"]))
    return "\n".join(parts)


def markdown_table(result: dict) -> str:
    """The results as a Markdown table (one row per strategy / baseline)."""
    rows = dict(result["strategies"])
    for name, _ in BASELINES:
        if name in result:
            rows[name] = result[name]
    rows.update({f"log replay at {fraction}x": row for fraction, row in result.get("log_replay_at", {}).items()})
    lines = [f"Closed loop ({result['agents']}), {result['num_scenarios']} scenarios; score ×100, metrics 0-1, "
             "mean speed m/s", "", "| planner | " + " | ".join(COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.2f}" for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"
