"""Seeded generator of non-English training triples (German, French, Spanish, Chinese), in the style of
:mod:`mdiff_jax.intent.generate`: templates x slot fillers x paraphrase patterns, labelled by the same conventions.

Per language there are request verb phrases (infinitives for modal wrappers, imperatives in both registers),
politeness and hedging wrappers for the informal (du / tu / tú / 你) and formal (Sie / vous / usted / 您) register,
situations with slot fillers, negations, contrasts, second-turn corrections and neutral small talk. Categories
(``Generated.category``) are those of ``generate``:

* ``direct`` / ``hedging``: a request for a strategy, wrapped politely or softened.
* ``implicit``: a situation that implies a strategy (late for a flight -> aggressive, black ice -> conservative, a
  sleeping baby -> comfortable, "everything is back to normal" -> base), sometimes followed by a request.
* ``negation``: a prohibited opposite ("don't brake so hard" -> comfortable, "don't be so timid" -> aggressive),
  an absent need ("no need to rush" -> base), "stop driving so X, just drive normally" -> base, an absent need
  next to a stated one (the stated one wins), complaints ("you're far too slow" -> aggressive) and ended
  conditions ("the fog has lifted" -> base).
* ``contrast``: two parts in contrast; the later part wins, except that a hazard beats time pressure in either
  order.
* ``correction``: a second turn (``history`` holds the first, which set ``current``): comparatives move one step
  along conservative < base < aggressive (comfortable counts as base), "smoother than that" is comfortable,
  resets and ended conditions are base, acknowledgements keep ``current``, a new request or situation sets its own.
* ``neutral``: destinations, small talk and acknowledgements: no preference, so ``target == current``.

Imports flow one way: this module uses :mod:`.generate`'s label rules; :mod:`.training` draws from both.
"""

from __future__ import annotations

import itertools
import random
import re

from mdiff_jax.intent.decision import KNOWN_STRATEGIES
from mdiff_jax.intent.generate import A, B, C, M, Generated, contrast_target, speed_step

LANGUAGES = ("de", "fr", "es", "zh")
REGISTERS = ("informal", "formal")
# Share of each category within a language; they sum to one.
CATEGORY_SHARES = {"direct": 0.16, "hedging": 0.12, "implicit": 0.20, "negation": 0.16, "contrast": 0.12,
                   "correction": 0.16, "neutral": 0.08}

# German. Infinitive phrases fit "könntest du ...?", "dass wir / dass Sie ..." and "bitte ..." alike, so they
# hold no reflexive pronoun; imperatives are (du, Sie) pairs.
GERMAN = {
    "language": "de",
    "requests": {
        A: ["schneller fahren", "Gas geben", "einen Zahn zulegen", "das Tempo erhöhen", "zügiger fahren",
            "etwas flotter fahren", "auf die linke Spur wechseln", "bei Gelegenheit überholen",
            "bei Grün sofort losfahren", "keine Zeit verlieren", "an Kreuzungen entschlossener fahren",
            "dynamischer fahren", "kräftiger beschleunigen", "schnell ans Ziel kommen", "das Tempo hochhalten",
            "sportlicher fahren", "auf die Tube drücken", "Vollgas geben", "die Lücke nutzen", "mehr Tempo machen",
            "forscher fahren"],
        C: ["langsamer fahren", "vorsichtig fahren", "mehr Abstand halten", "vom Gas gehen", "das Tempo drosseln",
            "defensiver fahren", "früher bremsen", "auf Nummer sicher gehen", "kein Risiko eingehen",
            "unter dem Tempolimit bleiben", "behutsam fahren", "besonders aufmerksam fahren",
            "den Radfahrern viel Platz lassen", "mit angepasster Geschwindigkeit fahren",
            "etwas zurückhaltender fahren", "aufs Überholen verzichten", "bremsbereit bleiben",
            "Schritttempo fahren", "umsichtig fahren", "den Fuß vom Gas nehmen", "langsam an die Kreuzung heranfahren"],
        M: ["sanft fahren", "sanfter bremsen", "gleichmäßig beschleunigen", "ruckartige Manöver vermeiden",
            "die Kurven weich nehmen", "ruhig und gleichmäßig fahren", "gemütlich fahren",
            "für eine angenehme Fahrt sorgen", "butterweich bremsen", "gefühlvoll Gas geben", "ohne Ruckeln fahren",
            "über die Schlaglöcher langsam rollen", "geschmeidig fahren", "mit Gefühl fahren", "weich anfahren",
            "fließend fahren", "sanft in die Kurven gehen", "die Fahrt angenehm gestalten", "sanft zum Stehen kommen",
            "harte Bremsmanöver vermeiden", "schonend fahren"],
        B: ["normal fahren", "wie gewohnt fahren", "wieder normal fahren", "den Standardmodus nehmen",
            "zum normalen Fahrstil zurückkehren", "ganz regulär fahren", "im normalen Modus fahren",
            "wie üblich fahren",
            "auf Standard zurückschalten", "ganz gewöhnlich fahren", "mit normalem Tempo fahren",
            "den üblichen Fahrstil nehmen", "wieder in den Normalmodus wechseln", "zur Standardeinstellung zurückgehen",
            "einfach normal weiterfahren", "wie sonst auch fahren", "im Alltagsmodus fahren",
            "die Voreinstellung wieder nehmen", "normal im Verkehr mitfahren", "den Normalbetrieb wieder aufnehmen"],
    },
    "imperatives": {
        A: [("fahr schneller", "fahren Sie schneller"), ("gib Gas", "geben Sie Gas"),
            ("beeil dich", "beeilen Sie sich"),
            ("mach mal schneller", "machen Sie schneller"), ("leg einen Zahn zu", "legen Sie einen Zahn zu"),
            ("überhol den", "überholen Sie den"), ("drück aufs Gas", "drücken Sie aufs Gas"),
            ("mach Tempo", "machen Sie Tempo"), ("fahr zügiger", "fahren Sie zügiger"),
            ("nutz die Lücke", "nutzen Sie die Lücke")],
        C: [("fahr langsamer", "fahren Sie langsamer"), ("fahr vorsichtig", "fahren Sie vorsichtig"),
            ("pass auf", "passen Sie auf"), ("halt mehr Abstand", "halten Sie mehr Abstand"),
            ("geh vom Gas", "gehen Sie vom Gas"), ("sei vorsichtig", "seien Sie vorsichtig"),
            ("mach langsam", "machen Sie langsam"), ("brems früher", "bremsen Sie früher"),
            ("fahr defensiver", "fahren Sie defensiver"), ("nimm das Tempo raus", "nehmen Sie das Tempo raus")],
        M: [("fahr sanfter", "fahren Sie sanfter"), ("brems sanft", "bremsen Sie sanft"),
            ("fahr ruhig", "fahren Sie ruhig"),
            ("nimm die Kurven weich", "nehmen Sie die Kurven weich"),
            ("gib gefühlvoll Gas", "geben Sie gefühlvoll Gas"),
            ("fahr gleichmäßig", "fahren Sie gleichmäßig"),
            ("sei sanft mit der Bremse", "seien Sie sanft mit der Bremse"),
            ("fahr geschmeidig", "fahren Sie geschmeidig"), ("fahr schonend", "fahren Sie schonend"),
            ("mach keine ruckartigen Bewegungen", "machen Sie keine ruckartigen Bewegungen")],
        B: [("fahr normal", "fahren Sie normal"), ("fahr wie gewohnt", "fahren Sie wie gewohnt"),
            ("fahr wieder normal", "fahren Sie wieder normal"),
            ("schalte zurück auf Standard", "schalten Sie zurück auf Standard"),
            ("nimm den Normalmodus", "nehmen Sie den Normalmodus"), ("fahr wie üblich", "fahren Sie wie üblich"),
            ("mach einfach normal weiter", "machen Sie einfach normal weiter"),
            ("fahr ganz regulär", "fahren Sie ganz regulär"),
            ("bleib beim normalen Fahrstil", "bleiben Sie beim normalen Fahrstil"), "zurück zum Normalmodus"],
    },
    "wrappers": {
        "informal": ["kannst du {r}?", "könntest du bitte {r}?", "würdest du {r}?", "du solltest {r}",
                     "kannst du mal {r}?", "wäre super, wenn du {r} könntest", "lass uns {r}", "bitte {r}",
                     "{r}, bitte",
                     "ich möchte, dass wir {r}", "wir sollten {r}"],
        "formal": ["können Sie {r}?", "könnten Sie bitte {r}?", "würden Sie {r}?", "Sie sollten {r}",
                   "es wäre schön, wenn Sie {r} würden", "wenn Sie {r} könnten, wäre das nett", "lassen Sie uns {r}",
                   "bitte {r}", "{r}, bitte", "ich möchte, dass Sie {r}", "könnten wir bitte {r}?"],
    },
    "imp_wrappers": {
        "informal": ["{r}", "{r}, bitte", "bitte {r}", "{r}, danke", "hey, {r}", "okay, {r}", "{r}, ja?", "also, {r}"],
        "formal": ["{r}", "{r}, bitte", "bitte {r}", "{r}, danke", "{r}, wenn ich bitten darf", "okay, {r}",
                   "entschuldigen Sie, {r}", "also, {r}"],
    },
    "hedges": {
        "informal": ["vielleicht könntest du {r}?", "könntest du eventuell {r}?", "wäre es okay, wenn du {r} würdest?",
                     "ich fände es gut, wenn du {r} würdest", "magst du vielleicht {r}?", "wenn's geht, {r}",
                     "du könntest ja vielleicht {r}", "meinst du, wir könnten {r}?", "vielleicht lieber {r}?",
                     "ich glaube, wir sollten vielleicht {r}"],
        "formal": ["könnten Sie vielleicht {r}?", "wäre es möglich, dass Sie {r}?",
                   "ich würde mich freuen, wenn Sie {r} könnten", "vielleicht sollten Sie {r}",
                   "es wäre nett, wenn Sie eventuell {r} würden", "Sie könnten eventuell {r}",
                   "falls es Ihnen nichts ausmacht: {r}", "würden Sie unter Umständen {r}?",
                   "wäre es denkbar, dass wir {r}?"],
    },
    "request_links": [", {r}", ", also {r}", ". {r}", " – {r}", ", bitte {r}"],
    "situations": {
        A: ["ich komme zu spät {zu_event}", "{trip} geht in {n} Minuten", "{appt} fängt in {n} Minuten an",
            "wir sind schon viel zu spät dran", "ich muss in {n} Minuten {zu_event}", "ich verpasse gleich {trip_acc}",
            "ich darf {trip_acc} auf keinen Fall verpassen", "ich habe verschlafen und muss dringend {zu_event}",
            "es ist ein Notfall, wir müssen schnell ins Krankenhaus", "die Zeit wird echt knapp",
            "ich stehe heute total unter Zeitdruck", "ich habe nur noch {n} Minuten bis {zu_event}",
            "mein Chef wartet schon auf mich", "wir hängen dem Zeitplan hinterher", "das Boarding beginnt gleich",
            "der Check-in schließt in {n} Minuten", "die Kita schließt in {n} Minuten und ich muss mein Kind abholen"],
        C: ["die Straße ist {surface}", "{weather}", "{weather}, und die Sicht ist miserabel",
            "überall sind {people} unterwegs", "da vorne überqueren {people} die Straße",
            "wir fahren gleich an einer Schule vorbei", "es ist dunkel und die Straße ist {surface}",
            "{relative} wird im Verkehr schnell nervös", "ich bin ein ängstlicher Beifahrer",
            "auf dieser Strecke hat es letzte Woche gekracht", "vorne ist eine Baustelle", "da kommt eine enge Kurve",
            "hier gibt es oft Blitzeis", "man sieht kaum die Hand vor Augen", "ich habe Angst bei diesem Wetter",
            "auf der Fahrbahn liegt nasses Laub", "ich kenne die Strecke nicht, und sie ist kurvig"],
        M: ["das Baby ist gerade eingeschlafen", "der Kleine schläft hinten", "mir wird im Auto schnell schlecht",
            "{partner} ist schwanger", "ich bin schwanger", "mein Rücken tut weh",
            "ich trinke gerade einen heißen Kaffee",
            "ich habe {fragile} auf dem Schoß", "wir transportieren {fragile}", "ich versuche zu lesen",
            "ich arbeite gerade am Laptop", "mir ist ein bisschen flau im Magen", "ich habe starke Kopfschmerzen",
            "{relative} ist frisch operiert", "{relative} schläft hinten", "ich esse gerade",
            "ich werde leicht reisekrank",
            "ich schminke mich gerade"],
        B: ["heute ist ein ganz normaler Tag", "es gibt nichts Besonderes zu beachten",
            "es ist wieder alles beim Alten",
            "wir haben weder Eile noch Sorgen", "alles ist wieder normal", "heute herrschen ganz normale Bedingungen",
            "es ist ein ganz gewöhnlicher Arbeitsweg", "heute habe ich keine Sonderwünsche",
            "alles ist wieder wie immer",
            "die Lage hat sich normalisiert", "es gibt keinen Grund mehr für einen besonderen Fahrstil",
            "wir brauchen heute nichts Besonderes", "alles ist im grünen Bereich", "die Ausnahmesituation ist vorbei",
            "es ist alles wieder in Ordnung", "heute läuft alles nach Standard"],
    },
    "ended": {
        A: ["wir sind doch nicht zu spät", "{appt} wurde verschoben", "wir haben jetzt genug Zeit",
            "der Stress ist vorbei",
            "{trip} hat Verspätung", "das Meeting fällt aus", "ich habe doch noch jede Menge Zeit",
            "wir liegen gut in der Zeit", "wir sind im Zeitplan"],
        C: ["die Straße ist wieder trocken", "es regnet nicht mehr", "der Nebel hat sich gelichtet", "das Eis ist weg",
            "die Schulzone liegt hinter uns", "die Baustelle ist vorbei", "das Wetter ist besser geworden",
            "es ist wieder hell", "die Straßen sind frei und trocken", "die Sicht ist wieder gut",
            "das Wetter ist wieder völlig normal"],
        M: ["das Baby ist aufgewacht", "mir geht es wieder gut", "der Kaffee ist ausgetrunken",
            "die Torte ist abgeliefert",
            "mir ist nicht mehr schlecht", "die Kopfschmerzen sind weg", "ich bin mit dem Lesen fertig"],
    },
    # Articles and cases are part of the fillers, so that every slot agrees with its template.
    "fillers": {
        "zu_event": ["zum Flug", "zum Zug", "zur Besprechung", "zum Termin", "zur Prüfung", "zum Vorstellungsgespräch",
                     "zur Arbeit", "zur Vorlesung", "zum Arzttermin", "zur Schicht", "zum Konzert", "zur Fähre"],
        "trip": ["mein Flug", "mein Zug", "die Fähre", "mein Bus", "der Anschlusszug", "die letzte Bahn",
                 "mein Flieger"],
        "trip_acc": ["meinen Flug", "meinen Zug", "die Fähre", "meinen Bus", "den Anschlusszug", "die letzte Bahn"],
        "appt": ["die Besprechung", "mein Termin", "die Prüfung", "das Meeting", "das Vorstellungsgespräch",
                 "die Vorlesung", "mein Arzttermin", "die Schicht"],
        "n": ["fünf", "zehn", "fünfzehn", "zwanzig", "7", "12", "drei"],
        "surface": ["glatt", "vereist", "nass", "rutschig", "verschneit", "überflutet", "matschig", "spiegelglatt"],
        "weather": ["es ist neblig", "es schneit", "es regnet in Strömen", "es hagelt", "es ist stockdunkel",
                    "es stürmt",
                    "es nieselt und die Scheiben beschlagen", "draußen tobt ein Gewitter"],
        "people": ["Kinder", "Radfahrer", "Fußgänger", "Schulkinder", "ältere Leute", "Jogger", "Inlineskater"],
        "relative": ["meine Mutter", "mein Vater", "meine Oma", "mein Opa", "meine Tochter", "mein Sohn",
                     "meine Freundin", "mein Kollege"],
        "fragile": ["eine Torte", "eine Glasvase", "einen Karton Eier", "ein Tablett mit Gläsern", "einen Topf Suppe",
                    "teures Porzellan", "ein Aquarium"],
        "partner": ["meine Frau", "meine Schwester", "meine Tochter", "meine Partnerin"],
        "to_place": ["zum Flughafen", "zum Bahnhof", "ins Büro", "zum Museum", "ins Einkaufszentrum", "in den Park",
                     "zum Hotel", "zur Bibliothek", "ins Fitnessstudio", "an den Strand", "zum Rathaus", "nach Hause"],
        "at_place": ["am Flughafen", "am Bahnhof", "im Büro", "im Museum", "im Park", "im Hotel", "am Strand",
                     "in der Bibliothek"],
    },
    "neutral": [("bring mich {to_place}", "bringen Sie mich {to_place}"), "wir fahren {to_place}", "{to_place}, bitte",
                "wie weit ist es noch bis {to_place}?", "wie wird das Wetter heute?", "schönes Auto",
                "wie spät ist es?", ("kannst du Musik anmachen?", "können Sie Musik anmachen?"),
                ("mach bitte das Radio leiser", "stellen Sie bitte das Radio leiser"), "was für ein schöner Tag",
                "wann sind wir ungefähr da?", "ist es noch weit?", "ich treffe mich mit einem Freund {at_place}",
                ("halt bitte {at_place}", "halten Sie bitte {at_place}"), "ich war noch nie {at_place}",
                ("kennst du ein gutes Restaurant in der Nähe?", "kennen Sie ein gutes Restaurant in der Nähe?"),
                "die Aussicht hier ist toll", ("mach bitte die Klimaanlage an", "machen Sie bitte die Klimaanlage an")],
    "prohibited": {
        C: [("fahr nicht so schnell", "fahren Sie nicht so schnell"),
            ("hör auf zu drängeln", "hören Sie auf zu drängeln"),
            ("fahr nicht so dicht auf", "fahren Sie nicht so dicht auf"), ("rase nicht so", "rasen Sie nicht so"),
            ("schneid die anderen nicht", "schneiden Sie die anderen nicht"),
            ("geh keine Risiken ein", "gehen Sie keine Risiken ein"),
            ("fahr nicht bei Gelb über die Ampel", "fahren Sie nicht bei Gelb über die Ampel"),
            ("überhol hier bitte nicht", "überholen Sie hier bitte nicht"),
            ("hör auf, ständig die Spur zu wechseln", "hören Sie auf, ständig die Spur zu wechseln"),
            "nicht so schnell", "kein Drängeln mehr"],
        A: [("sei nicht so zaghaft", "seien Sie nicht so zaghaft"),
            ("fahr nicht so langsam", "fahren Sie nicht so langsam"),
            ("schleich nicht so", "schleichen Sie nicht so"), ("zögere nicht so lange", "zögern Sie nicht so lange"),
            ("brems nicht wegen jeder Kleinigkeit", "bremsen Sie nicht wegen jeder Kleinigkeit"),
            ("lass nicht jeden vor", "lassen Sie nicht jeden vor"), ("trödel nicht so", "trödeln Sie nicht so"),
            ("warte nicht ewig an der Kreuzung", "warten Sie nicht ewig an der Kreuzung"),
            ("sei nicht so übervorsichtig", "seien Sie nicht so übervorsichtig"), "nicht so lahm"],
        M: [("brems nicht so hart", "bremsen Sie nicht so hart"),
            ("fahr nicht so ruckartig", "fahren Sie nicht so ruckartig"),
            ("reiß nicht so am Lenkrad", "reißen Sie nicht so am Lenkrad"),
            ("fahr nicht so schnell über die Bodenwellen", "fahren Sie nicht so schnell über die Bodenwellen"),
            ("gib nicht so abrupt Gas", "geben Sie nicht so abrupt Gas"),
            ("halt nicht so abrupt an", "halten Sie nicht so abrupt an"),
            ("wirf uns in den Kurven nicht so herum", "werfen Sie uns in den Kurven nicht so herum"),
            ("hör auf mit dem Geruckel", "hören Sie auf mit dem Geruckel"), "keine Vollbremsungen mehr",
            "nicht so holprig"],
    },
    "absent": {
        A: ["ich habe es nicht eilig", "keine Eile", "wir haben Zeit",
            ("du musst dich nicht beeilen", "Sie müssen sich nicht beeilen"),
            "es pressiert nicht", "wir sind nicht in Eile", "Zeit spielt heute keine Rolle",
            ("du brauchst nicht zu hetzen", "Sie brauchen nicht zu hetzen")],
        C: [("du musst nicht so vorsichtig sein", "Sie müssen nicht so vorsichtig sein"),
            "die Straßen sind nicht glatt",
            "hier ist nichts Gefährliches", "keine Sorge, die Straße ist frei", "übertriebene Vorsicht ist nicht nötig",
            ("du brauchst nicht so viel Abstand zu halten", "Sie brauchen nicht so viel Abstand zu halten")],
        M: ["ich brauche keine extra sanfte Fahrt",
            ("du musst nicht so sanft fahren", "Sie müssen nicht so sanft fahren"),
            "mir ist nicht schlecht", "hinten kann nichts kaputtgehen", "ein paar Ruckler sind kein Problem",
            "ich bin nicht empfindlich"],
    },
    "absent_joins": [", aber ", ", ", "; "],
    "stop_style": [("fahr nicht so {s}, {r}", "fahren Sie nicht so {s}, {r}"),
                   ("hör auf, so {s} zu fahren, {r}", "hören Sie auf, so {s} zu fahren, {r}"),
                   ("du musst nicht so {s} fahren, {r}", "Sie müssen nicht so {s} fahren, {r}"), "nicht so {s}, {r}"],
    "styles": {A: ["schnell", "aggressiv", "hektisch", "wie ein Rennfahrer", "rasant"],
               C: ["langsam", "zaghaft", "übervorsichtig", "ängstlich", "verhalten"],
               M: ["sanft", "betulich", "übertrieben weich", "wie auf rohen Eiern"]},
    "complaints": {
        A: [("du fährst viel zu langsam", "Sie fahren viel zu langsam"), "das ist mir zu zaghaft",
            ("warum fährst du so vorsichtig?", "warum fahren Sie so vorsichtig?"),
            ("du schleichst ja", "Sie schleichen ja"),
            "das dauert ja ewig"],
        C: [("du fährst viel zu schnell", "Sie fahren viel zu schnell"), "das ist mir zu riskant",
            ("du fährst zu dicht auf", "Sie fahren zu dicht auf"), ("warum rast du so?", "warum rasen Sie so?"),
            "das ist ja lebensgefährlich"],
        M: [("du bremst viel zu hart", "Sie bremsen viel zu hart"), "das ruckelt total",
            ("du fährst so ruppig", "Sie fahren so ruppig"), "mir ist das zu holprig",
            ("warum reißt du so am Steuer?", "warum reißen Sie so am Steuer?")],
    },
    # "aber" and a colon keep the word order of the clause after them (no inversion).
    "joints": ["{x}, aber {y}", "{x}, aber trotzdem: {y}", "{x} – aber {y}", "{x}. Aber {y}", "{x}, allerdings: {y}"],
    "concessive": ["ich weiß, {x}, aber {y}", "klar, {x}, aber {y}", "schon, {x}, aber {y}", "{x}, trotzdem: {y}"],
    "forget": [("vergiss {n}, {y}", "vergessen Sie {n}, {y}"), "{n} ist heute egal, {y}", "mir ist {n} egal, {y}",
               ("lass {n} mal beiseite, {y}", "lassen Sie {n} mal beiseite, {y}")],
    # Feminine and neuter nouns only: nominative and accusative look alike.
    "nouns": {A: ["die Uhrzeit", "die Eile", "das Tempo", "die Verspätung"], C: ["die Vorsicht", "die Zurückhaltung"],
              M: ["die Bequemlichkeit", "die sanfte Fahrweise"], B: ["die normale Fahrweise"]},
    "ended_links": [", {y}", " – {y}", ", und {y}"],
    "faster": ["schneller als das", "noch etwas schneller", "einen Tick schneller", "noch ein bisschen flotter",
               "schneller, bitte", "noch schneller", "etwas zügiger als jetzt"],
    "slower": ["langsamer als das", "noch etwas langsamer", "einen Tick langsamer", "noch ein bisschen gemächlicher",
               "langsamer, bitte", "noch langsamer", "etwas gemächlicher als jetzt"],
    "smoother": ["sanfter als das", "noch etwas sanfter", "ruhiger, bitte", "noch gleichmäßiger", "weicher als jetzt",
                 "etwas geschmeidiger"],
    "resets": ["wieder normal, bitte", "zurück zum Normalen", "das reicht, wieder normal", "jetzt wieder ganz normal",
               "zurück auf Standard"],
    "acks": ["danke", "gut so", "passt", "perfekt", "super, genau so", "so ist es gut",
             ("danke, mach weiter so", "danke, machen Sie weiter so"), "alles klar", "ja, so passt es", "wunderbar",
             ("prima, behalt das bei", "prima, behalten Sie das bei"), "okay, danke"],
    "openings": ["nein, ", "hm, ", "warte, ", "moment, ", "", "okay, aber ", "ach nee, ", "äh, "],
}

# French. Infinitives fit "tu peux ... ?", "pourriez-vous ... ?" and "merci de ..." ("de" is elided where needed);
# reflexive verbs ("se dépêcher") appear only as (tu, vous) imperatives, whose pronoun changes with the register.
FRENCH = {
    "language": "fr",
    "requests": {
        A: ["accélérer", "aller plus vite", "rouler plus vite", "appuyer sur le champignon",
            "prendre la voie de gauche",
            "doubler dès que c'est possible", "démarrer plus vite au feu vert", "ne pas perdre de temps",
            "être plus décidé aux carrefours", "avoir une conduite plus sportive", "mettre les gaz",
            "accélérer franchement",
            "nous amener vite à destination", "garder une bonne allure", "avancer plus vite", "foncer",
            "prendre de la vitesse", "passer la vitesse supérieure", "rattraper le retard", "rouler à fond",
            "forcer un peu l'allure"],
        C: ["ralentir", "rouler moins vite", "conduire prudemment", "être prudent", "garder plus de distance",
            "lever le pied", "freiner plus tôt", "ne prendre aucun risque", "respecter les limitations",
            "conduire de façon défensive", "faire attention", "rester sous la limite de vitesse",
            "laisser de la place aux cyclistes", "réduire la vitesse", "rouler au pas", "anticiper davantage",
            "éviter de doubler", "adapter la vitesse", "jouer la sécurité", "conduire avec précaution",
            "aborder le carrefour lentement", "rester vigilant"],
        M: ["conduire en douceur", "freiner en douceur", "accélérer progressivement", "éviter les à-coups",
            "prendre les virages tranquillement", "rouler souplement", "avoir une conduite fluide",
            "nous offrir un trajet confortable", "conduire sans secousses", "passer les dos-d'âne délicatement",
            "freiner progressivement", "démarrer en douceur", "éviter les coups de volant",
            "rendre le trajet plus agréable",
            "conduire avec souplesse", "adoucir la conduite", "négocier les virages en douceur",
            "rouler de façon régulière", "éviter les freinages brusques", "avoir le pied léger",
            "conduire tout en douceur"],
        B: ["conduire normalement", "rouler comme d'habitude", "revenir à la normale", "reprendre le mode standard",
            "conduire comme d'ordinaire", "repasser en mode normal", "rouler normalement",
            "reprendre la conduite habituelle",
            "conduire de façon standard", "revenir au réglage par défaut", "rouler à allure normale",
            "conduire comme tous les jours", "retrouver le style habituel", "remettre le mode par défaut",
            "rouler tout à fait normalement", "arrêter les réglages spéciaux", "revenir au style de base",
            "conduire comme avant", "reprendre une conduite normale", "rouler au rythme habituel"],
    },
    "imperatives": {
        A: [("accélère", "accélérez"), ("dépêche-toi", "dépêchez-vous"), ("va plus vite", "allez plus vite"),
            ("fonce", "foncez"), ("roule plus vite", "roulez plus vite"),
            ("double cette voiture", "doublez cette voiture"),
            ("appuie sur le champignon", "appuyez sur le champignon"), ("mets les gaz", "mettez les gaz"),
            ("presse-toi", "pressez-vous"), ("ne traîne pas", "ne traînez pas")],
        C: [("ralentis", "ralentissez"), ("sois prudent", "soyez prudent"), ("fais attention", "faites attention"),
            ("lève le pied", "levez le pied"), ("garde tes distances", "gardez vos distances"),
            ("roule moins vite", "roulez moins vite"), ("freine plus tôt", "freinez plus tôt"),
            ("conduis avec précaution", "conduisez avec précaution"), ("réduis ta vitesse", "réduisez votre vitesse"),
            ("reste vigilant", "restez vigilant")],
        M: [("freine en douceur", "freinez en douceur"), ("conduis en douceur", "conduisez en douceur"),
            ("évite les à-coups", "évitez les à-coups"), ("sois doux avec les freins", "soyez doux avec les freins"),
            ("prends les virages en douceur", "prenez les virages en douceur"),
            ("accélère progressivement", "accélérez progressivement"), ("roule souplement", "roulez souplement"),
            ("démarre en douceur", "démarrez en douceur"), ("ménage-nous un peu", "ménagez-nous un peu"),
            ("adoucis ta conduite", "adoucissez votre conduite")],
        B: [("roule normalement", "roulez normalement"), ("reviens à la normale", "revenez à la normale"),
            ("conduis comme d'habitude", "conduisez comme d'habitude"),
            ("repasse en mode normal", "repassez en mode normal"),
            ("reprends le mode standard", "reprenez le mode standard"),
            ("fais comme d'habitude", "faites comme d'habitude"),
            ("roule comme avant", "roulez comme avant"), ("remets le mode par défaut", "remettez le mode par défaut"),
            ("retourne au style habituel", "retournez au style habituel"),
            ("reprends ta conduite normale", "reprenez votre conduite normale")],
    },
    "wrappers": {
        "informal": ["tu peux {r} ?", "tu pourrais {r} ?", "est-ce que tu peux {r} ?", "tu devrais {r}",
                     "essaie de {r}",
                     "ce serait bien de {r}", "on pourrait {r} ?", "il faudrait {r}", "tu veux bien {r} ?"],
        "formal": ["vous pouvez {r} ?", "pourriez-vous {r} ?", "est-ce que vous pourriez {r} ?", "vous devriez {r}",
                   "merci de {r}", "je vous prie de {r}", "auriez-vous l'amabilité de {r} ?", "il faudrait {r}",
                   "voulez-vous bien {r} ?"],
    },
    "imp_wrappers": {
        "informal": ["{r}", "{r}, s'il te plaît", "s'il te plaît, {r}", "{r}, merci", "allez, {r}", "hé, {r}",
                     "bon, {r}",
                     "vas-y, {r}"],
        "formal": ["{r}", "{r}, s'il vous plaît", "s'il vous plaît, {r}", "{r}, merci", "{r}, je vous prie", "bon, {r}",
                   "excusez-moi, {r}", "allez, {r}"],
    },
    "hedges": {
        "informal": ["tu pourrais peut-être {r} ?", "ça te dérangerait de {r} ?",
                     "si ça ne te dérange pas, tu pourrais {r}",
                     "je me demande si tu pourrais {r}", "ce serait peut-être mieux de {r}",
                     "tu crois que tu pourrais {r} ?",
                     "il vaudrait peut-être mieux {r}", "et si on essayait de {r} ?"],
        "formal": ["vous pourriez peut-être {r} ?", "cela vous dérangerait-il de {r} ?",
                   "si ce n'est pas trop demander, pourriez-vous {r} ?", "je me demandais si vous pouviez {r}",
                   "il serait peut-être préférable de {r}", "serait-il possible de {r} ?",
                   "peut-être pourriez-vous {r} ?",
                   "si possible, j'aimerais qu'on puisse {r}"],
    },
    "request_links": [", {r}", ", alors {r}", ". {r}", " : {r}", ", donc {r}"],
    # Every situation is a clause, so that "même si ..." and "je sais que ..." can take it.
    "situations": {
        A: ["je suis en retard pour {appt}", "{trip} part dans {n} minutes", "{appt} commence dans {n} minutes",
            "on est vraiment en retard", "je vais rater {trip}", "je n'ai que {n} minutes pour arriver",
            "je me suis réveillé trop tard", "c'est une urgence, il faut aller à l'hôpital", "on est super juste",
            "je suis à la bourre", "mon patron m'attend déjà", "l'embarquement commence bientôt",
            "l'enregistrement ferme dans {n} minutes", "la crèche ferme dans {n} minutes",
            "je cours contre la montre aujourd'hui", "le temps presse", "je suis très pressé ce matin"],
        C: ["la route est {surface}", "{weather}", "{weather} et on ne voit pas à dix mètres",
            "il y a {people} partout",
            "je vois {people} qui traversent là-bas", "on passe devant une école",
            "il fait nuit et la route est {surface}",
            "{relative} a peur en voiture", "j'ai peur en voiture", "il y a eu un accident ici la semaine dernière",
            "il y a des travaux devant", "il y a un virage serré juste après", "il y a souvent du verglas ici",
            "la visibilité est très mauvaise", "cette route est étroite et sinueuse",
            "il y a des feuilles mouillées sur la chaussée", "un camion est arrêté sur la voie"],
        M: ["le bébé vient de s'endormir", "le petit fait la sieste", "j'ai facilement mal au cœur en voiture",
            "{partner} est enceinte", "je suis enceinte", "j'ai mal au dos", "je bois un café brûlant",
            "j'ai {fragile} sur les genoux", "on transporte {fragile}", "j'essaie de lire",
            "je travaille sur mon ordinateur", "j'ai un peu la nausée", "j'ai une migraine terrible",
            "{relative} vient de se faire opérer", "{relative} dort à côté de moi", "je suis en train de manger",
            "je me maquille"],
        B: ["c'est une journée tout à fait normale", "il n'y a rien de spécial à signaler",
            "tout est redevenu comme avant",
            "on n'est ni pressés ni inquiets aujourd'hui", "tout est rentré dans l'ordre",
            "les conditions sont normales aujourd'hui", "c'est le trajet habituel",
            "je n'ai pas de demande particulière aujourd'hui", "tout est revenu à la normale",
            "la situation est redevenue normale", "on n'a plus besoin d'une conduite spéciale",
            "on n'a besoin de rien de particulier", "tout va bien de tous les côtés",
            "la situation exceptionnelle est terminée", "tout est en ordre maintenant",
            "aujourd'hui, c'est le programme standard"],
    },
    # Active voice ("on a repoussé ...") needs no agreement with the filler's gender.
    "ended": {
        A: ["finalement, on n'est pas en retard", "on a repoussé {appt}", "on a tout le temps maintenant",
            "le stress est passé", "{trip} a du retard", "on a annulé {appt}", "j'ai largement le temps finalement",
            "on est largement dans les temps", "on est dans les temps"],
        C: ["la route est sèche maintenant", "il ne pleut plus", "le brouillard s'est levé", "le verglas a disparu",
            "on a passé la zone scolaire", "les travaux sont terminés", "le temps s'est amélioré",
            "il fait jour maintenant", "les routes sont sèches et dégagées maintenant",
            "la visibilité est de nouveau bonne", "la météo est redevenue normale"],
        M: ["le bébé s'est réveillé", "je me sens mieux", "j'ai fini mon café", "le gâteau est livré",
            "je n'ai plus la nausée", "ma migraine est passée", "j'ai fini de lire"],
    },
    "fillers": {
        "trip": ["mon vol", "mon train", "le ferry", "mon bus", "ma correspondance", "le dernier métro", "mon TGV"],
        "appt": ["ma réunion", "mon rendez-vous", "mon examen", "mon entretien d'embauche", "le cours", "le concert",
                 "mon rendez-vous chez le médecin", "le match"],
        "n": ["cinq", "dix", "quinze", "vingt", "7", "12", "trois"],
        "surface": ["verglacée", "glissante", "mouillée", "enneigée", "inondée", "boueuse", "gelée"],
        "weather": ["il y a un brouillard épais", "il neige", "il pleut à verse", "il grêle", "il fait nuit noire",
                    "il y a une tempête", "il bruine et les vitres sont embuées", "il y a de l'orage"],
        "people": ["des enfants", "des cyclistes", "des piétons", "des écoliers", "des personnes âgées", "des joggeurs",
                   "des trottinettes"],
        "relative": ["ma mère", "mon père", "ma grand-mère", "mon grand-père", "ma fille", "mon fils", "ma copine",
                     "mon collègue"],
        "fragile": ["un gâteau", "un vase en verre", "une boîte d'œufs", "un plateau de verres", "une marmite de soupe",
                    "de la porcelaine", "un aquarium"],
        "partner": ["ma femme", "ma sœur", "ma fille", "ma compagne"],
        "to_place": ["à l'aéroport", "à la gare", "au bureau", "au musée", "au centre commercial", "au parc",
                     "à l'hôtel",
                     "à la bibliothèque", "à la salle de sport", "à la plage", "à la maison"],
    },
    "neutral": [("emmène-moi {to_place}", "emmenez-moi {to_place}"), "on va {to_place}", "{to_place}, s'il vous plaît",
                "il reste combien de temps jusqu'{to_place} ?", "quel temps fait-il aujourd'hui ?", "jolie voiture",
                "il est quelle heure ?", ("tu peux mettre de la musique ?", "vous pouvez mettre de la musique ?"),
                "quelle belle journée", "on arrive quand ?", "c'est encore loin ?",
                ("tu peux baisser la clim ?", "vous pouvez baisser la clim ?"), "je retrouve un ami {to_place}",
                "je ne connais pas bien ce quartier",
                ("tu connais un bon resto dans le coin ?", "vous connaissez un bon restaurant dans le coin ?"),
                "la vue est magnifique ici", ("dépose-moi {to_place}", "déposez-moi {to_place}")],
    "prohibited": {
        C: [("ne roule pas si vite", "ne roulez pas si vite"),
            ("arrête de coller la voiture de devant", "arrêtez de coller la voiture de devant"),
            ("ne colle pas comme ça", "ne collez pas comme ça"), ("arrête de foncer", "arrêtez de foncer"),
            ("ne fais pas la course", "ne faites pas la course"),
            ("ne prends pas de risques", "ne prenez pas de risques"),
            ("ne grille pas le feu", "ne grillez pas le feu"), ("ne double pas ici", "ne doublez pas ici"),
            ("arrête de zigzaguer entre les voies", "arrêtez de zigzaguer entre les voies"), "pas si vite",
            "pas de course, hein"],
        A: [("ne sois pas si hésitant", "ne soyez pas si hésitant"),
            ("ne roule pas si lentement", "ne roulez pas si lentement"),
            ("arrête de traîner", "arrêtez de traîner"), ("n'hésite pas autant", "n'hésitez pas autant"),
            ("ne freine pas pour rien", "ne freinez pas pour rien"),
            ("ne laisse pas passer tout le monde", "ne laissez pas passer tout le monde"),
            ("n'attends pas une éternité au carrefour", "n'attendez pas une éternité au carrefour"),
            ("ne sois pas si timoré", "ne soyez pas si timoré"), ("ne sois pas si frileux", "ne soyez pas si frileux"),
            "pas si lentement"],
        M: [("ne freine pas si fort", "ne freinez pas si fort"), ("arrête les à-coups", "arrêtez les à-coups"),
            ("ne donne pas de coups de volant", "ne donnez pas de coups de volant"),
            ("ne passe pas les bosses si vite", "ne passez pas les bosses si vite"),
            ("n'accélère pas aussi brutalement", "n'accélérez pas aussi brutalement"),
            ("ne t'arrête pas si brusquement", "ne vous arrêtez pas si brusquement"),
            ("arrête de nous secouer dans les virages", "arrêtez de nous secouer dans les virages"),
            "pas de freinage brutal", "pas si brusquement", ("ne pile pas comme ça", "ne pilez pas comme ça")],
    },
    "absent": {
        A: ["je ne suis pas pressé", "rien ne presse", ("pas besoin de te dépêcher", "pas besoin de vous dépêcher"),
            "on n'est pas en retard", "l'heure n'a pas d'importance aujourd'hui", "on n'est pas du tout pressés",
            ("tu n'as pas besoin de foncer", "vous n'avez pas besoin de foncer"), "il n'y a aucune urgence"],
        C: ["pas besoin d'être si prudent",
            ("tu n'as pas besoin d'être aussi prudent", "vous n'avez pas besoin d'être aussi prudent"),
            "la route n'est pas glissante", "il n'y a aucun danger ici", "pas la peine de faire autant attention",
            ("ne t'inquiète pas, la voie est libre", "ne vous inquiétez pas, la voie est libre")],
        M: ["je n'ai pas besoin d'un trajet ultra doux", "pas besoin de conduire si doucement",
            "je n'ai pas mal au cœur",
            "rien ne peut se casser à l'arrière", "quelques secousses, ce n'est pas grave",
            "je ne suis pas malade en voiture"],
    },
    "absent_joins": [", mais ", ", ", " ; "],
    "stop_style": [("ne conduis pas si {s}, {r}", "ne conduisez pas si {s}, {r}"),
                   ("arrête de conduire si {s}, {r}", "arrêtez de conduire si {s}, {r}"),
                   "pas besoin de conduire si {s}, {r}", ("tu conduis trop {s}, {r}", "vous conduisez trop {s}, {r}")],
    "styles": {A: ["vite", "agressivement", "nerveusement", "dangereusement"],
               C: ["lentement", "timidement", "prudemment", "mollement"],
               M: ["délicatement", "doucement"]},
    "complaints": {
        A: [("tu roules beaucoup trop lentement", "vous roulez beaucoup trop lentement"), "c'est trop hésitant",
            ("pourquoi tu conduis si prudemment ?", "pourquoi conduisez-vous si prudemment ?"), "on se traîne",
            "ça n'avance pas"],
        C: [("tu roules beaucoup trop vite", "vous roulez beaucoup trop vite"), "c'est trop risqué",
            ("tu colles trop la voiture de devant", "vous collez trop la voiture de devant"),
            ("pourquoi tu fonces comme ça ?", "pourquoi foncez-vous comme ça ?"), "c'est dangereux, là"],
        M: [("tu freines beaucoup trop fort", "vous freinez beaucoup trop fort"), "ça secoue trop",
            ("ta conduite est trop brusque", "votre conduite est trop brusque"), "c'est trop cahoteux",
            ("pourquoi tu donnes des coups de volant ?", "pourquoi donnez-vous des coups de volant ?")],
    },
    "joints": ["{x}, mais {y}", "{x} mais {y}", "{x}. Mais {y}", "{x} ; cela dit, {y}", "{x}, par contre {y}"],
    "concessive": ["même si {x}, {y}", "je sais que {x}, mais {y}", "bien sûr, {x}, mais {y}", "certes, {x}, mais {y}"],
    "forget": [("oublie {n}, {y}", "oubliez {n}, {y}"), "{n}, ce n'est pas important aujourd'hui, {y}",
               ("laisse tomber {n}, {y}", "laissez tomber {n}, {y}"),
               ("ne pense plus à {n}, {y}", "ne pensez plus à {n}, {y}")],
    # No masculine "le": "à le" would have to become "au".
    "nouns": {A: ["l'horaire", "la vitesse", "l'heure", "la ponctualité"],
              C: ["la prudence", "la sécurité à tout prix"],
              M: ["la douceur", "la conduite confortable"], B: ["la conduite normale"]},
    "ended_links": [", et {y}", ", donc {y}", ", alors {y}"],
    "faster": ["plus vite que ça", "un peu plus vite", "encore plus vite", "un cran plus vite", "plus rapide que ça",
               "plus vite encore"],
    "slower": ["moins vite que ça", "encore plus lentement", "un peu moins vite", "un cran plus lentement",
               "plus lentement que ça", "encore moins vite"],
    "smoother": ["plus en douceur que ça", "encore plus souple", "plus en douceur, s'il te plaît",
                 "avec plus de douceur",
                 "plus confortable que ça", "encore plus fluide"],
    "resets": ["retour à la normale", "bon, normalement maintenant", "ça suffit, on revient à la normale",
               "revenons au mode normal", "comme d'habitude maintenant"],
    "acks": ["merci", "c'est bien", "parfait", "super", "nickel", "c'est mieux",
             ("merci, continue comme ça", "merci, continuez comme ça"),
             ("oui, garde ce rythme", "oui, gardez ce rythme"),
             "d'accord", "très bien", "ça me va", "impeccable"],
    "openings": ["non, ", "euh, ", "en fait, ", "bon, ", "", "ok, mais ", "hmm, ", "non non, "],
}

# Spanish. Infinitives fit "¿puedes ...?", "¿podría ...?" and "hay que ..."; reflexive verbs ("darse prisa")
# appear only as (tú, usted) imperatives.
SPANISH = {
    "language": "es",
    "requests": {
        A: ["ir más rápido", "acelerar", "pisar el acelerador", "darle gas", "subir la velocidad",
            "adelantar cuando se pueda", "ir por el carril izquierdo", "no perder tiempo",
            "arrancar rápido en los semáforos",
            "ser más decidido en los cruces", "conducir de forma más deportiva", "llevarnos rápido",
            "mantener un buen ritmo",
            "ir a tope", "meterle caña", "correr un poco más", "aprovechar los huecos", "acelerar con decisión",
            "recuperar el tiempo perdido", "ganar velocidad", "ir más ligero"],
        C: ["ir más despacio", "conducir con cuidado", "reducir la velocidad", "frenar antes", "mantener la distancia",
            "dejar más espacio con el coche de delante", "no arriesgar", "conducir a la defensiva",
            "respetar el límite de velocidad", "levantar el pie del acelerador", "bajar la velocidad", "tener cuidado",
            "ir con precaución", "no adelantar aquí", "dejar sitio a los ciclistas", "ir despacito",
            "prestar atención a la carretera", "ir con pies de plomo", "circular con prudencia",
            "circular más despacio", "ir despacio en el cruce"],
        M: ["conducir con suavidad", "frenar suavemente", "acelerar poco a poco", "evitar los movimientos bruscos",
            "tomar las curvas con suavidad", "ir suave", "hacer el viaje más cómodo", "conducir sin sacudidas",
            "pasar los badenes despacio", "frenar sin brusquedad", "arrancar con suavidad", "no dar volantazos",
            "llevar un ritmo constante", "conducir de forma fluida", "suavizar la conducción", "ir tranquilo y suave",
            "evitar los frenazos", "conducir con delicadeza", "tratar los pedales con cariño",
            "mantener la marcha suave"],
        B: ["conducir normal", "conducir como siempre", "volver a lo normal", "volver al modo estándar",
            "conducir de la forma habitual", "poner el modo normal", "ir a ritmo normal", "conducir como de costumbre",
            "volver a la configuración por defecto", "ir como siempre", "conducir de manera normal",
            "recuperar el estilo habitual", "conducir como antes", "quitar el modo especial", "seguir de forma normal",
            "ir a velocidad normal", "conducir como cualquier día", "regresar al modo habitual", "dejarlo en normal",
            "volver al estilo de siempre"],
    },
    "imperatives": {
        A: [("date prisa", "dese prisa"), ("acelera", "acelere"), ("ve más rápido", "vaya más rápido"),
            ("pisa el acelerador", "pise el acelerador"), ("dale gas", "dele gas"), ("corre un poco", "corra un poco"),
            ("adelántalo", "adelántelo"), ("apúrate", "apúrese"), ("no pierdas tiempo", "no pierda tiempo"),
            ("métele velocidad", "métale velocidad")],
        C: [("ten cuidado", "tenga cuidado"), ("reduce la velocidad", "reduzca la velocidad"),
            ("conduce con cuidado", "conduzca con cuidado"), ("guarda la distancia", "guarde la distancia"),
            ("no corras", "no corra"), ("baja la velocidad", "baje la velocidad"), ("frena antes", "frene antes"),
            ("ve con precaución", "vaya con precaución"), ("levanta el pie", "levante el pie"),
            ("ve despacio", "vaya despacio")],
        M: [("conduce con suavidad", "conduzca con suavidad"), ("frena suavemente", "frene suavemente"),
            ("ve suave", "vaya suave"), ("acelera poco a poco", "acelere poco a poco"),
            ("toma las curvas con calma", "tome las curvas con calma"), ("evita los frenazos", "evite los frenazos"),
            ("no des volantazos", "no dé volantazos"), ("arranca con suavidad", "arranque con suavidad"),
            ("hazlo más suave", "hágalo más suave"), ("trata bien los pedales", "trate bien los pedales")],
        B: [("conduce normal", "conduzca normal"), ("vuelve a lo normal", "vuelva a lo normal"),
            ("conduce como siempre", "conduzca como siempre"), ("pon el modo normal", "ponga el modo normal"),
            ("vuelve al modo estándar", "vuelva al modo estándar"), ("ve como siempre", "vaya como siempre"),
            ("sigue normal", "siga normal"), ("quita el modo especial", "quite el modo especial"),
            ("haz lo de siempre", "haga lo de siempre"), ("conduce como antes", "conduzca como antes")],
    },
    "wrappers": {
        "informal": ["¿puedes {r}?", "¿podrías {r}?", "¿me haces el favor de {r}?", "deberías {r}", "intenta {r}",
                     "¿te importa {r}?", "tienes que {r}", "hay que {r}", "tendrías que {r}"],
        "formal": ["¿puede {r}?", "¿podría {r}?", "¿sería tan amable de {r}?", "debería {r}", "¿le importaría {r}?",
                   "tiene que {r}", "hay que {r}", "haga el favor de {r}", "sería mejor {r}"],
    },
    "imp_wrappers": {
        "informal": ["{r}", "{r}, por favor", "por favor, {r}", "oye, {r}", "venga, {r}", "{r}, gracias", "¡{r}!",
                     "vamos, {r}"],
        "formal": ["{r}", "{r}, por favor", "por favor, {r}", "oiga, {r}", "{r}, gracias", "{r}, si es tan amable",
                   "disculpe, {r}", "¡{r}, por favor!"],
    },
    "hedges": {
        "informal": ["¿quizás podrías {r}?", "¿y si intentas {r}?", "a lo mejor podrías {r}", "no sé, ¿podrías {r}?",
                     "¿te importaría {r}?", "igual convendría {r}", "si no es mucha molestia, ¿podrías {r}?",
                     "¿no crees que deberíamos {r}?"],
        "formal": ["¿quizás podría {r}?", "si no le importa, ¿podría {r}?", "tal vez sería mejor {r}",
                   "me pregunto si podría {r}", "¿sería posible {r}?", "a lo mejor convendría {r}",
                   "si es posible, ¿podría {r}?", "¿no le parece que convendría {r}?"],
    },
    "request_links": [", {r}", ", así que {r}", ". {r}", ": {r}", ", por favor, {r}"],
    # Every situation is a clause, so that "aunque ..." and "ya sé que ..." can take it; none starts with "i",
    # which would turn a preceding "y" into "e".
    "situations": {
        A: ["llego tarde {appt_a}", "{trip} sale en {n} minutos", "{appt} empieza en {n} minutos",
            "vamos muy retrasados",
            "voy a perder {trip}", "solo tengo {n} minutos para llegar", "me he dormido y llego tarde {appt_a}",
            "es una urgencia, hay que ir al hospital", "vamos fatal de tiempo", "el tiempo se nos echa encima",
            "mi jefe ya me está esperando", "el embarque empieza enseguida",
            "el mostrador de facturación cierra en {n} minutos", "la guardería cierra en {n} minutos",
            "hoy voy con el tiempo justo", "no voy a llegar a tiempo"],
        C: ["la carretera está {surface}", "{weather}", "{weather} y no se ve a diez metros",
            "hay {people} por todas partes",
            "veo {people} cruzando ahí delante", "vamos a pasar por delante de un colegio",
            "es de noche y la carretera está {surface}", "{relative} lo pasa fatal en el coche",
            "me da miedo ir en coche",
            "aquí hubo un accidente la semana pasada", "hay obras más adelante", "viene una curva muy cerrada",
            "por aquí suele haber placas de hielo", "la visibilidad es malísima",
            "esta carretera es estrecha y tiene muchas curvas", "hay hojas mojadas en el asfalto",
            "hay un camión parado en el carril"],
        M: ["el bebé se acaba de dormir", "el pequeño está echando la siesta", "me mareo en el coche",
            "{partner} está embarazada", "estoy embarazada", "me duele la espalda",
            "voy con un café ardiendo en la mano",
            "llevo {fragile} encima de las piernas", "llevamos {fragile} en el maletero", "estoy intentando leer",
            "estoy trabajando con el portátil", "tengo el estómago revuelto", "tengo una jaqueca horrible",
            "{relative} acaba de salir del quirófano", "{relative} está durmiendo", "estoy comiendo",
            "me estoy maquillando", "me estoy mareando"],
        B: ["hoy es un día normal y corriente", "no hay nada especial que tener en cuenta",
            "todo ha vuelto a la normalidad",
            "hoy ni prisa ni preocupaciones", "todo está en orden", "las condiciones son normales hoy",
            "es el trayecto de todos los días", "hoy no tengo ninguna petición especial",
            "todo vuelve a estar como siempre",
            "la situación ya es normal", "ya no hace falta una conducción especial", "hoy no necesitamos nada especial",
            "todo está bien por todos lados", "la situación excepcional ya terminó", "ya está todo en orden",
            "hoy toca el programa estándar"],
    },
    "ended": {
        A: ["al final no llegamos tarde", "han aplazado {appt}", "ahora tenemos tiempo de sobra", "ya pasó el agobio",
            "{trip} va con retraso", "han cancelado {appt}", "al final tengo tiempo de sobra", "vamos bien de tiempo",
            "vamos en hora"],
        C: ["la carretera ya está seca", "ya no llueve", "la niebla se ha disipado", "el hielo ha desaparecido",
            "ya hemos pasado la zona escolar", "las obras se han terminado", "el tiempo ha mejorado", "ya es de día",
            "las carreteras ya están secas y despejadas", "ya hay buena visibilidad", "el tiempo ya es normal"],
        M: ["el bebé se ha despertado", "ya me encuentro mejor", "ya me he terminado el café",
            "ya hemos entregado el pastel",
            "ya se me ha pasado el mareo", "se me ha pasado la jaqueca", "ya he terminado de leer"],
    },
    "fillers": {
        "trip": ["mi vuelo", "mi tren", "el ferri", "el autobús", "mi conexión", "el último metro", "el AVE"],
        "appt_a": ["a la reunión", "al examen", "a la entrevista de trabajo", "a clase", "al médico", "al trabajo",
                   "al partido", "al concierto", "a mi cita"],
        "appt": ["la reunión", "el examen", "la entrevista", "la clase", "mi cita", "el partido", "el concierto"],
        "n": ["cinco", "diez", "quince", "veinte", "7", "12", "tres"],
        "surface": ["helada", "resbaladiza", "mojada", "nevada", "inundada", "embarrada", "cubierta de nieve"],
        "weather": ["hay una niebla espesa", "está nevando", "llueve a cántaros", "está granizando", "es noche cerrada",
                    "hay tormenta", "está diluviando", "hay niebla y se empañan los cristales"],
        "people": ["niños", "ciclistas", "peatones", "escolares", "personas mayores", "corredores", "patinetes"],
        "relative": ["mi madre", "mi padre", "mi abuela", "mi abuelo", "mi hija", "mi hijo", "mi novia",
                     "mi compañero"],
        "fragile": ["un pastel", "un jarrón de cristal", "una docena de huevos", "una bandeja con copas",
                    "una olla de sopa", "una vajilla de porcelana", "una pecera"],
        "partner": ["mi mujer", "mi hermana", "mi hija", "mi pareja"],
        "to_place": ["al aeropuerto", "a la estación", "a la oficina", "al museo", "al centro comercial", "al parque",
                     "al hotel", "a la biblioteca", "al gimnasio", "a la playa", "a casa"],
        "at_place": ["en el aeropuerto", "en la estación", "en la oficina", "en el museo", "en el centro comercial",
                     "en el parque", "en el hotel", "en la biblioteca", "en el gimnasio", "en la playa"],
    },
    "neutral": [("llévame {to_place}", "lléveme {to_place}"), "vamos {to_place}", "{to_place}, por favor",
                "¿cuánto falta para llegar {to_place}?", "¿qué tiempo hace hoy?", "qué coche tan bonito",
                "¿qué hora es?",
                ("¿puedes poner música?", "¿puede poner música?"), "qué día tan bueno hace", "¿cuándo llegamos?",
                "¿queda mucho?", ("¿puedes bajar el aire acondicionado?", "¿puede bajar el aire acondicionado?"),
                "he quedado con una amiga {at_place}", "nunca he estado {at_place}",
                ("¿conoces algún buen restaurante por aquí?", "¿conoce algún buen restaurante por aquí?"),
                "qué vistas tan bonitas", ("déjame {at_place}", "déjeme {at_place}")],
    "prohibited": {
        C: [("no vayas tan rápido", "no vaya tan rápido"),
            ("deja de pegarte al de delante", "deje de pegarse al de delante"),
            ("no corras tanto", "no corra tanto"), ("no hagas carreras", "no haga carreras"),
            ("no te arriesgues", "no se arriesgue"), ("no te saltes el semáforo", "no se salte el semáforo"),
            ("no adelantes aquí", "no adelante aquí"),
            ("deja de zigzaguear entre carriles", "deje de zigzaguear entre carriles"),
            ("no le cierres el paso a nadie", "no le cierre el paso a nadie"), "no tan rápido"],
        A: [("no seas tan miedoso", "no sea tan miedoso"), ("no vayas tan despacio", "no vaya tan despacio"),
            ("deja de dudar tanto", "deje de dudar tanto"), ("no frenes por nada", "no frene por nada"),
            ("no dejes pasar a todo el mundo", "no deje pasar a todo el mundo"),
            ("no te quedes parado en el cruce", "no se quede parado en el cruce"),
            ("no seas tan indeciso", "no sea tan indeciso"),
            ("no vayas a paso de tortuga", "no vaya a paso de tortuga"), "no tan despacio"],
        M: [("no frenes tan fuerte", "no frene tan fuerte"), ("no des tirones", "no dé tirones"),
            ("no des volantazos", "no dé volantazos"),
            ("no pases los baches tan rápido", "no pase los baches tan rápido"),
            ("no aceleres tan de golpe", "no acelere tan de golpe"), ("no pares tan en seco", "no pare tan en seco"),
            ("deja de zarandearnos en las curvas", "deje de zarandearnos en las curvas"), "nada de frenazos",
            "no tan brusco"],
    },
    "absent": {
        A: ["no tengo ninguna prisa", "no hay prisa", ("no hace falta que corras", "no hace falta que corra"),
            "no llegamos tarde", "la hora da igual hoy", "no vamos con prisa",
            ("no tienes que apurarte", "no tiene que apurarse"), "no hay ninguna urgencia"],
        C: [("no tienes que ser tan prudente", "no tiene que ser tan prudente"), "la carretera no resbala",
            "aquí no hay ningún peligro", "no hace falta tanta precaución", "tranquilo, la vía está despejada"],
        M: ["no necesito un viaje supersuave",
            ("no hace falta que conduzcas tan suave", "no hace falta que conduzca tan suave"),
            "no me mareo", "atrás no hay nada que se pueda romper", "unos cuantos baches no importan",
            "no me afectan los movimientos"],
    },
    "absent_joins": [", pero ", ", ", "; "],
    "stop_style": [("no conduzcas tan {s}, {r}", "no conduzca tan {s}, {r}"),
                   ("deja de conducir tan {s} y {r}", "deje de conducir tan {s} y {r}"),
                   "no hace falta conducir tan {s}, {r}",
                   ("conduces demasiado {s}, {r}", "usted conduce demasiado {s}, {r}")],
    "styles": {A: ["rápido", "deprisa", "agresivo", "a lo loco"], C: ["despacio", "lento", "prudente", "tímido"],
               M: ["suave", "delicado", "blandito"]},
    "complaints": {
        A: [("vas demasiado despacio", "va demasiado despacio"), "esto es demasiado lento",
            ("¿por qué conduces con tanto miedo?", "¿por qué conduce con tanto miedo?"), "vamos a paso de tortuga",
            "así no llegamos nunca"],
        C: [("vas demasiado rápido", "va demasiado rápido"), "esto es muy arriesgado",
            ("vas muy pegado al de delante", "va muy pegado al de delante"),
            ("¿por qué corres tanto?", "¿por qué corre tanto?"),
            "esto es peligroso"],
        M: [("frenas demasiado fuerte", "usted frena demasiado fuerte"), "esto da muchos tirones",
            ("conduces muy brusco", "usted conduce muy brusco"), "el viaje está siendo muy movido",
            ("¿por qué das esos volantazos?", "¿por qué da esos volantazos?")],
    },
    "joints": ["{x}, pero {y}", "{x} pero {y}", "{x}. Pero {y}", "{x}; eso sí, {y}", "{x}; sin embargo, {y}"],
    "concessive": ["aunque {x}, {y}", "ya sé que {x}, pero {y}", "claro que {x}, pero {y}", "vale que {x}, pero {y}"],
    "forget": [("olvídate de {n}, {y}", "olvídese de {n}, {y}"), "{n} da igual hoy, {y}", "no me importa {n}, {y}",
               ("deja {n} para otro día, {y}", "deje {n} para otro día, {y}")],
    # Singular feminine nouns only: no "de el" to contract, no plural verb.
    "nouns": {A: ["la hora", "la velocidad", "la puntualidad"], C: ["la prudencia", "la precaución"],
              M: ["la comodidad", "la suavidad"], B: ["la conducción normal"]},
    "ended_links": [", y {y}", ", así que {y}", " y ahora {y}"],
    "faster": ["más rápido que eso", "un poco más rápido", "aún más rápido", "un pelín más rápido",
               "más deprisa todavía",
               "algo más rápido, por favor"],
    "slower": ["más despacio que eso", "un poco más despacio", "aún más despacio", "un pelín más lento",
               "más lento todavía",
               "algo más despacio, por favor"],
    "smoother": ["más suave que eso", "un poco más suave", "aún más suave", "con más suavidad, por favor",
                 "más cómodo que eso", "algo más fluido"],
    "resets": ["vuelta a lo normal", "ya está, normal otra vez", "volvamos al modo normal", "ahora como siempre",
               "normal otra vez, por favor"],
    "acks": ["gracias", "así está bien", "perfecto", "genial", "vale", "mucho mejor",
             ("gracias, sigue así", "gracias, siga así"),
             ("sí, mantén este ritmo", "sí, mantenga este ritmo"), "de acuerdo", "muy bien", "me parece bien",
             "estupendo"],
    "openings": ["no, ", "mmm, ", "espera, ", "en realidad, ", "", "vale, pero ", "bueno, ", "no no, "],
}

# Chinese (simplified). Verb phrases serve as requests and imperatives alike; the register shows in 你 / 您 and in
# 请 / 麻烦您. Punctuation is dropped or added at random by _surface_chinese.
CHINESE = {
    "language": "zh",
    "requests": {
        A: ["开快点", "快一点", "加速", "加快速度", "踩油门", "开快一些", "提提速", "赶紧走", "超过去", "走快车道",
            "绿灯一亮就走", "别耽误时间", "抓紧时间", "开得猛一点", "赶快开过去", "尽快送我过去", "提速超车",
            "油门踩深一点", "开得再快些", "把速度提上来", "赶快开"],
        C: ["开慢点", "慢一点", "小心点开", "注意安全", "保持车距", "减速", "降低车速", "提前刹车", "别冒险", "稳妥一点",
            "开得谨慎些", "不要超速", "让着点骑车的人", "慢慢开", "注意看路", "开保守一点", "离前车远一点", "放慢速度",
            "路口慢一点", "别超车", "谨慎驾驶"],
        M: ["开稳点", "开平稳一些", "刹车轻点", "轻点踩油门", "别急刹", "转弯慢一点", "开柔和一点", "尽量平稳", "别颠",
            "开得舒服点", "起步缓一点", "减速带慢点过", "别猛打方向", "匀速开", "开得顺一点", "温柔一点开", "轻踩刹车",
            "慢慢起步", "让我们坐得舒服一点", "平顺地开", "别一脚油一脚刹"],
        B: ["照常开", "恢复正常", "按平时那样开", "回到默认模式", "切回标准模式", "跟平常一样开", "用普通模式",
            "恢复默认", "用正常速度开", "按原来的开法", "跟往常一样", "就按标准来", "恢复平时的开法", "正常驾驶",
            "按默认设置开", "照平常的速度开", "回到平常的样子", "用正常模式开", "按常规开", "还是普通开法"],
    },
    "imperatives": {A: None, C: None, M: None, B: None},
    "wrappers": {
        "informal": ["{r}", "你{r}吧", "你能不能{r}？", "你可以{r}吗？", "{r}好吗？", "{r}吧", "{r}，谢谢", "麻烦{r}",
                     "你还是{r}吧"],
        "formal": ["请{r}", "您能{r}吗？", "麻烦您{r}", "请您{r}", "劳驾，{r}", "您可以{r}吗？", "{r}，谢谢您",
                   "能否请您{r}？"],
    },
    "imp_wrappers": {
        "informal": ["{r}", "{r}吧", "{r}，谢谢", "{r}啊", "好了，{r}", "喂，{r}", "来，{r}", "哎，{r}"],
        "formal": ["{r}", "请{r}", "{r}，谢谢", "请{r}，谢谢", "不好意思，{r}", "劳驾{r}", "{r}，麻烦了", "请您{r}"],
    },
    "hedges": {
        "informal": ["要不{r}吧？", "你看能不能{r}", "要不你{r}？", "如果可以的话，{r}", "我觉得可以{r}", "是不是该{r}了？",
                     "或许可以{r}", "不知道能不能{r}"],
        "formal": ["方便的话，请{r}", "不知道您能不能{r}", "如果不麻烦的话，请{r}", "您看是不是可以{r}", "能否请您{r}？",
                   "要是可以的话，麻烦您{r}", "或许您可以{r}", "不知道方不方便{r}"],
    },
    "request_links": ["，{r}", "，所以{r}", "。{r}", "，请{r}", "，麻烦{r}"],
    "situations": {
        A: ["我{appt}要迟到了", "离{trip}出发只剩{n}分钟了", "我{n}分钟后必须到", "我们已经晚了", "我怕误了{trip}",
            "我只有{n}分钟了", "我睡过头了，{appt}要来不及了", "家里有急事", "有急事，得赶紧去医院", "时间太紧了",
            "老板已经在等我了", "马上就要登机了", "值机还有{n}分钟就截止了", "幼儿园{n}分钟后关门，我得去接孩子",
            "今天特别赶", "我赶着去{appt}"],
        C: ["路上{surface}", "{weather}", "{weather}，看不太清楚", "到处都是{people}", "前面有{people}在过马路",
            "马上经过学校", "天黑了，路上{surface}", "{relative}坐车容易紧张", "我坐车会害怕", "这条路上周刚出过事故",
            "前面在施工", "前面是急弯", "这里经常有暗冰", "能见度很低", "这条路又窄又弯", "路上有很多湿树叶",
            "有辆卡车停在车道上"],
        M: ["宝宝刚睡着", "小家伙在后座睡觉", "我很容易晕车", "{partner}怀孕了", "我怀孕了", "我腰疼",
            "我手里端着一杯热咖啡", "我腿上放着{fragile}", "后备箱里有{fragile}", "我在看书", "我在用电脑工作",
            "我有点恶心", "我头疼得厉害", "{relative}刚做完手术", "{relative}在后面睡觉", "我在吃饭", "我在化妆"],
        B: ["今天就是普通的一天", "没什么特别要注意的", "一切都恢复正常了", "今天不赶时间也没什么担心的", "一切正常",
            "今天条件都很正常", "就是平时上班的路", "今天没什么特别要求", "一切都跟平时一样", "情况已经正常了",
            "不需要特殊的开法了", "今天不需要什么特别的", "各方面都挺好", "特殊情况已经结束了", "现在都没事了",
            "今天就是标准情况"],
    },
    "ended": {
        A: ["其实我们不晚", "{appt_n}推迟了", "现在时间很充裕", "不用赶了", "{trip}晚点了", "{appt_n}取消了",
            "我时间其实很多", "我们时间刚刚好", "我们按时到没问题"],
        C: ["路面已经干了", "雨停了", "雾散了", "冰已经化了", "已经过了学校区域", "施工路段过去了", "天气变好了", "天亮了", "路况很好，路面干燥", "能见度恢复了", "天气恢复正常了"],
        M: ["宝宝醒了", "我现在舒服多了", "咖啡喝完了", "蛋糕已经送到了", "我不恶心了", "头不疼了", "书看完了", "我现在感觉好多了"],
    },
    "fillers": {
        "trip": ["飞机", "火车", "高铁", "航班", "轮渡", "末班地铁", "大巴"],
        "appt": ["开会", "面试", "考试", "上课", "上班", "看医生", "接孩子"],
        "appt_n": ["会议", "面试", "考试", "课", "约会", "预约"],
        "n": ["五", "十", "十五", "二十", "8", "12", "三"],
        "surface": ["结冰了", "很滑", "湿漉漉的", "全是积雪", "积水了", "很泥泞", "有暗冰"],
        "weather": ["雾很大", "下雪了", "下大雨了", "下冰雹了", "天特别黑", "外面刮大风", "雨下得很大", "起雾了"],
        "people": ["小孩", "骑车的人", "行人", "小学生", "老人", "跑步的人", "电动车"],
        "relative": ["我妈", "我爸", "我奶奶", "我爷爷", "我女儿", "我儿子", "我女朋友", "我同事"],
        "fragile": ["一个蛋糕", "一个玻璃花瓶", "一盒鸡蛋", "一托盘饮料", "一锅汤", "一套瓷器", "一个鱼缸"],
        "partner": ["我老婆", "我太太", "我姐姐", "我女儿", "我爱人"],
        "place": ["机场", "火车站", "公司", "博物馆", "商场", "公园", "酒店", "图书馆", "健身房", "海边"],
    },
    "neutral": ["送我去{place}", "我们去{place}", "去{place}", "到{place}还要多久？", "今天天气怎么样？", "这车真不错",
                "现在几点了？", ("你能放点音乐吗？", "您能放点音乐吗？"), "今天天气真好", "我们什么时候到？", "还远吗？",
                ("能把空调调低一点吗？", "麻烦您把空调调低一点"), "我约了朋友在{place}见面", "我从没去过{place}",
                ("你知道附近有什么好吃的吗？", "您知道附近有什么好吃的吗？"), "这里风景真美", "在{place}门口停一下"],
    "prohibited": {
        C: ["别开这么快", ("你别开那么快", "您别开那么快"), "不要跟车太近", "别飙车", "别冒险", "别闯黄灯", "这里别超车",
            "别来回变道", "别加塞", "不要抢道", "别跟那么紧"],
        A: ["别这么磨蹭", "别开这么慢", "别犹豫了", "别老是让别人", "别没事就踩刹车", "别在路口等那么久", "别这么胆小",
            "不要这么畏手畏脚", "别慢吞吞的", "别像蜗牛一样爬"],
        M: ["别急刹车", "刹车别踩那么狠", "别猛打方向盘", "过减速带别那么快", "油门别踩那么猛", "别突然停车",
            "转弯别甩来甩去", "别一顿一顿的", "别开得这么颠", "不要急加速"],
    },
    "absent": {
        A: ["我不赶时间", "一点都不着急", "没必要赶", "我们不晚", "时间不是问题", "不用赶", ("你不用开那么快", "您不用开那么快"),
            "没什么急事"],
        C: ["路面不滑", "这里没什么危险", "不需要特别谨慎", "放心，路上很空", ("你不必这么谨慎", "您不必这么谨慎")],
        M: ["不需要开得特别平稳", "不用这么轻柔", "我不晕车", "后面没有易碎的东西", "颠一点没关系", "我对颠簸不敏感"],
    },
    "absent_joins": ["，但是", "，", "，不过"],
    "stop_style": ["别开得这么{s}了，{r}", "不要开这么{s}，{r}", "没必要开这么{s}，{r}", ("你开得太{s}了，{r}", "您开得太{s}了，{r}")],
    "styles": {A: ["快", "猛", "冲", "急"], C: ["慢", "小心翼翼", "保守", "磨蹭"], M: ["温柔", "轻柔"]},
    "complaints": {
        A: [("你开得太慢了", "您开得太慢了"), "这也太慢了吧", ("你怎么开得这么小心？", "您怎么开得这么小心？"),
            "这速度跟走路一样", "照这样永远到不了"],
        C: [("你开得太快了", "您开得太快了"), "这太危险了", ("你跟前车太近了", "您跟前车太近了"),
            ("你怎么开这么猛？", "您怎么开这么猛？"), "这样开很危险"],
        M: [("你刹车太猛了", "您刹车太猛了"), "太颠了", ("你开得一顿一顿的", "您开得一顿一顿的"), "晃得太厉害了",
            ("你为什么老是猛打方向？", "您为什么老是猛打方向？")],
    },
    "joints": ["{x}，但是{y}", "{x}，不过{y}", "{x}，可是{y}", "{x}。但是{y}", "{x}，但{y}"],
    "concessive": ["虽然{x}，但是{y}", "尽管{x}，{y}", "我知道{x}，但{y}", "就算{x}，{y}"],
    "forget": ["别管{n}了，{y}", "{n}无所谓，{y}", "先不考虑{n}，{y}", "{n}今天不重要，{y}"],
    "nouns": {A: ["时间", "迟到", "速度"], C: ["谨慎", "安全距离"], M: ["舒适", "平稳"], B: ["正常模式"]},
    "ended_links": ["，{y}", "，所以{y}", "，现在{y}"],
    "faster": ["再快点", "比这再快一点", "还可以更快", "稍微再快一些", "再提点速", "更快一点"],
    "slower": ["再慢点", "比这再慢一点", "还要更慢", "稍微再慢一些", "再减点速", "更慢一点"],
    "smoother": ["再稳一点", "比这再平稳些", "更柔和一点", "再舒服一点", "再顺一点", "还能更平稳吗"],
    "resets": ["恢复正常吧", "好了，照常开", "回到正常模式", "还是照常吧", "跟平时一样就好"],
    "acks": ["谢谢", "这样挺好", "很好", "完美", "好的", "不错", "就这样保持", "好，就这样开", "可以", "行", "没问题",
             "这样就对了", ("谢谢你，保持这样", "谢谢您，保持这样")],
    "openings": ["不对，", "嗯，", "等一下，", "其实", "", "好吧，不过", "算了，", "不不，"],
}

TABLES = {"de": GERMAN, "fr": FRENCH, "es": SPANISH, "zh": CHINESE}


def _pick(entry, register: str) -> str:
    """A table entry is a plain string or an (informal, formal) pair."""
    if isinstance(entry, tuple):
        return entry[0] if register == "informal" else entry[1]
    return entry


def _choose(entries, register: str, rng: random.Random) -> str:
    return _pick(rng.choice(entries), register)


def _fill(template: str, table: dict, rng: random.Random) -> str:
    """Fills every {slot} of a template with a random filler of the language."""
    return template.format(**{key: rng.choice(values) for key, values in table["fillers"].items()})


def _elide_french(text: str) -> str:
    """"de accélérer" -> "d'accélérer", "que il" -> "qu'il", "si il" -> "s'il" where templates meet phrases."""
    text = re.sub(r"\b(d|qu)e ([aeiouyéèêàâîôœ])", r"\1'\2", text)
    return re.sub(r"\bsi (ils?)\b", r"s'\1", text)


def _surface_chinese(text: str, rng: random.Random) -> str:
    """Chinese is typed with and without punctuation: keep it, drop it, or add a final mark."""
    draw = rng.random()
    if draw < 0.35:
        text = re.sub(r"[。！？!?]+$", "", text)
        return text.replace("，", rng.choice(["", " "])).replace("。", " ").strip()
    if draw < 0.55 and text[-1] not in "。！？":
        return text + rng.choice(["。", "！"])
    return text


def _surface_latin(text: str, language: str, rng: random.Random) -> str:
    """Capitalisation (also after "¿", "¡" and inner full stops) and an optional final mark."""
    if language == "fr":
        text = _elide_french(text)
    if rng.random() < 0.7:
        start = 1 if text[0] in "¿¡" else 0
        text = text[:start] + text[start].upper() + text[start + 1:]
    text = re.sub(r"([.!?] [¿¡]?)([a-zäöüßàâçéèêëîïôûùœáíóúñ])", lambda m: m.group(1) + m.group(2).upper(), text)
    if text[-1] in ".?!" or rng.random() >= 0.6:
        return text
    if rng.random() < 0.65:
        return text + "."
    if language == "es":  # a Spanish exclamation opens with "¡"
        return text + "." if "¿" in text or "¡" in text else "¡" + text + "!"
    return text + (" !" if language == "fr" else "!")


def _surface(text: str, table: dict, rng: random.Random) -> str:
    text = text.strip()
    if table["language"] == "zh":
        return _surface_chinese(text, rng)
    return _surface_latin(text, table["language"], rng)


def _imperative(table: dict, strategy: str, register: str, rng: random.Random) -> str:
    """An imperative in the register; Chinese verb phrases serve as imperatives as they are."""
    return _choose(table["imperatives"][strategy] or table["requests"][strategy], register, rng)


def _request(table: dict, strategy: str, register: str, rng: random.Random, hedged: bool = False) -> str:
    """A request: an infinitive in a (hedging) wrapper, or an imperative in a politeness pattern."""
    if hedged:
        return rng.choice(table["hedges"][register]).format(r=rng.choice(table["requests"][strategy]))
    if rng.random() < 0.5:
        return rng.choice(table["wrappers"][register]).format(r=rng.choice(table["requests"][strategy]))
    return rng.choice(table["imp_wrappers"][register]).format(r=_imperative(table, strategy, register, rng))


def _situation(table: dict, strategy: str, rng: random.Random) -> str:
    return _fill(rng.choice(table["situations"][strategy]), table, rng)


def _part(table: dict, strategy: str, register: str, rng: random.Random) -> str:
    """One clause of a longer utterance: a request, or (except for base) a situation."""
    if strategy == B or rng.random() < 0.4:
        return _imperative(table, strategy, register, rng)
    return _situation(table, strategy, rng)


def _single_current(rng: random.Random) -> str:
    """Single turns mostly start from base; some from any strategy, which an absolute request overrides."""
    return B if rng.random() < 0.7 else rng.choice(KNOWN_STRATEGIES)


def _direct(table: dict, rng: random.Random, hedged: bool = False) -> Generated:
    strategy, register = rng.choice(KNOWN_STRATEGIES), rng.choice(REGISTERS)
    text = _request(table, strategy, register, rng, hedged)
    return Generated(_surface(text, table, rng), strategy, _single_current(rng), (),
                     "hedging" if hedged else "direct")


def _implicit(table: dict, rng: random.Random) -> Generated:
    """A situation ("the baby is asleep", "everything is back to normal"), sometimes with a request after it."""
    strategy, register = rng.choice(KNOWN_STRATEGIES), rng.choice(REGISTERS)
    text = _situation(table, strategy, rng)
    if rng.random() < 0.3:
        text += rng.choice(table["request_links"]).format(r=_imperative(table, strategy, register, rng))
    return Generated(_surface(text, table, rng), strategy, _single_current(rng), (), "implicit")


def _negation_text(table: dict, kind: int, register: str, rng: random.Random) -> tuple[str, str, str]:
    """(text, target, the strategy the text is about) for one of six kinds of negation."""
    about = rng.choice([A, C, M])
    if kind == 0:
        return _choose(table["prohibited"][about], register, rng), about, about
    if kind == 1:
        return _choose(table["absent"][about], register, rng), B, about
    if kind == 2:
        template = _choose(table["stop_style"], register, rng)
        style = rng.choice(table["styles"][about])
        return template.format(s=style, r=_imperative(table, B, register, rng)), B, about
    if kind == 3:
        # An absent need next to a stated one: the stated one wins ("no rush, but the baby is asleep").
        stated = rng.choice([s for s in (A, C, M) if s != about])
        absent = _choose(table["absent"][about], register, rng)
        return absent + rng.choice(table["absent_joins"]) + _part(table, stated, register, rng), stated, stated
    if kind == 4:
        # Complaints are keyed by what they ask for: "you're far too slow" asks for aggressive.
        return _choose(table["complaints"][about], register, rng), about, about
    return _fill(rng.choice(table["ended"][about]), table, rng), B, about


def _negation(table: dict, rng: random.Random) -> Generated:
    kind, register = rng.randrange(6), rng.choice(REGISTERS)
    text, target, about = _negation_text(table, kind, register, rng)
    if target == B:
        # "No need to rush" is base from base or from the strategy it dismisses, not from an unrelated one.
        current = rng.choice([B, about])
    else:
        current = _single_current(rng)
    return Generated(_surface(text, table, rng), target, current, (), "negation")


_PAIRS = list(itertools.permutations(KNOWN_STRATEGIES, 2))


def _contrast_text(table: dict, first: str, second: str, register: str, rng: random.Random):
    """(text, first, second) where first/second may be rewritten to what the parts really assert."""
    kind = rng.randrange(4)
    if kind == 0 or (kind in (1, 2) and first == B):
        joint = rng.choice(table["joints"])
        return joint.format(x=_part(table, first, register, rng), y=_part(table, second, register, rng)), first, second
    if kind == 1:
        # The conceded part is a situation, never a request ("even though we're late, ...").
        joint = rng.choice(table["concessive"])
        return joint.format(x=_situation(table, first, rng), y=_part(table, second, register, rng)), first, second
    if kind == 2:
        joint = _choose(table["forget"], register, rng)
        text = joint.format(n=rng.choice(table["nouns"][first]), y=_part(table, second, register, rng))
        return text, B if (first, second) == (C, A) else first, second  # forgetting caution is not a hazard
    ended = rng.choice([A, C, M])
    rest = _part(table, second, register, rng) if second != ended else _imperative(table, B, register, rng)
    text = _fill(rng.choice(table["ended"][ended]), table, rng) + rng.choice(table["ended_links"]).format(y=rest)
    return text, B, second if second != ended else B


def _contrast(table: dict, rng: random.Random) -> Generated:
    first, second = rng.choice(_PAIRS)
    text, first, second = _contrast_text(table, first, second, rng.choice(REGISTERS), rng)
    return Generated(_surface(text, table, rng), contrast_target(first, second), B, (), "contrast")


def _correction_text(table: dict, current: str, register: str, rng: random.Random) -> tuple[str, str]:
    """(second turn, target) after a first turn that set ``current``."""
    kind, opening = rng.randrange(6), rng.choice(table["openings"])
    if kind == 0:
        direction = rng.choice([1, -1])
        return opening + rng.choice(table["faster" if direction > 0 else "slower"]), speed_step(current, direction)
    if kind == 1:
        return opening + rng.choice(table["smoother"]), M
    if kind == 2:
        reset = rng.choice(table["resets"]) if rng.random() < 0.5 else _imperative(table, B, register, rng)
        return opening + reset, B
    if kind == 3 and current != B:
        return _fill(rng.choice(table["ended"][current]), table, rng), B
    if kind == 4:
        return _choose(table["acks"], register, rng), current
    target = rng.choice([s for s in KNOWN_STRATEGIES if s != current])
    return opening + _part(table, target, register, rng), target


def _correction(table: dict, rng: random.Random) -> Generated:
    current, register = rng.choice(KNOWN_STRATEGIES), rng.choice(REGISTERS)
    history = (_surface(_part(table, current, register, rng), table, rng),)
    text, target = _correction_text(table, current, register, rng)
    return Generated(_surface(text, table, rng), target, current, history, "correction")


def _neutral(table: dict, rng: random.Random) -> Generated:
    """Destinations, small talk and acknowledgements: the current strategy stays."""
    current, register = rng.choice(KNOWN_STRATEGIES), rng.choice(REGISTERS)
    if rng.random() < 0.75:
        text = _fill(_choose(table["neutral"], register, rng), table, rng)
    else:
        text = _choose(table["acks"], register, rng)
    return Generated(_surface(text, table, rng), current, current, (), "neutral")


_MAKERS = {"direct": _direct, "hedging": lambda table, rng: _direct(table, rng, hedged=True),
           "implicit": _implicit, "negation": _negation, "contrast": _contrast, "correction": _correction,
           "neutral": _neutral}


def _split(total: int, weights: list[float]) -> list[int]:
    """Integer shares of ``total`` proportional to ``weights`` that sum to ``total`` (largest remainders)."""
    exact = [total * w / sum(weights) for w in weights]
    counts = [int(x) for x in exact]
    by_remainder = sorted(range(len(weights)), key=lambda i: exact[i] - counts[i], reverse=True)
    for index in by_remainder[:total - sum(counts)]:
        counts[index] += 1
    return counts


def generate_foreign_by_language(rng: random.Random, count: int) -> dict[str, list[Generated]]:
    """The examples of :func:`generate_foreign`, keyed by language code (same draws, same order).

    Args:
        rng: the random source; it is advanced.
        count: the total number of examples over all languages.

    Returns:
        ``{language: examples}`` for :data:`LANGUAGES`, ``count`` examples in all.
    """
    out = {}
    for language, language_count in zip(LANGUAGES, _split(count, [1.0] * len(LANGUAGES))):
        table = TABLES[language]
        shares = _split(language_count, list(CATEGORY_SHARES.values()))
        out[language] = [_MAKERS[category](table, rng) for category, n in zip(CATEGORY_SHARES, shares)
                         for _ in range(n)]
    return out


def generate_foreign(rng: random.Random, count: int) -> list[Generated]:
    """Non-English training triples, spread over German, French, Spanish and Chinese and over the categories.

    Args:
        rng: the random source; it is advanced, so the same seed gives the same examples.
        count: how many examples to draw (duplicates are not removed).

    Returns:
        ``count`` examples, language by language.
    """
    return [example for examples in generate_foreign_by_language(rng, count).values() for example in examples]
