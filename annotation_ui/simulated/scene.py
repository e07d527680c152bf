"""What the simulated describer can see around a node: the OSM facts of a region's graph folder.

``load_facts(graph_dir)`` reads (and caches) the graph's nodes, street names,
POIs, buildings and trees into local metres; ``things_near(facts, node,
heading)`` lists what stands within ``radius_m`` of a node as :class:`Thing`
records (a named café on the left, a tall white office building ahead, a row
of trees, a four-way crossing), each with the facts a person could read off
the scene and no more: its kind, name, colour, height, floors, side. Street
names never get through: a POI or building whose name holds one is kept
nameless, and every finished text is checked again by the describer.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import shapely

from core.geo import LocalProjection, angle_diff_deg
from pipeline.panoramas._signs import FACADE_PALETTE, facade_looks

RADIUS_M = 40.0
#: POI kinds too small or too common to be the landmark itself; people mention them beside one.
DULL_KINDS = frozenset({
    "bench", "waste_basket", "bicycle_parking", "vending_machine", "parking", "parking_entrance",
    "car_sharing", "recycling", "post_box", "telephone", "atm", "charging_station", "motorcycle_parking",
    "drinking_water", "parking_space", "bicycle_rental", "taxi", "clock", "toilets", "shelter", "waste_disposal",
    "life_ring", "grit_bin", "bollard", "street_lamp",
})
KIND_WORDS = {
    "cafe": "café", "fast_food": "fast-food place", "ice_cream": "ice-cream shop", "bar": "bar", "pub": "pub",
    "restaurant": "restaurant", "bank": "bank", "pharmacy": "pharmacy", "clothes": "clothes shop",
    "supermarket": "supermarket", "convenience": "corner shop", "kiosk": "kiosk", "hotel": "hotel",
    "theatre": "theatre", "cinema": "cinema", "museum": "museum", "artwork": "artwork",
    "place_of_worship": "church", "library": "library", "books": "bookshop", "bakery": "bakery",
    "hairdresser": "hairdresser", "jewelry": "jewellery shop", "shoes": "shoe shop", "optician": "optician",
    "gallery": "gallery", "nightclub": "nightclub", "fountain": "fountain", "attraction": "sight",
    "viewpoint": "viewpoint", "park": "park", "playground": "playground", "department_store": "department store",
    "mobile_phone": "phone shop", "florist": "flower shop", "beauty": "beauty salon", "dentist": "dentist",
    "doctors": "doctor's practice", "school": "school", "university": "university building",
    "post_office": "post office", "embassy": "embassy", "townhall": "town hall", "bench": "bench",
    "bicycle_parking": "bike rack", "parking": "parking lot", "post_box": "post box", "atm": "cash machine",
    "vending_machine": "vending machine", "bicycle_rental": "city-bike station", "taxi": "taxi stand",
    "toilets": "public toilet", "telephone": "phone booth", "recycling": "recycling bins",
    "waste_basket": "rubbish bin", "shelter": "shelter", "charging_station": "charging point",
    "furniture": "furniture shop", "cosmetics": "cosmetics shop", "art": "art shop", "sports": "sports shop",
    "bicycle": "bike shop", "car": "car dealer", "hardware": "hardware store", "toys": "toy shop",
    "gift": "gift shop", "bag": "bag shop", "chemist": "chemist", "fuel": "petrol station",
    "dry_cleaning": "dry cleaner", "laundry": "laundrette", "travel_agency": "travel agency",
    "computer": "computer shop", "electronics": "electronics shop", "music": "music shop",
    "tobacco": "tobacconist", "alcohol": "liquor store", "wine": "wine shop", "butcher": "butcher",
    "tattoo": "tattoo studio", "massage": "massage parlour", "second_hand": "second-hand shop",
    "hostel": "hostel", "guest_house": "guest house", "information": "information board", "memorial": "memorial",
    "monument": "monument", "arts_centre": "arts centre", "community_centre": "community centre",
    "courthouse": "courthouse", "police": "police station", "fire_station": "fire station",
    "marketplace": "market square", "ferry_terminal": "ferry terminal", "bus_station": "bus station",
    "garden": "garden", "pitch": "sports field", "sports_centre": "sports centre", "fitness_centre": "gym",
    "kindergarten": "kindergarten", "college": "college", "clinic": "clinic", "hospital": "hospital",
    "veterinary": "vet", "car_wash": "car wash", "car_rental": "car rental", "casino": "casino",
    "houseware": "housewares shop", "coworking_space": "co-working space", "variety_store": "variety store",
    "interior_decoration": "interior design shop", "deli": "deli", "confectionery": "sweet shop",
}
#: A building's ``building`` tag as people name it (several words for common ones).
BUILDING_WORDS = {
    "apartments": ("apartment building", "block of flats", "apartment block", "residential block"),
    "residential": ("residential building", "house"), "house": ("house", "home"),
    "detached": ("detached house", "house"), "terrace": ("row of terraced houses", "terraced house"),
    "church": ("church",), "cathedral": ("cathedral",), "chapel": ("chapel",),
    "office": ("office building", "office block"), "retail": ("shop building", "store", "retail building"),
    "commercial": ("commercial building", "business building"), "school": ("school", "school building"),
    "university": ("university building", "campus building"), "public": ("public building", "civic building"),
    "kiosk": ("kiosk",), "shed": ("shed",), "tower": ("tower",), "pavilion": ("pavilion",),
    "hotel": ("hotel",), "industrial": ("warehouse", "industrial building"), "warehouse": ("warehouse",),
    "garage": ("garage",), "garages": ("row of garages",), "mixed_use": ("mixed-use building",),
    "museum": ("museum",), "train_station": ("station building",), "station": ("station building",),
    "hospital": ("hospital",), "roof": ("roofed shelter", "canopy"), "block": ("building block",),
    "construction": ("building site",), "atrium": ("glass atrium",), "government": ("government building",),
    "civic": ("civic building",), "stadium": ("stadium",), "parking": ("parking garage",),
    "service": ("service building",), "utility": ("utility building",), "ship": ("moored ship",),
}
_NAMED_COLOURS = {
    "white": (255, 255, 255), "black": (20, 20, 20), "grey": (128, 128, 128), "red": (180, 40, 40),
    "orange": (230, 130, 40), "yellow": (230, 210, 80), "green": (60, 140, 60), "blue": (50, 90, 180),
    "brown": (130, 80, 40), "beige": (225, 205, 165), "pink": (230, 150, 170),
}
_COLOUR_WORDS = set(_NAMED_COLOURS) | {"gray", "cream", "ochre", "dark", "light", "purple", "silver", "gold", "tan",
                                        "maroon"}
#: What people call the renderer's façade colours (pipeline.panoramas._signs.FACADE_PALETTE, in order).
_FACADE_WORDS = (
    ("sand-coloured", "beige", "light brown"), ("cream", "cream-coloured", "pale yellow"),
    ("off-white", "white", "cream"), ("light grey", "grey", "pale grey"), ("salmon-pink", "pink", "pinkish"),
    ("pale green", "sage green", "greenish"), ("brick-red", "red", "reddish-brown"),
    ("white", "white", "bright white"), ("pale blue", "light blue", "bluish-grey"),
    ("brown", "dark brown", "brownish"), ("ochre", "mustard-yellow", "yellow"),
    ("light grey", "bluish-grey", "silver-grey"),
)
_CATEGORY_WORDS = {"shop": "shop", "amenity": "place", "tourism": "sight", "leisure": "park"}
_MAIN_ROADS = frozenset({"motorway", "trunk", "primary", "secondary", "primary_link", "secondary_link", "trunk_link"})
_PED_ROADS = frozenset({"pedestrian", "living_street", "footway"})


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


def _rendered_looks(g: Path, osm_id: np.ndarray, colours: list) -> list[tuple[str, ...] | None]:
    """The façade colour words a worker sees in the rendered panoramas (None per building when not rendered).

    Only for the render provider, whose façade is the ``building:colour`` tag or a stable palette
    pick by OSM id (``pipeline.panoramas._signs.facade_looks``); real imagery shows what it shows.
    """
    summary = g.parent / "panos" / "summary.json"
    try:
        provider = json.loads(summary.read_text()).get("provider") if summary.exists() else None
    except (OSError, ValueError):
        provider = None
    if provider != "render" or not len(osm_id):
        return [None] * len(osm_id)
    rgb, _ = facade_looks(osm_id, colours)
    pal = FACADE_PALETTE[None, :, :]  # (1, 12, 3)
    nearest = np.argmin(((rgb[:, None, :] - pal) ** 2).sum(axis=2), axis=1)  # (n,)
    return [_FACADE_WORDS[k] if k < len(_FACADE_WORDS) else None for k in nearest]


def kind_word(category: str, kind: str) -> str:
    """A POI's kind as people say it: ``café``, ``clothes shop``, ``fast-food place``."""
    if kind in KIND_WORDS:
        return KIND_WORDS[kind]
    if not kind or kind in ("yes", "no", "nan", "None") or not re.fullmatch(r"[a-z_]{2,30}", kind):
        return _CATEGORY_WORDS.get(category, "place")
    return kind.replace("_", " ") + (" shop" if category == "shop" else "")


def side_of(heading: float, bearing: float) -> str:
    """Where ``bearing`` lies for a walker facing ``heading``: ahead, behind, left or right."""
    rel = float(angle_diff_deg(heading, bearing))
    if abs(rel) <= 30:
        return "ahead"
    if abs(rel) >= 150:
        return "behind"
    return "right" if rel > 0 else "left"


# -- the facts ---------------------------------------------------------------------------------
@dataclass
class GraphFacts:
    """What the describer needs from a region's graph, in local metres."""

    lat: np.ndarray
    lon: np.ndarray
    is_intersection: np.ndarray
    degree: np.ndarray
    road: list[str]  # per node: "main", "side" or "ped" (the biggest road meeting there)
    road_minor: list[str | None]  # per node: the smallest road meeting there, when it is another kind
    proj: LocalProjection
    street_names: tuple[str, ...]  # casefolded, longest first
    poi_xy: np.ndarray  # (P, 2)
    poi_kind: list[str]  # the kind word
    poi_name: list[str | None]  # None: unnamed, or named after a street
    poi_dull: np.ndarray  # (P,) bool: a bench or a bike rack, not a landmark on its own
    bld_tree: Any  # shapely STRtree over the building footprints (local metres), or None
    bld_geoms: Any
    bld_colour: list[str | None]
    bld_look: list[tuple[str, ...] | None]  # the rendered façade's colour words, when the region is rendered
    bld_height: np.ndarray
    bld_levels: np.ndarray  # NaN where untagged
    bld_name: list[str | None]
    bld_type: list[str]
    bld_area: np.ndarray  # footprint m2
    bld_elongation: np.ndarray  # long side / short side of the footprint's rotated bounding box
    tree_xy: np.ndarray
    inter_xy: np.ndarray  # (I, 2) the intersections
    inter_degree: np.ndarray
    inter_node: np.ndarray  # (I,) their node ids
    out_bearings: list  # per node: the bearings (degrees) of the roads leaving it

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


def _clean_name(raw, street_names: tuple[str, ...]) -> str | None:
    if raw is None or (isinstance(raw, float) and np.isnan(raw)) or pd.isna(raw):
        return None
    name = re.sub(r"\s+", " ", str(raw)).strip()
    if not name or any(s in name.casefold() for s in street_names):
        return None
    return name


def _node_roads(n_nodes: int, edges: pd.DataFrame) -> tuple[list[str], list[str | None]]:
    """Per node, the biggest kind of road meeting there ("main", "ped", "side"), and the smallest when it differs."""
    hi = np.zeros(n_nodes, dtype=np.int8)  # 0 side, 1 pedestrian, 2 main
    lo = np.full(n_nodes, 2, dtype=np.int8)
    hw = edges["highway"].astype(str).to_numpy() if "highway" in edges else np.full(len(edges), "residential")
    r = np.where(np.isin(hw, list(_MAIN_ROADS)), 2, np.where(np.isin(hw, list(_PED_ROADS)), 1, 0)).astype(np.int8)
    for col in ("u", "v"):
        np.maximum.at(hi, edges[col].to_numpy(np.int64), r)
        np.minimum.at(lo, edges[col].to_numpy(np.int64), r)
    names = ("side", "ped", "main")
    return [names[k] for k in hi], [names[b] if b < a else None for a, b in zip(hi, lo)]


def _footprint_shapes(geoms: list) -> tuple[np.ndarray, np.ndarray]:
    """Footprint area (m2) and elongation (long over short side of the rotated bounding box) per building."""
    if not geoms:
        return np.zeros(0), np.zeros(0)
    arr = np.asarray(geoms, dtype=object)
    area = shapely.area(arr)
    boxes = shapely.oriented_envelope(arr)
    elong = np.ones(len(arr))
    for i, b in enumerate(boxes):
        xy = np.asarray(b.exterior.coords) if b.geom_type == "Polygon" else None
        if xy is not None and len(xy) >= 4:
            a, c = np.hypot(*(xy[1] - xy[0])), np.hypot(*(xy[2] - xy[1]))
            elong[i] = max(a, c) / max(min(a, c), 1.0)
    return np.asarray(area, dtype=float), elong


@dataclass
class _Pois:
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    kind: list[str] = field(default_factory=list)
    name: list[str | None] = field(default_factory=list)
    dull: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def _load_pois(g: Path, proj: LocalProjection, street_names: tuple[str, ...]) -> _Pois:
    pois = _read_geo(g / "pois.parquet")
    if pois is None or not len(pois):
        return _Pois()
    kinds = pois["kind"].astype(str).tolist() if "kind" in pois else ["yes"] * len(pois)
    cats = pois["category"].astype(str).tolist() if "category" in pois else ["amenity"] * len(pois)
    names = [_clean_name(n, street_names) for n in (pois["name"] if "name" in pois else [None] * len(pois))]
    # An unnamed shop or amenity of no particular kind says nothing a walker could look for.
    keep = [i for i, (k, n) in enumerate(zip(kinds, names)) if n or k in KIND_WORDS]
    if not keep:
        return _Pois()
    pts = pois.geometry.iloc[keep].representative_point()
    x, y = proj.to_xy(pts.y.to_numpy(), pts.x.to_numpy())
    return _Pois(xy=np.column_stack([x, y]), kind=[kind_word(cats[i], kinds[i]) for i in keep],
                 name=[names[i] for i in keep], dull=np.array([kinds[i] in DULL_KINDS for i in keep], bool))


@functools.lru_cache(maxsize=8)
def _load_facts_cached(graph_dir: str, mtime: float) -> GraphFacts:
    g = Path(graph_dir)
    nodes = pd.read_parquet(g / "nodes.parquet")
    edges = pd.read_parquet(g / "edges.parquet")
    proj = LocalProjection(float(nodes["lat"].mean()), float(nodes["lon"].mean()))
    names = {str(n).strip().casefold() for n in edges["name"].dropna().unique() if len(str(n).strip()) >= 3} \
        if "name" in edges else set()
    street_names = tuple(sorted(names, key=lambda s: (-len(s), s)))
    pois = _load_pois(g, proj, street_names)

    blds = _read_geo(g / "buildings.parquet")
    n_b = 0 if blds is None else len(blds)
    bld_geoms, bld_tree = [], None
    if n_b:

        def to_local(coords):
            x, y = proj.to_xy(coords[:, 1], coords[:, 0])
            return np.column_stack([x, y])

        bld_geoms = list(shapely.transform(blds.geometry.to_numpy(), to_local))
        bld_tree = shapely.STRtree(bld_geoms)
    area, elongation = _footprint_shapes(bld_geoms)

    def col(name, default):
        return blds[name].tolist() if n_b and name in blds else [default] * n_b

    bld_colour = [None if c is None or pd.isna(c) else str(c) for c in col("colour", None)]

    trees = _read_geo(g / "trees.parquet")
    tree_xy = np.zeros((0, 2))
    if trees is not None and len(trees):
        x, y = proj.to_xy(trees.geometry.y.to_numpy(), trees.geometry.x.to_numpy())
        tree_xy = np.column_stack([x, y])

    lat, lon = nodes["lat"].to_numpy(float), nodes["lon"].to_numpy(float)
    inter = nodes["is_intersection"].to_numpy(bool)
    degree = nodes["degree"].to_numpy(int) if "degree" in nodes else np.where(inter, 3, 2)
    ix, iy = proj.to_xy(lat[inter], lon[inter])
    road, road_minor = _node_roads(len(nodes), edges)
    return GraphFacts(
        lat=lat, lon=lon, is_intersection=inter, degree=degree, road=road, road_minor=road_minor, proj=proj,
        street_names=street_names, poi_xy=pois.xy, poi_kind=pois.kind, poi_name=pois.name, poi_dull=pois.dull,
        bld_tree=bld_tree, bld_geoms=bld_geoms,
        bld_colour=bld_colour, bld_look=_rendered_looks(g, np.asarray(col("osm_id", 0), dtype=np.int64), bld_colour),
        bld_height=np.asarray(col("height_m", 10.0), dtype=float),
        bld_levels=np.asarray([np.nan if v is None or pd.isna(v) else float(v) for v in col("levels", None)]),
        bld_name=[_clean_name(n, street_names) for n in col("name", None)],
        bld_type=[str(t) if t is not None and not pd.isna(t) else "yes" for t in col("building", "yes")],
        bld_area=area, bld_elongation=elongation,
        tree_xy=tree_xy, inter_xy=np.column_stack([ix, iy]) if len(ix) else np.zeros((0, 2)),
        inter_degree=degree[inter], inter_node=np.flatnonzero(inter),
        out_bearings=[list(b) if b is not None else [] for b in nodes["out_bearings"]] if "out_bearings" in nodes
        else [[] for _ in range(len(nodes))],
    )


def load_facts(graph_dir: str | Path) -> GraphFacts:
    """Read (and cache) a graph directory's nodes, street names, POIs, buildings and trees."""
    g = Path(graph_dir)
    nodes = g / "nodes.parquet"
    if not nodes.exists():
        msg = f"{str(nodes)!r} does not exist; run the graph stage first."
        raise FileNotFoundError(msg)
    return _load_facts_cached(str(g.resolve()), nodes.stat().st_mtime)


# -- what stands near a node -----------------------------------------------------------------------
@dataclass
class Thing:
    """Something near a node a person could name: its kind of thing, facts, distance and side."""

    what: str  # "poi", "pois" (several of one kind), "building", "trees", "crossing", "road"
    d_m: float
    side: str  # left, right, ahead, behind, or "" (you stand at it)
    kind: str = ""  # the POI kind word, or the building tag
    name: str | None = None
    colour: str | None = None
    look: tuple[str, ...] | None = None  # the rendered façade's colour words
    height_m: float = 10.0
    levels: float = float("nan")
    count: int = 1
    dull: bool = False
    area_m2: float = 0.0
    elongation: float = 1.0
    corner: bool = False  # a building at a crossing
    ref: str | None = None  # for "road": the nearest named thing further away (what a person would measure from)
    ref_d: float = 0.0
    ref_side: str = ""
    branches: tuple[str, ...] = ()  # for "crossing": where its roads go (left, right, ahead), the way back left out
    weight: float = 1.0  # how likely a person picks it as the landmark


def _bearing(dx: float, dy: float) -> float:
    return float(np.degrees(np.arctan2(dx, dy)) % 360)


def _poi_things(facts: GraphFacts, x: float, y: float, heading: float, radius_m: float) -> list[Thing]:
    if not len(facts.poi_xy):
        return []
    d = np.hypot(facts.poi_xy[:, 0] - x, facts.poi_xy[:, 1] - y)
    near = [int(i) for i in np.argsort(d, kind="stable")[:10] if d[i] <= radius_m]
    out, by_kind = [], {}
    for i in near:
        side = side_of(heading, _bearing(facts.poi_xy[i, 0] - x, facts.poi_xy[i, 1] - y))
        named, dull = facts.poi_name[i] is not None, bool(facts.poi_dull[i])
        weight = (3.0 if named and not dull else 1.2 if not dull else 0.35) / (1.0 + d[i] / 15.0)
        out.append(Thing("poi", float(d[i]), side, kind=facts.poi_kind[i], name=facts.poi_name[i], dull=dull,
                         weight=weight))
        if not dull:
            by_kind.setdefault((facts.poi_kind[i], side), []).append(float(d[i]))
    for (kind, side), ds in by_kind.items():
        if len(ds) >= 2:
            out.append(Thing("pois", min(ds), side, kind=kind, count=len(ds), weight=1.5 / (1.0 + min(ds) / 15.0)))
    return out


def _building_things(facts: GraphFacts, x: float, y: float, heading: float, radius_m: float) -> list[Thing]:
    if facts.bld_tree is None:
        return []
    pt = shapely.Point(x, y)
    idx = facts.bld_tree.query(pt, predicate="dwithin", distance=radius_m)
    ranked = sorted((float(facts.bld_geoms[i].distance(pt)), int(i)) for i in idx)[:3]
    out = []
    for d, i in ranked:
        c = facts.bld_geoms[i].centroid
        side = side_of(heading, _bearing(c.x - x, c.y - y))
        t = Thing("building", d, side, kind=facts.bld_type[i], name=facts.bld_name[i],
                  colour=colour_word(facts.bld_colour[i]), look=facts.bld_look[i], height_m=float(facts.bld_height[i]),
                  levels=float(facts.bld_levels[i]), area_m2=float(facts.bld_area[i]),
                  elongation=float(facts.bld_elongation[i]))
        if len(facts.inter_xy):
            t.corner = bool(np.hypot(facts.inter_xy[:, 0] - c.x, facts.inter_xy[:, 1] - c.y).min()
                            <= 12.0 + np.sqrt(t.area_m2) / 2)
        special = (t.name is not None) + (t.colour is not None) + (t.kind != "yes") + (not np.isnan(t.levels)) + (
            t.height_m >= 20 or t.height_m <= 6)
        t.weight = (0.7 + 0.6 * special) / (1.0 + d / 20.0)
        out.append(t)
    return out


def things_near(facts: GraphFacts, node: int, heading: float, *, radius_m: float = RADIUS_M) -> list[Thing]:
    """What stands within ``radius_m`` of ``node`` for a walker facing ``heading``, nearest first.

    Always at least one thing: the crossing or the road itself when nothing else is near.
    """
    x, y = facts.node_xy(node)
    out = _poi_things(facts, x, y, heading, radius_m) + _building_things(facts, x, y, heading, radius_m)
    if len(facts.tree_xy):
        n_trees = int((np.hypot(facts.tree_xy[:, 0] - x, facts.tree_xy[:, 1] - y) <= radius_m / 2).sum())
        if n_trees >= 3:
            out.append(Thing("trees", radius_m / 3, "", count=n_trees, weight=0.9))
    if len(facts.inter_xy):
        d = np.hypot(facts.inter_xy[:, 0] - x, facts.inter_xy[:, 1] - y)
        k = int(np.argmin(d))
        if d[k] <= 20.0:
            ix, iy = facts.inter_xy[k]
            side = "" if d[k] < 6 else side_of(heading, _bearing(ix - x, iy - y))
            n = int(facts.inter_node[k])
            roads = facts.road[n] + (f"+{facts.road_minor[n]}" if facts.road_minor[n] else "")
            sides = {side_of(heading, float(b)) for b in facts.out_bearings[n]} - {"behind"}
            out.append(Thing("crossing", float(d[k]), side, kind=roads, count=int(facts.inter_degree[k]),
                             branches=tuple(sorted(sides)), weight=0.8))
    if not any(t.weight >= 0.5 for t in out):
        # count: how many things stand within the radius at all (0: an empty stretch).
        road = Thing("road", 0.0, "", kind=facts.road[node], count=len(out), weight=0.5)
        far = [t for t in _poi_things(facts, x, y, heading, 3 * radius_m) if t.name and t.d_m > radius_m]
        if far:
            road.ref, road.ref_d, road.ref_side = far[0].name, far[0].d_m, far[0].side
        out.append(road)
    out.sort(key=lambda t: t.d_m)
    return out
