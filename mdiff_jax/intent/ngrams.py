"""Hashed word n-grams of an utterance and of its last clause: the head's lexical input.

A mean-pooled sentence embedding is dominated by topic ("pace", "ice"), so a word that flips the meaning
("smoother pace", "quit braking") or a language MiniLM barely knows (German, French, Spanish, Chinese) is lost in
it. The head therefore also reads the words themselves: unigrams and bigrams of the normalised text
(:func:`mdiff_jax.intent.rules.normalise`; a Chinese character counts as a word, so Chinese gets character
bigrams), hashed into :data:`BUCKETS` rows of a learned table (:mod:`.head`). Nothing here lists phrases: which
n-gram means what is learnt from the training data.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence

import numpy as np

from mdiff_jax.intent import rules

BUCKETS = 1 << 18  # 262,144 rows: the 37,536 n-grams of the training data share 6 % of theirs
MAX_GRAMS = 64  # per text; an utterance of 30 words has 59
# A word: a CJK ideograph on its own, a run of letters, or a run of digits.
_WORD = re.compile(r"[\u3400-\u9fff\uf900-\ufaff]|[^\W\d_]+|\d+")


def words(text: str) -> list[str]:
    """The normalised words of a text, in order."""
    return _WORD.findall(rules.normalise(text))


def gram_ids(text: str) -> list[int]:
    """Bucket ids of the text's unigrams, then bigrams (at most :data:`MAX_GRAMS`; CRC-32, stable everywhere)."""
    tokens = words(text)
    grams = tokens + [f"{first} {second}" for first, second in zip(tokens, tokens[1:])]
    return [zlib.crc32(gram.encode("utf-8")) % BUCKETS for gram in grams[:MAX_GRAMS]]


def head_grams(texts: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``[n, 2, MAX_GRAMS]`` int32 bucket ids and float32 mask of each utterance (row 0) and its last clause (row 1)."""
    ids = np.zeros((len(texts), 2, MAX_GRAMS), np.int32)
    mask = np.zeros((len(texts), 2, MAX_GRAMS), np.float32)
    for row, text in enumerate(texts):
        for part, piece in enumerate((text, rules.last_clause(text))):
            found = gram_ids(piece)
            ids[row, part, : len(found)] = found
            mask[row, part, : len(found)] = 1.0
    return ids, mask
