"""The reproduction's stage (g): every GRPO'd head on a held-out scene, their speed / acceleration profiles
(:mod:`mdiff_jax.eval.figures`), the Table 3 trade-off plot (ours and the paper's) and the sweep's."""

from __future__ import annotations

from pathlib import Path

from mdiff_jax.training.reproduce_inputs import ReproductionInputs


def figures(inputs: ReproductionInputs, directory: Path, table3: dict, tradeoff: dict) -> dict:
    """The figures of ``table3``'s and ``tradeoff``'s rows and of the GRPO'd heads; returns {name: path}."""
    from mdiff_jax.data.loader import read_batch
    from mdiff_jax.eval import figures as plots
    from mdiff_jax.eval.reproduce import PAPER

    c = inputs.config
    config, params, eval_set, seed = inputs.model_config, inputs.params("grpo"), inputs.data.eval, int(c.seed)
    paths = {name: directory / f"{name}.png" for name in ("strategies", "profiles", "tradeoff", "tradeoff_paper")}
    plans = plots.plan_strategies(config, params, read_batch(eval_set, [0]), seed=seed)
    plots.save_strategies_plot(plots.load_scene_file(eval_set.files[0], config),
                               {name: plan[0] for name, plan in plans.items()}, paths["strategies"])
    count = min(int(c.figures.profile_scenes), len(eval_set))
    batches = (read_batch(eval_set, range(s, min(s + 16, count))) for s in range(0, count, 16))
    plots.save_profiles_plot(plots.strategy_profiles(config, params, batches, seed=seed), paths["profiles"],
                             title=f"Speed and acceleration over the plan: {count} held-out scenes, every "
                                   "head after GRPO")
    plots.save_tradeoff_plot(table3, paths["tradeoff"],
                             title=f"Reward design trade-off, {c.table3_strategy} head (Table 3)")
    plots.save_tradeoff_plot(PAPER["table3"], paths["tradeoff_paper"],
                             title="Reward design trade-off in the paper's Table 3 (nuPlan)")
    if tradeoff:
        paths["tradeoff_sweep"] = directory / "tradeoff_sweep.png"
        plots.save_tradeoff_plot(tradeoff, paths["tradeoff_sweep"],
                                 title=f"GRPO variants of the {c.tradeoff_strategy} head: "
                                       "behaviour shift against closed-loop score",
                                 legend="GRPO variant (points: steps)")
    return {name: str(path) for name, path in paths.items()}
