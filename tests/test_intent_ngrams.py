"""The head's lexical input: hashed word n-grams, their table in the head, its training and its file; no encoder
is loaded here."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from mdiff_jax.intent import head, ngrams, rules
from mdiff_jax.intent.decision import KNOWN_STRATEGIES


def test_words_are_normalised_and_chinese_counts_each_character():
    assert ngrams.words("Don't RUSH, it's 5 past!") == ["do", "not", "rush", "it", "s", "5", "past"]
    assert ngrams.words("请开慢点，路滑") == ["请", "开", "慢", "点", "路", "滑"]
    assert ngrams.words("Más rápido, s'il vous plaît") == ["más", "rápido", "s", "il", "vous", "plaît"]


def test_gram_ids_are_unigrams_then_bigrams_hashed_stably():
    ids = ngrams.gram_ids("slow down now")
    expected = [zlib.crc32(g.encode()) % ngrams.BUCKETS for g in ("slow", "down", "now", "slow down", "down now")]
    assert ids == expected
    long_text = " ".join(f"w{index}" for index in range(100))
    assert len(ngrams.gram_ids(long_text)) == ngrams.MAX_GRAMS


def test_head_grams_hold_the_utterance_and_its_last_clause():
    ids, mask = ngrams.head_grams(["I'm late, but it's icy", "hurry"])
    assert ids.shape == mask.shape == (2, 2, ngrams.MAX_GRAMS) and ids.dtype == np.int32
    assert mask[0, 0].sum() == len(ngrams.gram_ids("I'm late, but it's icy"))
    assert mask[0, 1].sum() == len(ngrams.gram_ids(rules.last_clause("I'm late, but it's icy")))
    assert mask[1, 0].sum() == mask[1, 1].sum() == 1 and ids[1, 0, 0] == ids[1, 1, 0]
    assert np.all(ids[mask == 0] == 0)


def _lexical_task(count: int = 400):
    """Embeddings that carry no signal; the strategy is named by a word only."""
    rng = np.random.default_rng(0)
    words = {"zoom": 1, "careful": 2, "gentle": 3, "usual": 0}
    texts = [f"please {word} now" for word in rng.choice(list(words), count)]
    targets = np.array([words[text.split()[1]] for text in texts])
    embeddings = np.tile(rng.normal(size=(1, 8)), (count, 1)).astype(np.float32)
    return texts, embeddings, np.zeros(count, int), targets


def test_the_gram_table_learns_what_the_embedding_cannot_tell():
    texts, embeddings, current, targets = _lexical_task()
    grams = ngrams.head_grams(texts)
    config = head.HeadConfig(hidden=16, epochs=30, batch_size=64)
    with_grams = head.train_head(embeddings, current, targets, config, grams)
    final, _ = with_grams.strategy_probabilities(embeddings, current, grams)
    assert np.mean(final.argmax(axis=1) == targets) == 1.0
    mlp_only = head.train_head(embeddings, current, targets, config)
    final, _ = mlp_only.strategy_probabilities(embeddings, current)
    assert np.mean(final.argmax(axis=1) == targets) < 0.5  # identical inputs: at best the largest class
    with pytest.raises(ValueError, match="reads n-grams"):
        with_grams.logits(embeddings, current)


def test_a_head_file_keeps_only_the_touched_gram_rows(tmp_path):
    texts, embeddings, current, targets = _lexical_task(64)
    grams = ngrams.head_grams(texts)
    trained = head.train_head(embeddings, current, targets, head.HeadConfig(hidden=8, epochs=2, batch_size=32), grams)
    path = tmp_path / "head.npz"
    trained.save(path)
    ids, mask = grams
    seen = set(ids[:, 0][mask[:, 0] > 0]) | {ngrams.BUCKETS + i for i in ids[:, 1][mask[:, 1] > 0]}
    with np.load(path) as archive:
        assert set(archive["gram_rows"].tolist()) == seen  # a row per n-gram of each table, no more
    loaded = head.Head.load(path)
    np.testing.assert_allclose(loaded.grams, trained.grams, atol=2e-3, rtol=1e-3)  # float16 on disk
    np.testing.assert_allclose(loaded.logits(embeddings, current, grams), trained.logits(embeddings, current, grams),
                               atol=2e-2)


def test_a_head_file_with_rows_beyond_the_table_is_refused(tmp_path):
    width = 4
    path = tmp_path / "bad.npz"
    np.savez(path, w1=np.zeros((8 + len(KNOWN_STRATEGIES), width)), b1=np.zeros(width), w2=np.zeros((width, 5)),
             b2=np.zeros(5), temperature=np.float32(1.0), outputs=np.array(head.OUTPUTS),
             gram_rows=np.array([2 * ngrams.BUCKETS], np.int32), gram_values=np.zeros((1, 5), np.float16))
    with pytest.raises(ValueError, match=f"{path}: n-gram rows outside"):
        head.Head.load(path)
