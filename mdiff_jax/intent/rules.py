"""Utterance structure shared by the offline backends: clauses, negation, contrast, safety priority, history.

A sentence embedding (or a keyword count) says what a piece of text is about, but not whether it is negated
("I'm *not* in a hurry"), overridden ("forget comfort, ...", "... but it's icy") or outweighed by a safety concern.
This module handles that structure with transparent rules and leaves the meaning of each clause to a *clause
scorer*, a function from texts to probabilities over :data:`~mdiff_jax.intent.decision.INTENT_LABELS`:

1. The utterance is split into clauses at punctuation and connectives. "but", "however", "actually", ... start a
   new *segment* that outranks what came before; "even though", "despite", ... mark their clause as *conceded*;
   "forget ...", "never mind ...", "rather than ...", the losing side of "X matters more than Y" / "X beats Y"
   mark it as *cancelled*. A question asking for information ("how long will it take?") states no preference.
2. Clauses that negate a need or a condition ("no rush", "I don't care about comfort", "not fast", "no longer
   nauseous") or report that it has ended ("the storm has passed", "my back feels better") are read as
   cancelling the strategy their core expresses, not as asking for it. Negations whose meaning is itself a
   preference ("don't speed", "I can't be late", "I'm not feeling well") are left to the clause scorer, which
   learns them from examples.
3. Safety wins: a conservative clause beats an aggressive one wherever they are.
   Otherwise a non-conceded clause beats a conceded one, a later segment beats an earlier one, and a preference
   beats "base"; an explicit "back to normal" drops the preferences stated before it.
4. Over a conversation, an utterance with no new preference keeps the previous decision; a cancellation only
   undoes the strategy it names, and an ended condition that names nothing ("he's up now") ends the current one.
5. A clause about a later day ("is it going to snow tomorrow?") carries no time pressure or hazard for this drive.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Sequence

import numpy as np

from mdiff_jax.intent.decision import INTENT_LABELS, NO_PREFERENCE, PREFERENCE_STRATEGIES, Decision

# texts -> [len(texts), len(INTENT_LABELS)] probabilities (rows sum to one).
ClauseScorer = Callable[[Sequence[str]], np.ndarray]
# clause text -> a short account of the evidence the scorer saw (matched cues), for rationales.
EvidenceFn = Callable[[str], str]

# A conservative clause must be at least this probable to overrule time pressure, so that a vaguely
# weather-like remark ("what a lovely day") does not slow the car down.
SAFETY_MIN_PROBABILITY = 0.5
# How sure the scorer must be about a negated clause's core before the negation is taken to cancel that strategy.
NEGATED_CORE_MIN_PROBABILITY = 0.4

_LABEL_INDEX = {label: index for index, label in enumerate(INTENT_LABELS)}

# --- Normalisation ----------------------------------------------------------------------------------------------
_CONTRACTIONS = (
    (r"\bcan'?t\b", "can not"),
    (r"\bwon'?t\b", "will not"),
    (r"\bain'?t\b", "is not"),
    (r"\b(\w+)n't\b", r"\1 not"),
    (r"\b(i)'m\b", r"\1 am"),
    (r"\b(\w+)'re\b", r"\1 are"),
    (r"\b(it|that|there|what|he|she|who|here)'s\b", r"\1 is"),
    (r"\b(\w+)'ve\b", r"\1 have"),
    (r"\b(\w+)'ll\b", r"\1 will"),
    (r"\b(\w+)'d\b", r"\1 would"),
    (r"\bdont\b", "do not"),
    (r"\bdoesnt\b", "does not"),
    (r"\bcant\b", "can not"),
    (r"\b(is|are|was|were|did|have|has|had|should|could|would|must)nt\b", r"\1 not"),
    (r"\bim\b", "i am"),
    (r"\bive\b", "i have"),
    (r"\byoure\b", "you are"),
    (r"\b(there|what|that)s\b", r"\1 is"),
    (r"\bnevermind\b", "never mind"),
)


def normalise(text: str) -> str:
    """Lower-cases, unifies apostrophes and expands contractions, so that rules see one spelling of "not"."""
    text = text.lower().replace("\u2019", "'").replace("\u2018", "'")
    for pattern, replacement in _CONTRACTIONS:
        text = re.sub(pattern, replacement, text)
    return re.sub(r"\s+", " ", text).strip()


# --- Clause splitting -------------------------------------------------------------------------------------------
# Separators; the connective, if any, decides the role of the clause that follows.
_SEPARATOR = re.compile(
    r"""(?:(?<!\d)[.:](?!\d)|[!?;,()]+|\s[-\u2013\u2014]+\s|\u2014|\.{2,})
      |\b(but|however(?!\s+(?:you|we|i|they|much|long|fast|slow|slowly|quickly|far|many))|yet|instead
          |nevertheless|nonetheless|whereas|although|though|even\s+though|even\s+if|despite|in\s+spite\s+of
          |rather\s+than|instead\s+of|because|and|as\s+long\s+as|so\s+long\s+as|provided(\s+that)?
          |on\s+condition\s+that)\b""",
    re.IGNORECASE | re.VERBOSE,
)
_CONTRAST_CONNECTIVES = {"but", "however", "yet", "instead", "nevertheless", "nonetheless", "whereas"}
# Introduce a clause that the rest of the utterance overrides.
_CONCESSIVE_CONNECTIVES = {"even though", "even if", "despite", "in spite of"}
# Utterance-initially these concede ("Although I'm late, ..."); after a clause they contrast ("..., though it's icy").
_INITIAL_CONCESSIVE = {"although", "though"}
# "rather X than Y" splits at "than" like "X rather than Y": Y is what the user does not want.
_CANCELLING_CONNECTIVES = {"rather than", "instead of", "than"}
# Clause openings that correct what was said before.
_CORRECTION_OPENING = re.compile(r"^(actually|on second thought|then again|wait|now|in fact|scratch that|no wait)\b")
# Clause openings that cancel the clause's content ("forget comfort", "never mind the rush").
_CANCEL_OPENING = re.compile(
    r"^(forget( about)?|never mind|ignore|disregard|skip|(drop|stop|end|quit|undo) (the|that|this|all)|scratch"
    r"|(stop|quit) (being (so |that )?(?=careful|cautious|gentle|slow|soft|delicate)|tiptoeing)|screw|enough (of|with)"
    r"|(stop|quit) (driving|going) (so |that |this )?(?=careful|cautious|gentle)"
    r"|(turn|switch) off"
    r"|who cares about|to hell with)\b"
)
_DANGER = re.compile(
    r"\b(crash\w*|accidents?|risk\w*|danger\w*|hurt|injur\w*|collision|die|dying|in (a |the )?(hospital|ditch|wreck))\b"
)
# Questions that ask for information rather than for a way of driving. "Why ...?" questions are complaints
# ("why are you driving so fast?") and "how about ...?" ones are suggestions, so they are left to the scorer.
_WH_QUESTION = re.compile(
    r"^((roughly|approximately|so|and|hey|ok|okay|um|just curious) )*(what(?! about| if)|when|where|which|who|whose"
    r"|how(?! about)|do you know|is there (a|an|any))\b"
)
_DAYS = r"monday|tuesday|wednesday|thursday|friday|saturday|sunday"
# A later day, and words that bring a clause back to this drive ("the roads are icy tomorrow and today").
_LATER_DAY = re.compile(
    rf"\b(tomorrow|tmrw|the day after|next (week|month|year|weekend|{_DAYS})|this (coming )?weekend|on ({_DAYS})"
    r"|in (a|one|two|three|four|five|six|\d+|a couple of|a few) (days|weeks|months))\b"
)
_THIS_DRIVE = re.compile(r"\b(today|now|right now|tonight|this (morning|afternoon|evening)|at the moment|currently"
                         r"|already|here|hurry|rush|quick|quickly|fast|faster|careful|carefully|slow)\b")
_REQUEST = re.compile(r"\b(can|could|would|will) (you|we)\b|\bplease\b|\b(any|a|some) (way|chance|possibility)\b"
                      r"|\bpossible (to|for)\b")
# Politeness before a cancelling verb ("please stop the sport mode").
_POLITE_OPENING = re.compile(r"^((please|kindly|ok|okay|so|and|now|just|can you|could you|would you|you can) )+")
# "safety over speed": the short phrase after "over" is what the user puts second.
_PREFER_OVER = re.compile(
    r"^(?P<kept>(?:\S+\s+){0,3}\S+)\s+over\s+(?P<dropped>(being )?(speed|speediness|time|punctuality|comfort"
    r"|smoothness|safety|caution|fast|quick|quickly|speedy|smooth|comfortable|safe|safely|careful|carefully|efficiency"
    r"|everything else|hurrying|rushing|on time|late))$"
)
# "I'd rather X than Y", "X matters more than Y", "X is better than Y": Y is the dispreferred side.
_PREFER_THAN = re.compile(
    r"\b(rather|better|preferable|more important|matters more|counts more)\b.*?\s(than)\s", re.IGNORECASE
)
# "X matters less than Y", "X is less important than Y": X is the dispreferred side.
_DISPREFER_THAN = re.compile(r"\b(less important|matters less|counts less|worse)\b.*?\s(than)\s", re.IGNORECASE)
# "X beats Y": Y is the dispreferred side.
_BEATS = re.compile(r"\s(beats|trumps|is better than|is preferable to)\s", re.IGNORECASE)


def _join_short_conjuncts(pieces: list[tuple[str | None, str]]) -> list[tuple[str | None, str]]:
    """Re-joins "X and Y" when either side is one word ("nice and easy", "slow and steady")."""
    joined: list[tuple[str | None, str]] = []
    for connective, text in pieces:
        if connective == "and" and joined and (len(joined[-1][1].split()) == 1 or len(text.split()) == 1):
            previous_connective, previous_text = joined.pop()
            joined.append((previous_connective, f"{previous_text.strip()} and {text.strip()}"))
        else:
            joined.append((connective, text))
    return joined


def _split_beats(pieces: list[tuple[str | None, str]]) -> list[tuple[str | None, str]]:
    """Splits "X beats Y" like "X rather than Y": Y is the dispreferred side."""
    split: list[tuple[str | None, str]] = []
    for connective, text in pieces:
        match = _BEATS.search(text)
        if match:
            split.append((connective, text[: match.start()]))
            split.append(("than", text[match.end() :]))
        else:
            split.append((connective, text))
    return split


def _split_rather_than(pieces: list[tuple[str | None, str]]) -> list[tuple[str | None, str]]:
    """Splits comparisons of preference at "than" so that the dispreferred side reads like the dropped side of
    "X rather than Y" (it comes second, introduced by the cancelling connective "than")."""
    split: list[tuple[str | None, str]] = []
    for connective, text in pieces:
        preferred = _PREFER_THAN.search(text)
        dispreferred = None if preferred else _DISPREFER_THAN.search(text)
        if preferred:
            split.append((connective, text[: preferred.start(2)]))
            split.append(("than", text[preferred.end(2) :]))
        elif dispreferred:
            split.append((connective, text[dispreferred.end(2) :]))
            split.append(("than", text[: dispreferred.start(1)]))
        else:
            split.append((connective, text))
    return split


@dataclasses.dataclass(frozen=True)
class Clause:
    """One clause of an utterance and its structural role.

    Attributes:
        text: the clause as written (what the clause scorer reads).
        segment: how many contrast connectives precede it; a higher segment outranks a lower one.
        conceded: the clause is granted but overridden ("even though we're late").
        cancelled: the clause names something the user withdraws ("forget comfort").
        information_request: a question asking for information ("how long will it take?"), which states no
            preference whatever its topic ("what's the speed limit here?").
        later: the clause is about a later day ("is it going to rain tomorrow?", "my flight is on Friday"), so time
            pressure or a hazard in it does not concern this drive.
        negation: which negation rule matched ("absence", "resolved" (an ended condition), "indifference",
            "cancel"), or None.
        core: the clause with its negation removed: what is being negated, for the scorer to name.
    """

    text: str
    segment: int
    conceded: bool = False
    cancelled: bool = False
    information_request: bool = False
    negation: str | None = None
    core: str = ""
    later: bool = False


def split_clauses(utterance: str) -> list[Clause]:
    """Splits an utterance into clauses and marks contrast, concession and cancellation.

    Args:
        utterance: the user's words.

    Returns:
        The non-empty clauses in order (at least one when the utterance has a word character).
    """
    pieces: list[tuple[str | None, str]] = []
    connective: str | None = None
    position = 0
    for match in _SEPARATOR.finditer(utterance):
        pieces.append((connective, utterance[position : match.start()]))
        connective = re.sub(r"\s+", " ", match.group(1).lower()) if match.group(1) else None
        position = match.end()
    pieces.append((connective, utterance[position:]))
    pieces = _split_rather_than(_split_beats(_join_short_conjuncts(pieces)))

    clauses: list[Clause] = []
    segment = 0
    # A connective may stand before an empty piece ("..., but, honestly, ..."): it applies to the next real one.
    pending: str | None = None
    correction_pending = False
    search_from = 0
    for connective, text in pieces:
        connective = connective or pending
        text = text.strip(" \t\n'\"")
        lowered = normalise(text)
        found = utterance.find(text, search_from) if text else -1
        if found >= 0:
            search_from = found + len(text)
        question = found >= 0 and utterance[search_from:].lstrip().startswith("?")
        correction = _CORRECTION_OPENING.match(lowered)
        if correction and correction.end() == len(lowered):
            # A bare "Actually," or "Wait -": the correction applies to the clause that follows.
            correction_pending = True
            pending = connective
            continue
        if not re.search(r"\w", text):
            pending = connective
            continue
        pending = None
        conceded = connective in _CONCESSIVE_CONNECTIVES or (connective in _INITIAL_CONCESSIVE and not clauses)
        if (connective in _CONTRAST_CONNECTIVES or connective in _INITIAL_CONCESSIVE) and not conceded and clauses:
            segment += 1
        elif (correction or correction_pending) and clauses:
            segment += 1
        correction_pending = False
        preference_order = _PREFER_OVER.match(lowered) if " over " in lowered else None
        if preference_order:
            clauses.append(Clause(preference_order.group("kept"), segment, conceded))
            clauses.append(Clause(preference_order.group("dropped"), segment, conceded, cancelled=True))
            continue
        # "... rather than risking a crash" withdraws the danger, which is itself a wish for safety.
        dispreferred_danger = connective in _CANCELLING_CONNECTIVES and _DANGER.search(lowered)
        cancelled = (connective in _CANCELLING_CONNECTIVES and not dispreferred_danger) or bool(
            _CANCEL_OPENING.match(_POLITE_OPENING.sub("", lowered))
        )
        information_request = question and bool(_WH_QUESTION.match(lowered)) and not _REQUEST.search(lowered)
        later = bool(_LATER_DAY.search(lowered)) and not _THIS_DRIVE.search(lowered)
        clauses.append(Clause(text, segment, conceded, cancelled, information_request, later=later))
    return [_with_negation(clause) for clause in clauses]


# --- Negation ---------------------------------------------------------------------------------------------------
# Things whose negation means "that need is absent" rather than "do the opposite".
_ABSENT_NEED_WORDS = (
    r"rush(?! through)|rushing(?! through)|rushed|hurry|hurrying|hurried|urgent|urgency|deadline|pressure|fragile"
    r"|breakable|pressing"
    r"|delicate|special|particular|nervous|scared|afraid|anxious|worried|frightened|fussed|bothered|concerned"
    r"|sick|nauseous|queasy|carsick|asleep|sleeping|in pain|hurting|pregnant|important|a priority|priority"
    r"|necessary|needed|an issue|a concern|a problem|urgently|tired|sleepy|exhausted|drowsy|ill|unwell|dizzy|sore"
    r"|injured|car ?sick|travel ?sick|motion ?sick"
)
_NEGATOR = r"(?:not|no|never|nothing|none|nobody|no one|without|neither|nor|no longer)"
_ABSENT_NEED = re.compile(
    rf"\b{_NEGATOR}\b(?:\s+\S+){{0,3}}?\s+(?:{_ABSENT_NEED_WORDS})s?\b"
    rf"|\b(nobody|no one|none of (us|them))\b(?:\s+\S+){{0,5}}?\s+(?:{_ABSENT_NEED_WORDS})s?\b"
)
# "I'm not late", "we aren't running late" (but not "I can't be late", which is time pressure).
# "nothing in the boot can break", "nothing will spill".
_NOTHING_FRAGILE = re.compile(
    r"\b(nothing|none of (it|this|that|them))\b(\s+\S+){0,4}\s+(can|could|will|would|might|is going to)"
    r" (break|spill|smash|shatter|get damaged)\b"
)
# "it's not raining", "the roads aren't icy", "there are no kids around": the hazard is absent.
_NOT_HAZARD = re.compile(
    r"\b(is|are|was|were|be|been) not (at all |really |very |that |too |so |even )?(raining|snowing|hailing|icy|foggy"
    r"|misty|wet|slippery|slick|frozen|flooded|dark|windy|stormy|busy|crowded)\b"
    r"|\b(no|not any) (more )?(rain|snow|ice|fog|mist|kids|children|pedestrians|cyclists|people) (about|around|on|here"
    r"|today|now|out)\b|\b(there is|there are) (no|not any) (more )?(rain|snow|ice|fog|mist|kids|children|pedestrians"
    r"|cyclists|people)\b"
)
_NOT_LATE = re.compile(r"\b(am|are|is|was|were)\s+not\s+(running\s+|at all\s+)?(late|behind)\b")
_NOT_PRESSED = re.compile(r"\bnot\s+(\w+\s+)?(pressed|short|pushed|strapped|tight)\s+(for|on)\s+time\b")
_NO_NEED = re.compile(
    r"\b(no need|no reason|(do|does|did) not (really |particularly )?need (to|a|an|the|any)|(do|does|did) not have to"
    r"|not necessary"
    r"|there is no need|need not|not something (i|we) need)\b"
)
_NO_LONGER = re.compile(r"\bno longer\b|\bnot\b.*\b(anymore|any more)\b")
_INDIFFERENCE = re.compile(
    r"\b((do|does|did|would) not (really )?(care|mind|worry)|(does|do) not matter|not matter|matters? little"
    r"|neither \w+ nor \w+|indifferent|not fussy|not bothered (about|how|by)|either (way|is fine)|whichever"
    r"|(can|will) (wait|take a back seat)|takes? a back seat|(comes|is) second(ary)?|is not a priority"
    r"|(no|nothing|not any) (special|particular)|nothing special|whatever you (think|like|want)"
    r"|not (something|anything|a thing|what) (i|we) (really |much |particularly )?(care|worry|think) (about|for))\b"
)
# Elliptical "not fast" / "fast, not bumpy", but not the idiom "not so fast" (= slow down).
_ELLIPTICAL_NOT = re.compile(r"^(but )?not (?!so\b|too\b)(\S+\s*){1,3}$")
# Idioms that state the absence of time pressure without a negation.
_NO_HURRY_IDIOM = re.compile(
    r"\b((plenty|lots|loads|heaps|tons) of time|take (your|our) time|all the time in the world"
    r"|ahead of schedule|(we are|i am|we will be|i will be) early|in good time|(stop|quit) (rushing|hurrying)"
    r"|(fine with|okay with|ok with|do not mind) (being|arriving) (a (bit|little) )?late"
    r"|fine if we are (a (bit|little) )?late|(being )?late is (fine|okay|ok)|(will|would) be on time|on time anyway"
    r"|time is not (pressing|tight|short|an issue)"
    r"|come whenever|whenever (we|you) (get|arrive)|no set time|time to kill|get there when we get there"
    r"|(?<!no )time to spare|(time|timing|arrival time|schedule) is flexible|flexible (on|about|with) time"
    r"|(said|told me|told us) (to|i can|i could|we can) (come|arrive|start) (in )?late"
    r"|(can|may) (come|arrive|start) late)\b"
)
# A condition that has ended ("the storm passed", "my back feels better now") cancels what it named.
_RESOLVED = re.compile(
    r"\b(is|are|was|were) (all )?over( now| already)?$"
    r"|\b((is|are|has|have|has been|have been) )?(passed|gone|stopped|cleared( up)?|lifted|melted|went away|subsided"
    r"|settled( down)?|eased( off)?|ended|(?<=is |am |re |ll |us )done|delivered|dropped off|gotten out|got out"
    r"|burn(ed|t) off|dried (out|up)|worn off|wore off"
    r"|cleared away|calmed down|let up|died down|blown over|woken( up)?)( now| already| again| completely)?$"
    r"|(?<!would )(?<!will )\b(feel|feels|feeling) (better|fine|ok|okay|good|alright)\b(?! if)|\bwoke up\b"
    r"|\b(is|are) (awake|gone)\b|(?<!time )\b(is|are) up( now| again| already)?$|\bout of the (car|school zone|area"
    r"|busy)\b|\b(we are|we have) (left|out of|past) the\b"
    r"|\b(done with|finished|put away|put (the|my) \w+ away|stopped (snowing|raining|hailing|sleeting))\b"
    r"|\b(is|are) out now$|\bgot out (at|of)\b|\b(panic|crisis|emergency) (is )?(over|averted)\b|\bfalse alarm\b"
    r"|\bwoken (up|from)\b"
    r"|\b(was|is|got|has been|have been) (postponed|cancell?ed|pushed back|rescheduled|called off)\b"
    r"|\b(moved|pushed|put off) (to|until|till) (next|tomorrow|later|another)\b"
)
# Removed from a resolved clause to leave what was resolved ("it stopped snowing" -> "it snowing").
_RESOLUTION_WORDS = re.compile(
    r"\b(is|are|was|were|has|have|been|all|over|passed|gone|stopped|cleared|up|lifted|melted|went|away|subsided"
    r"|settled|down|eased|off|ended|done|finished|delivered|dropped|gotten|got|out|burned|burnt|dried|calmed|let"
    r"|died|blown|woken|woke|now|already|again|completely|feel|feels|feeling|better|fine|ok|okay|good|alright"
    r"|awake|with|put|postponed|cancelled|canceled|pushed|rescheduled|called)\b"
)
# A modal or a wish before "not" turns "not late" into time pressure ("I can't be late", "don't want to miss").
_NEGATED_WISH = re.compile(
    r"\b(can|could|must|should|shall|will|would|may|might) not\b|\bnot (want|wanna|wish|like)\b|\bno way\b"
    r"|\b(do|did) not (make|let|get)\b|\b(if|unless) (we|you|i) (do )?not\b"
    r"|\bnot be (so )?(afraid|scared|shy|nervous|timid|frightened) (to|of)\b"
    r"|\b(no need|not need|do not|never|no) (to )?(take|taking) (any |unnecessary |big |silly |stupid )?(chances"
    r"|risks)\b"
)
_NEGATION_WORDS = re.compile(
    r"\b(not|no|never|nothing|none|nobody|without|neither|nor|longer|anymore|any more)\b|\b(do|does|did) (?=care|mind"
    r"|need)"
)


def _negation_kind(lowered: str) -> str | None:
    """Which negation rule a normalised clause matches: "indifference", "resolved", "absence", or None."""
    if _INDIFFERENCE.search(lowered):
        return "indifference"
    if "than" in lowered and _DANGER.search(lowered):
        return None  # "I'd rather be late than in an accident" is a wish for safety, not an absence of hurry
    if _RESOLVED.search(lowered) and not re.search(r"\bnot\b", lowered):
        return "resolved"
    if _NO_HURRY_IDIOM.search(lowered) or _NOT_LATE.search(lowered) or _NOT_PRESSED.search(lowered):
        return "absence"
    if _NEGATED_WISH.search(lowered):
        return None
    if _NOTHING_FRAGILE.search(lowered) or _NOT_HAZARD.search(lowered):
        return "absence"
    if _NO_NEED.search(lowered) or _NO_LONGER.search(lowered) or _ABSENT_NEED.search(lowered):
        return "absence"
    if _ELLIPTICAL_NOT.match(lowered):
        return "absence"
    return None


def _with_negation(clause: Clause) -> Clause:
    """Adds the negation kind and the negated core to a clause."""
    lowered = normalise(clause.text)
    if clause.cancelled:
        core = _CANCEL_OPENING.sub("", _POLITE_OPENING.sub("", lowered)).strip()
        return dataclasses.replace(clause, negation="cancel", core=core)
    kind = _negation_kind(lowered)
    if kind is None:
        return clause
    if _NO_HURRY_IDIOM.search(lowered):
        core = "i am in a hurry"  # the idioms name no hurry word for the scorer to find
    else:
        core = re.sub(r"\s+", " ", _NEGATION_WORDS.sub(" ", _RESOLUTION_WORDS.sub(" ", lowered))).strip()
    return dataclasses.replace(clause, negation=kind, core=core)


# --- Reading clauses and utterances -----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ClauseReading:
    """What one clause says.

    Attributes:
        clause: the clause.
        label: an :data:`INTENT_LABELS` entry; negated clauses read as "base" (indifference with nothing named)
            or "none" (a cancellation with nothing recognisable).
        probability: the scorer's probability for the label.
        negates: the strategy the clause cancels, if it is a negation.
    """

    clause: Clause
    label: str
    probability: float
    negates: str | None = None


@dataclasses.dataclass(frozen=True)
class UtteranceReading:
    """What one utterance says, before any conversation history is applied.

    Attributes:
        label: an :data:`INTENT_LABELS` entry: "none" (no new preference), "base" (explicit default) or a preference.
        confidence: probability attached to the label.
        negates: strategies the utterance cancels (with no new preference of the same kind after them).
        explanation: the clause readings and the rule that picked the label.
        utterance: the words read.
        ends_unnamed: the utterance only says that something has ended without naming it ("he's up now",
            "it's over"): in a conversation that ends the current preference.
    """

    label: str
    confidence: float
    negates: tuple[str, ...]
    explanation: str
    utterance: str = ""
    ends_unnamed: bool = False


def _label_from_probabilities(probabilities: np.ndarray) -> tuple[str, float]:
    """Preference versus no preference first (base and none pooled), then which one."""
    none_p, base_p = probabilities[_LABEL_INDEX[NO_PREFERENCE]], probabilities[_LABEL_INDEX["base"]]
    preference_p = [probabilities[_LABEL_INDEX[name]] for name in PREFERENCE_STRATEGIES]
    best = int(np.argmax(preference_p))
    if none_p + base_p >= preference_p[best]:
        return (NO_PREFERENCE if none_p >= base_p else "base"), float(none_p + base_p)
    return PREFERENCE_STRATEGIES[best], float(preference_p[best])


def read_clauses(clauses: Sequence[Clause], scorer: ClauseScorer) -> list[ClauseReading]:
    """Scores clauses (and the cores of negated ones) and applies the negation rules.

    Args:
        clauses: from :func:`split_clauses`.
        scorer: the backend's clause scorer.

    Returns:
        One reading per clause.
    """
    texts = [clause.text for clause in clauses] + [clause.core for clause in clauses if clause.negation]
    probabilities = np.asarray(scorer(texts))
    core_rows = iter(probabilities[len(clauses) :])
    readings = []
    for clause, row in zip(clauses, probabilities[: len(clauses)]):
        if clause.information_request:
            readings.append(ClauseReading(clause, NO_PREFERENCE, 1.0))
            continue
        if not clause.negation:
            label, probability = _label_from_probabilities(row)
            if clause.later and label in ("aggressive", "conservative"):
                label, probability = NO_PREFERENCE, 1.0 - probability
            readings.append(ClauseReading(clause, label, probability))
            continue
        core_row = next(core_rows)
        preference_p = {name: float(core_row[_LABEL_INDEX[name]]) for name in PREFERENCE_STRATEGIES}
        negated = max(preference_p, key=preference_p.get)
        if preference_p[negated] >= NEGATED_CORE_MIN_PROBABILITY:
            readings.append(ClauseReading(clause, "base", preference_p[negated], negates=negated))
        elif clause.negation == "indifference":
            readings.append(ClauseReading(clause, "base", 1.0 - preference_p[negated]))
        else:
            readings.append(ClauseReading(clause, NO_PREFERENCE, 1.0 - preference_p[negated]))
    return readings


def _describe(reading: ClauseReading, evidence: EvidenceFn | None) -> str:
    """One clause reading as rationale text: "'<clause>' -> <label> (<p>) [<tags>]"."""
    tags = []
    if reading.clause.information_request:
        tags.append("information question")
    if reading.clause.later:
        tags.append("about a later day")
    cues = evidence(reading.clause.text) if evidence else ""
    if cues:
        tags.append(f"cues: {cues}")
    if reading.clause.conceded:
        tags.append("conceded")
    if reading.clause.segment:
        tags.append(f"after contrast {reading.clause.segment}")
    what = f"not {reading.negates}" if reading.negates else reading.label
    suffix = f" [{', '.join(tags)}]" if tags else ""
    return f"'{reading.clause.text}' -> {what} ({reading.probability:.2f}){suffix}"


def combine(readings: Sequence[ClauseReading], evidence: EvidenceFn | None = None) -> UtteranceReading:
    """Combines clause readings into the utterance's reading (rule 3 of the module docstring).

    Args:
        readings: in utterance order.
        evidence: optional account of each clause's evidence, for the explanation.

    Returns:
        The utterance reading.
    """
    explanation = "; ".join(_describe(reading, evidence) for reading in readings)
    preferences = [
        reading for reading in readings if reading.label in PREFERENCE_STRATEGIES and not reading.negates
    ]
    safety = [
        reading
        for reading in preferences
        if reading.label == "conservative" and reading.probability >= SAFETY_MIN_PROBABILITY
    ]
    if safety and any(reading.label == "aggressive" for reading in preferences):
        best = max(safety, key=lambda reading: reading.probability)
        return UtteranceReading(
            "conservative", best.probability, (), f"{explanation}. Safety concern outweighs time pressure"
        )

    # Drop preferences withdrawn by a later cancellation of the same strategy, or by an explicit request for
    # default driving after a contrast ("I was in a hurry, but now just drive normally"). Within one segment a
    # preference beats "base": the scorer reads many neutral fragments ("my son is in the car") as base.
    surviving = []
    for position, reading in enumerate(readings):
        if reading not in preferences:
            continue
        later = readings[position + 1 :]
        reset = any(
            other.label == "base" and other.negates is None and other.clause.segment > reading.clause.segment
            for other in later
        )
        withdrawn = any(other.negates == reading.label for other in later)
        if not reset and not withdrawn:
            surviving.append(reading)
    negates = tuple(dict.fromkeys(reading.negates for reading in readings if reading.negates))
    if surviving:
        # Non-conceded beats conceded, then later segment beats earlier, then the more probable clause wins.
        best = max(
            surviving, key=lambda reading: (not reading.clause.conceded, reading.clause.segment, reading.probability)
        )
        remaining_negations = tuple(name for name in negates if name != best.label)
        rule = "highest-ranked preference" if len(surviving) > 1 else "preference"
        return UtteranceReading(best.label, best.probability, remaining_negations, f"{explanation}. Chosen: {rule}")
    base_readings = [reading for reading in readings if reading.label == "base"]
    if base_readings:
        best = max(base_readings, key=lambda reading: reading.probability)
        rule = "cancelled preference leaves default driving" if negates else "explicit default driving"
        return UtteranceReading("base", best.probability, negates, f"{explanation}. {rule}")
    best = max(readings, key=lambda reading: reading.probability)
    if any(reading.clause.negation == "resolved" for reading in readings):
        return UtteranceReading(NO_PREFERENCE, best.probability, (), f"{explanation}. Something unnamed has ended",
                                ends_unnamed=True)
    return UtteranceReading(NO_PREFERENCE, best.probability, (), f"{explanation}. No driving preference stated")


def read_utterance(utterance: str, scorer: ClauseScorer, evidence: EvidenceFn | None = None) -> UtteranceReading:
    """Reads one utterance with a clause scorer.

    Args:
        utterance: the user's words.
        scorer: the backend's clause scorer.
        evidence: optional account of each clause's evidence, for the explanation.

    Returns:
        The utterance reading.
    """
    clauses = split_clauses(utterance)
    if not clauses:
        return UtteranceReading(NO_PREFERENCE, 1.0, (), "no words", utterance)
    return dataclasses.replace(combine(read_clauses(clauses, scorer), evidence), utterance=utterance)


@dataclasses.dataclass(frozen=True)
class ConversationOutcome:
    """The strategy a conversation has settled on.

    Attributes:
        strategy: "base" or a preference strategy.
        confidence: probability attached to it.
        rationale: how the last turns led there.
    """

    strategy: str
    confidence: float
    rationale: str


def follow_conversation(readings: Sequence[UtteranceReading]) -> ConversationOutcome:
    """Folds utterance readings, oldest first, into the current strategy (rule 4 of the module docstring).

    Args:
        readings: one per turn, the current utterance last.

    Returns:
        The outcome after the last turn.
    """
    strategy, confidence = "base", readings[0].confidence
    reason = f"{readings[0].explanation}; default driving"
    decided_at = None  # the turn that set the current strategy
    for turn, reading in enumerate(readings):
        if reading.label == NO_PREFERENCE and reading.ends_unnamed and turn and strategy != "base":
            # "He's up now" after "my son is asleep": the condition behind the current preference has ended.
            reason = f"{reading.explanation} (turn {turn + 1} ends {strategy}: back to base)"
            strategy, confidence, decided_at = "base", reading.confidence, turn
            continue
        if reading.label == NO_PREFERENCE:
            continue
        if reading.label == "base" and reading.negates and strategy not in reading.negates and turn:
            continue  # e.g. "no rush" while driving comfortably: nothing to cancel
        if turn and reading.label != strategy:
            reason = f"{reading.explanation} (turn {turn + 1} changes {strategy} to {reading.label})"
        else:
            reason = reading.explanation
        strategy, confidence, decided_at = reading.label, reading.confidence, turn
    last_turn = len(readings) - 1
    if last_turn and decided_at != last_turn:
        source = f"turn {decided_at + 1}" if decided_at is not None else "the start"
        reason = f"no new preference in the last turn; keeping {strategy} from {source}: {reason}"
    return ConversationOutcome(strategy, float(min(max(confidence, 0.0), 1.0)), reason)


def decide(
    read: Callable[[str], UtteranceReading],
    backend_name: str,
    utterance: str,
    history: Sequence[str],
    strategies: Sequence[str],
) -> Decision:
    """Runs an offline backend over a conversation and maps the outcome onto the planner's heads.

    Args:
        read: the backend's utterance reader.
        backend_name: named in the rationale.
        utterance: the current turn.
        history: earlier turns, oldest first.
        strategies: the planner's heads (validated; contains "base").

    Returns:
        The decision. A strategy the planner has no head for becomes "base", and the rationale says so.
    """
    outcome = follow_conversation([read(turn) for turn in (*history, utterance)])
    strategy, rationale = outcome.strategy, outcome.rationale
    if strategy not in strategies:
        rationale = f"{rationale}; the planner has no {strategy} head, so base"
        strategy = "base"
    return Decision(strategy, outcome.confidence, f"[{backend_name}] {rationale}")
