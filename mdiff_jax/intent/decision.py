"""The intent module's result type, its label sets, and validation of what callers pass in."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from mdiff_jax.config import DEFAULT_STRATEGIES

# Strategies the intent module can name: the planner's heads in mdiff_jax.config.
KNOWN_STRATEGIES: tuple[str, ...] = DEFAULT_STRATEGIES
# Strategies that express a preference; "base" is the absence of one.
PREFERENCE_STRATEGIES: tuple[str, ...] = ("aggressive", "conservative", "comfortable")
# What one utterance can say. "none" means it states no new preference ("thanks", a bare destination): in a
# conversation the previous decision stands, on its own it means base. "base" is an explicit request for default
# driving ("back to normal", "drive as usual", "I'm not in a hurry").
NO_PREFERENCE = "none"
INTENT_LABELS: tuple[str, ...] = (NO_PREFERENCE, "base", *PREFERENCE_STRATEGIES)
BACKENDS: tuple[str, ...] = ("embedding", "keyword", "llm")


@dataclasses.dataclass(frozen=True)
class Decision:
    """Which strategy head the planner should use, and why.

    Attributes:
        strategy: a name from the strategies tuple passed to ``parse``.
        confidence: the backend's probability for that strategy, in [0, 1].
        rationale: a human-readable account of the cues and rules behind the choice.
        low_confidence: the backend's best strategy was below its confidence threshold, so the strategy in force
            before this turn was kept (the rationale says so); ``confidence`` is still that of ``strategy``.
    """

    strategy: str
    confidence: float
    rationale: str
    low_confidence: bool = False

    def __post_init__(self):
        if not isinstance(self.strategy, str) or not self.strategy:
            raise ValueError(f"Decision.strategy must be a non-empty string, got {self.strategy!r}")
        if isinstance(self.confidence, bool) or not 0.0 <= float(self.confidence) <= 1.0:
            raise ValueError(f"Decision.confidence must be a number in [0, 1], got {self.confidence!r}")
        if not isinstance(self.rationale, str):
            raise ValueError(f"Decision.rationale must be a string, got {type(self.rationale).__name__}")

    def strategy_id(self, strategies: Sequence[str] = DEFAULT_STRATEGIES) -> int:
        """The planner's head index for this decision: the strategy's position in ``strategies``.

        Args:
            strategies: the planner's head names, in head order (``config.model.strategies``).

        Returns:
            The index of ``self.strategy`` in ``strategies``.

        Raises:
            ValueError: when the planner has no head of that name.
        """
        strategies = tuple(strategies)
        if self.strategy not in strategies:
            raise ValueError(f"Strategy {self.strategy!r} is not among the planner's heads {strategies}")
        return strategies.index(self.strategy)


def validate_strategies(strategies: Sequence[str]) -> tuple[str, ...]:
    """Checks a strategies tuple and returns it as a tuple.

    Args:
        strategies: head names in head order; a subset of :data:`KNOWN_STRATEGIES` that contains "base",
            because base is where every utterance without a usable preference goes.

    Returns:
        The strategies as a tuple.

    Raises:
        TypeError: when it is a plain string or holds non-strings.
        ValueError: when it is empty, repeats a name, names an unknown strategy or lacks "base".
    """
    if isinstance(strategies, str) or not isinstance(strategies, Sequence):
        raise TypeError(f"strategies must be a sequence of strategy names, got {strategies!r}")
    strategies = tuple(strategies)
    if not strategies:
        raise ValueError("strategies must not be empty")
    for name in strategies:
        if not isinstance(name, str):
            raise TypeError(f"strategy names must be strings, got {name!r}")
    unknown = [name for name in strategies if name not in KNOWN_STRATEGIES]
    if unknown:
        raise ValueError(f"Unknown strategy name(s) {unknown}; known strategies are {KNOWN_STRATEGIES}")
    if len(set(strategies)) != len(strategies):
        raise ValueError(f"strategies repeats a name: {strategies}")
    if "base" not in strategies:
        raise ValueError(f"strategies must include 'base' (the fall-back head), got {strategies}")
    return strategies


def validate_utterance(utterance: object, what: str = "utterance") -> str:
    """Checks that an utterance is a non-blank string.

    Args:
        utterance: the value to check.
        what: how to name it in the error message.

    Returns:
        The utterance unchanged.

    Raises:
        TypeError: when it is not a string.
        ValueError: when it is empty or whitespace only.
    """
    if not isinstance(utterance, str):
        raise TypeError(f"{what} must be a string, got {type(utterance).__name__}: {utterance!r}")
    if not utterance.strip():
        raise ValueError(f"{what} must not be empty")
    return utterance


def validate_history(history: Sequence[str]) -> tuple[str, ...]:
    """Checks a conversation history (earlier user turns, oldest first).

    Args:
        history: earlier utterances.

    Returns:
        The history as a tuple.

    Raises:
        TypeError: when it is a plain string (a common slip for a one-turn history) or holds non-strings.
        ValueError: when a turn is empty.
    """
    if isinstance(history, str) or not isinstance(history, Sequence):
        raise TypeError(f"history must be a sequence of earlier utterances (oldest first), got {history!r}")
    return tuple(validate_utterance(turn, f"history[{index}]") for index, turn in enumerate(history))
