"""Google Street View: the free metadata endpoint, Map Tiles panoramas, Static API fallback.

Per node:

1. ``/maps/api/streetview/metadata?location=lat,lng&radius=&source=`` (free, no
   quota) says whether imagery exists within the radius: ``status`` is OK,
   ZERO_RESULTS, NOT_FOUND, OVER_QUERY_LIMIT, REQUEST_DENIED, INVALID_REQUEST or
   UNKNOWN_ERROR, with ``pano_id``, ``location``, ``date`` and ``copyright``.
2. Full panoramas come from the Map Tiles API: a session token
   (``POST /v1/createSession`` with ``mapType = streetview``), the pano id (from
   step 1, else ``POST /v1/streetview/panoIds``), ``/v1/streetview/metadata``
   (``imageWidth``, ``imageHeight``, ``tileWidth``, ``tileHeight``, ``heading``)
   and the tiles ``/v1/streetview/tiles/{z}/{x}/{y}``, stitched into one
   equirectangular image whose centre column faces ``heading``.
3. Where the Map Tiles API is refused (403 / PERMISSION_DENIED), six Static API
   images (``/maps/api/streetview``, 640 x 640 at most, fov 90) are taken as the
   faces of a cube (headings 0/90/180/270 at pitch 0, then pitch +90 and -90)
   and re-projected into an equirectangular image facing north.

   *The approximation*: each Static image is a pinhole view Google renders from
   its own panorama, so the result is a resampling of a resampling (softer than
   tiles, 640 px per 90 degrees, i.e. 2,560 px round the horizon); the cube model
   assumes the Static camera has no roll and that ``pitch = +-90`` looks straight
   up / down with the image top towards the back / front (our fake server and
   ``tests/pipeline/test_providers.py`` use that model); small seams can show where
   faces meet, and the nadir often shows the car. Colours and geometry along the
   horizon, which is what the perspective views and the landmark scorer use,
   are faithful.

The key comes from ``GOOGLE_MAPS_API_KEY`` and never appears in a log line,
exception, cache file name or output: it is registered with ``_http.scrub``
and the cache keys are built from pano ids. Google imagery may not be
redistributed (DESIGN.md): a release keeps ids and coordinates only.
"""

from __future__ import annotations

import io
import logging
import math
import threading
import time
from typing import Any

import numpy as np

from core.errors import ProviderError

from ._http import (
    HttpClient,
    HttpFailure,
    HttpSettings,
    RawCache,
    Retry,
    _body_hint,
    register_secret,
    scrub,
    secret_from_env,
)
from .base import PanoRequest, PanoResult, PanosConfig

log = logging.getLogger(__name__)

ENV_KEY = "GOOGLE_MAPS_API_KEY"
LICENSE = "Google Maps Platform Terms of Service (no redistribution)"
#: Google's published default for the Street View APIs is far above this; 50/s
#: keeps a single run polite and well inside any per-minute quota.
DEFAULT_RATE_PER_S = 50.0

_RETRY_STATUSES = {"OVER_QUERY_LIMIT", "UNKNOWN_ERROR"}


class _TilesRefused(Exception):
    pass


class GoogleProvider:
    """Street View panoramas for graph nodes (see the module docstring for the steps)."""

    name = "google"
    cpu_bound = False

    def __init__(self, settings: PanosConfig, *, cache_dir=None):
        self._key = secret_from_env(
            ENV_KEY,
            "export a Google Maps Platform key with the Street View Static API "
            "(and, for full-resolution panoramas, the Map Tiles API) enabled",
        )
        self.cfg = settings
        self.http = HttpClient(
            HttpSettings.from_panos(settings, default_rate_per_s=DEFAULT_RATE_PER_S),
            secrets=[self._key],
            name="google",
        )
        self.cache = RawCache(cache_dir, durable=settings.durable) if (cache_dir and settings.cache) else None
        self.mode = settings.google_mode  # auto | tiles | static
        self._lock = threading.Lock()
        self._session: str | None = None
        self._session_expiry = 0.0
        self._warned_fallback = False

    # ------------------------------------------------------------------ public

    def preflight(self, request: PanoRequest) -> None:
        """Prove the key works before any work: one free metadata call, then the tiles session."""
        try:
            self._metadata(request)
        except HttpFailure as e:
            msg = f"The Street View metadata endpoint cannot be reached ({e}); check the network and try again."
            raise ProviderError(msg) from None
        if self.mode in ("auto", "tiles"):
            try:
                self._session_token()
            except (_TilesRefused, HttpFailure):
                pass

    def fetch(self, request: PanoRequest) -> PanoResult:
        try:
            meta = self._metadata(request)
        except HttpFailure as e:
            return PanoResult.failed(f"Street View metadata: {e}")
        status = meta.get("status", "")
        if status in ("ZERO_RESULTS", "NOT_FOUND"):
            return PanoResult.missing(
                f"no Street View panorama within {self.cfg.radius_m:g} m (metadata status {status})")
        if status != "OK":
            detail = meta.get("error_message", "")
            return PanoResult.failed(scrub(f"Street View metadata status {status}" + (f": {detail}" if detail else "")))
        loc = meta.get("location") or {}
        pano_id = meta.get("pano_id") or ""
        base = dict(
            source_pano_id=pano_id or None,
            pano_lat=_float(loc.get("lat"), request.lat),
            pano_lon=_float(loc.get("lng"), request.lon),
            capture_date=meta.get("date"),
            attribution=meta.get("copyright") or "© Google",
            license=LICENSE,
        )
        try:
            if self.mode in ("auto", "tiles"):
                try:
                    image, north, extra = self._panorama_from_tiles(request, pano_id)
                    base.update({k: v for k, v in extra.items() if v})
                    return PanoResult(status="found", image=image, north_offset_deg=north, **base)
                except _TilesRefused:
                    pass  # self.mode is now "static"
            if not pano_id:
                return PanoResult.failed("Street View metadata said OK but gave no pano_id")
            image = self._panorama_from_static(pano_id)
            return PanoResult(status="found", image=image, north_offset_deg=0.0, **base)
        except HttpFailure as e:
            return PanoResult.failed(str(e))

    def close(self) -> None:
        self.http.close()

    # ------------------------------------------------------------------ metadata

    def _metadata(self, request: PanoRequest) -> dict[str, Any]:
        params = {
            "location": f"{request.lat:.7f},{request.lon:.7f}",
            "radius": f"{self.cfg.radius_m:g}",
            "key": self._key,
        }
        if self.cfg.google_source and self.cfg.google_source != "default":
            params["source"] = self.cfg.google_source

        def check(resp, data):
            if resp.status in (401, 403) or (isinstance(data, dict) and data.get("status") == "REQUEST_DENIED"):
                detail = (data or {}).get("error_message", "") if isinstance(data, dict) else ""
                msg = (
                    f"{ENV_KEY} was refused by the Street View metadata endpoint "
                    f"(HTTP {resp.status}, REQUEST_DENIED{': ' + detail if detail else ''}); check the key, "
                    "its API restrictions and that the Street View Static API is enabled for its project."
                )
                raise ProviderError(scrub(msg))
            if not isinstance(data, dict) or "status" not in data:
                raise ValueError(f"Street View metadata answered HTTP {resp.status} without a status")
            if data["status"] in _RETRY_STATUSES:
                raise Retry(f"metadata status {data['status']}")

        _, data = self.http.get_json(self.cfg.google_metadata_url, params=params, check=check,
                                     what="Street View metadata")
        return data

    # ------------------------------------------------------------------ Map Tiles

    def _session_token(self) -> str:
        with self._lock:
            if self.mode == "static":
                raise _TilesRefused()
            if self._session and time.time() < self._session_expiry - 60:
                return self._session
            url = self.cfg.google_tiles_url.rstrip("/") + "/v1/createSession"
            body = {"mapType": "streetview", "language": "en-US", "region": "US"}
            # A transient failure (5xx after every retry) fails this node only; a refusal falls back.
            resp, _ = self.http.request("POST", url, params={"key": self._key}, json=body,
                                        what="Map Tiles createSession")
            if resp.status in (401, 403) or (resp.status == 400 and b"PERMISSION_DENIED" in resp.content):
                why = f"HTTP {resp.status}{_body_hint(resp)}"
                if self.mode == "tiles":
                    msg = (
                        f"The Map Tiles API refused {ENV_KEY} ({why}); enable the Map Tiles API for the key's "
                        "project or set google_mode = 'static' in the region's [panos] section."
                    )
                    raise ProviderError(scrub(msg))
                self._fall_back(why)
                raise _TilesRefused()
            if resp.status >= 300:
                msg = f"Map Tiles createSession answered HTTP {resp.status}"
                raise HttpFailure(msg, status=resp.status, retryable=False)
            data = resp.json()
            self._session = str(data["session"])
            register_secret(self._session)
            try:
                self._session_expiry = float(data.get("expiry", 0)) or time.time() + 3600
            except (TypeError, ValueError):
                self._session_expiry = time.time() + 3600
            return self._session

    def _fall_back(self, why: str) -> None:
        self.mode = "static"
        if not self._warned_fallback:
            self._warned_fallback = True
            log.warning(
                "The Map Tiles API refused the key (%s); falling back to stitching Street View Static API "
                "images (an approximation, see pipeline/panoramas/google.py).",
                scrub(why),
            )

    def _tiles_json(self, method: str, path: str, *, params=None, json=None, what: str) -> Any:
        url = self.cfg.google_tiles_url.rstrip("/") + path
        for attempt in (0, 1):
            token = self._session_token()
            p = {"session": token, "key": self._key, **(params or {})}
            resp, _ = self.http.request(method, url, params=p, json=json, what=what)
            if resp.status in (401, 403) and attempt == 0:
                with self._lock:  # the session may have expired: make a new one once
                    self._session = None
                continue
            if resp.status == 404:
                return None
            if resp.status >= 300:
                raise HttpFailure(f"{what}: HTTP {resp.status}{_body_hint(resp)}", status=resp.status, retryable=False)
            return resp.json()
        raise HttpFailure(f"{what}: refused twice", retryable=False)

    def _panorama_from_tiles(self, request: PanoRequest, pano_id: str) -> tuple[np.ndarray, float, dict]:
        if not pano_id:
            data = self._tiles_json(
                "POST",
                "/v1/streetview/panoIds",
                json={"locations": [{"lat": request.lat, "lng": request.lon}], "radius": self.cfg.radius_m},
                what="Map Tiles panoIds",
            )
            ids = (data or {}).get("panoIds") or [""]
            pano_id = ids[0] or ""
            if not pano_id:
                raise HttpFailure("Map Tiles panoIds found no panorama although the metadata did", retryable=False)
        meta = self._tiles_json("GET", "/v1/streetview/metadata", params={"panoId": pano_id}, what="Map Tiles metadata")
        if not meta:
            raise HttpFailure(f"Map Tiles metadata has no panorama {pano_id!r}", retryable=False)
        try:
            iw, ih = int(meta["imageWidth"]), int(meta["imageHeight"])
            tw, th = int(meta["tileWidth"]), int(meta["tileHeight"])
        except (KeyError, TypeError, ValueError) as e:
            raise HttpFailure(f"Map Tiles metadata for {pano_id!r} lacks image or tile sizes ({e})",
                              retryable=False) from None
        z, w, h = choose_zoom(iw, ih, tw, self.cfg.width)
        nx, ny = math.ceil(w / tw), math.ceil(h / th)
        canvas = np.zeros((ny * th, nx * tw, 3), np.uint8)
        url = self.cfg.google_tiles_url.rstrip("/")
        for y in range(ny):
            for x in range(nx):
                tile = self._tile(url, pano_id, z, x, y)
                canvas[y * th : y * th + tile.shape[0], x * tw : x * tw + tile.shape[1]] = tile[:th, :tw]
        image = _resize(canvas[:h, :w], self.cfg.width, self.cfg.height)
        extra = {
            "source_pano_id": pano_id,
            "pano_lat": _float(meta.get("lat"), None),
            "pano_lon": _float(meta.get("lng"), None),
            "capture_date": meta.get("date"),
            "attribution": meta.get("copyright"),
        }
        return image, float(meta.get("heading", 0.0)) % 360.0, extra

    def _tile(self, url: str, pano_id: str, z: int, x: int, y: int) -> np.ndarray:
        for attempt in (0, 1):
            params = {"session": self._session_token(), "key": self._key, "panoId": pano_id}
            try:
                data = self.http.get_image(
                    f"{url}/v1/streetview/tiles/{z}/{x}/{y}",
                    params=params,
                    cache=self.cache,
                    cache_key=f"google-tile:{pano_id}:{z}:{x}:{y}",
                    what=f"Map Tiles tile {z}/{x}/{y} of {pano_id}",
                )
            except HttpFailure as e:
                if e.status in (401, 403) and attempt == 0:
                    with self._lock:
                        self._session = None
                    continue
                raise
            return _decode_rgb(data)
        raise AssertionError("unreachable")

    # ------------------------------------------------------------------ Static API fallback

    def _panorama_from_static(self, pano_id: str) -> np.ndarray:
        s = self.cfg.google_static_size
        faces = {}
        for heading, pitch in CUBE_FACES:
            params = {
                "size": f"{s}x{s}",
                "pano": pano_id,
                "heading": f"{heading:g}",
                "pitch": f"{pitch:g}",
                "fov": "90",
                "return_error_code": "true",  # a 404 instead of Google's grey "no imagery" picture
                "key": self._key,
            }
            try:
                data = self.http.get_image(
                    self.cfg.google_static_url,
                    params=params,
                    cache=self.cache,
                    cache_key=f"google-static:{pano_id}:{heading:g}:{pitch:g}:90:{s}",
                    what=f"Street View Static image heading {heading:g} pitch {pitch:g} of {pano_id}",
                )
            except HttpFailure as e:
                if e.status in (401, 403):
                    msg = f"The Street View Static API refused {ENV_KEY} ({e}); enable it for the key's project."
                    raise ProviderError(scrub(msg)) from None
                raise
            faces[(heading, pitch)] = _decode_rgb(data)
        return cube_to_equirect(faces, self.cfg.width, self.cfg.height, fov_deg=90.0)


# --------------------------------------------------------------------------- geometry

#: (heading, pitch) of the six Static API views that make a cube.
CUBE_FACES = ((0.0, 0.0), (90.0, 0.0), (180.0, 0.0), (270.0, 0.0), (0.0, 90.0), (0.0, -90.0))


def choose_zoom(image_w: int, image_h: int, tile_w: int, want_w: int) -> tuple[int, int, int]:
    """Pick the Street View tiles zoom whose image is at least ``want_w`` wide.

    At the top zoom the panorama is ``image_w`` x ``image_h``; each zoom below
    halves it, and zoom 0 fits one tile (13,312 px wide panoramas have zooms 0-5).
    Returns ``(zoom, width, height)`` of the panorama at that zoom.
    """
    zmax = max(0, math.ceil(math.log2(max(1.0, image_w / tile_w))))
    for z in range(zmax + 1):
        w = max(1, image_w >> (zmax - z))
        h = max(1, image_h >> (zmax - z))
        if w >= want_w or z == zmax:
            return z, w, h
    raise AssertionError("unreachable")


def camera_basis(heading_deg: float, pitch_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward, right and up unit vectors (x east, y north, z up) of a camera with no roll."""
    h, p = math.radians(heading_deg), math.radians(pitch_deg)
    f = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), math.sin(p)])
    r = np.array([math.cos(h), -math.sin(h), 0.0])
    u = np.cross(r, f)
    return f, r, u


def equirect_directions(width: int, height: int, centre_deg: float = 0.0) -> np.ndarray:
    """Unit view directions of every pixel of a ``width`` x ``height`` equirectangular image.

    Column centres sweep bearings ``centre - 180 .. centre + 180``; rows sweep
    elevation +90 (top) to -90. Shape (height, width, 3).
    """
    b = np.radians(centre_deg + ((np.arange(width) + 0.5) / width - 0.5) * 360.0)
    e = np.radians(90.0 - (np.arange(height) + 0.5) / height * 180.0)
    ce = np.cos(e)[:, None]
    return np.stack(
        [np.sin(b)[None, :] * ce, np.cos(b)[None, :] * ce, np.broadcast_to(np.sin(e)[:, None], (height, width))],
        axis=-1,
    )


def cube_to_equirect(faces: dict[tuple[float, float], np.ndarray], width: int, height: int, *,
                     fov_deg: float = 90.0) -> np.ndarray:
    """Re-project perspective views (keyed by (heading, pitch)) into a north-facing equirectangular image.

    Each output pixel takes the view whose axis is nearest its direction and is
    sampled bilinearly there (inverse projection, no holes).
    """
    d = equirect_directions(width, height)  # (H, W, 3)
    keys = list(faces)
    bases = [camera_basis(h, p) for h, p in keys]
    dots = np.stack([d @ f for f, _, _ in bases], axis=-1)  # (H, W, n_faces)
    best = np.argmax(dots, axis=-1)
    out = np.zeros((height, width, 3), np.uint8)
    for k, key in enumerate(keys):
        mask = best == k
        if not mask.any():
            continue
        img = np.asarray(faces[key], dtype=np.float32)
        fh, fw = img.shape[:2]
        f, r, u = bases[k]
        dk = d[mask]  # (n, 3)
        a = np.maximum(dk @ f, 1e-9)
        fx = (fw / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        fy = fx * (fh / fw) if fh != fw else fx
        j = fx * (dk @ r) / a + fw / 2.0 - 0.5
        i = -fy * (dk @ u) / a + fh / 2.0 - 0.5
        out[mask] = _bilinear(img, i, j)
    return out


def _bilinear(img: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    i = np.clip(i, 0, h - 1)
    j = np.clip(j, 0, w - 1)
    i0 = np.floor(i).astype(np.int64)
    j0 = np.floor(j).astype(np.int64)
    i1 = np.minimum(i0 + 1, h - 1)
    j1 = np.minimum(j0 + 1, w - 1)
    di = (i - i0)[:, None]
    dj = (j - j0)[:, None]
    top = img[i0, j0] * (1 - dj) + img[i0, j1] * dj
    bot = img[i1, j0] * (1 - dj) + img[i1, j1] * dj
    return np.clip(top * (1 - di) + bot * di + 0.5, 0, 255).astype(np.uint8)


def _decode_rgb(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))


def _resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    if img.shape[1] == width and img.shape[0] == height:
        return np.ascontiguousarray(img)
    from PIL import Image

    return np.asarray(Image.fromarray(img).resize((width, height), Image.Resampling.LANCZOS))


def _float(v, default):
    try:
        return float(v)
    except (TypeError, ValueError):
        return default
