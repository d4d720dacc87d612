"""The round-5 rules of :mod:`mdiff_jax.intent.rules` and lexicon constructions, on sentences written for this file
(none is in the shipped data files; a test checks that). Most run on the keyword backend, which shares the rules
and needs no encoder; a few also on the embedding default."""

from __future__ import annotations

import pytest

from mdiff_jax import intent
from mdiff_jax.intent import dataset, rules

CASES = [
    # A clause about a later day carries no time pressure or hazard for this drive.
    ("Will it be foggy on Thursday morning?", "base"),
    ("The big storm is forecast for next weekend.", "base"),
    ("My court date is next month.", "base"),
    ("The roads will be icy tomorrow, so today just drive normally.", "base"),
    ("It's snowing now and it will snow tomorrow too.", "conservative"),
    # Absent hazards, needs and breakables.
    ("It isn't snowing at all.", "base"),
    ("There are no pedestrians around today.", "base"),
    ("Nothing in these bags will spill.", "base"),
    ("No one in the back is carsick.", "base"),
    ("I'm not tired, thanks.", "base"),
    # Encouragement and complaints are not absences.
    ("Don't be scared to overtake the van.", "aggressive"),
    ("You're going far too timidly for this motorway.", "aggressive"),
    ("Stop letting every car squeeze in ahead of us.", "aggressive"),
    ("There's no need to take silly risks on this bend.", "conservative"),
    # Questions that ask for something are requests.
    ("Is there any way to speed this up?", "aggressive"),
    # Emergencies and being far from a deadline.
    ("My neighbour collapsed and I have his keys.", "aggressive"),
    ("The concert starts at eight and we're still forty minutes away.", "aggressive"),
    ("I'm expected at reception right now.", "aggressive"),
    ("We have to be at the venue before the band starts.", "aggressive"),
    # Ride quality and safety constructions.
    ("Please don't brake that suddenly.", "comfortable"),
    ("She had her wisdom teeth taken out this morning.", "comfortable"),
    ("Showing up late is fine, ending up in a ditch is not.", "conservative"),
    ("Stop driving so cautiously now, the school run is over.", "base"),
    ("The tornado warning is in place for tonight.", "conservative"),
]

CONVERSATIONS = [
    (["My daughter is napping, drive gently."], "She's up now.", "base"),
    (["It's icy, please be careful."], "It's all over now.", "base"),
    (["Take me to the station."], "It's over now.", "base"),  # nothing to end
    (["My son is asleep in the back."], "Left at the lights.", "comfortable"),
]


@pytest.fixture(scope="module")
def keyword_backend():
    return intent.get_backend("keyword")


@pytest.mark.parametrize("utterance,expected", CASES)
def test_rules_on_the_keyword_backend(keyword_backend, utterance, expected):
    decision = intent.parse(utterance, backend=keyword_backend)
    assert decision.strategy == expected, decision.rationale


@pytest.mark.parametrize("history,utterance,expected", CONVERSATIONS)
def test_an_ended_condition_that_names_nothing_ends_the_current_preference(keyword_backend, history, utterance,
                                                                           expected):
    decision = intent.parse(utterance, history, backend=keyword_backend)
    assert decision.strategy == expected, decision.rationale


@pytest.mark.parametrize("utterance,expected", [CASES[0], CASES[2], CASES[10], CASES[14], CASES[16], CASES[21]])
def test_rules_on_the_embedding_backend(utterance, expected):
    decision = intent.parse(utterance, backend="embedding")
    assert decision.strategy == expected, decision.rationale


def test_clause_marks():
    later, now = rules.split_clauses("The match is on Saturday, but my train is now")
    assert later.later and not now.later
    assert rules.split_clauses("It stopped raining")[0].negation == "resolved"
    assert rules.split_clauses("Is there any chance we could go faster?")[0].information_request is False
    assert rules.split_clauses("How fast is the car in front?")[0].information_request is True


def test_these_sentences_are_not_in_the_data():
    texts = {
        example.text.lower()
        for path in (dataset.TRAIN_PATH, dataset.DEV_PATH, dataset.HELDOUT_PATH, dataset.BLIND_V2_PATH)
        for example in dataset.load_labelled(path)
    }
    written_here = [utterance for utterance, _ in CASES] + [utterance for _, utterance, _ in CONVERSATIONS]
    assert not texts & {utterance.lower() for utterance in written_here}
