"""The non-English training generator: deterministic for a seed, covering every language, category and strategy,
with clean text and labels that follow generate.py's conventions (one-step comparatives, neutral remarks and
acknowledgements keep the current strategy, a hazard beats time pressure)."""

from __future__ import annotations

import random
import re

import pytest

from mdiff_jax.intent import generate_foreign as foreign
from mdiff_jax.intent.decision import KNOWN_STRATEGIES

CATEGORIES = {"direct", "hedging", "implicit", "negation", "contrast", "correction", "neutral"}
# Positions on the speed order, written here rather than taken from the module; comfortable counts as base.
SPEED = {"conservative": 0, "base": 1, "comfortable": 1, "aggressive": 2}
# Words that, within a contrast, only a hazard situation uses (no ended condition, noun, request or other
# situation has them; "not slippery" is a negation, never a contrast part).
HAZARDS = {"de": ["glatt", "vereist", "rutschig", "verschneit", "überflutet", "neblig", "es schneit", "es hagelt",
                  "Blitzeis", "stockdunkel"],
           "fr": ["verglacée", "glissante", "enneigée", "inondée", "il neige", "il grêle", "nuit noire",
                  "brouillard épais", "du verglas ici"],
           "es": ["helada", "resbaladiza", "nevada", "inundada", "granizando", "está nevando", "niebla espesa",
                  "placas de hielo"],
           "zh": ["结冰了", "很滑", "全是积雪", "下冰雹了", "有暗冰", "雾很大", "下雪了", "下大雨了", "起雾了"]}


@pytest.fixture(scope="module")
def by_language():
    return foreign.generate_foreign_by_language(random.Random(0), 12000)


def _bare(text: str) -> str:
    """Lowercased, without spaces or punctuation: what survives the generator's surface variation."""
    return re.sub(r"[\s.,;:!?¡¿，。！？]", "", text.lower())


def _matches(text: str, openings, phrases) -> bool:
    return _bare(text) in {_bare(o) + _bare(p) for o in openings for p in phrases}


def test_deterministic_for_a_seed_with_the_requested_count():
    first = foreign.generate_foreign(random.Random(7), 600)
    assert len(first) == 600 and first == foreign.generate_foreign(random.Random(7), 600)
    assert first != foreign.generate_foreign(random.Random(8), 600)
    split = foreign.generate_foreign_by_language(random.Random(7), 600)
    assert [e for examples in split.values() for e in examples] == first


def test_every_language_has_every_category_and_every_strategy(by_language):
    assert set(by_language) == {"de", "fr", "es", "zh"}
    for language, examples in by_language.items():
        assert len(examples) == 3000
        for category in CATEGORIES:
            targets = {e.target for e in examples if e.category == category}
            assert targets == set(KNOWN_STRATEGIES), (language, category, targets)


def test_labels_are_known_and_texts_are_clean(by_language):
    for language, examples in by_language.items():
        for e in examples:
            assert e.target in KNOWN_STRATEGIES and e.current in KNOWN_STRATEGIES and e.category in CATEGORIES
            for text in (e.text, *e.history):
                assert text and text == text.strip() and "{" not in text and "  " not in text, (language, text)
                assert bool(re.search(r"[\u4e00-\u9fff]", text)) == (language == "zh"), (language, text)
    for language, letters in (("de", "äöüß"), ("fr", "éèêàçœ"), ("es", "ñáíóú¿")):
        assert any(set(e.text) & set(letters) for e in by_language[language]), language
    # French elides where a template meets a phrase ("d'accélérer", "s'il"); Chinese comes with and without marks.
    assert not any(re.search(r"\b(de|que) [aeiouéèêà]|\bsi il", e.text, re.I) for e in by_language["fr"])
    endings = {e.text[-1] in "。！？" for e in by_language["zh"]}
    assert endings == {True, False}


def test_neutral_keeps_the_strategy_and_only_corrections_have_a_first_turn(by_language):
    for examples in by_language.values():
        assert all(e.target == e.current for e in examples if e.category == "neutral")
        assert all(len(e.history) == 1 and e.history[0] for e in examples if e.category == "correction")
        assert all(not e.history for e in examples if e.category != "correction")


def test_comparatives_move_one_step_along_the_speed_order(by_language):
    for language, examples in by_language.items():
        table, seen = foreign.TABLES[language], set()
        for e in examples:
            for key, direction in (("faster", 1), ("slower", -1)):
                if e.category == "correction" and _matches(e.text, table["openings"], table[key]):
                    expected = min(max(SPEED[e.current] + direction, 0), 2)
                    # Never comfortable, never a jump from conservative to aggressive or back.
                    assert e.target != "comfortable" and SPEED[e.target] == expected, (language, e)
                    seen.add((e.current, direction))
            if e.category == "correction" and _matches(e.text, table["openings"], table["smoother"]):
                assert e.target == "comfortable", (language, e)
        assert seen == {(s, d) for s in KNOWN_STRATEGIES for d in (1, -1)}, language


def test_acknowledgements_keep_the_current_strategy_in_every_category(by_language):
    for language, examples in by_language.items():
        acks = [phrase for entry in foreign.TABLES[language]["acks"]
                for phrase in (entry if isinstance(entry, tuple) else (entry,))]
        kept = [e for e in examples if _matches(e.text, [""], acks)]
        assert len({e.current for e in kept}) == 4 and all(e.target == e.current for e in kept), language


def test_a_hazard_is_never_overridden_by_time_pressure(by_language):
    for language, examples in by_language.items():
        hazardous = [e for e in examples if e.category == "contrast" and any(w in e.text for w in HAZARDS[language])]
        assert len(hazardous) > 8, language
        assert all(e.target != "aggressive" for e in hazardous), (language, [e.text for e in hazardous])
