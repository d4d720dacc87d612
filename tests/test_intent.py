"""Tests of the intent module: meanings, negation, contrast, safety priority, history, errors, encoder, eval program.

The example utterances here were written for these tests and appear in none of the shipped data files (a test
checks that), so they exercise generalisation rather than memory. Only a handful are embedded: the MiniLM encoder
is loaded once per session and every test shares it.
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

from mdiff_jax import intent
from mdiff_jax.config import DEFAULT_STRATEGIES
from mdiff_jax.intent import dataset, embedding, keyword, minilm, rules

REPO = Path(__file__).resolve().parents[1]

# (utterance, expected strategy); none of these is in the training, development or held-out files.
MEANINGS = [
    # Time pressure and explicit wishes for speed or assertiveness.
    ("My flight to Madrid boards in twenty-five minutes.", "aggressive"),
    ("I'm going to be late for my shift at the bakery.", "aggressive"),
    ("Please put your foot down, I'm late for the dentist.", "aggressive"),
    ("Drive more assertively at the roundabouts.", "aggressive"),
    # Safety concerns.
    ("It's snowing heavily and the road looks slippery.", "conservative"),
    ("There's a crowd of kids near the school gate.", "conservative"),
    ("My mother is very anxious in traffic.", "conservative"),
    ("Keep a good distance from the van in front.", "conservative"),
    # Ride quality.
    ("My wife is seven months pregnant.", "comfortable"),
    ("I'm carrying a tray of champagne flutes.", "comfortable"),
    ("I get motion sickness on long rides.", "comfortable"),
    ("My toddler just nodded off in the back.", "comfortable"),
    # No preference, a bare destination, back to normal.
    ("Take me to the Science Museum.", "base"),
    ("Just drive in your ordinary way, thanks.", "base"),
    ("Please switch back to your default style.", "base"),
]

NEGATIONS = [
    ("Honestly, I'm not in a hurry today.", "base"),
    ("There's no need to rush today.", "base"),
    ("I really don't care about comfort on this trip.", "base"),
    ("I can't be late for this exam.", "aggressive"),
    ("Don't drive so fast, please.", "conservative"),
    ("I'm not feeling well at all.", "comfortable"),
    ("No rush, my grandmother is asleep in the back.", "comfortable"),
]

CONTRASTS = [
    ("Forget comfort, I need to be there in ten minutes.", "aggressive"),
    ("I'd normally like a smooth ride, but today I'm really late.", "aggressive"),
    ("I was in a hurry earlier, but now please just drive normally.", "base"),
    ("Even though we're late, please be gentle, my back hurts.", "comfortable"),
]

SAFETY_BEATS_HURRY = [
    "I'm late for work but the roads are icy.",
    "Hurry up, even though it's foggy tonight.",
    "We need to be quick, there are lots of cyclists around though.",
    "My train leaves in ten minutes and it's pouring with rain.",
]


@pytest.fixture(scope="module")
def embedding_backend():
    return intent.get_backend("embedding")


@pytest.mark.parametrize("utterance,expected", MEANINGS + NEGATIONS + CONTRASTS)
def test_embedding_backend_meanings(embedding_backend, utterance, expected):
    decision = intent.parse(utterance, backend=embedding_backend)
    assert decision.strategy == expected, decision.rationale


@pytest.mark.parametrize("utterance", SAFETY_BEATS_HURRY)
def test_safety_beats_hurry(embedding_backend, utterance):
    decision = intent.parse(utterance, backend=embedding_backend)
    assert decision.strategy == "conservative", decision.rationale
    assert "Safety" in decision.rationale


@pytest.mark.parametrize("utterance,expected", MEANINGS[::2] + NEGATIONS[:3] + CONTRASTS[:1])
def test_keyword_backend_handles_clear_cases(utterance, expected):
    decision = intent.parse(utterance, backend="keyword")
    assert decision.strategy == expected, decision.rationale
    assert decision.rationale.startswith("[keyword]")


def test_decision_fields_and_strategy_id(embedding_backend):
    decision = intent.parse("It's icy and I'm late", backend=embedding_backend)
    assert isinstance(decision, intent.Decision)
    assert decision.strategy == "conservative"
    assert decision.strategy_id() == DEFAULT_STRATEGIES.index("conservative") == 2
    assert 0.0 <= decision.confidence <= 1.0
    assert decision.rationale.startswith("[embedding]") and "icy" in decision.rationale
    with pytest.raises(dataclasses.FrozenInstanceError):
        decision.strategy = "base"  # type: ignore[misc]


def test_strategy_ids_follow_the_given_order(embedding_backend):
    reordered = ("comfortable", "base", "conservative", "aggressive")
    decision = intent.parse("I have a horrible migraine", backend=embedding_backend, strategies=reordered)
    assert decision.strategy == "comfortable"
    assert decision.strategy_id(reordered) == 0


def test_missing_head_falls_back_to_base(embedding_backend):
    decision = intent.parse("It's snowing hard", backend=embedding_backend, strategies=("base", "aggressive"))
    assert decision.strategy == "base"
    assert "no conservative head" in decision.rationale
    with pytest.raises(ValueError, match="not among the planner's heads"):
        intent.Decision("comfortable", 0.5, "x").strategy_id(("base", "aggressive"))


@pytest.mark.parametrize(
    "history,utterance,expected",
    [
        (["I'm late for my flight."], "Thanks.", "aggressive"),
        (["I'm late for my flight."], "ok", "aggressive"),
        (["It's getting really foggy."], "Take me to the harbour.", "conservative"),
        (["I'm late for my flight.", "ok"], "Back to normal, please.", "base"),
        (["I'm late for my flight."], "Actually, my son just fell asleep, be gentle.", "comfortable"),
        # A cancellation only undoes the strategy it names.
        (["My wife is pregnant."], "There's no rush.", "comfortable"),
        (["We're running late."], "Actually, there's no rush anymore.", "base"),
    ],
)
def test_history(embedding_backend, history, utterance, expected):
    decision = intent.parse(utterance, history=history, backend=embedding_backend)
    assert decision.strategy == expected, decision.rationale


def test_history_rationale_says_the_decision_is_kept(embedding_backend):
    decision = intent.parse("Cheers!", history=["The road is covered in black ice."], backend=embedding_backend)
    assert decision.strategy == "conservative"
    assert "keeping conservative" in decision.rationale


@pytest.mark.parametrize(
    "kwargs,error,message",
    [
        ({"utterance": 42}, TypeError, "utterance must be a string"),
        ({"utterance": None}, TypeError, "utterance must be a string"),
        ({"utterance": "   "}, ValueError, "must not be empty"),
        ({"utterance": "ok", "history": "I'm late"}, TypeError, "history must be a sequence"),
        ({"utterance": "ok", "history": ["I'm late", 3]}, TypeError, r"history\[1\] must be a string"),
        ({"utterance": "ok", "history": [""]}, ValueError, r"history\[0\] must not be empty"),
        ({"utterance": "ok", "strategies": ("base", "sporty")}, ValueError, "Unknown strategy name"),
        ({"utterance": "ok", "strategies": ("aggressive", "conservative")}, ValueError, "must include 'base'"),
        ({"utterance": "ok", "strategies": ("base", "base")}, ValueError, "repeats a name"),
        ({"utterance": "ok", "strategies": ()}, ValueError, "must not be empty"),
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


def test_clause_structure():
    clauses = rules.split_clauses("Forget comfort, I need to be there in ten minutes")
    assert [clause.text for clause in clauses] == ["Forget comfort", "I need to be there in ten minutes"]
    assert clauses[0].cancelled and clauses[0].negation == "cancel" and not clauses[1].negation
    later = rules.split_clauses("I'm late but it's icy")
    assert [clause.segment for clause in later] == [0, 1]
    conceded = rules.split_clauses("Even though we're late, drive smoothly")
    assert conceded[0].conceded and not conceded[1].conceded
    # Negations that are themselves preferences are left to the scorer.
    assert rules.split_clauses("I can't be late")[0].negation is None
    assert rules.split_clauses("I'm not in a hurry")[0].negation == "absence"


def test_keyword_polarity_of_prohibitions():
    assert keyword.keyword_probabilities(["don't tailgate"]).argmax() == 3  # conservative
    assert keyword.keyword_probabilities(["stop hesitating"]).argmax() == 2  # aggressive
    assert keyword.keyword_probabilities(["where is the museum"])[0, 0] == 1.0  # no cue: no preference


def test_minilm_matches_sentence_transformers_reference():
    encoder = minilm.default_encoder()
    vectors = encoder.encode(["The weather is lovely today.", "It's so sunny outside!", "He drove to the stadium."])
    assert vectors.shape == (3, 384)
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    # model.similarity(...) for all-MiniLM-L6-v2, as printed in the sentence-transformers quickstart.
    expected = np.array([[1.0, 0.6660, 0.1046], [0.6660, 1.0, 0.1411], [0.1046, 0.1411, 1.0]])
    np.testing.assert_allclose(vectors @ vectors.T, expected, atol=2e-3)


def test_minilm_paraphrases_close_unrelated_far_and_batching_consistent():
    encoder = minilm.default_encoder()
    sentences = ["We are running late for the airport.", "We're behind schedule to catch our plane.", "I like jazz."]
    vectors = encoder.encode(sentences)
    assert vectors[0] @ vectors[1] > 0.5 > 0.15 > vectors[0] @ vectors[2]
    one_by_one = np.concatenate([encoder.encode([sentence]) for sentence in sentences])
    np.testing.assert_allclose(one_by_one, vectors, atol=1e-5)


def test_embedding_cache_survives_eviction(monkeypatch):
    class CountingEncoder:
        embedding_dim = 2

        def __init__(self):
            self.encoded = []

        def encode(self, texts):
            self.encoded.extend(texts)
            return np.array([[len(text), 1.0] for text in texts], np.float32)

    monkeypatch.setattr(embedding, "_EMBEDDING_CACHE_SIZE", 2)
    encoder = CountingEncoder()
    backend = embedding.EmbeddingBackend(encoder=encoder, classifier=embedding.default_classifier())
    vectors = backend.embed(["a", "bb", "ccc", "a"])  # more new texts than the cache holds
    np.testing.assert_array_equal(vectors[:, 0], [1, 2, 3, 1])
    backend.embed(["ccc"])
    assert encoder.encoded == ["a", "bb", "ccc"]  # "ccc" came from the cache


def test_default_classifier_is_trained_on_the_current_training_file():
    classifier = embedding.default_classifier()
    assert classifier.training_digest == embedding.file_digest(dataset.TRAIN_PATH)
    assert embedding.classifier_path().is_file()
    assert set(classifier.labels) == set(intent.INTENT_LABELS)
    assert classifier.weights.shape == (384, len(classifier.labels))


def test_classifier_cache_is_keyed_by_the_training_file_and_survives_corruption(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv(embedding.CACHE_ENV, str(tmp_path / "cache"))
    lines = [json.dumps({"text": text, "strategy": strategy}) for text, strategy in [
        ("I'm late, hurry", "aggressive"), ("please drive carefully", "conservative"),
        ("keep it smooth, I'm carrying a cake", "comfortable"), ("take me home", "base")]]
    lines.append(json.dumps({"text": "thanks", "strategy": "base", "no_preference": True}))
    training = tmp_path / "train.jsonl"
    training.write_text("\n".join(lines) + "\n")
    first = embedding.default_classifier(training)
    path = embedding.classifier_path(training)
    assert path.is_file() and first.training_digest == embedding.file_digest(training)
    np.testing.assert_array_equal(embedding.default_classifier(training).weights, first.weights.astype(np.float32))
    path.write_bytes(b"not an npz")
    with caplog.at_level("WARNING"):
        again = embedding.default_classifier(training)
    assert str(path) in caplog.text and "unreadable" in caplog.text
    np.testing.assert_allclose(again.weights, first.weights)
    training.write_text("\n".join(lines + [json.dumps({"text": "just drive", "strategy": "base"})]) + "\n")
    assert embedding.classifier_path(training) != path  # an edited training file gets its own cache entry


def test_training_is_fast_and_learns_a_toy_set():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(5, 16))
    labels = [intent.INTENT_LABELS[index % 5] for index in range(100)]
    points = np.stack([centres[index % 5] + 0.1 * rng.normal(size=16) for index in range(100)])
    classifier = embedding.train_classifier(points, labels, embedding.TrainingConfig(steps=300))
    predicted = np.asarray(classifier.labels)[classifier.probabilities(points).argmax(axis=1)]
    assert np.mean(predicted == np.asarray(labels)) == 1.0


def test_shipped_data_sizes_and_independence():
    train = dataset.load_labelled(dataset.TRAIN_PATH)
    heldout = dataset.load_labelled(dataset.HELDOUT_PATH)
    assert len(train) >= 600 and len(heldout) >= 150
    for examples in (train, heldout):
        assert {example.strategy for example in examples} == set(DEFAULT_STRATEGIES)
    texts = {example.text.lower() for example in train}
    texts |= {example.text.lower() for example in dataset.load_labelled(dataset.DEV_PATH)}
    assert not texts & {example.text.lower() for example in heldout}
    blind = dataset.load_labelled(dataset.BLIND_V2_PATH)
    assert len(blind) >= 150 and {example.strategy for example in blind} == set(DEFAULT_STRATEGIES)
    assert not (texts | {example.text.lower() for example in heldout}) & {example.text.lower() for example in blind}
    written_here = [utterance for utterance, _ in MEANINGS + NEGATIONS + CONTRASTS] + SAFETY_BEATS_HURRY
    texts |= {example.text.lower() for example in heldout} | {example.text.lower() for example in blind}
    assert not texts & {utterance.lower() for utterance in written_here}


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
    }
    for message, bad_line in cases.items():
        path = _write_jsonl(tmp_path / "bad.jsonl", [{"text": "fine", "strategy": "base"}, bad_line])
        with pytest.raises(dataset.DatasetError, match=re.escape(f"{path}:2: ") + ".*" + re.escape(message)):
            dataset.load_labelled(path)


def test_eval_intent_output_format(tmp_path, embedding_backend):
    from experiments import eval_intent  # pylint: disable=import-outside-toplevel

    examples = dataset.load_labelled(
        _write_jsonl(
            tmp_path / "mini.jsonl",
            [
                {"text": "The motorway is icy this morning.", "strategy": "conservative"},
                {"text": "Thanks!", "strategy": "aggressive", "history": ["I'm late for the ferry."]},
                {"text": "Take me to the station.", "strategy": "comfortable"},
            ],
        )
    )
    report = eval_intent.evaluate(examples, embedding_backend, DEFAULT_STRATEGIES)
    assert report["n"] == 3 and report["accuracy"] == pytest.approx(2 / 3)
    assert report["confusion"]["comfortable"]["base"] == 1
    assert sum(sum(row.values()) for row in report["confusion"].values()) == 3
    (error,) = report["errors"]
    assert error["line"] == 3 and error["expected"] == "comfortable" and error["predicted"] == "base"
    assert set(error) >= {"text", "expected", "predicted", "confidence", "rationale"}


def _run_eval(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "experiments.eval_intent", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_eval_intent_program_prints_one_json_line(tmp_path):
    data = _write_jsonl(
        tmp_path / "two.jsonl",
        [{"text": "Please hurry, I'm late.", "strategy": "aggressive"}, {"text": "Thanks.", "strategy": "base"}],
    )
    result = _run_eval(f"--data={data}", "--backend=keyword")
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1
    report = json.loads(lines[0])
    assert {"accuracy", "n", "confusion", "errors"} <= set(report)
    assert report["n"] == 2 and report["accuracy"] == 1.0 and report["errors"] == []


def test_eval_intent_program_reports_bad_line(tmp_path):
    data = _write_jsonl(tmp_path / "broken.jsonl", [{"text": "Hurry!", "strategy": "aggressive"}, "not json"])
    result = _run_eval(f"--data={data}", "--backend=keyword")
    assert result.returncode == 1
    assert f"{data}:2" in result.stderr and result.stdout == ""


@pytest.mark.skipif(not os.environ.get("MDIFF_INTENT_HELDOUT"), reason="set MDIFF_INTENT_HELDOUT=1 (embeds ~400)")
@pytest.mark.parametrize("path", [dataset.HELDOUT_PATH, dataset.BLIND_V2_PATH], ids=["heldout_v4", "blind_v2"])
def test_heldout_accuracy(embedding_backend, path):
    from experiments import eval_intent  # pylint: disable=import-outside-toplevel

    report = eval_intent.evaluate(dataset.load_labelled(path), embedding_backend, DEFAULT_STRATEGIES)
    assert report["accuracy"] >= 0.96, report["errors"]
