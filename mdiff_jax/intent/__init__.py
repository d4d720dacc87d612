"""User-intent module: maps what the user says to one of the planner's strategy heads.

    >>> from mdiff_jax import intent
    >>> decision = intent.parse("I'm in a hurry but the roads are icy")
    >>> decision.strategy, decision.strategy_id()
    ('conservative', 2)

Backends (``backend=``):

* ``"embedding"`` (default, offline): all-MiniLM-L6-v2 in Flax + a trained MLP head (trained from the
  package's data on first use and cached, no weights committed) that reads each turn with the strategy in force and returns calibrated probabilities;
  below a confidence threshold the strategy in force is kept (``Decision.low_confidence``). See
  :mod:`mdiff_jax.intent.embedding`.
* ``"keyword"``: a hand-written cue lexicon under the general rules of :mod:`mdiff_jax.intent.rules` (baseline).
* ``"llm"``: any OpenAI-compatible chat-completions endpoint, prompted with ``prompt_v1.txt``; falls back to the
  embedding backend (with a logged warning) on any failure. Configured by ``MDIFF_LLM_BASE_URL``,
  ``MDIFF_LLM_MODEL`` and ``MDIFF_LLM_API_KEY``, or pass an :class:`~mdiff_jax.intent.llm.LLMBackend`.

A backend may also be passed as an object with ``decide(utterance, history, strategies) -> Decision``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

from mdiff_jax.config import DEFAULT_STRATEGIES
from mdiff_jax.intent import rules
from mdiff_jax.intent.decision import (
    BACKENDS,
    INTENT_LABELS,
    KNOWN_STRATEGIES,
    Decision,
    validate_history,
    validate_strategies,
    validate_utterance,
)

__all__ = [
    "BACKENDS",
    "DEFAULT_STRATEGIES",
    "Decision",
    "IntentBackend",
    "get_backend",
    "offline_backend",
    "parse",
    "validate_strategies",
]


class IntentBackend(Protocol):
    """What ``parse`` needs from a backend."""

    name: str

    def decide(self, utterance: str, history: Sequence[str], strategies: Sequence[str]) -> Decision:
        """Decides the strategy for the last turn of a (validated) conversation."""


class _OfflineBackend:
    """Adapts a reader of single utterances (the keyword baseline) to :class:`IntentBackend`."""

    def __init__(self, reader):
        self.reader = reader
        self.name = reader.name

    def decide(self, utterance: str, history: Sequence[str], strategies: Sequence[str]) -> Decision:
        return rules.decide(self.reader.read, self.name, utterance, history, strategies)


def offline_backend(reader) -> IntentBackend:
    """Wraps an object with ``name`` and ``read(utterance) -> rules.UtteranceReading`` (e.g.
    :class:`~mdiff_jax.intent.keyword.KeywordBackend`) as a backend for :func:`parse`, under the conversation rule
    of :mod:`mdiff_jax.intent.rules`."""
    return _OfflineBackend(reader)


def get_backend(name: str) -> IntentBackend:
    """Returns the backend called ``name`` (offline ones are created once and shared).

    Args:
        name: one of :data:`BACKENDS`.

    Returns:
        The backend.

    Raises:
        TypeError: when ``name`` is not a string.
        ValueError: when no backend has that name.
    """
    if not isinstance(name, str):
        raise TypeError(f"backend must be a name from {BACKENDS} or a backend object, got {name!r}")
    # Imports are deferred so that the keyword backend works without loading JAX models or the HTTP client.
    if name == "embedding":
        from mdiff_jax.intent import embedding  # pylint: disable=import-outside-toplevel

        return embedding.default_backend()
    if name == "keyword":
        from mdiff_jax.intent import keyword  # pylint: disable=import-outside-toplevel

        return offline_backend(keyword.KeywordBackend())
    if name == "llm":
        from mdiff_jax.intent import llm  # pylint: disable=import-outside-toplevel

        return llm.LLMBackend()
    raise ValueError(f"Unknown intent backend {name!r}; choose one of {BACKENDS}")


def parse(
    utterance: str,
    history: Sequence[str] = (),
    backend: str | IntentBackend = "embedding",
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
) -> Decision:
    """Maps what the user says to a strategy head.

    Args:
        utterance: the user's current words.
        history: the user's earlier turns in this conversation, oldest first. A turn with no new preference
            ("thanks", "ok", a destination) keeps the previous decision, and so does a turn the backend is unsure
            about (``decision.low_confidence``); "back to normal" returns to base.
        backend: a name from :data:`BACKENDS` or a backend object.
        strategies: the planner's head names in head order (``config.model.strategies``); must include "base".
            ``decision.strategy_id(strategies)`` is the head index.

    Returns:
        The decision: strategy name, confidence in [0, 1], a rationale and whether low confidence kept the
        previous strategy.

    Raises:
        TypeError: for a non-string utterance or history turn, a string passed as history, or a backend that is
            neither a name nor a backend object.
        ValueError: for an empty utterance or turn, an unknown or repeated strategy name, strategies without
            "base", or an unknown backend name.
    """
    strategies = validate_strategies(strategies)
    utterance = validate_utterance(utterance)
    history = validate_history(history)
    if isinstance(backend, str):
        chosen = get_backend(backend)
    elif callable(getattr(backend, "decide", None)):
        chosen = backend
    else:
        raise TypeError(f"backend must be a name from {BACKENDS} or an object with decide(), got {backend!r}")
    return chosen.decide(utterance, history, strategies)
