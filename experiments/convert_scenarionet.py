"""Converts ScenarioNet scene pickles (nuScenes, Waymo, nuPlan, ...) into planner scenes with ``sim_*`` records.

    python -m experiments.convert_scenarionet --src=../shared/data/scenarionet --out=/tmp/real --stride=10
    python -m experiments.convert_scenarionet --src=../shared/data/scenarionet --validate --report=/tmp/check.json

``--src``: pickle files, ScenarioNet databases (a directory with ``dataset_summary.pkl`` and
``dataset_mapping.pkl``, its scenes in worker subfolders) and / or directories of ``*.pkl`` (comma-separated). Every
window (2 s past, 8 s future at 10 Hz, one every ``--stride`` steps) becomes ``OUT/{map_name}_{token}.npz``,
validated against the data config; each skipped window is logged with its reason. ``OUT/conversion_summary.json``
lists every file's windows, skips and repaired frames, a table per scene is printed, and the last line printed is a
JSON summary (files, windows written, skipped by reason, frames repaired / dropped). ``--validate`` converts and
checks every window without writing any scene: the table goes to the console and the per-scene report to
``--report`` (default ``OUT/validation_report.json``). The conversion rules are documented in
:mod:`mdiff_jax.data.scenarionet`, the repair of impossible frames in :mod:`mdiff_jax.data.glitches`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from absl import app, flags, logging

from mdiff_jax.data import scenarionet
from mdiff_jax.training.run_dir import data_layout

_SRC = flags.DEFINE_list("src", None, "ScenarioNet .pkl files, databases or directories of them (comma-separated)")
_OUT = flags.DEFINE_string("out", None, "output directory for the npz scenes")
_VALIDATE = flags.DEFINE_bool("validate", False, "convert and check every window but write no scene; report per "
                              "scene what was kept, repaired and dropped")
_REPORT = flags.DEFINE_string("report", None, "JSON report path (default: OUT/validation_report.json with "
                              "--validate, OUT/conversion_summary.json otherwise)")
_STRIDE = flags.DEFINE_integer("stride", 10, "steps (0.1 s) between the current steps of consecutive windows",
                               lower_bound=1)
_SIM_FUTURE = flags.DEFINE_integer("sim_future", None, "steps after the current one kept in the sim_* log "
                                   "(default: future_len = 80; 150 gives nuPlan's 15 s closed-loop horizon but "
                                   "needs longer logs)")
_MIN_PAST = flags.DEFINE_integer("min_past_steps", None, "logged past frames (incl. the current one) a window "
                                 "needs (default: time_len = 21, except at the source's own current_time_index, "
                                 "e.g. Waymo's 1.1 s past; missing frames are padded as invalid, zeros)",
                                 lower_bound=1)
_CONFIG = flags.DEFINE_string("config", None, "experiment config file whose data sizes to use (default: the "
                              "reference sizes of mdiff_jax.config.data_config)")
_COMPRESS = flags.DEFINE_bool("compress", True, "deflate the npz members")


def _counts(counts: dict[str, int]) -> str:
    return " ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "-"


def _frames(report: scenarionet.FileReport, action: str) -> str:
    parts = [f"{who}: {_counts(c)}" for who, c in report.frame_counts(action).items() if c]
    return "; ".join(parts) or "-"


def table(reports: list[scenarionet.FileReport]) -> str:
    """One row per scene: windows kept, dropped (by reason), frames repaired and dropped, short-past windows."""
    header = ("scene", "dataset", "steps", "kept", "short past", "dropped windows", "repaired frames",
              "dropped frames")
    rows = [header]
    for r in reports:
        reasons: dict[str, int] = {}
        for skip in r.skipped:
            reasons[skip.reason] = reasons.get(skip.reason, 0) + 1
        dropped = f"FAILED {r.failure}: {r.detail}" if r.failure else _counts(reasons)
        rows.append((Path(r.path).name, r.dataset or "-", str(r.steps), str(len(r.kept)), str(r.short_past), dropped,
                     _frames(r, "repaired"), _frames(r, "dropped")))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def main(argv):
    del argv
    if not _SRC.value:
        raise app.UsageError("--src is required")
    if not _OUT.value and not (_VALIDATE.value and _REPORT.value):
        raise app.UsageError("--out is required (or, with --validate, --report)")
    cfg = data_layout(_CONFIG.value)
    files = scenarionet.source_files(_SRC.value)
    if not files:
        raise app.UsageError(f"no .pkl files in {_SRC.value}")
    out = Path(_OUT.value) if _OUT.value else None
    if out is not None and not _VALIDATE.value:
        out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    reports = []
    for path in files:
        t0 = time.perf_counter()
        report = scenarionet.convert_file(path, out, cfg, stride=_STRIDE.value, sim_future=_SIM_FUTURE.value,
                                          min_past_steps=_MIN_PAST.value, compress=_COMPRESS.value,
                                          write=not _VALIDATE.value)
        reports.append(report)
        logging.info("%s: %d windows kept, %d skipped%s (%.1f s)", path.name, len(report.kept),
                     len(report.skipped), f", FAILED {report.failure}: {report.detail}" if report.failure else "",
                     time.perf_counter() - t0)
    summary = scenarionet.summarize(reports)
    summary["seconds"] = round(time.perf_counter() - start, 1)
    summary["out"] = None if _VALIDATE.value else str(out)
    default = "validation_report.json" if _VALIDATE.value else "conversion_summary.json"
    report_path = Path(_REPORT.value) if _REPORT.value else out / default
    report_path.parent.mkdir(parents=True, exist_ok=True)
    report_path.write_text(json.dumps({"summary": summary, "files": [r.as_dict() for r in reports]}, indent=2) + "\n")
    print(table(reports))
    print(f"report: {report_path}")
    print(json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
