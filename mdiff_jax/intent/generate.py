"""Seeded generator of training utterances: templates x slot fillers x paraphrase patterns.

Every example is a triple (current strategy, utterance, target strategy): the learned head reads the strategy the
car is in, so that "thanks" keeps it and "slower than that" moves one step from it. Categories:

* ``direct``: a request ("drive smoothly"), wrapped in a politeness pattern ("could you ...?").
* ``hedging``: the same requests softened ("maybe ... a little?").
* ``implicit``: a situation that implies a strategy ("the roads are icy", "my flight boards soon").
* ``negation``: a prohibited opposite ("don't brake so hard" -> comfortable), an absent need ("I'm not in a hurry"
  -> base) and "stop doing X, just drive normally" -> base.
* ``contrast``: two parts joined by a contrast; the later part wins, except that a hazard beats time pressure in
  either order (the paper's safety priority).
* ``correction``: a second turn after an earlier one: comparatives ("slower than that") move one step along
  conservative < base < aggressive, "smoother than that" is comfortable, a reset is base, an ended condition
  ("the fog has lifted") returns to base, an acknowledgement keeps the current strategy.
* ``neutral``: destinations, small talk, questions: no preference, so the current strategy is kept.

German, French, Spanish and Chinese examples of the same families come from :mod:`.generate_foreign`, which
shares this module's label rules (:func:`speed_step`, :func:`contrast_target`).

The held-out files (``dataset.HELDOUT_FILES``) were written by hand without sight of these templates; a
generated sentence that one of them contains is dropped before training (``training.decontaminate``).
"""

from __future__ import annotations

import dataclasses
import itertools
import random

from mdiff_jax.intent.decision import KNOWN_STRATEGIES

A, C, M, B = "aggressive", "conservative", "comfortable", "base"


@dataclasses.dataclass(frozen=True)
class Generated:
    """One training triple.

    Attributes:
        text: the utterance.
        target: the strategy after it.
        current: the strategy before it.
        history: an earlier turn that led to ``current`` (empty for single turns).
        category: which family of templates produced it.
    """

    text: str
    target: str
    current: str = B
    history: tuple[str, ...] = ()
    category: str = ""


# Requests as verb phrases, per strategy.
REQUESTS = {
    A: ["hurry up", "speed up", "go faster", "pick up the pace", "get a move on", "drive faster",
        "be more assertive", "push it a bit", "overtake when you can", "floor it", "go quicker", "drive briskly",
        "use the fast lane", "don't waste any time", "be more decisive at junctions", "move it",
        "accelerate harder", "get us there quickly", "drive more aggressively", "keep the speed up"],
    C: ["slow down", "drive carefully", "be careful", "keep your distance", "be cautious", "play it safe",
        "ease off the speed", "drive more defensively", "leave more room to the car ahead", "watch your speed",
        "take no risks", "go slower", "keep it under the limit", "drive safely", "stay alert and go slow",
        "brake earlier", "give the cyclists plenty of room", "drive more conservatively"],
    M: ["drive smoothly", "keep it smooth", "brake gently", "accelerate gently", "avoid sudden moves",
        "take the turns softly", "give me a comfortable ride", "make the ride smoother", "drive gently",
        "no harsh braking", "go easy on the bends", "keep the ride steady", "be gentle with the pedals",
        "round the corners gently", "drive comfortably", "avoid jolts"],
    B: ["drive normally", "drive as usual", "go back to normal", "use your default style", "just drive regularly",
        "drive the standard way", "return to normal driving", "use the normal mode", "drive like you usually do",
        "switch back to default", "reset to normal", "keep it ordinary", "drive at a normal pace",
        "go back to your usual driving"],
}

# Politeness patterns; {r} is a request.
WRAPPERS = ["{r}", "{r}.", "please {r}", "{r}, please", "could you {r}?", "can you {r}?", "I'd like you to {r}",
            "would you {r}?", "{r}, thanks", "hey, {r}", "ok, {r}", "I want you to {r}", "just {r}", "{r} now",
            "go on, {r}", "you should {r}", "let's {r}", "I need you to {r}"]
HEDGES = ["maybe {r}?", "{r} a little, if you can", "I wonder if you could {r}", "possibly {r}?",
          "do you think you could {r}?", "it might be nice to {r}", "{r}, maybe?", "could you kind of {r}?",
          "I think you could {r} a bit", "{r} slightly, perhaps", "not sure, but maybe {r}", "{r} a tad?",
          "if it's ok, {r}", "might be good to {r}"]

# Situations that imply a strategy.
SITUATIONS = {
    A: ["I'm late for my {event}", "my {event} starts in {n} minutes", "we're running late for the {event}",
        "I have to be at the {event} in {n} minutes", "I'm going to miss my {event}", "we're really behind schedule",
        "the {event} begins very soon", "I only have {n} minutes to make my {event}",
        "I overslept and I'm late for my {event}", "there's an emergency at home", "my {event} leaves in {n} minutes",
        "we need to be there in {n} minutes", "I'm in a real rush", "I'm short on time", "time is tight today"],
    C: ["the roads are {surface}", "it's {weather} out there", "there's {hazard} ahead", "{people} are everywhere",
        "visibility is really poor", "this road is {surface} and narrow", "it's getting {weather}",
        "my {relative} gets very nervous in traffic", "I'm a nervous passenger", "we're near a school zone",
        "there was a crash on this road last week", "the {hazard} makes this stretch risky",
        "it's dark and the road is {surface}", "I saw {people} crossing up ahead"],
    M: ["the baby is asleep in the back", "I get carsick easily", "my {partner} is pregnant", "my back is aching",
        "I'm holding a hot coffee", "I'm carrying a {fragile}", "I'm trying to read", "I feel a bit nauseous",
        "I have a splitting headache", "I'm working on my laptop", "my {relative} just had an operation",
        "there's a {fragile} on the seat", "I'm feeling queasy", "my {relative} is asleep", "I'm eating my lunch",
        "my {relative} gets motion sick", "I'm recovering from surgery"],
    B: ["take me to the {place}", "we're going to the {place}", "head to the {place}", "the {place}, please",
        "what's the weather like?", "nice car", "how far is the {place}?", "I'm going to the {place} today",
        "let's go to the {place}", "it's a nice day", "what time is it?", "could you play some music?",
        "I'm meeting a friend at the {place}", "my {relative} lives near the {place}"],
}
# Conditions a situation ends with; in a conversation they send the car back to base.
ENDED = {
    A: ["we're not late anymore", "the {event} got postponed", "we have plenty of time now", "the rush is over",
        "my {event} was cancelled", "I've got loads of time after all"],
    C: ["the roads are clear now", "it's no longer {weather}", "we're past {hazard}", "the ice is gone",
        "the school zone is behind us", "the weather has improved"],
    M: ["the baby woke up", "I feel fine now", "my headache is gone", "I finished my coffee",
        "the {fragile} is delivered", "I'm not feeling sick anymore"],
}
FILLERS = {
    "event": ["flight", "train", "meeting", "exam", "appointment", "interview", "shift", "class", "ferry", "bus",
              "lecture", "doctor's appointment", "job interview", "match", "show", "concert"],
    "n": ["five", "ten", "fifteen", "twenty", "8", "12", "3"],
    "surface": ["icy", "slippery", "wet", "covered in snow", "muddy", "flooded", "frosty"],
    "weather": ["foggy", "snowing", "pouring", "stormy", "misty", "hailing", "dark"],
    "hazard": ["roadworks", "a sharp bend", "black ice", "a traffic jam", "an accident", "heavy fog"],
    "people": ["children", "cyclists", "pedestrians", "kids", "elderly people", "joggers"],
    "relative": ["mother", "wife", "husband", "grandfather", "sister", "daughter", "son", "friend"],
    "fragile": ["cake", "vase", "box of eggs", "glass sculpture", "tray of drinks", "pot of soup"],
    "partner": ["wife", "sister", "daughter", "girlfriend", "partner"],
    "place": ["airport", "station", "museum", "office", "mall", "park", "hotel", "library", "gym", "beach"],
}
# Behaviours whose prohibition asks for a strategy ("don't ..." / "stop ...").
PROHIBITED = {
    C: ["go so fast", "speed", "tailgate", "race", "cut people off", "take risks", "rush through the lights",
        "overtake here", "drive so recklessly", "weave between lanes"],
    A: ["drive so slowly", "hesitate", "crawl", "hold back so much", "dawdle", "let everyone cut in",
        "brake for nothing", "wait so long at junctions"],
    M: ["brake so hard", "jerk the car", "swerve", "take the bumps so fast", "accelerate so harshly",
        "stop so abruptly", "throw us around in the turns"],
}
# Absent needs: the utterance states a preference is not wanted -> base.
ABSENT = {A: ["I'm not in a hurry", "there's no rush", "no need to hurry", "we're not late", "time isn't an issue",
              "I'm in no rush at all", "there's no hurry", "we don't need to be quick"],
          C: ["there's no need to be so careful", "you don't need to be extra cautious", "no need for extra care",
              "the roads aren't slippery", "there's nothing dangerous around"],
          M: ["I don't need a super smooth ride", "no need to be so gentle", "I'm not carsick",
              "nothing in the back will break", "a few bumps are fine"]}
STYLES = {A: ["so aggressively", "so fast", "like a racer", "so recklessly", "this quickly"],
          C: ["so cautiously", "so slowly", "this timidly", "like a snail", "so carefully"],
          M: ["so gently", "this softly", "so delicately", "like we're carrying eggs"]}
NOUNS = {A: ["the time", "being on time", "the schedule", "speed"], C: ["caution", "safety margins", "going slow"],
         M: ["comfort", "the smooth ride", "smoothness"], B: ["normal driving"]}
ACKS = ["thanks", "ok", "great", "perfect", "sounds good", "cool", "got it", "that's better", "nice", "alright",
        "good, thank you", "keep going like this", "yes, like that", "fine"]
# Comparatives relative to the current strategy (see the module docstring).
FASTER = ["faster than that", "a bit quicker than this", "more speed than that", "quicker, please",
          "a notch faster", "faster still"]
SLOWER = ["slower than that", "a bit slower than this", "less speed than that", "slower, please", "a notch slower",
          "even slower"]
SMOOTHER = ["smoother than that", "gentler than this", "a bit softer than that", "smoother, please"]
CORRECTION_OPENINGS = ["no, ", "hmm, ", "actually, ", "wait, ", "", "nope, ", "ok but "]
_SPEED_ORDER = (C, B, A)

def _fill(template: str, rng: random.Random) -> str:
    """Fills every {slot} of a template with a random filler."""
    return template.format(**{key: rng.choice(values) for key, values in FILLERS.items()})


def _sentence(text: str, rng: random.Random) -> str:
    """Surface variation: capitalisation and final punctuation."""
    text = text.strip()
    if rng.random() < 0.7:
        text = text[0].upper() + text[1:]
    if text[-1] not in ".?!" and rng.random() < 0.6:
        text += rng.choice([".", "!", "."])
    return text


def _request(strategy: str, rng: random.Random, hedged: bool = False) -> str:
    pattern = rng.choice(HEDGES if hedged else WRAPPERS)
    return pattern.format(r=rng.choice(REQUESTS[strategy]))


def _single_turn(rng: random.Random, count: int) -> list[Generated]:
    """Direct, hedged, implicit and neutral single turns."""
    out = []
    for _ in range(count):
        strategy = rng.choice(KNOWN_STRATEGIES)
        kind = rng.choice(["direct", "direct", "hedging", "implicit", "implicit", "situation+request"])
        if kind == "direct":
            text = _request(strategy, rng)
        elif kind == "hedging":
            text = _request(strategy, rng, hedged=True)
        elif kind == "implicit":
            text = _fill(rng.choice(SITUATIONS[strategy]), rng)
        else:
            link = rng.choice([", so {r}", ", {r}", ". {r}", " - {r}", ", please {r}"])
            text = _fill(rng.choice(SITUATIONS[strategy]), rng) + link.format(r=rng.choice(REQUESTS[strategy]))
        # A neutral remark ("take me to the station") states no preference: it keeps whatever the car does.
        neutral = strategy == B and kind == "implicit"
        current = rng.choice(KNOWN_STRATEGIES) if neutral or rng.random() < 0.3 else B
        category = "neutral" if neutral else kind.replace("situation+request", "implicit")
        out.append(Generated(_sentence(text, rng), current if neutral else strategy, current, (), category))
    return out


def _negations(rng: random.Random, count: int) -> list[Generated]:
    """Prohibited opposites, absent needs, and "stop driving X, just drive normally"."""
    out = []
    for _ in range(count):
        kind = rng.randrange(4)
        if kind == 0:
            strategy = rng.choice([A, C, M])
            verb = rng.choice(["don't {b}", "please don't {b}", "stop trying to {b}", "do not {b}", "never {b}",
                               "you shouldn't {b}", "quit trying to {b}", "I don't want you to {b}"])
            text = verb.format(b=rng.choice(PROHIBITED[strategy]))
        elif kind == 1:
            absent = rng.choice(ABSENT[rng.choice([A, C, M])])
            strategy, text = B, absent + rng.choice(["", " today", ", really", " right now"])
        elif kind == 2:
            strategy = B
            style = rng.choice(STYLES[rng.choice([A, C, M])])
            text = rng.choice(["stop driving {s}, just {r}", "don't drive {s}, {r}", "no need to drive {s}, {r}",
                               "quit driving {s} and {r}", "you're driving {s}, please {r}"]).format(
                s=style, r=rng.choice(REQUESTS[B]))
        else:
            # An absent need next to a stated one: the stated one wins ("no rush, but the baby is asleep").
            strategy = rng.choice([A, C, M])
            absent = rng.choice(ABSENT[rng.choice([s for s in (A, C, M) if s != strategy])])
            text = f"{absent}{rng.choice([', but ', ', ', '; '])}{_part(strategy, rng)}"
        out.append(Generated(_sentence(text, rng), strategy, B, (), "negation"))
    return out


# Absent needs, complaints and ended conditions, composed from parts (subject x negation x need).
NEEDS = {A: ["in a hurry", "in a rush", "late", "pressed for time", "short of time", "on a tight schedule",
             "running late", "in any hurry", "rushed"],
         C: ["worried about the roads", "nervous", "scared", "worried about safety", "anxious about the weather"],
         M: ["carsick", "feeling sick", "in pain", "nauseous", "tired", "carrying anything fragile"]}
NEGATORS = ["not", "not at all", "really not", "definitely not", "no longer", "not even slightly"]
SUBJECTS = ["I'm", "we're", "my wife is", "nobody here is", "I am", "we are"]
PLENTY = ["plenty of time", "lots of time", "time to spare", "all the time in the world", "no deadline",
          "hours to spare", "no schedule to keep", "ages"]
COMPLAINTS = {A: ["slowly", "cautiously", "hesitantly", "timidly", "passively", "carefully"],
              C: ["fast", "recklessly", "aggressively", "close to that car", "wildly", "quickly"],
              M: ["jerkily", "roughly", "harshly", "bumpily", "abruptly"]}
CONDITIONS = {C: [("rain", "stopped"), ("storm", "passed"), ("fog", "lifted"), ("snow", "stopped"),
                  ("downpour", "eased off"), ("ice", "melted"), ("school zone", "ended"), ("roadworks", "ended")],
              M: [("baby", "woken up"), ("little one", "woken up"), ("nausea", "passed"), ("headache", "gone"),
                  ("back pain", "eased"), ("cake", "been delivered"), ("kids", "woken up")],
              A: [("meeting", "been cancelled"), ("deadline", "passed"), ("flight", "been delayed"),
                  ("appointment", "been moved"), ("rush", "ended")]}


def _needs(rng: random.Random, count: int) -> list[Generated]:
    """Negated needs ("we're no longer in a hurry", "we have time to spare") and ended conditions ("the fog has
    lifted") are base; complaints ("you're driving too slowly") ask for the opposite of what they name."""
    out = []
    for _ in range(count):
        kind, strategy = rng.randrange(4), rng.choice([A, C, M])
        if kind == 0:
            text, target = f"{rng.choice(SUBJECTS)} {rng.choice(NEGATORS)} {rng.choice(NEEDS[strategy])}", B
        elif kind == 1:
            text = rng.choice(["we have {p}", "there's {p}", "we've got {p}", "I have {p} today"]).format(
                p=rng.choice(PLENTY))
            target = B
        elif kind == 2:
            noun, verb = rng.choice(CONDITIONS[strategy])
            text, target = f"the {noun} has {verb}" + rng.choice(["", " now", ", finally", " already"]), B
        else:
            # COMPLAINTS is keyed by what a complaint asks for: "too slowly" asks for speed, "too fast" for caution.
            text = rng.choice(["you're driving too {a}", "you're going way too {a}", "that's far too {a}",
                               "why are you driving so {a}?", "you're being a bit too {a}"]).format(
                a=rng.choice(COMPLAINTS[strategy]))
            target = strategy
        current = rng.choice(KNOWN_STRATEGIES) if target == B and rng.random() < 0.3 else B
        out.append(Generated(_sentence(text, rng), target, current, (), "negation"))
    return out


def contrast_target(first: str, second: str) -> str:
    """A hazard beats time pressure in either order; otherwise the later part wins."""
    return C if {first, second} == {A, C} else second


def _part(strategy: str, rng: random.Random) -> str:
    if strategy == B or rng.random() < 0.4:
        return rng.choice(REQUESTS[strategy])
    return _fill(rng.choice(SITUATIONS[strategy]), rng)


def _contrasts(rng: random.Random, count: int) -> list[Generated]:
    """Two parts in contrast ("X, but Y", "even though X, Y", "forget X, Y", ended hazard then hurry)."""
    out = []
    pairs = [(x, y) for x, y in itertools.permutations(KNOWN_STRATEGIES, 2)]
    for _ in range(count):
        first, second = rng.choice(pairs)
        kind = rng.randrange(4)
        if kind == 0:
            joint = rng.choice(["{x}, but {y}", "{x} but {y}", "{x}; however, {y}", "{x}, though {y}",
                                "{x}, yet {y}", "{x}. But {y}"])
            text = joint.format(x=_part(first, rng), y=_part(second, rng))
        elif kind == 1 and first != B:
            # The conceded part is a situation, never a request ("even though we're late, ...").
            joint = rng.choice(["even though {x}, {y}", "although {x}, {y}", "despite the fact that {x}, {y}",
                                "I know {x}, but {y}"])
            text = joint.format(x=_fill(rng.choice(SITUATIONS[first]), rng), y=_part(second, rng))
        elif kind == 2 and first != B:
            joint = rng.choice(["forget {n}, {y}", "never mind {n}, {y}", "{n} doesn't matter today, {y}",
                                "{y}, {n} is less important", "I don't care about {n}, {y}"])
            text = joint.format(n=rng.choice(NOUNS[first]), y=_part(second, rng))
            if second == A and first == C:
                first = B  # forgetting caution is not a hazard
        else:
            ended = rng.choice([A, C, M])
            text = f"{_fill(rng.choice(ENDED[ended]), rng)}{rng.choice([', and ', ', so ', ' and now '])}" \
                   f"{_part(second, rng) if second != ended else rng.choice(REQUESTS[B])}"
            first, second = B, second if second != ended else B
        out.append(Generated(_sentence(text, rng), contrast_target(first, second), B, (), "contrast"))
    return out


def speed_step(current: str, direction: int) -> str:
    """One step along conservative < base < aggressive; comfortable sits with base for speed."""
    position = _SPEED_ORDER.index(current if current != M else B)
    return _SPEED_ORDER[min(max(position + direction, 0), 2)]


def _corrections(rng: random.Random, count: int) -> list[Generated]:
    """Second turns: comparatives, resets, ended conditions, acknowledgements, new preferences."""
    out = []
    for _ in range(count):
        current = rng.choice(KNOWN_STRATEGIES)
        history = (_sentence(_part(current, rng), rng),)
        kind = rng.randrange(6)
        opening = rng.choice(CORRECTION_OPENINGS)
        if kind == 0:
            direction = rng.choice([1, -1])
            text, target = opening + rng.choice(FASTER if direction > 0 else SLOWER), speed_step(current, direction)
        elif kind == 1:
            text, target = opening + rng.choice(SMOOTHER), M
        elif kind == 2:
            text, target = opening + rng.choice(REQUESTS[B] + ["back to normal", "that's enough, normal again",
                                                                 "tone it down, regular is fine"]), B
        elif kind == 3 and current != B:
            text, target = _fill(rng.choice(ENDED[current]), rng), B
        elif kind == 4:
            text, target = rng.choice(ACKS), current
        else:
            target = rng.choice([s for s in KNOWN_STRATEGIES if s != current])
            text = opening + _part(target, rng)
        out.append(Generated(_sentence(text, rng), target, current, history, "correction"))
    return out


def _neutral(rng: random.Random, count: int) -> list[Generated]:
    """Remarks with no preference (destinations, small talk, acknowledgements): the current strategy stays."""
    out = []
    for _ in range(count):
        current = rng.choice(KNOWN_STRATEGIES)
        text = _fill(rng.choice(SITUATIONS[B]), rng) if rng.random() < 0.7 else rng.choice(ACKS)
        out.append(Generated(_sentence(text, rng), current, current, (), "neutral"))
    return out


def generate(seed: int = 0, size: int = 6000) -> list[Generated]:
    """The training set: about ``size`` unique triples, deterministic for a seed.

    Args:
        seed: random seed.
        size: the number of examples drawn before duplicates are dropped.

    Returns:
        Unique (current, text, target) triples, in generation order.
    """
    rng = random.Random(seed)
    shares = {_single_turn: 0.3, _neutral: 0.07, _negations: 0.15, _needs: 0.12, _contrasts: 0.18,
              _corrections: 0.18}
    return unique([example for make, share in shares.items() for example in make(rng, int(size * share))])


def unique(examples: list[Generated]) -> list[Generated]:
    """The first example of each (current strategy, lower-cased text), in order."""
    first = {}
    for example in examples:
        first.setdefault((example.current, example.text.lower()), example)
    return list(first.values())
