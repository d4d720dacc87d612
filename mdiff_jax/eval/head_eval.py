"""How one strategy head drives on a fixed scene set: what GRPO's ``summary.json`` reports before and after.

For every scene the head plans with the deterministic planner (DPM-Solver++, ``planner.plan``; the noise of batch
``i`` is ``fold_in(key(seed), i)``, so "before" and "after" see the same noise), and the plan is scored with

* the paper's Table 1 motion statistics and the safety rates (:func:`mdiff_jax.eval.open_loop.trajectory_statistics`:
  velocity, acceleration, jerk, speed shares, ADE / FDE against the logged future, collision and off-road rates in
  percent),
* the following distance (:func:`mdiff_jax.rl.rewards.following_distance`: the mean gap to the in-lane lead,
  averaged over the scenes that have a lead; ``following_distance_valid`` is that share of scenes),
* the strategy's GRPO reward and each of its terms (``reward``, ``reward/<term>``), with the reward settings of
  the run, so the summary measures what the training optimised.

``sde_samples > 0`` also reports ``reward_sde``: the mean reward of that many rollouts per scene of the stochastic
sampler the GRPO step samples its groups with (``rl.grpo.make_group_sampler``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from mdiff_jax.config import GRPO_BLOCKS, static_view
from mdiff_jax.data.loader import SceneDataset, read_batch
from mdiff_jax.eval.open_loop import TABLE1_COLUMNS, expert_trajectory, trajectory_statistics
from mdiff_jax.model import network
from mdiff_jax.planner import plan
from mdiff_jax.rl import grpo, rewards

# Columns of a head's row (plus ``reward/<term>`` for each weighted term and, optionally, ``reward_sde``).
STYLE_COLUMNS = ("reward",) + TABLE1_COLUMNS + ("following_distance", "following_distance_valid")


@functools.partial(jax.jit, static_argnames=("config", "strategy"))
def _scene_metrics(params, scene, rng, *, config, strategy: str):
    """{column: [B]} of one head's plans (``config`` a :func:`mdiff_jax.config.static_view`)."""
    reward_fn = rewards.make_reward_fn(config.grpo.rewards, strategy)
    settings = rewards.RewardSettings.from_config(config.grpo.rewards)
    strategy_id = network.strategy_index(config, strategy)
    planner = functools.partial(plan, config=config)

    def one(ego, expert, scene):
        row = dict(trajectory_statistics(ego, expert, scene, settings))
        lead = rewards.following_distance(ego, scene, settings)
        row["following_distance"], row["following_distance_valid"] = lead.value, lead.valid.astype(ego.dtype)
        total, terms = reward_fn(ego, scene)
        row["reward"] = total
        row.update({f"reward/{name}": term.value for name, term in terms.items()})
        return row

    ego = planner(params, scene, jnp.int32(strategy_id), rng)[:, 0]
    return jax.vmap(one)(ego, expert_trajectory(scene), scene)


@functools.partial(jax.jit, static_argnames=("config", "strategy", "samples"))
def _sde_reward(params, scene, rng, *, config, strategy: str, samples: int):
    """[samples, B]: the strategy's reward of stochastic rollouts (``config`` a static view)."""
    sampler_config = ml_collections.ConfigDict(config.to_dict())
    sampler_config.grpo.group_size = samples
    sample_group = grpo.make_group_sampler(sampler_config)
    reward_fn = rewards.make_reward_fn(config.grpo.rewards, strategy)

    head = params["decoder"]["heads"][strategy]
    plans = grpo.ego_plans(sample_group(params, head, scene, rng).x0)  # [S, B, F, 4]
    return jax.vmap(jax.vmap(lambda p, s: reward_fn(p, s)[0]), in_axes=(0, None))(plans, scene)


def evaluate_head(config, params, strategy: str, dataset: SceneDataset, num: int | None = None,
                  batch_size: int = 16, seed: int = 0, sde_samples: int = 0) -> dict:
    """A head's style statistics on the first ``num`` scenes of ``dataset`` (file order; the last batch may be
    partial).

    Args:
        config: the run config (``model``, ``data``, ``diffusion`` and ``grpo.rewards``).
        params: a full parameter tree, or a dict {name: tree} to evaluate several (e.g. before and after
            training) with one compilation; the result is then {name: statistics}.
        strategy: the head (a name in ``config.model.strategies``).
        dataset: the evaluation scenes (raw, with ``ego_agent_future`` and ``neighbor_agents_future``).
        num: scenes to use (default: all).
        batch_size: scenes per planner call.
        seed: planner noise seed (the same noise for every parameter tree).
        sde_samples: stochastic rollouts per scene for ``reward_sde`` (0: not computed).

    Returns:
        {column: mean over scenes} (:data:`STYLE_COLUMNS`, ``reward/<term>``, ``reward_sde``) and ``num_scenes``.
        ``following_distance`` is averaged over the scenes with a lead (NaN when none has one).
    """
    several = isinstance(params, dict) and "decoder" not in params
    trees = params if several else {"": params}
    num = len(dataset) if num is None else min(int(num), len(dataset))
    view = static_view(config, *GRPO_BLOCKS)
    rewards.strategy_weights(config.grpo.rewards, strategy)  # a bad table is named before anything is traced
    metrics = functools.partial(_scene_metrics, config=view, strategy=strategy)
    sde = (functools.partial(_sde_reward, config=view, strategy=strategy, samples=int(sde_samples))
           if sde_samples > 0 else None)
    rows = {name: [] for name in trees}
    sde_rewards = {name: [] for name in trees}
    for index, start in enumerate(range(0, num, batch_size)):
        batch = read_batch(dataset, range(start, min(start + batch_size, num)))
        scene = {k: jnp.asarray(v) for k, v in batch.items()}
        rng = jax.random.fold_in(jax.random.key(seed), index)
        for name, tree in trees.items():
            rows[name].append(jax.device_get(metrics(tree, scene, rng)))
            if sde is not None:
                sde_rewards[name].append(np.asarray(sde(tree, scene, jax.random.fold_in(rng, 1))).mean(axis=0))
    out = {name: _average(rows[name], sde_rewards[name] if sde is not None else None, num) for name in trees}
    return out if several else out[""]


def _average(rows: list, sde_rewards, num: int) -> dict:
    columns = {k: np.concatenate([np.asarray(r[k], np.float64) for r in rows]) for k in rows[0]}
    out = {k: float(v.mean()) for k, v in columns.items() if k != "following_distance"}
    lead = columns["following_distance_valid"] > 0
    out["following_distance"] = float(columns["following_distance"][lead].mean()) if lead.any() else float("nan")
    if sde_rewards is not None:
        out["reward_sde"] = float(np.concatenate(sde_rewards).mean())
    out["num_scenes"] = num
    return out
