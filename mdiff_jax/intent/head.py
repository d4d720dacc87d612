"""The learned intent head: a small MLP on MiniLM sentence embeddings and the current strategy.

Inputs are MiniLM embeddings of one utterance (768-d: whole and last clause, see :mod:`.embedding`) and a one-hot
of the strategy the car is in. The MLP gives five logits over :data:`~mdiff_jax.intent.decision.INTENT_LABELS`:
"none" (keep the current strategy) and the four strategies. The probability of ending in strategy ``s`` is
``p[s] + p[none] * (s == current)``, so an acknowledgement keeps whatever the car does, and the current-strategy
input lets the hidden layer learn relative corrections ("slower than that" is base after aggressive, conservative
after base). Training minimises the class-balanced negative log-likelihood of that four-way distribution (minibatch
Adam, dropout on the hidden layer, L2 on the weights), in JAX/optax; a temperature divides the logits and is fitted
afterwards on a validation split (:func:`fit_temperature`), so that the reported confidence is calibrated.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mdiff_jax.intent.decision import INTENT_LABELS, KNOWN_STRATEGIES, NO_PREFERENCE

# Column order of the five logits: keep ("none") first, then the strategies in KNOWN_STRATEGIES order.
OUTPUTS: tuple[str, ...] = (NO_PREFERENCE, *KNOWN_STRATEGIES)
assert set(OUTPUTS) == set(INTENT_LABELS)


@dataclasses.dataclass(frozen=True)
class HeadConfig:
    """Hyper-parameters of :func:`train_head` (chosen on ``data/intent_dev.jsonl``, see data/README.md).

    Attributes:
        hidden: width of the hidden layer.
        epochs: passes over the training set.
        batch_size: examples per Adam step.
        learning_rate: peak Adam step size (cosine decay to zero).
        l2: penalty on the squared weights.
        dropout: drop rate on the hidden layer during training.
        seed: initialisation, shuffling and dropout seed.
    """

    hidden: int = 256
    epochs: int = 100
    batch_size: int = 256
    learning_rate: float = 2e-3
    l2: float = 1e-5
    dropout: float = 0.1
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class Head:
    """Trained weights of the MLP and its temperature (numpy, float32)."""

    w1: np.ndarray
    b1: np.ndarray
    w2: np.ndarray
    b2: np.ndarray
    temperature: float = 1.0

    def logits(self, embeddings: np.ndarray, current: np.ndarray) -> np.ndarray:
        """``[n, 5]`` logits (before the temperature) for ``[n, d]`` inputs and ``[n]`` current ids."""
        params = (self.w1, self.b1, self.w2, self.b2)
        return np.asarray(_logits(params, features(embeddings, current)))

    def strategy_probabilities(
        self, embeddings: np.ndarray, current: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Calibrated ``[n, 4]`` probabilities over KNOWN_STRATEGIES, and the ``[n]`` probability of "keep"."""
        return strategy_probabilities(self.logits(embeddings, current) / self.temperature, current)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the head as a small ``.npz`` (float16 weights: the file stays a few hundred KB)."""
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path, w1=self.w1.astype(np.float16), b1=self.b1.astype(np.float16), w2=self.w2.astype(np.float16),
            b2=self.b2.astype(np.float16), temperature=np.float32(self.temperature), outputs=np.array(OUTPUTS),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Head:
        """Reads a head written by :meth:`save`.

        Raises:
            ValueError: when the file's output columns are not :data:`OUTPUTS`.
        """
        with np.load(path, allow_pickle=False) as archive:
            outputs = tuple(str(name) for name in archive["outputs"])
            if outputs != OUTPUTS:
                raise ValueError(f"{path}: head outputs {outputs} differ from {OUTPUTS}")
            weights = {key: archive[key].astype(np.float32) for key in ("w1", "b1", "w2", "b2")}
            return cls(**weights, temperature=float(archive["temperature"]))


def features(embeddings: np.ndarray, current: np.ndarray) -> jax.Array:
    """The head's input: embedding concatenated with the one-hot current strategy."""
    one_hot = jax.nn.one_hot(jnp.asarray(current), len(KNOWN_STRATEGIES))
    return jnp.concatenate([jnp.asarray(embeddings, jnp.float32), one_hot], axis=1)


def _logits(params, inputs: jax.Array, dropout_key=None, rate: float = 0.0) -> jax.Array:
    w1, b1, w2, b2 = params
    hidden = jax.nn.gelu(inputs @ w1 + b1)
    if dropout_key is not None and rate > 0:
        keep = jax.random.bernoulli(dropout_key, 1.0 - rate, hidden.shape)
        hidden = jnp.where(keep, hidden / (1.0 - rate), 0.0)
    return hidden @ w2 + b2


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


def train_head(embeddings: np.ndarray, current: np.ndarray, targets: np.ndarray,
               config: HeadConfig = HeadConfig()) -> Head:
    """Fits the MLP (temperature 1; see :func:`fit_temperature`). Deterministic for a config.

    Args:
        embeddings: ``[n, d]`` head inputs (:func:`mdiff_jax.intent.embedding.head_inputs`).
        current: ``[n]`` ids (in KNOWN_STRATEGIES) of the strategy before each utterance.
        targets: ``[n]`` ids of the strategy after it.
        config: hyper-parameters.

    Returns:
        The trained head.
    """
    inputs = features(embeddings, current)
    current, targets = jnp.asarray(current), jnp.asarray(targets)
    counts = np.bincount(np.asarray(targets), minlength=len(KNOWN_STRATEGIES))
    # Balanced weights: each target strategy contributes equally however many examples it has.
    class_weights = jnp.asarray(len(targets) / (len(counts) * np.maximum(counts, 1)), jnp.float32)[targets]
    key = jax.random.PRNGKey(config.seed)
    init_key, key = jax.random.split(key)
    k1, k2 = jax.random.split(init_key)
    dim = inputs.shape[1]
    params = (jax.random.normal(k1, (dim, config.hidden)) * np.sqrt(2.0 / dim), jnp.zeros(config.hidden),
              jax.random.normal(k2, (config.hidden, len(OUTPUTS))) * np.sqrt(1.0 / config.hidden),
              jnp.zeros(len(OUTPUTS)))
    batch_size = min(config.batch_size, len(targets))  # a tiny set is one full batch
    steps_per_epoch = len(targets) // batch_size
    schedule = optax.cosine_decay_schedule(config.learning_rate, steps_per_epoch * config.epochs)
    optimizer = optax.adam(schedule)

    def loss(params, batch, dropout_key):
        logits = _logits(params, inputs[batch], dropout_key, config.dropout)
        nll = -jnp.mean(class_weights[batch] * _log_likelihood(logits, current[batch], targets[batch]))
        return nll + config.l2 * (jnp.sum(params[0] ** 2) + jnp.sum(params[2] ** 2))

    @jax.jit
    def epoch(carry, epoch_key):
        order_key, dropout_key = jax.random.split(epoch_key)
        batches = jax.random.permutation(order_key, len(targets))[: steps_per_epoch * batch_size]
        batches = batches.reshape(steps_per_epoch, batch_size)

        def step(carry, inputs):
            params, state = carry
            batch, step_key = inputs
            updates, state = optimizer.update(jax.grad(loss)(params, batch, step_key), state)
            return (optax.apply_updates(params, updates), state), None

        step_keys = jax.random.split(dropout_key, steps_per_epoch)
        return jax.lax.scan(step, carry, (batches, step_keys))[0], None

    carry = (params, optimizer.init(params))
    for epoch_key in jax.random.split(key, config.epochs):
        carry, _ = epoch(carry, epoch_key)
    w1, b1, w2, b2 = (np.asarray(array, np.float32) for array in carry[0])
    return Head(w1, b1, w2, b2)


def fit_temperature(head: Head, embeddings: np.ndarray, current: np.ndarray, targets: np.ndarray) -> float:
    """The temperature minimising the validation negative log-likelihood (a grid over 0.2-20, log spaced).

    A grid search suffices: the likelihood is smooth and one-dimensional in the temperature.
    """
    logits = head.logits(embeddings, current)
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
