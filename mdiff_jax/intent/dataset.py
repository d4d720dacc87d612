"""Labelled utterance files: JSON lines ``{"text": ..., "strategy": ...}``.

Optional fields: ``"history"``, a list of earlier user turns (oldest first) for multi-turn examples;
``"no_preference": true`` for utterances that state no preference at all (greetings, thanks, bare destinations):
their strategy is still "base", but in a conversation they keep the previous decision; ``"current"``, on a line
with a history, the strategy that history left in force (training files: it makes the line a training triple);
``"category"``, a free-form tag (held-out sets: direct, negation, contrast, hedging, implicit, correction,
non_english) reported per category by ``experiments.eval_intent``; and ``"language"``, an ISO 639-1 code for
non-English lines.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Sequence

from mdiff_jax.intent.decision import KNOWN_STRATEGIES, NO_PREFERENCE

DATA_DIR = pathlib.Path(__file__).resolve().parent / "data"
TRAIN_PATH = DATA_DIR / "intent_train.jsonl"
HELDOUT_PATH = DATA_DIR / "intent_heldout.jsonl"
# A second blind set, written before the round-5 fixes and evaluated once after them; never trained on.
BLIND_V2_PATH = DATA_DIR / "blind_v2.jsonl"
# Written by hand before the first learned head was trained; scored once with it, then used for error analysis and
# model selection of the present head (never trained on; see data/README.md).
HELDOUT_V2_PATH = DATA_DIR / "heldout_v2.jsonl"
# Written by hand before the n-gram head's data and model were chosen; scored once with its first recipe, then
# used for error analysis of the present one (never trained on).
HELDOUT_V3_PATH = DATA_DIR / "heldout_v3.jsonl"
# Written by hand, unseen, before the present head's last data and settings; never tuned on.
HELDOUT_V5_PATH = DATA_DIR / "heldout_v5.jsonl"
# Chose hyper-parameters (with heldout_v2), then joined the final head's training data; see data/README.md.
DEV_PATH = DATA_DIR / "intent_dev.jsonl"
# Hand-written paraphrases by family (negation and contrast, situations, corrections, non-English, prohibitions and
# complaints, multi-turn drives, hedges and implicit situations): training only.
PARAPHRASE_PATHS = tuple(DATA_DIR / f"paraphrase_{name}.jsonl" for name in (
    "en_negation_contrast", "en_situations", "en_corrections", "foreign",
    "en_prohibitions", "en_turns", "en_hedged_implicit", "foreign_2"))
# What the default head trains on (the development file joined it once the settings were chosen), and what it
# must never see: sentences of the held-out files are dropped from every training source.
TRAINING_FILES = (TRAIN_PATH, *PARAPHRASE_PATHS, DEV_PATH)
HELDOUT_FILES = (HELDOUT_V5_PATH, HELDOUT_V3_PATH, HELDOUT_V2_PATH, HELDOUT_PATH, BLIND_V2_PATH)


class DatasetError(ValueError):
    """A labelled-utterance file has a malformed line; the message names the file and the line."""


@dataclasses.dataclass(frozen=True)
class LabelledUtterance:
    """One labelled example.

    Attributes:
        text: the utterance.
        strategy: the expected strategy name.
        no_preference: the utterance states no preference at all (implies strategy "base").
        line: 1-based line number in its file.
        history: earlier user turns, oldest first.
        category: the line's optional "category" tag ("" when absent).
        current: the strategy in force before ``text`` ("" when not written down).
        language: ISO 639-1 code of a non-English line ("" for English).
    """

    text: str
    strategy: str
    no_preference: bool
    line: int
    history: tuple[str, ...] = ()
    category: str = ""
    current: str = ""
    language: str = ""

    @property
    def intent_label(self) -> str:
        """The classifier's training label: the strategy, or "none" for a no-preference utterance."""
        return NO_PREFERENCE if self.no_preference else self.strategy


def load_labelled(
    path: str | os.PathLike[str], strategies: Sequence[str] = KNOWN_STRATEGIES
) -> list[LabelledUtterance]:
    """Reads a JSON-lines file of labelled utterances; blank lines are skipped.

    Args:
        path: the file.
        strategies: the strategy names a line may use.

    Returns:
        The examples in file order.

    Raises:
        FileNotFoundError: when the file does not exist.
        DatasetError: for invalid JSON, a non-object line, a missing or non-string "text"/"strategy", an empty
            text, an unknown strategy, a "history" that is not a list of non-empty strings, a no-preference line
            whose strategy is not "base", or a "current" that is not a strategy or comes without a history.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No such labelled-utterance file: {path}")
    examples = []
    with path.open(encoding="utf-8") as handle:
        for line_number, raw in enumerate(handle, start=1):
            if not raw.strip():
                continue
            where = f"{path}:{line_number}"
            try:
                row = json.loads(raw)
            except json.JSONDecodeError as error:
                raise DatasetError(f"{where}: invalid JSON ({error.msg})") from error
            if not isinstance(row, dict):
                raise DatasetError(f"{where}: expected a JSON object, got {type(row).__name__}")
            for key in ("text", "strategy"):
                if not isinstance(row.get(key), str):
                    raise DatasetError(f"{where}: missing or non-string field {key!r}")
            if not row["text"].strip():
                raise DatasetError(f"{where}: empty text")
            if row["strategy"] not in strategies:
                expected = tuple(strategies)
                raise DatasetError(f"{where}: unknown strategy {row['strategy']!r}; expected one of {expected}")
            no_preference = row.get("no_preference", False)
            if not isinstance(no_preference, bool) or (no_preference and row["strategy"] != "base"):
                raise DatasetError(f"{where}: 'no_preference' must be a boolean and only true for strategy 'base'")
            history = row.get("history", [])
            if not isinstance(history, list) or not all(isinstance(turn, str) and turn.strip() for turn in history):
                raise DatasetError(f"{where}: 'history' must be a list of non-empty strings")
            for key in ("category", "language"):
                if not isinstance(row.get(key, ""), str):
                    raise DatasetError(f"{where}: {key!r} must be a string")
            current = row.get("current", "")
            if "current" in row and (current not in strategies or not history):
                raise DatasetError(f"{where}: 'current' must be one of {tuple(strategies)} and needs a 'history'")
            examples.append(LabelledUtterance(row["text"], row["strategy"], no_preference, line_number, tuple(history),
                                              row.get("category", ""), current, row.get("language", "")))
    return examples
