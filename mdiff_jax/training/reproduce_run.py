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

The pipeline is :class:`Reproduction` here, over the inputs the stages share
(:mod:`mdiff_jax.training.reproduce_inputs`) and the stage records (:mod:`mdiff_jax.training.reproduce_stage`); the
config is read by :mod:`mdiff_jax.training.reproduce_config`. Stages (a)-(c) are :class:`Reproduction`'s methods,
(d)-(e) :mod:`mdiff_jax.training.reproduce_tables`, (f)-(f') :mod:`mdiff_jax.training.reproduce_curves` and (g)
:mod:`mdiff_jax.training.reproduce_figures`.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from functools import partial
from pathlib import Path

from mdiff_jax.training import reproduce_curves, reproduce_figures, reproduce_tables, run_dir
from mdiff_jax.training.metrics import write_json_atomic
from mdiff_jax.training.reproduce_config import BLOCKS, PROFILES, apply_overrides, prepare_workdir, resolve_config
from mdiff_jax.training.reproduce_inputs import ReproductionInputs
from mdiff_jax.training.reproduce_stage import STAGE_FILE, StageLog

__all__ = ["BLOCKS", "PROFILES", "RESULTS_JSON", "RESULTS_MD", "STAGES", "STAGE_FILE", "Reproduction",
           "apply_overrides", "prepare_workdir", "resolve_config", "run_reproduction", "setup"]

STAGES = ("pretrain", "heads", "grpo", "table1", "table2", "table3", "tradeoff", "figures")
RESULTS_JSON, RESULTS_MD = "results.json", "results.md"


class Reproduction(ReproductionInputs):
    """The stages of one workdir (see the module docstring); :meth:`run` runs the missing ones."""

    def __init__(self, config, workdir):
        super().__init__(config, workdir)
        self.stages = StageLog()

    def stage(self, name: str, fn):
        """``fn(directory)``'s result, or the recorded one when the stage is complete (its ``stage.json``)."""
        return self.stages.run(name, self.dir(name), fn)

    def pretrain(self, directory: Path) -> dict:
        """Stage (a): the pre-training run in ``directory`` (or a copy of ``pretrain_from``); its summary's figures."""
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
        """Stage (b): the pre-trained head transferred to every head of ``strategies`` in ``directory``."""
        if (directory / "checkpoints").exists():  # a transfer interrupted before its stage record: redo it
            shutil.rmtree(directory)
        return run_dir.transfer_heads(self.dir("pretrain"), directory, list(self.config.strategies))

    def grpo(self, directory: Path) -> dict:
        """Stage (c): GRPO of the ``trained`` heads (explicit rewards) in ``directory``; each head's rewards, steps
        and velocities before and after."""
        from mdiff_jax.training.grpo_run import run_grpo

        summary = run_grpo(self.grpo_config(",".join(self.config.trained), "explicit"), self.dir("heads"), directory)
        keep = ("reward_before", "reward_after", "steps")
        strategies = {}
        for name, r in summary["strategies"].items():
            strategies[name] = {k: r[k] for k in keep}
            strategies[name].update(velocity_before=r["before"]["velocity"], velocity_after=r["after"]["velocity"])
        return {"strategies": strategies, "policy_epoch_steps": summary["policy_epoch_steps"]}

    def run(self) -> dict:
        """Runs the missing stages; writes and returns ``results.json``'s dict."""
        logging.info("reproduction (%s profile) in %s: stages %s", self.config.profile, self.workdir,
                     ", ".join(STAGES))
        start = time.perf_counter()
        pre = self.stage("pretrain", self.pretrain)
        self.stage("heads", self.heads)
        grpo = self.stage("grpo", self.grpo)
        table1 = self.stage("table1", partial(reproduce_tables.table1, self))
        table2 = self.stage("table2", partial(reproduce_tables.table2, self))
        table3 = self.stage("table3", partial(reproduce_curves.table3, self))
        tradeoff = self.stage("tradeoff", partial(reproduce_curves.tradeoff, self))
        figures = self.stage("figures", lambda d: reproduce_figures.figures(self, d, table3["rows"], tradeoff["rows"]))
        results = {"table1": table1["rows"], "table2": table2["rows"], "table3": table3["rows"],
                   "tradeoff": tradeoff["rows"]}
        if table3.get("speed_cost"):  # {} with fewer than two epochs, or not in the stage record
            results["table3_speed_cost"] = table3["speed_cost"]
        meta = dict(self._meta(table1, table2), pretrain=pre, grpo=grpo["strategies"], figures=figures,
                    stage_wall_s=dict(self.stages.wall), skipped_stages=list(self.stages.skipped),
                    wall_s=time.perf_counter() - start)
        return self._write_results(results, meta)

    def _meta(self, table1: dict, table2: dict) -> dict:
        """``results.json``'s ``meta``: the profile and every table's size (what the orderings' noise scale
        depends on)."""
        c, num_eval = self.config, len(self.data.eval)
        return {
            "profile": c.profile, "strategies": list(c.strategies),
            "table1_num_scenes": table1["num_scenes"], "table2_num_scenarios": table2["num_scenarios"],
            "table2_num_steps": int(c.table2.num_steps), "table2_plan_interval": int(c.table2.plan_interval),
            "table3_strategy": c.table3_strategy,
            "table3_num_scenes": min(int(c.table3.num_scenes), num_eval),
            "table3_num_scenarios": min(int(c.table3.num_scenarios), num_eval),
            "table3_epoch_steps": int(c.table3.epoch_steps),
            "tradeoff_strategy": c.tradeoff_strategy,
            "tradeoff_num_scenarios": min(int(c.tradeoff.num_scenarios), num_eval),
        }

    def _write_results(self, results: dict, meta: dict) -> dict:
        """``results`` with the orderings, the sweep's ranking and ``meta``, written to ``results.json`` and
        ``results.md``; returns ``results.json`` as read back."""
        from mdiff_jax.eval import reproduce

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
