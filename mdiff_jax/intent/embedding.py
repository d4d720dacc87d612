"""Offline default backend: all-MiniLM-L6-v2 sentence embeddings, hashed word n-grams and a trained head
(:mod:`.head`).

Each turn of a conversation is embedded twice, whole and its last clause (the general contrast-scope rule of
:mod:`mdiff_jax.intent.rules`; no phrase lists), and read by the head together with its n-grams
(:mod:`.ngrams`) and the strategy in force before it, so negation, contrast, hedging, implicit situations,
corrections and other languages are all learnt from data (:mod:`mdiff_jax.intent.generate`,
:mod:`mdiff_jax.intent.generate_foreign` and the hand-written files of ``dataset.TRAINING_FILES``).
No weights are committed: the first use trains the head from the package's data (deterministic, about two minutes
on two CPU cores, nothing downloaded) and caches it (``$MDIFF_CACHE_DIR``, default ``~/.cache/mdiff_jax``) under a
key of everything it is built from; ``python -m experiments.train_intent`` builds it ahead and reports its figures.

Low confidence. The head's probabilities are temperature-calibrated; when the best strategy for a turn is below
:data:`KEEP_THRESHOLD`, the strategy in force is kept and the decision says so (``Decision.low_confidence``).
"""

from __future__ import annotations

import collections
import functools
import hashlib
import logging
import os
import pathlib
from collections.abc import Sequence

import numpy as np

from mdiff_jax.intent import dataset, minilm, ngrams, rules
from mdiff_jax.intent.decision import KNOWN_STRATEGIES, Decision
from mdiff_jax.intent.head import Head

# What the default head is built from: a change to any of these builds a new head under a new cache key.
_HEAD_SOURCES = ("generate.py", "generate_foreign.py", "training.py", "head.py", "ngrams.py", "rules.py", "dataset.py",
                 *(f"data/{path.name}" for path in (*dataset.TRAINING_FILES, *dataset.HELDOUT_FILES)))
# Below this calibrated probability a turn does not change the strategy: under 0.5 the head is more likely wrong
# than right about the new strategy, and keeping the current one is the safer default. Not tuned on any data.
KEEP_THRESHOLD = 0.5
_EMBEDDING_CACHE_SIZE = 8192  # about 12 MB of 384-d float32 vectors


def head_inputs(texts: Sequence[str], encode) -> np.ndarray:
    """``[n, 768]`` head inputs: the embedding of each utterance and of its last clause."""
    texts = list(texts)
    return np.concatenate([encode(texts), encode([rules.last_clause(text) for text in texts])], axis=1)


def default_head_path() -> pathlib.Path:
    """Where the default head is cached: ``$MDIFF_CACHE_DIR/intent/head_<key>.npz`` (default cache dir
    ``~/.cache/mdiff_jax``), the key a hash of the files it is built from."""
    digest = hashlib.sha256()
    for name in _HEAD_SOURCES:
        digest.update(name.encode() + b"\0" + (pathlib.Path(__file__).parent / name).read_bytes())
    root = pathlib.Path(os.environ.get("MDIFF_CACHE_DIR", pathlib.Path.home() / ".cache" / "mdiff_jax"))
    return root / "intent" / f"head_{digest.hexdigest()[:16]}.npz"


def build_default_head(path: pathlib.Path | None = None) -> pathlib.Path:
    """Trains the default head and writes it to ``path`` (default: the cache), atomically."""
    from mdiff_jax.intent import training  # training reads this module's head_inputs

    path = pathlib.Path(path or default_head_path())
    trained, _ = training.build_head()
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    trained.save(partial)
    os.replace(partial, path)  # two processes building at once each write whole files
    return path


@functools.lru_cache(maxsize=4)
def load_head(path: str | None = None) -> Head:
    """A head written by ``Head.save``, loaded once per path; by default the cached default head, trained first
    where the cache lacks it."""
    if path is None:
        cached = default_head_path()
        if not cached.is_file():
            logging.warning("intent: training the default head into %s (once, about two minutes)", cached)
            build_default_head(cached)
        path = str(cached)
    return Head.load(path)


class EmbeddingBackend:
    """MiniLM embedding + learned head over a conversation (see the module docstring)."""

    name = "embedding"

    def __init__(self, encoder: minilm.MiniLMEncoder | None = None, head: Head | None = None,
                 threshold: float = KEEP_THRESHOLD):
        """Creates the backend.

        Args:
            encoder: sentence encoder; defaults to the shared MiniLM encoder.
            head: the trained head; defaults to the cached default head (:func:`load_head`).
            threshold: calibrated probability a new strategy needs to replace the current one.

        Raises:
            ValueError: when the threshold is outside [0, 1].
        """
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {threshold}")
        self.encoder = encoder or minilm.default_encoder()
        self.head = head or load_head()
        self.threshold = threshold
        self._cache: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()

    def embed(self, texts: Sequence[str]) -> np.ndarray:
        """Embeds texts, reusing earlier results (a conversation re-reads its history every turn)."""
        texts = list(texts)
        if not texts:
            return np.zeros((0, self.encoder.embedding_dim), np.float32)
        missing = list(dict.fromkeys(text for text in texts if text not in self._cache))
        fresh = dict(zip(missing, self.encoder.encode(missing)))
        # Gather before caching, so that evicting old entries cannot remove a vector this call still needs.
        vectors = np.stack([fresh[text] if text in fresh else self._cache[text] for text in texts])
        for text, vector in fresh.items():
            self._cache[text] = vector
            if len(self._cache) > _EMBEDDING_CACHE_SIZE:
                self._cache.popitem(last=False)
        return vectors

    def warm(self, utterances: Sequence[str]) -> None:
        """Embeds many utterances (and their last clauses) in one batched pass, for bulk evaluation."""
        self.embed([*utterances, *(rules.last_clause(text) for text in utterances)])

    def probabilities(self, text: str, current: str) -> tuple[np.ndarray, float]:
        """Calibrated ``[4]`` probabilities over KNOWN_STRATEGIES after ``text`` said in ``current``, and p(keep)."""
        inputs = head_inputs([text], self.embed)
        current_id = np.array([KNOWN_STRATEGIES.index(current)])
        final, keep = self.head.strategy_probabilities(inputs, current_id, ngrams.head_grams([text]))
        return final[0], float(keep[0])

    def decide(self, utterance: str, history: Sequence[str], strategies: Sequence[str]) -> Decision:
        """Folds the conversation turn by turn, starting from base; the last turn's outcome is the decision.

        A strategy the planner has no head for becomes "base", and the rationale says so.
        """
        turns = (*history, utterance)
        self.warm(turns)  # one batched encoder pass for the whole conversation
        current, confidence, low, notes = "base", 1.0, False, []
        for number, text in enumerate(turns, start=1):
            final, keep = self.probabilities(text, current)
            best = int(np.argmax(final))
            proposed, probability = KNOWN_STRATEGIES[best], float(final[best])
            ranked = ", ".join(f"{KNOWN_STRATEGIES[i]} {final[i]:.2f}" for i in np.argsort(-final)[:2])
            where = f"turn {number} " if len(turns) > 1 else ""
            low = probability < self.threshold and proposed != current
            if low:
                notes.append(f"{where}'{text}' -> unsure ({ranked}; below {self.threshold:.2f}): keeping {current}")
                confidence = float(final[KNOWN_STRATEGIES.index(current)])
                continue
            verb = "keeps" if proposed == current and keep > 0.5 else "->"
            notes.append(f"{where}'{text}' {verb} {proposed} ({ranked}; keep {keep:.2f})")
            current, confidence = proposed, probability
        rationale = "[embedding] " + "; ".join(notes[-3:])  # the last turns explain the outcome
        if current not in strategies:
            rationale += f"; the planner has no {current} head, so base"
            current = "base"
        return Decision(current, min(max(confidence, 0.0), 1.0), rationale, low_confidence=low)


@functools.lru_cache(maxsize=1)
def default_backend() -> EmbeddingBackend:
    """The process-wide embedding backend (shared encoder, shipped head)."""
    return EmbeddingBackend()
