"""The simulated describer: template route descriptions written from OSM facts.

It stands in for the crowd where no crowd can be reached (``make demo``, the load
test). It is never shown to real workers as a suggestion, and every record it
writes says ``source = "simulated"`` and ``platform = "simulated"``.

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
write identical text.

Ways to use it:

- ``describe_route(route, landmarks_record, graph_dir, seed=...)``, a pure function;
- ``run_simulated_crowd(base_url, n_workers=..., seed=...)``, which acts as
  self-hosted workers over HTTP against a running app; and
- ``python -m annotation_ui.simulate --region NAME --base-url http://127.0.0.1:5000``, the same
  crowd pass from the command line (the app labels ``sim-`` workers ``source = simulated``); or
- ``python -m annotation_ui.simulate --region NAME --out data/NAME/crowd/``, which writes
  ``descriptions.jsonl`` directly in the docs/ARTIFACTS.md format (review ``pending``), for
  when no app is running.

The simulated *follower* (:class:`SimFollower`, :func:`run_simulated_followers`)
walks the follow task through the app's step API. It is handed the ground-truth
route by the harness (never by the page) and walks it with noise: wrong turns
at crossings, usually noticed and walked back from, sometimes not, and early
stops. ``--through-app`` runs it after the describers, so ``make demo`` writes
``follows.jsonl`` and a Human-row stand-in, all ``source = simulated``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import hashlib
import html
import http.client
import json
import logging
import random
import re
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence
from urllib.parse import quote, urlencode, urlsplit

import numpy as np
import pandas as pd

from core.geo import LocalProjection, angle_diff_deg, bearing_deg, haversine_m

log = logging.getLogger(__name__)

SOURCE = "simulated"
PLATFORM = "simulated"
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
_COLOUR_WORDS = set(_NAMED_COLOURS) | {"gray", "cream", "ochre", "dark", "light", "purple", "silver", "gold", "tan", "maroon"}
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
    import geopandas as gpd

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
    import shapely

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
        keep = [i for i, n in enumerate(named["name"]) if str(n).strip() and not any(s in str(n).casefold() for s in street_names)]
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
        bld_colour = [None if pd.isna(c) else str(c) for c in blds["colour"]] if "colour" in blds else [None] * len(blds)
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
def _route_geometry(route: Mapping, facts: GraphFacts):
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
    return nodes, cum, np.asarray(headings, dtype=float)


def _describe_directions(positions: Sequence[int], nodes, cum, headings, facts: GraphFacts, rng: random.Random,
                         *, first: bool, goal: str, max_chars: int = 300) -> str:
    """Turn-by-turn text for one sub-route (positions along the route), at most ``max_chars`` long."""
    start, end = int(positions[0]), int(positions[-1])
    legs: list[tuple[float, int, float | None]] = []  # (distance, crossings passed, turn delta at the end)
    leg_start, crossings = start, 0
    for p in range(start + 1, end):
        if not facts.is_intersection[nodes[p]]:
            continue
        delta = float(angle_diff_deg(headings[p - 1], headings[p]))
        if abs(delta) >= TURN_DEG:
            legs.append((cum[p] - cum[leg_start], crossings, delta))
            leg_start, crossings = p, 0
        else:
            crossings += 1
    legs.append((cum[end] - cum[leg_start], crossings, None))

    if first:
        opener = rng.choice(["Start with your back to the starting point and", "From the start,", "Set off and"])
    else:
        opener = None
        if start > 0:
            # The turn at the landmark itself opens this sub-route (the walker stands there).
            delta = float(angle_diff_deg(headings[start - 1], headings[start]))
            if abs(delta) >= TURN_DEG:
                opener = rng.choice(["At the landmark", "From there", "Here"]) + " " + _turn_phrase(delta, rng) + " and"
    verbs = [rng.choice(["walk", "go straight", "continue", "keep going"]) for _ in legs]
    crossing_words = [rng.choice([0, 1]) for _ in legs]
    turns = [_turn_phrase(d, rng) if d is not None else None for _, _, d in legs]
    stop = rng.choice(["and stop at", "until you reach", "and you arrive at"])

    def render(legs_shown, *, terse: bool, rest_m: float | None = None) -> str:
        phrases = []
        for i, (dist, n_cross, _) in enumerate(legs_shown):
            walk = "walk" if (i == 0 and first) or terse else verbs[i]
            text = f"{walk} {metres(dist)}"
            if not terse and n_cross == 1:
                text += [", crossing one intersection", " through one crossing"][crossing_words[i]]
            elif not terse and n_cross > 1:
                text += [f", going straight through {_count_word(n_cross)} intersections",
                         f" past {_count_word(n_cross)} crossings"][crossing_words[i]]
            if turns[i] is not None:
                text += ", then " + turns[i]
            phrases.append(text)
        if rest_m is not None:
            phrases.append(f"follow the road for {metres(rest_m)} more")
        body = ", ".join(phrases)
        if opener:
            body = f"{opener} {body}"
        out = f"{body} {stop} {goal}."
        return out[0].upper() + out[1:]

    text = render(legs, terse=False)
    if len(text) > max_chars:
        text = render(legs, terse=True)
    keep = len(legs) - 1
    while len(text) > max_chars and keep >= 1:
        rest = float(sum(d for d, _, _ in legs[keep:]))
        text = render(legs[:keep], terse=True, rest_m=rest)
        keep -= 1
    if len(text) > max_chars:
        text = f"Follow the route for {metres(cum[end] - cum[start])} {stop} {goal}."
    if len(text) > max_chars:
        text = f"Follow the route for {metres(cum[end] - cum[start])}."[:max_chars]
    return text


def _landmark_candidates(node: int, heading: float, facts: GraphFacts, radius_m: float) -> list[str]:
    """Phrases describing what stands near ``node``, nearest first; none holds a street name."""
    import shapely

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
            words = " ".join(w for w in (size, colour_word(facts.bld_colour[i])) if w) or _NEUTRAL[int(i) % len(_NEUTRAL)]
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
    nodes, cum, headings = _route_geometry(route, facts)
    subs = landmarks_record.get("sub_routes")
    if not subs:
        marks = list(landmarks_record.get("landmarks") or [])
        if len(marks) != 3:
            msg = f"Route {route.get('route_id')!r}: the landmarks record needs sub_routes or 3 landmarks, got {landmarks_record!r}."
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
        directions.append(_describe_directions(sub, nodes, cum, headings, facts, rng, first=(k == 0), goal=goal,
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


# -- the simulated crowd over HTTP ----------------------------------------------------------
class CrowdHTTPError(RuntimeError):
    """The app answered a simulated worker in a way the worker cannot go on from."""


@dataclass
class Response:
    status: int
    headers: dict
    body: bytes
    seconds: float

    @property
    def location(self) -> str | None:
        loc = self.headers.get("location")
        if not loc:
            return None
        parts = urlsplit(loc)
        return parts.path + (f"?{parts.query}" if parts.query else "")

    @property
    def text(self) -> str:
        return self.body.decode("utf-8", "replace")


_TAG_ATTR_RE = re.compile(r'([\w:-]+)(?:\s*=\s*"([^"]*)")?')
_FORM_RE = re.compile(r"<form\b([^>]*)>(.*?)</form>", re.S | re.I)
_INPUT_RE = re.compile(r"<input\b([^>]*)>", re.I)
_TEXTAREA_RE = re.compile(r"<textarea\b([^>]*)>(.*?)</textarea>", re.S | re.I)
_IMG_RE = re.compile(r"<img\b([^>]*)>", re.I)


def _attrs(raw: str) -> dict[str, str]:
    return {k.lower(): html.unescape(v or "") for k, v in _TAG_ATTR_RE.findall(raw)}


@dataclass
class Page:
    """The forms (action, id, fields, radio choices) and images of an app page."""

    forms: list[dict]
    imgs: list[dict]


def parse_page(html_text: str) -> Page:
    """Read the app's own pages (double-quoted attributes) with regular expressions: fast enough for load tests."""
    forms = []
    for m in _FORM_RE.finditer(html_text):
        fa = _attrs(m.group(1))
        f = {"action": fa.get("action", ""), "id": fa.get("id", ""), "fields": {}, "radios": {}}
        body = m.group(2)
        for im in _INPUT_RE.finditer(body):
            a = _attrs(im.group(1))
            if not a.get("name"):
                continue
            if a.get("type") == "radio":
                f["radios"].setdefault(a["name"], []).append(a.get("value", ""))
            else:
                f["fields"][a["name"]] = a.get("value", "")
        for tm in _TEXTAREA_RE.finditer(body):
            a = _attrs(tm.group(1))
            if a.get("name"):
                f["fields"][a["name"]] = html.unescape(tm.group(2))
        forms.append(f)
    return Page(forms=forms, imgs=[_attrs(m.group(1)) for m in _IMG_RE.finditer(html_text)])


def _form(page: Page, *, action_part: str | None = None, form_id: str | None = None) -> dict | None:
    for f in page.forms:
        if form_id is not None and f["id"] == form_id:
            return f
        if action_part is not None and action_part in f["action"]:
            return f
    return None


_ROUTE_DATA_RE = re.compile(r'<script type="application/json" id="route-data">(.*?)</script>', re.S)
_MEDIA_BASE_RE = re.compile(r'data-media-base="([^"]*)"')


class SimWorker:
    """One simulated self-hosted worker driving the app over HTTP, as a browser would.

    ``record(label, seconds, status)`` is called for every request (the load test's
    latency log). ``think(what)`` is called where a person would pause: ``"rank"``
    before a ranking answer, ``"step"`` before each route step, ``"write"`` before
    a route submit. The worker follows the app's own pages and forms; it knows the
    worker URLs only from the redirects and links the app gives it.
    """

    def __init__(self, base_url: str, worker_id: str, *, seed: int, graph_dir: str | Path | None = None,
                 timeout_s: float = 30.0, record=None, think=None, fetch_media: bool = True,
                 cache_media: bool = True):
        parts = urlsplit(base_url)
        if parts.scheme != "http" or not parts.hostname:
            msg = f"The simulated crowd talks plain HTTP to a local app; got base URL {base_url!r}."
            raise ValueError(msg)
        self.host, self.port = parts.hostname, parts.port or 80
        self.worker_id = worker_id
        self.seed = seed
        self.rng = random.Random(f"sim-worker:{seed}:{worker_id}")
        self.graph_dir = graph_dir
        self.timeout_s = timeout_s
        self.record = record or (lambda label, seconds, status: None)
        self.think = think or (lambda what: None)
        self.fetch_media = fetch_media
        # Like a browser cache: each image URL is fetched once (the app sends max-age for images).
        self.cache_media = cache_media
        self._media_cache: dict[str, bytes | None] = {}
        self.replays = 0
        self.replay_bad = 0
        self.ticket: str | None = None
        self.stored: dict[str, list[str]] = {"rank": [], "describe": []}
        # Where the app sent the browser after the last answer, when that is the next task.
        self._next_task: dict[str, str] = {}
        self._conn: http.client.HTTPConnection | None = None

    # -- transport --------------------------------------------------------------------------
    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def request(self, method: str, path: str, *, form: Mapping[str, str] | None = None, label: str = "other",
                headers: Mapping[str, str] | None = None) -> Response:
        body = urlencode(form).encode() if form is not None else None
        hdrs = {"User-Agent": "talk2nav-simulated-worker", "Accept": "text/html"}
        if body is not None:
            hdrs["Content-Type"] = "application/x-www-form-urlencoded"
        hdrs.update(headers or {})
        for attempt in (1, 2):
            if self._conn is None:
                self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
            t0 = time.perf_counter()
            try:
                self._conn.request(method, path, body=body, headers=hdrs)
                resp = self._conn.getresponse()
                data = resp.read()
            except (ConnectionError, http.client.HTTPException, OSError) as e:
                self.close()
                if attempt == 2:
                    self.record(label, time.perf_counter() - t0, 0)
                    msg = f"{method} {path.split('?')[0][:60]} failed: {type(e).__name__}"
                    raise CrowdHTTPError(msg) from e
                continue  # a kept-alive connection the server had closed: reconnect once
            dt_s = time.perf_counter() - t0
            self.record(label, dt_s, resp.status)
            if resp.will_close:
                self.close()
            return Response(resp.status, {k.lower(): v for k, v in resp.getheaders()}, data, dt_s)
        raise AssertionError("unreachable")

    def _expect(self, resp: Response, *codes: int, what: str) -> Response:
        if resp.status not in codes:
            snippet = re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", resp.text))[:200]
            msg = f"Simulated worker {self.worker_id}: {what} answered HTTP {resp.status}: {snippet.strip()}"
            raise CrowdHTTPError(msg)
        return resp

    def _w(self, rest: str = "") -> str:
        return f"/w/{self.ticket}/{rest}"

    # -- flows ------------------------------------------------------------------------------
    def arrive(self, invite_token: str) -> str:
        """Open the invite link; keep the signed ticket the app puts in the worker URLs."""
        r = self._expect(self.request("GET", "/?" + urlencode({"token": invite_token}), label="arrive"), 302, 303,
                         what="the invite link")
        m = re.match(r"^/w/([^/]+)/", r.location or "")
        if not m:
            msg = f"Simulated worker {self.worker_id}: the invite redirected to {r.location!r}, not a worker page."
            raise CrowdHTTPError(msg)
        self.ticket = m.group(1)
        return self.ticket

    def home(self) -> Response:
        return self._expect(self.request("GET", self._w(), label="home"), 200, what="the home page")

    def qualify(self) -> bool:
        """Take the qualification if the home page offers it; return True when the worker may work."""
        page = parse_page(self.home().text)
        start = _form(page, action_part="/qualify")
        if start is None:
            return True  # qualified already, or no qualification in this app
        r = self._expect(self.request("POST", start["action"], form=start["fields"], label="qualify"), 302, 303,
                         what="starting the qualification")
        for _ in range(6):
            loc = r.location or ""
            if "/result" in loc:
                res = self._expect(self.request("GET", loc, label="qualify"), 200, what="the qualification result")
                return "qual-reasons" not in res.text
            page_r = self.request("GET", loc, label="qualify")
            hops = 0
            while page_r.status in (302, 303) and page_r.location and hops < 5:
                loc = page_r.location
                if "/result" in loc:
                    break
                page_r = self.request("GET", loc, label="qualify")
                hops += 1
            if "/result" in loc:
                r = page_r
                continue
            self._expect(page_r, 200, what="the qualification")
            page = parse_page(page_r.text)
            f = _form(page, action_part=loc.split("?")[0])
            if f is None:
                msg = f"Simulated worker {self.worker_id}: no form on the qualification page {loc!r}."
                raise CrowdHTTPError(msg)
            fields = dict(f["fields"])
            if loc.rstrip("/").endswith("/route"):
                fields.update(self._describe_fields(page_r.text, fields))
            else:
                for name, values in f["radios"].items():
                    fields[name] = self._choose_pair(page, name.split("_", 1)[-1], values)
            r = self._expect(self.request("POST", f["action"], form=fields, label="qualify"), 302, 303,
                             what="the qualification answers")
        return False

    def take_task(self, kind: str, *, double_submit: bool = False) -> str:
        """Do one task of ``kind``; return ``"stored"``, ``"none"`` (nothing left) or ``"lost"``.

        ``double_submit`` posts the answer a second time (a double click); the app must
        store nothing more and answer with a redirect (counted in ``replays``/``replay_bad``).
        """
        task_path = self._next_task.pop(kind, None)
        page_r = self.request("GET", task_path, label=f"{kind}_page") if task_path else None
        if page_r is None or page_r.status == 404:  # no next task yet, or it went to someone else meanwhile
            r = self.request("GET", self._w(f"next/{kind}"), label="next")
            if r.status == 200:
                return "none"
            self._expect(r, 302, 303, what=f"asking for a {kind} task")
            task_path = r.location or ""
            if "/task/" not in task_path:
                return "none"  # sent home (for instance, not qualified)
            page_r = self.request("GET", task_path, label=f"{kind}_page")
        self._expect(page_r, 200, what="the task page")
        page = parse_page(page_r.text)
        f = _form(page, form_id="rank-form" if kind == "rank" else "describe-form")
        if f is None:
            msg = f"Simulated worker {self.worker_id}: the {kind} page has no answer form."
            raise CrowdHTTPError(msg)
        fields = dict(f["fields"])
        if kind == "rank":
            choice = self._choose_pair(page, None, ["left", "tie", "right"])
            self.think("rank")
            fields["choice"] = choice
            fields["client_ms"] = str(self.rng.randint(2000, 5000))
        else:
            fields.update(self._describe_fields(page_r.text, fields))
            self.think("write")
        r = self.request("POST", task_path, form=fields, label=f"{kind}_submit")
        if r.status == 409:
            return "lost"
        self._expect(r, 302, 303, what=f"submitting the {kind} task")
        self.stored[kind].append(task_path.rsplit("/", 1)[-1])
        if r.location and "/task/" in r.location:
            self._next_task[kind] = r.location  # the app handed out the next task with this answer
        if kind == "describe" and r.location and "/next/" not in r.location:
            self.request("GET", r.location, label="home")  # the browser follows to the "saved" page
        if double_submit:
            again = self.request("POST", task_path, form=fields, label="replay")
            self.replays += 1
            self.replay_bad += int(again.status not in (302, 303))
        return "stored"

    def finish(self) -> str | None:
        """Press "I am done" on the home page; return where the platform sends the worker."""
        page = parse_page(self.home().text)
        f = _form(page, action_part="/finish")
        if f is None:
            return None
        r = self._expect(self.request("POST", f["action"], form=f["fields"], label="finish"), 302, 303, 200,
                         what="finishing")
        return r.location

    # -- answers ----------------------------------------------------------------------------
    def _media(self, path: str) -> bytes | None:
        if not path:
            return None
        if self.cache_media and path in self._media_cache:
            return self._media_cache[path]
        r = self.request("GET", path, label="media")
        data = r.body if r.status == 200 else None
        if self.cache_media:
            if len(self._media_cache) > 2000:
                self._media_cache.clear()
            self._media_cache[path] = data
        return data

    def _choose_pair(self, page: Page, item_id: str | None, values: list[str]) -> str:
        """Answer a pair like the labelled simulated crowd (ranking.simulate): higher salience wins."""
        imgs = [i for i in page.imgs if i.get("id", "").startswith(("img-left", "img-right"))]
        if item_id is not None:
            imgs = [i for i in imgs if i.get("id", "").endswith(f"-{item_id}")]
        left = next((i["src"] for i in imgs if i.get("id", "").startswith("img-left")), None)
        right = next((i["src"] for i in imgs if i.get("id", "").startswith("img-right")), None)
        if self.fetch_media and left and right:
            a, b = self._media(left), self._media(right)
            sa, sb = _salience_of_bytes(a), _salience_of_bytes(b)
            if sa is not None and sb is not None:
                from ranking.simulate import CrowdConfig

                rule = CrowdConfig()  # the labelled crowd's tie margin, tie rate and flip rate
                if abs(sa - sb) < rule.tie_margin and "tie" in values and self.rng.random() < rule.tie_rate:
                    return "tie"
                best = "left" if sa > sb else "right"
                if self.rng.random() < rule.noise:
                    best = "right" if best == "left" else "left"
                return best if best in values else values[0]
        return self.rng.choice([v for v in values if v != "tie"] or values)

    def _describe_fields(self, html_text: str, fields: Mapping[str, str]) -> dict[str, str]:
        """Step through the route (fetching what the page shows at each step), then write the texts."""
        m = _ROUTE_DATA_RE.search(html_text)
        if not m:
            msg = f"Simulated worker {self.worker_id}: the route page carries no route data."
            raise CrowdHTTPError(msg)
        route = json.loads(m.group(1))
        steps = route["steps"]
        mb = _MEDIA_BASE_RE.search(html_text)
        media_base = html.unescape(mb.group(1)) if mb else ""
        for st in steps[1:]:
            self.think("step")
            if self.fetch_media and media_base:
                for rel in [st.get("pano")] + list((st.get("views") or {}).values()):
                    if rel:
                        self._media(media_base + quote(rel))
        texts = self._texts(route)
        out = {"visited_max": str(len(steps) - 1), "paste_events": "0",
               "client_ms": str(self.rng.randint(120_000, 240_000))}
        chars = 0
        for k, (lm, d) in enumerate(zip(texts["landmarks"], texts["directions"]), 1):
            out[f"landmark_{k}"] = lm
            out[f"direction_{k}"] = d
            chars += len(lm) + len(d)
        # A person types every character and corrects a few.
        out["keystrokes"] = str(chars + self.rng.randint(0, max(1, chars // 8)))
        return out

    def _texts(self, route: Mapping) -> dict[str, list[str]]:
        steps = route["steps"]
        subs = route["sub_routes"]
        rec = {"route_id": route.get("route_id", ""), "nodes": [int(s["node"]) for s in steps],
               "headings_deg": [float(s.get("heading") or 0.0) for s in steps]}
        seed = self.seed * 100_003 + int(hashlib.sha256(self.worker_id.encode()).hexdigest()[:8], 16)
        if self.graph_dir is not None:
            return describe_route(rec, {"sub_routes": subs}, self.graph_dir, seed=seed)
        # No graph at hand: distances from the page's own coordinates, no POIs.
        lat = np.array([s["lat"] for s in steps], float)
        lon = np.array([s["lon"] for s in steps], float)
        cum = np.concatenate([[0.0], np.cumsum(haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:]))])
        rng = random.Random(seed)
        lms, dirs = [], []
        for k, (a, b) in enumerate(subs, 1):
            what = "the destination" if k == len(subs) else f"landmark {k}"
            lms.append(rng.choice(["A plain building front by the pavement", "The corner building with large windows",
                                   "A wide building entrance on the corner"]) + f" at {what}.")
            dirs.append(f"Walk straight {metres(cum[b] - cum[a])} and stop at {what}.")
        return {"landmarks": lms, "directions": dirs}


def _salience_of_bytes(data: bytes | None) -> float | None:
    if not data:
        return None
    try:
        import io

        from PIL import Image

        from ranking.simulate import salience

        with Image.open(io.BytesIO(data)) as im:
            return salience(np.asarray(im.convert("RGB")))
    except Exception:  # an image the simulated eye cannot read: answer without it
        return None


def read_app_secret(data_dir: str | Path | None = None) -> str:
    """Return the app's SECRET_KEY (environment, else the default instance's ``secret_key`` file)."""
    import os

    key = os.environ.get("SECRET_KEY")
    if key:
        return key
    from pipeline.config import DATA_DIR

    inst = Path(os.environ.get("ANNOTATION_UI_INSTANCE") or Path(data_dir or DATA_DIR) / "annotation_ui")
    path = inst / "secret_key"
    if path.exists():
        return path.read_text().strip()
    msg = f"No SECRET_KEY in the environment and no {str(path)!r}; start the app once or set SECRET_KEY."
    raise FileNotFoundError(msg)


def run_simulated_crowd(base_url: str, *, n_workers: int, seed: int, secret: str | None = None,
                        graph_dir: str | Path | None = None, kinds: Sequence[str] = ("rank", "describe"),
                        max_tasks: Mapping[str, int] | None = None, prefix: str = "sim-",
                        fetch_media: bool = True, think=None, parallel: int = 1,
                        finish: bool = True) -> dict:
    """Act as ``n_workers`` self-hosted workers over HTTP: arrive, qualify, do tasks, finish.

    Worker ids are ``<prefix>NNN`` (the app labels ``sim-`` workers ``source = simulated``).
    ``max_tasks`` caps tasks per worker and kind (default: until the app has none left).
    Returns counts: workers, qualified, stored per kind, lost, errors (first few messages).
    """
    from .platforms.selfhosted import make_invite_token

    secret = secret or read_app_secret()
    caps = {k: (max_tasks or {}).get(k, 10**6) for k in kinds}
    summary = {"workers": n_workers, "qualified": 0, "stored": {k: 0 for k in kinds}, "lost": 0, "errors": []}
    lock = threading.Lock()

    def one(i: int) -> None:
        w = SimWorker(base_url, f"{prefix}{i + 1:03d}", seed=seed, graph_dir=graph_dir, fetch_media=fetch_media,
                      think=think)
        try:
            w.arrive(make_invite_token(w.worker_id, secret))
            if not w.qualify():
                return
            with lock:
                summary["qualified"] += 1
            for kind in kinds:
                for _ in range(caps[kind]):
                    res = w.take_task(kind)
                    if res == "none":
                        break
                    with lock:
                        if res == "stored":
                            summary["stored"][kind] += 1
                        else:
                            summary["lost"] += 1
            if finish:
                w.finish()
        except CrowdHTTPError as e:
            with lock:
                summary["errors"].append(str(e))
        finally:
            w.close()

    if parallel <= 1:
        for i in range(n_workers):
            one(i)
    else:
        with ThreadPoolExecutor(max_workers=parallel) as ex:
            list(ex.map(one, range(n_workers)))
    summary["errors"] = summary["errors"][:10]
    log.info("Simulated crowd: %s of %s workers qualified; stored %s", f"{summary['qualified']:,}",
             f"{n_workers:,}", ", ".join(f"{v:,} {k}" for k, v in summary["stored"].items()))
    return summary


# -- the simulated follower ------------------------------------------------------------------
_FOLLOW_DATA_RE = re.compile(r'<script type="application/json" id="follow-data">(.*?)</script>', re.S)


class SimFollower(SimWorker):
    """A labelled stand-in follower: walks follow tasks through the app's step API, as follow.js does.

    It is *not* a model of reading: it is handed the ground-truth route by
    ``oracle(assignment_id) -> (gold nodes, start heading)`` (the harness reads it
    from the app's database; the page never shows it) and walks it with noise,
    so that the Human row, the flags and the export have something to work on:

    - at a crossing it takes a wrong road with probability ``p_wrong``, walks on
      for 1-3 more steps before noticing, then heads back to the route along the
      shortest path and carries on; with probability ``p_lost`` it never notices,
      wanders on (straight on mostly, a random road at crossings) and stops
      somewhere after 5-60 steps, unless the budget ends the walk first;
    - near the goal it stops up to two nodes early with probability ``p_early``;
    - the app's budget ends a walk that strays too far.

    It keeps its own copy of where it stands (the same ``navigation`` step as the
    server) and checks it against the distance the app reports after every step.
    Its workers are ``sim-`` workers, so every walk is stored ``source = simulated``.
    """

    def __init__(self, base_url: str, worker_id: str, *, seed: int, graph_dir: str | Path, oracle,
                 p_wrong: float = 0.12, p_lost: float = 0.2, p_early: float = 0.1, **kw):
        super().__init__(base_url, worker_id, seed=seed, graph_dir=graph_dir, **kw)
        from .navigation import RegionGraph

        g = Path(graph_dir)
        self.graph = RegionGraph(pd.read_parquet(g / "nodes.parquet", columns=["node_id", "lat", "lon"]),
                                 pd.read_parquet(g / "edges.parquet", columns=["u", "v", "length_m", "bearing_deg"]))
        self.oracle = oracle
        self.p_wrong, self.p_lost, self.p_early = p_wrong, p_lost, p_early
        self.stored.setdefault("follow", [])
        self.walks: list[dict] = []  # per walk: assignment, actions, wrong turns, outcome

    def _action_to(self, node: int, heading: float, target: int | None) -> int:
        """The action a person would press to take the road to ``target``: the one pointing along it."""
        bearing = next((b for v, b in self.graph.roads(node) if v == target), None)
        if bearing is None:
            return 0
        rel = (bearing - heading) % 360.0
        for a in sorted(range(8), key=lambda i: abs((i * 45.0 - rel + 180.0) % 360.0 - 180.0)):
            if self.graph.step(node, heading, a).node == target:
                return a
        return 0

    def _back_to_route(self, node: int, gold: list[int], progress: int) -> int | None:
        """The next node on a shortest path from ``node`` back to the route, at or after ``progress``."""
        import heapq

        targets = {n: i for i, n in enumerate(gold) if i >= progress}
        dist, prev, heap = {node: 0.0}, {}, [(0.0, node)]
        while heap:
            d, u = heapq.heappop(heap)
            if u in targets and u != node:
                hop = u
                while prev.get(hop) != node:
                    hop = prev[hop]
                return hop
            if d > dist.get(u, float("inf")) or d > 2000:
                continue
            for v, _ in self.graph.roads(u):
                nd = d + self.graph.length.get((u, v), 0.0)
                if nd < dist.get(v, float("inf")):
                    dist[v], prev[v] = nd, u
                    heapq.heappush(heap, (nd, v))
        return None

    def follow_task(self) -> str:
        """Walk one follow task; return ``"stored"``, ``"none"`` (nothing left) or ``"lost"``."""
        r = self.request("GET", self._w("follow/next"), label="next")
        if r.status == 200:
            return "none"
        self._expect(r, 302, 303, what="asking for directions to follow")
        path = r.location or ""
        if "/follow/" not in path:
            return "none"
        page = self._expect(self.request("GET", path, label="follow_page"), 200, what="the follow page")
        m = _FOLLOW_DATA_RE.search(page.text)
        f = _form(parse_page(page.text), form_id="follow-form")
        if not m or f is None:
            msg = f"Simulated follower {self.worker_id}: the follow page has no walk data or form."
            raise CrowdHTTPError(msg)
        state = json.loads(m.group(1))
        aid = path.rstrip("/").rsplit("/", 1)[-1]
        gold, heading = self.oracle(aid)
        # Seeded by the route, not the (random) assignment id: the same crowd walks the same way.
        rng = random.Random(f"sim-follow:{self.seed}:{self.worker_id}:{gold[0]}:{gold[-1]}:{len(gold)}")
        node, prev_node, progress, wander, walked, lost = gold[0], None, 0, 0, 0.0, None
        log_walk = {"assignment_id": aid, "actions": [], "wrong_turns": 0}
        fields = dict(f["fields"])
        while True:
            if self.fetch_media and state.get("image"):
                self._media(state["image"])
            if lost is None and node in gold[progress:]:
                progress = gold.index(node, progress)
                on_route = True
            else:
                on_route = False
            left = len(gold) - 1 - progress
            if lost is not None:  # never noticed the wrong turn
                lost -= 1
                roads = self.graph.roads(node)
                ahead = [v for v, _ in roads if v != prev_node]
                action = 8 if lost <= 0 else self._action_to(
                    node, heading, rng.choice(ahead) if len(roads) >= 3 and ahead else None)
            elif on_route and (left == 0 or (left <= 2 and rng.random() < self.p_early / 2)):
                action = 8
            elif on_route:
                target = gold[progress + 1]
                roads = [v for v, _ in self.graph.roads(node)]
                if len(roads) >= 3 and rng.random() < self.p_wrong:
                    others = [v for v in roads if v not in (target, prev_node)]
                    if others:
                        target = rng.choice(others)
                        wander = rng.randint(1, 3)
                        log_walk["wrong_turns"] += 1
                        if rng.random() < self.p_lost:
                            lost = rng.randint(5, 60)
                action = self._action_to(node, heading, target)
            elif wander > 0:
                wander -= 1
                action = 0
            else:
                action = self._action_to(node, heading, self._back_to_route(node, gold, progress))
            self.think("step")
            form = dict(fields, action=str(action), step_no=str(state["step_no"]),
                        client_ts_ms=str(int(time.time() * 1000)), view_drags=str(rng.randint(0, 3)))
            resp = self.request("POST", path + "/step", form=form, label="follow_step",
                                headers={"Accept": "application/json"})
            if resp.status == 409:
                return "lost"
            self._expect(resp, 200, what="a follow step")
            data = json.loads(resp.text)
            log_walk["actions"].append(action)
            if data.get("done"):
                self.request("GET", data["redirect"], label="home")
                log_walk["stopped_by"] = data.get("stopped_by")
                self.walks.append(log_walk)
                self.stored["follow"].append(aid)
                return "stored"
            move = self.graph.step(node, heading, action)
            prev_node, node, heading = node, move.node, move.heading_deg
            walked += move.length_m
            if abs(walked - float(data["walked_m"])) > 1.0:
                msg = (f"Simulated follower {self.worker_id}: the app says {data['walked_m']} m walked, "
                       f"its own count {walked:.1f} m; the two graphs differ.")
                raise CrowdHTTPError(msg)
            state = data


def run_simulated_followers(base_url: str, *, n_workers: int, seed: int, graph_dir: str | Path, oracle,
                            secret: str | None = None, prefix: str = "sim-", parallel: int = 1,
                            fetch_media: bool = True, think=None, finish: bool = True, **follower_kw) -> dict:
    """Act as ``n_workers`` simulated followers: arrive, qualify if asked, walk follow tasks until none are left.

    Returns counts: workers, qualified, stored, lost, wrong turns, errors (first few messages).
    """
    from .platforms.selfhosted import make_invite_token

    secret = secret or read_app_secret()
    summary = {"workers": n_workers, "qualified": 0, "stored": 0, "lost": 0, "wrong_turns": 0, "errors": []}
    lock = threading.Lock()

    def one(i: int) -> None:
        w = SimFollower(base_url, f"{prefix}{i + 1:03d}", seed=seed, graph_dir=graph_dir, oracle=oracle,
                        fetch_media=fetch_media, think=think, **follower_kw)
        try:
            w.arrive(make_invite_token(w.worker_id, secret))
            if not w.qualify():
                return
            with lock:
                summary["qualified"] += 1
            while True:
                res = w.follow_task()
                if res == "none":
                    break
                with lock:
                    summary["stored" if res == "stored" else "lost"] += 1
            with lock:
                summary["wrong_turns"] += sum(x["wrong_turns"] for x in w.walks)
            if finish:
                w.finish()
        except CrowdHTTPError as e:
            with lock:
                summary["errors"].append(str(e))
        finally:
            w.close()

    if parallel <= 1:
        for i in range(n_workers):
            one(i)
    else:
        with ThreadPoolExecutor(max_workers=parallel) as ex:
            list(ex.map(one, range(n_workers)))
    summary["errors"] = summary["errors"][:10]
    log.info("Simulated followers: %s of %s workers qualified; walked %s instructions (%s wrong turns taken)",
             f"{summary['qualified']:,}", f"{n_workers:,}", f"{summary['stored']:,}", f"{summary['wrong_turns']:,}")
    return summary


def app_oracle(app):
    """Return ``oracle(assignment_id) -> (gold nodes, start heading)`` reading the app's database (the harness's view)."""
    def oracle(aid: str):
        from .models import Assignment

        s = app.extensions["t2n_db"]["sessionmaker"]()
        try:
            a = s.get(Assignment, aid)
            p = a.item.payload
            return [int(x) for x in p["gold"]], float(p["start_heading"])
        finally:
            s.close()

    return oracle


# -- the direct writer (no app) ---------------------------------------------------------------
def simulated_records(routes: Sequence[Mapping], landmarks: Sequence[Mapping], graph_dir: str | Path, *,
                      seed: int, workers_per_route: int = 3, n_workers: int = 10,
                      now: dt.datetime | None = None) -> list[dict]:
    """Return descriptions.jsonl records (docs/ARTIFACTS.md), all marked simulated, review pending."""
    by_id = {r["route_id"]: r for r in routes}
    now = now or dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    out = []
    for rec in landmarks:
        route = by_id.get(rec["route_id"])
        if route is None:
            continue
        for k in range(workers_per_route):
            wseed = seed * 1000 + k
            pick = hashlib.sha256(f"{seed}:{rec['route_id']}:{k}".encode()).hexdigest()
            worker = f"sim-{int(pick, 16) % n_workers + 1:03d}"
            text = describe_route(route, rec, graph_dir, seed=wseed)
            rng = random.Random(f"times:{seed}:{rec['route_id']}:{k}")
            time_s = round(rng.uniform(120, 260), 1)
            submitted = now - dt.timedelta(seconds=len(out) * 7)
            started = submitted - dt.timedelta(seconds=time_s)
            n_chars = sum(len(t) for t in text["landmarks"] + text["directions"])
            aid = f"sim-{rec['route_id']}-{k}"
            out.append({
                "description_id": f"desc-{aid}",
                "assignment_id": aid,
                "route_id": rec["route_id"],
                "worker_id": worker,
                "platform": PLATFORM,
                "source": SOURCE,
                "landmarks": text["landmarks"],
                "directions": text["directions"],
                "started_at": started.isoformat(),
                "submitted_at": submitted.isoformat(),
                "time_s": time_s,
                "keystrokes": n_chars + rng.randint(0, n_chars // 10),
                "paste_events": 0,
                "review": "pending",
                "feedback": None,
            })
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--region", required=True, help="region name (reads data/<region>/)")
    p.add_argument("--out", default=None, help="output folder (default data/<region>/crowd/)")
    p.add_argument("--data-dir", default=None, help="data folder (default: the pipeline's data/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers-per-route", type=int, default=3)
    p.add_argument("--n-workers", type=int, default=10, help="size of the simulated worker pool")
    p.add_argument("--base-url", default=None,
                   help="act as self-hosted workers over HTTP against the app running here (e.g. http://127.0.0.1:5000) "
                        "instead of writing descriptions.jsonl; the app's SECRET_KEY signs the invites")
    p.add_argument("--max-rank", type=int, default=None, help="with --base-url: ranking tasks per worker (default all)")
    p.add_argument("--max-describe", type=int, default=None, help="with --base-url: routes per worker (default all)")
    p.add_argument("--through-app", action="store_true",
                   help="start the app in-process on a free local port, import and publish the region, let the "
                        "simulated workers describe every route through it over HTTP, then follow the stored "
                        "descriptions (--followers), then export the app's descriptions.jsonl, follows.jsonl and "
                        "follows_summary.json to --out (what `make demo` runs)")
    p.add_argument("--followers", type=int, default=1,
                   help="with --through-app: simulated followers per followed description (0: no follow pass)")
    p.add_argument("--follows-per-route", type=int, default=1,
                   help="with --through-app: descriptions of each route that are followed (0: all)")


def main(argv: list[str] | None = None) -> int:
    from core.io import read_jsonl, write_jsonl
    from pipeline.config import DATA_DIR

    p = argparse.ArgumentParser(prog="python -m annotation_ui.simulate", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    root = Path(args.data_dir) if args.data_dir else DATA_DIR
    region = root / args.region
    out = Path(args.out) if args.out else region / "crowd"
    if args.through_app:
        try:
            return _crowd_pass_through_app(args.region, out, n_workers=args.n_workers, seed=args.seed,
                                           followers=args.followers, follows_per_route=args.follows_per_route or None)
        except (ValueError, FileNotFoundError, CrowdHTTPError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if args.base_url:
        caps = {k: v for k, v in (("rank", args.max_rank), ("describe", args.max_describe)) if v is not None}
        try:
            summary = run_simulated_crowd(args.base_url, n_workers=args.n_workers, seed=args.seed,
                                          secret=read_app_secret(root),
                                          graph_dir=(region / "graph") if (region / "graph" / "nodes.parquet").exists() else None,
                                          max_tasks=caps)
        except (ValueError, FileNotFoundError, CrowdHTTPError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(summary, indent=2))
        return 0 if not summary["errors"] else 1
    try:
        routes = read_jsonl(region / "routes.jsonl")
        landmarks = read_jsonl(region / "landmarks.jsonl")
        records = simulated_records(routes, landmarks, region / "graph", seed=args.seed,
                                    workers_per_route=args.workers_per_route, n_workers=args.n_workers)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n = write_jsonl(out / "descriptions.jsonl", records)
    log.info("Wrote %s simulated descriptions of %s routes to %s", f"{n:,}", f"{len(landmarks):,}", out / "descriptions.jsonl")
    return 0


def _crowd_pass_through_app(region: str, out: Path, *, n_workers: int, seed: int, followers: int = 1,
                            follows_per_route: int | None = 1) -> int:
    """Run the labelled simulated crowd through a real app on a local socket, then export.

    The app uses the region's own database (``data/<region>/crowd/annotations.db``
    unless DATABASE_URL says otherwise), so `make serve` afterwards shows these
    submissions to the requester. First the describers write every route; then,
    with ``followers`` > 0, follow items are made from the stored descriptions
    (the first ``follows_per_route`` of each route; None: all) and the simulated
    followers walk them (never a route they described; no images fetched, to stay quick).
    ``descriptions.jsonl``, ``follows.jsonl`` and ``follows_summary.json`` are
    copied to ``out``: the ranking judgements of the demo come from ``simulate-rank``.
    """
    import os
    import shutil
    import tempfile

    from werkzeug.serving import make_server

    from . import create_app
    from . import export as export_mod
    from . import importer
    from .cli import import_and_publish, make_follow_items, reward_for

    os.environ.setdefault("REGION", region)
    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request is noise here
    logging.getLogger("alembic").setLevel(logging.WARNING)  # its plugin and context lines too
    app = create_app()
    with app.app_context():
        s = app.extensions["t2n_db"]["sessionmaker"]()
        try:
            from .models import Item

            import sqlalchemy as sa

            have = s.scalar(sa.select(sa.func.count()).select_from(Item))
        finally:
            s.close()
        if not have:  # the importer logs its own summary lines
            import_and_publish(region, publish=True, workers=None)
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    base = f"http://127.0.0.1:{server.server_port}"
    follow = {"stored": 0, "wrong_turns": 0, "errors": []}
    try:
        graph_dir = app.config["DATA_DIR"]
        graph = Path(graph_dir) / region / "graph"
        has_graph = (graph / "nodes.parquet").exists()
        summary = run_simulated_crowd(base, n_workers=n_workers, seed=seed, secret=app.config["SECRET_KEY"],
                                      graph_dir=graph if has_graph else None, kinds=("describe",), parallel=2)
        if followers > 0 and has_graph and not summary["errors"]:
            with app.app_context():
                s = app.extensions["t2n_db"]["sessionmaker"]()
                try:
                    make_follow_items(s, region, per_route=follows_per_route)  # the importer logs its summary
                    importer.publish(s, region=region, kind="follow", workers_per_item=followers,
                                     reward_cents=reward_for("follow"))
                    s.commit()
                finally:
                    s.close()
            follow = run_simulated_followers(base, n_workers=n_workers, seed=seed, graph_dir=graph,
                                             oracle=app_oracle(app), secret=app.config["SECRET_KEY"], parallel=2,
                                             fetch_media=False)
    finally:
        server.shutdown()
        thread.join(timeout=10)
    errors = summary["errors"] + follow["errors"]
    if errors:
        msg = f"the simulated crowd hit errors in the app: {errors[:3]}"
        raise CrowdHTTPError(msg)
    names = ("descriptions.jsonl", "follows.jsonl", "follows_summary.json")
    with app.app_context(), tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        s = app.extensions["t2n_db"]["sessionmaker"]()
        try:
            counts = export_mod.export(s, tmp, region=region, write_empty=True)
        finally:
            s.close()
        out.mkdir(parents=True, exist_ok=True)
        # follows first, descriptions last: descriptions.jsonl is the file Make looks at.
        for name in names[::-1]:
            shutil.copyfile(Path(tmp) / name, out / f".{name}.tmp")
            os.replace(out / f".{name}.tmp", out / name)
    rows = [r for r in json.loads((out / "follows_summary.json").read_text())["rows"] if r["level"] == "all"]
    row = "; ".join(f"{r['source']}: SPL {100 * r['spl']:.1f}%, NE {r['ne_m']:,.1f} m, SR {100 * r['success']:.1f}%"
                    for r in rows) or "no walks"
    log.info("Simulated crowd pass through the app: %s workers qualified, %s route descriptions stored, %s walks "
             "(%s wrong turns); exported %s descriptions and %s follows (source = simulated) -> %s; Human-row "
             "stand-in: %s", f"{summary['qualified']:,}", f"{summary['stored']['describe']:,}",
             f"{follow['stored']:,}", f"{follow['wrong_turns']:,}", f"{counts['descriptions']:,}",
             f"{counts['follows']:,}", out, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
