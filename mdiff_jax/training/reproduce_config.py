"""The reproduction's config (:mod:`mdiff_jax.training.reproduce_run`): the shared fields plus one size profile's
blocks (:func:`resolve_config`), the stage configs' overrides (:func:`apply_overrides`) and the workdir that records
the resolved config (:func:`prepare_workdir`)."""

from __future__ import annotations

from pathlib import Path

import ml_collections

from mdiff_jax.training import run_dir

PROFILES = ("full", "quick")
BLOCKS = ("pretrain", "grpo", "table1", "table2", "table3", "tradeoff", "figures")


def apply_overrides(base: ml_collections.ConfigDict, overrides, where: str, source: str) -> None:
    """Sets every (nested) field of ``overrides`` in ``base``.

    Raises:
        ValueError: a field ``base`` does not have (named as ``where.field`` and ``source``), or a block set to a
            value.
    """
    for key, value in overrides.items():
        name = f"{where}.{key}"
        if key not in base:
            raise ValueError(f"{name}: {source} has no field {key!r} (its fields: {', '.join(sorted(base))})")
        if isinstance(base[key], ml_collections.ConfigDict):
            if not isinstance(value, (dict, ml_collections.ConfigDict)):
                raise ValueError(f"{name} is a block of {source}; override its fields, not the block")
            apply_overrides(base[key], value, name, source)
        else:
            base[key] = value


def resolve_config(config, quick: bool = False) -> ml_collections.ConfigDict:
    """The run's settings: the shared fields plus the ``quick`` (or ``full``) profile's blocks, with ``profile``.

    Raises:
        ValueError: a missing profile block or an invalid setting (named).
    """
    profile = PROFILES[1] if quick else PROFILES[0]
    if profile not in config:
        raise ValueError(f"the config has no {profile!r} profile block")
    out = ml_collections.ConfigDict({k: v for k, v in config.to_dict().items() if k not in PROFILES})
    out.profile = profile
    for block in BLOCKS:
        if block not in config[profile]:
            raise ValueError(f"{profile}.{block}: missing block")
        out[block] = ml_collections.ConfigDict(config[profile][block].to_dict())
    _validate(out)
    return out


def _validate(c) -> None:
    from mdiff_jax.eval.reproduce import DESIGNS, MODES

    strategies = tuple(c.strategies)
    for name in (*tuple(c.trained), c.table3_strategy, c.tradeoff_strategy):
        if name not in strategies:
            raise ValueError(f"{name!r} is not one of the heads (strategies: {', '.join(strategies)})")
    for design in c.table3_designs:
        if design not in DESIGNS:
            raise ValueError(f"table3_designs: {design!r} is not a reward design ({', '.join(DESIGNS)})")
    for mode in c.table2.modes:
        if mode not in MODES:
            raise ValueError(f"{c.profile}.table2.modes: {mode!r} is not one of {MODES}")
    if not c.table3.epochs or any(int(e) < 0 for e in c.table3.epochs):
        raise ValueError(f"{c.profile}.table3.epochs must be non-negative epochs, got {tuple(c.table3.epochs)}")
    if c.tradeoff_reference not in c.tradeoff_variants:
        raise ValueError(f"tradeoff_reference: {c.tradeoff_reference!r} is not one of the tradeoff_variants "
                         f"({', '.join(c.tradeoff_variants)})")
    if any(int(n) < 1 for n in c.tradeoff.steps):
        raise ValueError(f"{c.profile}.tradeoff.steps must be GRPO step counts >= 1, got {tuple(c.tradeoff.steps)}")
    sizes = {"table1": ("num_scenes", "batch_size"), "table2": ("num_scenarios", "num_steps", "plan_interval",
                                                                "batch_size"),
             "table3": ("epoch_steps", "num_scenes", "num_scenarios"), "tradeoff": ("num_scenes", "num_scenarios"),
             "figures": ("profile_scenes",)}
    for block, keys in sizes.items():
        for key in keys:
            if int(c[block][key]) < 1:
                raise ValueError(f"{c.profile}.{block}.{key} must be >= 1, got {c[block][key]}")


def prepare_workdir(config, workdir) -> Path:
    """Creates ``workdir`` (or checks that it holds this config's run) and writes ``config.json``.

    Raises:
        NotADirectoryError: ``workdir`` is a file. FileExistsError: it holds files of something else. ValueError: it
            holds a run of another config (the differing fields named).
    """
    workdir = Path(workdir)
    if workdir.exists() and not workdir.is_dir():
        raise NotADirectoryError(f"--workdir={workdir} is a file, not a directory")
    workdir.mkdir(parents=True, exist_ok=True)
    run_dir.check_workdir(config, workdir, keys=tuple(config.keys()), allowed=())
    run_dir.write_config(workdir, config)
    return workdir
