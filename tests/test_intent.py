"""Tests of the intent module: the default learned head (trained from the package's data on first use), low
confidence, errors, the encoder, training and evaluation.

Utterances the learned head must classify come from the held-out file ``heldout_v5.jsonl`` (chosen by position,
not by outcome); the MiniLM encoder is loaded once per module and shared.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ensure_default_intent_head
from mdiff_jax import intent
from mdiff_jax.config import DEFAULT_STRATEGIES
from mdiff_jax.intent import dataset, embedding, head, minilm, ngrams

REPO = Path(__file__).resolve().parents[1]
# Measured with `python -m experiments.eval_intent` for the default head (see data/README.md). The gated check
# allows MARGIN below: about two utterances of 168-220 whose near-tied probabilities flip with floating-point
# differences between machines, in the encoder and in the head's training from the same data and seed on first use.
MEASURED = {"heldout_v5": 216 / 220, "heldout_v3": 207 / 220, "heldout_v2": 166 / 168, "heldout_v4": 193 / 202,
            "blind_v2": 213 / 216}
MARGIN = 0.012  # 2 of 168, 2 of 202, 2 of 216, 2 of 220
HELDOUT = {"heldout_v5": dataset.HELDOUT_V5_PATH, "heldout_v3": dataset.HELDOUT_V3_PATH,
           "heldout_v2": dataset.HELDOUT_V2_PATH, "heldout_v4": dataset.HELDOUT_PATH, "blind_v2": dataset.BLIND_V2_PATH}


@pytest.fixture(scope="module")
def embedding_backend():
    ensure_default_intent_head()
    return intent.get_backend("embedding")


def test_the_default_head_is_trained_on_first_use_and_cached(tmp_path, monkeypatch):
    built = []

    def build_head():
        built.append(True)
        return _bias_head([0, 1, 0, 0, 0]), {}

    from mdiff_jax.intent import training  # pylint: disable=import-outside-toplevel

    monkeypatch.setenv("MDIFF_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(training, "build_head", build_head)
    embedding.load_head.cache_clear()
    try:
        first = embedding.load_head()
        assert built == [True] and embedding.default_head_path().is_file()
        assert embedding.default_head_path().parent == tmp_path / "intent"
        embedding.load_head.cache_clear()
        again = embedding.load_head()  # read from the cache: no second build
        assert built == [True] and np.array_equal(again.b2, first.b2)
    finally:
        embedding.load_head.cache_clear()


def _first_per_category_and_strategy() -> list[dataset.LabelledUtterance]:
    """The first held-out v5 line of each (category, strategy) pair, in file order: 7 x 4 = 28 lines."""
    chosen, seen = [], set()
    for example in dataset.load_labelled(dataset.HELDOUT_V5_PATH):
        if (example.category, example.strategy) not in seen:
            seen.add((example.category, example.strategy))
            chosen.append(example)
    return chosen


def test_default_head_is_small_cached_and_keyed_by_its_sources(embedding_backend):
    path = embedding.default_head_path()
    assert path.is_file() and path.stat().st_size < 2_000_000  # the backend fixture built or found it
    assert path.parent.parent == Path(os.environ.get("MDIFF_CACHE_DIR", Path.home() / ".cache" / "mdiff_jax"))
    loaded = head.Head.load(path)
    assert loaded.w1.shape == (2 * 384 + len(DEFAULT_STRATEGIES), loaded.b1.shape[0])
    assert loaded.grams is not None and loaded.grams.shape == (2, ngrams.BUCKETS, len(head.OUTPUTS))
    assert loaded.w2.shape == (loaded.b1.shape[0], len(head.OUTPUTS)) and 0.1 < loaded.temperature < 20


def test_heldout_lines_of_every_category(embedding_backend):
    """One held-out v5 line per category and strategy (28). The default head gets all 28 right; the floors allow
    two flips overall, one per category."""
    examples = _first_per_category_and_strategy()
    assert len(examples) == 28
    embedding_backend.warm([turn for example in examples for turn in (*example.history, example.text)])
    hits = {}
    for example in examples:
        decision = intent.parse(example.text, example.history, backend=embedding_backend)
        hits.setdefault(example.category, []).append(decision.strategy == example.strategy)
    assert sum(map(sum, hits.values())) >= 26, hits
    assert all(sum(values) >= 3 for values in hits.values()), hits


def test_decision_fields_history_and_strategy_ids(embedding_backend):
    examples = [e for e in dataset.load_labelled(dataset.HELDOUT_V2_PATH) if e.history and e.strategy != "base"]
    example = examples[0]
    decision = intent.parse(example.text, example.history, backend=embedding_backend)
    assert isinstance(decision, intent.Decision) and decision.rationale.startswith("[embedding]")
    assert "turn 2" in decision.rationale
    # The confidence is the head's calibrated probability of the chosen strategy at the last turn, said in the
    # strategy that the earlier turns left in force: a decision that reported another turn's or strategy's
    # probability (or the unscaled logits' softmax) fails this.
    before = intent.parse(example.history[-1], example.history[:-1], backend=embedding_backend).strategy
    final, _ = embedding_backend.probabilities(example.text, before)
    assert decision.confidence == pytest.approx(float(final[embedding.KNOWN_STRATEGIES.index(decision.strategy)]), abs=1e-6)
    reordered = ("comfortable", "base", "conservative", "aggressive")
    again = intent.parse(example.text, example.history, backend=embedding_backend, strategies=reordered)
    assert again.strategy == decision.strategy and again.strategy_id(reordered) == reordered.index(decision.strategy)
    with pytest.raises(dataclasses.FrozenInstanceError):
        decision.strategy = "base"  # type: ignore[misc]


class _FixedEncoder:
    """Maps every text to the same vector, so the head's bias alone decides."""

    embedding_dim = 384

    def encode(self, texts):
        return np.ones((len(texts), 384), np.float32) / np.sqrt(384)


def _bias_head(bias: list[float]) -> head.Head:
    """A head whose logits are ``bias`` whatever the input (zero weights)."""
    width = 4
    return head.Head(np.zeros((2 * 384 + 4, width), np.float32), np.zeros(width, np.float32),
                     np.zeros((width, 5), np.float32), np.asarray(bias, np.float32))


def test_low_confidence_keeps_the_current_strategy_and_says_so():
    # Logits (keep, base, aggressive, conservative, comfortable) = (-10, 0, 0.3, 0, 0): aggressive is best with
    # e^0.3 / (3 + e^0.3) = 0.31, below the 0.5 threshold, so the strategy in force (base) stays.
    backend = embedding.EmbeddingBackend(encoder=_FixedEncoder(), head=_bias_head([-10, 0, 0.3, 0, 0]))
    decision = intent.parse("whatever", backend=backend)
    assert decision.strategy == "base" and decision.low_confidence
    assert "unsure" in decision.rationale and "keeping base" in decision.rationale
    assert decision.confidence == pytest.approx(1 / (3 + np.exp(0.3)), abs=1e-4)
    sure = embedding.EmbeddingBackend(encoder=_FixedEncoder(), head=_bias_head([-10, 0, 0.3, 0, 0]), threshold=0.3)
    assert intent.parse("whatever", backend=sure).strategy == "aggressive"
    # A turn that keeps the strategy in force ("keep" logit dominant) is not a low-confidence decision.
    keeping = embedding.EmbeddingBackend(encoder=_FixedEncoder(), head=_bias_head([5, 0, 0, 0, 0]))
    kept = intent.parse("thanks", history=["x"], backend=keeping)
    assert kept.strategy == "base" and not kept.low_confidence and "keeps base" in kept.rationale
    with pytest.raises(ValueError, match="threshold"):
        embedding.EmbeddingBackend(encoder=_FixedEncoder(), head=_bias_head([0] * 5), threshold=1.5)


def test_missing_head_falls_back_to_base():
    backend = embedding.EmbeddingBackend(encoder=_FixedEncoder(), head=_bias_head([-10, 0, 0, 5, 0]))
    decision = intent.parse("It's snowing hard", backend=backend, strategies=("base", "aggressive"))
    assert decision.strategy == "base" and "no conservative head" in decision.rationale
    with pytest.raises(ValueError, match="not among the planner's heads"):
        intent.Decision("comfortable", 0.5, "x").strategy_id(("base", "aggressive"))


@pytest.mark.parametrize(
    "kwargs,error,message",
    [
        ({"utterance": 42}, TypeError, "utterance must be a string"),
        ({"utterance": "   "}, ValueError, "must not be empty"),
        ({"utterance": "ok", "history": "I'm late"}, TypeError, "history must be a sequence"),
        ({"utterance": "ok", "history": ["I'm late", 3]}, TypeError, r"history\[1\] must be a string"),
        ({"utterance": "ok", "strategies": ("base", "sporty")}, ValueError, "Unknown strategy name"),
        ({"utterance": "ok", "strategies": ("aggressive", "conservative")}, ValueError, "must include 'base'"),
        ({"utterance": "ok", "strategies": ("base", "base")}, ValueError, "repeats a name"),
        ({"utterance": "ok", "strategies": "base"}, TypeError, "sequence of strategy names"),
        ({"utterance": "ok", "backend": "gpt"}, ValueError, "Unknown intent backend"),
        ({"utterance": "ok", "backend": 3}, TypeError, "backend must be"),
    ],
)
def test_bad_input_errors(kwargs, error, message):
    with pytest.raises(error, match=message):
        intent.parse(**kwargs)


def test_decision_validates_its_fields():
    with pytest.raises(ValueError, match="confidence"):
        intent.Decision("base", 1.5, "too sure")
    with pytest.raises(ValueError, match="strategy"):
        intent.Decision("", 0.5, "no name")
    assert intent.Decision("base", 0.5, "positional, as before").low_confidence is False


def test_head_file_with_other_outputs_is_rejected(tmp_path):
    path = tmp_path / "head.npz"
    _bias_head([0] * 5).save(path)
    assert head.Head.load(path).temperature == 1.0
    with np.load(path) as archive:
        arrays = dict(archive)
    arrays["outputs"] = np.array(["none", "base", "sporty", "conservative", "comfortable"])
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="head outputs"):
        head.Head.load(path)


def test_minilm_matches_sentence_transformers_reference():
    encoder = minilm.default_encoder()
    vectors = encoder.encode(["The weather is lovely today.", "It's so sunny outside!", "He drove to the stadium."])
    assert vectors.shape == (3, 384)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    # model.similarity(...) for all-MiniLM-L6-v2, as printed in the sentence-transformers quickstart.
    expected = np.array([[1.0, 0.6660, 0.1046], [0.6660, 1.0, 0.1411], [0.1046, 0.1411, 1.0]])
    np.testing.assert_allclose(vectors @ vectors.T, expected, atol=2e-3)


def test_minilm_batching_is_consistent():
    encoder = minilm.default_encoder()
    sentences = ["We are running late for the airport.", "We're behind schedule to catch our plane.", "I like jazz."]
    vectors = encoder.encode(sentences)
    assert vectors[0] @ vectors[1] > 0.5 > 0.15 > vectors[0] @ vectors[2]
    one_by_one = np.concatenate([encoder.encode([sentence]) for sentence in sentences])
    np.testing.assert_allclose(one_by_one, vectors, atol=1e-5)


def test_embedding_cache_survives_eviction(monkeypatch):
    class CountingEncoder(_FixedEncoder):
        def __init__(self):
            self.encoded = []

        def encode(self, texts):
            self.encoded.extend(texts)
            return np.array([[len(text)] + [1.0] * 383 for text in texts], np.float32)

    monkeypatch.setattr(embedding, "_EMBEDDING_CACHE_SIZE", 2)
    encoder = CountingEncoder()
    backend = embedding.EmbeddingBackend(encoder=encoder, head=_bias_head([0] * 5))
    vectors = backend.embed(["a", "bb", "ccc", "a"])  # more new texts than the cache holds
    np.testing.assert_array_equal(vectors[:, 0], [1, 2, 3, 1])
    backend.embed(["ccc"])
    assert encoder.encoded == ["a", "bb", "ccc"]  # "ccc" came from the cache


def test_shipped_data_independence():
    categories = {"direct", "negation", "contrast", "hedging", "implicit", "correction", "non_english"}
    for path in (dataset.HELDOUT_V5_PATH, dataset.HELDOUT_V3_PATH, dataset.HELDOUT_V2_PATH):
        lines = dataset.load_labelled(path)
        assert len(lines) >= 150, path
        counts = {s: sum(e.strategy == s for e in lines) for s in DEFAULT_STRATEGIES}
        assert min(counts.values()) == max(counts.values()), (path, counts)  # balanced
        assert {e.category for e in lines} == categories, path
        assert all(bool(e.history) == (e.category == "correction") for e in lines), path
    for path in (dataset.HELDOUT_V5_PATH, dataset.HELDOUT_V3_PATH):
        lines = dataset.load_labelled(path)
        assert {e.language for e in lines if e.category == "non_english"} == {"de", "fr", "es", "zh"}, path
    trained_on = set()
    for path in dataset.TRAINING_FILES:
        trained_on |= {e.text.lower() for e in dataset.load_labelled(path)}
    for path in dataset.HELDOUT_FILES:
        assert not trained_on & {e.text.lower() for e in dataset.load_labelled(path)}, path


def _write_jsonl(path: Path, rows: list[object]) -> Path:
    path.write_text("".join((row if isinstance(row, str) else json.dumps(row)) + "\n" for row in rows))
    return path


def test_dataset_errors_name_file_and_line(tmp_path):
    cases = {
        "invalid JSON": "{oops",
        "expected a JSON object": "[1, 2]",
        "missing or non-string field 'strategy'": {"text": "hi"},
        "unknown strategy 'sporty'": {"text": "hi", "strategy": "sporty"},
        "empty text": {"text": " ", "strategy": "base"},
        "'history' must be a list": {"text": "ok", "strategy": "base", "history": "late"},
        "'category' must be a string": {"text": "ok", "strategy": "base", "category": 3},
        "'language' must be a string": {"text": "ok", "strategy": "base", "language": ["de"]},
        "'current' must be one of": {"text": "ok", "strategy": "base", "current": "sporty", "history": ["x"]},
        "needs a 'history'": {"text": "ok", "strategy": "base", "current": "aggressive"},
    }
    for message, bad_line in cases.items():
        path = _write_jsonl(tmp_path / "bad.jsonl", [{"text": "fine", "strategy": "base"}, bad_line])
        with pytest.raises(dataset.DatasetError, match=re.escape(f"{path}:2: ") + ".*" + re.escape(message)):
            dataset.load_labelled(path)


class _StubBackend:
    """Answers from a table, to test the evaluation's bookkeeping without a model."""

    name = "stub"

    def __init__(self, answers):
        self.answers = answers

    def decide(self, utterance, history, strategies):
        strategy, confidence = self.answers[utterance]
        return intent.Decision(strategy, confidence, "stub", low_confidence=confidence < 0.5)


def test_evaluate_counts_confusion_categories_and_ece(tmp_path):
    from experiments import eval_intent  # pylint: disable=import-outside-toplevel

    rows = [{"text": "a", "strategy": "conservative", "category": "implicit", "language": "de"},
            {"text": "b", "strategy": "aggressive", "history": ["x"], "category": "correction"},
            {"text": "c", "strategy": "comfortable", "category": "implicit"}]
    examples = dataset.load_labelled(_write_jsonl(tmp_path / "mini.jsonl", rows))
    backend = _StubBackend({"a": ("conservative", 1.0), "b": ("aggressive", 1.0), "c": ("base", 0.4)})
    report = eval_intent.evaluate(examples, backend, DEFAULT_STRATEGIES)
    assert report["n"] == 3 and report["accuracy"] == pytest.approx(2 / 3)
    assert report["confusion"]["comfortable"]["base"] == 1 and report["low_confidence"] == 1
    assert report["per_category"]["implicit"] == {"n": 2, "accuracy": 0.5}
    assert report["per_language"] == {"de": {"n": 1, "accuracy": 1.0}, "en": {"n": 2, "accuracy": 0.5}}
    # Bins: two right at confidence 1.0 (gap 0), one wrong at 0.4 (gap 0.4), each weighted by its share.
    assert report["ece"] == pytest.approx(0.4 / 3)
    (error,) = report["errors"]
    assert error["line"] == 3 and error["expected"] == "comfortable" and error["predicted"] == "base"
    table = eval_intent.confusion_markdown(report["confusion"], DEFAULT_STRATEGIES)
    assert table.splitlines()[0].startswith("| expected \\ predicted | base |") and len(table.splitlines()) == 6


def _run(module: str, *args: str, timeout: int = 60) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_eval_intent_program_prints_one_json_line(tmp_path):
    data = _write_jsonl(
        tmp_path / "two.jsonl",
        [{"text": "Please hurry, I'm late.", "strategy": "aggressive"}, {"text": "Thanks.", "strategy": "base"}],
    )
    result = _run("experiments.eval_intent", f"--data={data}", "--backend=keyword")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    report = json.loads(lines[0])
    assert {"accuracy", "n", "ece", "confusion", "errors"} <= set(report)
    assert report["n"] == 2 and report["accuracy"] == 1.0 and report["errors"] == []


def test_eval_intent_program_reports_bad_line(tmp_path):
    data = _write_jsonl(tmp_path / "broken.jsonl", [{"text": "Hurry!", "strategy": "aggressive"}, "not json"])
    result = _run("experiments.eval_intent", f"--data={data}", "--backend=keyword")
    assert result.returncode == 1
    assert f"{data}:2" in result.stderr and result.stdout == ""


def test_train_intent_program_end_to_end(tmp_path):
    output = tmp_path / "head.npz"
    result = _run("experiments.train_intent", f"--output={output}", "--size=120", "--foreign_size=40", "--data=", "--epochs=3",
                  "--hidden=16", timeout=240)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["generated_train"] + summary["generated_validation"] > 80 and summary["temperature"] > 0
    # ECE is a bin-mass-weighted sum of |confidence - accuracy| gaps, so by the triangle inequality it is at least the
    # overall gap |mean confidence - accuracy|; an unweighted or signed sum over bins breaks this. 1e-6: the mean
    # confidence is a float32 mean, the ECE a float64 sum.
    validation = summary["validation"]
    assert validation["ece"] >= abs(validation["mean_confidence"] - validation["accuracy"]) - 1e-6
    trained = head.Head.load(output)
    assert trained.w1.shape == (2 * 384 + 4, 16) and trained.temperature == pytest.approx(summary["temperature"])


@pytest.mark.skipif(not os.environ.get("MDIFF_INTENT_HELDOUT"), reason="set MDIFF_INTENT_HELDOUT=1 (embeds ~600)")
@pytest.mark.parametrize("name", list(HELDOUT))
def test_heldout_accuracy(embedding_backend, name):
    from experiments import eval_intent  # pylint: disable=import-outside-toplevel

    report = eval_intent.evaluate(dataset.load_labelled(HELDOUT[name]), embedding_backend, DEFAULT_STRATEGIES)
    assert report["accuracy"] >= MEASURED[name] - MARGIN, report["errors"]
