"""Trains the embedding intent backend's clause classifier (what `intent.parse` trains on first use).

    python -m experiments.train_intent [--data=mdiff_jax/intent/data/intent_train.jsonl]
        [--output=FILE.npz] [--l2=1e-4] [--steps=1500]

Embeds the training file with all-MiniLM-L6-v2 (about ten seconds on two CPU cores), fits the softmax regression,
writes it with the training file's SHA-256 (by default into the artefact cache that ``intent.parse`` reads,
``embedding.classifier_path``), and prints one JSON line: the number of examples, the label counts, and the fit's
accuracy on its own training utterances (whole utterances, without the rules).
"""

from __future__ import annotations

import collections
import json

from absl import app, flags
import numpy as np

from mdiff_jax.intent import dataset, embedding, minilm

_DATA = flags.DEFINE_string("data", str(dataset.TRAIN_PATH), "JSON-lines training file.")
_OUTPUT = flags.DEFINE_string("output", None, "where to write the classifier (.npz); default: the cache entry of --data")
_L2 = flags.DEFINE_float("l2", embedding.TrainingConfig.l2, "L2 penalty on the weights.")
_STEPS = flags.DEFINE_integer("steps", embedding.TrainingConfig.steps, "Full-batch Adam steps.")
_LEARNING_RATE = flags.DEFINE_float("learning_rate", embedding.TrainingConfig.learning_rate, "Adam step size.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    examples = dataset.load_labelled(_DATA.value)
    labels = [example.intent_label for example in examples]
    embeddings = minilm.default_encoder().encode([example.text for example in examples])
    config = embedding.TrainingConfig(l2=_L2.value, steps=_STEPS.value, learning_rate=_LEARNING_RATE.value)
    classifier = embedding.train_classifier(
        embeddings, labels, config, training_digest=embedding.file_digest(_DATA.value)
    )
    output = _OUTPUT.value or str(embedding.classifier_path(_DATA.value))
    embedding.save_classifier(classifier, output)
    predicted = np.asarray(classifier.labels)[classifier.probabilities(embeddings).argmax(axis=1)]
    summary = {
        "output": output,
        "n": len(examples),
        "label_counts": dict(collections.Counter(labels)),
        "train_accuracy_without_rules": float(np.mean(predicted == np.asarray(labels))),
        "config": {"l2": config.l2, "steps": config.steps, "learning_rate": config.learning_rate},
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
