"""Offline default backend: all-MiniLM-L6-v2 embeddings + softmax regression, blended with the cue lexicon.

Clause scorer. A softmax regression maps a unit-norm MiniLM embedding of the clause to probabilities over
:data:`~mdiff_jax.intent.decision.INTENT_LABELS`. It is trained (full-batch Adam, class-balanced cross-entropy,
L2 penalty, in JAX/optax) on ``data/intent_train.jsonl``. The fit is deterministic and takes about ten seconds, so
the repository ships the training file, not weights: the first use trains it and caches it under
:func:`cache_dir` keyed by the training file's SHA-256 (:func:`default_classifier`), so later processes load it and
an edited training file is retrained automatically. ``python -m experiments.train_intent`` does the same on demand.

Why a blend. On its own the regression scored 0.82-0.89 on fresh held-out sets: mean-pooled sentence embeddings
place "slow down" next to "speed up" and give bare destinations or small talk a vague preference. The transparent
lexicon of :mod:`mdiff_jax.intent.keyword` is precise where it fires but silent on unseen wording (0.83-0.84).
Blended, they scored 0.93-0.95 on the next two fresh sets, and 0.963 on the round-5 blind set
(``data/blind_v2.jsonl``). A clause with lexicon cues scores
``w * lexicon + (1 - w) * embedding`` with ``w = LEXICON_WEIGHT`` for a strong cue (less for weak ones, in
proportion to their weight); a clause without cues scores by the embedding alone, nudged towards "no preference"
by ``NO_CUE_NONE_WEIGHT``. Every rationale shows both sources. ``EmbeddingBackend(lexicon_weight=0)`` gives the
embedding alone.

Negation, contrast, concession and the safety priority are handled by :mod:`mdiff_jax.intent.rules`, which calls
the clause scorer once per clause.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import logging
import os
import pathlib
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mdiff_jax.intent import dataset, keyword, minilm, rules
from mdiff_jax.intent.decision import INTENT_LABELS, NO_PREFERENCE

CACHE_ENV = "MDIFF_CACHE_DIR"  # where trained artefacts are cached (default: ~/.cache/mdiff_jax)
_EMBEDDING_CACHE_SIZE = 8192  # about 12 MB of 384-d float32 vectors
# Blend weights, chosen on the development split (data/intent_dev.jsonl) and the training split's 5-fold
# out-of-fold accuracy; the held-out split played no part. Neighbouring values score within about a point.
LEXICON_WEIGHT = 0.6
NO_CUE_NONE_WEIGHT = 0.2
# "none" weight inside the lexicon's probabilities when blended (see keyword.keyword_probabilities).
LEXICON_NONE_PRIOR = 0.1


def file_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's bytes (ties a classifier artifact to the training file it came from)."""
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    """Hyper-parameters of :func:`train_classifier`.

    Attributes:
        l2: penalty on the squared weights (the embeddings are unit vectors, so weights must grow large to
            separate close paraphrases; a light penalty keeps the probabilities from saturating).
        steps: full-batch Adam steps.
        learning_rate: Adam step size.
    """

    l2: float = 1e-4
    steps: int = 1500
    learning_rate: float = 0.05


@dataclasses.dataclass(frozen=True)
class SoftmaxClassifier:
    """Multinomial logistic regression over sentence embeddings.

    Attributes:
        weights: ``[embedding_dim, len(labels)]``.
        bias: ``[len(labels)]``.
        labels: the label of each output column.
        training_digest: SHA-256 of the training file, or "" when trained on something else.
    """

    weights: np.ndarray
    bias: np.ndarray
    labels: tuple[str, ...]
    training_digest: str = ""

    def probabilities(self, embeddings: np.ndarray) -> np.ndarray:
        """``[n, len(labels)]`` class probabilities for ``[n, embedding_dim]`` embeddings."""
        logits = np.asarray(embeddings, np.float64) @ self.weights + self.bias
        logits -= logits.max(axis=1, keepdims=True)
        exponentials = np.exp(logits)
        return exponentials / exponentials.sum(axis=1, keepdims=True)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the classifier as a small ``.npz``."""
        np.savez(
            path,
            weights=self.weights.astype(np.float32),
            bias=self.bias.astype(np.float32),
            labels=np.array(self.labels),
            training_digest=np.array(self.training_digest),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SoftmaxClassifier:
        """Reads a classifier written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as archive:
            return cls(
                weights=archive["weights"].astype(np.float64),
                bias=archive["bias"].astype(np.float64),
                labels=tuple(str(label) for label in archive["labels"]),
                training_digest=str(archive["training_digest"]),
            )


def train_classifier(
    embeddings: np.ndarray,
    labels: Sequence[str],
    config: TrainingConfig = TrainingConfig(),
    label_names: Sequence[str] = INTENT_LABELS,
    training_digest: str = "",
) -> SoftmaxClassifier:
    """Fits softmax regression with class-balanced cross-entropy (deterministic: zero init, full batch).

    Args:
        embeddings: ``[n, d]`` training embeddings.
        labels: the label of each row, each in ``label_names``.
        config: hyper-parameters.
        label_names: output classes, in column order.
        training_digest: recorded in the result.

    Returns:
        The fitted classifier.

    Raises:
        ValueError: for a label outside ``label_names`` or a length mismatch.
    """
    label_names = tuple(label_names)
    if len(labels) != len(embeddings):
        raise ValueError(f"{len(embeddings)} embeddings but {len(labels)} labels")
    unknown = sorted(set(labels) - set(label_names))
    if unknown:
        raise ValueError(f"Unknown training labels {unknown}; expected {label_names}")
    targets = jnp.asarray([label_names.index(label) for label in labels])
    inputs = jnp.asarray(embeddings, jnp.float32)
    counts = np.bincount(np.asarray(targets), minlength=len(label_names))
    # Balanced weights: every class contributes equally however many examples it has.
    class_weights = jnp.asarray(len(labels) / (len(label_names) * np.maximum(counts, 1)), jnp.float32)[targets]
    params = (jnp.zeros((inputs.shape[1], len(label_names))), jnp.zeros(len(label_names)))
    optimizer = optax.adam(config.learning_rate)

    def loss(params):
        weights, bias = params
        cross_entropy = optax.softmax_cross_entropy_with_integer_labels(inputs @ weights + bias, targets)
        return jnp.mean(class_weights * cross_entropy) + config.l2 * jnp.sum(weights**2)

    @jax.jit
    def run(params):
        def step(carry, _):
            params, state = carry
            updates, state = optimizer.update(jax.grad(loss)(params), state)
            return (optax.apply_updates(params, updates), state), None

        (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)), None, length=config.steps)
        return params

    weights, bias = run(params)
    return SoftmaxClassifier(
        np.asarray(weights, np.float64), np.asarray(bias, np.float64), label_names, training_digest
    )


def train_from_file(
    path: str | os.PathLike[str] = dataset.TRAIN_PATH,
    config: TrainingConfig = TrainingConfig(),
    encoder: minilm.MiniLMEncoder | None = None,
) -> SoftmaxClassifier:
    """Embeds a labelled file and trains the classifier on it (a few seconds on a CPU).

    Args:
        path: JSON-lines training file.
        config: hyper-parameters.
        encoder: the sentence encoder; defaults to the shared MiniLM encoder.

    Returns:
        The classifier, stamped with the file's digest.
    """
    examples = dataset.load_labelled(path)
    encoder = encoder or minilm.default_encoder()
    embeddings = encoder.encode([example.text for example in examples])
    return train_classifier(
        embeddings, [example.intent_label for example in examples], config, training_digest=file_digest(path)
    )


class EmbeddingBackend:
    """MiniLM clause classifier blended with the lexicon, under the shared rules (see the module docstring)."""

    name = "embedding"

    def __init__(
        self,
        encoder: minilm.MiniLMEncoder | None = None,
        classifier: SoftmaxClassifier | None = None,
        lexicon_weight: float = LEXICON_WEIGHT,
        no_cue_none_weight: float = NO_CUE_NONE_WEIGHT,
    ):
        """Creates the backend.

        Args:
            encoder: sentence encoder; defaults to the shared MiniLM encoder.
            classifier: clause classifier; defaults to :func:`default_classifier`.
            lexicon_weight: weight of the lexicon's probabilities on clauses where it finds cues (0: embedding only).
            no_cue_none_weight: probability mass moved to "none" on clauses without cues.

        Raises:
            ValueError: when a weight is outside [0, 1].
        """
        for name, weight in (("lexicon_weight", lexicon_weight), ("no_cue_none_weight", no_cue_none_weight)):
            if not 0.0 <= weight <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {weight}")
        self.encoder = encoder or minilm.default_encoder()
        self.classifier = classifier or default_classifier()
        self.lexicon_weight = lexicon_weight
        self.no_cue_none_weight = no_cue_none_weight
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
        """Embeds every clause (and negated core) of ``utterances`` in one batched pass, for bulk evaluation."""
        texts = []
        for utterance in utterances:
            for clause in rules.split_clauses(utterance):
                texts.append(clause.text)
                if clause.negation:
                    texts.append(clause.core)
        self.embed(texts)

    def embedding_probabilities(self, texts: Sequence[str]) -> np.ndarray:
        """The regression's ``[len(texts), len(INTENT_LABELS)]`` probabilities, before the lexicon blend."""
        probabilities = self.classifier.probabilities(self.embed(texts))
        # Reorder columns to INTENT_LABELS in case the artifact stores them differently.
        return probabilities[:, [self.classifier.labels.index(label) for label in INTENT_LABELS]]

    def score(self, texts: Sequence[str]) -> np.ndarray:
        """Clause scorer: ``[len(texts), len(INTENT_LABELS)]`` blended probabilities (see the module docstring)."""
        embedded = self.embedding_probabilities(texts)
        lexical = keyword.keyword_probabilities(texts, none_prior=LEXICON_NONE_PRIOR)
        # The lexicon's say grows with the weight of its evidence: one strong cue gets the full LEXICON_WEIGHT,
        # a lone weak cue ("speed") only a fifth of it, so it cannot outvote a confident embedding.
        evidence = np.array([keyword.cue_strength(text) for text in texts]).reshape(-1, 1)
        lexicon_share = self.lexicon_weight * np.minimum(evidence, 1.0)
        blended = lexicon_share * lexical + (1.0 - lexicon_share) * embedded
        no_preference = np.zeros_like(embedded)
        no_preference[:, INTENT_LABELS.index(NO_PREFERENCE)] = 1.0
        without_cues = (1.0 - self.no_cue_none_weight) * embedded + self.no_cue_none_weight * no_preference
        return np.where(evidence > 0, blended, without_cues)

    def evidence(self, text: str) -> str:
        """The regression's best label and the lexicon cues for one clause, for rationales."""
        row = self.embedding_probabilities([text])[0]
        best = int(np.argmax(row))
        cues = keyword.describe_cues(text) if self.lexicon_weight > 0 else ""
        return f"embedding {INTENT_LABELS[best]} {row[best]:.2f}" + (f"; cues {cues}" if cues else "")

    def read(self, utterance: str) -> rules.UtteranceReading:
        """Reads one utterance (no history)."""
        return rules.read_utterance(utterance, self.score, evidence=self.evidence)


def cache_dir() -> pathlib.Path:
    """The artefact cache: ``$MDIFF_CACHE_DIR`` if set, else ``~/.cache/mdiff_jax``."""
    return pathlib.Path(os.environ.get(CACHE_ENV) or pathlib.Path.home() / ".cache" / "mdiff_jax")


def classifier_path(training_file: str | os.PathLike[str] = dataset.TRAIN_PATH) -> pathlib.Path:
    """Where the classifier trained on ``training_file`` (its current bytes) is cached."""
    return cache_dir() / "intent" / f"embedding_classifier_{file_digest(training_file)[:16]}.npz"


def save_classifier(classifier: SoftmaxClassifier, path: str | os.PathLike[str]) -> None:
    """Writes ``classifier`` atomically (a temporary file renamed into place), creating the directory."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    classifier.save(temporary)
    os.replace(temporary, path)


def default_classifier(training_file: str | os.PathLike[str] = dataset.TRAIN_PATH) -> SoftmaxClassifier:
    """The classifier of ``training_file``: loaded from the cache, or trained and cached on first use.

    A cached file that cannot be read, or that was trained on other bytes, is reported (naming it) and replaced by a
    fresh fit: it is a cache, nothing else is stored there.
    """
    path = classifier_path(training_file)
    digest = file_digest(training_file)
    if path.is_file():
        try:
            classifier = SoftmaxClassifier.load(path)
        except (OSError, ValueError, KeyError) as error:
            logging.warning("Intent classifier cache %s is unreadable (%s); retraining", path, error)
        else:
            if classifier.training_digest == digest:
                return classifier
            logging.warning("Intent classifier cache %s belongs to another training file; retraining", path)
    logging.info("Training the intent classifier on %s (cached at %s)", training_file, path)
    classifier = train_from_file(training_file)
    save_classifier(classifier, path)
    return classifier


@functools.lru_cache(maxsize=1)
def default_backend() -> EmbeddingBackend:
    """The process-wide embedding backend (shared encoder, default classifier)."""
    return EmbeddingBackend()
