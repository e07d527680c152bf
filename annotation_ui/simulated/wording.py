"""How one simulated worker words things: a per-worker style and the phrase banks it draws from.

People describing the same landmark do not write the same sentence: each has
habits (``take a left`` or ``turn left``, ``metres`` or ``meters`` or ``m``, a
full stop or none, ``please``), a verbosity, and now and then a typo. A
:class:`WorkerStyle` is those habits, drawn once from the worker's seed; a
text's own random draws (which variant this time) come from the text's rng.

Every bank lists its variants from the most to the least common. A worker's
weights are that popularity (Zipf-like, ``1 / rank``) times a personal
preference drawn from a gamma distribution, so each worker has favourites,
and the rare variants turn up rarely, the way rare words do in real text:
the vocabulary keeps growing, ever slower, with the amount of text (Heaps' law).

Typos come only from :data:`TYPOS`, misspellings the offline spell corrector
(``pipeline._spell.SymSpellCorrector``) turns back into the word, and never hit
the words that say which way to go, so the qualification's checks still see them.
"""

from __future__ import annotations

import hashlib
import random
import re
from dataclasses import dataclass, field

#: Misspellings people make that the offline corrector fixes (tests check each one round-trips).
TYPOS = {
    "building": ("bulding", "buiding", "buliding"), "intersection": ("intersecton", "intersetion"),
    "restaurant": ("restaurent", "resturant"), "crossing": ("crosing",),
    "meters": ("meteres",), "opposite": ("oposite", "opposit"), "beautiful": ("beatiful",),
    "entrance": ("entrence",), "junction": ("juncton",), "apartment": ("appartment",),
    "church": ("chruch",), "about": ("abuot",), "around": ("arround",),
    "corner": ("coner",), "between": ("betwen",), "destination": ("destinaton",),
    "office": ("ofice",), "should": ("shoud",),
    "street": ("stret",), "traffic": ("trafic",), "through": ("throught",),
}

#: The phrase banks, most common variant first. ``{}`` fields are filled by the caller.
BANKS: dict[str, tuple[str, ...]] = {
    # sides and places
    "left": ("on your left", "on the left", "to your left", "on the left side", "on the left-hand side",
             "at your left", "left side", "on your left hand", "to the left of you", "on the left of the street",
             "on the left-hand pavement", "over on the left", "to the left", "along the left side",
             "by your left shoulder", "off to the left"),
    "right": ("on your right", "on the right", "to your right", "on the right side", "on the right-hand side",
              "at your right", "right side", "on your right hand", "to the right of you",
              "on the right of the street", "on the right-hand pavement", "over on the right", "to the right",
              "along the right side", "by your right shoulder", "off to the right"),
    "ahead": ("ahead", "straight ahead", "in front of you", "up ahead", "right in front of you", "just ahead",
              "directly ahead", "dead ahead"),
    "behind": ("behind you", "just behind you", "at your back", "back behind you"),
    # verbs of walking on, with a word the qualification reads as a direction
    "go": ("go straight", "walk straight", "continue straight", "keep going straight", "walk straight ahead",
           "go straight ahead", "head straight", "carry on straight", "keep straight", "proceed straight",
           "move forward", "go forward", "walk ahead", "follow the road", "keep walking straight",
           "stay on this road and go straight", "make your way straight", "press on straight", "keep on straight",
           "walk straight on", "go straight on", "march straight ahead", "stroll straight ahead",
           "continue straight on", "advance straight", "keep heading straight", "go along straight",
           "just go straight", "walk forward", "keep moving forward", "travel straight"),
    "go_short": ("go", "walk", "continue", "keep going", "head on", "carry on walking", "walk on", "go on",
                 "keep walking", "proceed", "move on", "stroll", "press on", "keep on walking", "make your way",
                 "travel", "advance", "wander on", "amble on", "push on"),
    "turn": ("turn {side}", "take a {side}", "take the {side}", "make a {side}", "go {side}", "turn to the {side}",
             "hang a {side}", "take {side}", "swing {side}", "head {side}", "make a {side} turn",
             "take a {side} turn", "do a {side}", "go to the {side}", "turn towards the {side}", "turn off {side}",
             "swing round to the {side}", "make the {side} turn", "take the {side} turn", "head off {side}",
             "turn {side} here", "go round to the {side}"),
    "bear": ("bear {side}", "keep {side}", "turn slightly {side}", "veer {side}", "go slightly {side}",
             "fork {side}", "stay {side}", "drift {side}", "curve {side}", "keep to the {side}", "edge {side}",
             "follow the bend {side}", "slant {side}"),
    "sharp": ("turn sharp {side}", "make a sharp {side}", "take a hard {side}", "turn sharply {side}",
              "take a sharp {side} turn", "do a sharp {side}"),
    "then": ("then", "and then", "and", "after that", "and after that", "next", "then just", "afterwards",
             "and next", "followed by", "and finally", "then simply", "shortly after"),
    "crossing": ("intersection", "crossing", "junction", "crossroads", "corner", "cross street", "street corner",
                 "traffic junction", "road junction", "crosswalk", "cross-street", "side road", "turning"),
    "crossings": ("intersections", "crossings", "junctions", "crossroads", "corners", "cross streets", "blocks",
                  "side streets", "road junctions", "crosswalks", "turnings", "side roads", "street corners"),
    "about": ("about", "around", "roughly", "approximately", "some", "almost", "nearly", "maybe", "like",
              "close to", "more or less", "approx.", "something like", "near enough", "just about", "about maybe",
              "a good", "an estimated", "at least"),
    "few_m": ("a few metres", "a few steps", "a short bit", "a couple of steps", "a little", "a tiny bit",
              "only a few steps"),
    "until": ("until you reach", "until you see", "till you reach", "till you see", "until you get to",
              "up to", "as far as", "until you come to", "until you arrive at", "till you come across",
              "until you spot", "until you notice", "up until", "until you hit", "all the way to",
              "until you find", "until you meet"),
    # landmark sentences
    "frame": ("{np} {pos}", "{np} {pos}", "{np} {pos}", "there is {np} {pos}", "you will see {np} {pos}",
              "{np} is {pos}", "look for {np} {pos}", "you can see {np} {pos}", "you should see {np} {pos}",
              "there's {np} {pos}",
              "{pos} there is {np}", "notice {np} {pos}", "stop near {np} {pos}", "you'll find {np} {pos}",
              "spot {np} {pos}", "you pass {np} {pos}", "{pos} you can spot {np}"),
    "goal": ("your destination is {np} {pos}", "the destination is {np} {pos}", "you have arrived at {np} {pos}",
             "stop at {np} {pos}, your destination", "the goal is {np} {pos}", "you reach {np} {pos}",
             "finish at {np} {pos}", "your goal is {np} {pos}", "this is the end, {np} {pos}",
             "destination: {np} {pos}", "you are done at {np} {pos}", "end at {np} {pos}"),
    "next_to": ("next to {np}", "beside {np}", "near {np}", "close to {np}", "by {np}", "with {np} nearby",
                "just past {np}", "right by {np}", "alongside {np}", "not far from {np}", "a few steps from {np}",
                "adjacent to {np}", "neighbouring {np}", "sharing the block with {np}", "a little before {np}",
                "just after {np}", "close by {np}", "together with {np}", "around the corner from {np}"),
    "opposite": ("opposite {np}", "across from {np}", "facing {np}", "across the street from {np}",
                 "on the other side from {np}", "facing across from {np}", "over the road from {np}",
                 "just across from {np}", "on the opposite side from {np}", "straight across from {np}"),
    "called": ("called {name}", "named {name}", "with the sign {name}", "called {name}", "with a sign saying {name}",
               "by the name {name}", "that says {name}", "labelled {name}"),
    "building": ("building", "building", "house", "block", "structure", "property", "edifice", "premises",
                 "complex", "facade", "frontage", "construction"),
    "tall": ("tall", "high", "big", "large", "towering", "massive", "huge", "imposing", "lofty", "soaring",
             "high-rise", "multi-storey", "skyscraping", "very tall", "giant"),
    "low": ("low", "small", "little", "short", "one-storey", "tiny", "squat", "single-storey", "low-rise",
            "modest", "flat", "stubby", "little low"),
    "trees": ("some trees", "a few trees", "a group of trees", "a row of trees", "several trees", "a line of trees",
              "a bunch of trees", "green trees", "a cluster of trees", "lots of trees", "leafy trees",
              "a patch of greenery"),
    "corner": ("the intersection", "the corner", "the crossing", "a junction", "the crossroads",
               "the street corner", "the meeting of two roads"),
    "tee": ("a T-junction", "a T-shaped junction", "the end of the road", "a three-way junction",
            "the point where a side street joins", "a fork in the road"),
    "four_way": ("a four-way intersection", "a crossroads", "a big crossing", "a four-way crossing",
                 "a wide intersection", "a busy crossroads"),
    "main_road": ("the main road", "a big road", "a busy road", "the wide street", "a large avenue",
                  "the main street", "a broad road", "a major road"),
    "side_road": ("a small street", "a side street", "a quiet street", "a narrow road", "a little lane",
                  "a residential street", "a minor road"),
    "ped_road": ("a pedestrian street", "a walking street", "a car-free street", "the pedestrian zone",
                 "a promenade"),
    "please": ("please", "kindly", "just", "simply", "now please"),
    # the long tail: optional words a worker adds now and then, none of them a fact about the scene
    "opener": ("now", "from here", "okay", "so", "next", "from there", "then", "alright", "after this",
               "at this point", "once there", "from this spot", "from this point", "here", "ok so",
               "well", "good, now", "after that", "moving on", "continuing", "afterwards", "onwards",
               "from the landmark", "leaving it behind", "having passed it", "once you are there", "so now",
               "next up", "from that point"),
    "notable": ("noticeable", "distinctive", "big", "prominent", "easy-to-spot", "hard-to-miss", "striking",
                "eye-catching", "recognisable", "obvious", "conspicuous", "unmistakable", "memorable",
                "clearly visible", "well-lit", "attractive", "pretty", "lovely", "interesting", "unusual",
                "handsome", "charming", "impressive", "elegant", "neat", "quaint", "decent", "peculiar",
                "remarkable", "curious"),
    "tail_lm": ("you can't miss it", "hard to miss", "easy to spot", "it is easy to see", "a good reference point",
                "keep an eye out for it", "look out for it", "you will recognise it", "it stands out",
                "it's quite visible", "very visible", "you'll notice it", "it's right there", "just there",
                "right there", "it is obvious", "that's the spot", "it's clearly marked", "pretty visible",
                "quite noticeable", "worth remembering", "a useful marker", "remember this one",
                "easy to find", "it catches the eye", "the spot to remember", "visible from afar",
                "you should notice it", "can be seen easily", "that is the landmark"),
    "tail_dir": ("for a while", "for a bit", "a little further", "all the way", "the whole way", "without turning",
                 "staying on the same road", "on the same side", "carefully", "slowly", "steadily", "as before",
                 "along the pavement", "along the sidewalk", "on the footpath", "along the kerb", "along the curb",
                 "keeping to the side", "calmly", "at a normal pace", "for some time", "for a short while",
                 "a bit more", "some more", "for a few minutes", "for a minute or two", "until the next landmark"),
    "hedge": ("I think", "roughly", "more or less", "if I remember right", "I believe", "approximately",
              "give or take", "or so", "I guess", "if I'm not wrong", "probably", "maybe", "about",
              "I'd say", "as far as I can tell"),
}

#: Number words people spell out (the rest they write as digits).
NUMBER_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight", 9: "nine",
                10: "ten", 11: "eleven", 12: "twelve", 15: "fifteen", 20: "twenty", 30: "thirty", 40: "forty",
                50: "fifty", 100: "a hundred"}
ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth", "tenth")
_UNITS = ("metres", "meters", "m", "metres", "meters", "mtrs", "yards", "steps")


def worker_seed(crowd_seed: int, worker_id: str) -> int:
    """The describer seed of worker ``worker_id`` in the crowd of ``crowd_seed``: one style per worker."""
    return crowd_seed * 100_003 + int(hashlib.sha256(worker_id.encode()).hexdigest()[:8], 16)


def _zipf_weights(n: int, rng: random.Random, *, concentration: float) -> list[float]:
    """Popularity ``1 / rank`` times a personal gamma-distributed preference (mean 1)."""
    return [(1.0 / (k + 1) ** 0.7) * rng.gammavariate(concentration, 1.0 / concentration) for k in range(n)]


@dataclass
class WorkerStyle:
    """One simulated worker's writing habits, drawn once from the worker's seed (see the module docstring)."""

    seed: int
    verbosity: float  # scales how often optional details (sides, distances, a second object) are written
    unit: str  # what a metre is called
    spell_numbers: float  # how often a small number is written as a word
    capitalise: bool
    full_stop: bool
    polite: float  # how often "please" opens a direction
    typo_rate: float  # share of eligible words misspelt
    names: float  # how often a shop or building name is written out
    distances: float  # how often a walked distance is given rather than a crossing count
    weights: dict[str, list[float]] = field(repr=False, default_factory=dict)

    @classmethod
    def from_seed(cls, seed: int) -> WorkerStyle:
        rng = random.Random(f"talk2nav-sim-style:{seed}")
        weights = {k: _zipf_weights(len(v), rng, concentration=0.6) for k, v in BANKS.items()}
        return cls(
            seed=seed,
            verbosity=rng.uniform(0.7, 1.3),
            unit=rng.choices(_UNITS, weights=(8, 6, 3, 2, 2, 0.5, 0.4, 0.6))[0],
            spell_numbers=rng.choice((0.0, 0.0, 0.3, 0.7)),
            capitalise=rng.random() < 0.85,
            full_stop=rng.random() < 0.75,
            polite=rng.choice((0.0, 0.0, 0.0, 0.08, 0.2)),
            typo_rate=rng.choice((0.0, 0.0, 0.01, 0.02, 0.04)),
            names=rng.uniform(0.45, 0.95),
            distances=rng.uniform(0.3, 0.9),
            weights=weights,
        )

    def pick(self, bank: str, rng: random.Random, **fill: str) -> str:
        """Draw a variant of ``bank`` by this worker's weights and fill its fields."""
        text = rng.choices(BANKS[bank], weights=self.weights[bank])[0]
        return text.format(**fill) if fill else text

    def maybe(self, p: float, rng: random.Random) -> bool:
        """True with probability ``p`` scaled by the worker's verbosity (capped at 0.95)."""
        return rng.random() < min(0.95, p * self.verbosity)

    def number(self, n: int, rng: random.Random) -> str:
        if n in NUMBER_WORDS and n <= 12 and rng.random() < self.spell_numbers:
            return NUMBER_WORDS[n]
        return str(n)

    def distance(self, d: float, rng: random.Random) -> str:
        """A walked distance the way this worker writes it: "about 120 metres", "roughly 100m", "80 meters"."""
        if d < 15:
            return self.pick("few_m", rng)
        step = 10 if d < 200 else 50
        n = int(round(d / step) * step)
        if self.unit == "yards":
            n = int(round(d * 1.094 / step) * step)
        if self.unit == "steps":
            n = int(round(d * 1.35 / 10) * 10)
        num = NUMBER_WORDS[n] if n in (20, 30, 40, 50, 100) and rng.random() < self.spell_numbers else str(n)
        approx = self.pick("about", rng) + " " if rng.random() < 0.7 else ""
        unit = f"{num}m" if self.unit == "m" and num.isdigit() and rng.random() < 0.6 else (
            f"{num} {'metres' if self.unit == 'm' else self.unit}")
        return approx + unit

    def finish(self, text: str, rng: random.Random, *, protect: re.Pattern | None = None) -> str:
        """Apply the worker's typos, capital letter and full stop to a finished sentence."""
        if self.typo_rate:
            text = _typos(text, self.typo_rate, rng)
        text = re.sub(r"\s+", " ", text).strip(" ,")
        if self.capitalise:
            text = text[:1].upper() + text[1:]
        if self.full_stop and not text.endswith((".", "!", "?")):
            text += "."
        return text


def _typos(text: str, rate: float, rng: random.Random) -> str:
    def swap(m: re.Match) -> str:
        w = m.group(0)
        variants = TYPOS.get(w.lower())
        if variants and rng.random() < rate * 6:
            typo = rng.choice(variants)
            return typo.capitalize() if w[:1].isupper() else typo
        return w

    return re.sub(r"[A-Za-z]+", swap, text)
