"""Fetch a region's OpenStreetMap features from an Overpass API server.

One Overpass QL query per tile asks for everything later stages need: the roads
(the city graph), the buildings with their height, level, colour and name tags
(panorama rendering, landmark text), the POIs (``shop``, ``amenity``,
``tourism``, ``leisure``) and the trees. Large areas are split into tiles of at
most ``tile_deg`` degrees on a side, each tile's answer is cached by the sha256
of its query text, and the tiles are merged into one raw Overpass JSON document
with every element once.

Why the HTTP is done here and not by ``overpy.Overpass.query``: overpy's own
HTTP layer sleeps a fixed ``retry_timeout`` between tries and ignores the
``Retry-After`` header the public servers send with 429, treats 502/503 and
dropped connections as fatal, and returns parsed objects only, while the later
stages read raw Overpass JSON. So the request and the retry policy use
``requests``, and each body is handed to ``overpy.Overpass().parse_json`` to
validate it (and to recognise Overpass ``remark`` runtime errors); the raw JSON
elements are what get cached and merged.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import logging
import math
import random
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import overpy
import overpy.exception
import requests
from shapely.geometry import Polygon as ShapelyPolygon
from shapely.geometry import box
from tqdm import tqdm

from core import io as _io
from core.errors import ConfigError, EmptyRegionError, OverpassError
from core.retry import retry_after_s as _retry_after_s

from .artifacts import RegionPaths

if TYPE_CHECKING:
    from .config import RegionConfig

logger = logging.getLogger(__name__)

BBox = tuple[float, float, float, float]  # south, west, north, east (WGS84 degrees)
Polygon = Sequence[tuple[float, float]]  # (lat, lon) vertices of one ring

#: HTTP statuses a busy Overpass server sends that clear up if you wait.
#: 429 = no free query slot for your IP; 502/503/504 = the dispatcher or the
#: reverse proxy in front of it is overloaded (Overpass API wiki, "Commons").
RETRY_STATUSES = frozenset({429, 502, 503, 504})
#: A malformed JSON body is retried this many times before giving up.
MAX_MALFORMED_RETRIES = 2
BACKOFF_BASE_S = 2.0
BACKOFF_MAX_S = 120.0
USER_AGENT = "talk2nav-toolkit/0.1 (pipeline.overpass; +https://wiki.openstreetmap.org/wiki/Overpass_API)"
PUBLIC_INSTANCES = "https://wiki.openstreetmap.org/wiki/Overpass_API#Public_Overpass_API_instances"

#: Elements are written in the order OSM XML uses: nodes, then ways, then relations.
_TYPE_ORDER = {"node": 0, "way": 1, "relation": 2, "area": 3}
#: Overpass wraps each message of its HTML error page in <p><strong ...>Error</strong>: ...</p>.
_HTML_MSG = re.compile(r"<p>\s*<strong[^>]*>(.*?)</p>", re.IGNORECASE | re.DOTALL)
_HTML_TAG = re.compile(r"<[^>]*>")


# --------------------------------------------------------------------------- query


def _fmt(x: float) -> str:
    """Format a coordinate with 7 decimals (about 1 cm), trailing zeros dropped."""
    s = f"{float(x):.7f}".rstrip("0").rstrip(".")
    return "0" if s in {"-0", ""} else s


def _check_bbox(bbox: Sequence[float], *, name: str = "bbox") -> BBox:
    if bbox is None or len(bbox) != 4:
        msg = f"{name} must be (south, west, north, east), got {bbox!r}."
        raise ConfigError(msg)
    s, w, n, e = (float(v) for v in bbox)
    if not (-90 <= s < n <= 90 and -180 <= w < e <= 180):
        msg = f"{name} {tuple(bbox)!r} is not (south, west, north, east) with south < north and west < east."
        raise ConfigError(msg)
    return s, w, n, e


def _check_polygon(polygon: Polygon) -> list[tuple[float, float]]:
    try:
        pts = [(float(lat), float(lon)) for lat, lon in polygon]
    except (TypeError, ValueError) as e:
        msg = f"polygon must be a list of [lat, lon] pairs in degrees, got {polygon!r}."
        raise ConfigError(msg) from e
    if len(pts) > 1 and pts[0] == pts[-1]:
        pts = pts[:-1]  # Overpass closes the ring itself
    bad = [p for p in pts if not (-90 <= p[0] <= 90 and -180 <= p[1] <= 180)]
    if len(pts) < 3 or bad:
        msg = (
            f"polygon must be at least 3 (lat, lon) points in degrees, got {list(polygon)!r}"
            + (f" (out of range: {bad!r})" if bad else "")
            + "."
        )
        raise ConfigError(msg)
    return pts


def polygon_bbox(polygon: Polygon) -> BBox:
    """Return the (south, west, north, east) bounds of a (lat, lon) ring."""
    pts = _check_polygon(polygon)
    lats = [p[0] for p in pts]
    lons = [p[1] for p in pts]
    return min(lats), min(lons), max(lats), max(lons)


def build_query(bbox: BBox | None, *, timeout_s: int, polygon: Polygon | None = None) -> str:
    """Build the Overpass QL query for one tile: roads, buildings, POIs and trees.

    ``bbox`` limits the query to (south, west, north, east); ``polygon`` adds a
    ``poly:"lat lon ..."`` filter. Give either or both. ``out body`` prints the
    matched elements with their tags, then ``>`` recurses down to the nodes of
    every way (and the members of building relations) and ``out skel qt`` prints
    those with their coordinates, so every way can be drawn.
    """
    if bbox is None and polygon is None:
        msg = "build_query needs a bbox or a polygon."
        raise ConfigError(msg)
    if isinstance(timeout_s, bool) or not isinstance(timeout_s, int) or timeout_s < 1:
        msg = f"timeout_s must be a whole number of seconds >= 1, got {timeout_s!r}."
        raise ConfigError(msg)
    area = ""
    if bbox is not None:
        s, w, n, e = _check_bbox(bbox)
        area += f"({_fmt(s)},{_fmt(w)},{_fmt(n)},{_fmt(e)})"
    if polygon is not None:
        ring = " ".join(f"{_fmt(lat)} {_fmt(lon)}" for lat, lon in _check_polygon(polygon))
        area += f'(poly:"{ring}")'
    statements = [
        # Roads. Every highway=* way: the graph stage picks the classes it wants
        # ([network] highway), so changing that never needs a refetch.
        f'way["highway"]{area};',
        # Buildings: closed ways, and multipolygon relations for courtyards and
        # complexes. Their tags carry height, building:levels, building:colour, name.
        f'way["building"]{area};',
        f'relation["building"]{area};',
    ]
    # POIs as nodes (a shop's point) and as ways (a mall's or a park's outline).
    for key in ("shop", "amenity", "tourism", "leisure"):
        statements.append(f'node["{key}"]{area};')
        statements.append(f'way["{key}"]{area};')
    statements.append(f'node["natural"="tree"]{area};')
    body = "\n".join(f"  {st}" for st in statements)
    return f"[out:json][timeout:{timeout_s}];\n(\n{body}\n);\nout body;\n>;\nout skel qt;\n"


def cache_key(query: str) -> str:
    """Return the cache key of a query: the sha256 of its text (no endpoint in it)."""
    return hashlib.sha256(query.encode("utf-8")).hexdigest()


def split_bbox(bbox: BBox, tile_deg: float) -> list[BBox]:
    """Split ``bbox`` into equal tiles of at most ``tile_deg`` degrees on a side.

    Tiles are listed row by row from the south-west corner. Neighbours share
    their border exactly (the same float), the outer edges are the bbox's own,
    so the tiles cover the bbox with no gap and no overlap beyond the borders.
    """
    s, w, n, e = _check_bbox(bbox)
    if isinstance(tile_deg, bool) or not isinstance(tile_deg, (int, float)) or not tile_deg > 0:
        msg = f"tile_deg must be a positive number of degrees, got {tile_deg!r}."
        raise ConfigError(msg)
    lat_edges = _edges(s, n, tile_deg)
    lon_edges = _edges(w, e, tile_deg)
    return [
        (lat_edges[i], lon_edges[j], lat_edges[i + 1], lon_edges[j + 1])
        for i in range(len(lat_edges) - 1)
        for j in range(len(lon_edges) - 1)
    ]


def _edges(lo: float, hi: float, step: float) -> list[float]:
    # round() first so that a span of exactly 3 tiles (0.06 / 0.02 = 2.9999999999999996) is 3, not 4.
    k = max(1, math.ceil(round((hi - lo) / step, 9)))
    # Interior edges are rounded to the 7 decimals the query prints, so the
    # query text (and its cache key) is the same on every machine.
    return [lo] + [round(lo + (hi - lo) * i / k, 7) for i in range(1, k)] + [hi]


def _tile_touches_polygon(tile: BBox, ring: Sequence[tuple[float, float]]) -> bool:
    s, w, n, e = tile
    return ShapelyPolygon([(lon, lat) for lat, lon in ring]).intersects(box(w, s, e, n))


# --------------------------------------------------------------------------- HTTP


def _backoff_s(attempt: int) -> float:
    """Exponential backoff with full jitter: 2 s, 4 s, 8 s ... (capped), times 0.5-1.5."""
    return min(BACKOFF_MAX_S, BACKOFF_BASE_S * 2 ** (attempt - 1)) * (0.5 + random.random())


def _html_messages(text: str) -> list[str]:
    msgs = [" ".join(_HTML_TAG.sub("", m).split()) for m in _HTML_MSG.findall(text)]
    msgs = [m for m in msgs if m]
    if not msgs:
        stripped = " ".join(_HTML_TAG.sub(" ", text).split())
        if stripped:
            msgs = [stripped[:300]]
    return msgs


def _looks_like_html(body: bytes) -> bool:
    head = body[:512].lstrip().lower()
    return head.startswith((b"<!doctype html", b"<html", b"<?xml")) or b"<html" in head


class _Malformed(Exception):
    """A body that is not the Overpass JSON we asked for (retryable a few times)."""


def _advice(remark: str, *, tile_deg: float | None, timeout_s: int | None) -> str:
    low = remark.lower()
    smaller = f" (now {tile_deg}; try {tile_deg / 2:g})" if tile_deg else ""
    if "out of memory" in low:
        return (
            f"Lower [source] tile_deg in the region config{smaller} so each query covers "
            "a smaller area, then run the osm stage again; finished tiles stay cached."
        )
    if "timed out" in low or "timeout" in low:
        longer = f" (now {timeout_s}; try {timeout_s * 2})" if timeout_s else ""
        return (
            f"Lower [source] tile_deg in the region config{smaller}, or raise [source] "
            f"timeout_s{longer}, then run the osm stage again; finished tiles stay cached."
        )
    return "Check the query and the region config, then run the osm stage again."


def _parse_body(body: bytes, *, where: str, tile_deg: float | None, timeout_s: int | None) -> dict:
    """Validate an Overpass JSON body with overpy and return it as a plain dict.

    A runtime-error remark raises OverpassError (not retryable); a body that is
    not Overpass JSON raises _Malformed (retryable).
    """
    if _looks_like_html(body):
        msgs = _html_messages(body.decode("utf-8", "replace"))
        text = "; ".join(msgs) or "(empty page)"
        if "runtime error" in text.lower():
            advice = _advice(text, tile_deg=tile_deg, timeout_s=timeout_s)
            msg = f"Overpass at {where} stopped the query: {text!r}. {advice}"
            raise OverpassError(msg)
        raise _Malformed(f"an HTML page instead of JSON: {text[:300]!r}")
    try:
        data = json.loads(body)
    except (UnicodeDecodeError, ValueError) as e:
        raise _Malformed(f"invalid JSON ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("elements"), list):
        raise _Malformed("JSON without an 'elements' list")
    try:
        overpy.Overpass().parse_json(body)
    except overpy.exception.OverpassRuntimeRemark as e:
        # "runtime remark:" is informational; the elements are complete.
        logger.warning("Overpass at %s remarked: %s", where, e.msg)
    except overpy.exception.OverpassError as e:
        # OverpassRuntimeError ("runtime error: Query ran out of memory ...",
        # "... timed out ...") and unknown remarks: the elements are partial.
        advice = _advice(e.msg, tile_deg=tile_deg, timeout_s=timeout_s)
        msg = f"Overpass at {where} stopped the query: {e.msg!r}. {advice}"
        raise OverpassError(msg) from e
    except (overpy.exception.OverPyException, TypeError, AttributeError, KeyError, ValueError) as e:
        raise _Malformed(f"elements overpy cannot read ({type(e).__name__}: {e})") from e
    return data


@dataclass(frozen=True)
class _Client:
    """How to ask one Overpass server: the session, the retry policy, and the settings its advice names."""

    session: requests.Session
    endpoint: str
    max_retries: int
    sleep: Callable[[float], Any]
    http_timeout_s: float
    tile_deg: float | None
    timeout_s: int | None


def _request_tile(client: _Client, query: str, *, label: str) -> tuple[bytes, dict]:
    """POST one query, retrying what waiting can fix; return (raw body, parsed dict)."""
    session, endpoint, http_timeout_s = client.session, client.endpoint, client.http_timeout_s
    tile_deg, timeout_s, max_retries = client.tile_deg, client.timeout_s, client.max_retries
    where = repr(endpoint)
    attempts = max_retries + 1
    malformed = 0
    last = "no answer"
    for attempt in range(1, attempts + 1):
        retry_after = None
        try:
            resp = session.post(
                endpoint,
                data=query.encode("utf-8"),
                headers={"User-Agent": USER_AGENT, "Content-Type": "text/plain; charset=utf-8"},
                timeout=(min(30.0, http_timeout_s), http_timeout_s),
            )
        except requests.exceptions.Timeout as e:
            last = f"no answer within {http_timeout_s:g} s ({type(e).__name__})"
        except (requests.exceptions.ConnectionError, requests.exceptions.ChunkedEncodingError) as e:
            last = f"connection failed ({type(e).__name__}: {e})"
        except requests.exceptions.RequestException as e:
            msg = f"Cannot send the query to Overpass endpoint {where} ({e}); check [source] endpoint."
            raise OverpassError(msg) from e
        else:
            status = resp.status_code
            if status == 200:
                try:
                    return resp.content, _parse_body(resp.content, where=where, tile_deg=tile_deg, timeout_s=timeout_s)
                except _Malformed as e:
                    malformed += 1
                    last = f"HTTP 200 with {e}"
                    if malformed > MAX_MALFORMED_RETRIES:
                        msg = (
                            f"Overpass at {where} sent a malformed answer {malformed} times for {label} "
                            f"(last: {last}). The server may be misconfigured; try again later or set "
                            f"[source] endpoint to another instance ({PUBLIC_INSTANCES})."
                        )
                        raise OverpassError(msg) from e
            elif status in RETRY_STATUSES:
                last = f"HTTP {status} {resp.reason or ''}".rstrip()
                retry_after = _retry_after_s(resp.headers.get("Retry-After"))
            elif status == 400:
                text = "; ".join(_html_messages(resp.text)) or resp.text[:300]
                msg = (
                    f"Overpass at {where} rejected the query for {label} as invalid (HTTP 400): {text!r}. "
                    "Check [source] bbox and polygon in the region config; if they are right, "
                    "this is a bug in pipeline.overpass.build_query."
                )
                raise OverpassError(msg)
            else:
                text = "; ".join(_html_messages(resp.text)) if resp.text else ""
                msg = (
                    f"Overpass at {where} answered HTTP {status} {resp.reason or ''} for {label}"
                    + (f": {text[:300]!r}" if text else "")
                    + "; check [source] endpoint in the region config."
                )
                raise OverpassError(msg)
        if attempt == attempts:
            break
        wait = _backoff_s(attempt)
        if retry_after is not None:
            wait = max(wait, retry_after)
        logger.info("Overpass %s for %s; retry %d/%d in %.0f s", last, label, attempt, max_retries, wait)
        client.sleep(wait)
    msg = (
        f"Overpass at {where} still failed after {attempts} attempts for {label} (last: {last}). "
        f"The server is busy or unreachable: wait a few minutes and run again (finished tiles stay "
        f"cached), or set [source] endpoint to another instance ({PUBLIC_INSTANCES})."
    )
    raise OverpassError(msg)


# --------------------------------------------------------------------------- cache


def _read_cache(path: Path) -> dict | None:
    """Return a cached tile, or None (a corrupt file is deleted so it is refetched)."""
    try:
        body = gzip.decompress(path.read_bytes())
        data = json.loads(body)
        if not isinstance(data, dict) or not isinstance(data.get("elements"), list):
            raise ValueError("no 'elements' list")
    except FileNotFoundError:
        return None
    except (OSError, EOFError, ValueError, gzip.BadGzipFile) as e:
        logger.warning("Discarding corrupt Overpass cache file %s (%s); fetching it again.", path, e)
        path.unlink(missing_ok=True)
        return None
    return data


# --------------------------------------------------------------------------- merge


def _merge_element(old: dict, new: dict) -> dict:
    # The same element comes back from several tiles, and within one answer both
    # from "out body" (with tags) and from "out skel" (without): keep everything.
    merged = {**old, **new}
    if "tags" in old or "tags" in new:
        merged["tags"] = {**old.get("tags", {}), **new.get("tags", {})}
    return merged


def _sort_key(el: dict) -> tuple[int, int]:
    return _TYPE_ORDER.get(el.get("type"), 9), int(el.get("id", 0))


def _has_roads(elements: list[dict]) -> bool:
    return any(el.get("type") == "way" and "highway" in el.get("tags", {}) for el in elements)


def fetch_overpass(  # noqa: PLR0913  (public keyword-only API: each is a [source] setting or a test seam)
    bbox: BBox | None = None,
    *,
    polygon: Polygon | None = None,
    endpoint: str,
    cache_dir: str | Path | None,
    tile_deg: float,
    timeout_s: int,
    max_retries: int = 6,
    session: requests.Session | None = None,
    sleep: Callable[[float], Any] = time.sleep,
    http_timeout_s: float | None = None,
) -> dict:
    """Fetch roads, buildings, POIs and trees for a bbox or polygon, tile by tile.

    Returns one Overpass JSON document ``{"version", "generator", "osm3s",
    "elements"}`` in which each (type, id) appears once, sorted nodes first, then
    ways, then relations, each by id. Each tile's answer is cached in
    ``cache_dir/<sha256 of the query>.json.gz`` and never fetched again.
    ``http_timeout_s`` is the client's read timeout (default: the server-side
    ``timeout_s`` plus 30 s, so the server's own timeout remark arrives first).
    """
    if polygon is not None:
        ring = _check_polygon(polygon)
        area = _check_bbox(bbox) if bbox is not None else polygon_bbox(ring)
    elif bbox is not None:
        ring = None
        area = _check_bbox(bbox)
    else:
        msg = "fetch_overpass needs [source] bbox = [south, west, north, east] or a polygon."
        raise ConfigError(msg)
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
        msg = f"max_retries must be a whole number >= 0, got {max_retries!r}."
        raise ConfigError(msg)
    tiles = split_bbox(area, tile_deg)
    if ring is not None:
        tiles = [t for t in tiles if _tile_touches_polygon(t, ring)]
    cache = Path(cache_dir) if cache_dir is not None else None
    own_session = session is None
    session = session or requests.Session()
    http_timeout = float(http_timeout_s) if http_timeout_s is not None else float(timeout_s) + 30.0
    client = _Client(session, endpoint, max_retries, sleep, http_timeout, tile_deg, timeout_s)

    by_key: dict[tuple[str, int], dict] = {}
    n_cached = 0
    osm_base = []
    copyright_ = None
    try:
        for i, tile in enumerate(tqdm(tiles, desc="Overpass tiles", unit="tile"), 1):
            label = f"tile {i}/{len(tiles)} {tile!r}"
            query = build_query(tile, timeout_s=timeout_s, polygon=ring)
            key = cache_key(query)
            logger.debug("Overpass query %s for %s:\n%s", key, label, query)
            path = cache / f"{key}.json.gz" if cache is not None else None
            data = _read_cache(path) if path is not None else None
            if data is not None:
                n_cached += 1
            else:
                body, data = _request_tile(client, query, label=label)
                if path is not None:
                    _io.write_bytes(path, gzip.compress(body, mtime=0))
            meta = data.get("osm3s") or {}
            if meta.get("timestamp_osm_base"):
                osm_base.append(meta["timestamp_osm_base"])
            copyright_ = copyright_ or meta.get("copyright")
            for el in data["elements"]:
                k = (el.get("type"), el.get("id"))
                by_key[k] = _merge_element(by_key[k], el) if k in by_key else el
    finally:
        if own_session:
            session.close()

    elements = sorted(by_key.values(), key=_sort_key)
    logger.info(
        "Fetched %s tiles (%s cached): %s elements", f"{len(tiles):,}", f"{n_cached:,}", f"{len(elements):,}"
    )
    shape = f"polygon {list(ring)!r}" if ring is not None else f"bbox {area!r}"
    if not elements or not _has_roads(elements):
        what = "no data at all" if not elements else f"{len(elements):,} elements but no highway=* ways"
        msg = (
            f"Overpass at {endpoint!r} returned {what} for {shape}. Check that [source] bbox is "
            "[south, west, north, east] in degrees (swapped latitude and longitude land in the "
            "ocean) and that it covers mapped streets."
        )
        raise EmptyRegionError(msg)
    out: dict[str, Any] = {"version": 0.6, "generator": "Overpass API", "elements": elements}
    osm3s: dict[str, str] = {}
    if osm_base:
        osm3s["timestamp_osm_base"] = max(osm_base)
    if copyright_:
        osm3s["copyright"] = copyright_
    if osm3s:
        out["osm3s"] = osm3s
    return out


def write_overpass_json(path: str | Path, data: dict) -> None:
    """Write an Overpass JSON document gzipped, atomically and byte-for-byte reproducibly."""
    doc = {**data, "elements": sorted(data["elements"], key=_sort_key)}
    text = json.dumps(doc, sort_keys=True, ensure_ascii=False, separators=(",", ":"))
    _io.write_bytes(path, gzip.compress(text.encode("utf-8"), mtime=0))


def run_osm_stage(cfg: RegionConfig) -> Path:
    """Fetch the region's Overpass data into ``data/<region>/osm/overpass.json.gz``."""
    src = cfg.source
    if src.kind != "overpass":
        msg = f"{cfg._where()}: run_osm_stage fetches from Overpass, but [source] kind is {src.kind!r}."
        raise ConfigError(msg)
    paths = RegionPaths(cfg.out_dir)
    out = paths.overpass_json
    try:
        data = fetch_overpass(
            src.bbox,
            polygon=src.polygon,
            endpoint=src.endpoint,
            cache_dir=paths.overpass_cache,
            tile_deg=src.tile_deg,
            timeout_s=src.timeout_s,
        )
    except (OverpassError, EmptyRegionError, ConfigError) as e:
        msg = f"{cfg._where()}: {e}"
        raise type(e)(msg) from e
    write_overpass_json(out, data)
    return out
