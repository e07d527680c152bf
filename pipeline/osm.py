"""Read OpenStreetMap data from any supported source into one small in-memory model.

Supported inputs: ``.osm`` and ``.osm.bz2`` (OSM XML), ``.osm.pbf`` (through
pyrosm), and Overpass ``[out:json]`` responses (``.json``, ``.json.gz``). The
``osm`` stage resolves a region's source (the bundled pyrosm extract, one or
several local files, or Overpass) and records which files the later stages read.
Several files (a roads extract and a buildings extract, say) are read as one:
their elements are merged by (type, id) before any feature is taken from them.
"""

from __future__ import annotations

import bz2
import contextlib
import gzip
import io
import json
import logging
import math
import re
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from shapely.geometry import Polygon

from core.errors import ConfigError, EmptyRegionError, InputFileError
from core.io import write_json

from .artifacts import RegionPaths
from .config import RegionConfig
from .overpass import run_osm_stage

log = logging.getLogger(__name__)

#: POI keys kept for the renderer and the landmark descriptions (OSM wiki Map features).
POI_KEYS = ("shop", "amenity", "tourism", "leisure")
#: Storey height used when only ``building:levels`` is tagged (a common OSM convention).
METRES_PER_LEVEL = 3.0
#: Height of a building with neither ``height`` nor ``building:levels``.
DEFAULT_BUILDING_HEIGHT_M = 10.0

SUFFIXES = (".osm", ".osm.bz2", ".osm.pbf", ".pbf", ".json", ".json.gz")


@dataclass
class RoadWay:
    """One highway way: its vertex keys (OSM node ids) and coordinates, in order."""

    way_id: int
    refs: np.ndarray  # int64 OSM node ids
    lat: np.ndarray
    lon: np.ndarray
    tags: dict


@dataclass
class OSMExtract:
    """Everything later stages need from OSM: roads plus the features the renderer draws."""

    roads: list[RoadWay]
    buildings: pd.DataFrame  # osm_id, ring (list of (lon, lat)), tags
    pois: pd.DataFrame  # osm_id, lat, lon, category, kind, name, brand
    trees: pd.DataFrame  # osm_id, lat, lon
    source: str = ""
    meta: dict = field(default_factory=dict)


def _suffix(path: Path) -> str:
    name = path.name.lower()
    for s in sorted(SUFFIXES, key=len, reverse=True):
        if name.endswith(s):
            return s
    return path.suffix.lower()


def load_osm(path: str | Path | Sequence[str | Path]) -> OSMExtract:
    """Read one OSM file, or several merged into one extract; raise ``InputFileError`` on a bad file.

    Several files are merged by (type, id): OSM XML and Overpass JSON elements
    before any feature is taken from them (so a way in one file may use nodes of
    another), ``.osm.pbf`` files feature by feature.
    """
    files = [Path(path)] if isinstance(path, (str, Path)) else [Path(p) for p in path]
    if not files:
        raise InputFileError("No OSM file given; pass at least one .osm, .osm.pbf or .json(.gz) file.")
    for p in files:
        _check_file(p)
    if len(files) == 1:
        ext = _load_one(files[0])
    else:
        ext = _load_many(files)
    if not ext.roads:
        what = repr(str(files[0])) if len(files) == 1 else "none of " + ", ".join(repr(str(p)) for p in files)
        msg = (
            f"{what} holds no highway ways, so there is no road graph to build; "
            "check the bbox or the query (it must ask for way[highway])."
        )
        raise EmptyRegionError(msg)
    return ext


def _check_file(path: Path) -> None:
    if not path.exists():
        msg = f"OSM file {str(path)!r} does not exist; run `make osm` or pass an existing file."
        raise InputFileError(msg)
    if path.stat().st_size == 0:
        msg = f"OSM file {str(path)!r} is empty; delete it and fetch it again (`make osm`)."
        raise InputFileError(msg)
    if _suffix(path) not in SUFFIXES:
        msg = f"Unknown OSM file type {str(path)!r}; use one of {', '.join(SUFFIXES)}."
        raise InputFileError(msg)


def _is_pbf(path: Path) -> bool:
    return _suffix(path) in (".osm.pbf", ".pbf")


def _read_elements(path: Path) -> list[dict]:
    """The elements of an OSM XML or Overpass JSON file, in Overpass JSON shape."""
    if _suffix(path) in (".json", ".json.gz"):
        return _read_overpass_json(path)
    return _read_osm_xml(path)


def _load_one(path: Path) -> OSMExtract:
    if _is_pbf(path):
        return _load_pbf(path)
    return _extract_from_elements(_read_elements(path), str(path))


def _load_many(files: list[Path]) -> OSMExtract:
    """Merge several files: element files by (type, id), then PBF extracts feature by feature."""
    parts: list[OSMExtract] = []
    element_files = [p for p in files if not _is_pbf(p)]
    if element_files:
        merged = merge_elements([_read_elements(p) for p in element_files])
        parts.append(_extract_from_elements(merged, " + ".join(str(p) for p in element_files)))
    parts.extend(_load_pbf(p) for p in files if _is_pbf(p))
    ext = parts[0] if len(parts) == 1 else _merge_extracts(parts)
    ext.source = " + ".join(str(p) for p in files)
    ext.meta["files"] = [str(p) for p in files]
    return ext


def merge_elements(element_lists: Sequence[list[dict]]) -> list[dict]:
    """Merge Overpass-style element lists so that each (type, id) appears once, in first-seen order.

    Where an element is in several lists, the one with the higher ``version``
    wins when both carry one (OSM's edit counter); otherwise their fields are
    combined, a later file's winning, and their tags are united, so that a way
    printed with tags in one extract and bare (``out skel``) in another keeps both.
    """
    by_key: dict[tuple[str, int], dict] = {}
    for elements in element_lists:
        for el in elements:
            key = (el.get("type"), el.get("id"))
            old = by_key.get(key)
            if old is None:
                by_key[key] = el
            elif "version" in old and "version" in el and old["version"] != el["version"]:
                by_key[key] = el if el["version"] > old["version"] else old
            else:
                merged = {**old, **el}
                if "tags" in old or "tags" in el:
                    merged["tags"] = {**(old.get("tags") or {}), **(el.get("tags") or {})}
                by_key[key] = merged
    return list(by_key.values())


def _merge_extracts(parts: list[OSMExtract]) -> OSMExtract:
    """Concatenate extracts, dropping a road, footprint, POI or tree that an earlier part already has."""
    seen: set[tuple[int, tuple[int, ...]]] = set()
    roads = []
    for ext in parts:
        for w in ext.roads:
            key = (w.way_id, tuple(w.refs.tolist()))
            if key not in seen:
                seen.add(key)
                roads.append(w)

    def cat(name: str, keys: list[str]) -> pd.DataFrame:
        df = pd.concat([getattr(e, name) for e in parts], ignore_index=True)
        return df[~df[keys].astype(str).duplicated()].reset_index(drop=True)

    return OSMExtract(
        roads=roads,
        buildings=cat("buildings", ["osm_id", "ring"]),
        pois=cat("pois", ["osm_id", "category"]),
        trees=cat("trees", ["osm_id"]),
    )


# --------------------------------------------------------------------------- parsing


def _read_overpass_json(path: Path) -> list[dict]:
    opener = gzip.open if path.name.lower().endswith(".gz") else open
    try:
        with opener(path, "rt", encoding="utf-8") as fh:
            doc = json.load(fh)
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as e:
        msg = f"{str(path)!r} is not a readable Overpass JSON file ({e}); fetch it again."
        raise InputFileError(msg) from e
    if not isinstance(doc, dict) or not isinstance(doc.get("elements"), list):
        msg = f"{str(path)!r} has no 'elements' list, so it is not an Overpass [out:json] response."
        raise InputFileError(msg)
    remark = doc.get("remark", "")
    if remark and "error" in remark.lower():
        msg = f"{str(path)!r} is an Overpass error response ({remark.strip()!r}); refetch with smaller tiles."
        raise InputFileError(msg)
    return doc["elements"]


def _read_osm_xml(path: Path) -> list[dict]:
    """Parse OSM XML into Overpass-JSON-shaped element dicts (streaming)."""
    opener = bz2.open if path.name.lower().endswith(".bz2") else open
    elements: list[dict] = []
    try:
        with opener(path, "rb") as fh:
            current: dict | None = None
            for event, el in ET.iterparse(fh, events=("start", "end")):
                tag = el.tag
                if event == "start":
                    if tag in ("node", "way", "relation"):
                        a = el.attrib
                        current = {"type": tag, "id": int(a["id"]), "tags": {}}
                        if tag == "node":
                            current["lat"] = float(a["lat"])
                            current["lon"] = float(a["lon"])
                        elif tag == "way":
                            current["nodes"] = []
                        else:
                            current["members"] = []
                    elif current is not None:
                        if tag == "tag":
                            current["tags"][el.attrib["k"]] = el.attrib.get("v", "")
                        elif tag == "nd":
                            current["nodes"].append(int(el.attrib["ref"]))
                        elif tag == "member":
                            a = el.attrib
                            current["members"].append(
                                {"type": a.get("type"), "ref": int(a.get("ref", 0)), "role": a.get("role", "")}
                            )
                elif tag in ("node", "way", "relation"):
                    if current is not None:
                        elements.append(current)
                    current = None
                    el.clear()
    except (OSError, EOFError, ET.ParseError, KeyError, ValueError) as e:
        msg = f"{str(path)!r} is not a readable OSM XML file ({e}); check the download or re-export it."
        raise InputFileError(msg) from e
    if not elements:
        msg = f"{str(path)!r} holds no OSM nodes or ways; export the area again."
        raise InputFileError(msg)
    return elements


def _extract_from_elements(elements: list[dict], source: str) -> OSMExtract:
    """Split Overpass-style elements into roads, buildings, POIs and trees."""
    coords, ways = _index_elements(elements)
    roads, way_buildings, way_pois, missing_refs = _way_features(ways, coords)
    node_pois, trees, relation_buildings = _node_and_relation_features(elements, ways, coords)
    if missing_refs:
        log.debug("%s: %d road vertices had no coordinates and were skipped", source, missing_refs)
    return OSMExtract(
        roads=roads,
        buildings=pd.DataFrame(way_buildings + relation_buildings, columns=["osm_id", "ring", "tags"]),
        pois=pd.DataFrame(way_pois + node_pois, columns=["osm_id", "lat", "lon", "category", "kind", "name", "brand"]),
        trees=pd.DataFrame(trees, columns=["osm_id", "lat", "lon"]),
        source=source,
    )


def _index_elements(elements: list[dict]) -> tuple[dict[int, tuple[float, float]], dict[int, dict]]:
    """Return every node's (lat, lon) and every way by id."""
    coords: dict[int, tuple[float, float]] = {}
    ways: dict[int, dict] = {}
    for el in elements:
        t = el.get("type")
        if t == "node" and "lat" in el:
            coords[el["id"]] = (el["lat"], el["lon"])
        elif t == "way":
            ways[el["id"]] = el
            # Overpass `out geom` inlines coordinates instead of separate nodes.
            geom = el.get("geometry")
            if geom and el.get("nodes") and len(geom) == len(el["nodes"]):
                for ref, g in zip(el["nodes"], geom):
                    if g:
                        coords.setdefault(ref, (g["lat"], g["lon"]))
    return coords, ways


def _known_refs(way: dict, coords: dict) -> list[int]:
    """The way's node refs that have coordinates, in order."""
    return [r for r in way.get("nodes", []) if r in coords]


def _footprint(osm_id: int, refs: list[int], coords: dict, tags: dict) -> dict | None:
    """A building row for a closed ring of refs (rings are (lon, lat)), or None for an open way."""
    if len(refs) >= 4 and refs[0] == refs[-1]:
        return {"osm_id": osm_id, "ring": [(coords[r][1], coords[r][0]) for r in refs], "tags": tags}
    return None


def _poi_category(tags: dict) -> str | None:
    return next((k for k in POI_KEYS if k in tags), None)


def _way_features(ways: dict[int, dict], coords: dict) -> tuple[list[RoadWay], list[dict], list[dict], int]:
    """Roads, building footprints and POIs drawn as ways; plus how many road vertices had no coordinates."""
    roads: list[RoadWay] = []
    buildings: list[dict] = []
    pois: list[dict] = []
    missing_refs = 0
    for wid, w in ways.items():
        tags = w.get("tags") or {}
        if not tags:  # an untagged way (a relation member printed by `out skel`) is no feature itself
            continue
        refs = _known_refs(w, coords)
        if "highway" in tags:
            missing_refs += len(w.get("nodes", [])) - len(refs)
            if len(refs) >= 2:
                ll = np.array([coords[r] for r in refs], dtype=float)
                roads.append(RoadWay(wid, np.array(refs, dtype=np.int64), ll[:, 0], ll[:, 1], tags))
        row = _footprint(wid, refs, coords, tags) if "building" in tags else None
        if row is not None:
            buildings.append(row)
        cat = _poi_category(tags)
        if cat is not None and refs:
            ll = np.array([coords[r] for r in refs], dtype=float)
            pois.append(_poi_row(wid, ll[:, 0].mean(), ll[:, 1].mean(), tags, cat))
    return roads, buildings, pois, missing_refs


def _node_and_relation_features(elements: list[dict], ways: dict[int, dict],
                                coords: dict) -> tuple[list[dict], list[dict], list[dict]]:
    """POIs and trees drawn as nodes, and the footprints of multipolygon building relations."""
    pois: list[dict] = []
    trees: list[dict] = []
    buildings: list[dict] = []
    for el in elements:
        t = el.get("type")
        tags = el.get("tags") or {}
        if t == "node" and tags and "lat" in el:
            cat = _poi_category(tags)
            if cat is not None:
                pois.append(_poi_row(el["id"], el["lat"], el["lon"], tags, cat))
            if tags.get("natural") == "tree":
                trees.append({"osm_id": el["id"], "lat": el["lat"], "lon": el["lon"]})
        elif t == "relation" and "building" in tags and tags.get("type") == "multipolygon":
            buildings.extend(_multipolygon_footprints(el, tags, ways, coords))
    return pois, trees, buildings


def _multipolygon_footprints(rel: dict, tags: dict, ways: dict[int, dict], coords: dict) -> list[dict]:
    """A multipolygon building: each closed outer member way is a footprint."""
    rows = []
    for m in rel.get("members", []):
        w = ways.get(m.get("ref")) if m.get("type") == "way" else None
        if w is None or m.get("role") not in ("outer", ""):
            continue
        row = _footprint(rel["id"], _known_refs(w, coords), coords, {**(w.get("tags") or {}), **tags})
        if row is not None:
            rows.append(row)
    return rows


def _poi_row(osm_id: int, lat: float, lon: float, tags: dict, cat: str) -> dict:
    return {
        "osm_id": int(osm_id),
        "lat": float(lat),
        "lon": float(lon),
        "category": cat,
        "kind": tags.get(cat),
        "name": tags.get("name") or None,
        "brand": tags.get("brand") or None,
    }


def _load_pbf(path: Path) -> OSMExtract:
    """Read a ``.osm.pbf`` with pyrosm (the fast, well-kept PBF reader for Python)."""
    try:
        import pyrosm
    except ImportError as e:  # pragma: no cover - pyrosm is a core dependency
        msg = "Reading .osm.pbf needs pyrosm; install the project with `make install`."
        raise InputFileError(msg) from e

    try:
        # pyrosm prints its timing lines to stdout; keep the CLI output to our summary lines.
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            osm = pyrosm.OSM(str(path))
            _, edges = osm.get_network(network_type="all", nodes=True)
            buildings = osm.get_buildings()
            pois = osm.get_pois(custom_filter={k: True for k in POI_KEYS})
            trees = osm.get_data_by_custom_criteria(
                custom_filter={"natural": ["tree"]}, keep_nodes=True, keep_ways=False, keep_relations=False
            )
    except Exception as e:  # pyrosm raises bare exceptions on corrupt input
        msg = f"{str(path)!r} is not a readable OSM PBF file ({type(e).__name__}: {e}); download it again."
        raise InputFileError(msg) from e
    roads: list[RoadWay] = []
    if edges is not None and len(edges):
        extra_cols = [c for c in ("highway", "oneway", "name", "junction") if c in edges.columns]
        for row in edges.itertuples(index=False):
            tags = {c: getattr(row, c) for c in extra_cols if isinstance(getattr(row, c), str)}
            raw = getattr(row, "tags", None)
            if isinstance(raw, str) and raw:
                try:
                    tags = {**json.loads(raw), **tags}
                except json.JSONDecodeError:
                    pass
            xy = np.asarray(row.geometry.coords)
            roads.append(
                RoadWay(
                    int(row.id),
                    np.array([int(row.u), int(row.v)], dtype=np.int64),
                    np.array([xy[0, 1], xy[-1, 1]]),
                    np.array([xy[0, 0], xy[-1, 0]]),
                    tags,
                )
            )
    bld_rows = []
    if buildings is not None:
        for row in buildings.itertuples(index=False):
            tags = _row_tags(row, ("building", "building:levels", "height", "building:colour", "name"))
            for poly in _polygons(row.geometry):
                bld_rows.append({"osm_id": int(row.id), "ring": list(poly.exterior.coords), "tags": tags})
    poi_rows = []
    if pois is not None:
        for row in pois.itertuples(index=False):
            tags = _row_tags(row, (*POI_KEYS, "name", "brand"))
            cat = next((k for k in POI_KEYS if tags.get(k)), None)
            if cat is None:
                continue
            pt = row.geometry.representative_point()
            poi_rows.append(_poi_row(int(row.id), pt.y, pt.x, tags, cat))
    tree_rows = []
    if trees is not None:
        for row in trees.itertuples(index=False):
            pt = row.geometry.representative_point()
            tree_rows.append({"osm_id": int(row.id), "lat": pt.y, "lon": pt.x})
    return OSMExtract(
        roads=roads,
        buildings=pd.DataFrame(bld_rows, columns=["osm_id", "ring", "tags"]),
        pois=pd.DataFrame(poi_rows, columns=["osm_id", "lat", "lon", "category", "kind", "name", "brand"]),
        trees=pd.DataFrame(tree_rows, columns=["osm_id", "lat", "lon"]),
        source=str(path),
    )


def _row_tags(row, keys) -> dict:
    tags = {}
    raw = getattr(row, "tags", None)
    if isinstance(raw, str) and raw:
        try:
            tags.update(json.loads(raw))
        except json.JSONDecodeError:
            pass
    elif isinstance(raw, dict):
        tags.update(raw)
    d = row._asdict()
    for k in keys:
        v = d.get(k, d.get(k.replace(":", "_")))
        if isinstance(v, str) and v:
            tags[k] = v
    return tags


def _polygons(geom):
    if geom is None or geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [geom]
    if geom.geom_type == "MultiPolygon":
        return list(geom.geoms)
    return []


# --------------------------------------------------------------------------- features


_NUM = re.compile(r"^\s*(-?\d+(?:[.,]\d+)?)\s*(m|meters?|metres?|ft|feet|')?\s*$", re.I)


def parse_height_m(value) -> float | None:
    """Parse an OSM ``height`` value ("12", "12.5 m", "40 ft") into metres, or None."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    m = _NUM.match(str(value))
    if not m:
        return None
    h = float(m.group(1).replace(",", "."))
    if m.group(2) and m.group(2).lower() in ("ft", "feet", "'"):
        h *= 0.3048
    return h if 0 < h < 1000 else None


def parse_levels(value) -> float | None:
    """Parse ``building:levels`` ("4", "3.5", "2;3") into a positive number, or None."""
    if value is None:
        return None
    first = str(value).split(";")[0].strip().replace(",", ".")
    try:
        v = float(first)
    except ValueError:
        return None
    return v if 0 < v < 300 else None


def buildings_frame(ext: OSMExtract):
    """Return the buildings as a GeoDataFrame with resolved heights (see docs/ARTIFACTS.md)."""
    import geopandas as gpd

    rows = []
    for r in ext.buildings.itertuples(index=False):
        tags = r.tags or {}
        try:
            poly = Polygon(r.ring)
        except ValueError:
            continue
        if not poly.is_valid:
            poly = poly.buffer(0)
            if poly.is_empty or poly.geom_type != "Polygon":
                continue
        h = parse_height_m(tags.get("height"))
        levels = parse_levels(tags.get("building:levels"))
        if h is not None:
            src = "height"
        elif levels is not None:
            h, src = levels * METRES_PER_LEVEL, "levels"
        else:
            h, src = DEFAULT_BUILDING_HEIGHT_M, "default"
        rows.append(
            {
                "osm_id": int(r.osm_id),
                "geometry": poly,
                "height_m": float(h),
                "height_source": src,
                "levels": levels,
                "colour": tags.get("building:colour") or None,
                "name": tags.get("name") or None,
                "building": tags.get("building") or "yes",
            }
        )
    cols = ["osm_id", "geometry", "height_m", "height_source", "levels", "colour", "name", "building"]
    df = pd.DataFrame(rows, columns=cols)
    return gpd.GeoDataFrame(df, geometry="geometry", crs="EPSG:4326")


def points_frame(df: pd.DataFrame):
    """Turn a frame with ``lat``/``lon`` columns into a GeoDataFrame of Points."""
    import geopandas as gpd

    geom = gpd.points_from_xy(df["lon"].astype(float), df["lat"].astype(float))
    out = df.drop(columns=["lat", "lon"]).copy()
    return gpd.GeoDataFrame(out, geometry=geom, crs="EPSG:4326")


# --------------------------------------------------------------------------- the stage


def resolve_sources(cfg: RegionConfig) -> list[Path]:
    """Return the local OSM files of a region (one, or several for ``paths``), fetching through Overpass if needed."""
    src = cfg.source
    if src.kind == "bundled":
        import pyrosm

        try:
            return [Path(pyrosm.get_data(src.dataset, update=False))]
        except ValueError as e:
            msg = f"{cfg._where()} [source] dataset {src.dataset!r} is not a pyrosm dataset ({e})."
            raise ConfigError(msg) from e
    if src.kind == "file":
        names = [("path", src.path)] if src.paths is None else [(f"paths[{i}]", q) for i, q in enumerate(src.paths)]
        files = []
        for setting, name in names:
            p = Path(name).expanduser()
            if not p.is_absolute() and cfg.path is not None:
                p = cfg.path.parent / p
            p = p.resolve()  # one spelling per file: the duplicate check and the record name the real file
            if not p.exists():
                msg = f"{cfg._where()} [source] {setting} {str(p)!r} does not exist; fix the path."
                raise InputFileError(msg)
            if p not in files:
                files.append(p)
        return files
    return [Path(run_osm_stage(cfg))]


def resolve_source(cfg: RegionConfig) -> Path:
    """Return the region's one local OSM file (see :func:`resolve_sources` for a region with several)."""
    files = resolve_sources(cfg)
    if len(files) != 1:
        msg = f"{cfg._where()} [source] lists {len(files)} files; read them with resolve_sources()."
        raise ConfigError(msg)
    return files[0]


def record_source(cfg: RegionConfig) -> list[Path]:
    """Resolve the region's OSM files and record them in ``osm/source.json`` for the later stages; return them.

    ``path`` is the first file (what a reader of one file expects), ``paths`` every file in order.
    """
    files = resolve_sources(cfg)
    sizes = [p.stat().st_size for p in files]
    write_json(RegionPaths(cfg.out_dir).osm_source, {
        "region": cfg.name, "kind": cfg.source.kind, "path": str(files[0]), "paths": [str(p) for p in files],
        "bytes": sum(sizes), "files": [{"path": str(p), "bytes": n} for p, n in zip(files, sizes)],
    })
    log.info("OSM source for %s: %s (%s, %s bytes)", cfg.name, " + ".join(str(p) for p in files),
             cfg.source.kind, f"{sum(sizes):,}")
    return files


def recorded_sources(paths: RegionPaths, *, region: str) -> list[Path]:
    """Return the OSM files the osm stage recorded in ``osm/source.json`` (``paths``, else the older ``path``)."""
    src = paths.osm_source
    if not src.exists():
        msg = f"{str(src)!r} does not exist; run `make osm REGION={region}` first or pass --osm FILE."
        raise InputFileError(msg)
    try:
        rec = json.loads(src.read_text(encoding="utf-8"))
        files = [Path(q) for q in rec.get("paths") or [rec["path"]]]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        msg = (f"{str(src)!r} is not a readable osm stage record ({type(e).__name__}: {e}); "
               f"rerun `make osm REGION={region}`.")
        raise InputFileError(msg) from e
    return files
