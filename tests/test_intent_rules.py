"""The general rules, the keyword baseline under them, the training-set generator and the head's training and
calibration maths; no encoder is loaded here."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from mdiff_jax import intent
from mdiff_jax.intent import dataset, generate, head, rules, training
from mdiff_jax.intent.decision import KNOWN_STRATEGIES


def test_normalise_spells_out_contractions():
    assert rules.normalise("I Don\u2019t think we can't, I'm sure you're late") == (
        "i do not think we can not, i am sure you are late")


@pytest.mark.parametrize("text,last", [
    ("Stop driving so aggressively, just be normal", "just be normal"),
    ("I'm late for work but the roads are icy.", "the roads are icy"),
    ("请开快一点，我要迟到了。", "我要迟到了"),
    ("slow down", "slow down"),
])
def test_last_clause(text, last):
    assert rules.last_clause(text) == last


def test_keyword_baseline_rules():
    keyword = intent.get_backend("keyword")
    assert intent.parse("I'm late but it's icy", backend=keyword).strategy == "conservative"  # safety first
    assert "safety before time pressure" in intent.parse("It's icy, I'm late", backend=keyword).rationale
    kept = intent.parse("Thanks.", history=["Hurry, I'm late."], backend=keyword)
    assert kept.strategy == "aggressive" and "keeping aggressive" in kept.rationale
    assert intent.parse("Hurry up!", backend=keyword, strategies=("base", "conservative")).strategy == "base"


def test_generator_is_deterministic_and_covers_every_category():
    first, again = generate.generate(seed=3, size=800), generate.generate(seed=3, size=800)
    assert first == again and first != generate.generate(seed=4, size=800)
    categories = collections.Counter(example.category for example in first)
    assert set(categories) == {"direct", "hedging", "implicit", "negation", "contrast", "correction", "neutral"}
    for example in first:
        assert example.target in KNOWN_STRATEGIES and example.current in KNOWN_STRATEGIES and example.text
    # A neutral remark keeps whatever strategy is in force; a correction has the turn that set it.
    assert all(e.target == e.current for e in first if e.category == "neutral")
    assert all(len(e.history) == 1 for e in first if e.category == "correction")


def test_training_set_shares_no_sentence_with_the_heldout_sets():
    def key(text):
        return text.lower().strip().rstrip(".!?")

    generated = generate.generate()
    clean = training.decontaminate(generated)
    # Only a few short common sentences ("the snow has stopped") are dropped; none from held-out v2, which was
    # written to avoid the generator's templates.
    assert 0 < len(generated) - len(clean) < 0.01 * len(generated)
    assert training.decontaminate(generated, [dataset.HELDOUT_V2_PATH]) == generated
    kept = {key(example.text) for example in clean}
    for path in dataset.HELDOUT_FILES:
        assert not kept & {key(example.text) for example in dataset.load_labelled(path)}, path


def test_comparatives_move_one_step_along_the_speed_order():
    assert generate.speed_step("conservative", 1) == "base" and generate.speed_step("base", 1) == "aggressive"
    assert generate.speed_step("aggressive", 1) == "aggressive" and generate.speed_step("comfortable", -1) == "conservative"


def test_labelled_lines_become_augmented_triples():
    examples = [dataset.LabelledUtterance("thanks", "base", True, 1), dataset.LabelledUtterance("hurry", "aggressive",
                                                                                              False, 2),
                dataset.LabelledUtterance("ok", "base", False, 3, ("x",))]
    triples = training.from_labelled(examples)
    assert triples.texts.count("thanks") == 4 and set(zip(triples.current[:4], triples.targets[:4])) == {
        (s, s) for s in KNOWN_STRATEGIES}
    assert triples.targets[4:] == ("aggressive", "aggressive") and triples.current[4] == "base"
    assert "ok" not in triples.texts  # its current strategy is not written down
    # A correction whose file writes down the strategy its history left in force is one triple from that strategy.
    correction = dataset.LabelledUtterance("slower than that", "base", False, 4, ("hurry",), current="aggressive")
    assert training.from_labelled([correction]) == training.Triples(("slower than that",), ("aggressive",), ("base",))


def test_paraphrases_lose_their_heldout_sentences(tmp_path):
    heldout = tmp_path / "heldout.jsonl"
    heldout.write_text('{"text": "The snow has stopped.", "strategy": "base"}\n')
    examples = [dataset.LabelledUtterance("the snow has stopped!", "base", False, 1),
                dataset.LabelledUtterance("the snow has stopped, hurry", "aggressive", False, 2)]
    assert training.decontaminate(examples, [heldout]) == examples[1:]


def test_head_learns_keep_and_relative_moves_on_a_toy_set():
    """Two toy "utterances": a neutral one (target = current) and "faster" (one step up the speed order)."""
    rng = np.random.default_rng(0)
    neutral, faster = rng.normal(size=8), rng.normal(size=8)
    rows, current, targets = [], [], []
    for index in range(400):
        before = index % 4
        is_faster = index % 8 >= 4
        rows.append((faster if is_faster else neutral) + 0.05 * rng.normal(size=8))
        current.append(before)
        after = KNOWN_STRATEGIES.index(generate.speed_step(KNOWN_STRATEGIES[before], 1)) if is_faster else before
        targets.append(after)
    trained = head.train_head(np.array(rows), np.array(current), np.array(targets),
                              head.HeadConfig(hidden=32, epochs=60, batch_size=64, learning_rate=1e-2))
    final, _ = trained.strategy_probabilities(np.array(rows), np.array(current))
    assert np.mean(final.argmax(axis=1) == np.array(targets)) == 1.0


def test_temperature_fit_recovers_the_generating_temperature():
    """Labels drawn from softmax(logits / 2) must give back a temperature near 2."""
    rng = np.random.default_rng(1)
    width = 5
    fixed = head.Head(np.zeros((2 * 384 + 4, width), np.float32), np.zeros(width, np.float32),
                      np.zeros((width, 5), np.float32), np.zeros(5, np.float32))
    logits = rng.normal(scale=4.0, size=(4000, 5)).astype(np.float32)
    logits[:, 0] = -30.0  # no "keep": the four strategies alone
    probabilities = np.exp(logits / 2) / np.exp(logits / 2).sum(axis=1, keepdims=True)
    targets = np.array([rng.choice(5, p=row) for row in probabilities]) - 1
    fixed_logits = logits

    class Fixed(head.Head):
        def logits(self, embeddings, current, grams=None):
            return fixed_logits

    stand_in = Fixed(fixed.w1, fixed.b1, fixed.w2, fixed.b2)
    temperature = head.fit_temperature(stand_in, np.zeros((4000, 772)), np.zeros(4000, int), targets)
    assert temperature == pytest.approx(2.0, rel=0.1)


def test_expected_calibration_error():
    assert head.expected_calibration_error(np.array([0.9] * 10), np.array([True] * 9 + [False])) == pytest.approx(0)
    assert head.expected_calibration_error(np.array([1.0, 1.0]), np.array([False, True])) == pytest.approx(0.5)
    assert head.expected_calibration_error(np.array([]), np.array([])) == 0.0
