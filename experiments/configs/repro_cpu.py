"""The paper's experiments at CPU scale (``experiments.reproduce``): Tables 1-3 and the figures on synthetic scenes.

    python -m experiments.reproduce --config=experiments/configs/repro_cpu.py --workdir=runs/repro [--quick]

The shared settings are top-level fields; the sizes are in two blocks of the same shape, ``full`` (about an hour
from nothing on a 2-core VM) and ``quick`` (``--quick``: a pipeline check, about 15 minutes from nothing on that VM, half of
it the pre-training). Override a size in the block the run uses, e.g.
``--config.quick.table2.num_scenarios=4``. The pre-training and GRPO hyper-parameters are those of
``pretrain_config`` and ``grpo_config`` (``tiny`` and ``grpo_tiny``); a block's ``pretrain`` / ``grpo`` entries are
overrides of those files' fields (a field they do not have is an error).
"""

import ml_collections


def _profile(*, pretrain: dict, grpo: dict, table1: dict, table2: dict, table3: dict, tradeoff: dict,
             figures: dict) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict({"pretrain": pretrain, "grpo": grpo, "table1": table1, "table2": table2,
                                      "table3": table3, "tradeoff": tradeoff, "figures": figures})


def _safety(strategy: str, factor: float) -> dict:
    """The explicit design's safety weights of ``strategy`` scaled by ``factor`` (a variant's override)."""
    from mdiff_jax.rl.config import EXPLICIT_WEIGHTS, SAFETY_TERMS

    weights = EXPLICIT_WEIGHTS[strategy]
    return {"grpo": {"rewards": {"explicit": {strategy: {t: factor * weights[t] for t in SAFETY_TERMS}}}}}


def get_config():
    c = ml_collections.ConfigDict()
    c.pretrain_config = "experiments/configs/tiny.py"  # stage a: the single-head model, data and training
    # A finished pre-training run of exactly that config (every field, e.g. the README's main job runs/tiny) to
    # copy as stage a instead of training again; "" trains.
    c.pretrain_from = ""
    c.grpo_config = "experiments/configs/grpo_tiny.py"  # stages c and f: the GRPO hyper-parameters
    c.strategies = ("base", "aggressive", "conservative", "comfortable")  # stage b: the heads, in strategy-id order
    c.trained = ("aggressive", "conservative", "comfortable")  # stage c: GRPO'd one after another (explicit rewards)
    c.table3_strategy = "conservative"  # the paper's Table 3 head (its average speed goes down with training)
    c.table3_designs = ("explicit", "implicit")  # grpo.rewards.design of the two Table 3 runs
    c.seed = 0  # planner noise of the evaluations
    # Stage tradeoff (beyond the paper): GRPO variants of one head, explicit rewards, each a set of
    # overrides of the grpo_config file, scored like Table 3 (open-loop average speed, closed-loop score) after each
    # of the profile's tradeoff.steps GRPO steps. The reference, "grpo_tiny", is the file as it is: the ranking keeps
    # each variant's largest shift within the reference's score loss.
    c.tradeoff_strategy = "aggressive"
    c.tradeoff_reference = "grpo_tiny"
    c.tradeoff_variants = {
        "grpo_tiny": {},
        "kl_weak": {"grpo": {"kl_beta": 0.03}},  # beta KL(pi_theta || pi_ref), pi_ref the transferred head
        "kl_strong": {"grpo": {"kl_beta": 0.3}},  # 3.0 froze the head
        "per_step_ratio": {"grpo": {"ratio": "per_step", "eta": 1.0}},  # DDPO / Flow-GRPO ratio (needs eta > 0)
        "safety_x3": _safety(c.tradeoff_strategy, 3.0),  # collision / off-road / speeding weights x3
        "safety_off": _safety(c.tradeoff_strategy, 0.0),
        "lr_x3": {"grpo": {"learning_rate": 3e-3}},  # fewer, larger steps (the step count is the curve)
    }
    # Sizes. table1.num_scenes / table3.num_scenes: open-loop held-out scenes (paper: 2,000 and 500); table2 /
    # table3 num_scenarios: closed-loop scenarios (paper: nuPlan val14 and 100). num_steps: simulated 0.1 s steps
    # (149 = 15 s); plan_interval 5: a new plan every 0.5 s (the paper's planning cycle). table3.epochs: Table 3's
    # epochs of table3.epoch_steps GRPO steps each (0 = the transferred head); 20 epochs of 8 steps span the 160
    # steps every head trains for (the paper's epoch is a pass over its data, ~500 of our steps). Its closed loop is
    # table2's (non-reactive, num_steps, plan_interval, batch_size).
    c.full = _profile(
        # tiny as it is (2,000 scenes, 1,000 steps), 500 held out (Table 3's 500). A 2,000-step pre-training
        # left GRPO's 40 steps unable to move the heads: every held-out reward fell.
        pretrain={"data": {"num_eval": 500}},
        grpo={},  # grpo_tiny as it is: 160 steps per strategy
        table1={"num_scenes": 500, "batch_size": 16},
        table2={"num_scenarios": 100, "num_steps": 149, "plan_interval": 5, "batch_size": 20,
                "modes": ("nonreactive", "reactive")},
        table3={"epochs": (0, 3, 5, 10, 15, 20), "epoch_steps": 8, "num_scenes": 500, "num_scenarios": 100},
        tradeoff={"steps": (40, 80, 160), "num_scenes": 500, "num_scenarios": 100},
        figures={"profile_scenes": 64},
    )
    # quick: the README's tiny pre-training as it is (about 7 of the 15 minutes from nothing on a 2-core VM),
    # grpo_tiny's 160 steps per head, and small evaluation sets.
    c.quick = _profile(
        pretrain={},
        grpo={"eval": {"sde_samples": 0}},
        table1={"num_scenes": 100, "batch_size": 20},
        table2={"num_scenarios": 8, "num_steps": 80, "plan_interval": 5, "batch_size": 8,
                "modes": ("nonreactive", "reactive")},
        table3={"epochs": (0, 5, 10, 20), "epoch_steps": 8, "num_scenes": 100, "num_scenarios": 8},
        tradeoff={"steps": (), "num_scenes": 100, "num_scenarios": 16},  # () skips the sweep
        figures={"profile_scenes": 16},
    )
    return c
