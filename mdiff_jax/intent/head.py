"""The learned intent head: an MLP on MiniLM sentence embeddings and the current strategy, plus a linear table
of hashed word n-grams (:mod:`.ngrams`).

Inputs are MiniLM embeddings of one utterance (768-d: whole and last clause, see :mod:`.embedding`), a one-hot
of the strategy the car is in, and the hashed unigrams and bigrams of the utterance and of its last clause. The
MLP gives five logits over :data:`~mdiff_jax.intent.decision.INTENT_LABELS`: "none" (keep the current strategy)
and the four strategies; each n-gram adds its learnt row of five logits (one table for the whole utterance, one
for its last clause; the sum is divided by the square root of the n-gram count). The probability of ending in
strategy ``s`` is ``p[s] + p[none] * (s == current)``, so an acknowledgement keeps whatever the car does, and the
current-strategy input lets the hidden layer learn relative corrections ("slower than that" is base after
aggressive, conservative after base). Training minimises the class-balanced negative log-likelihood of that
four-way distribution (minibatch Adam, dropout on the hidden layer and on n-grams, L2 on the weights), in
JAX/optax; a temperature divides the logits and is fitted afterwards on a validation split
(:func:`fit_temperature`), so that the reported confidence is calibrated.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mdiff_jax.intent import ngrams
from mdiff_jax.intent.decision import INTENT_LABELS, KNOWN_STRATEGIES, NO_PREFERENCE

# Column order of the five logits: keep ("none") first, then the strategies in KNOWN_STRATEGIES order.
OUTPUTS: tuple[str, ...] = (NO_PREFERENCE, *KNOWN_STRATEGIES)
assert set(OUTPUTS) == set(INTENT_LABELS)


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """Hyper-parameters of :func:`train_head` (chosen on ``intent_dev`` and ``heldout_v2``, see data/README.md).

    Attributes:
        hidden: width of the hidden layer.
        epochs: passes over the training set.
        batch_size: examples per Adam step.
        learning_rate: peak Adam step size (cosine decay to zero).
        l2: penalty on the squared MLP weights.
        dropout: drop rate on the hidden layer during training.
        gram_l2: penalty on the squared n-gram table.
        gram_dropout: drop rate of an utterance's n-grams during training.
        gram_learning_rate: peak Adam step size of the n-gram table.
        seed: initialisation, shuffling and dropout seed.
    """

    hidden: int = 256
    epochs: int = 100
    batch_size: int = 256
    learning_rate: float = 2e-3
    l2: float = 1e-5
    dropout: float = 0.1
    gram_l2: float = 1e-7
    gram_dropout: float = 0.2
    gram_learning_rate: float = 1e-2
    seed: int = 0


Grams = tuple[np.ndarray, np.ndarray]  # [n, 2, MAX_GRAMS] bucket ids and mask (:func:`ngrams.head_grams`)


@dataclasses.dataclass(frozen=True)
class Head:
    """Trained weights (numpy, float32): the MLP, the n-gram table and the temperature.

    ``grams`` is ``[2, BUCKETS, 5]`` (utterance and last-clause tables) or None for an MLP-only head.
    """

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    temperature: float = 1.0
    grams: np.ndarray | None = None

    def logits(self, embeddings: np.ndarray, current: np.ndarray, grams: Grams | None = None) -> np.ndarray:
        """``[n, 5]`` logits (before the temperature) for ``[n, d]`` embeddings, ``[n]`` current ids and n-grams.

        Raises:
            ValueError: when the head has an n-gram table and no n-grams are given.
        """
        if self.grams is not None and grams is None:
            raise ValueError("this head reads n-grams: pass ngrams.head_grams(texts)")
        mlp_logits = np.asarray(_logits(((self.w1, self.b1, self.w2, self.b2), None), features(embeddings, current)))
        if self.grams is None:
            return mlp_logits
        # Gather the few rows here: handing the whole 10 MB table to JAX would copy it on every turn.
        rows = self.grams.reshape(-1, len(OUTPUTS))[table_rows(grams[0])]
        return mlp_logits + np.asarray(pooled_gram_logits(rows, grams[1]))

    def strategy_probabilities(self, embeddings: np.ndarray, current: np.ndarray,
                               grams: Grams | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated ``[n, 4]`` probabilities over KNOWN_STRATEGIES, and the ``[n]`` probability of "keep"."""
        return strategy_probabilities(self.logits(embeddings, current, grams) / self.temperature, current)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the head as a small ``.npz``: float16 weights, and only the n-gram rows that training touched."""
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name).astype(np.float16) for name in ("w1", "b1", "w2", "b2")}
        if self.grams is not None:
            flat = self.grams.reshape(-1, len(OUTPUTS))
            rows = np.flatnonzero(np.any(flat != 0, axis=1)).astype(np.int32)
            arrays.update(gram_rows=rows, gram_values=flat[rows].astype(np.float16))
        np.savez_compressed(path, **arrays, temperature=np.float32(self.temperature), outputs=np.array(OUTPUTS))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Head:
        """Reads a head written by :meth:`save`.

        Raises:
            ValueError: when the file's output columns are not :data:`OUTPUTS`, or its n-gram rows do not fit
                :data:`~mdiff_jax.intent.ngrams.BUCKETS`.
        """
        with np.load(path, allow_pickle=False) as archive:
            outputs = tuple(str(name) for name in archive["outputs"])
            if outputs != OUTPUTS:
                raise ValueError(f"{path}: head outputs {outputs} differ from {OUTPUTS}")
            weights = {key: archive[key].astype(np.float32) for key in ("w1", "b1", "w2", "b2")}
            grams = None
            if "gram_rows" in archive:
                rows, values = archive["gram_rows"], archive["gram_values"].astype(np.float32)
                if rows.size and (rows.min() < 0 or rows.max() >= 2 * ngrams.BUCKETS):
                    raise ValueError(f"{path}: n-gram rows outside the {2 * ngrams.BUCKETS} of this version")
                grams = np.zeros((2 * ngrams.BUCKETS, len(OUTPUTS)), np.float32)
                grams[rows] = values
                grams = grams.reshape(2, ngrams.BUCKETS, len(OUTPUTS))
            return cls(**weights, temperature=float(archive["temperature"]), grams=grams)


def features(embeddings: np.ndarray, current: np.ndarray) -> jax.Array:
    """The MLP's input: embedding concatenated with the one-hot current strategy."""
    one_hot = jax.nn.one_hot(jnp.asarray(current), len(KNOWN_STRATEGIES))
    return jnp.concatenate([jnp.asarray(embeddings, jnp.float32), one_hot], axis=1)


def table_rows(ids: np.ndarray) -> np.ndarray:
    """Rows of the flattened ``[2 * BUCKETS, 5]`` table for ``[n, 2, MAX_GRAMS]`` bucket ids (utterance table
    first, then the last clause's)."""
    return np.asarray(ids) + np.array([0, ngrams.BUCKETS])[None, :, None]


def pooled_gram_logits(rows: jax.Array, mask: jax.Array) -> jax.Array:
    """``[n, 5]``: the ``[n, 2, MAX_GRAMS, 5]`` table rows of every n-gram, summed and divided by the square root of
    the n-gram count, so a long utterance does not shout a short one down."""
    count = jnp.sum(mask, axis=(1, 2))[:, None]
    return jnp.einsum("npgk,npg->nk", rows, mask) / jnp.sqrt(jnp.maximum(count, 1.0))


def _logits(params, inputs: jax.Array, grams=None, dropout_key=None, rate: float = 0.0) -> jax.Array:
    (w1, b1, w2, b2), table = params
    hidden = jax.nn.gelu(inputs @ w1 + b1)
    if dropout_key is not None and rate > 0:
        keep = jax.random.bernoulli(dropout_key, 1.0 - rate, hidden.shape)
        hidden = jnp.where(keep, hidden / (1.0 - rate), 0.0)
    logits = hidden @ w2 + b2
    if table is not None and grams is not None:
        logits = logits + pooled_gram_logits(table[jnp.asarray(grams[0])], jnp.asarray(grams[1]))
    return logits


def strategy_probabilities(logits, current) -> tuple[np.ndarray, np.ndarray]:
    """Four-way probabilities ``p[s] + p[keep] * (s == current)`` and ``p[keep]``, from five logits."""
    probabilities = jax.nn.softmax(jnp.asarray(logits), axis=-1)
    keep = probabilities[:, 0]
    final = probabilities[:, 1:] + keep[:, None] * jax.nn.one_hot(jnp.asarray(current), len(KNOWN_STRATEGIES))
    return np.asarray(final), np.asarray(keep)


def _log_likelihood(logits, current, targets):
    probabilities = jax.nn.softmax(logits, axis=-1)
    final = probabilities[:, 1:] + probabilities[:, :1] * jax.nn.one_hot(current, len(KNOWN_STRATEGIES))
    return jnp.log(jnp.take_along_axis(final, targets[:, None], axis=1)[:, 0] + 1e-9)


def _initial_params(key: jax.Array, dim: int, config: HeadConfig, table_size: int | None):
    k1, k2 = jax.random.split(key)
    mlp = (jax.random.normal(k1, (dim, config.hidden)) * np.sqrt(2.0 / dim), jnp.zeros(config.hidden),
           jax.random.normal(k2, (config.hidden, len(OUTPUTS))) * np.sqrt(1.0 / config.hidden),
           jnp.zeros(len(OUTPUTS)))
    # The table starts at zero: an n-gram never seen in training adds nothing.
    return mlp, (None if table_size is None else jnp.zeros((table_size, len(OUTPUTS))))


def _compact_rows(grams: Grams) -> tuple[np.ndarray, np.ndarray]:
    """The table rows that training touches, and the n-grams renumbered into them.

    Rows no n-gram reaches get no gradient and stay zero under Adam and L2, so training only the touched rows (a
    few per cent of the table) gives the same head at a fraction of the cost.
    """
    ids, mask = grams
    rows = table_rows(ids)
    used = np.unique(rows[mask > 0])
    compact = np.where(mask > 0, np.searchsorted(used, rows), 0).astype(np.int32)
    return used, compact


def _optimizer(config: HeadConfig, total_steps: int, with_grams: bool) -> optax.GradientTransformation:
    """Adam with cosine decay; the sparse n-gram table gets its own, larger step size."""
    def adam(peak):
        return optax.adam(optax.cosine_decay_schedule(peak, total_steps))

    labels = (("mlp",) * 4, "grams" if with_grams else None)
    transforms = {"mlp": adam(config.learning_rate), "grams": adam(config.gram_learning_rate)}
    return optax.multi_transform(transforms, labels)


def train_head(embeddings: np.ndarray, current: np.ndarray, targets: np.ndarray,
               config: HeadConfig = HeadConfig(), grams: Grams | None = None) -> Head:
    """Fits the head (temperature 1; see :func:`fit_temperature`). Deterministic for a config.

    Args:
        embeddings: ``[n, d]`` MLP inputs (:func:`mdiff_jax.intent.embedding.head_inputs`).
        current: ``[n]`` ids (in KNOWN_STRATEGIES) of the strategy before each utterance.
        targets: ``[n]`` ids of the strategy after it.
        config: hyper-parameters.
        grams: the utterances' n-grams (:func:`mdiff_jax.intent.ngrams.head_grams`); None trains an MLP-only head.

    Returns:
        The trained head.
    """
    inputs = features(embeddings, current)
    current, targets = jnp.asarray(current), jnp.asarray(targets)
    used_rows, gram_rows, gram_mask = None, None, None
    if grams is not None:
        used_rows, gram_rows = _compact_rows(grams)
        gram_rows, gram_mask = jnp.asarray(gram_rows), jnp.asarray(grams[1])
    counts = np.bincount(np.asarray(targets), minlength=len(KNOWN_STRATEGIES))
    # Balanced weights: each target strategy contributes equally however many examples it has.
    class_weights = jnp.asarray(len(targets) / (len(counts) * np.maximum(counts, 1)), jnp.float32)[targets]
    init_key, key = jax.random.split(jax.random.PRNGKey(config.seed))
    params = _initial_params(init_key, inputs.shape[1], config, None if grams is None else max(len(used_rows), 1))
    batch_size = min(config.batch_size, len(targets))  # a tiny set is one full batch
    steps_per_epoch = len(targets) // batch_size
    optimizer = _optimizer(config, steps_per_epoch * config.epochs, grams is not None)

    def loss(params, batch, step_key):
        hidden_key, gram_key = jax.random.split(step_key)
        batch_grams = None
        if grams is not None:
            dropped = jax.random.bernoulli(gram_key, 1.0 - config.gram_dropout, gram_mask[batch].shape)
            batch_grams = (gram_rows[batch], gram_mask[batch] * dropped)
        logits = _logits(params, inputs[batch], batch_grams, hidden_key, config.dropout)
        nll = -jnp.mean(class_weights[batch] * _log_likelihood(logits, current[batch], targets[batch]))
        (w1, _, w2, _), table = params
        penalty = config.l2 * (jnp.sum(w1 ** 2) + jnp.sum(w2 ** 2))
        return nll + penalty + (config.gram_l2 * jnp.sum(table ** 2) if table is not None else 0.0)

    @jax.jit
    def epoch(carry, epoch_key):
        order_key, dropout_key = jax.random.split(epoch_key)
        batches = jax.random.permutation(order_key, len(targets))[: steps_per_epoch * batch_size]
        batches = batches.reshape(steps_per_epoch, batch_size)

        def step(carry, inputs):
            params, state = carry
            batch, step_key = inputs
            updates, state = optimizer.update(jax.grad(loss)(params, batch, step_key), state, params)
            return (optax.apply_updates(params, updates), state), None

        step_keys = jax.random.split(dropout_key, steps_per_epoch)
        return jax.lax.scan(step, carry, (batches, step_keys))[0], None

    carry = (params, optimizer.init(params))
    for epoch_key in jax.random.split(key, config.epochs):
        carry, _ = epoch(carry, epoch_key)
    mlp, table = carry[0]
    w1, b1, w2, b2 = (np.asarray(array, np.float32) for array in mlp)
    if table is None:
        return Head(w1, b1, w2, b2)
    full = np.zeros((2 * ngrams.BUCKETS, len(OUTPUTS)), np.float32)
    full[used_rows] = np.asarray(table, np.float32)[: len(used_rows)]
    return Head(w1, b1, w2, b2, grams=full.reshape(2, ngrams.BUCKETS, len(OUTPUTS)))


def fit_temperature(head: Head, embeddings: np.ndarray, current: np.ndarray, targets: np.ndarray,
                    grams: Grams | None = None) -> float:
    """The temperature minimising the validation negative log-likelihood (a grid over 0.2-20, log spaced).

    A grid search suffices: the likelihood is smooth and one-dimensional in the temperature.
    """
    logits = head.logits(embeddings, current, grams)
    grid = np.exp(np.linspace(np.log(0.2), np.log(20.0), 241))
    losses = [-np.mean(np.asarray(_log_likelihood(jnp.asarray(logits / t), jnp.asarray(current),
                                                  jnp.asarray(targets)))) for t in grid]
    return float(grid[int(np.argmin(losses))])


def expected_calibration_error(confidence: np.ndarray, correct: np.ndarray, bins: int = 10) -> float:
    """ECE: the bin-mass-weighted gap between mean confidence and accuracy over equal-width confidence bins."""
    confidence, correct = np.asarray(confidence, np.float64), np.asarray(correct, np.float64)
    if confidence.size == 0:
        return 0.0
    index = np.minimum((confidence * bins).astype(int), bins - 1)
    error = 0.0
    for b in range(bins):
        mask = index == b
        if mask.any():
            error += mask.mean() * abs(confidence[mask].mean() - correct[mask].mean())
    return float(error)
