"""What the reproduction's stages share (:class:`ReproductionInputs`): the resolved config and workdir, the stage
configs built from the config files and the profile's overrides, the pre-training run's scenes, the runs' parameters
and the closed-loop evaluation every table uses."""

from __future__ import annotations

import logging
from pathlib import Path

import ml_collections

from mdiff_jax.training import run_dir
from mdiff_jax.training.reproduce_config import apply_overrides
from mdiff_jax.training.reproduce_stage import STAGE_FILE


class ReproductionInputs:
    """The inputs of one workdir's stages; each stage's directory is :meth:`dir`, the data and parameters are read
    once, when a stage first asks."""

    def __init__(self, config, workdir):
        self.config = config
        self.workdir = Path(workdir)
        # Built now, so that a bad override stops the run before any work.
        self.pretrain_config = self._loaded(config.pretrain_config, config.pretrain, "pretrain")
        adopted = (self.dir("pretrain") / STAGE_FILE).exists()  # a resumed run needs the source no longer
        self.pretrain_from = None if adopted else self._check_pretrain_from(config.get("pretrain_from", ""))
        self.grpo_base = self._loaded(config.grpo_config, config.grpo, "grpo")
        self.tradeoff_configs = {
            name: self.scored_grpo_config(config.tradeoff_strategy, "explicit", config.tradeoff.num_scenes,
                                          overrides, f"tradeoff_variants.{name}")
            for name, overrides in config.tradeoff_variants.items()}
        self._data = None
        self._model_config = None
        self._params: dict[str, dict] = {}

    def _loaded(self, path, overrides, block):
        base = run_dir.load_config_file(path)
        apply_overrides(base, overrides, f"{self.config.profile}.{block}", str(path))
        return base

    def _check_pretrain_from(self, source) -> Path | None:
        """``pretrain_from``: a finished pre-training run of exactly the stage-a config, or None when unset.

        Raises:
            FileNotFoundError: no finished run there. ValueError: its config differs (the fields named).
        """
        if not source:
            return None
        source = Path(source)
        for name in (run_dir.CONFIG_FILE, "summary.json"):
            if not (source / name).is_file():
                raise FileNotFoundError(f"pretrain_from={source}: no {name} there (not a finished pre-training run)")
        try:
            run_dir.check_workdir(self.pretrain_config, source, keys=tuple(self.pretrain_config.keys()))
        except ValueError as e:
            raise ValueError(f"pretrain_from={source} is not a run of this stage-a config: {e}") from None
        return source

    def dir(self, stage: str) -> Path:
        """The directory of a stage (and of its run)."""
        return self.workdir / stage

    @property
    def data(self):
        """The pre-training run's scenes (``RunData``; the held-out ones evaluate every table)."""
        if self._data is None:
            from mdiff_jax.training.pretrain import prepare_data

            self._data = prepare_data(self.pretrain_config, self.dir("pretrain"))
        return self._data

    @property
    def model_config(self):
        """The heads' model config, read once (the jitted closed-loop rollout is cached per config contents: every
        head and parameter tree of the run shares one compilation)."""
        if self._model_config is None:
            self._model_config = run_dir.read_config(self.dir("heads"))
        return self._model_config

    def params(self, stage: str):
        """The EMA parameters of a stage's run directory (``heads``, ``grpo`` or a Table 3 run), read once."""
        if stage not in self._params:
            self._params[stage] = run_dir.load_params(self.dir(stage))[1]
        return self._params[stage]

    def scenarios(self, num: int):
        """The closed-loop scenarios: the first ``num`` held-out scenes, and their files."""
        from mdiff_jax.eval.closed_loop_eval import load_scenarios

        return load_scenarios(self.data.eval.files, num)

    def grpo_config(self, strategy: str, design: str) -> ml_collections.ConfigDict:
        """The GRPO config of ``grpo_config`` + the profile's overrides, for ``strategy`` with ``design`` rewards."""
        c = ml_collections.ConfigDict(self.grpo_base.to_dict())
        c.strategy = strategy
        c.grpo.rewards.design = design
        return c

    def scored_grpo_config(self, strategy: str, design: str, num_scenes: int, overrides=None,
                           where: str = "") -> ml_collections.ConfigDict:
        """:meth:`grpo_config` plus ``overrides`` (a sweep variant's; one the file cannot take fails, named as
        ``where``), its held-out evaluation the open-loop average speed of a Table 3 / sweep point."""
        c = self.grpo_config(strategy, design)
        if overrides:
            apply_overrides(c, overrides, where, str(self.config.grpo_config))
        c.eval.num_scenes, c.eval.sde_samples = int(num_scenes), 0
        if "selection" in c:  # these points are the heads at their step counts (and their runs are extended)
            c.selection.every = 0
        return c

    def closed_loop(self, config, params, num_scenarios: int, reactive: bool, strategies=None, baselines=True,
                    log_replay_fractions=()):
        """The closed-loop evaluation of ``params`` (:func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop`)
        on the first ``num_scenarios`` held-out scenarios, with Table 2's rollout settings."""
        from mdiff_jax.eval import closed_loop_eval

        t2 = self.config.table2
        scenarios, paths = self.scenarios(num_scenarios)
        return closed_loop_eval.evaluate_closed_loop(
            config, params, scenarios, reactive=reactive, num_steps=int(t2.num_steps),
            plan_interval=int(t2.plan_interval), batch=int(t2.batch_size), seed=int(self.config.seed),
            baselines=baselines, strategies=strategies, paths=paths, log_replay_fractions=log_replay_fractions,
            log=lambda name, row: logging.info("  %s: score %.2f, mean speed %.2f m/s", name, row["score"],
                                               row["mean_speed"]))

    def head_score(self, params, strategy: str, num_scenarios: int) -> tuple[float, list]:
        """A head's non-reactive closed-loop score on the first ``num_scenarios`` held-out scenarios (x100), and its
        score on each of them."""
        result = self.closed_loop(self.model_config, params, num_scenarios, False, strategies=(strategy,),
                                  baselines=False)
        return result["strategies"][strategy]["score"], result["per_scenario_score"][strategy]
