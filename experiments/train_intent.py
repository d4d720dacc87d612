"""Trains the default intent head and writes it where the intent module looks for it (its cache, by default).

    python -m experiments.train_intent [--output=FILE.npz] [--size=6000] [--foreign_size=3000] [--seed=0]
        [--data=FILE.jsonl,...] [--hidden=256] [--epochs=100] [--l2=1e-5] [--dropout=0.1] [--learning_rate=2e-3]

Generates the seeded training sets (:mod:`mdiff_jax.intent.generate` in English,
:mod:`mdiff_jax.intent.generate_foreign` in German, French, Spanish and Chinese), splits 15 % off by text hash for
validation, adds the hand-written labelled files of ``--data`` (default: ``dataset.TRAINING_FILES``), drops every
sentence that a held-out file contains, embeds everything with all-MiniLM-L6-v2 (a few
minutes on two CPU cores), trains the MLP head, fits its temperature on the validation split, writes the head, and
prints one JSON line: example counts, temperature, and train / validation accuracy and expected calibration error.
Held-out files are read only to drop such sentences.
"""

from __future__ import annotations

import json
import time

from absl import app, flags

from mdiff_jax.intent import dataset, embedding, head, training

_OUTPUT = flags.DEFINE_string("output", None, "Where to write the head (.npz; default: the cache).")
_SIZE = flags.DEFINE_integer("size", 6000, "Generated English examples drawn (before duplicates are dropped).")
_FOREIGN_SIZE = flags.DEFINE_integer("foreign_size", 3000, "Generated non-English examples drawn.")
_SEED = flags.DEFINE_integer("seed", 0, "Generator and training seed.")
_DATA = flags.DEFINE_list("data", [str(path) for path in dataset.TRAINING_FILES],
                          "Hand-written labelled files added to the generated set (empty: generated only).")
_HIDDEN = flags.DEFINE_integer("hidden", head.HeadConfig.hidden, "Hidden width.")
_EPOCHS = flags.DEFINE_integer("epochs", head.HeadConfig.epochs, "Training epochs.")
_L2 = flags.DEFINE_float("l2", head.HeadConfig.l2, "L2 penalty on the weights.")
_DROPOUT = flags.DEFINE_float("dropout", head.HeadConfig.dropout, "Dropout on the hidden layer.")
_LEARNING_RATE = flags.DEFINE_float("learning_rate", head.HeadConfig.learning_rate, "Peak Adam step size.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    start = time.time()
    config = head.HeadConfig(hidden=_HIDDEN.value, epochs=_EPOCHS.value, l2=_L2.value, dropout=_DROPOUT.value,
                             learning_rate=_LEARNING_RATE.value, seed=_SEED.value)
    trained, report = training.build_head(_SEED.value, _SIZE.value, _FOREIGN_SIZE.value, _DATA.value, config)
    output = _OUTPUT.value or str(embedding.default_head_path())
    trained.save(output)
    summary = {"output": output, **report, "seconds": round(time.time() - start, 1)}
    print(json.dumps(summary))


if __name__ == "__main__":
    app.run(main)
