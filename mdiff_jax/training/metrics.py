"""Machine-readable run outputs (``metrics.jsonl`` with TensorBoard event files beside it, ``summary.json``) and a
console progress line."""

from __future__ import annotations

import json
import logging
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
    """Appends one JSON object per line to ``<workdir>/metrics.jsonl`` and (unless ``tensorboard=False``) the same
    scalars to a TensorBoard event file beside it.

    Every numeric value of a record with a ``step`` (booleans as 0 / 1, NaN kept) becomes a scalar under its key at
    that step, so ``tensorboard --logdir WORKDIR`` plots what the file holds; strings (``strategy``) are left out.
    The event file (``events.out.tfevents.*``, tensorboardX's format) is opened at the first :meth:`write` and
    flushed after each, so a running TensorBoard sees every record and a killed process loses none.

    On resume, call :meth:`truncate_after` with the restored step S: lines logged after the last checkpoint (by the
    run that was interrupted) are dropped, so the file reads as one uninterrupted run. An event file cannot be cut,
    so the resumed process writes a new one (files are read in name = creation order) that starts by hiding the
    interrupted run's points past S in both of TensorBoard's loaders:

    * a restart marker (``SessionLog.START``, what tensorboardX's ``purge_step`` writes) at the step L of the last
      line kept (S + 1 with none): the Python loader (``--load_fast=false``, ``EventAccumulator``) drops every
      earlier point at steps >= L;
    * that kept line again, at L: the default Rust data server ignores the marker but, per tag, drops the points at
      steps >= a step that arrives out of order, so the points of the tags of that line past L go.

    Either way TensorBoard shows the steps metrics.jsonl holds, the point at L once. The interrupted run's extra
    points stay in its old file for a reader that does neither (e.g. a plain record parser).
    """

    def __init__(self, workdir, name: str = "metrics.jsonl", tensorboard: bool = True):
        self.path = Path(workdir) / name
        self.tensorboard = tensorboard
        self._events = None  # the open event file writer (created by the first write)
        self._resume: tuple[int, dict | None] | None = None  # (marker step, kept line to write again)

    def truncate_after(self, step: int) -> None:
        self.close()  # the next write starts a new event file, with the marker
        keep = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    if json.loads(line).get("step", -1) <= step:
                        keep.append(line)
                except json.JSONDecodeError:  # a line cut by a kill
                    continue
            tmp = self.path.with_name(f".{self.path.name}.tmp")
            tmp.write_text("".join(f"{line}\n" for line in keep))
            os.replace(tmp, self.path)
        last = json.loads(keep[-1]) if keep else None
        self._resume = (int(last["step"]), last) if last and "step" in last else (int(step) + 1, None)

    def write(self, record: dict) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(_jsonable(record)) + "\n")
        if self.tensorboard and "step" in record:
            try:
                if self._events is None:
                    self._events = self._open()
            except ImportError as e:  # a missing viewer format must not stop a training run
                logging.warning("no TensorBoard event file (%s); metrics.jsonl is written", e)
                self.tensorboard = False
                return
            _write_scalars(self._events, _scalars(record), int(_scalar(record["step"])))

    def _open(self):
        if self._resume is None:
            return _open_events(self.path.parent)
        (marker, kept), self._resume = self._resume, None  # one marker: a later file must not hide this one's points
        events = _open_events(self.path.parent, marker)
        if kept is not None:
            _write_scalars(events, _scalars(kept), marker)
        return events

    def read(self) -> list[dict]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]

    def close(self) -> None:
        """Closes the event file (each write already flushed it; a later write opens a new one)."""
        if self._events is not None:
            self._events.close()
            self._events = None


def _scalars(record: dict) -> dict[str, float]:
    """A record's TensorBoard scalars: every value but ``step`` that is one number (also "nan" / "inf" as
    metrics.jsonl spells them)."""
    out = {}
    for key, value in record.items():
        if isinstance(value, str) and value in ("nan", "inf", "-inf"):
            value = float(value)
        value = _scalar(value)
        if key != "step" and value is not None:
            out[key] = value
    return out


def _scalar(value: Any) -> float | None:
    """A record value as TensorBoard's float, or None for what is not one number (strings, lists, dicts)."""
    if hasattr(value, "item") and getattr(value, "size", 2) == 1:
        value = value.item()
    if isinstance(value, (bool, int, float)):
        return float(value)
    return None


def _open_events(logdir: Path, purge_step: int | None = None):
    """A synchronous tensorboardX event file in ``logdir``, starting with a restart marker at ``purge_step``.

    tensorboardX's ``SummaryWriter`` writes through a queue and a daemon thread, so records still queued when the
    process ends are lost unless it is closed; the synchronous writer beneath it has no such window. The suffix
    (nanoseconds, pid) keeps two files of the same second distinct and in creation order.
    """
    from tensorboardX.event_file_writer import EventsWriter
    from tensorboardX.proto.event_pb2 import Event, SessionLog

    logdir.mkdir(parents=True, exist_ok=True)
    events = EventsWriter(str(logdir / "events"), filename_suffix=f".{time.time_ns()}.{os.getpid()}")
    if purge_step is not None:
        events.write_event(Event(wall_time=time.time(), step=purge_step,
                                 session_log=SessionLog(status=SessionLog.START)))
    events.flush()
    return events


def _write_scalars(events, scalars: dict[str, float], step: int) -> None:
    from tensorboardX.proto.event_pb2 import Event
    from tensorboardX.proto.summary_pb2 import Summary

    # Built directly, not with tensorboardX.summary.scalar: that renames tags and warns on every NaN.
    summary = Summary(value=[Summary.Value(tag=tag, simple_value=value) for tag, value in scalars.items()])
    events.write_event(Event(wall_time=time.time(), step=step, summary=summary))
    events.flush()


def write_scalars(logdir, scalars: dict[str, float], step: int = 0) -> Path:
    """Writes ``scalars`` ({tag: value}) at ``step`` to a new event file in ``logdir``; returns ``logdir``."""
    events = _open_events(Path(logdir))
    try:
        _write_scalars(events, {tag: float(v) for tag, v in scalars.items()}, step)
    finally:
        events.close()
    return Path(logdir)


def _latest_checkpoint_step(workdir) -> int:
    checkpoints = Path(workdir) / "checkpoints"
    if not checkpoints.is_dir():
        return 0
    return max((int(p.name) for p in checkpoints.iterdir() if p.name.isdigit()), default=0)


def evaluation_scalars(result: dict, prefix: str) -> dict[str, float]:
    """``{"<prefix>/<planner>/<metric>": value}`` for an evaluation result's planner rows.

    A row is a dict of numbers: at the top level it is named by its key (``log_replay``, ``expert``), one level
    down by its key, prefixed by the parent's unless that is ``strategies`` (``base``, ``log_replay_at_0.9``).
    Per-scenario lists and deeper tables (the failure breakdown) are not rows.
    """
    def is_row(v):
        return isinstance(v, dict) and bool(v) and all(_scalar(x) is not None for x in v.values())

    rows = {}
    for key, value in result.items():
        if is_row(value):
            rows[key] = value
        elif isinstance(value, dict) and value and all(is_row(v) for v in value.values()):
            rows.update({(name if key == "strategies" else f"{key}_{name}"): row for name, row in value.items()})
    return {f"{prefix}/{name}/{metric}": _scalar(v) for name, row in rows.items() for metric, v in row.items()}


def write_evaluation_events(out, result: dict, workdir=None, step: int | None = None) -> Path:
    """The evaluation ``result`` (written to the file ``out``) as TensorBoard scalars in a new event file in
    ``out``'s folder, named ``<out stem>/<planner>/<metric>`` (:func:`evaluation_scalars`), at the checkpoint
    ``step`` (default: the workdir's latest checkpoint; 0 without one), so evaluations of several checkpoints into
    one folder draw a curve per metric. Returns the folder."""
    if step is None:
        step = _latest_checkpoint_step(workdir) if workdir else 0
    out = Path(out)
    return write_scalars(out.parent, evaluation_scalars(result, out.stem), step)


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
