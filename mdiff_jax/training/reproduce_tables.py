"""The reproduction's stages (d) and (e): paper Table 1 (open-loop motion statistics per head) and Table 2
(closed-loop score per head, non-reactive and reactive, with the baselines), of the GRPO run's heads on the
pre-training run's held-out scenes."""

from __future__ import annotations

import logging
from pathlib import Path

from mdiff_jax.training.metrics import write_json_atomic
from mdiff_jax.training.reproduce_inputs import ReproductionInputs
from mdiff_jax.training.reproduce_stage import cached


def table1(inputs: ReproductionInputs, directory: Path) -> dict:
    """Table 1's rows and scene count; writes ``open_loop.json`` and ``table1.md`` to ``directory``."""
    from mdiff_jax.eval import open_loop
    from mdiff_jax.eval.reproduce import table1_rows

    t1 = inputs.config.table1
    result = open_loop.evaluate_open_loop(inputs.model_config, inputs.params("grpo"), inputs.data.eval,
                                          num=int(t1.num_scenes),
                                          batch_size=int(t1.batch_size), seed=int(inputs.config.seed))
    write_json_atomic(directory / "open_loop.json", result)
    (directory / "table1.md").write_text(open_loop.table1_markdown(result))
    return {"rows": table1_rows(result), "num_scenes": result["num_scenes"]}


def table2(inputs: ReproductionInputs, directory: Path) -> dict:
    """Table 2's rows per mode and scenario count; each mode's evaluation is cached in ``<mode>.json``, its table
    written to ``<mode>.md``."""
    from mdiff_jax.eval import closed_loop_eval
    from mdiff_jax.eval.reproduce import table2_rows

    t2 = inputs.config.table2
    rows, count = {}, None
    for mode in t2.modes:
        def evaluate(mode=mode):
            logging.info(" closed loop, %s agents", mode)
            return inputs.closed_loop(inputs.model_config, inputs.params("grpo"), int(t2.num_scenarios),
                                      mode == "reactive")

        result = cached(directory / f"{mode}.json", evaluate)
        (directory / f"{mode}.md").write_text(closed_loop_eval.markdown_table(result))
        rows[mode], count = table2_rows(result), result["num_scenarios"]
    return {"rows": rows, "num_scenarios": count}
