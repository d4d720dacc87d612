r"""The paper's experiments at CPU scale: pre-training, head transfer, GRPO, Tables 1-3 and the figures.

    python -m experiments.reproduce --config=experiments/configs/repro_cpu.py --workdir=runs/repro [--quick] \
        [--config.quick.table2.num_scenarios=4]

``--quick`` uses the config's ``quick`` size profile (12-17 minutes on 2 CPU cores, half of it the pre-training)
instead of ``full`` (about an hour). Each stage runs in its own subdirectory of ``--workdir`` and is skipped when
complete, so running the same command again resumes. Writes ``results.json`` and ``results.md`` (the tables beside
the paper's numbers and the orderings checked) and ``figures/``. The stages live in
:mod:`mdiff_jax.training.reproduce_run`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from absl import app, flags, logging
from ml_collections import config_flags

from mdiff_jax.training.console import quiet_libraries
from mdiff_jax.training.reproduce_run import RESULTS_MD, setup

_CONFIG = config_flags.DEFINE_config_file("config", None, "reproduction config file", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "output directory (resumed if it holds a run of this config)")
_QUICK = flags.DEFINE_bool("quick", False, "use the config's quick size profile instead of the full one")
_XLA_CACHE = flags.DEFINE_string("xla_cache", "", "persistent XLA compilation cache directory (default: "
                                 "<workdir>/xla_cache; the stages compile the same programs several times)")
flags.mark_flags_as_required(["config", "workdir"])


def parse_flags(argv):
    """absl's flag parsing, with an unknown ``--config.FIELD`` override named instead of a traceback."""
    try:
        return app.parse_flags_with_usage(argv)
    except (AttributeError, KeyError) as e:  # ml_collections' error for a field the config does not have
        field = str(e.args[0] if e.args else e).strip("'\"")
        overrides = [a.split("=")[0] for a in argv[1:] if a.startswith("--config.")]
        print(f"reproduce: error: unknown config field '{field}' in {', '.join(overrides)}: an override must name "
              "a field of the --config file (e.g. --config.quick.table2.num_scenarios=4)", file=sys.stderr)
        sys.exit(2)


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {' '.join(argv[1:])}")
    quiet_libraries()
    import jax

    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", _XLA_CACHE.value or str(Path(_WORKDIR.value) / "xla_cache"))
    try:
        reproduction = setup(_CONFIG.value, _WORKDIR.value, quick=_QUICK.value)
    except (ValueError, FileExistsError, NotADirectoryError, FileNotFoundError) as e:
        print(f"reproduce: error: {e}", file=sys.stderr)
        sys.exit(1)
    results = reproduction.run()
    print((Path(_WORKDIR.value) / RESULTS_MD).read_text())
    print(json.dumps({"orderings": results["orderings"], "wall_s": results["meta"]["wall_s"]}, sort_keys=True))


if __name__ == "__main__":
    logging.set_verbosity(logging.INFO)
    app.run(main, flags_parser=parse_flags)
