"""Machine-readable run outputs (``metrics.jsonl``, ``summary.json``) and a console progress line."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any


def _jsonable(value: Any) -> Any:
    """Numpy/JAX scalars become Python numbers; NaN and Inf become strings (JSON has no literal for them)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and getattr(value, "size", 2) == 1:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def write_json_atomic(path, obj: Any, sort_keys: bool = True) -> None:
    """Writes JSON to ``path`` via a temporary file and a rename, so readers never see half a file (keys sorted
    unless ``sort_keys`` is False: then in the dicts' order)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2, sort_keys=sort_keys) + "\n")
    os.replace(tmp, path)


class MetricsLog:
    """Appends one JSON object per line to ``<workdir>/metrics.jsonl``.

    On resume, call :meth:`truncate_after` with the restored step: lines logged after the last checkpoint (by the
    run that was interrupted) are dropped, so the file reads as one uninterrupted run.
    """

    def __init__(self, workdir, name: str = "metrics.jsonl"):
        self.path = Path(workdir) / name

    def truncate_after(self, step: int) -> None:
        if not self.path.exists():
            return
        keep = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line).get("step", -1) <= step:
                    keep.append(line)
            except json.JSONDecodeError:  # a line cut by a kill
                continue
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        tmp.write_text("".join(f"{line}\n" for line in keep))
        os.replace(tmp, self.path)

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(_jsonable(record)) + "\n")

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]


def format_duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class Progress:
    """Steps, rate and ETA for a console line; the rate excludes the first (compiling) step."""

    def __init__(self, total_steps: int, start_step: int = 0, examples_per_step: int = 1):
        self.total, self.start = total_steps, start_step
        self.examples_per_step = examples_per_step
        self._t0: float | None = None
        self._step0 = start_step

    def rate(self, step: int) -> float:
        """Steps per second since the first measured step."""
        now = time.perf_counter()
        if self._t0 is None:
            self._t0, self._step0 = now, step
            return float("nan")
        return (step - self._step0) / max(now - self._t0, 1e-9)

    def line(self, step: int, **values: float) -> str:
        rate = self.rate(step)
        eta = (self.total - step) / rate if rate and math.isfinite(rate) and rate > 0 else float("nan")
        shown = " ".join(f"{k} {v:.4g}" for k, v in values.items())
        rate_text = "" if not math.isfinite(rate) else (
            f" | {rate:.2f} steps/s, {rate * self.examples_per_step:.1f} ex/s | ETA {format_duration(eta)}")
        return f"step {step}/{self.total} ({100.0 * step / max(self.total, 1):.0f}%) {shown}{rate_text}"
