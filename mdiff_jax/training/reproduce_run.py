"""The paper's experiments at CPU scale as one resumable pipeline (``experiments.reproduce``: Tables 1-3, figures).

``run_reproduction(config, workdir, quick)`` runs the stages below, each in its own subdirectory of ``workdir``; a
stage whose ``stage.json`` exists is complete and skipped (its recorded result is reused), and the programs the
stages call resume from their own checkpoints, so running again continues where a run stopped.

=========  ======================================================================================================
stage      what (reused implementation)
=========  ======================================================================================================
pretrain   (a) one head on synthetic scenes (:func:`mdiff_jax.training.pretrain.train_and_evaluate`, the
           ``pretrain_config`` file with the profile's ``pretrain`` overrides), or a copy of ``pretrain_from``, a
           finished run of exactly that config
heads      (b) the weight-sharing transfer to the four heads (:func:`mdiff_jax.training.run_dir.transfer_heads`)
grpo       (c) GRPO of the ``trained`` heads with the explicit reward design (:func:`grpo_run.run_grpo`, the
           ``grpo_config`` file with the profile's ``grpo`` overrides)
table1     (d) paper Table 1: open-loop motion statistics per head (:func:`mdiff_jax.eval.open_loop.evaluate_open_loop`)
table2     (e) paper Table 2: closed-loop score per head, non-reactive and reactive, plus the ``log_replay`` and
           ``constant_velocity`` baselines (:func:`mdiff_jax.eval.closed_loop_eval.evaluate_closed_loop`)
table3     (f) paper Table 3: explicit vs implicit rewards for ``table3_strategy`` at the epochs
           ``table3.epochs`` of ``table3.epoch_steps`` GRPO steps each: one GRPO run per design, extended epoch
           by epoch (``run_grpo`` again with a larger ``train.num_steps`` continues it), each epoch's EMA head
           scored for its open-loop average speed (the GRPO run's own held-out evaluation) and its non-reactive
           closed-loop score; epoch 0 is the transferred head. Then the price of the speed change alone: the
           log's path driven at each design's last-to-first speed ratio (:func:`mdiff_jax.sim.rollout.log_replay_at`)
           on the same scenarios
tradeoff   (f') beyond the paper: the ``tradeoff_variants`` of the GRPO config (KL weight, ratio, safety weights,
           step size) for ``tradeoff_strategy``, explicit rewards, each run scored as Table 3 after each of
           ``tradeoff.steps`` steps (none: the stage records an empty sweep)
figures    (g) every head on a held-out scene and the speed / acceleration profiles
           (:mod:`mdiff_jax.eval.figures`), the Table 3 trade-off plot (ours and the paper's) and the sweep's
=========  ======================================================================================================

Then ``results.json`` (``table1``, ``table2``, ``table3``, ``table3_speed_cost``, ``tradeoff``, ``orderings``,
with a sweep ``tradeoff_ranking`` against ``tradeoff_reference``, ``meta``) and ``results.md``
(:func:`mdiff_jax.eval.reproduce.results_markdown`) are written to ``workdir``. The evaluations use the
pre-training run's held-out scenes (their ``sim_*`` logs for the closed loop).

Config (``experiments/configs/repro_cpu.py``): top-level ``pretrain_config``, ``grpo_config``, ``strategies``,
``trained``, ``table3_strategy``, ``table3_designs``, ``tradeoff_strategy``, ``tradeoff_variants``,
``tradeoff_reference``, ``seed``, and two size profiles ``full`` / ``quick`` with blocks ``pretrain``, ``grpo``
(overrides), ``table1``, ``table2``, ``table3``, ``tradeoff`` and ``figures``. The workdir's ``config.json`` is the
resolved config (shared fields + the chosen profile's blocks); a workdir made with another one is refused, naming
the differing fields.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import ml_collections

from mdiff_jax.training import run_dir
from mdiff_jax.training.metrics import format_duration, write_json_atomic

PROFILES = ("full", "quick")
BLOCKS = ("pretrain", "grpo", "table1", "table2", "table3", "tradeoff", "figures")
STAGES = ("pretrain", "heads", "grpo", "table1", "table2", "table3", "tradeoff", "figures")
STAGE_FILE = "stage.json"
RESULTS_JSON, RESULTS_MD = "results.json", "results.md"


# ----------------------------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------------------------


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


# ----------------------------------------------------------------------------------------------------------------
# The pipeline
# ----------------------------------------------------------------------------------------------------------------


class Reproduction:
    """The stages of one workdir (see the module docstring); :meth:`run` runs the missing ones."""

    def __init__(self, config, workdir):
        self.config = config
        self.workdir = Path(workdir)
        self.wall: dict[str, float] = {}
        self.skipped: list[str] = []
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
        return self.workdir / stage

    # -- stage bookkeeping ---------------------------------------------------------------------------------------

    def stage(self, name: str, fn):
        """``fn(directory)``'s result, or the recorded one when the stage is complete (its ``stage.json``)."""
        directory = self.dir(name)
        marker = directory / STAGE_FILE
        if marker.exists():
            record = json.loads(marker.read_text())
            self.wall[name] = record["wall_s"]
            self.skipped.append(name)
            logging.info("stage %s: complete, skipped (%s)", name, marker)
            return record["result"]
        logging.info("stage %s: running in %s", name, directory)
        start = time.perf_counter()
        directory.mkdir(parents=True, exist_ok=True)
        result = fn(directory)
        self.wall[name] = time.perf_counter() - start
        write_json_atomic(marker, {"stage": name, "wall_s": self.wall[name], "result": result}, sort_keys=False)
        logging.info("stage %s: done in %s", name, format_duration(self.wall[name]))
        return json.loads(marker.read_text())["result"]  # what a resumed run reads

    @staticmethod
    def cached(path: Path, fn):
        """A stage's partial result: read from ``path`` if written, else ``fn()`` written there."""
        if path.exists():
            return json.loads(path.read_text())
        write_json_atomic(path, fn(), sort_keys=False)
        return json.loads(path.read_text())

    # -- shared inputs -------------------------------------------------------------------------------------------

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

    def transferred_point(self, g, num_scenarios: int) -> dict:
        """The behaviour / score point of ``g.strategy``'s head before GRPO (the transferred head), evaluated as
        ``g``'s GRPO run evaluates its own (``g.eval``)."""
        from mdiff_jax.eval.head_eval import evaluate_head
        from mdiff_jax.eval.reproduce import behaviour_point
        from mdiff_jax.training.grpo_run import make_run_config

        run_config, e = make_run_config(g, self.dir("heads")), g.eval
        stats = evaluate_head(run_config, self.params("heads"), g.strategy, self.data.eval, num=int(e.num_scenes),
                              batch_size=int(e.batch_size), seed=int(e.seed))
        score, scenario_scores = self.head_score(self.params("heads"), g.strategy, num_scenarios)
        return behaviour_point(stats, score, steps=0, scenario_scores=scenario_scores)

    def trained_point(self, g, directory: Path, steps: int, num_scenarios: int) -> dict:
        """The point of ``g``'s GRPO run in ``directory`` after ``steps`` steps: the run is started or extended to
        that length (``run_grpo`` continues its checkpoint), then its EMA head is scored.

        Raises:
            RuntimeError: the run in ``directory`` is already past ``steps``.
        """
        from mdiff_jax.eval.reproduce import behaviour_point
        from mdiff_jax.training.grpo_run import run_grpo

        g = ml_collections.ConfigDict(g.to_dict())
        g.train.num_steps = steps
        summary = run_grpo(g, self.dir("heads"), directory)
        if int(summary["steps"]) != steps:
            raise RuntimeError(f"{directory}: the GRPO run is at step {summary['steps']}, not at step {steps}: use "
                               "a new --workdir")
        _, params = run_dir.load_params(directory)
        score, scenario_scores = self.head_score(params, g.strategy, num_scenarios)
        return dict(behaviour_point(summary["after"], score, steps=steps, scenario_scores=scenario_scores),
                    reward=summary["reward_after"])

    def curves(self, directory: Path, configs: dict, lengths: dict, num_scenarios: int) -> dict:
        """``{run: {label: point}}``: each GRPO config of ``configs`` run in ``directory/<run>`` and scored after
        each of ``lengths`` (``{label: steps}``, steps 0 = the transferred head, shared by the runs). Every point is
        cached in ``directory/points``, so an interrupted stage resumes at the next one."""
        points = directory / "points"
        points.mkdir(exist_ok=True)
        rows = {name: {} for name in configs}
        if any(steps == 0 for steps in lengths.values()):
            first = next(iter(configs.values()))
            logging.info(" %s head before GRPO (the transferred head)", first.strategy)
            point = self.cached(points / "steps_0.json", lambda: self.transferred_point(first, num_scenarios))
            for name in rows:
                rows[name].update({label: point for label, steps in lengths.items() if steps == 0})
        for name, g in configs.items():
            for label, steps in sorted(lengths.items(), key=lambda item: item[1]):
                if steps == 0:
                    continue
                logging.info(" %s: %s (GRPO step %d)", name, label, steps)
                point = self.cached(points / f"{name}_{steps}.json",
                                    lambda g=g, n=name, k=steps: self.trained_point(g, directory / n, k, num_scenarios))
                logging.info("  avg speed %.4f m/s, score %.2f", point["avg_speed"], point["score"])
                rows[name][label] = point
        return rows

    # -- stages --------------------------------------------------------------------------------------------------

    def pretrain(self, directory: Path) -> dict:
        if self.pretrain_from is not None:  # the same pre-training, already run (e.g. the README's runs/tiny)
            logging.info(" copying the finished pre-training %s", self.pretrain_from)
            shutil.copytree(self.pretrain_from, directory, dirs_exist_ok=True,
                            ignore=shutil.ignore_patterns(STAGE_FILE))
            summary = json.loads((directory / "summary.json").read_text())
        else:
            from mdiff_jax.training.pretrain import train_and_evaluate

            summary = train_and_evaluate(self.pretrain_config, directory)
        return {k: summary[k] for k in ("steps", "final_loss", "ade_model", "ade_constant_velocity", "wall_s")}

    def heads(self, directory: Path) -> dict:
        if (directory / "checkpoints").exists():  # a transfer interrupted before its stage record: redo it
            shutil.rmtree(directory)
        return run_dir.transfer_heads(self.dir("pretrain"), directory, list(self.config.strategies))

    def grpo(self, directory: Path) -> dict:
        from mdiff_jax.training.grpo_run import run_grpo

        summary = run_grpo(self.grpo_config(",".join(self.config.trained), "explicit"), self.dir("heads"), directory)
        keep = ("reward_before", "reward_after", "steps")
        strategies = {}
        for name, r in summary["strategies"].items():
            strategies[name] = {k: r[k] for k in keep}
            strategies[name].update(velocity_before=r["before"]["velocity"], velocity_after=r["after"]["velocity"])
        return {"strategies": strategies, "policy_epoch_steps": summary["policy_epoch_steps"]}

    def table1(self, directory: Path) -> dict:
        from mdiff_jax.eval import open_loop
        from mdiff_jax.eval.reproduce import table1_rows

        t1 = self.config.table1
        result = open_loop.evaluate_open_loop(self.model_config, self.params("grpo"), self.data.eval,
                                              num=int(t1.num_scenes),
                                              batch_size=int(t1.batch_size), seed=int(self.config.seed))
        write_json_atomic(directory / "open_loop.json", result)
        (directory / "table1.md").write_text(open_loop.table1_markdown(result))
        return {"rows": table1_rows(result), "num_scenes": result["num_scenes"]}

    def table2(self, directory: Path) -> dict:
        from mdiff_jax.eval import closed_loop_eval
        from mdiff_jax.eval.reproduce import table2_rows

        t2 = self.config.table2
        rows, count = {}, None
        for mode in t2.modes:
            def evaluate(mode=mode):
                logging.info(" closed loop, %s agents", mode)
                return self.closed_loop(self.model_config, self.params("grpo"), int(t2.num_scenarios),
                                        mode == "reactive")

            result = self.cached(directory / f"{mode}.json", evaluate)
            (directory / f"{mode}.md").write_text(closed_loop_eval.markdown_table(result))
            rows[mode], count = table2_rows(result), result["num_scenarios"]
        return {"rows": rows, "num_scenarios": count}

    def table3(self, directory: Path) -> dict:
        c, t3 = self.config, self.config.table3
        configs = {design: self.scored_grpo_config(c.table3_strategy, design, t3.num_scenes)
                   for design in c.table3_designs}
        epochs = {str(e): e * int(t3.epoch_steps) for e in sorted({int(e) for e in t3.epochs})}
        rows = self.curves(directory, configs, epochs, int(t3.num_scenarios))
        return {"rows": rows, "speed_cost": self.speed_cost(directory, rows, int(t3.num_scenarios))}

    def speed_cost(self, directory: Path, rows: dict, num_scenarios: int) -> dict:
        """What each design's speed change alone costs a planner that drives as the log does
        (:func:`mdiff_jax.eval.reproduce.speed_cost_summary`), on Table 3's closed-loop scenarios; {} with fewer
        than two epochs."""
        from mdiff_jax.eval.reproduce import speed_cost_summary, table3_speed_ratio

        if any(len(points) < 2 for points in rows.values()):
            return {}
        fractions = (1.0, *(table3_speed_ratio(points) for points in rows.values()))

        def evaluate():
            logging.info(" the log's path at the speed ratios %s", ", ".join(f"{f:.3f}" for f in fractions))
            return self.closed_loop(self.model_config, None, num_scenarios, False, strategies=(), baselines=False,
                                    log_replay_fractions=fractions)

        result = self.cached(directory / "speed_cost.json", evaluate)
        return speed_cost_summary(result["log_replay_at"], rows)

    def tradeoff(self, directory: Path) -> dict:
        t = self.config.tradeoff
        if not t.steps:
            return {"rows": {}}
        lengths = {str(n): n for n in sorted({0, *(int(n) for n in t.steps)})}
        return {"rows": self.curves(directory, self.tradeoff_configs, lengths, int(t.num_scenarios))}

    def figures(self, directory: Path, table3: dict, tradeoff: dict) -> dict:
        """The figures of ``table3``'s and ``tradeoff``'s rows and of the GRPO'd heads; returns {name: path}."""
        from mdiff_jax.data.loader import read_batch
        from mdiff_jax.eval import figures
        from mdiff_jax.eval.reproduce import PAPER

        config, params, eval_set, seed = self.model_config, self.params("grpo"), self.data.eval, int(self.config.seed)
        paths = {name: directory / f"{name}.png" for name in ("strategies", "profiles", "tradeoff", "tradeoff_paper")}
        plans = figures.plan_strategies(config, params, read_batch(eval_set, [0]), seed=seed)
        figures.save_strategies_plot(figures.load_scene_file(eval_set.files[0], config),
                                     {name: plan[0] for name, plan in plans.items()}, paths["strategies"])
        count = min(int(self.config.figures.profile_scenes), len(eval_set))
        batches = (read_batch(eval_set, range(s, min(s + 16, count))) for s in range(0, count, 16))
        figures.save_profiles_plot(figures.strategy_profiles(config, params, batches, seed=seed), paths["profiles"],
                                   title=f"Speed and acceleration over the plan: {count} held-out scenes, every "
                                         "head after GRPO")
        figures.save_tradeoff_plot(table3, paths["tradeoff"],
                                   title=f"Reward design trade-off, {self.config.table3_strategy} head (Table 3)")
        figures.save_tradeoff_plot(PAPER["table3"], paths["tradeoff_paper"],
                                   title="Reward design trade-off in the paper's Table 3 (nuPlan)")
        if tradeoff:
            paths["tradeoff_sweep"] = directory / "tradeoff_sweep.png"
            figures.save_tradeoff_plot(tradeoff, paths["tradeoff_sweep"],
                                       title=f"GRPO variants of the {self.config.tradeoff_strategy} head: "
                                             "behaviour shift against closed-loop score",
                                       legend="GRPO variant (points: steps)")
        return {name: str(path) for name, path in paths.items()}

    # -- all -----------------------------------------------------------------------------------------------------

    def run(self) -> dict:
        """Runs the missing stages; writes and returns ``results.json``'s dict."""
        from mdiff_jax.eval import reproduce

        logging.info("reproduction (%s profile) in %s: stages %s", self.config.profile, self.workdir,
                     ", ".join(STAGES))
        start = time.perf_counter()
        pre = self.stage("pretrain", self.pretrain)
        self.stage("heads", self.heads)
        grpo = self.stage("grpo", self.grpo)
        table1 = self.stage("table1", self.table1)
        table2 = self.stage("table2", self.table2)
        table3 = self.stage("table3", self.table3)
        tradeoff = self.stage("tradeoff", self.tradeoff)
        figures = self.stage("figures", lambda d: self.figures(d, table3["rows"], tradeoff["rows"]))
        results = {"table1": table1["rows"], "table2": table2["rows"], "table3": table3["rows"],
                   "tradeoff": tradeoff["rows"]}
        if table3.get("speed_cost"):  # absent from a Table 3 stage saved by an older version
            results["table3_speed_cost"] = table3["speed_cost"]
        t2 = self.config.table2
        meta = {
            "profile": self.config.profile, "strategies": list(self.config.strategies),
            "table1_num_scenes": table1["num_scenes"], "table2_num_scenarios": table2["num_scenarios"],
            "table2_num_steps": int(t2.num_steps), "table2_plan_interval": int(t2.plan_interval),
            "table3_strategy": self.config.table3_strategy,
            "table3_num_scenes": min(int(self.config.table3.num_scenes), len(self.data.eval)),
            "table3_num_scenarios": min(int(self.config.table3.num_scenarios), len(self.data.eval)),
            "table3_epoch_steps": int(self.config.table3.epoch_steps),
            "tradeoff_strategy": self.config.tradeoff_strategy,
            "tradeoff_num_scenarios": min(int(self.config.tradeoff.num_scenarios), len(self.data.eval)),
            "pretrain": pre, "grpo": grpo["strategies"],
            "figures": figures, "stage_wall_s": dict(self.wall), "skipped_stages": list(self.skipped),
            "wall_s": time.perf_counter() - start,
        }
        results["orderings"] = reproduce.orderings({**results, "meta": meta})  # the meta gives the noise scale
        if results["tradeoff"]:
            results["tradeoff_ranking"] = reproduce.tradeoff_ranking(results["tradeoff"],
                                                                     self.config.tradeoff_reference)
        results["meta"] = meta
        write_json_atomic(self.workdir / RESULTS_JSON, results, sort_keys=False)
        results = json.loads((self.workdir / RESULTS_JSON).read_text())
        (self.workdir / RESULTS_MD).write_text(reproduce.results_markdown(results))
        logging.info("wrote %s and %s", self.workdir / RESULTS_JSON, self.workdir / RESULTS_MD)
        return results


def setup(config, workdir, quick: bool = False) -> Reproduction:
    """The reproduction of ``config``'s ``quick`` or ``full`` profile in ``workdir``, checked and ready to run.

    Raises:
        ValueError: a bad setting or override (named), or a workdir holding another config's run.
        NotADirectoryError / FileExistsError: an unusable workdir. FileNotFoundError: a missing config file.
    """
    resolved = resolve_config(config, quick)
    reproduction = Reproduction(resolved, Path(workdir))  # loads the stage configs: bad overrides fail here
    prepare_workdir(resolved, workdir)
    return reproduction


def run_reproduction(config, workdir, quick: bool = False) -> dict:
    """Runs (or resumes) the reproduction (:func:`setup`, :meth:`Reproduction.run`); returns ``results.json``'s
    dict. See the module docstring."""
    return setup(config, workdir, quick).run()
