"""The simulated describer: template route descriptions written from OSM facts.

It stands in for the crowd where no crowd can be reached (``make demo``, the load
test). It is never shown to real workers as a suggestion, and every record the
simulated crowd writes says ``source = "simulated"`` and ``platform = "simulated"``.

For each of the four sub-routes of a route (Talk2Nav section 3.2.2: source->L1,
L1->L2, L2->L3, L3->destination) it writes

- a landmark description of the sub-route's end node, from the named POIs within
  ``radius_m`` (graph/pois.parquet), the nearest building's ``colour`` (raw
  ``building:colour``; a neutral word when untagged), its height and name, and
  which side of the walker they stand on; and
- a directional description from the route's headings: turns at intersections
  ("turn left", "go straight through two crossings"), and walked distances
  ("walk about 120 metres").

Street names never appear: every phrase is checked against the edges' ``name``
tags and dropped when it holds one. Output is deterministic per ``seed``; the
seed also picks among several templates so different simulated workers do not
write identical text. ``describe_route`` is a pure function of its inputs.
"""

from __future__ import annotations

import functools
import random
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
import shapely

from core.geo import LocalProjection, angle_diff_deg, bearing_deg, haversine_m

RADIUS_M = 40.0
#: Heading change (degrees) at an intersection that counts as a turn, and as a sharp one.
TURN_DEG = 35.0
SHARP_DEG = 120.0
#: POI kinds too small or too common to describe as a landmark.
_DULL_KINDS = frozenset({
    "bench", "waste_basket", "bicycle_parking", "vending_machine", "parking", "parking_entrance",
    "car_sharing", "recycling", "post_box", "telephone", "atm", "charging_station", "motorcycle_parking",
    "drinking_water", "parking_space", "bicycle_rental", "taxi", "clock", "toilets", "shelter",
})
_KIND_WORDS = {
    "cafe": "café", "fast_food": "fast-food place", "ice_cream": "ice-cream shop", "bar": "bar", "pub": "pub",
    "restaurant": "restaurant", "bank": "bank", "pharmacy": "pharmacy", "clothes": "clothes shop",
    "supermarket": "supermarket", "convenience": "corner shop", "kiosk": "kiosk", "hotel": "hotel",
    "theatre": "theatre", "cinema": "cinema", "museum": "museum", "artwork": "statue", "place_of_worship": "church",
    "library": "library", "books": "bookshop", "bakery": "bakery", "hairdresser": "hairdresser",
    "jewelry": "jewellery shop", "shoes": "shoe shop", "optician": "optician", "gallery": "gallery",
    "nightclub": "nightclub", "fountain": "fountain", "attraction": "sight", "viewpoint": "viewpoint",
    "park": "park", "playground": "playground", "department_store": "department store",
    "mobile_phone": "phone shop", "florist": "flower shop", "beauty": "beauty salon", "dentist": "dentist",
    "doctors": "doctor's practice", "school": "school", "university": "university building",
    "post_office": "post office", "embassy": "embassy", "townhall": "town hall",
}
_NAMED_COLOURS = {
    "white": (255, 255, 255), "black": (20, 20, 20), "grey": (128, 128, 128), "red": (180, 40, 40),
    "orange": (230, 130, 40), "yellow": (230, 210, 80), "green": (60, 140, 60), "blue": (50, 90, 180),
    "brown": (130, 80, 40), "beige": (225, 205, 165), "pink": (230, 150, 170),
}
_COLOUR_WORDS = set(_NAMED_COLOURS) | {"gray", "cream", "ochre", "dark", "light", "purple", "silver", "gold", "tan",
                                        "maroon"}
_NEUTRAL = ("plain", "large", "simple")  # no colour tag: say nothing false about colour
_NUMBERS = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}
_ORDINALS = ("first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth")



# -- graph facts --------------------------------------------------------------------------
@dataclass
class GraphFacts:
    """What the describer needs from a region's graph, in local metres."""

    lat: np.ndarray
    lon: np.ndarray
    is_intersection: np.ndarray
    proj: LocalProjection
    street_names: tuple[str, ...]  # casefolded, longest first
    poi_xy: np.ndarray  # (P, 2)
    poi_label: list[str]  # e.g. "the café Presto"
    poi_name: list[str]
    bld_geoms: Any  # shapely geometries in local metres
    bld_colour: list[str | None]
    bld_height: np.ndarray
    bld_name: list[str | None]
    tree_xy: np.ndarray

    def node_xy(self, node: int) -> tuple[float, float]:
        x, y = self.proj.to_xy(self.lat[node], self.lon[node])
        return float(x), float(y)

    def has_street_name(self, text: str) -> bool:
        t = text.casefold()
        return any(name in t for name in self.street_names)


def _read_geo(path: Path):
    if not path.exists():
        return None
    import geopandas as gpd  # heavy: only when a graph is read

    return gpd.read_parquet(path)


_CATEGORY_WORDS = {"shop": "shop", "amenity": "place", "tourism": "sight", "leisure": "park"}


def _poi_label(category: str, kind: str, name: str) -> str:
    if kind in _KIND_WORDS:
        word = _KIND_WORDS[kind]
    elif not kind or kind in ("yes", "no", "nan", "None") or not re.fullmatch(r"[a-z_]{2,30}", kind):
        word = _CATEGORY_WORDS.get(category, "place")
    else:
        word = kind.replace("_", " ") + (" shop" if category == "shop" else "")
    return f"the {word} {name}"


@functools.lru_cache(maxsize=8)
def _load_facts_cached(graph_dir: str, mtime: float) -> GraphFacts:
    g = Path(graph_dir)
    nodes = pd.read_parquet(g / "nodes.parquet")
    edges = pd.read_parquet(g / "edges.parquet", columns=["name"])
    proj = LocalProjection(float(nodes["lat"].mean()), float(nodes["lon"].mean()))
    names = {str(n).strip().casefold() for n in edges["name"].dropna().unique() if len(str(n).strip()) >= 3}
    street_names = tuple(sorted(names, key=lambda s: (-len(s), s)))

    pois = _read_geo(g / "pois.parquet")
    poi_xy, poi_label, poi_name = np.zeros((0, 2)), [], []
    if pois is not None and len(pois):
        named = pois[pois["name"].notna() & ~pois["kind"].isin(_DULL_KINDS)]
        keep = [i for i, n in enumerate(named["name"])
                if str(n).strip() and not any(s in str(n).casefold() for s in street_names)]
        named = named.iloc[keep]
        pts = named.geometry.representative_point()
        x, y = proj.to_xy(pts.y.to_numpy(), pts.x.to_numpy())
        poi_xy = np.column_stack([x, y]) if len(named) else np.zeros((0, 2))
        poi_name = [str(n).strip() for n in named["name"]]
        poi_label = [_poi_label(str(c), str(k), n) for c, k, n in zip(named["category"], named["kind"], poi_name)]

    blds = _read_geo(g / "buildings.parquet")
    bld_geoms, bld_colour, bld_height, bld_name = [], [], np.zeros(0), []
    if blds is not None and len(blds):

        def to_local(coords):
            x, y = proj.to_xy(coords[:, 1], coords[:, 0])
            return np.column_stack([x, y])

        bld_geoms = list(shapely.transform(blds.geometry.to_numpy(), to_local))
        bld_colour = ([None if pd.isna(c) else str(c) for c in blds["colour"]] if "colour" in blds
                      else [None] * len(blds))
        bld_height = blds["height_m"].to_numpy(dtype=float) if "height_m" in blds else np.full(len(blds), 10.0)
        raw_names = blds["name"] if "name" in blds else [None] * len(blds)
        bld_name = [
            None if (n is None or pd.isna(n) or any(s in str(n).casefold() for s in street_names)) else str(n).strip()
            for n in raw_names
        ]

    trees = _read_geo(g / "trees.parquet")
    tree_xy = np.zeros((0, 2))
    if trees is not None and len(trees):
        x, y = proj.to_xy(trees.geometry.y.to_numpy(), trees.geometry.x.to_numpy())
        tree_xy = np.column_stack([x, y])

    return GraphFacts(
        lat=nodes["lat"].to_numpy(float), lon=nodes["lon"].to_numpy(float),
        is_intersection=nodes["is_intersection"].to_numpy(bool), proj=proj, street_names=street_names,
        poi_xy=poi_xy, poi_label=poi_label, poi_name=poi_name, bld_geoms=bld_geoms, bld_colour=bld_colour,
        bld_height=bld_height, bld_name=bld_name, tree_xy=tree_xy,
    )


def load_facts(graph_dir: str | Path) -> GraphFacts:
    """Read (and cache) a graph directory's nodes, street names, POIs, buildings and trees."""
    g = Path(graph_dir)
    nodes = g / "nodes.parquet"
    if not nodes.exists():
        msg = f"{str(nodes)!r} does not exist; run the graph stage first."
        raise FileNotFoundError(msg)
    return _load_facts_cached(str(g.resolve()), nodes.stat().st_mtime)


# -- words ---------------------------------------------------------------------------------
def colour_word(raw: str | None) -> str | None:
    """Return a plain colour word for a raw ``building:colour`` value, or None when unusable."""
    if not raw:
        return None
    s = raw.strip().lower()
    m = re.fullmatch(r"#?([0-9a-f]{6}|[0-9a-f]{3})", s)
    if m:
        h = m.group(1)
        if len(h) == 3:
            h = "".join(c * 2 for c in h)
        rgb = np.array([int(h[i : i + 2], 16) for i in (0, 2, 4)], dtype=float)
        return min(_NAMED_COLOURS, key=lambda k: float(((np.array(_NAMED_COLOURS[k]) - rgb) ** 2).sum()))
    s = s.replace("_", " ").replace("-", " ")
    if s == "gray":
        return "grey"
    if all(w in _COLOUR_WORDS for w in s.split()) and s:
        return s
    return None


def metres(d: float) -> str:
    """Return a walked distance the way people say it: "about 120 metres"."""
    if d < 15:
        return "a few metres"
    step = 10 if d < 200 else 50
    return f"about {int(round(d / step) * step)} metres"


def side_of(heading: float, bearing: float) -> str:
    rel = float(angle_diff_deg(heading, bearing))
    if abs(rel) <= 30:
        return "ahead"
    if abs(rel) >= 150:
        return "behind you"
    return "on your right" if rel > 0 else "on your left"


def _turn_phrase(delta: float, rng: random.Random) -> str:
    side = "right" if delta > 0 else "left"
    if abs(delta) >= SHARP_DEG:
        return f"turn sharply {side}"
    if abs(delta) < 60:
        return rng.choice([f"bear {side}", f"turn slightly {side}"])
    return rng.choice([f"turn {side}", f"take the {side} turn", f"turn to the {side}"])


def _count_word(n: int) -> str:
    return _NUMBERS.get(n, str(n))


# -- the describer ---------------------------------------------------------------------------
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


def _legs(start: int, end: int, geo: RouteGeometry, facts: GraphFacts) -> list[tuple[float, int, float | None]]:
    """Split positions ``start..end`` at turns: (distance, crossings passed, turn delta at the end) per leg."""
    legs: list[tuple[float, int, float | None]] = []
    leg_start, crossings = start, 0
    for p in range(start + 1, end):
        if not facts.is_intersection[geo.nodes[p]]:
            continue
        delta = float(angle_diff_deg(geo.headings[p - 1], geo.headings[p]))
        if abs(delta) >= TURN_DEG:
            legs.append((geo.cum[p] - geo.cum[leg_start], crossings, delta))
            leg_start, crossings = p, 0
        else:
            crossings += 1
    legs.append((geo.cum[end] - geo.cum[leg_start], crossings, None))
    return legs


def _opener(start: int, geo: RouteGeometry, rng: random.Random, *, first: bool) -> str | None:
    """The words that open a sub-route's text: setting off, or the turn at the landmark the walker stands at."""
    if first:
        return rng.choice(["Start with your back to the starting point and", "From the start,", "Set off and"])
    if start > 0:
        delta = float(angle_diff_deg(geo.headings[start - 1], geo.headings[start]))
        if abs(delta) >= TURN_DEG:
            return rng.choice(["At the landmark", "From there", "Here"]) + " " + _turn_phrase(delta, rng) + " and"
    return None


@dataclass
class _Wording:
    """The words one sub-route's text is made of, drawn once, so each shorter rendering keeps them."""

    first: bool
    opener: str | None
    verbs: list[str]
    crossing_words: list[int]
    turns: list[str | None]
    stop: str
    goal: str

    def render(self, legs_shown, *, terse: bool, rest_m: float | None = None) -> str:
        phrases = [self._leg(i, dist, n_cross, terse=terse) for i, (dist, n_cross, _) in enumerate(legs_shown)]
        if rest_m is not None:
            phrases.append(f"follow the road for {metres(rest_m)} more")
        body = ", ".join(phrases)
        if self.opener:
            body = f"{self.opener} {body}"
        out = f"{body} {self.stop} {self.goal}."
        return out[0].upper() + out[1:]

    def _leg(self, i: int, dist: float, n_cross: int, *, terse: bool) -> str:
        walk = "walk" if (i == 0 and self.first) or terse else self.verbs[i]
        text = f"{walk} {metres(dist)}"
        if not terse and n_cross == 1:
            text += [", crossing one intersection", " through one crossing"][self.crossing_words[i]]
        elif not terse and n_cross > 1:
            text += [f", going straight through {_count_word(n_cross)} intersections",
                     f" past {_count_word(n_cross)} crossings"][self.crossing_words[i]]
        if self.turns[i] is not None:
            text += ", then " + self.turns[i]
        return text


def _describe_directions(positions: Sequence[int], geo: RouteGeometry, facts: GraphFacts, rng: random.Random,
                         *, first: bool, goal: str, max_chars: int = 300) -> str:
    """Turn-by-turn text for one sub-route (positions along the route), at most ``max_chars`` long."""
    start, end = int(positions[0]), int(positions[-1])
    legs = _legs(start, end, geo, facts)
    # The draws keep their order (opener, verbs, crossing words, turns, stop): same seed, same text.
    opener = _opener(start, geo, rng, first=first)
    verbs = [rng.choice(["walk", "go straight", "continue", "keep going"]) for _ in legs]
    crossing_words = [rng.choice([0, 1]) for _ in legs]
    turns = [_turn_phrase(d, rng) if d is not None else None for _, _, d in legs]
    stop = rng.choice(["and stop at", "until you reach", "and you arrive at"])
    words = _Wording(first, opener, verbs, crossing_words, turns, stop, goal)

    text = words.render(legs, terse=False)
    if len(text) > max_chars:
        text = words.render(legs, terse=True)
    keep = len(legs) - 1
    while len(text) > max_chars and keep >= 1:
        rest = float(sum(d for d, _, _ in legs[keep:]))
        text = words.render(legs[:keep], terse=True, rest_m=rest)
        keep -= 1
    walked = metres(geo.cum[end] - geo.cum[start])
    if len(text) > max_chars:
        text = f"Follow the route for {walked} {stop} {goal}."
    if len(text) > max_chars:
        text = f"Follow the route for {walked}."[:max_chars]
    return text


def _landmark_candidates(node: int, heading: float, facts: GraphFacts, radius_m: float) -> list[str]:
    """Phrases describing what stands near ``node``, nearest first; none holds a street name."""
    x, y = facts.node_xy(node)
    out: list[tuple[float, str]] = []
    if len(facts.poi_xy):
        d = np.hypot(facts.poi_xy[:, 0] - x, facts.poi_xy[:, 1] - y)
        for i in np.argsort(d, kind="stable")[:6]:
            if d[i] > radius_m:
                break
            bearing = float(np.degrees(np.arctan2(facts.poi_xy[i, 0] - x, facts.poi_xy[i, 1] - y)) % 360)
            out.append((float(d[i]), f"{facts.poi_label[i]} {side_of(heading, bearing)}"))
    if facts.bld_geoms:
        pt = shapely.Point(x, y)
        d = np.array([g.distance(pt) for g in facts.bld_geoms])
        for i in np.argsort(d, kind="stable")[:2]:
            if d[i] > radius_m:
                break
            c = facts.bld_geoms[i].centroid
            bearing = float(np.degrees(np.arctan2(c.x - x, c.y - y)) % 360)
            size = "tall" if facts.bld_height[i] >= 20 else "low" if facts.bld_height[i] <= 6 else None
            words = (" ".join(w for w in (size, colour_word(facts.bld_colour[i])) if w)
                     or _NEUTRAL[int(i) % len(_NEUTRAL)])
            what = f"the {words} {facts.bld_name[i]} building" if facts.bld_name[i] else f"a {words} building"
            out.append((float(d[i]) + 5.0, f"{what} {side_of(heading, bearing)}"))
    if len(facts.tree_xy):
        n_trees = int((np.hypot(facts.tree_xy[:, 0] - x, facts.tree_xy[:, 1] - y) <= radius_m / 2).sum())
        if n_trees >= 3:
            out.append((radius_m, "a row of trees"))
    out.sort(key=lambda t: t[0])
    return [p for _, p in out if not facts.has_street_name(p)]


def _describe_landmark(node: int, heading: float, facts: GraphFacts, rng: random.Random, radius_m: float,
                       *, is_goal: bool) -> tuple[str, str]:
    """Return (landmark description, short name used as the direction's goal)."""
    cands = _landmark_candidates(node, heading, facts, radius_m)
    if not cands:
        text = rng.choice(["the corner where the street opens up", "a plain building front by the pavement",
                           "the point where the pavement widens"])
        return text[0].upper() + text[1:] + ".", text
    main = cands[0] if len(cands) == 1 or rng.random() < 0.7 else cands[1]
    others = [c for c in cands if c != main]
    goal = re.sub(r" (ahead|behind you|on your (left|right))$", "", main)
    if others and rng.random() < 0.6:
        extra = re.sub(r" (ahead|behind you|on your (left|right))$", "", others[0])
        template = rng.choice(["{a}, next to {b}", "{a}, with {b} nearby", "{a}; {b} is close by"])
        text = template.format(a=main, b=extra)
    else:
        text = main
    if is_goal:
        text = rng.choice(["Your destination is ", "The goal: ", "You have arrived at "]) + text
    text = text[0].upper() + text[1:]
    if not text.endswith("."):
        text += "."
    return text, goal


def describe_route(route: Mapping, landmarks_record: Mapping, graph_dir: str | Path, *, seed: int,
                   radius_m: float = RADIUS_M, max_chars: int = 300) -> dict[str, list[str]]:
    """Return ``{"landmarks": [4 str], "directions": [4 str]}`` for one route.

    ``landmarks_record`` is the route's line of landmarks.jsonl (``landmarks``: the 3
    positions along ``nodes``; ``sub_routes``: 4 lists of positions, or [start, end]
    pairs). The last landmark is the destination. A trimmed route with fewer
    sub-routes (the qualification route) gets as many texts as it has sub-routes.
    Each text is at most ``max_chars`` long (the app's ``TEXT_MAX_CHARS``).
    Same inputs and seed, same text.
    """
    facts = load_facts(graph_dir)
    geo = _route_geometry(route, facts)
    nodes, headings = geo.nodes, geo.headings
    subs = landmarks_record.get("sub_routes")
    if not subs:
        marks = list(landmarks_record.get("landmarks") or [])
        if len(marks) != 3:
            msg = (f"Route {route.get('route_id')!r}: the landmarks record needs sub_routes or 3 landmarks, "
                   f"got {landmarks_record!r}.")
            raise ValueError(msg)
        cuts = [0, *marks, len(nodes) - 1]
        subs = [[a, b] for a, b in zip(cuts[:-1], cuts[1:])]
    # A sub-route is a list of positions; only its first and last matter ([start, end] is fine too).
    subs = [[int(sr[0]), int(sr[-1])] for sr in subs]
    for a, b in subs:
        if not 0 <= a <= b < len(nodes):
            msg = f"Route {route.get('route_id')!r}: sub-route [{a}, {b}] is outside its {len(nodes)} nodes."
            raise ValueError(msg)
    rng = random.Random(f"talk2nav-sim:{seed}:{route.get('route_id', '')}")
    landmarks, directions = [], []
    for k, sub in enumerate(subs):
        end = int(sub[-1])
        heading = float(headings[max(end - 1, 0)])
        text, goal = _describe_landmark(int(nodes[end]), heading, facts, rng, radius_m, is_goal=(k == len(subs) - 1))
        landmarks.append(text[:max_chars])
        directions.append(_describe_directions(sub, geo, facts, rng, first=(k == 0), goal=goal,
                                               max_chars=max_chars))
    # Every box needs its own text (the app's qualification checks it): number repeats.
    for texts in (landmarks, directions):
        for k in range(len(texts)):
            if texts[k] in texts[:k]:
                suffix = f", the {_ORDINALS[k % len(_ORDINALS)]} stop on the way."
                base = texts[k].rstrip(".")
                if len(base) + len(suffix) > max_chars:
                    base = base[: max_chars - len(suffix)].rsplit(" ", 1)[0]
                texts[k] = base + suffix
    # The candidates are already filtered; this catches a template word that is also a street name.
    landmarks = [t if not facts.has_street_name(t) else "A building by the pavement." for t in landmarks]
    directions = [t if not facts.has_street_name(t) else "Walk on to the next landmark." for t in directions]
    return {"landmarks": landmarks, "directions": directions}


