"""Evaluates an intent backend on a labelled JSON-lines file and prints one JSON line.

    python -m experiments.eval_intent --data=FILE.jsonl [--backend=embedding|keyword|llm]

Each line of FILE is ``{"text": ..., "strategy": ...}``, optionally with ``"history": [earlier turns]``. The output
is ``{"accuracy": a, "n": n, "confusion": {expected: {predicted: count}}, "errors": [...], ...}`` on stdout; a
malformed line stops the program with an error naming the file and the line number (exit status 1).
For the LLM backend, ``--llm_base_url``/``--llm_model``/``--llm_api_key`` override the ``MDIFF_LLM_*`` variables.
"""

from __future__ import annotations

import json
import sys

from absl import app, flags

from mdiff_jax import intent
from mdiff_jax.intent import dataset
from mdiff_jax.intent.decision import BACKENDS, KNOWN_STRATEGIES

_DATA = flags.DEFINE_string("data", None, "JSON-lines file of labelled utterances.")
_BACKEND = flags.DEFINE_enum("backend", "embedding", list(BACKENDS), "Intent backend to evaluate.")
_STRATEGIES = flags.DEFINE_list("strategies", list(KNOWN_STRATEGIES), "The planner's heads, in head order.")
_LEXICON_WEIGHT = flags.DEFINE_float(
    "lexicon_weight", None, "Embedding backend only: weight of the lexicon blend (0 = embedding alone)."
)
_LLM_BASE_URL = flags.DEFINE_string("llm_base_url", None, "LLM backend: chat-completions base URL.")
_LLM_MODEL = flags.DEFINE_string("llm_model", None, "LLM backend: model name.")
_LLM_API_KEY = flags.DEFINE_string("llm_api_key", None, "LLM backend: API key.")


def _backend() -> intent.IntentBackend:
    """The backend named by the flags (with their overrides)."""
    if _BACKEND.value == "embedding" and _LEXICON_WEIGHT.value is not None:
        from mdiff_jax.intent import embedding  # pylint: disable=import-outside-toplevel

        return intent.offline_backend(embedding.EmbeddingBackend(lexicon_weight=_LEXICON_WEIGHT.value))
    if _BACKEND.value == "llm":
        from mdiff_jax.intent import llm  # pylint: disable=import-outside-toplevel

        overrides = {"base_url": _LLM_BASE_URL.value, "model": _LLM_MODEL.value, "api_key": _LLM_API_KEY.value}
        return llm.LLMBackend(llm.LLMConfig.from_env(**{k: v for k, v in overrides.items() if v is not None}))
    return intent.get_backend(_BACKEND.value)


def evaluate(examples: list[dataset.LabelledUtterance], backend: intent.IntentBackend, strategies) -> dict:
    """Runs a backend over labelled examples.

    Args:
        examples: the labelled utterances.
        backend: the intent backend.
        strategies: the planner's heads.

    Returns:
        The report: accuracy, n, confusion (expected -> predicted -> count) and the misclassified examples.
    """
    warm = getattr(getattr(backend, "reader", None), "warm", None)
    if warm is not None:
        # One batched encoder pass over every clause instead of one small pass per example.
        warm([turn for example in examples for turn in (*example.history, example.text)])
    confusion = {expected: dict.fromkeys(strategies, 0) for expected in strategies}
    errors = []
    for example in examples:
        decision = intent.parse(example.text, example.history, backend=backend, strategies=strategies)
        confusion.setdefault(example.strategy, dict.fromkeys(strategies, 0))[decision.strategy] += 1
        if decision.strategy != example.strategy:
            errors.append(
                {
                    "line": example.line,
                    "text": example.text,
                    "history": list(example.history),
                    "expected": example.strategy,
                    "predicted": decision.strategy,
                    "confidence": round(decision.confidence, 4),
                    "rationale": decision.rationale,
                }
            )
    n = len(examples)
    return {
        "accuracy": (n - len(errors)) / n if n else 0.0,
        "n": n,
        "confusion": confusion,
        "errors": errors,
        "backend": backend.name,
    }


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    if not _DATA.value:
        raise app.UsageError("--data=FILE.jsonl is required")
    strategies = tuple(_STRATEGIES.value)
    try:
        strategies = intent.validate_strategies(strategies)
        examples = dataset.load_labelled(_DATA.value, strategies)
    except (OSError, ValueError, TypeError) as error:
        sys.exit(f"eval_intent: {error}")
    print(json.dumps(evaluate(examples, _backend(), strategies)))


if __name__ == "__main__":
    app.run(main)
