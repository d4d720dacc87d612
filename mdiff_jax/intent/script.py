"""A conversation over a drive: utterances said at given times, their decisions, and the per-step head schedule.

The spoken form is the ``--say`` spec of ``experiments.drive``: ``"t=SECONDS:WORDS"``, e.g.
``"t=0:I'm running late"`` or ``"t=4.5: it's starting to snow"`` (seconds since the start of the episode, a
non-negative number; the words after the first colon, surrounding spaces removed). Utterances are decided in time
order, each with the earlier ones as its history (:func:`mdiff_jax.intent.parse`), and every decision holds from
the first simulation step at or after its time until the next one. Before the first decision the planner uses
``base``.

    >>> utterances = [parse_say("t=0:Take me to the station"), parse_say("t=3:I'm late!")]
    >>> decisions = decide(utterances, backend="keyword")
    >>> [d.decision.strategy for d in decisions]
    ['base', 'aggressive']
    >>> schedule(decisions, num_steps=50, dt=0.1)[[0, 29, 30, 49]].tolist()
    [0, 0, 1, 1]
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Sequence

import numpy as np

from mdiff_jax import intent
from mdiff_jax.config import DEFAULT_STRATEGIES
from mdiff_jax.intent.decision import Decision

SAY_FORMAT = '"t=SECONDS:WORDS", e.g. "t=0:I\'m running late"'
_SPEC = re.compile(r"^\s*t\s*=\s*(?P<time>[^:]*?)\s*:(?P<text>.*)$", re.DOTALL)


class SayError(ValueError):
    """A malformed ``--say`` spec; the message quotes the spec and shows the expected form."""


@dataclasses.dataclass(frozen=True)
class Utterance:
    """What the user says and when.

    Attributes:
        time_s: seconds since the start of the episode.
        text: the words.
    """

    time_s: float
    text: str


@dataclasses.dataclass(frozen=True)
class TimedDecision:
    """An utterance, the decision it led to, and the simulation step from which that decision holds.

    Attributes:
        utterance: what was said and when.
        decision: the intent module's decision (strategy, confidence, rationale) given the earlier utterances.
        strategy_id: the decision's head index in the planner's strategies.
        backend: the backend that answered ("embedding", "keyword", "llm", or "embedding (llm fallback)").
    """

    utterance: Utterance
    decision: Decision
    strategy_id: int
    backend: str

    def to_json(self, dt: float) -> dict:
        """The log entry: utterance, time, the step it takes effect, strategy, id, confidence, rationale, backend."""
        return {
            "time_s": self.utterance.time_s,
            "step": first_step(self.utterance.time_s, dt),
            "utterance": self.utterance.text,
            "strategy": self.decision.strategy,
            "strategy_id": self.strategy_id,
            "confidence": round(float(self.decision.confidence), 4),
            "rationale": self.decision.rationale,
            "backend": self.backend,
        }


def parse_say(spec: str) -> Utterance:
    """Reads one ``"t=SECONDS:WORDS"`` spec.

    Args:
        spec: the flag value.

    Returns:
        The utterance.

    Raises:
        SayError: when the ``t=`` prefix or the colon is missing, the time is not a finite number >= 0, or there
            are no words; the message quotes ``spec``.
    """
    if not isinstance(spec, str):
        raise SayError(f"--say spec must be a string {SAY_FORMAT}, got {spec!r}")
    match = _SPEC.match(spec)
    if not match:
        raise SayError(f"--say spec {spec!r} is not of the form {SAY_FORMAT}")
    raw_time, text = match.group("time"), match.group("text").strip()
    try:
        time_s = float(raw_time)
    except ValueError:
        raise SayError(f"--say spec {spec!r}: the time {raw_time!r} is not a number of seconds") from None
    if not math.isfinite(time_s) or time_s < 0:
        raise SayError(f"--say spec {spec!r}: the time must be a finite number of seconds >= 0, got {raw_time!r}")
    if not text:
        raise SayError(f"--say spec {spec!r} has no words after the colon")
    return Utterance(time_s, text)


def parse_typed_line(line: str, previous_time_s: float | None, gap_s: float) -> Utterance | None:
    """Reads one line typed in interactive mode.

    A line may start with the ``--say`` prefix ``t=SECONDS:`` to give its time; without one it is said ``gap_s``
    seconds after the previous utterance (the first at 0 s).

    Args:
        line: what was typed.
        previous_time_s: the time of the previous utterance, None for the first.
        gap_s: the spacing of lines without a time.

    Returns:
        The utterance, or None for a blank line (the end of the conversation).

    Raises:
        SayError: for a malformed ``t=`` prefix, or a time before the previous utterance's.
    """
    if not line.strip():
        return None
    if _SPEC.match(line):
        utterance = parse_say(line)
    else:
        utterance = Utterance(0.0 if previous_time_s is None else previous_time_s + gap_s, line.strip())
    if previous_time_s is not None and utterance.time_s < previous_time_s:
        raise SayError(
            f"{line.strip()!r}: t={utterance.time_s:g} s is before the previous utterance (t={previous_time_s:g} s)"
        )
    return utterance


def in_time_order(utterances: Sequence[Utterance]) -> list[Utterance]:
    """Sorts by time; utterances at the same time keep their given order."""
    return sorted(utterances, key=lambda utterance: utterance.time_s)


def first_step(time_s: float, dt: float) -> int:
    """The first simulation step (at ``step * dt`` seconds) at or after ``time_s``."""
    return max(0, math.ceil(time_s / dt - 1e-9))


def answered_by(backend_name: str, decision: Decision) -> str:
    """Which backend produced a decision: the requested one, or the offline one an LLM failure fell back to."""
    if backend_name == "llm" and decision.rationale.startswith("LLM unavailable"):
        return "embedding (llm fallback)"
    return backend_name


class Conversation:
    """Decides utterances one at a time, each with the earlier ones as its history (the interactive drive)."""

    def __init__(
        self, backend: str | intent.IntentBackend = "embedding", strategies: Sequence[str] = DEFAULT_STRATEGIES
    ):
        """Creates an empty conversation.

        Args:
            backend: an intent backend name or object (:func:`mdiff_jax.intent.parse`).
            strategies: the planner's heads in head order (must include "base").
        """
        self.backend = intent.get_backend(backend) if isinstance(backend, str) else backend
        self.strategies = intent.validate_strategies(tuple(strategies))
        self.decisions: list[TimedDecision] = []

    def say(self, utterance: Utterance) -> TimedDecision:
        """Decides one utterance given everything said before it.

        Raises:
            ValueError: when it is earlier than the previous utterance (the history must be in time order).
        """
        if self.decisions and utterance.time_s < self.decisions[-1].utterance.time_s:
            previous = self.decisions[-1].utterance.time_s
            raise ValueError(f"{utterance.text!r} at t={utterance.time_s:g} s comes before the previous utterance "
                             f"(t={previous:g} s)")
        history = [timed.utterance.text for timed in self.decisions]
        decision = intent.parse(utterance.text, history, backend=self.backend, strategies=self.strategies)
        timed = TimedDecision(utterance, decision, decision.strategy_id(self.strategies),
                              answered_by(self.backend.name, decision))
        self.decisions.append(timed)
        return timed


def describe(timed: TimedDecision) -> str:
    """Two lines for a terminal: the time, strategy, confidence and backend, then the rationale."""
    decision = timed.decision
    return (f"  t={timed.utterance.time_s:g}s -> {decision.strategy} (confidence {decision.confidence:.2f}, "
            f"{timed.backend})\n     {decision.rationale}")


def converse(
    conversation: Conversation,
    read_line: Callable[[], str],
    write: Callable[[str], None],
    gap_s: float,
) -> list[TimedDecision]:
    """The interactive conversation: reads lines until a blank one or end of input, deciding each as it comes.

    Each line is said at its ``t=SECONDS:`` prefix or ``gap_s`` after the previous line (:func:`parse_typed_line`);
    a malformed prefix or a time going backwards is reported through ``write`` and the line is asked again.

    Args:
        conversation: where the decisions accumulate.
        read_line: returns the next typed line; raises ``EOFError`` at the end of input (like ``input``).
        write: shows one message (the decision and its rationale, or an error).
        gap_s: seconds between lines typed without a time.

    Returns:
        The conversation's decisions.
    """
    previous = conversation.decisions[-1].utterance.time_s if conversation.decisions else None
    while True:
        try:
            line = read_line()
        except EOFError:
            break
        try:
            utterance = parse_typed_line(line, previous, gap_s)
        except SayError as error:
            write(f"  ! {error}; try again")
            continue
        if utterance is None:
            break
        write(describe(conversation.say(utterance)))
        previous = utterance.time_s
    return conversation.decisions


def decide(
    utterances: Sequence[Utterance],
    backend: str | intent.IntentBackend = "embedding",
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
) -> list[TimedDecision]:
    """Decides every utterance in time order, each with the earlier utterances as its history.

    Args:
        utterances: what was said and when (any order; equal times keep their order).
        backend: an intent backend name or object (:func:`mdiff_jax.intent.parse`).
        strategies: the planner's heads in head order (must include "base").

    Returns:
        One timed decision per utterance, in time order.
    """
    conversation = Conversation(backend, strategies)
    for utterance in in_time_order(utterances):
        conversation.say(utterance)
    return conversation.decisions


def schedule(
    decisions: Sequence[TimedDecision],
    num_steps: int,
    dt: float,
    initial_id: int = DEFAULT_STRATEGIES.index("base"),
) -> np.ndarray:
    """The strategy id of every simulation step.

    Args:
        decisions: timed decisions (any order; later times win, and at equal times the later one in the list).
        num_steps: the episode's steps.
        dt: seconds per step.
        initial_id: the head before the first decision (base).

    Returns:
        ``[num_steps]`` int32 head ids: each decision holds from :func:`first_step` of its time on.

    Raises:
        ValueError: when a decision comes at or after the end of the episode (it could not change anything).
    """
    ids = np.full(num_steps, initial_id, np.int32)
    for timed in sorted(decisions, key=lambda timed: timed.utterance.time_s):
        step = first_step(timed.utterance.time_s, dt)
        if step >= num_steps:
            raise ValueError(
                f"utterance {timed.utterance.text!r} at t={timed.utterance.time_s:g} s comes after the end of the "
                f"episode ({num_steps} steps of {dt:g} s = {num_steps * dt:g} s)"
            )
        ids[step:] = timed.strategy_id
    return ids


def switches(ids: np.ndarray) -> list[tuple[int, int]]:
    """``(step, new id)`` wherever the schedule changes head, after step 0."""
    ids = np.asarray(ids)
    changed = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    return [(int(step), int(ids[step])) for step in changed]
