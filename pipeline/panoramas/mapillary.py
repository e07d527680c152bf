"""Mapillary API v4: the nearest 360 degree image within the radius of a node.

``GET {base}/images?bbox=minLon,minLat,maxLon,maxLat&fields=...&limit=...``
(fields must be listed explicitly; pages are followed through ``paging.next``),
keeping ``is_pano`` images or ``camera_type`` equirectangular / spherical, the
nearest by haversine within ``radius_m``. The thumbnail URL is then requested
fresh with ``GET {base}/{image_id}?fields=thumb_2048_url`` for every download,
because those URLs expire. ``computed_compass_angle`` is the compass bearing of
the image centre, i.e. the north offset.

Auth is the header ``Authorization: OAuth <MAPILLARY_TOKEN>``; the token is
scrubbed from every message. Imagery is CC-BY-SA 4.0: every record carries
``© <creator> / Mapillary, CC-BY-SA``.
"""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

from core.errors import ProviderError
from core.geo import EARTH_RADIUS_M, haversine_m

from ._http import HttpClient, HttpFailure, HttpSettings, RawCache, scrub, secret_from_env
from .base import PanoRequest, PanoResult, PanosConfig

ENV_TOKEN = "MAPILLARY_TOKEN"
LICENSE = "CC-BY-SA-4.0"
#: The graph API allows about 50,000 requests a minute; stay far below it.
DEFAULT_RATE_PER_S = 100.0
SEARCH_FIELDS = "id,is_pano,camera_type,computed_geometry,computed_compass_angle,captured_at,thumb_2048_url,creator"
PANO_CAMERAS = {"equirectangular", "spherical"}


class MapillaryProvider:
    name = "mapillary"
    cpu_bound = False

    def __init__(self, settings: PanosConfig, *, cache_dir=None):
        token = secret_from_env(
            ENV_TOKEN, "create a client access token at mapillary.com/dashboard/developers and export it"
        )
        self.cfg = settings
        self.base = settings.mapillary_url.rstrip("/")
        self.http = HttpClient(
            HttpSettings.from_panos(settings, default_rate_per_s=DEFAULT_RATE_PER_S),
            headers={"Authorization": f"OAuth {token}"},
            secrets=[token],
            name="mapillary",
        )
        self.cache = RawCache(cache_dir, durable=settings.durable) if (cache_dir and settings.cache) else None

    def preflight(self, request: PanoRequest) -> None:
        """One search at the first node: a refused token stops the run before any work."""
        try:
            self._search(request)
        except HttpFailure as e:
            msg = f"The Mapillary API cannot be reached ({e}); check the network and try again."
            raise ProviderError(msg) from None

    def fetch(self, request: PanoRequest) -> PanoResult:
        try:
            images = self._search(request)
        except HttpFailure as e:
            return PanoResult.failed(f"Mapillary search: {e}")
        panos = [im for im in images if _is_pano(im) and _point(im) is not None]
        if not panos:
            return PanoResult.missing(
                f"no Mapillary 360 degree image within {self.cfg.radius_m:g} m "
                f"({len(images)} images in the box, none panoramic)"
            )
        lat = [_point(im)[1] for im in panos]
        lon = [_point(im)[0] for im in panos]
        d = haversine_m(request.lat, request.lon, lat, lon)
        order = sorted(range(len(panos)), key=lambda i: (float(d[i]), str(panos[i].get("id"))))
        best = order[0]
        if float(d[best]) > self.cfg.radius_m:
            return PanoResult.missing(
                f"no Mapillary 360 degree image within {self.cfg.radius_m:g} m (nearest {float(d[best]):.0f} m)")
        im = panos[best]
        image_id = str(im["id"])
        try:
            data = self._download(image_id)
        except HttpFailure as e:
            return PanoResult.failed(f"Mapillary image {image_id}: {e}")
        creator = im.get("creator") or {}
        who = creator.get("username") if isinstance(creator, dict) else None
        return PanoResult(
            status="found",
            image=data,
            source_pano_id=image_id,
            pano_lat=lat[best],
            pano_lon=lon[best],
            north_offset_deg=float(im.get("computed_compass_angle") or 0.0) % 360.0,
            capture_date=_date(im.get("captured_at")),
            attribution=f"© {who or 'unknown'} / Mapillary, CC-BY-SA",
            license=LICENSE,
        )

    def close(self) -> None:
        self.http.close()

    # ------------------------------------------------------------------

    def _check(self, resp, data) -> None:
        if resp.status in (401, 403):
            hint = ""
            if isinstance(data, dict) and isinstance(data.get("error"), dict):
                hint = ": " + str(data["error"].get("message", ""))[:200]
            msg = f"{ENV_TOKEN} was refused by the Mapillary API (HTTP {resp.status}{hint}); check the token."
            raise ProviderError(scrub(msg))

    def _search(self, request: PanoRequest) -> list[dict[str, Any]]:
        r = self.cfg.radius_m
        dlat = math.degrees(r / EARTH_RADIUS_M)
        dlon = dlat / max(1e-6, math.cos(math.radians(request.lat)))
        bbox = f"{request.lon - dlon:.7f},{request.lat - dlat:.7f},{request.lon + dlon:.7f},{request.lat + dlat:.7f}"
        url: str | None = f"{self.base}/images"
        params: dict[str, Any] | None = {"bbox": bbox, "fields": SEARCH_FIELDS, "limit": self.cfg.mapillary_page_limit}
        out: list[dict[str, Any]] = []
        for _ in range(max(1, self.cfg.mapillary_max_pages)):
            resp, data = self.http.get_json(url, params=params, check=self._check, what="Mapillary image search")
            if resp.status >= 300:
                raise HttpFailure(f"Mapillary image search: HTTP {resp.status}", status=resp.status, retryable=False)
            if not isinstance(data, dict) or not isinstance(data.get("data"), list):
                raise HttpFailure("Mapillary image search answered without a 'data' list", retryable=False)
            out.extend(x for x in data["data"] if isinstance(x, dict) and "id" in x)
            url = ((data.get("paging") or {}).get("next")) or None
            params = None  # the next URL carries the query
            if not url:
                break
        return out

    def _download(self, image_id: str) -> bytes:
        if self.cache is not None:
            hit = self.cache.get(f"mapillary:{image_id}:2048")
            if hit is not None:
                return hit
        last: HttpFailure | None = None
        for _ in range(2):  # a URL can expire between the lookup and the download: look it up again once
            resp, data = self.http.get_json(
                f"{self.base}/{image_id}", params={"fields": "thumb_2048_url"}, check=self._check,
                what="Mapillary image lookup",
            )
            if resp.status == 404:
                raise HttpFailure(f"Mapillary has no image {image_id}", status=404, retryable=False)
            url = (data or {}).get("thumb_2048_url") if isinstance(data, dict) else None
            if resp.status >= 300 or not url:
                raise HttpFailure(f"Mapillary image lookup gave no thumb_2048_url (HTTP {resp.status})",
                                  retryable=False)
            try:
                return self.http.get_image(url, cache=self.cache, cache_key=f"mapillary:{image_id}:2048",
                                           what="Mapillary thumbnail")
            except HttpFailure as e:
                if e.status not in (403, 404, 410):
                    raise
                last = e
        raise last


def _is_pano(im: dict[str, Any]) -> bool:
    return bool(im.get("is_pano")) or str(im.get("camera_type", "")).lower() in PANO_CAMERAS


def _point(im: dict[str, Any]) -> tuple[float, float] | None:
    """(lon, lat) from ``computed_geometry``, else ``geometry`` (GeoJSON Point)."""
    for key in ("computed_geometry", "geometry"):
        g = im.get(key)
        if isinstance(g, dict) and isinstance(g.get("coordinates"), list) and len(g["coordinates"]) >= 2:
            try:
                return float(g["coordinates"][0]), float(g["coordinates"][1])
            except (TypeError, ValueError):
                return None
    return None


def _date(captured_at: Any) -> str | None:
    """``captured_at`` is milliseconds since the epoch (UTC); return ``YYYY-MM-DD``."""
    if captured_at in (None, ""):
        return None
    try:
        return dt.datetime.fromtimestamp(float(captured_at) / 1000.0, tz=dt.timezone.utc).date().isoformat()
    except (TypeError, ValueError, OverflowError, OSError):
        return str(captured_at)
