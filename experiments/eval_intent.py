"""Evaluates the intent backends on the held-out sets.

    python -m experiments.eval_intent [--out=runs/intent_eval]
    python -m experiments.eval_intent --data=FILE.jsonl [--backend=embedding|keyword|llm]

Without ``--data`` it scores every method (the learned default ``embedding``, the ``keyword`` baseline, and the
``llm`` endpoint when ``MDIFF_LLM_BASE_URL`` and ``MDIFF_LLM_MODEL`` are set) on every held-out set
(``heldout_v5.jsonl``, ``heldout_v3.jsonl``, ``heldout_v2.jsonl``, ``intent_heldout.jsonl``, ``blind_v2.jsonl``), prints a Markdown table of accuracy and
expected calibration error, and writes ``report.json`` (everything, errors included) and ``confusion.md`` (one 4x4
confusion matrix per method and set) into ``--out``.

With ``--data`` it scores one backend on one file and prints one JSON line ``{"accuracy", "n", "ece",
"confusion": {expected: {predicted: count}}, "per_category", "errors", ...}``; a malformed line stops the program
with an error naming the file and the line number (exit status 1). For the LLM backend,
``--llm_base_url``/``--llm_model``/``--llm_api_key`` override the ``MDIFF_LLM_*`` variables.
"""

from __future__ import annotations

import collections
import json
import pathlib
import sys

from absl import app, flags
import numpy as np

from mdiff_jax import intent
from mdiff_jax.intent import dataset, head
from mdiff_jax.intent.decision import BACKENDS, KNOWN_STRATEGIES

_DATA = flags.DEFINE_string("data", None, "One JSON-lines file of labelled utterances (default: all held-out sets).")
_BACKEND = flags.DEFINE_enum("backend", "embedding", list(BACKENDS), "Backend to evaluate with --data.")
_OUT = flags.DEFINE_string("out", "runs/intent_eval", "Where the table run writes report.json and confusion.md.")
_STRATEGIES = flags.DEFINE_list("strategies", list(KNOWN_STRATEGIES), "The planner's heads, in head order.")
_LLM_BASE_URL = flags.DEFINE_string("llm_base_url", None, "LLM backend: chat-completions base URL.")
_LLM_MODEL = flags.DEFINE_string("llm_model", None, "LLM backend: model name.")
_LLM_API_KEY = flags.DEFINE_string("llm_api_key", None, "LLM backend: API key.")

HELDOUT_SETS = {"heldout_v5": dataset.HELDOUT_V5_PATH, "heldout_v3": dataset.HELDOUT_V3_PATH,
                "heldout_v2": dataset.HELDOUT_V2_PATH,
                "heldout_v4": dataset.HELDOUT_PATH, "blind_v2": dataset.BLIND_V2_PATH}


def _llm_config():
    from mdiff_jax.intent import llm  # pylint: disable=import-outside-toplevel

    overrides = {"base_url": _LLM_BASE_URL.value, "model": _LLM_MODEL.value, "api_key": _LLM_API_KEY.value}
    return llm.LLMConfig.from_env(**{k: v for k, v in overrides.items() if v is not None})


def _backend(name: str) -> intent.IntentBackend:
    if name == "llm":
        from mdiff_jax.intent import llm  # pylint: disable=import-outside-toplevel

        return llm.LLMBackend(_llm_config())
    return intent.get_backend(name)


def evaluate(examples: list[dataset.LabelledUtterance], backend: intent.IntentBackend, strategies) -> dict:
    """Runs a backend over labelled examples.

    Args:
        examples: the labelled utterances.
        backend: the intent backend.
        strategies: the planner's heads.

    Returns:
        The report: accuracy, n, ece (10 bins over the decisions' confidence), confusion (expected -> predicted ->
        count), per_category and per_language ("en" where a line names none) accuracy, low_confidence (decisions
        that kept the strategy in force) and the misclassified examples.
    """
    warm = getattr(backend, "warm", None) or getattr(getattr(backend, "reader", None), "warm", None)
    if warm is not None:
        warm([turn for example in examples for turn in (*example.history, example.text)])
    confusion = {expected: dict.fromkeys(strategies, 0) for expected in strategies}
    errors, confidence, correct = [], [], []
    by_category, by_language = collections.defaultdict(list), collections.defaultdict(list)
    low_confidence = 0
    for example in examples:
        decision = intent.parse(example.text, example.history, backend=backend, strategies=strategies)
        confusion.setdefault(example.strategy, dict.fromkeys(strategies, 0))[decision.strategy] += 1
        right = decision.strategy == example.strategy
        confidence.append(decision.confidence)
        correct.append(right)
        by_category[example.category or "all"].append(right)
        by_language[example.language or "en"].append(right)
        low_confidence += bool(getattr(decision, "low_confidence", False))
        if not right:
            errors.append({"line": example.line, "text": example.text, "history": list(example.history),
                           "category": example.category, "expected": example.strategy,
                           "predicted": decision.strategy, "confidence": round(decision.confidence, 4),
                           "rationale": decision.rationale})
    n = len(examples)
    return {
        "accuracy": (n - len(errors)) / n if n else 0.0,
        "n": n,
        "ece": head.expected_calibration_error(np.array(confidence), np.array(correct)),
        "confusion": confusion,
        "per_category": _accuracy_by(by_category),
        "per_language": _accuracy_by(by_language),
        "low_confidence": low_confidence,
        "errors": errors,
        "backend": backend.name,
    }


def _accuracy_by(hits_by_name: dict) -> dict:
    return {name: {"n": len(hits), "accuracy": float(np.mean(hits))} for name, hits in sorted(hits_by_name.items())}


def confusion_markdown(confusion: dict, strategies) -> str:
    """A Markdown 4x4 confusion matrix: rows are the expected strategy, columns the predicted one."""
    lines = ["| expected \\ predicted | " + " | ".join(strategies) + " |", "|---" * (len(strategies) + 1) + "|"]
    for expected in strategies:
        lines.append(f"| {expected} | " + " | ".join(str(confusion[expected][p]) for p in strategies) + " |")
    return "\n".join(lines)


def _table(strategies) -> None:
    """Every method on every held-out set: prints the table, writes report.json and confusion.md."""
    methods = ["embedding", "keyword"]
    if not _llm_config().missing():
        methods.append("llm")
    report = {}
    for method in methods:
        backend = _backend(method)
        for name, path in HELDOUT_SETS.items():
            report[f"{method}/{name}"] = evaluate(dataset.load_labelled(path, strategies), backend, strategies)
    rows = ["| method | held-out set | n | accuracy | ECE |", "|---|---|---|---|---|"]
    rows += [f"| {key.split('/')[0]} | {key.split('/')[1]} | {r['n']} | {r['accuracy']:.3f} | {r['ece']:.3f} |"
             for key, r in report.items()]
    print("\n".join(rows))
    out = pathlib.Path(_OUT.value)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1, ensure_ascii=False))
    sections = [f"### {key}\n\naccuracy {r['accuracy']:.3f} (n={r['n']})\n\n"
                + confusion_markdown(r["confusion"], strategies) for key, r in report.items()]
    (out / "confusion.md").write_text("\n\n".join(["\n".join(rows), *sections]) + "\n")
    print(f"wrote {out / 'report.json'} and {out / 'confusion.md'}")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise app.UsageError(f"Unexpected arguments: {argv[1:]}")
    try:
        strategies = intent.validate_strategies(tuple(_STRATEGIES.value))
        examples = dataset.load_labelled(_DATA.value, strategies) if _DATA.value else None
    except (OSError, ValueError, TypeError) as error:
        sys.exit(f"eval_intent: {error}")
    if examples is None:
        _table(strategies)
        return
    print(json.dumps(evaluate(examples, _backend(_BACKEND.value), strategies), ensure_ascii=False))


if __name__ == "__main__":
    app.run(main)
