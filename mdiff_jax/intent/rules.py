"""General rules shared by the offline backends; no phrase lists (the meaning of words is learnt or, for the
keyword baseline, in its lexicon).

1. Contractions are spelt out ("n't" -> " not"), so that a lexicon sees one form of a negation.
2. Contrast scope: in "X, but Y" the part after the last clause boundary (punctuation or a contrast conjunction)
   is the one a correction or contrast puts in force. The embedding head reads it as a second input
   (:func:`last_clause`); the keyword baseline lets the last part that states a preference win.
3. Safety priority (the paper's): for the keyword baseline, a conservative part beats an aggressive one anywhere.
4. Conversation: a turn that states no preference keeps the strategy in force; a strategy the planner has no head
   for becomes base.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Sequence

import numpy as np

from mdiff_jax.intent.decision import INTENT_LABELS, NO_PREFERENCE, Decision

# Clause boundaries: punctuation, and the coordinating/concessive conjunctions of English (a closed word class).
_BOUNDARY = re.compile(r"[,;:.!?\u3002\uff0c]+\s*|\s(?:but|however|though|although|yet)\s", re.IGNORECASE)


def normalise(text: str) -> str:
    """Lower-case, one apostrophe, "n't" and "'m/'re" spelt out (rule 1)."""
    text = text.lower().replace("\u2019", "'")
    text = re.sub(r"\bcan't\b", "can not", re.sub(r"\bwon't\b", "will not", text))
    text = re.sub(r"n't\b", " not", text)
    text = re.sub(r"'m\b", " am", re.sub(r"'re\b", " are", text))
    return re.sub(r"\s+", " ", text).strip()


def clauses(text: str) -> list[str]:
    """The parts of an utterance between clause boundaries (rule 2), in order; never empty."""
    parts = [part.strip() for part in _BOUNDARY.split(text) if part and part.strip()]
    return parts or [text]


def last_clause(text: str) -> str:
    """The part after the last clause boundary (rule 2)."""
    return clauses(text)[-1]


@dataclasses.dataclass(frozen=True)
class UtteranceReading:
    """What one utterance says: a label of INTENT_LABELS ("none" = no new preference), its probability, why."""

    label: str
    confidence: float
    explanation: str


def read_utterance(utterance: str, scorer: Callable[[Sequence[str]], np.ndarray],
                   evidence: Callable[[str], str] | None = None) -> UtteranceReading:
    """Scores each clause and combines them by rules 2 and 3 (the keyword baseline)."""
    parts = clauses(utterance)
    rows = np.asarray(scorer(parts))
    labels = [INTENT_LABELS[int(np.argmax(row))] for row in rows]
    notes = [f"'{part}' -> {label}" + (f" [{evidence(part)}]" if evidence and evidence(part) else "")
             for part, label in zip(parts, labels)]
    stated = [index for index, label in enumerate(labels) if label != NO_PREFERENCE]
    if not stated:
        return UtteranceReading(NO_PREFERENCE, float(rows[:, 0].min()), "; ".join(notes) + ". No preference stated")
    chosen, rule = stated[-1], "last stated part"
    if "aggressive" in labels and "conservative" in labels:
        chosen, rule = labels.index("conservative"), "safety before time pressure"
    probability = float(rows[chosen].max())
    return UtteranceReading(labels[chosen], probability, "; ".join(notes) + f". Chosen: {rule}")


def decide(read: Callable[[str], UtteranceReading], backend_name: str, utterance: str, history: Sequence[str],
           strategies: Sequence[str]) -> Decision:
    """Folds a conversation of utterance readings (rule 4) and maps the outcome onto the planner's heads."""
    strategy, confidence, reason = "base", 1.0, "default driving"
    for turn, text in enumerate((*history, utterance), start=1):
        reading = read(text)
        if reading.label == NO_PREFERENCE:
            reason = f"{reading.explanation}; keeping {strategy}" + (f" (turn {turn})" if history else "")
            continue
        strategy, confidence, reason = reading.label, reading.confidence, reading.explanation
    if strategy not in strategies:
        reason, strategy = f"{reason}; the planner has no {strategy} head, so base", "base"
    return Decision(strategy, min(max(confidence, 0.0), 1.0), f"[{backend_name}] {reason}")
