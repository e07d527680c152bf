"""The Overpass client against a local server that really speaks HTTP on 127.0.0.1."""

from __future__ import annotations

import datetime as dt
import email.utils
import gzip
import json
import math
import types

import _overpass_server as srv
import pytest
import requests
from hypothesis import given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from core.errors import ConfigError, EmptyRegionError, OverpassError
from pipeline import config as config_mod
from pipeline import overpass
from pipeline.config import RegionConfig, SourceConfig

needs_shared = pytest.mark.skipif(
    not srv.SHARED_OSM.is_dir(), reason=f"recorded OSM data not found at {srv.SHARED_OSM} (../shared is absent)"
)

BBOX = (60.16, 24.93, 60.17, 24.95)


class Sleeps(list):
    """A fake time.sleep that records what it was asked to wait."""

    def __call__(self, seconds):
        self.append(seconds)


def tiny_doc(way_id: int = 10, lat0: float = 60.165, tags: dict | None = None) -> dict:
    """A small Overpass answer: one residential road of two nodes."""
    return {
        "version": 0.6,
        "generator": "Overpass API",
        "osm3s": {"timestamp_osm_base": "2024-01-01T00:00:00Z", "copyright": "ODbL"},
        "elements": [
            {"type": "way", "id": way_id, "nodes": [1, 2],
             "tags": tags or {"highway": "residential", "name": "Testikatu"}},
            {"type": "node", "id": 1, "lat": lat0, "lon": 24.94},
            {"type": "node", "id": 2, "lat": lat0 + 0.001, "lon": 24.941},
        ],
    }


def fetch(stub, tmp_path, **kw):
    kw.setdefault("tile_deg", 1.0)
    kw.setdefault("timeout_s", 25)
    kw.setdefault("sleep", Sleeps())
    kw.setdefault("cache_dir", tmp_path / "cache")
    return overpass.fetch_overpass(kw.pop("bbox", BBOX), endpoint=stub.url, **kw)


# --------------------------------------------------------------------------- query


def test_query_asks_for_roads_buildings_pois_and_trees():
    q = overpass.build_query(BBOX, timeout_s=90)
    stmts = srv.parse_query(q)
    found = {(s["type"], s["key"], s["value"]) for s in stmts}
    expected = {("way", "highway", None), ("way", "building", None), ("relation", "building", None)}
    expected |= {(t, k, None) for k in ("shop", "amenity", "tourism", "leisure") for t in ("node", "way")}
    expected |= {("node", "natural", "tree")}
    assert expected <= found
    assert all(s["bbox"] == pytest.approx(BBOX) for s in stmts)
    assert srv.settings(q) == {"out": "json", "timeout": "90"}
    outs = [line.strip() for line in q.split(";") if line.strip()]
    # Tags of the matches, then recurse down so every way's nodes come back with coordinates.
    assert outs[-3:] == ["out body", ">", "out skel qt"]


def test_query_polygon_filter():
    ring = ((40.70, -74.02), (40.80, -73.93), (40.75, -73.90))
    q = overpass.build_query(None, timeout_s=180, polygon=ring)
    stmts = srv.parse_query(q)
    assert len(stmts) == 12
    for s in stmts:
        assert s["bbox"] is None
        assert s["poly"] == [pytest.approx(p) for p in ring]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"bbox": None}, "build_query needs a bbox or a polygon."),
        ({"bbox": (60.2, 24.9, 60.1, 25.0)}, "bbox (60.2, 24.9, 60.1, 25.0) is not (south, west, north, east)"),
        ({"bbox": BBOX, "timeout_s": 0}, "timeout_s must be a whole number of seconds >= 1, got 0."),
        ({"bbox": None, "polygon": ((1, 2), (3, 4))}, "polygon must be at least 3 (lat, lon) points"),
        ({"bbox": None, "polygon": ((1, 2, 3), (3, 4), (5, 6))}, "polygon must be a list of [lat, lon] pairs"),
        ({"bbox": None, "polygon": ((1, 2), (3, 4), (95, 6))}, "(out of range: [(95.0, 6.0)])"),
    ],
)
def test_query_rejects_bad_input(kwargs, message):
    kwargs.setdefault("timeout_s", 60)
    bbox = kwargs.pop("bbox")
    with pytest.raises(ConfigError) as e:
        overpass.build_query(bbox, **kwargs)
    assert message in str(e.value)


# --------------------------------------------------------------------------- tiling


@hsettings(max_examples=200, deadline=None)
@given(
    s=st.floats(-80, 79),
    w=st.floats(-179, 178),
    dlat=st.floats(0.001, 1.0),
    dlon=st.floats(0.001, 1.0),
    tile=st.floats(0.005, 0.5),
)
def test_tiles_cover_bbox_exactly(s, w, dlat, dlon, tile):
    bbox = (s, w, s + dlat, w + dlon)
    tiles = overpass.split_bbox(bbox, tile)
    lat_edges = sorted({t[0] for t in tiles} | {t[2] for t in tiles})
    lon_edges = sorted({t[1] for t in tiles} | {t[3] for t in tiles})
    # Outer edges are the bbox's own floats.
    assert (lat_edges[0], lon_edges[0], lat_edges[-1], lon_edges[-1]) == bbox
    # A full grid: every (row, column) cell once, so no gap and no double cover.
    assert len(tiles) == (len(lat_edges) - 1) * (len(lon_edges) - 1)
    assert len(set(tiles)) == len(tiles)
    cells = {(t[0], t[1]) for t in tiles}
    assert cells == {(a, b) for a in lat_edges[:-1] for b in lon_edges[:-1]}
    for t in tiles:
        assert t[0] < t[2] and t[1] < t[3]
        assert lat_edges[lat_edges.index(t[0]) + 1] == t[2]  # neighbours share the border exactly
        assert lon_edges[lon_edges.index(t[1]) + 1] == t[3]
        assert t[2] - t[0] <= tile + 1e-6 and t[3] - t[1] <= tile + 1e-6
    # And no more tiles than needed.
    assert len(lat_edges) - 1 == max(1, math.ceil(round((bbox[2] - bbox[0]) / tile, 9)))
    assert len(lon_edges) - 1 == max(1, math.ceil(round((bbox[3] - bbox[1]) / tile, 9)))


def test_tiles_of_exact_multiple():
    tiles = overpass.split_bbox((40.70, -74.02, 40.76, -73.96), 0.02)
    assert len(tiles) == 9
    assert tiles[0] == (40.70, -74.02, 40.72, -74.0)
    assert tiles[-1] == (40.74, -73.98, 40.76, -73.96)


def test_small_bbox_is_one_tile():
    assert overpass.split_bbox(BBOX, 0.5) == [BBOX]


@pytest.mark.parametrize(
    ("tile_deg", "message"),
    [(0, "tile_deg must be a positive number of degrees, got 0."), (-0.1, "got -0.1."), ("0.1", "got '0.1'.")],
)
def test_tiles_reject_bad_tile_deg(tile_deg, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("(", r"\(")):
        overpass.split_bbox(BBOX, tile_deg)


# --------------------------------------------------------------------------- retries


def test_429_honours_retry_after_seconds(tmp_path):
    sleeps = Sleeps()
    with srv.OverpassStub([srv.status(429, b"rate_limited", headers={"Retry-After": "7"}), srv.ok(tiny_doc())]) as s:
        out = fetch(s, tmp_path, sleep=sleeps)
    assert len(s.queries) == 2
    assert len(sleeps) == 1 and sleeps[0] >= 7
    assert {(e["type"], e["id"]) for e in out["elements"]} == {("node", 1), ("node", 2), ("way", 10)}


def test_429_honours_retry_after_http_date(tmp_path, monkeypatch):
    from core import retry as _retry

    now = dt.datetime(2026, 3, 1, 12, 0, 0, tzinfo=dt.timezone.utc)

    class Frozen(dt.datetime):
        """The retry helper's clock, stopped at ``now``: the wait is exact however slow this machine is."""

        @classmethod
        def now(cls, tz=None):
            return now.astimezone(tz) if tz else now.replace(tzinfo=None)

    monkeypatch.setattr(_retry, "dt", types.SimpleNamespace(datetime=Frozen, timezone=dt.timezone))
    sleeps = Sleeps()
    when = email.utils.format_datetime(now + dt.timedelta(seconds=60), usegmt=True)
    with srv.OverpassStub([srv.status(429, headers={"Retry-After": when}), srv.ok(tiny_doc())]) as s:
        fetch(s, tmp_path, sleep=sleeps)
    assert sleeps == [60.0]  # the date's 60 s, not the 1-3 s backoff of a first retry


@pytest.mark.parametrize("code", [502, 503, 504])
def test_gateway_errors_are_retried_with_growing_backoff(tmp_path, code):
    sleeps = Sleeps()
    script = [srv.status(code, b"<html><body>Gateway Timeout</body></html>")] * 3 + [srv.ok(tiny_doc())]
    with srv.OverpassStub(script) as s:
        out = fetch(s, tmp_path, sleep=sleeps)
    assert len(s.queries) == 4 and len(out["elements"]) == 3
    assert len(sleeps) == 3
    # Exponential with jitter in [0.5, 1.5): 2 s, 4 s, 8 s nominal.
    for k, wait in enumerate(sleeps):
        nominal = overpass.BACKOFF_BASE_S * 2**k
        assert 0.5 * nominal <= wait < 1.5 * nominal


def test_gives_up_after_max_retries_naming_endpoint_and_status(tmp_path):
    sleeps = Sleeps()
    with srv.OverpassStub(default=srv.status(504, b"busy")) as s:
        with pytest.raises(OverpassError) as e:
            fetch(s, tmp_path, sleep=sleeps, max_retries=3)
    assert len(s.queries) == 4 and len(sleeps) == 3
    msg = str(e.value)
    assert repr(s.url) in msg and "after 4 attempts" in msg and "last: HTTP 504" in msg
    assert not list((tmp_path / "cache").glob("*"))


def test_connection_dropped_mid_body_is_retried(tmp_path):
    with srv.OverpassStub([srv.drop(tiny_doc()), srv.ok(tiny_doc())]) as s:
        out = fetch(s, tmp_path)
    assert len(s.queries) == 2 and len(out["elements"]) == 3


def test_connection_refused_is_retried_then_reported(tmp_path):
    with srv.OverpassStub() as s:
        url = s.url
    sleeps = Sleeps()
    with pytest.raises(OverpassError, match=r"after 3 attempts .*connection failed"):
        overpass.fetch_overpass(
            BBOX, endpoint=url, cache_dir=None, tile_deg=1.0, timeout_s=5, max_retries=2, sleep=sleeps
        )
    assert len(sleeps) == 2


def test_read_timeout_is_retried(tmp_path):
    with srv.OverpassStub([srv.slow(1.5, srv.ok(tiny_doc())), srv.ok(tiny_doc())]) as s:
        out = fetch(s, tmp_path, http_timeout_s=0.3)
    assert len(s.queries) == 2 and len(out["elements"]) == 3


def test_malformed_json_is_retried_a_couple_of_times(tmp_path):
    bad = srv.ok(b'{"version": 0.6, "elements": [{"type": "node", "id": 1, "lat": 60.1')
    with srv.OverpassStub([bad, bad, srv.ok(tiny_doc())]) as s:
        out = fetch(s, tmp_path)
    assert len(s.queries) == 3 and len(out["elements"]) == 3


def test_malformed_json_gives_a_clear_error(tmp_path):
    bad = srv.ok(b"not json at all")
    with srv.OverpassStub(default=bad) as s:
        with pytest.raises(OverpassError) as e:
            fetch(s, tmp_path)
    assert len(s.queries) == overpass.MAX_MALFORMED_RETRIES + 1
    assert "sent a malformed answer 3 times" in str(e.value) and "invalid JSON" in str(e.value)


def test_html_400_page_is_reported_without_retry(tmp_path):
    with srv.OverpassStub(default=srv.status(400, srv.HTML_400)) as s:
        with pytest.raises(OverpassError) as e:
            fetch(s, tmp_path)
    assert len(s.queries) == 1
    msg = str(e.value)
    assert "rejected the query" in msg and "HTTP 400" in msg
    assert 'Error: line 3: parse error: Unknown type "wya"' in msg
    assert "<p>" not in msg


@pytest.mark.parametrize(
    ("text", "advice"),
    [
        (srv.REMARK_OOM, "Lower [source] tile_deg in the region config (now 0.5; try 0.25)"),
        (srv.REMARK_TIMEOUT, "or raise [source] timeout_s (now 25; try 50)"),
    ],
)
def test_runtime_error_remark_stops_with_advice(tmp_path, text, advice):
    partial = tiny_doc()["elements"]
    with srv.OverpassStub(default=srv.remark(text, partial)) as s:
        with pytest.raises(OverpassError) as e:
            fetch(s, tmp_path, tile_deg=0.5)
    assert len(s.queries) == 1  # waiting does not help; no retry
    assert text in str(e.value) and advice in str(e.value)
    assert not list((tmp_path / "cache").glob("*"))  # a partial answer is never cached


def test_informational_remark_is_accepted(tmp_path, caplog):
    doc = {**tiny_doc(), "remark": "runtime remark: Timeout is 25 and maxsize is 536870912."}
    with srv.OverpassStub([srv.ok(doc)]) as s:
        out = fetch(s, tmp_path)
    assert len(out["elements"]) == 3
    assert "remarked" in caplog.text


@pytest.mark.parametrize(
    ("elements", "what"),
    [
        ([], "returned no data at all for bbox (60.16, 24.93, 60.17, 24.95)"),
        ([{"type": "node", "id": 5, "lat": 60.165, "lon": 24.94, "tags": {"natural": "tree"}}],
         "returned 1 elements but no highway=* ways for bbox"),
    ],
)
def test_bbox_without_roads_raises_empty_region(tmp_path, elements, what):
    with srv.OverpassStub([srv.ok({"version": 0.6, "elements": elements})]) as s:
        with pytest.raises(EmptyRegionError) as e:
            fetch(s, tmp_path)
    assert what in str(e.value) and "[south, west, north, east]" in str(e.value)


def test_other_status_is_not_retried(tmp_path):
    with srv.OverpassStub(default=srv.status(403, b"<html><body>Forbidden</body></html>")) as s:
        with pytest.raises(OverpassError, match=r"answered HTTP 403 .*Forbidden.*check \[source\] endpoint"):
            fetch(s, tmp_path)
    assert len(s.queries) == 1


# --------------------------------------------------------------------------- cache and tiles


def test_second_fetch_is_served_from_cache(tmp_path, caplog):
    caplog.set_level("INFO", logger="pipeline.overpass")
    with srv.OverpassStub(default=srv.ok(tiny_doc())) as s:
        first = fetch(s, tmp_path, tile_deg=0.005)
    assert "Fetched 8 tiles (0 cached): 3 elements" in caplog.messages
    n_tiles = len(overpass.split_bbox(BBOX, 0.005))
    assert n_tiles == 8 and len(s.queries) == n_tiles
    files = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert files == sorted(f"{overpass.cache_key(q)}.json.gz" for q in s.queries)
    with srv.OverpassStub() as s2:  # answers nothing
        second = overpass.fetch_overpass(
            BBOX, endpoint=s2.url, cache_dir=tmp_path / "cache", tile_deg=0.005, timeout_s=25
        )
    assert s2.queries == []
    assert second == first
    assert "Fetched 8 tiles (8 cached): 3 elements" in caplog.messages
    assert not any("out body" in m for m in caplog.messages)  # query bodies only at DEBUG


def test_cache_key_ignores_endpoint(tmp_path):
    with srv.OverpassStub(default=srv.ok(tiny_doc())) as s:
        fetch(s, tmp_path)
    with srv.OverpassStub() as other:
        overpass.fetch_overpass(BBOX, endpoint=other.url, cache_dir=tmp_path / "cache", tile_deg=1.0, timeout_s=25)
    assert other.queries == []


def test_corrupt_cache_file_is_refetched(tmp_path, caplog):
    with srv.OverpassStub(default=srv.ok(tiny_doc())) as s:
        fetch(s, tmp_path)
    (path,) = (tmp_path / "cache").iterdir()
    path.write_bytes(gzip.compress(b'{"elements": [')[:-5])
    with srv.OverpassStub(default=srv.ok(tiny_doc())) as s:
        out = fetch(s, tmp_path)
    assert len(s.queries) == 1 and len(out["elements"]) == 3
    assert "Discarding corrupt Overpass cache file" in caplog.text
    assert json.loads(gzip.decompress(path.read_bytes()))["elements"]


def test_tiles_overlap_and_merge_once(tmp_path):
    # A road crossing the border between two tiles comes back from both.
    doc = {
        "version": 0.6,
        "elements": [
            {"type": "node", "id": 1, "lat": 60.161, "lon": 24.935, "tags": {"shop": "bakery", "name": "Leipomo"}},
            {"type": "node", "id": 2, "lat": 60.161, "lon": 24.945},
            {"type": "node", "id": 3, "lat": 60.169, "lon": 24.945},
            {"type": "node", "id": 4, "lat": 60.169, "lon": 24.935, "tags": {"natural": "tree"}},
            {"type": "way", "id": 100, "nodes": [1, 2], "tags": {"highway": "residential"}},
            {"type": "way", "id": 101, "nodes": [2, 3], "tags": {"highway": "tertiary"}},
            {"type": "way", "id": 102, "nodes": [3, 4], "tags": {"building": "yes", "height": "12"}},
        ],
    }
    with srv.OverpassStub(default=srv.emulate(doc)) as s:
        out = fetch(s, tmp_path, tile_deg=0.01)  # two tiles, split at lon 24.94
    assert len(s.queries) == 2
    keys = [(e["type"], e["id"]) for e in out["elements"]]
    assert len(keys) == len(set(keys)) == 7
    assert s.served_elements > 7  # way 100, nodes 1 and 2 came from both tiles
    assert keys == sorted(keys, key=lambda k: ({"node": 0, "way": 1}[k[0]], k[1]))
    by = {(e["type"], e["id"]): e for e in out["elements"]}
    # "out skel" repeats node 1 without tags; the tagged copy must survive the merge.
    assert by[("node", 1)]["tags"] == {"shop": "bakery", "name": "Leipomo"}
    assert by[("way", 102)]["tags"]["height"] == "12"


def test_polygon_skips_tiles_outside_it(tmp_path):
    ring = ((60.16, 24.93), (60.16, 24.9399), (60.17, 24.9399), (60.17, 24.93))
    with srv.OverpassStub(default=srv.ok(tiny_doc())) as s:
        overpass.fetch_overpass(
            None, polygon=ring, endpoint=s.url, cache_dir=None, tile_deg=0.005, timeout_s=25, sleep=Sleeps()
        )
    # The ring's bbox is 2 x 2 tiles of 0.005 deg; the query carries both filters.
    assert len(s.queries) == 4
    for q in s.queries:
        assert all(st_["poly"] is not None and st_["bbox"] is not None for st_ in srv.parse_query(q))


def test_run_osm_stage_writes_sorted_reproducible_file(tmp_path, monkeypatch):
    monkeypatch.setattr(config_mod, "DATA_DIR", tmp_path)
    with srv.OverpassStub(default=srv.ok(tiny_doc())) as s:
        cfg = RegionConfig(
            name="tiny",
            source=SourceConfig(kind="overpass", bbox=BBOX, endpoint=s.url, tile_deg=0.01, timeout_s=25),
        )
        path = overpass.run_osm_stage(cfg)
        first = path.read_bytes()
        n = len(s.queries)
        assert overpass.run_osm_stage(cfg).read_bytes() == first
        assert len(s.queries) == n  # the second run came from the cache
    assert path == tmp_path / "tiny" / "osm" / "overpass.json.gz"
    assert len(list((tmp_path / "tiny" / "osm" / "cache").glob("*.json.gz"))) == n == 2
    doc = json.loads(gzip.decompress(first))
    assert [(e["type"], e["id"]) for e in doc["elements"]] == [("node", 1), ("node", 2), ("way", 10)]
    assert doc["osm3s"]["timestamp_osm_base"] == "2024-01-01T00:00:00Z"
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temp files left


def test_run_osm_stage_names_the_config(tmp_path, monkeypatch):
    monkeypatch.setattr(config_mod, "DATA_DIR", tmp_path)
    with srv.OverpassStub(default=srv.remark(srv.REMARK_OOM)) as s:
        cfg = RegionConfig(name="big", source=SourceConfig(kind="overpass", bbox=BBOX, endpoint=s.url))
        with pytest.raises(OverpassError, match=r"^region 'big': Overpass at .* ran out of memory"):
            overpass.run_osm_stage(cfg)
    assert not (tmp_path / "big" / "osm" / "overpass.json.gz").exists()


def test_uses_a_given_session(tmp_path):
    with srv.OverpassStub(default=srv.ok(tiny_doc())) as s, requests.Session() as session:
        session.headers["X-Test"] = "1"
        out = fetch(s, tmp_path, session=session)
    assert len(out["elements"]) == 3


# --------------------------------------------------------------------------- real recorded responses


@needs_shared
@pytest.mark.shared
@pytest.mark.parametrize(
    "name",
    ["san-francisco-roads", "oakland-roads", "tempe-roads", "san-francisco-buildings", "oakland-buildings"],
)
def test_recorded_responses_pass_through_intact(tmp_path, name):
    doc = srv.load_recorded(name)
    roads = {"type": "way", "id": 1, "nodes": [], "tags": {"highway": "service"}}
    if not any("highway" in e.get("tags", {}) for e in doc["elements"] if e["type"] == "way"):
        doc = {**doc, "elements": doc["elements"] + [roads]}  # building-only files get one road
    with srv.OverpassStub([srv.ok(doc)]) as s:
        out = fetch(s, tmp_path, sleep=Sleeps())
    want = {(e["type"], e["id"]): e for e in doc["elements"]}
    got = {(e["type"], e["id"]): e for e in out["elements"]}
    assert got == want
    assert out["osm3s"]["timestamp_osm_base"] == doc["osm3s"]["timestamp_osm_base"]


@needs_shared
@pytest.mark.shared
def test_recorded_city_fetched_in_tiles_merges_to_the_whole(tmp_path):
    doc = srv.load_recorded("san-francisco-roads")
    nodes = [e for e in doc["elements"] if e["type"] == "node"]
    bbox = (
        min(n["lat"] for n in nodes),
        min(n["lon"] for n in nodes),
        max(n["lat"] for n in nodes),
        max(n["lon"] for n in nodes),
    )
    with srv.OverpassStub(default=srv.emulate(doc)) as s:
        out = fetch(s, tmp_path, bbox=bbox, tile_deg=0.01)
    assert len(s.queries) == len(overpass.split_bbox(bbox, 0.01)) > 4
    ways = {e["id"]: e for e in doc["elements"] if e["type"] == "way"}
    got = {(e["type"], e["id"]): e for e in out["elements"]}
    # Every road is there once, with its recorded tags and node list; every node it uses too.
    assert {k[1] for k in got if k[0] == "way"} == set(ways)
    assert len(got) == len(out["elements"])
    assert s.served_elements > len(out["elements"])  # tiles overlapped and were deduplicated
    for wid, way in ways.items():
        assert got[("way", wid)]["tags"] == way["tags"]
        assert got[("way", wid)]["nodes"] == way["nodes"]
        assert all(("node", n) in got for n in way["nodes"])
    with srv.OverpassStub() as again:
        assert fetch(again, tmp_path, bbox=bbox, tile_deg=0.01) == out
    assert again.queries == []
