"""Panorama providers and the HTTP layer, against the local fake Street View / Mapillary server."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from _fake_streetview import FakePano, FakeStreetView, jpeg, world_equirect
from PIL import Image

from core.errors import ConfigError, InputFileError, ProviderError
from pipeline.panoramas._http import HttpClient, HttpFailure, HttpSettings, RateLimiter, RawCache, scrub
from pipeline.panoramas.base import PanoRequest, PanosConfig, validate_config
from pipeline.panoramas.google import GoogleProvider, choose_zoom, cube_to_equirect
from pipeline.panoramas.mapillary import MapillaryProvider
from pipeline.panoramas.registry import get_provider

LAT, LON = 60.1700, 24.9400
D = 1e-4  # about 11 m north


@pytest.fixture
def server():
    panos = [
        FakePano("P1", LAT, LON, heading=30.0, date="2021-06", copyright="© Ada"),
        FakePano("P2", LAT + 3 * D, LON, heading=200.0),
    ]
    with FakeStreetView(panos) as srv:
        yield srv


@pytest.fixture
def env(server, monkeypatch):
    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", server.api_key)
    monkeypatch.setenv("MAPILLARY_TOKEN", server.mapillary_token)
    return server


def cfg_for(srv: FakeStreetView, **kw) -> PanosConfig:
    base = dict(width=256, height=128, backoff_base_s=0.01, backoff_max_s=0.05, timeout_s=5.0, rate_per_s=-1,
                google_static_size=128)
    base.update(kw)
    return PanosConfig(**srv.panos_settings(**base))


def client(**kw) -> HttpClient:
    st = dict(timeout_s=5.0, max_retries=3, backoff_base_s=0.01, backoff_max_s=0.05)
    st.update(kw)
    return HttpClient(HttpSettings(**st))


def bearing_of(rgb) -> float:
    """Compass bearing a world-coloured pixel looks at (the fake world encodes the ray in RGB)."""
    rgb = np.asarray(rgb, dtype=float)
    return float(np.degrees(np.arctan2(rgb[..., 1] - 128, rgb[..., 0] - 128)) % 360)


def mean_abs(a, b) -> float:
    return float(np.abs(np.asarray(a, int) - np.asarray(b, int)).mean())


def static_url(srv):
    return f"{srv.url}/maps/api/streetview"


def static_params(srv):
    return {"size": "64x64", "pano": "P1", "heading": "0", "pitch": "0", "fov": "90", "key": srv.api_key}


# --------------------------------------------------------------------------- HTTP layer


class FakeClock:
    """Stands in for the ``time`` module of the HTTP layer: ``sleep`` is recorded and moves ``monotonic`` on.

    Like a real clock it ticks in whole nanoseconds, so a sleep is never shorter than one tick.
    """

    def __init__(self):
        self.ns = 0
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.ns / 1e9

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.ns += max(1, round(seconds * 1e9))


@pytest.fixture
def clock(monkeypatch):
    from pipeline.panoramas import _http

    fake = FakeClock()
    monkeypatch.setattr(_http, "time", fake)
    return fake


def test_429_retry_after_is_honoured(server, tmp_path, clock):
    server.inject(r"^/maps/api/streetview$", "429", times=1, retry_after=1)
    c = client()
    data = c.get_image(static_url(server), params=static_params(server), cache=RawCache(tmp_path), cache_key="k")
    # One wait, of the server's Retry-After (1 s), not the client's own backoff (at most 0.01 s here).
    assert clock.sleeps == [1.0]
    assert Image.open(__import__("io").BytesIO(data)).size == (64, 64)
    assert server.count(r"^/maps/api/streetview$") == 2
    c.close()


@pytest.mark.parametrize("kind", ["500", "drop", "truncated", "invalid", "slow"])
def test_transient_faults_are_retried_and_only_whole_images_kept(server, tmp_path, kind):
    server.inject(r"^/maps/api/streetview$", kind, times=2, delay_s=1.0)
    c = client(timeout_s=0.3)
    cache = RawCache(tmp_path / "cache")
    data = c.get_image(static_url(server), params=static_params(server), cache=cache, cache_key="face")
    assert server.count(r"^/maps/api/streetview$") == 3
    objects = [p for p in (tmp_path / "cache" / "objects").rglob("*") if p.is_file()]
    assert len(objects) == 1 and objects[0].read_bytes() == data
    Image.open(objects[0]).load()
    assert not [p for p in (tmp_path / "cache").rglob("*.tmp")]
    # A second request is a cache hit: no new download.
    assert c.get_image(static_url(server), params=static_params(server), cache=cache, cache_key="face") == data
    assert server.count(r"^/maps/api/streetview$") == 3
    c.close()


@pytest.mark.parametrize("kind, words", [
    ("truncated", "does not decode"),
    ("invalid", "does not decode"),
    ("500", "HTTP 500"),
])
def test_persistent_bad_downloads_fail_with_a_reason_and_leave_nothing(server, tmp_path, kind, words):
    server.inject(r"^/maps/api/streetview$", kind, times=100)
    c = client(max_retries=2)
    with pytest.raises(HttpFailure) as ei:
        c.get_image(static_url(server), params=static_params(server), cache=RawCache(tmp_path), cache_key="k",
                    what="face")
    assert words in str(ei.value) and "gave up after 3 attempts" in str(ei.value)
    assert server.api_key not in str(ei.value)
    assert not [p for p in tmp_path.rglob("*") if p.is_file()]
    c.close()


def test_rate_limiter_spaces_requests(clock):
    rl = RateLimiter(20.0, burst=1)
    waits = [rl.acquire() for _ in range(11)]
    # The first token is there; each later one is 1/20 s away.
    assert waits[0] == 0.0 and waits[1:] == pytest.approx([0.05] * 10, abs=1e-6)
    assert clock.monotonic() == pytest.approx(0.5, abs=1e-6)
    burst = RateLimiter(20.0, burst=3)
    assert [burst.acquire() for _ in range(4)] == pytest.approx([0.0, 0.0, 0.0, 0.05], abs=1e-6)  # 3 free, then 1/20 s
    assert RateLimiter(-1).acquire() == 0.0


def test_scrub_removes_keys_tokens_and_sessions():
    from pipeline.panoramas._http import register_secret

    register_secret("sekrit-token-123")
    text = "GET /x?key=AIzaABC&session=s1&access_token=MLY|1 Authorization: OAuth abc sekrit-token-123"
    out = scrub(text)
    assert "AIzaABC" not in out and "MLY|1" not in out and "sekrit-token-123" not in out and "OAuth abc" not in out


# --------------------------------------------------------------------------- Google


def test_google_tiles_panorama_faces_the_metadata_heading(env):
    g = GoogleProvider(cfg_for(env, width=512, height=256), cache_dir=None)
    req = PanoRequest(1, LAT + 0.2 * D, LON, 0.0)
    g.preflight(req)
    r = g.fetch(req)
    assert r.status == "found", r.reason
    assert (r.source_pano_id, r.north_offset_deg, r.capture_date, r.attribution) == ("P1", 30.0, "2021-06", "© Ada")
    assert r.image.shape == (256, 512, 3)
    assert mean_abs(r.image, world_equirect(512, 256, 30.0)) < 3
    assert abs(bearing_of(r.image[128, 255:257].mean(axis=0)) - 30.0) < 2
    # Zoom 1 of a 1024-wide panorama with 256 px tiles is 512 x 256: two tiles.
    assert env.count(r"^/v1/streetview/tiles/1/") == 2 and env.count(r"^/v1/streetview/tiles/[02]/") == 0
    g.close()


def test_google_looks_up_the_pano_id_when_the_metadata_has_none(env):
    env.metadata_pano_ids = False
    g = GoogleProvider(cfg_for(env), cache_dir=None)
    r = g.fetch(PanoRequest(1, LAT, LON, 0.0))
    assert (r.status, r.source_pano_id, r.north_offset_deg) == ("found", "P1", 30.0)
    assert env.count(r"^/v1/streetview/panoIds$") == 1
    g.close()


def test_choose_zoom_matches_the_documented_levels():
    # 13,312 px panoramas with 512 px tiles: zoom 0..5, each level half the next.
    assert choose_zoom(13312, 6656, 512, 1024) == (2, 1664, 832)
    assert choose_zoom(13312, 6656, 512, 100000) == (5, 13312, 6656)
    assert choose_zoom(13312, 6656, 512, 1) == (0, 416, 208)
    assert choose_zoom(1024, 512, 256, 256) == (0, 256, 128)


def test_google_zero_results_is_missing_and_over_query_limit_is_retried(env):
    g = GoogleProvider(cfg_for(env), cache_dir=None)
    far = g.fetch(PanoRequest(9, LAT + 0.01, LON, 0.0))
    assert far.status == "missing" and "ZERO_RESULTS" in far.reason and "50 m" in far.reason
    env.inject(r"metadata$", "status", times=2, status="OVER_QUERY_LIMIT")
    before = env.count(r"^/maps/api/streetview/metadata$")
    ok = g.fetch(PanoRequest(1, LAT, LON, 0.0))
    assert ok.status == "found"
    assert env.count(r"^/maps/api/streetview/metadata$") - before == 3
    env.inject(r"metadata$", "status", times=100, status="OVER_QUERY_LIMIT")
    bad = g.fetch(PanoRequest(1, LAT, LON, 0.0))
    assert bad.status == "failed" and "OVER_QUERY_LIMIT" in bad.reason
    g.close()


def test_google_refused_or_absent_key_is_a_clear_error(server, monkeypatch):
    monkeypatch.delenv("GOOGLE_MAPS_API_KEY", raising=False)
    with pytest.raises(ProviderError, match=r"GOOGLE_MAPS_API_KEY is not set"):
        GoogleProvider(cfg_for(server))
    monkeypatch.setenv("GOOGLE_MAPS_API_KEY", "AIzaWRONG-key-000")
    g = GoogleProvider(cfg_for(server))
    with pytest.raises(ProviderError) as ei:
        g.preflight(PanoRequest(1, LAT, LON, 0.0))
    msg = str(ei.value)
    assert msg.startswith(
        "GOOGLE_MAPS_API_KEY was refused by the Street View metadata endpoint (HTTP 200, REQUEST_DENIED")
    assert "AIzaWRONG-key-000" not in msg
    g.close()


def test_google_falls_back_to_static_images_when_tiles_are_refused(env, caplog):
    env.tiles_enabled = False
    g = GoogleProvider(cfg_for(env), cache_dir=None)
    with caplog.at_level(logging.WARNING):
        r1 = g.fetch(PanoRequest(1, LAT, LON, 0.0))
        r2 = g.fetch(PanoRequest(2, LAT + 3 * D, LON, 0.0))
    assert r1.status == r2.status == "found"
    assert g.mode == "static" and r1.north_offset_deg == 0.0
    assert caplog.text.count("falling back to stitching Street View Static API") == 1
    assert env.count(r"^/v1/createSession$") == 1
    assert env.count(r"^/maps/api/streetview$") == 12  # six cube faces per panorama
    # The stitched cube matches the true north-facing panorama closely.
    assert mean_abs(r1.image, world_equirect(256, 128, 0.0)) < 3
    g.close()


def test_google_static_mode_forced_and_tiles_mode_refusal_is_an_error(env):
    g = GoogleProvider(cfg_for(env, google_mode="static"), cache_dir=None)
    assert g.fetch(PanoRequest(1, LAT, LON, 0.0)).status == "found"
    assert env.count(r"^/v1/") == 0
    env.tiles_enabled = False
    g2 = GoogleProvider(cfg_for(env, google_mode="tiles"), cache_dir=None)
    with pytest.raises(ProviderError, match=r"Map Tiles API refused GOOGLE_MAPS_API_KEY \(HTTP 403 PERMISSION_DENIED"):
        g2.fetch(PanoRequest(1, LAT, LON, 0.0))
    g.close()
    g2.close()


def test_cube_to_equirect_inverts_perspective_views():
    from _fake_streetview import world_perspective

    from pipeline.panoramas.google import CUBE_FACES

    faces = {(h, p): world_perspective(96, 96, h, p, 90.0) for h, p in CUBE_FACES}
    out = cube_to_equirect(faces, 256, 128)
    assert mean_abs(out, world_equirect(256, 128, 0.0)) < 1.5


def test_key_never_leaks_into_logs_errors_or_files(env, tmp_path, caplog):
    key = env.api_key
    reasons = []
    cache = tmp_path / "cache"
    with caplog.at_level(logging.DEBUG):
        g = GoogleProvider(cfg_for(env, max_retries=1), cache_dir=cache)
        g.preflight(PanoRequest(1, LAT, LON, 0.0))
        for kind in ("500", "drop", "truncated", "invalid"):
            env.inject(r"^/v1/streetview/tiles/", kind, times=10)
            reasons.append(g.fetch(PanoRequest(1, LAT, LON, 0.0)).reason)
            env.faults.clear()
        reasons.append(g.fetch(PanoRequest(1, LAT, LON, 0.0)).status)
        env.tiles_enabled = False
        g2 = GoogleProvider(cfg_for(env, max_retries=0), cache_dir=cache)
        env.inject(r"^/maps/api/streetview$", "500", times=10)
        reasons.append(g2.fetch(PanoRequest(1, LAT, LON, 0.0)).reason)
        env.faults.clear()
        assert g2.fetch(PanoRequest(1, LAT, LON, 0.0)).status == "found"
        for c in (g, g2):
            c.close()
        try:
            unreachable = cfg_for(env, google_metadata_url="http://127.0.0.1:9/nothing", max_retries=0, timeout_s=0.5)
            GoogleProvider(unreachable).preflight(PanoRequest(1, LAT, LON, 0.0))
        except ProviderError as e:
            reasons.append(str(e))
    assert all(reasons[:4]) and reasons[4] == "found" and "HTTP 500" in reasons[0]
    assert "cannot be reached" in reasons[-1]
    everything = "\n".join(str(r) for r in reasons) + caplog.text
    for p in cache.rglob("*"):
        everything += str(p)
        if p.is_file():
            everything += p.read_bytes().decode("latin-1")
    assert "key=***" in caplog.text  # urllib3's request lines were scrubbed, not dropped
    assert key not in everything


# --------------------------------------------------------------------------- Mapillary


def mapillary_world():
    return [
        FakePano("M1", LAT + 2 * D, LON, heading=45.0, creator="bob"),  # 22 m north
        FakePano("M0", LAT + 0.1 * D, LON, heading=10.0, is_pano=False, camera_type="perspective"),  # nearest, not 360
        FakePano("M2", LAT + 1 * D, LON + D, heading=300.0, is_pano=False, camera_type="equirectangular", creator="cy"),
        FakePano("M3", LAT - 4 * D, LON, heading=90.0),
    ]


def test_mapillary_picks_the_nearest_360_image_across_pages(monkeypatch, tmp_path):
    with FakeStreetView(mapillary_world()) as srv:
        monkeypatch.setenv("MAPILLARY_TOKEN", srv.mapillary_token)
        m = MapillaryProvider(cfg_for(srv, mapillary_page_limit=1), cache_dir=tmp_path / "cache")
        r = m.fetch(PanoRequest(1, LAT, LON, 0.0))
        assert r.status == "found", r.reason
        assert r.source_pano_id == "M2"  # 14 m away, camera_type equirectangular
        assert r.north_offset_deg == 300.0
        assert (r.attribution, r.license, r.capture_date) == (
            "© cy / Mapillary, CC-BY-SA", "CC-BY-SA-4.0", "2021-06-06")
        assert srv.count(r"^/mapillary/images$") == 4  # one page per image in the box
        im = np.asarray(Image.open(__import__("io").BytesIO(r.image)))
        assert im.shape == (256, 512, 3) and mean_abs(im, world_equirect(512, 256, 300.0)) < 3
        # A fresh thumbnail URL for every download (search results carry stale, expired ones).
        m.cache = None
        srv.inject(r"^/mapillary/cdn/", "403", times=1)
        assert m.fetch(PanoRequest(1, LAT, LON, 0.0)).status == "found"
        assert srv.count(r"^/mapillary/M2$") == 3 and srv.count(r"^/mapillary/cdn/") == 3
        far = m.fetch(PanoRequest(2, LAT + 0.01, LON, 0.0))
        assert far.status == "missing" and "within 50 m" in far.reason
        m.close()


def test_mapillary_token_refused_or_absent(monkeypatch, caplog):
    with FakeStreetView(mapillary_world()) as srv:
        monkeypatch.delenv("MAPILLARY_TOKEN", raising=False)
        with pytest.raises(ProviderError, match="MAPILLARY_TOKEN is not set"):
            MapillaryProvider(cfg_for(srv))
        monkeypatch.setenv("MAPILLARY_TOKEN", "MLY|wrong|token-0000")
        m = MapillaryProvider(cfg_for(srv))
        with pytest.raises(ProviderError,
                           match=r"^MAPILLARY_TOKEN was refused by the Mapillary API \(HTTP 401: Invalid OAuth"):
            m.preflight(PanoRequest(1, LAT, LON, 0.0))
        m.close()
        # Paging URLs carry access_token=...; it never reaches a log line.
        monkeypatch.setenv("MAPILLARY_TOKEN", srv.mapillary_token)
        with caplog.at_level(logging.DEBUG):
            m = MapillaryProvider(cfg_for(srv, mapillary_page_limit=1))
            assert m.fetch(PanoRequest(1, LAT, LON, 0.0)).status == "found"
            m.close()
        assert "access_token=***" in caplog.text and srv.mapillary_token not in caplog.text


# --------------------------------------------------------------------------- folder


def write_folder(tmp_path: Path, rows: str, images=None) -> Path:
    folder = tmp_path / "mine"
    folder.mkdir()
    for name, (w, h) in (images or {"a.jpg": (128, 64), "b.jpg": (128, 64), "square.jpg": (64, 64)}).items():
        (folder / name).write_bytes(jpeg(np.full((h, w, 3), 100, np.uint8)))
    (folder / "index.csv").write_text(rows)
    return folder


def test_folder_snaps_to_the_nearest_image_within_the_radius(tmp_path):
    folder = write_folder(tmp_path, f"file,lat,lon,heading,date\na.jpg,{LAT},{LON},15,2020-05-01\n"
                                    f"b.jpg,{LAT + 2 * D},{LON},200,\nsquare.jpg,{LAT - 3 * D},{LON},0,\n")
    p = get_provider("folder", PanosConfig(provider="folder", folder=str(folder)))
    r = p.fetch(PanoRequest(1, LAT + 0.8 * D, LON, 0.0))
    assert (r.status, r.source_pano_id, r.north_offset_deg, r.capture_date) == ("found", "a.jpg", 15.0, "2020-05-01")
    assert p.fetch(PanoRequest(2, LAT + 1.6 * D, LON, 0.0)).source_pano_id == "b.jpg"
    far = p.fetch(PanoRequest(3, LAT + 0.01, LON, 0.0))
    assert far.status == "missing" and "within 50 m" in far.reason
    sq = p.fetch(PanoRequest(4, LAT - 3 * D, LON, 0.0))
    assert sq.status == "failed"
    assert sq.reason.endswith("square.jpg' (CSV row 4) is 64 x 64, not a 2:1 equirectangular panorama")


@pytest.mark.parametrize(
    "rows, message",
    [
        ("file,lat,lon\na.jpg,1,2\n",
         "row 1: the header must name the columns file,lat,lon,heading[,date]; missing heading"),
        (f"file,lat,lon,heading\na.jpg,{LAT},{LON},0\nb.jpg,north,{LON},0\n",
         "has bad rows: row 3: lat 'north' is not a number."),
        (f"file,lat,lon,heading\nzz.jpg,{LAT},{LON},0\na.jpg,95,{LON},x\n",
         "has bad rows: row 2: file 'zz.jpg' does not exist in"),
        ("file,lat,lon,heading\n", "lists no images"),
    ],
)
def test_folder_csv_errors_name_the_csv_and_the_row(tmp_path, rows, message):
    folder = write_folder(tmp_path, rows)
    with pytest.raises(InputFileError) as ei:
        get_provider("folder", PanosConfig(provider="folder", folder=str(folder)))
    assert str(folder / "index.csv") in str(ei.value)
    assert message in str(ei.value)


def test_folder_csv_reports_every_bad_row_at_once(tmp_path):
    folder = write_folder(tmp_path, f"file,lat,lon,heading\nzz.jpg,{LAT},{LON},0\na.jpg,95,{LON},x\n")
    with pytest.raises(InputFileError) as ei:
        get_provider("folder", PanosConfig(provider="folder", folder=str(folder)))
    assert "row 3: lat '95' is outside [-90, 90], heading 'x' is not a number" in str(ei.value)


# --------------------------------------------------------------------------- factory and settings


def test_factory_and_settings_validation():
    with pytest.raises(ConfigError, match="Unknown panorama provider 'streetside'"):
        get_provider("streetside", PanosConfig())
    with pytest.raises(ConfigError) as ei:
        validate_config(PanosConfig(provider="folder", width=1000, height=600, image_format="gif"),
                        where="x.toml [panos]")
    msg = str(ei.value)
    assert msg.startswith("x.toml [panos]: width x height must be 2:1")
    assert "image_format must be 'jpg' or 'png', got 'gif'" in msg and "provider 'folder' needs folder" in msg
