"""The simulated describer: route descriptions written from OSM facts, the way a crowd worker writes them.

It stands in for the crowd where no crowd can be reached (``make demo``, the load
test). It is never shown to real workers as a suggestion, and every record the
simulated crowd writes says ``source = "simulated"`` and ``platform = "simulated"``.

For each of the four sub-routes of a route (Talk2Nav section 3.2.2: source->L1,
L1->L2, L2->L3, L3->destination) it writes, as the paper's workers did
(section 3.2.2, "Statistics": 8 words per landmark description, 7.2 per local
directional description),

- a short landmark phrase for the sub-route's end node, from what stands there
  (``scene.things_near``: a named shop or café, a building's colour, height,
  floors or kind, a row of trees, the crossing) and on which side; and
- a short directional phrase from the route's headings: the turns at crossings,
  counted ("take the second left") or measured ("walk about 120 metres and turn
  right"), a long sub-route summed up the way people do.

The wording is a worker's own (``wording.WorkerStyle``, drawn from ``seed``):
favourite verbs and side phrases, metres or meters, verbosity, a full stop or
none, the odd typo the offline spell corrector fixes. Street names never
appear: every text is checked against the edges' ``name`` tags and redrawn
when it holds one. Same inputs and seed, same text.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from core.geo import angle_diff_deg, bearing_deg, haversine_m

from ..quality import mentions_direction, normalise
from .scene import BUILDING_WORDS, RADIUS_M, GraphFacts, Thing, colour_word, load_facts, side_of, things_near
from .wording import ORDINALS, WorkerStyle

__all__ = ["RADIUS_M", "SHARP_DEG", "TURN_DEG", "GraphFacts", "WorkerStyle", "colour_word", "describe_route",
           "load_facts", "metres", "side_of"]

#: Heading change (degrees) at an intersection that counts as a turn, and as a sharp one.
TURN_DEG = 35.0
SHARP_DEG = 120.0
#: Below this heading change a turn is "bear left" rather than "turn left".
BEAR_DEG = 60.0
#: A building this tall (metres) is "tall" (about six storeys and up).
TALL_M = 20.0


def metres(d: float) -> str:
    """Return a walked distance the plain way: "about 120 metres"."""
    if d < 15:
        return "a few metres"
    step = 10 if d < 200 else 50
    return f"about {int(round(d / step) * step)} metres"


# -- landmark phrases -----------------------------------------------------------------------------
#: Places a person might call small, nice or busy.
_LIVELY = frozenset({"café", "restaurant", "bar", "pub", "fast-food place", "bakery", "kiosk", "corner shop",
                     "supermarket", "clothes shop", "shoe shop", "bookshop", "flower shop", "ice-cream shop",
                     "hairdresser", "pharmacy", "gift shop", "toy shop", "wine shop", "hotel", "hostel"})


def _a(phrase: str) -> str:
    """``phrase`` with its indefinite article: "an old building", "a university building", "a one-storey house"."""
    w = phrase.lower()
    vowel = w[:1] in "aeiou" and not w.startswith(("uni", "one", "eu", "use", "usu"))
    return f"{'an' if vowel else 'a'} {phrase}"


def _plural(noun: str) -> str:
    """"cafés", "bakeries", "recycling bins" (already plural), "bus stations"."""
    if noun.endswith(("ss", "sh", "ch", "x")):
        return noun + "es"
    if noun.endswith("s"):
        return noun
    if noun.endswith("y") and noun[-2:-1] not in "aeiou":
        return noun[:-1] + "ies"
    return noun + "s"


def _crossings(n: int, style: WorkerStyle, rng: random.Random) -> str:
    """"two crossings", "one intersection", "a junction"."""
    if n == 1:
        w = style.pick("crossing", rng)
        return rng.choice((f"one {w}", _a(w), f"the {w}", f"one {w}"))
    return f"{style.number(n, rng)} {style.pick('crossings', rng)}"


def _poi_np(t: Thing, style: WorkerStyle, rng: random.Random) -> str:
    kind = t.kind
    if t.what == "pois":
        n = style.number(t.count, rng) if t.count <= 12 else "several"
        kinds = _plural(kind)
        return rng.choice((f"{n} {kinds}", f"{n} {kinds} next to each other", f"a couple of {kinds}",
                           f"{n} {kinds} in a row")) if t.count == 2 else f"{n} {kinds}"
    if t.name and not t.dull and rng.random() < style.names:  # nobody gives a bench's name
        words = t.name.split()
        if len(words) >= 4 and rng.random() < 0.6:  # "Morning Star Church of God in Christ": "the Morning Star church"
            head = " ".join(w for w in words[: rng.choice((2, 3))] if w.casefold() not in ("the", "of", "in"))
            return rng.choice((f"the {head} {kind}", f"the {kind} ({head})", f"{head}, {_a(kind)},"))
        if kind.split()[-1].casefold() in t.name.casefold():
            if len(t.name.split()) >= 4:
                return rng.choice((f"the {t.name}", _a(kind) + " " + style.pick("called", rng, name=t.name)))
            return rng.choice((t.name, f"the {t.name}", f"the {t.name}"))
        forms = [f"the {t.name} {kind}", _a(kind) + " " + style.pick("called", rng, name=t.name),
                 f"the {kind} {t.name}", f"{t.name}, {_a(kind)},"]
        if len(t.name.split()) < 4:  # a long name alone reads the same whoever writes it
            forms.append(t.name)
        return rng.choice(forms)
    small = rng.choice(("", "", "", "small ", "little ", "nice ", "busy ")) if kind in _LIVELY else ""
    return _a(f"{small}{kind}")


def _storeys(levels: float, style: WorkerStyle, rng: random.Random) -> str | None:
    if np.isnan(levels) or not 1 <= levels <= 40:
        return None
    n = int(levels)
    word = style.number(n, rng) if n <= 12 else str(n)
    return rng.choice((f"{word}-storey", f"{word}-story", f"{word}-floor", f"{word} storey"))


def _footprint_word(t: Thing, style: WorkerStyle, rng: random.Random) -> str | None:
    """What the footprint shows: a huge, long, narrow or small building, or one on the corner."""
    if t.corner and rng.random() < 0.5:
        return rng.choice(("corner", "corner", "end-of-block"))
    if t.area_m2 >= 2500:
        return rng.choice(("huge", "massive", "enormous", "very large", "big", "block-sized"))
    if t.elongation >= 3.0:
        return rng.choice(("long", "long", "long narrow", "elongated", "stretched-out"))
    if 0 < t.area_m2 <= 120:
        return rng.choice(("small", "tiny", "little", "compact"))
    if t.area_m2 >= 1000:
        return style.pick("tall", rng) if t.height_m >= TALL_M else rng.choice(("large", "big", "wide", "sizeable"))
    return None


def _building_np(t: Thing, style: WorkerStyle, rng: random.Random) -> str:
    nouns = BUILDING_WORDS.get(t.kind)
    noun = rng.choice(nouns) if nouns else style.pick("building", rng)
    if t.name and rng.random() < style.names:
        return rng.choice((f"the {t.name} building", t.name, f"the {noun} {style.pick('called', rng, name=t.name)}",
                           f"the {t.name}"))
    adjs = []
    storeys = _storeys(t.levels, style, rng)
    if t.height_m >= TALL_M and style.maybe(0.8, rng):
        adjs.append(style.pick("tall", rng))
    elif (t.height_m <= 6 or (not np.isnan(t.levels) and t.levels <= 1)) and style.maybe(0.7, rng):
        adjs.append(style.pick("low", rng))
    elif storeys and style.maybe(0.6, rng):
        adjs.append(storeys)
    if len(adjs) < 1 and style.maybe(0.45, rng):
        shape = _footprint_word(t, style, rng)
        if shape:
            adjs.append(shape)
    colour = t.colour or (rng.choice(t.look) if t.look else None)  # the tag, else what the render shows
    if colour and style.maybe(0.85 if t.colour else 0.6, rng):
        adjs.append(colour)
    if not adjs and noun in ("building", "block", "structure", "property") and style.maybe(0.4, rng):
        adjs.append(rng.choice(("plain", "ordinary", "simple", "regular", "normal", "nondescript", "typical")))
    np_ = " ".join([*adjs[:2], noun])
    if t.what == "building" and storeys and storeys not in adjs and style.maybe(0.15, rng):
        return f"{_a(np_)} with {int(t.levels)} floors"
    return _a(np_)


_ROAD_BANK = {"main": "main_road", "ped": "ped_road", "side": "side_road"}


def _crossing_np(t: Thing, style: WorkerStyle, rng: random.Random) -> str:
    """A crossing as people name it: "a T-junction", "a four-way crossing", "where a side street meets a big road"."""
    kind = style.pick("four_way" if t.count >= 4 else "tee" if t.count == 3 else "corner", rng)
    major, _, minor = t.kind.partition("+")
    r = rng.random()
    if minor and major in _ROAD_BANK and r < 0.45:
        big, small = style.pick(_ROAD_BANK[major], rng), style.pick(_ROAD_BANK[minor], rng)
        return rng.choice((f"the point where {small} meets {big}", f"{kind} with {big}",
                           f"the {style.pick('crossing', rng)} of {small} and {big}", f"{kind} where {small} joins"))
    if t.count >= 3 and r < 0.3:
        return rng.choice((f"{_a(style.number(t.count, rng) + '-way')} {style.pick('crossing', rng)}",
                           f"{_a(style.pick('crossing', rng))} of {style.number(t.count, rng)} roads",
                           f"{_a(style.pick('crossing', rng))} with {style.number(t.count, rng)} streets"))
    if major in _ROAD_BANK and r < 0.5:
        return f"{kind} on {style.pick(_ROAD_BANK[major], rng)}"
    off = [b for b in t.branches if b != "ahead"]
    if len(off) == 1 and r < 0.8:  # short: "a junction, road off to the left"
        return rng.choice((f"{_a(style.pick('crossing', rng))}, road off to the {off[0]}",
                           f"{_a(style.pick('crossing', rng))} to the {off[0]}",
                           f"a {off[0]}-hand {style.pick('crossing', rng)}", f"a {off[0]} turn-off"))
    return kind


def _thing_np(t: Thing, style: WorkerStyle, rng: random.Random, spot: Spot | None = None) -> str:
    """A noun phrase for ``t`` in this worker's words: "the Noa Noa clothes shop", "a tall white building"."""
    if t.what in ("poi", "pois"):
        return _poi_np(t, style, rng)
    if t.what == "building":
        return _building_np(t, style, rng)
    if t.what == "trees":
        if t.count <= 8 and rng.random() < 0.3:
            return f"{style.number(t.count, rng)} trees"
        return style.pick("trees", rng)
    if t.what == "crossing":
        return _crossing_np(t, style, rng)
    return _road_np(t, spot, style, rng)


def _road_np(t: Thing, spot: Spot | None, style: WorkerStyle, rng: random.Random) -> str:
    """Where nothing stands: the road itself, measured from the last crossing, a bend or a named place further on."""
    road = style.pick(_ROAD_BANK.get(t.kind, "side_road"), rng)
    where = rng.choice(("a stretch of", "the middle of", "a spot along", "a point on", "a place on",
                        "somewhere along", "an empty stretch of", "a quiet part of", "an open section of",
                        "a bare bit of", "a plain part of", "a section of"))
    options = [f"{where} {road}"]
    if spot is not None and spot.bend is not None:
        side = "right" if spot.bend > 0 else "left"
        options += [f"the bend in {road}", f"where {road} curves {side}", f"the spot where the road bends {side}"]
    if spot is not None and spot.since_cross is not None and spot.since_cross >= 15:
        options += [f"a spot {style.distance(spot.since_cross, rng)} past the last {style.pick('crossing', rng)}",
                    f"{where} {road}, {style.distance(spot.since_cross, rng)} after the {style.pick('crossing', rng)}"]
    if spot is not None and spot.to_cross is not None and spot.to_cross >= 15:
        options.append(f"a point {style.distance(spot.to_cross, rng)} before the next {style.pick('crossing', rng)}")
    if t.ref:
        d = style.distance(t.ref_d, rng)
        options += [f"{where} {road}, {d} before {t.ref}" if t.ref_side == "ahead" else
                    f"{where} {road}, {d} from {t.ref}", f"a spot {d} short of {t.ref}" if t.ref_side == "ahead"
                    else f"a spot {d} away from {t.ref}"]
    return rng.choice(options)


def _position(t: Thing, style: WorkerStyle, rng: random.Random) -> str:
    if not t.side:
        return ""
    if t.what == "crossing":
        return style.pick("ahead", rng) if t.side == "ahead" else ""
    if t.side == "ahead" and t.d_m >= 15 and style.maybe(0.3, rng):
        return f"{style.distance(t.d_m, rng)} ahead"
    return style.pick(t.side, rng)


def _short_ref(t: Thing, style: WorkerStyle, rng: random.Random) -> str:
    """A short name for the landmark a direction walks to: "the café", "the tall building", "the trees"."""
    if t.what == "poi":
        return f"the {t.name}" if t.name and rng.random() < style.names * 0.6 else f"the {t.kind}"
    if t.what == "pois":
        return f"the {_plural(t.kind)}"
    if t.what == "building":
        if t.colour and rng.random() < 0.5:
            return f"the {t.colour} building"
        nouns = BUILDING_WORDS.get(t.kind)
        return f"the {nouns[0]}" if nouns else "the building"
    if t.what == "trees":
        return "the trees"
    if t.what == "crossing":
        return "the next " + style.pick("crossing", rng)
    return rng.choice(("the spot", "that spot", "that point", "the place", "there"))


def _pick_things(things: list[Thing], rng: random.Random) -> tuple[Thing, Thing | None]:
    # People describe what they are looking at: what stands behind the walker is rarely picked.
    main = rng.choices(things, weights=[t.weight * (0.25 if t.side == "behind" else 1.0) for t in things])[0]
    others = [t for t in things if t is not main and t.kind != main.kind and (t.name is None or t.name != main.name)]
    other = rng.choices(others, weights=[t.weight + 0.2 for t in others])[0] if others else None
    return main, other


@dataclass
class Spot:
    """Where a landmark is along the route: metres since the last crossing, to the next, the road's bend there."""

    since_cross: float | None
    to_cross: float | None
    bend: float | None  # degrees, + right; None when the road runs straight


def _spot(pos: int, geo: RouteGeometry, facts: GraphFacts) -> Spot:
    inter = facts.is_intersection[geo.nodes]
    before = [p for p in range(pos - 1, -1, -1) if inter[p]][:1]
    after = [p for p in range(pos + 1, len(geo.nodes)) if inter[p]][:1]
    a, b = max(pos - 3, 0), min(pos + 3, len(geo.nodes) - 1)
    delta = float(angle_diff_deg(geo.headings[a], geo.headings[b])) if b > a else 0.0
    since = geo.cum[pos] - geo.cum[before[0]] if before else None
    to = geo.cum[after[0]] - geo.cum[pos] if after else None
    # Nobody measures from a crossing out of sight.
    return Spot(since_cross=since if since is not None and since <= 150 else None,
                to_cross=to if to is not None and to <= 150 else None,
                bend=delta if 20 <= abs(delta) < TURN_DEG * 2 else None)


def describe_landmark(things: list[Thing], style: WorkerStyle, rng: random.Random, *,
                      is_goal: bool, spot: Spot | None = None) -> tuple[str, str]:
    """Return (landmark description, a short reference to it for the direction that walks there)."""
    main, other = _pick_things(things, rng)
    np_, pos = _thing_np(main, style, rng, spot), ""
    if main.what not in ("crossing", "road") and style.maybe(0.05, rng):
        art, _, rest = np_.partition(" ")
        if art in ("a", "an", "the"):
            np_ = (f"the {style.pick('notable', rng)} {rest}" if art == "the"
                   else f"{_a(style.pick('notable', rng))} {rest}")
    if style.maybe(0.62, rng):
        pos = _position(main, style, rng)
    if other is not None and style.maybe(0.18, rng):
        rel = ("opposite" if {main.side, other.side} == {"left", "right"} else "next_to")
        extra = style.pick(rel, rng, np=_thing_np(other, style, rng))
        pos = f"{pos}, {extra}" if pos and rng.random() < 0.5 else f"{pos} {extra}".strip()
    pos = pos.strip(" ,")
    tail = not pos and main.name is not None and len(np_.split()) >= 5
    if tail:  # a long name on its own reads the same whoever writes it
        pos = _position(main, style, rng)
    if is_goal:
        frame = style.pick("goal", rng, np="{np}", pos="{pos}")
    else:
        frame = style.pick("frame", rng, np="{np}", pos="{pos}")
        if not pos and "{pos}" in frame and frame.strip() not in ("{np} {pos}",):
            frame = rng.choice(("{np} {pos}", "there is {np} {pos}", "you will see {np} {pos}"))
    text = frame.format(np=np_, pos=pos).replace(" ,", ",").strip(" ,")
    if (tail and not pos) or style.maybe(0.04, rng):
        text += rng.choice((", ", " - ", ", ", "; ")) + style.pick("tail_lm", rng)
    return style.finish(text, rng), _short_ref(main, style, rng)


# -- directional phrases --------------------------------------------------------------------------
@dataclass
class RouteGeometry:
    """A route's nodes with the metres walked to each and the heading at each (degrees)."""

    nodes: np.ndarray
    cum: np.ndarray
    headings: np.ndarray


def _route_geometry(route: Mapping, facts: GraphFacts) -> RouteGeometry:
    nodes = np.asarray(route["nodes"], dtype=int)
    lat, lon = facts.lat[nodes], facts.lon[nodes]
    seg = haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:]) if len(nodes) > 1 else np.zeros(0)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    headings = route.get("headings_deg")
    if headings is None or len(headings) != len(nodes):
        if len(nodes) > 1:
            b = bearing_deg(lat[:-1], lon[:-1], lat[1:], lon[1:])
            headings = np.concatenate([b, b[-1:]])
        else:
            headings = np.zeros(1)
    return RouteGeometry(nodes, cum, np.asarray(headings, dtype=float))


@dataclass
class Leg:
    """A stretch walked straight: metres, crossings passed on the way, and the turn at its end (None: none)."""

    dist: float
    crossings: int
    turn: float | None


def _legs(start: int, end: int, geo: RouteGeometry, facts: GraphFacts) -> list[Leg]:
    """Split positions ``start..end`` at turns."""
    legs: list[Leg] = []
    leg_start, crossings = start, 0
    for p in range(start + 1, end):
        if not facts.is_intersection[geo.nodes[p]]:
            continue
        delta = float(angle_diff_deg(geo.headings[p - 1], geo.headings[p]))
        if abs(delta) >= TURN_DEG:
            legs.append(Leg(geo.cum[p] - geo.cum[leg_start], crossings, delta))
            leg_start, crossings = p, 0
        else:
            crossings += 1
    legs.append(Leg(geo.cum[end] - geo.cum[leg_start], crossings, None))
    return legs


def _turn(delta: float, style: WorkerStyle, rng: random.Random) -> str:
    side = "right" if delta > 0 else "left"
    bank = "sharp" if abs(delta) >= SHARP_DEG else "bear" if abs(delta) < BEAR_DEG else "turn"
    return style.pick(bank, rng, side=side)


def _turn_leg(leg: Leg, style: WorkerStyle, rng: random.Random, *, terse: bool) -> str:
    """A leg that ends in a turn: measured, counted, or just the turn."""
    turn = _turn(leg.turn, style, rng)
    if terse or leg.dist < 25 or not style.maybe(0.65, rng):
        return turn
    side = "right" if leg.turn > 0 else "left"
    nth = leg.crossings + 1
    if rng.random() < style.distances:
        dist = style.distance(leg.dist, rng)
        return rng.choice((f"{style.pick('go_short', rng)} {dist} and {turn}", f"after {dist} {turn}",
                           f"{style.pick('go', rng)} for {dist}, {style.pick('then', rng)} {turn}",
                           f"{style.pick('go_short', rng)} {dist}, {turn}"))
    where = style.pick("crossing", rng)
    if nth == 1:
        return rng.choice((f"{turn} at the next {where}", f"{turn} at the first {where}", f"take the first {side}",
                           f"at the {where} {turn}"))
    ordinal = ORDINALS[min(nth, len(ORDINALS)) - 1]
    return rng.choice((f"{turn} at the {ordinal} {where}", f"take the {ordinal} {side}",
                       f"{style.pick('go', rng)} past {_crossings(leg.crossings, style, rng)} and {turn}"))


def _last_leg(leg: Leg, style: WorkerStyle, rng: random.Random, *, after_turn: bool, goal: str) -> str | None:
    """The stretch that ends at the landmark; None when a person would leave it out."""
    if after_turn and (leg.dist < 40 or not style.maybe(0.3, rng)):
        return None
    go = style.pick("go", rng)
    if leg.crossings and not after_turn and rng.random() > style.distances:
        return f"{go} past {_crossings(leg.crossings, style, rng)}"
    if rng.random() < 0.18 * style.verbosity:
        return f"{style.pick('go_short', rng)} {style.pick('until', rng)} {goal}"
    if style.maybe(0.7, rng) and leg.dist >= 15:
        return rng.choice((f"{go} for {style.distance(leg.dist, rng)}", f"{go} {style.distance(leg.dist, rng)}",
                           f"{style.pick('go_short', rng)} {style.distance(leg.dist, rng)}"))
    return f"{go} {style.pick('tail_dir', rng)}" if style.maybe(0.3, rng) else go


def describe_directions(legs: Sequence[Leg], style: WorkerStyle, rng: random.Random, *, opener: float | None,
                        first: bool, goal: str) -> str:
    """The local directional instruction for one sub-route's ``legs``, in this worker's words."""
    parts = []
    if opener is not None:
        parts.append(_turn(opener, style, rng))
    turns = [leg for leg in legs if leg.turn is not None]
    terse = len(turns) >= 3 or (len(turns) == 2 and not style.maybe(0.35, rng))
    for leg in turns:
        parts.append(_turn_leg(leg, style, rng, terse=terse))
    last = _last_leg(legs[-1], style, rng, after_turn=bool(parts), goal=goal)
    if last:
        parts.append(last)
    if len(parts) > 3:  # nobody writes out four turns between two landmarks: the first two, then "follow the road"
        parts = [*parts[:2], rng.choice(("then follow the road", "and then keep following the road",
                                         "then a few more turns", "and follow the street along"))]
    text = parts[0]
    for p in parts[1:]:
        text += rng.choice((", ", ", ", " and ", ", then ", " then ", ". Then ")) if "then" not in p[:5] else ", "
        text += p
    if first and rng.random() < 0.25:
        text = rng.choice(("from the start ", "to begin, ", "first ", "starting out, ", "at the start ")) + text
    elif not first and style.maybe(0.1, rng):
        text = style.pick("opener", rng) + rng.choice((", ", " ")) + text
    elif style.polite and rng.random() < style.polite:
        text = style.pick("please", rng) + " " + text
    return style.finish(text, rng)


def _opener(start: int, geo: RouteGeometry) -> float | None:
    """The turn a walker makes at the landmark a sub-route starts from (None: none)."""
    if start > 0:
        delta = float(angle_diff_deg(geo.headings[start - 1], geo.headings[start]))
        if abs(delta) >= TURN_DEG:
            return delta
    return None


# -- the route -----------------------------------------------------------------------------------
def _sub_routes(route: Mapping, landmarks_record: Mapping, n_nodes: int) -> list[tuple[int, int]]:
    subs = landmarks_record.get("sub_routes")
    if not subs:
        marks = list(landmarks_record.get("landmarks") or [])
        if len(marks) != 3:
            msg = (f"Route {route.get('route_id')!r}: the landmarks record needs sub_routes or 3 landmarks, "
                   f"got {landmarks_record!r}.")
            raise ValueError(msg)
        cuts = [0, *marks, n_nodes - 1]
        subs = [[a, b] for a, b in zip(cuts[:-1], cuts[1:])]
    # A sub-route is a list of positions; only its first and last matter ([start, end] is fine too).
    out = [(int(sr[0]), int(sr[-1])) for sr in subs]
    for a, b in out:
        if not 0 <= a <= b < n_nodes:
            msg = f"Route {route.get('route_id')!r}: sub-route [{a}, {b}] is outside its {n_nodes} nodes."
            raise ValueError(msg)
    return out


def _fits(text: str, facts: GraphFacts, seen: set[str], max_chars: int, *, direction: bool) -> bool:
    return (len(text) <= max_chars and not facts.has_street_name(text) and normalise(text) not in seen
            and len(normalise(text).split()) >= 3 and (not direction or mentions_direction(text)))


def _fallback(kind: str, k: int, n: int) -> str:
    """A plain text used only when no draw fits (a name too long, every variant already in another box)."""
    what = "the destination" if k == n - 1 else f"the {ORDINALS[k]} landmark"
    return f"This is {what}." if kind == "landmark" else f"Walk on straight to {what}."


def describe_route(route: Mapping, landmarks_record: Mapping, graph_dir: str | Path, *, seed: int,
                   radius_m: float = RADIUS_M, max_chars: int = 300) -> dict[str, list[str]]:
    """Return ``{"landmarks": [4 str], "directions": [4 str]}`` for one route, written by worker ``seed``.

    ``landmarks_record`` is the route's line of landmarks.jsonl (``landmarks``: the 3
    positions along ``nodes``; ``sub_routes``: 4 lists of positions, or [start, end]
    pairs). The last landmark is the destination. A trimmed route with fewer
    sub-routes (the qualification route) gets as many texts as it has sub-routes.
    Each text is at most ``max_chars`` long (the app's ``TEXT_MAX_CHARS``), has at
    least three words, differs from the route's other texts, and each direction
    says which way to go. ``seed`` is the worker: it fixes the style; the route id
    varies the draws. Same inputs and seed, same text.
    """
    facts = load_facts(graph_dir)
    geo = _route_geometry(route, facts)
    subs = _sub_routes(route, landmarks_record, len(geo.nodes))
    style = WorkerStyle.from_seed(seed)
    rng = random.Random(f"talk2nav-sim:{seed}:{route.get('route_id', '')}")
    landmarks, directions, seen = [], [], set()
    for k, (start, end) in enumerate(subs):
        heading = float(geo.headings[max(end - 1, 0)])
        things = things_near(facts, int(geo.nodes[end]), heading, radius_m=radius_m)
        legs = _legs(start, end, geo, facts)
        opener = _opener(start, geo)
        spot = _spot(end, geo, facts)
        lm = dr = None
        for _ in range(8):
            text, goal = describe_landmark(things, style, rng, is_goal=(k == len(subs) - 1), spot=spot)
            if lm is None and _fits(text, facts, seen, max_chars, direction=False):
                lm = text
            d = describe_directions(legs, style, rng, opener=opener, first=(k == 0), goal=goal)
            if dr is None and _fits(d, facts, seen | {normalise(lm or "")}, max_chars, direction=True):
                dr = d
            if lm is not None and dr is not None:
                break
        lm = lm or _fallback("landmark", k, len(subs))
        dr = dr or _fallback("direction", k, len(subs))
        seen.update((normalise(lm), normalise(dr)))
        landmarks.append(lm)
        directions.append(dr)
    return {"landmarks": landmarks, "directions": directions}

