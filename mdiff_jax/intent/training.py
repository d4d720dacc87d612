"""Builds the head's training triples, trains it, calibrates it and measures it (``experiments.train_intent``).

Triples are (current strategy, utterance, target strategy). They come from the generator
(:func:`mdiff_jax.intent.generate.generate`, whose validation share fits the temperature) and from hand-written
labelled files (``data/intent_train.jsonl``): a line said while driving in base gives the triple
(base, text, strategy); a line that states no preference also gives (s, text, s) for every strategy s, and one that
states a preference also gives it from a random other strategy, so that the head learns to keep the current
strategy on small talk and that explicit wishes do not depend on it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import random
from collections.abc import Callable, Sequence

import numpy as np

from mdiff_jax.intent import dataset, embedding, generate, head
from mdiff_jax.intent.decision import KNOWN_STRATEGIES

Encode = Callable[[Sequence[str]], np.ndarray]


@dataclasses.dataclass(frozen=True)
class Triples:
    """Parallel lists of training triples."""

    texts: tuple[str, ...]
    current: tuple[str, ...]
    targets: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.texts)

    def ids(self) -> tuple[np.ndarray, np.ndarray]:
        """``[n]`` current and target ids in KNOWN_STRATEGIES."""
        index = KNOWN_STRATEGIES.index
        return np.array([index(s) for s in self.current]), np.array([index(s) for s in self.targets])

    def __add__(self, other: Triples) -> Triples:
        return Triples(self.texts + other.texts, self.current + other.current, self.targets + other.targets)


def from_generated(examples: Sequence[generate.Generated]) -> Triples:
    """Triples of generated examples (their history only explains ``current``; the head reads one turn)."""
    return Triples(tuple(e.text for e in examples), tuple(e.current for e in examples),
                   tuple(e.target for e in examples))


def from_labelled(examples: Sequence[dataset.LabelledUtterance], seed: int = 0) -> Triples:
    """Triples of single-turn labelled lines, augmented as in the module docstring; lines with a history (whose
    current strategy is not written down) are skipped."""
    rng = random.Random(seed)
    texts, current, targets = [], [], []
    for example in examples:
        if example.history:
            continue
        if example.no_preference:
            pairs = [(s, s) for s in KNOWN_STRATEGIES]
        else:
            other = rng.choice([s for s in KNOWN_STRATEGIES if s != "base"])
            pairs = [("base", example.strategy), (other, example.strategy)]
        for before, after in pairs:
            texts.append(example.text)
            current.append(before)
            targets.append(after)
    return Triples(tuple(texts), tuple(current), tuple(targets))


HELDOUT_PATHS = (dataset.HELDOUT_V2_PATH, dataset.HELDOUT_PATH, dataset.BLIND_V2_PATH)


def _sentence_key(text: str) -> str:
    return text.lower().strip().rstrip(".!?")


def decontaminate(examples: Sequence[generate.Generated], heldout_paths=HELDOUT_PATHS) -> list[generate.Generated]:
    """Drops generated examples whose sentence (case and final punctuation aside) is in a held-out file.

    The combinatorial generator can hit short common sentences ("the snow has stopped") that a held-out set also
    has; they must not be trained on.
    """
    heldout = {_sentence_key(e.text) for path in heldout_paths for e in dataset.load_labelled(path)}
    return [example for example in examples if _sentence_key(example.text) not in heldout]


def split_generated(examples: Sequence[generate.Generated], validation_share: float = 0.15):
    """Splits generated examples by a hash of their text, so that one text never lands on both sides."""
    def bucket(text: str) -> float:
        return int(hashlib.sha256(text.lower().encode()).hexdigest()[:8], 16) / 0xFFFFFFFF

    train = [e for e in examples if bucket(e.text) >= validation_share]
    validation = [e for e in examples if bucket(e.text) < validation_share]
    return train, validation


def embed_unique(triples: Triples, encode: Encode) -> np.ndarray:
    """``[n, 768]`` head inputs of a triple set (:func:`embedding.head_inputs`), encoding each distinct text once."""
    unique = list(dict.fromkeys(triples.texts))
    table = dict(zip(unique, embedding.head_inputs(unique, encode)))
    return np.stack([table[text] for text in triples.texts])


def measure(trained: head.Head, embeddings: np.ndarray, triples: Triples) -> dict:
    """Accuracy, mean confidence and expected calibration error of a head on triples (one turn each)."""
    current, targets = triples.ids()
    final, _ = trained.strategy_probabilities(embeddings, current)
    predicted = final.argmax(axis=1)
    confidence = final.max(axis=1)
    correct = predicted == targets
    return {"n": len(triples), "accuracy": float(correct.mean()), "mean_confidence": float(confidence.mean()),
            "ece": head.expected_calibration_error(confidence, correct)}


def train(train_triples: Triples, validation_triples: Triples, encode: Encode,
          config: head.HeadConfig = head.HeadConfig()) -> tuple[head.Head, dict]:
    """Trains the head, fits its temperature on the validation triples, and reports both.

    Returns:
        The calibrated head, and ``{"train": ..., "validation_uncalibrated": ..., "validation": ...,
        "temperature": T}``.
    """
    train_embeddings = embed_unique(train_triples, encode)
    validation_embeddings = embed_unique(validation_triples, encode)
    current, targets = train_triples.ids()
    fitted = head.train_head(train_embeddings, current, targets, config)
    validation_current, validation_targets = validation_triples.ids()
    temperature = head.fit_temperature(fitted, validation_embeddings, validation_current, validation_targets)
    calibrated = dataclasses.replace(fitted, temperature=temperature)
    report = {
        "train": measure(fitted, train_embeddings, train_triples),
        "validation_uncalibrated": measure(fitted, validation_embeddings, validation_triples),
        "validation": measure(calibrated, validation_embeddings, validation_triples),
        "temperature": temperature,
    }
    return calibrated, report


def build_head(seed: int = 0, size: int = 6000, data=(dataset.TRAIN_PATH, dataset.DEV_PATH),
               config: head.HeadConfig | None = None, encode: Encode | None = None) -> tuple[head.Head, dict]:
    """The whole recipe: the seeded generated set (held-out sentences dropped), its validation split, the hand-written
    files of ``data``, MiniLM embeddings, the trained and calibrated head. Returns (head, summary)."""
    from mdiff_jax.intent import minilm  # the encoder loads its weights only when a head is built

    generated = generate.generate(seed, size)
    clean = decontaminate(generated)
    generated_train, generated_validation = split_generated(clean)
    train_triples = from_generated(generated_train)
    for path in data:
        train_triples = train_triples + from_labelled(dataset.load_labelled(path), seed)
    config = config or head.HeadConfig(seed=seed)
    trained, report = train(train_triples, from_generated(generated_validation),
                            encode or minilm.default_encoder().encode, config)
    summary = {"generated_dropped_as_heldout": len(generated) - len(clean), "generated_train": len(generated_train),
               "generated_validation": len(generated_validation), "train_triples": len(train_triples),
               "data": [str(p) for p in data], "config": dataclasses.asdict(config), **report}
    return trained, summary
