"""The reproduction's stage bookkeeping: a stage's ``stage.json`` marks it complete and records its result, so a
resumed run skips it (:class:`StageLog`); a stage's partial results are cached in files (:func:`cached`), so an
interrupted stage resumes at the next one."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from mdiff_jax.training.metrics import format_duration, write_json_atomic

STAGE_FILE = "stage.json"


class StageLog:
    """The stages of one run: each one's wall time (``wall``: its recorded one when skipped) and the ones found
    complete (``skipped``), in the order they ran."""

    def __init__(self):
        self.wall: dict[str, float] = {}
        self.skipped: list[str] = []

    def run(self, name: str, directory: Path, fn):
        """``fn(directory)``'s result, or the recorded one when the stage is complete (its ``stage.json``)."""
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


def cached(path: Path, fn):
    """A stage's partial result: read from ``path`` if written, else ``fn()`` written there."""
    if path.exists():
        return json.loads(path.read_text())
    write_json_atomic(path, fn(), sort_keys=False)
    return json.loads(path.read_text())
