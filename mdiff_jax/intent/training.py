"""Builds the head's training triples, trains it, calibrates it and measures it (``experiments.train_intent``).

Triples are (current strategy, utterance, target strategy). They come from the generators
(:func:`mdiff_jax.intent.generate.generate` in English, :func:`mdiff_jax.intent.generate_foreign.generate_foreign`
in German, French, Spanish and Chinese; their validation share fits the temperature) and from hand-written
labelled files (:data:`TRAINING_FILES`): a line said while driving in base gives the triple
(base, text, strategy); a line that states no preference also gives (s, text, s) for every strategy s, and one that
states a preference also gives it from a random other strategy, so that the head learns to keep the current
strategy on small talk and that explicit wishes do not depend on it. A line with a history gives the one triple
(current, text, strategy) when its file writes ``current`` down.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib
import random
from collections.abc import Callable, Sequence

import numpy as np

from mdiff_jax.intent import dataset, embedding, generate, generate_foreign, head, ngrams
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
    """Triples of labelled lines, augmented as in the module docstring; a line with a history but no ``current``
    is skipped (the strategy its history left in force is not written down)."""
    rng = random.Random(seed)
    texts, current, targets = [], [], []
    for example in examples:
        if example.history and not example.current:
            continue
        if example.history:
            pairs = [(example.current, example.strategy)]
        elif example.no_preference:
            pairs = [(s, s) for s in KNOWN_STRATEGIES]
        else:
            other = rng.choice([s for s in KNOWN_STRATEGIES if s != "base"])
            pairs = [("base", example.strategy), (other, example.strategy)]
        for before, after in pairs:
            texts.append(example.text)
            current.append(before)
            targets.append(after)
    return Triples(tuple(texts), tuple(current), tuple(targets))


def _sentence_key(text: str) -> str:
    return text.lower().strip().rstrip(".!?")


def decontaminate(examples: Sequence, heldout_paths=dataset.HELDOUT_FILES) -> list:
    """Drops examples (generated or labelled) whose sentence (case and final punctuation aside) is in a held-out
    file.

    The combinatorial generator, and a hand-written paraphrase, can hit short common sentences ("the snow has
    stopped") that a held-out set also has; they must not be trained on.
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


@dataclasses.dataclass(frozen=True)
class Inputs:
    """What the head reads for each triple: ``[n, 768]`` embeddings and the n-grams of ``ngrams.head_grams``."""

    embeddings: np.ndarray
    grams: head.Grams


def head_inputs(triples: Triples, encode: Encode) -> Inputs:
    """The head's inputs for a triple set, encoding each distinct text once."""
    unique = list(dict.fromkeys(triples.texts))
    table = dict(zip(unique, embedding.head_inputs(unique, encode)))
    return Inputs(np.stack([table[text] for text in triples.texts]), ngrams.head_grams(triples.texts))


def measure(trained: head.Head, inputs: Inputs, triples: Triples) -> dict:
    """Accuracy, mean confidence and expected calibration error of a head on triples (one turn each)."""
    current, targets = triples.ids()
    final, _ = trained.strategy_probabilities(inputs.embeddings, current, inputs.grams)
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
    train_inputs = head_inputs(train_triples, encode)
    validation_inputs = head_inputs(validation_triples, encode)
    current, targets = train_triples.ids()
    fitted = head.train_head(train_inputs.embeddings, current, targets, config, train_inputs.grams)
    validation_current, validation_targets = validation_triples.ids()
    temperature = head.fit_temperature(fitted, validation_inputs.embeddings, validation_current, validation_targets,
                                       validation_inputs.grams)
    calibrated = dataclasses.replace(fitted, temperature=temperature)
    report = {
        "train": measure(fitted, train_inputs, train_triples),
        "validation_uncalibrated": measure(fitted, validation_inputs, validation_triples),
        "validation": measure(calibrated, validation_inputs, validation_triples),
        "temperature": temperature,
    }
    return calibrated, report


def generated_examples(seed: int = 0, size: int = 6000, foreign_size: int = 3000) -> list[generate.Generated]:
    """The seeded English (``size`` draws) and non-English (``foreign_size`` draws) generated sets, each triple once."""
    foreign = generate_foreign.generate_foreign(random.Random(seed), foreign_size)
    return generate.unique(generate.generate(seed, size) + foreign)


def build_head(seed: int = 0, size: int = 6000, foreign_size: int = 3000, data=dataset.TRAINING_FILES,
               config: head.HeadConfig | None = None, encode: Encode | None = None) -> tuple[head.Head, dict]:
    """The whole recipe: the seeded generated sets and the hand-written files of ``data`` (held-out sentences
    dropped from both), the generated validation split, MiniLM embeddings, the trained and calibrated head.
    Returns (head, summary)."""
    from mdiff_jax.intent import minilm  # the encoder loads its weights only when a head is built

    generated = generated_examples(seed, size, foreign_size)
    clean = decontaminate(generated)
    generated_train, generated_validation = split_generated(clean)
    train_triples, labelled_dropped = from_generated(generated_train), {}
    for path in data:
        lines = dataset.load_labelled(path)
        kept = decontaminate(lines)
        labelled_dropped[pathlib.Path(path).name] = len(lines) - len(kept)
        train_triples = train_triples + from_labelled(kept, seed)
    config = config or head.HeadConfig(seed=seed)
    trained, report = train(train_triples, from_generated(generated_validation),
                            encode or minilm.default_encoder().encode, config)
    summary = {"generated_dropped_as_heldout": len(generated) - len(clean), "generated_train": len(generated_train),
               "generated_validation": len(generated_validation), "labelled_dropped_as_heldout": labelled_dropped,
               "train_triples": len(train_triples), "data": [str(p) for p in data],
               "config": dataclasses.asdict(config), **report}
    return trained, summary
