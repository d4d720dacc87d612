"""The config of a GRPO run (:func:`mdiff_jax.training.grpo_run.run_grpo`): the init run's model, data layout and
diffusion with the GRPO config's blocks (:func:`make_run_config`), the heads it trains (:func:`resolve_strategies`)
and its steps between old-policy syncs (:func:`policy_epoch_steps`)."""

from __future__ import annotations

from pathlib import Path

import ml_collections

from mdiff_jax.data.loader import steps_per_epoch
from mdiff_jax.rl import rewards
from mdiff_jax.rl.config import validate_grpo_config
from mdiff_jax.training import run_dir

ALL = "all"
BASE = "base"
INIT_FROM = ("ema_params", "params")
# config.data fields a GRPO config may set to something else than the init run's (where the scenes are read from);
# every other data field is the layout, which must match.
DATA_SOURCE_FIELDS = ("dir", "eval_dir", "skip_bad", "prefetch", "num_workers")
# What a resumed run must share with the run that created the workdir.
RUN_KEYS = ("model", "data", "diffusion", "grpo", "strategy", "init", "init_from", "seed", "selection")


def resolve_strategies(spec: str, heads) -> tuple[str, ...]:
    """The heads a run trains, in order: ``spec`` is a head name, comma-separated names, or ``all`` (every head of
    ``heads`` except ``base``).

    Raises:
        ValueError: naming a strategy that is not one of ``heads`` (and listing them), or an empty / repeated one.
    """
    heads = tuple(heads)
    if str(spec).strip() == ALL:
        names = tuple(h for h in heads if h != BASE)
    else:
        names = tuple(n.strip() for n in str(spec).split(",") if n.strip())
    if not names:
        raise ValueError(f"strategy {spec!r} names no head to train; the heads are {', '.join(heads)}")
    for name in names:
        if name not in heads:
            raise ValueError(f"strategy {name!r} is not a head of the init run (its heads: {', '.join(heads)})")
    if len(set(names)) != len(names):
        raise ValueError(f"strategy {spec!r} names a head twice")
    return names


def _check_explicit(block: str, given, init) -> None:
    for key in given:
        if key not in init:
            raise ValueError(f"{block}.{key} is not a field of the init run's config")
        mine, theirs = given[key], init[key]
        if isinstance(mine, (list, tuple)) and isinstance(theirs, (list, tuple)):
            mine, theirs = list(mine), list(theirs)
        if mine != theirs:
            raise ValueError(f"{block}.{key} = {given[key]!r} differs from the init run's {init[key]!r}: the model "
                             "config comes from --init; drop the field or use a matching init")


def make_run_config(config, init_workdir) -> ml_collections.ConfigDict:
    """The config of the GRPO run: the init run's ``model``, ``data`` (layout and source) and ``diffusion``, with
    the GRPO config's ``grpo``, ``train``, ``eval``, ``strategy``, ``seed``, ``init_from`` and data source overrides.

    Raises:
        ValueError: a field the GRPO config states differs from the init run's (named), or an invalid setting.
    """
    init_config = run_dir.read_config(init_workdir)
    for block in ("model", "diffusion"):
        if block in config:
            _check_explicit(block, config[block], init_config[block])
    out = ml_collections.ConfigDict(init_config.to_dict())
    data = out.data
    for key, value in (config.data.items() if "data" in config else ()):
        if key in DATA_SOURCE_FIELDS:
            if value or key not in ("dir", "eval_dir"):
                data[key] = value
        else:
            _check_explicit("data", {key: value}, init_config.data)
    out.model.strategies = tuple(init_config.model.strategies)
    out.data_seed = int(init_config.get("data_seed", init_config.seed))  # the synthetic scenes' seed
    out.seed = int(config.seed)
    out.init = str(Path(init_workdir).absolute())
    out.init_from = str(config.init_from)
    out.strategy = str(config.strategy)
    for block in ("grpo", "train", "eval"):
        out[block] = ml_collections.ConfigDict(config[block].to_dict())
    if "selection" in config and int(config.selection.every) > 0:  # no block or every = 0: no selection
        out.selection = ml_collections.ConfigDict(config.selection.to_dict())
    _validate(out)
    return out


def _validate(config) -> None:
    validate_grpo_config(config.grpo)
    if config.init_from not in INIT_FROM:
        raise ValueError(f"init_from must be one of {INIT_FROM}, got {config.init_from!r}")
    for name in resolve_strategies(config.strategy, config.model.strategies):
        rewards.strategy_weights(config.grpo.rewards, name)  # every trained head has reward weights
    t = config.train
    for key in ("batch_size", "num_steps", "log_every", "checkpoint_every"):
        if int(t[key]) < 1:
            raise ValueError(f"train.{key} must be >= 1, got {t[key]}")
    if int(config.eval.num_scenes) < 1:
        raise ValueError(f"eval.num_scenes must be >= 1, got {config.eval.num_scenes}")
    if "selection" in config:
        if int(config.selection.validation_scenes) < 1:
            raise ValueError(f"selection.validation_scenes must be >= 1, got {config.selection.validation_scenes}")
        if int(t.num_steps) % int(config.selection.every):
            raise ValueError(f"train.num_steps = {t.num_steps} must be a multiple of selection.every = "
                             f"{config.selection.every} (the last step is a selection point)")


def policy_epoch_steps(config, num_train_scenes: int) -> int:
    """Steps between old-policy syncs: ``grpo.steps_per_epoch``, or one pass over the training scenes when 0."""
    steps = int(config.grpo.get("steps_per_epoch", 0))
    return steps if steps > 0 else max(1, steps_per_epoch(num_train_scenes, int(config.train.batch_size)))
