"""Transparent keyword baseline: a hand-written cue lexicon under the shared rules.

Each clause is scored by summing the weights of the cue patterns it matches, per label (strong cues weigh 1, weak,
ambiguous ones 0.2). Some cues flip with polarity and are read first: driving *fast* ("speeding", "overtake",
"tailgate") means aggressive, but forbidding or complaining about it ("don't speed", "way too fast") means
conservative; driving *slowly* ("crawl", "hang back", "hesitate") means conservative, but forbidding or complaining
about it ("don't crawl", "stop hesitating", "too slowly") means aggressive; accepting lateness ("I'd rather be
late") puts safety first. Clauses are combined by the general rules of :mod:`mdiff_jax.intent.rules` (the last
part that states a preference wins, safety before time pressure, no preference keeps the strategy in force).

This is the evaluation's transparent baseline; the default backend (:mod:`mdiff_jax.intent.embedding`) uses no
lexicon.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Sequence

import numpy as np

from mdiff_jax.intent import rules
from mdiff_jax.intent.decision import INTENT_LABELS, NO_PREFERENCE

STRONG = 1.0
WEAK = 0.2
# Probability mass kept for "no preference" however many cues match, so one weak cue does not read as certain.
_NONE_PRIOR = 0.25

_NUMBER = (
    r"(\d+|a few|few|a couple of|couple of|(one|two|three|four|five|six|seven|eight|nine|ten|eleven|twelve|fifteen"
    r"|twenty|thirty|forty|fifty|sixty)([- ](one|two|three|four|five|six|seven|eight|nine))?)"
)

# label -> weight -> alternatives (regular expressions over normalised text). Word boundaries are added around each
# alternative, and an optional plural "s"/"es", so "stroller" also matches "strollers". Groups follow the strategy
# definitions; ambiguous words ("kids", "slow", "meeting") are weak, so on their own they cannot outweigh a clear cue.
_LEXICON: dict[str, dict[float, tuple[str, ...]]] = {
    "aggressive": {
        STRONG: (
            # Being late or short of time.
            r"hurry|hurrying|hurried|rush|rushing|in a rush|late(?! at night| night| evening| in the evening| hour)",
            r"running behind|behind schedule|behind time|(so|very|really|way|badly|a bit|seriously) behind|i am behind",
            r"we are behind|lagging behind|falling behind|overdue|tardy|delayed|deadline|cutoff|cut-off",
            r"(pressed|pushed|short|strapped|tight) (for|on|of) time|tight (schedule|connection|timeline|window)",
            r"time crunch|crunch time|on the clock|against the clock|race against (time|the clock)|clock is ticking",
            r"running out of time|out of time|time is (running out|of the essence|money|tight|short)",
            r"every (minute|second) counts|minutes matter|seconds count|no time to (lose|waste)|not a minute to spare",
            r"(waste|lose) (a|any|no) (minute|second|time)|do not have (all day|much time|a minute)",
            r"(should|would|ought to) have (left|been there)|minutes ago"
            r"|cutting it (really |very |a bit )?(fine|close)",
            r"be on time|make it (on time|in time)|in time for|punctual|record time|make good time|lost time",
            r"make up (for )?(the )?(lost )?time|shave (some |a few )?(minutes|time)|save (some )?time|sooner",
            r"as soon as possible|asap|pronto|right away|immediately|urgent|urgently|urgency",
            r"emergency(?! (vehicles?|workers|services|crews?|lane))|emergency room|the er",
            r"in labou?r|contractions|waters? (has |have )?(broke|broken)|gone into labou?r|on call",
            # Emergencies (someone needs help now).
            r"collapsed|heart attack|(had|having|has had) a (stroke|seizure|fit)|unconscious"
            r"|(can not|not) breath(e|ing)|bleeding (badly|heavily|a lot|profusely)|overdose|allergic reaction"
            r"|anaphyla\w*|medical emergency",
            # Not there yet, or no time for something.
            r"before (the \w+|they|he|she|everyone|everybody|my \w+|our \w+)"
            r" (arrives?|gets? (there|in|here)|lands?|starts?|leaves?|goes (in|on))"
            r"|(have to|need to|must|got to|supposed to) be (at|in|there)\b.*\b(by|before) ",
            r"(if|when) (we|i) (are|am|get|arrive|turn up|show up) late"
            r"|(need to|have to|got to|gotta|must|let us|let's) (move|get moving|get going)\b(?! (to|house|out|in))"
            r"|no time (for|to)|nowhere near|(still|we are|i am) (\w+ )?(miles|ages|hours) (away|out|from)"
            r"|still (across town|on the (motorway|highway|freeway|ring road|bypass)|stuck in)"
            r"|(is|are) expecting (us|me)( (right )?now| any (minute|moment|second)| at| by| in)"
            r"|(am|are|is) expected (at|by|in|there|for|right now|now)"
            r"|just (pull out|merge|overtake|pass (it|them|him|her))"
            r"|(are|is) (just |literally )?crawling|crawling along",
            # Deadlines of events and transport.
            r"(catch|make|miss|missing) (my|the|our|a|that|this) (\w+ )?"
            r"(flight|plane|train|bus|ferry|tram|coach|boat|shuttle)",
            r"(flight|plane|train|bus|ferry|shuttle|boarding|gate|check-in|curtain|kickoff|kick-off|show|movie|match"
            r"|game|lecture|class|exam|meeting|interview|ceremony|service|concert|play|recital|speech)"
            r" (leaves|departs|boards|closes|starts|begins|goes up|is at|lands|opens)",
            rf"in {_NUMBER} (minutes|mins|min)|(minutes|mins) (away|left)|any (minute|second)",
            r"in (a quarter of an|half an|an) hour|about to (close|start|leave|begin|depart|miss|lose)",
            r"(starts|starting|begins|beginning|leaves|leaving|closes|closing|departs|departing|shuts|ends)"
            r" (in|at|soon)",
            r"(close|closes|shut|shuts|ends) (soon|in|at|early)"
            r"|before (it|they|the \w+) (closes?|shuts?|leaves?|starts?|ends?)",
            r"(is|are) (starting|beginning)(?! to\b)|(is|are) about to start|(hours?|minutes?|an hour) ago"
            r"|supposed to (be there|arrive)",
            r"(be|been) there yesterday|(rushed|rushing) (into|to)|time pressure|no time to spare|there is no time",
            r"(got|have) no time|i am (so |really )?pressed|prioriti[sz]e (speed|time|arrival)|zip (along|through)",
            r"passing lane|fast lane|overtaking lane|more confidently|hang(ing)? around|lively",
            r"closing time|last (train|bus|ferry|shuttle|flight|call|entry|boat|tram|chance)|final call",
            r"(started|began|begun|boarding|introducing) already|already (started|begun|boarding|introducing|late)",
            r"(doors|gates?) close|(waiting|waits) for (me|us)|already waiting|(start|leave|go) without (me|us)",
            r"(will not|won't|can not|cannot) (wait|start) (for|without)|keep (them|everyone|people|him|her) waiting",
            r"make (them|everyone|the \w+( \w+)?) wait|holding (everyone|everybody|them|us) up"
            r"|risk (missing|being late)",
            r"(customers|clients|boss|guests|everyone|they|team) (are|is) (already )?waiting|can not be late",
            r"must not be late|do not want to be late|(miss|missing) (the|my|our) (start|beginning|opening|kickoff"
            r"|connection|slot|appointment|deadline|window|turn)",
            # Asking for speed.
            r"quick|quickly|quicker|quickest|fast(?! asleep)|faster|fastest|as fast as"
            r"|speed (it |things |this |us |the car )?up",
            r"speedier|speedy|swift|swiftly|brisk|briskly|rapid|rapidly|hasten|haste|make haste|expedite",
            r"step on it|floor it|gun it|punch it|gas it|pedal to the (metal|floor)|foot down"
            r"|(hit|step on|give it) (the|some) gas",
            r"full (speed|throttle)|flat out|at full tilt|go go go|get a move on|move it|get cracking|get a shift on",
            r"get a wiggle on|get your skates on|look lively|hop to it|chop chop|chop-chop|shake a leg|make it snappy",
            r"snappy|make it quick|on the double|double time|in a jiffy|hustle|zoom(?! call| meeting)|race|dash|fly",
            r"book it|make tracks|motor|press on|push on|push it|step it up|pick it up (a notch|a bit|a little)",
            r"(kick|take|notch) it up|pick up (the )?(pace|speed)",
            r"pace it up|step up the (pace|speed)|(more|some|a bit more|a little more|good) pace|with (more )?pace",
            r"hammer it|put the hammer down|give it (some )?welly|open it up|let (her|it) rip|shift it|leg it"
            r"|look sharp",
            r"jump to it|step lively|get moving|move your (butt|backside)|at the double|double quick|quick sharp|stat",
            r"down to the wire|last minute|up against it|beat the (traffic|rush|lights)"
            r"|(make|catch) the (light|lights)",
            r"a&e|burst pipe|locked out|(need|desperate for) (the )?(toilet|restroom|bathroom|loo)|layover|tee time",
            r"tee-off|audition|in trouble if|get fired|dock my pay|(will|is going to|gonna) kill me",
            # Asking for assertive, efficient driving.
            r"efficient|efficiently|efficiency|assertive|assertively|assertiveness|decisive|decisively|aggressive"
            r"|sportier",
            r"aggressively|bold|boldly|bolder|forceful|forcefully|dynamic|dynamically|sporty",
            r"sport mode|spirited|punchy|energetic|zippy|nippy|pacy|with purpose|urgency|initiative",
            r"overtake|overtaking|pass (that|this|these|those|the) \w+|claim the lane|take the gap|go for the gap",
            r"timid|too polite|pushover|slowpoke|dawdling|dilly-dallying|lollygagging|poke along|poking along",
            r"hang about|hanging about|lingering|linger|(push|cut) in front|dilly-dally\w*|go for it|box(ed)? (us )?in",
            r"clock (on|in)|kicks? off (in|at)|time is against us|(a touch|a bit|a little|some) more speed|sportily",
            r"as short as (you can|we can|possible)|(get|be|arrive) there early",
            r"drag(ging)? (your|our) (heels|feet)|like a snail|snail's pace|slow ?coach|nip (past|round|through)",
            r"punchier|wriggle"
            r"|(speed|time|punctuality|getting there fast) (is|matters)"
            r"( (everything|key|what matters|the priority|all that matters))?$",
            r"(move|get|go) past|backbone|maternity (unit|ward)|baby('s| is) coming|(doors|gates?) (close|shut)",
        ),
        WEAK: (
            r"meeting|appointment|interview|exam|flight|plane|train|schedule|ceremony|reservation|on time|right now",
            r"get going|speed(?! (bumps?|limit|camera))|soon|shortly|\d{1,2}:\d{2}|o'clock|noon|midnight|already",
            r"presentation|keynote|deadline|shift|boss|client|hospital|waiting|in a (minute|moment)|booking",
            r"(is|are) expecting (us|me)",
            r"(there|arrive|be) by (\d+|noon|six|seven|eight|nine|ten|five|four|three|two)",
        ),
    },
    "conservative": {
        STRONG: (
            # Weather.
            r"rain|raining|rainy|rainstorm|drizzle|drizzling|downpour|pouring|bucketing|shower|deluge|cloudburst",
            r"storm|stormy|snowstorm|thunder|thunderstorm|lightning|squall|gale|tornado|hurricane|typhoon|monsoon",
            r"hail|hailing|hailstorm|sleet|sleeting|snow|snowing|snowy|snowfall|snowdrift|flurries|blizzard|whiteout",
            r"slush|slushy|ice|iced( over)?|icy|black ice|frost|frosty|frozen|freezing|glazed|fog|foggy|fogged",
            r"mist|misty|haze|hazy|smog|smoke|smoky|dust storm|sandstorm|windy|(strong|high|heavy) winds?|gusts?|gusty",
            r"crosswinds?",
            # Light and visibility.
            r"glare|blinding|dazzling|dazzled|low sun|sun (is )?(right )?in (my|our) eyes|dusk|twilight|dark",
            r"darkness|pitch (black|dark)|(?<!good )night|nighttime|unlit|poorly lit|badly lit"
            r"|no (street ?lights|street lamps|lighting|lights)",
            r"visibility|(can|could) (not|barely|hardly|scarcely) (see|make out)|barely see|hardly see|hard to see",
            # Road surface and layout.
            r"slippery|slick|greasy|treacherous|no grip|grip|traction"
            r"|wet (road|roads|surface|asphalt|tarmac|cobblestones)",
            r"(flood|flooded|flooding)(?! (my|the|our) (kitchen|house|home|flat|basement|bathroom))|waterlogged"
            r"|standing water",
            r"puddles|aquaplan\w*|hydroplan\w*|mud|muddy|gravel|unpaved|dirt (road|track)|loose stones"
            r"|stones (keep )?flying",
            r"loose (chippings|stones|surface)|oil (slick|on the road)|spilled on the road|wet leaves|potholes",
            r"debris|fallen (tree|branch|rocks)|rockslide|landslide|road ?works|construction|workers|lane closures?",
            r"hairpin|switchback|cliff|ravine|steep|sharp bends|blind (bend|corner|summit)|mountain (road|pass)",
            r"narrow (road|lanes?|bridge|street)|single.track|accident (black ?spot|hotspot)|notorious",
            # People and animals near the road.
            r"pedestrians?|people (are )?(crossing|walking|everywhere|stepping)|jaywalk\w*|(?<!border )crossing|zebra",
            r"(the|a|county|street) fair",
            r"shoppers|tourists|crowd|crowded|packed with|schoolchildren|schoolkids|pupils|students|teenagers",
            r"toddlers? (on|near)|(kids|children|child|toddlers?|teens) (are |is )?(playing|crossing|walking|running"
            r"|everywhere|on (bikes|scooters)|out|near|getting off)",
            r"(watch|look) (out )?for (the )?(little )?(kids|children)|school (zone|bus|crossing|gate|run)",
            r"(near|passing) (a|the) school|school (just )?let out|playground|kindergarten|crossing guard",
            r"cyclists?|bikers?|bicycles?|bikes?|motorcycl\w*|mopeds?|scooters?|skateboard\w*|joggers?|runners?",
            r"hikers?|walkers|strollers?|prams?|pushchairs?|buggies|wheelchairs?|walking sticks?|white cane",
            r"guide dog|blind (man|woman|person)|elderly|pensioners"
            r"|old (man|men|lady|ladies|woman|women|couple|people|folks)",
            r"festival|parade|protest|marathon|procession|horses?|riders?|ponies|cattle|cows|sheep|flock|herd|goats",
            r"deer|moose|elk|ducks|geese|wildlife|animals?|(a|the) dog (is |just )?(on|ran|running)",
            r"primary school|secondary school|school (is )?(nearby|around the corner|ahead|next to)"
            r"|lollipop (lady|man)",
            r"(kids|children) across|like (glass|an ice rink|a skating rink)|(onto|into) the (road|street)"
            r"|(walking|standing|playing|running|wandering) (on|in|across) the (road|street)",
            r"ambulance|police|fire (truck|engine)|emergency (vehicles?|workers|services|crews?)",
            r"chucking it down|pelting|tipping down|lashing|spitting|blustery|murky|gloomy|sun strike|contraflow",
            r"no heroics|(do not|never) be a hero|no cowboy|like a (maniac|lunatic|madman)|eyes peeled|on the lookout",
            r"mind how you go|watch out|look out|heads up|l plates|learner driver|new driver|fete|funfair"
            r"|fairground|carnival",
            r"fun run|bin men|postman|pelican crossing|cattle grid|badgers|hedgehogs|infants|oaps|icy patch(es)?",
            # A nervous passenger.
            r"nervous|nerves|anxious|anxiety|scared|afraid|frightened|fright|terrified|petrified|fear|fearful",
            r"panic\w*|jumpy|jittery|edgy|on edge|uneasy|tense|stressed|worried|shaken|shaky|shaking|rattled",
            r"spooked|freaked|trembl\w*|white-knuckl\w*|clutching|gripping|phobia|traumati[sz]ed|trauma|unsafe",
            r"heart (is )?in my mouth|scared (stiff|to death)|tenterhooks|nervous wreck|bag of nerves|jitters"
            r"|the creeps|nervy",
            r"weather is (terrible|awful|bad|horrendous|foul|horrible|atrocious|dreadful|grim)",
            r"(terrible|awful|bad|horrendous|foul|horrible|atrocious|dreadful|grim) weather|pooling|gravelly|trotting",
            r"(wind|winds) (is|are) (really |very |so )?strong|strong (wind|winds|gusts)|shed (diesel|oil|its load)",
            r"slow (it|things) down|take it steady|steady as she goes|slow and steady"
            r"|mind the (children|kids|cyclists)",
            r"(safety|caution|being safe) (is|matters)( (everything|key|what matters|the priority|all that matters))?$",
            r"(do|does) not feel safe|not safe|(do|does) not (really )?trust|not comfortable with|uncomfortable with",
            r"near miss|close call|accident|crash|crashing|collision|dangerous|danger|hazards?|obstacles?",
            # Asking for caution.
            r"careful|carefully|take (great |extra |real |more |good )?care"
            r"|with (extra |great |more |real |proper |a lot of )?care|caution|cautious|cautiously|safe|safely"
            r"|safety|prudent|prudently",
            r"defensive|defensively|vigilant|attentive|alert|watchful|conservative|conservatively|play it safe",
            r"slow down|slower|slowly|reduce (the |your )?speed|lower (the |your )?speed"
            r"|(keep|bring|get) (the |your )?speed down",
            r"ease off|ease up|back off|hang back|(further|farther|well) back|keep back|brake earlier|drop back"
            r"|fall back",
            r"stay (well |further |far |a long way )?behind|keep it slow|take it slow|go slow|attentively",
            r"pea-souper|workmen|carriageway|snowplow|snowplough|gritter|not (been )?gritted",
            r"people (are )?(waiting|standing) (by|on|near) the road",
            r"distance|buffer|margin|tailgat\w*|too close|so close"
            r"|(bigger|safe|large|big|more|extra|wide|generous) gap",
            r"keep (a |your |more )?(safe )?gap|leave (a |more |plenty of )?(room|space|gap)|plenty of (room|space)",
            r"give (\w+ )?(room|space)|under the (speed )?limit|speed limit|speeding|too fast|so fast"
            r"|how fast (we are|you are)",
            r"posted limits?|(stick|keep) (strictly )?to the limits?|motorbikes?|buggy|traffic cones|cones",
            r"risk|risks|risky|chances|err on|better safe|in one piece|unhurt|arrive (alive|safely)"
            r"|not worth (an|a|the)",
            r"(rather|prefer to|accept|accepting) (be |being |arrive |arriving )?late|better late",
            r"erratic\w*|swerving|reckless|recklessly|drunk|broken-down|breakdown|on the shoulder|worn (tyres|tires)",
        ),
        WEAK: (
            r"slow|heavy traffic|traffic is chaotic|unfamiliar|trailer|towing|winding|kids|children|child|school",
            r"market|wet|damp|bends|curvy|twisty|narrow|wipers",
        ),
    },
    "comfortable": {
        STRONG: (
            # Pregnancy.
            r"pregnant|pregnancy|expecting(?! (us|me|you|him|her|them|it|visitors|guests|company"
            r"|a (call|delivery|package|parcel|visit|reply|text)|the|my|our|your|some|rain|snow|traffic|delays))"
            r"|expectant|trimester"
            r"|(months|weeks) (along|pregnant|gone)|due (next|soon|date|any day|in)",
            r"baby bump|baby on the way|morning sickness|bun in the oven|with child|mum-to-be|mom-to-be",
            # Motion sickness and feeling ill.
            r"carsick|car sick|motion sick\w*|travel sick\w*|seasick|airsick|nause\w*|queas\w*|sick|throw up",
            r"throwing up|threw up|thrown up|vomit\w*|puke|puking|barf\w*|retch\w*|dizzy|dizziness|vertigo|hurl",
            r"chuck up|upset stomach|gastro|food poisoning|ibs|covid",
            r"light-headed|lightheaded|woozy|faint|stomach|tummy|green around the gills|unwell|under the weather",
            r"not (feeling |feel )?well|not (feeling|feel) (good|great)"
            r"|feel(ing)? (awful|terrible|bad|ill|rough|rotten|poorly)",
            r"ill|poorly|fever|flu|come down with|hangover|hungover|feel(ing)? (a bit |a little |rather |quite )?green",
            # Someone sleeping.
            r"asleep|sleep|sleeping|slept|nap|napping|snooze|snoozing|doze|dozing|dozed off|nodded off|nod off",
            r"drift(ed)? off|slumber|kip|rest my eyes|shut-eye|forty winks|drowsy|sleepy|exhausted|knackered",
            r"close my eyes|(let me|want to|need to|will|to) rest|resting|get some rest|tiptoe\w*|catnap|power nap",
            r"crash out|zonked|shattered|wiped out|jet-?lagged",
            # Fragile or spillable cargo.
            r"fragile|delicate|breakable|handle with care|glass|glasses|glassware|crystal|porcelain|china|ceramic",
            r"pottery|vase|mirror|painting|artwork|canvas|sculpture|statue|figurines?|antiques?|heirloom|ornament",
            r"chandelier|lampshade|monitor|tv|flat-screen|television|cake|sponge|gateau|cupcakes?|pastr(y|ies)",
            r"pie|tart|eggs|souffl\w*|trifle|jelly|pudding|lasagna|casserole|pizzas?|flowers|bouquet|orchids?",
            r"terrarium|(?<!to the )(?<!at the )aquarium|fish tank|fish bowl|goldfish|tropical fish|birdcage"
            r"|this way up",
            r"breakables|crockery|picture frame|pavlova|tiramisu|cheesecake|curry|takeaway|seedlings",
            r"spill|spilling|spilled|spilt|slosh\w*|brim|to the top|coffee|tea|latte|cappuccino|espresso",
            r"hot chocolate|soup|stew|broth|gravy|drinks?|wine|champagne|juice|smoothie|milkshake|cup|mug|bowl",
            r"tray|pot|jug|lid|paint|open (can|container|bottle|jar)",
            # Working, reading or eating on board.
            r"laptop|typing|keyboard|emails?|report|spreadsheet|slides|documents?|papers|paperwork|contract",
            r"signing|sign (the |some |these )?(documents|papers|contract|forms)|i am working|working on|messages"
            r"|texting",
            r"tablet|accounts|bookkeeping|enjoy the (view|scenery)",
            r"get (some )?work done|do (some )?work|review(ing)? (some |my |the )?(notes|papers|documents|slides)",
            r"video call|zoom call|teams call|phone call|on a call|(work|business) call|conference call"
            r"|video conference|webinar",
            r"dial(l)?ed into|in plaster|throbbing|even (motion|ride)|as even as",
            r"reading|read|(a|my|the) book|novel|kindle|e-reader|newspaper|magazine|study|studying|notes|homework",
            r"writing|write|drawing|sketching|knit\w*|sewing|crochet|crossword|sudoku|puzzle|jigsaw|revising"
            r"|embroidery",
            r"colou?ring|nail varnish|nursing (the|my) baby",
            r"makeup|make-up|mascara|eyeliner|lipstick|nails|nail polish|my hair|shaving|contact lenses",
            r"eating|eat|having (my |a |some )?(lunch|breakfast|dinner|brunch|snack|meal)|snack|sandwich|burger"
            r"|burrito",
            r"noodles|porridge|cereal|yogurt",
            r"feeding|breastfeeding|bottle-feeding",
            # Pain, injury, frailty.
            r"pain|painful|ache|aches|aching|sore|hurts|hurting|hurt|injured|injury|wound|bruised|sprained",
            r"fractured?|broken (arm|leg|wrist|ribs?|foot|ankle|collarbone)|broke (his|her|my) \w+|cast|sling",
            r"crutches|brace|stitches|operation|post-op"
            r"|(had|after|from|post|recent|knee|back|hip|eye|heart|dental|oral) surgery",
            r"surgery (yesterday|last week|recently)|recovering|convalescing|tooth (pulled|out|extracted)",
            r"wisdom teeth|toothache|chemo|dialysis|arthritis|osteoporosis|frail|bad back|back (pain|hurts|is killing)",
            r"(tonsils|appendix|gallbladder|tooth|teeth|stitches|cataracts?) (out|removed|taken out|pulled|done)",
            r"slipped disc|sciatica|hernia|kidney stones?|migraine|headache|head (hurts|is pounding)|pounding head",
            r"cramps|agony|whiplash|hip replacement|brittle|stiff (neck|back)|(neck|back) is (really |very )?stiff",
            r"(wrist|arm|leg|foot|ankle|ribs?|collarbone|hip|finger|toe|nose|jaw) is (broken|fractured|sprained)",
            r"thrown (forward|about|around)|tucking into|munching|baby due"
            r"|due this (summer|spring|autumn|winter|month|year)",
            # Asking for smoothness.
            r"smooth|smoothly|smoothness|smoother|silk|silky|gentle|gently|gentler|soft|softly|comfort|comfortable",
            r"comfortably|comfy|relax|relaxing|relax(ed)? (ride|drive|journey|trip|pace)|calm|calmly|stable",
            r"easy on|go easy|nice and easy|glide|gliding|floating|limo|limousine|chauffeur|luxury|first-class",
            r"pleasant|leisurely|cruise|scenic|sunday drive|gradual|gradually|progressively|progressive",
            r"keep (it|the car|the ride) steady|steady ride"
            r"|(comfort|smoothness|being smooth) (is|matters)"
            r"( (everything|key|what matters|the priority|all that matters))?$",
            r"jerky|jerk|jerking|jolt|jolts|jolting|lurch\w*|jarring|slam|abrupt|abruptly|sudden|suddenly",
            r"harsh|harshly|brake (so |too )?hard|braking (so |too )?hard|sharp (turns|corners)|sharply|bumps",
            r"accelerat\w* (so |too |that |really )(hard|fast|quickly|sharply|suddenly|aggressively)"
            r"|(do not|never|stop|no|avoid) (\w+ )?(accelerat\w*|brak\w*) (so |too |that )?(hard|harshly|sharply"
            r"|suddenly)",
            r"bumpy|rough|throwing (us|me) around|stop-start|stop and go|butter|feather|floating on air|magic carpet",
            r"kid gloves|carrying eggs|herky-jerky|jolty|bouncy|wobbly|swaying|gently does it",
        ),
        WEAK: (
            r"tired|baby|newborn|twins|grandmother|grandfather|grandma|grandpa|little one|toddler|lunch|breakfast",
            r"steady|dinner|brunch|meal",
        ),
    },
    "base": {
        STRONG: (
            r"normal|normally|usual|usually|standard|default|regular|ordinary|typical|everyday|balanced|moderate",
            r"neutral|average|as always|as per usual|up to you|your call|either way|no preference|whatever you",
            r"however you (like|want)|as you see fit|(back|return|go back|revert|switch back) to (the )?(normal|default"
            r"|standard|usual|regular|everyday)",
            r"revert|reset|restore|undo|cancel|(switch|turn) off (the )?(\w+ )?(mode|setting|driving)|resume",
            r"factory settings|(rain|storm|snow|hail|shower) (has )?(stopped|is over|passed|cleared)|storm passed",
            r"(fog|mist|haze) (has )?(lifted|cleared|burned off|burnt off)|(ice|snow) (has )?(melted|been cleared)",
            r"sun came out|(road|roads|tarmac) (is|are|has|have) (dry|clear|dried)|feel (fine|better|okay|ok)",
            r"feeling (fine|better|okay)|(pain|nausea|headache|sickness) (is gone|passed|went away)|woke up|woken",
            r"awake|delivered|dropped off"
            r"|i am (totally |completely |perfectly )?(relaxed|fine|okay|ok|good|alright|at ease|calm)",
            r"at ease|gritted|(road|roads|motorway|highway|tarmac|streets?) (is|are) (clear|dry|empty)",
            r"business as usual|same as ever|no change|do not change anything|whatever works|your choice|nothing fancy",
            r"no fuss|as you were|carry on as (before|normal|usual)|panic over|false alarm|crisis averted|all good now",
            r"we are good now|it is fine now",
        ),
        WEAK: (r"fine|okay",),
    },
}

# Driving-fast cues that, when forbidden, ask for caution.
_FAST_BEHAVIOUR = (
    r"speed|speeding|fast|race|racing|overtake|overtaking|pass|tailgate|tailgating|rush through|rushing through"
    r"|run (the )?(red|yellow|orange) lights?|cut (it so close|corners|in)|weave|weaving|push the speed limit|passing"
)
# Driving-slowly cues that, when forbidden, ask for pace.
_SLOW_BEHAVIOUR = (
    r"crawl|crawling|dawdle|dawdling|hang back|hanging back|hesitate|hesitating|hesitant|wait so long|waiting|wait|slow"
    r"|slowly|timid|driv(e|ing) like a (grandma|granny|learner|snail)|be so (careful|cautious)|hold(ing)? back"
    r"|yield(ing)?|giv(e|ing) way|letting (every|all|other)? ?(cars?|everyone|them|people) (go|in|ahead|pass|through)"
    r"|drag(ging)? (your|our) (heels|feet)|passive|lett?(ing)? (\w+ ){0,2}(cut|push|squeeze|barge) in"
)
_PROHIBITION = r"(do not|never|stop|quit|no|avoid|without|less|why are (we|you))( (?!lett?ing\b|let\b)\w+){0,2}"
# "too slowly" complains about slowness (wants pace); "way too fast" complains about speed (wants caution).
_TOO_SLOW = (
    r"(too|so|way too|really|overly) (slow|slowly|cautious|cautiously|careful|carefully|timid|timidly|hesitant"
    r"|hesitantly|polite|politely|passive|passively)"
)
_TOO_FAST = r"(too|so|way too|really) (fast|quickly|quick)"
# Accepting lateness is putting safety first ("I'd rather be late than in a ditch").
_ACCEPT_LATE = r"(rather|prefer to|accept|accepting|happy to) (be |being |arrive |arriving )?late|better late"
# Arriving hurt is a safety concern, not pain on board ("late is fine, hurt is not").
_ARRIVE_HURT = (
    r"(arrive|arriving|get there|getting there|end up|ending up|get home|getting home) (\w+ )?(hurt|injured"
    r"|in (a |the )?(hospital|ditch|wreck))"
)
# Asking for less caution is asking for pace ("less cautious please, I'm late").
_LESS_CAREFUL = (
    r"less (careful|cautious|hesitant|hesitation|timid|caution)"
    r"|(do not|never) be (so )?(careful|cautious|timid|hesitant)"
    r"|(relax|reduce) the (caution|care)|(do not|never) be (so )?(afraid|scared|shy|timid|nervous) (to|of)"
)


# Qualifications that name a cue word without expressing it ("floor it when it's safe").
_QUALIFICATION = re.compile(r"\b(when|if|where|once|as long as) it is (safe|clear)( to)?\b|\bwhen safe\b|\bif safe\b")


@dataclasses.dataclass(frozen=True)
class _Cue:
    label: str
    weight: float
    pattern: re.Pattern[str]


def _compile(alternatives: str) -> re.Pattern[str]:
    # Whole words only, with an optional plural ending.
    return re.compile(rf"\b(?:{alternatives})(?:s|es)?\b")


@functools.lru_cache(maxsize=1)
def _cues() -> tuple[_Cue, ...]:
    return tuple(
        _Cue(label, weight, _compile(alternative))
        for label, by_weight in _LEXICON.items()
        for weight, alternatives in by_weight.items()
        for alternative in alternatives
    )


_FORBIDDEN_FAST = _compile(rf"{_PROHIBITION} (?:{_FAST_BEHAVIOUR})|{_TOO_FAST}|{_ACCEPT_LATE}")
_FORBIDDEN_SLOW = _compile(rf"{_PROHIBITION} (?:{_SLOW_BEHAVIOUR})|{_TOO_SLOW}|{_LESS_CAREFUL}")
_HURT_ON_ARRIVAL = _compile(_ARRIVE_HURT)


@functools.lru_cache(maxsize=8192)
def _matches(text: str) -> tuple[tuple[str, float, str], ...]:
    """(label, weight, matched phrase) for every cue in a clause; cached, since a clause is looked up repeatedly."""
    lowered = _QUALIFICATION.sub(" ", rules.normalise(text))
    found = []
    # Polarity-flipping cues are read first and their words blanked, so "don't speed" is not also "speed".
    for pattern, label in (
        (_HURT_ON_ARRIVAL, "conservative"), (_FORBIDDEN_FAST, "conservative"), (_FORBIDDEN_SLOW, "aggressive")
    ):
        found.extend((label, STRONG, match.group(0)) for match in pattern.finditer(lowered))
        lowered = pattern.sub(" ", lowered)
    for cue in _cues():
        found.extend((cue.label, cue.weight, match.group(0)) for match in cue.pattern.finditer(lowered))
    return tuple(found)


def cue_weights(text: str) -> tuple[dict[str, float], list[str]]:
    """Sums matched cue weights per label for one clause.

    Args:
        text: a clause.

    Returns:
        (label -> summed weight, the matched phrases as "label:phrase").
    """
    weights = dict.fromkeys(INTENT_LABELS, 0.0)
    matched = []
    for label, weight, phrase in _matches(text):
        weights[label] += weight
        matched.append(f"{label}:{phrase}")
    return weights, matched


def keyword_probabilities(texts: Sequence[str], none_prior: float = _NONE_PRIOR) -> np.ndarray:
    """Clause scorer over the lexicon: ``[len(texts), len(INTENT_LABELS)]`` probabilities.

    Args:
        texts: clauses.
        none_prior: weight kept for "none" next to the cue weights (the default keeps a lone weak cue from
            deciding; the embedding blend uses less, since the embedding already speaks for "none").

    Returns:
        A clause with no cue is certainly "none"; otherwise each label gets its share of the cue weight.
    """
    rows = []
    for text in texts:
        weights, _ = cue_weights(text)
        weights[NO_PREFERENCE] = none_prior
        total = sum(weights.values())
        rows.append([weights[label] / total for label in INTENT_LABELS])
    return np.asarray(rows, np.float64).reshape(len(texts), len(INTENT_LABELS))


def cue_strength(text: str) -> float:
    """Total weight of the cues matched in a clause (0 when none; 1 per strong cue)."""
    weights, _ = cue_weights(text)
    return float(sum(weights.values()))


def describe_cues(text: str) -> str:
    """The matched cues of a clause, for rationales ("" when none)."""
    _, matched = cue_weights(text)
    return ", ".join(matched)


class KeywordBackend:
    """Lexicon clause scorer under the general rules."""

    name = "keyword"

    def score(self, texts: Sequence[str]) -> np.ndarray:
        """Clause scorer: ``[len(texts), len(INTENT_LABELS)]`` probabilities."""
        return keyword_probabilities(texts)

    def read(self, utterance: str) -> rules.UtteranceReading:
        """Reads one utterance (no history)."""
        return rules.read_utterance(utterance, self.score, evidence=describe_cues)
