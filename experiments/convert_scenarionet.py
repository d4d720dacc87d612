"""Converts ScenarioNet scene pickles (nuScenes, Waymo, nuPlan, ...) into planner scenes with ``sim_*`` records.

    python -m experiments.convert_scenarionet --src=../shared/data/scenarionet --out=/tmp/real --stride=10

``--src``: pickle files and / or directories of ``*.pkl`` (comma-separated). Every window (2 s past, 8 s future at
10 Hz, one every ``--stride`` steps) becomes ``OUT/{map_name}_{token}.npz``, validated against the data config;
each skipped window is logged with its reason. ``OUT/conversion_summary.json`` lists every file's windows and
skips, and the last line printed is a JSON summary (files, windows written, skipped by reason). The conversion
rules are documented in :mod:`mdiff_jax.data.scenarionet`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from absl import app, flags, logging

from mdiff_jax.data import scenarionet
from mdiff_jax.training.run_dir import data_layout

_SRC = flags.DEFINE_list("src", None, "ScenarioNet .pkl files or directories of them (comma-separated)")
_OUT = flags.DEFINE_string("out", None, "output directory for the npz scenes")
_STRIDE = flags.DEFINE_integer("stride", 10, "steps (0.1 s) between the current steps of consecutive windows",
                               lower_bound=1)
_SIM_FUTURE = flags.DEFINE_integer("sim_future", None, "steps after the current one kept in the sim_* log "
                                   "(default: future_len = 80; 150 gives nuPlan's 15 s closed-loop horizon but "
                                   "needs longer logs)")
_MIN_PAST = flags.DEFINE_integer("min_past_steps", None, "logged past frames (incl. the current one) a window "
                                 "needs (default: time_len = 21; e.g. 11 admits Waymo's 1.1 s-past scenes, the "
                                 "missing frames padded like agents first seen later)", lower_bound=1)
_CONFIG = flags.DEFINE_string("config", None, "experiment config file whose data sizes to use (default: the "
                              "reference sizes of mdiff_jax.config.data_config)")
_COMPRESS = flags.DEFINE_bool("compress", True, "deflate the npz members")


def main(argv):
    del argv
    if not _SRC.value or not _OUT.value:
        raise app.UsageError("--src and --out are required")
    cfg = data_layout(_CONFIG.value)
    files = scenarionet.source_files(_SRC.value)
    if not files:
        raise app.UsageError(f"no .pkl files in {_SRC.value}")
    out = Path(_OUT.value)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    reports = []
    for path in files:
        t0 = time.perf_counter()
        report = scenarionet.convert_file(path, out, cfg, stride=_STRIDE.value, sim_future=_SIM_FUTURE.value,
                                          min_past_steps=_MIN_PAST.value, compress=_COMPRESS.value)
        reports.append(report)
        logging.info("%s: %d windows written, %d skipped%s (%.1f s)", path.name, len(report.written),
                     len(report.skipped), f", FAILED {report.failure}: {report.detail}" if report.failure else "",
                     time.perf_counter() - t0)
    summary = scenarionet.summarize(reports)
    summary["seconds"] = round(time.perf_counter() - start, 1)
    summary["out"] = str(out)
    (out / "conversion_summary.json").write_text(
        json.dumps({"summary": summary, "files": [r.as_dict() for r in reports]}, indent=2) + "\n")
    print(json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
