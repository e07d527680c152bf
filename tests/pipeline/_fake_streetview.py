"""A local stand-in for Google Street View, the Map Tiles API and Mapillary, on 127.0.0.1.

It serves the documented JSON formats and real JPEG bytes (Pillow), from a
synthetic world whose colour encodes the viewing direction:
``RGB = 128 + 100 * (north, east, up)`` of the unit ray. Any image it serves,
whether an equirectangular tile or a Static API perspective view, is computed
analytically from that function, so a client's stitching, re-centring and
heading maths can be checked pixel by pixel against the truth.

Faults are injected by ``FakeStreetView.inject(path_regex, kind, times=...)``:

- ``"429"`` (with ``Retry-After: retry_after``), ``"500"``, ``"403"``;
- ``"slow"`` (sleep ``delay_s`` before answering normally);
- ``"drop"`` (send the headers and half the body, then close the connection);
- ``"truncated"`` (a JPEG cut in half, with a matching Content-Length);
- ``"invalid"`` (bytes that are not an image, served as image/jpeg);
- ``"status"`` (a Street View metadata answer with ``status`` replaced, e.g.
  OVER_QUERY_LIMIT).

Mapillary thumbnail URLs expire: only the URL from the latest ``/{id}`` lookup
works, and search results carry a stale one.

``latency_s`` delays every answer (the fetch benchmark uses 50 ms).
"""

from __future__ import annotations

import io
import json
import math
import re
import socket
import threading
import time
from dataclasses import dataclass, field, replace
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlencode, urlsplit

import numpy as np

EARTH_R = 6_371_008.8


def haversine(lat1, lon1, lat2, lon2) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_R * math.asin(min(1.0, math.sqrt(a)))


def world_colour(north: np.ndarray, east: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The synthetic world: colour = 128 + 100 * ray, continuous in every direction."""
    rgb = np.stack([128 + 100 * north, 128 + 100 * east, 128 + 100 * up], axis=-1)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def world_equirect(width: int, height: int, centre_deg: float = 0.0) -> np.ndarray:
    """The world as an equirectangular image whose centre column faces ``centre_deg``."""
    b = np.radians(centre_deg + ((np.arange(width) + 0.5) / width - 0.5) * 360.0)[None, :]
    e = np.radians(90.0 - (np.arange(height) + 0.5) / height * 180.0)[:, None]
    return world_colour(np.cos(b) * np.cos(e), np.sin(b) * np.cos(e), np.sin(e) + 0 * b)


def world_perspective(size_w: int, size_h: int, heading: float, pitch: float, fov: float) -> np.ndarray:
    """A pinhole view of the world (camera yawed to ``heading``, pitched up by ``pitch``, no roll)."""
    focal = (size_w / 2) / math.tan(math.radians(fov) / 2)
    x = (np.arange(size_w) + 0.5 - size_w / 2)[None, :] + np.zeros((size_h, 1))
    y = (np.arange(size_h) + 0.5 - size_h / 2)[:, None] + np.zeros((1, size_w))
    cx, cy, cz = x, np.full_like(x, focal), -y  # camera space: x right, y forward, z up
    p = math.radians(pitch)
    fy = cy * math.cos(p) - cz * math.sin(p)
    fz = cy * math.sin(p) + cz * math.cos(p)
    h = math.radians(heading)
    east = cx * math.cos(h) + fy * math.sin(h)
    north = -cx * math.sin(h) + fy * math.cos(h)
    n = np.sqrt(east**2 + north**2 + fz**2)
    return world_colour(north / n, east / n, fz / n)


def jpeg(arr: np.ndarray, quality: int = 92) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


J = "application/json"  # the Content-Type of every JSON answer


def _dumps(obj) -> bytes:
    """A JSON answer's body."""
    return json.dumps(obj).encode()


@dataclass
class FakePano:
    pano_id: str
    lat: float
    lon: float
    heading: float = 0.0  # compass bearing of the raw image's centre column
    date: str = "2021-06"
    copyright: str = "© Google"
    # Mapillary view of the same capture
    is_pano: bool = True
    camera_type: str = "spherical"
    creator: str = "alice"
    captured_at: int = 1_623_000_000_000


@dataclass
class Fault:
    pattern: re.Pattern
    kind: str
    times: int
    params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class FakeOptions:
    """How a ``FakeStreetView`` answers: its credentials, image sizes, tiles on or off, added latency."""

    api_key: str = "AIzaFAKE-test-key-0123456789"
    mapillary_token: str = "MLY|fake|token-9876543210"
    image_width: int = 1024
    image_height: int = 512
    tile_size: int = 256
    thumb_width: int = 512
    tiles_enabled: bool = True
    latency_s: float = 0.0


class FakeStreetView:
    """Serve the fake APIs on ``self.url`` (``with FakeStreetView(panos) as srv: ...``).

    The options come as a ``FakeOptions``, or as its fields by keyword
    (``FakeStreetView(panos, latency_s=0.02)``); keywords override ``options``.
    """

    def __init__(self, panos: list[FakePano], options: FakeOptions | None = None, **overrides):
        opts = replace(options or FakeOptions(), **overrides)
        self.panos = {p.pano_id: p for p in panos}
        self.api_key = opts.api_key
        self.mapillary_token = opts.mapillary_token
        self.image_width, self.image_height, self.tile_size = opts.image_width, opts.image_height, opts.tile_size
        self.thumb_width = opts.thumb_width
        self.tiles_enabled = opts.tiles_enabled
        self.metadata_pano_ids = True  # False: the metadata omits pano_id, so clients must use panoIds
        self.latency_s = opts.latency_s
        self.faults: list[Fault] = []
        self.counts: dict[str, int] = {}
        self.requests: list[tuple[str, str, dict]] = []
        self.sessions: set[str] = set()
        self._sig: dict[str, int] = {}
        self._lock = threading.Lock()
        self._cache: dict[tuple, bytes] = {}
        self._server: ThreadingHTTPServer | None = None
        self.url = ""

    # -------------------------------------------------------------- lifecycle

    def __enter__(self) -> FakeStreetView:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        fake = self

        class Handler(_Handler):
            server_fake = fake

        class Server(ThreadingHTTPServer):
            daemon_threads = True
            request_queue_size = 256

            def handle_error(self, request, client_address):  # clients that hang up are expected here
                pass

        self._server = Server(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}"
        threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    # -------------------------------------------------------------- config for clients

    def panos_settings(self, **extra) -> dict:
        """``PanosConfig`` keyword arguments that point the providers at this server."""
        return {
            "google_metadata_url": f"{self.url}/maps/api/streetview/metadata",
            "google_static_url": f"{self.url}/maps/api/streetview",
            "google_tiles_url": self.url,
            "mapillary_url": f"{self.url}/mapillary",
            **extra,
        }

    def inject(self, path_regex: str, kind: str, *, times: int = 1, **params) -> None:
        with self._lock:
            self.faults.append(Fault(re.compile(path_regex), kind, times, params))

    def count(self, path_regex: str) -> int:
        pat = re.compile(path_regex)
        with self._lock:
            return sum(n for p, n in self.counts.items() if pat.search(p))

    def _take_fault(self, path: str) -> Fault | None:
        with self._lock:
            for f in self.faults:
                if f.times > 0 and f.pattern.search(path):
                    f.times -= 1
                    return f
        return None

    def nearest(self, lat: float, lon: float, radius: float) -> FakePano | None:
        best, bd = None, float("inf")
        for p in self.panos.values():
            d = haversine(lat, lon, p.lat, p.lon)
            if d < bd:
                best, bd = p, d
        return best if bd <= radius else None

    def raw_equirect(self, pano: FakePano, width: int, height: int) -> np.ndarray:
        return world_equirect(width, height, pano.heading)

    def _cached(self, key: tuple, make) -> bytes:
        with self._lock:
            hit = self._cache.get(key)
        if hit is None:
            hit = make()
            with self._lock:
                self._cache[key] = hit
        return hit


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_fake: FakeStreetView
    timeout = 15
    # Headers and body go out in two writes; with Nagle on, the body waits for the
    # client's delayed ACK (40 ms on Linux), which would swamp any injected latency.
    disable_nagle_algorithm = True

    def log_message(self, *args) -> None:
        pass

    # -------------------------------------------------------------- plumbing

    def do_GET(self) -> None:
        self._dispatch("GET")

    def do_POST(self) -> None:
        self._dispatch("POST")

    def _dispatch(self, method: str) -> None:
        fake = self.server_fake
        parts = urlsplit(self.path)
        path = parts.path
        q = {k: v[-1] for k, v in parse_qs(parts.query).items()}
        body = b""
        if method == "POST":
            n = int(self.headers.get("Content-Length") or 0)
            body = self.rfile.read(n) if n else b""
        with fake._lock:
            fake.counts[path] = fake.counts.get(path, 0) + 1
            fake.requests.append((method, path, q))
        if fake.latency_s:
            time.sleep(fake.latency_s)
        fault = fake._take_fault(path)
        try:
            if fault is not None and fault.kind in ("429", "500", "403", "slow", "drop", "truncated", "invalid"):
                if self._fault(fault, method, path, q, body):
                    return
            self._route(method, path, q, body, fault)
        except (BrokenPipeError, ConnectionResetError, socket.timeout):
            self.close_connection = True

    def _send(self, status: int, body: bytes, ctype: str = "application/json", headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj, status: int = 200) -> None:
        self._send(status, json.dumps(obj).encode())

    def _fault(self, f: Fault, method, path, q, body) -> bool:
        """Answer with fault ``f``; return False when the normal answer should follow."""
        if f.kind == "429":
            self._send(429, b'{"error": {"code": 429, "status": "RESOURCE_EXHAUSTED"}}',
                       headers={"Retry-After": str(f.params.get("retry_after", 1))})
        elif f.kind == "500":
            self._send(500, b'{"error": {"code": 500, "status": "INTERNAL"}}')
        elif f.kind == "403":
            self._send(403, b'{"error": {"code": 403, "message": "Forbidden", "status": "PERMISSION_DENIED"}}')
        elif f.kind == "slow":
            time.sleep(f.params.get("delay_s", 2.0))
            return False
        elif f.kind in ("drop", "truncated", "invalid"):
            status, data, ctype = self._render(method, path, q, body)
            if f.kind == "invalid":
                data = b"<html><body>not an image</body></html>" * 8
                self._send(200, data, "image/jpeg")
            elif f.kind == "truncated":
                self._send(200, data[: len(data) // 2], ctype)
            else:  # drop: promise the whole body, send half, hang up
                self.send_response(200)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data[: len(data) // 2])
                self.wfile.flush()
                self.close_connection = True
                try:
                    self.connection.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
        return True

    def _route(self, method, path, q, body, fault) -> None:
        status, data, ctype = self._render(method, path, q, body, fault)
        self._send(status, data, ctype)

    # -------------------------------------------------------------- the APIs

    def _render(self, method, path, q, body, fault: Fault | None = None) -> tuple[int, bytes, str]:
        if path == "/maps/api/streetview/metadata":
            return self._static_metadata(q, fault)
        if path == "/maps/api/streetview":
            return self._static_image(q)
        if path == "/v1/createSession":
            return self._create_session(q, body)
        if path.startswith("/v1/streetview/"):
            return self._tiles_api(path, q, body)
        if path.startswith("/mapillary"):
            return self._mapillary(path[len("/mapillary"):], q)
        return 404, b'{"error": "no such endpoint"}', J

    def _static_metadata(self, q, fault: Fault | None) -> tuple[int, bytes, str]:
        """The Street View Static API's metadata endpoint."""
        fake = self.server_fake
        if q.get("key") != fake.api_key:
            return 200, _dumps({"error_message": "The provided API key is invalid.", "status": "REQUEST_DENIED"}), J
        if fault is not None and fault.kind == "status":
            return 200, _dumps({"status": fault.params["status"]}), J
        pano = self._find_pano(q)
        if pano is None:
            return 200, _dumps({"status": "ZERO_RESULTS"}), J
        meta = {"copyright": pano.copyright, "date": pano.date, "location": {"lat": pano.lat, "lng": pano.lon},
                "status": "OK"}
        if fake.metadata_pano_ids:
            meta["pano_id"] = pano.pano_id
        return 200, _dumps(meta), J

    def _static_image(self, q) -> tuple[int, bytes, str]:
        """The Street View Static API: one perspective view."""
        fake = self.server_fake
        if q.get("key") != fake.api_key:
            return (403, b"The Google Maps Platform server rejected your request. The provided API key is invalid.",
                    "text/plain")
        pano = self._find_pano(q)
        if pano is None:
            return 404, b"", "image/jpeg"
        w, h = (int(v) for v in q.get("size", "640x640").split("x"))
        if w > 640 or h > 640:
            return 400, b"size too large", "text/plain"
        heading, pitch, fov = float(q.get("heading", 0)), float(q.get("pitch", 0)), float(q.get("fov", 90))
        key = ("static", w, h, heading, pitch, fov)
        return 200, fake._cached(key, lambda: jpeg(world_perspective(w, h, heading, pitch, fov))), "image/jpeg"

    def _create_session(self, q, body) -> tuple[int, bytes, str]:
        """The Map Tiles API's createSession: a session token for the Street View tiles."""
        fake = self.server_fake
        if q.get("key") != fake.api_key:
            return 400, _dumps({"error": {"code": 400, "message": "API key not valid.",
                                          "status": "INVALID_ARGUMENT"}}), J
        if not fake.tiles_enabled:
            msg = "Map Tiles API has not been used in project 123 before or it is disabled."
            return 403, _dumps({"error": {"code": 403, "message": msg, "status": "PERMISSION_DENIED"}}), J
        req = json.loads(body or b"{}")
        if req.get("mapType") != "streetview":
            return 400, _dumps({"error": {"code": 400, "message": "mapType", "status": "INVALID_ARGUMENT"}}), J
        with fake._lock:
            tok = f"sess-{len(fake.sessions) + 1}"
            fake.sessions.add(tok)
        return 200, _dumps({"session": tok, "expiry": str(int(time.time()) + 3600), "tileWidth": fake.tile_size,
                            "tileHeight": fake.tile_size, "imageFormat": "jpeg"}), J

    def _tiles_api(self, path, q, body) -> tuple[int, bytes, str]:
        """The Map Tiles API's Street View endpoints: panoIds, metadata and tiles."""
        fake = self.server_fake
        if q.get("key") != fake.api_key or q.get("session") not in fake.sessions:
            return 403, _dumps({"error": {"code": 403, "message": "session or key invalid",
                                          "status": "PERMISSION_DENIED"}}), J
        if path == "/v1/streetview/panoIds":
            req = json.loads(body or b"{}")
            r = float(req.get("radius", 50))
            ids = []
            for loc in req.get("locations", []):
                p = fake.nearest(float(loc["lat"]), float(loc["lng"]), r)
                ids.append(p.pano_id if p else "")
            return 200, _dumps({"panoIds": ids}), J
        pano = fake.panos.get(q.get("panoId", ""))
        if pano is None:
            return 404, _dumps({"error": {"code": 404, "message": "Panorama not found.", "status": "NOT_FOUND"}}), J
        if path == "/v1/streetview/metadata":
            return 200, _dumps({
                "panoId": pano.pano_id, "lat": pano.lat, "lng": pano.lon, "originalLat": pano.lat,
                "originalLng": pano.lon, "date": pano.date, "imageHeight": fake.image_height,
                "imageWidth": fake.image_width, "tileHeight": fake.tile_size, "tileWidth": fake.tile_size,
                "heading": pano.heading, "tilt": 90.0, "roll": 0.0, "imageryType": "outdoor",
                "copyright": pano.copyright, "links": [],
            }), J
        m = re.fullmatch(r"/v1/streetview/tiles/(\d+)/(\d+)/(\d+)", path)
        if m:
            z, x, y = (int(g) for g in m.groups())
            return self._tile(pano, z, x, y)
        return 404, b"{}", J

    def _find_pano(self, q) -> FakePano | None:
        fake = self.server_fake
        if q.get("pano"):
            return fake.panos.get(q["pano"])
        lat, lon = (float(v) for v in q["location"].split(","))
        return fake.nearest(lat, lon, float(q.get("radius", 50)))

    def _tile(self, pano: FakePano, z: int, x: int, y: int) -> tuple[int, bytes, str]:
        fake = self.server_fake
        ts = fake.tile_size
        zmax = max(0, math.ceil(math.log2(max(1.0, fake.image_width / ts))))
        if z > zmax:
            return 400, b'{"error": {"code": 400, "status": "INVALID_ARGUMENT"}}', "application/json"
        w, h = fake.image_width >> (zmax - z), fake.image_height >> (zmax - z)
        if x * ts >= w or y * ts >= h:
            return 400, b'{"error": {"code": 400, "status": "INVALID_ARGUMENT"}}', "application/json"

        def make() -> bytes:
            full = fake.raw_equirect(pano, w, h)
            tile = np.zeros((ts, ts, 3), np.uint8)  # a tile past the image edge is padded, as Google's are
            part = full[y * ts : (y + 1) * ts, x * ts : (x + 1) * ts]
            tile[: part.shape[0], : part.shape[1]] = part
            return jpeg(tile)

        return 200, fake._cached(("tile", pano.pano_id, z, x, y), make), "image/jpeg"

    def _mapillary(self, sub: str, q) -> tuple[int, bytes, str]:
        fake = self.server_fake
        if sub.startswith("/cdn/"):
            m = re.fullmatch(r"/cdn/([^/]+)\.jpg", sub)
            pano = fake.panos.get(m.group(1)) if m else None
            if pano is None:
                return 404, b"", "text/plain"
            with fake._lock:
                current = fake._sig.get(pano.pano_id)
            if str(current) != q.get("sig"):
                return 403, b"URL signature expired", "text/plain"
            w = fake.thumb_width
            thumb = fake._cached(("thumb", pano.pano_id, w), lambda: jpeg(fake.raw_equirect(pano, w, w // 2)))
            return 200, thumb, "image/jpeg"
        auth = self.headers.get("Authorization", "")
        if auth != f"OAuth {fake.mapillary_token}" and q.get("access_token") != fake.mapillary_token:
            msg = "Invalid OAuth access token - Cannot parse access token"
            return 401, _dumps({"error": {"message": msg, "type": "OAuthException", "code": 190}}), J
        if sub == "/images":
            if "fields" not in q:
                return 400, b'{"error": {"message": "fields required"}}', J
            w, s, e, n = (float(v) for v in q["bbox"].split(","))
            limit = int(q.get("limit", 2000))
            after = int(q.get("after", 0))
            inside = [p for p in sorted(fake.panos.values(), key=lambda p: p.pano_id)
                      if s <= p.lat <= n and w <= p.lon <= e]
            page = inside[after : after + limit]
            data = [{
                "id": p.pano_id, "is_pano": p.is_pano, "camera_type": p.camera_type,
                "computed_geometry": {"type": "Point", "coordinates": [p.lon, p.lat]},
                "computed_compass_angle": p.heading, "captured_at": p.captured_at,
                "thumb_2048_url": f"{fake.url}/mapillary/cdn/{p.pano_id}.jpg?sig=stale",
                "creator": {"username": p.creator, "id": "1"},
            } for p in page]
            out = {"data": data}
            if after + limit < len(inside):
                nq = {**q, "after": str(after + limit), "access_token": fake.mapillary_token}
                out["paging"] = {"cursors": {"after": str(after + limit)},
                                 "next": f"{fake.url}/mapillary/images?{urlencode(nq)}"}
            return 200, json.dumps(out).encode(), J
        m = re.fullmatch(r"/([^/]+)", sub)
        pano = fake.panos.get(m.group(1)) if m else None
        if pano is None:
            return 404, json.dumps({"error": {"message": "Unsupported get request", "code": 100}}).encode(), J
        with fake._lock:
            sig = fake._sig.get(pano.pano_id, 0) + 1
            fake._sig[pano.pano_id] = sig
        thumb_url = f"{fake.url}/mapillary/cdn/{pano.pano_id}.jpg?sig={sig}"
        return 200, _dumps({"id": pano.pano_id, "thumb_2048_url": thumb_url}), J


def main(argv: list[str] | None = None) -> int:
    """Serve the fake in its own process (the fetch benchmark keeps it off the client's GIL).

    Prints ``<url> <api key>`` once ready and serves until stdin is closed.
    ``--warm-static N`` renders Static API images with headings 0..N-1 first.
    """
    import argparse
    import sys

    ap = argparse.ArgumentParser()
    ap.add_argument("--latency-ms", type=float, default=0.0)
    ap.add_argument("--warm-static", type=int, default=0)
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args(argv)
    srv = FakeStreetView([FakePano("P1", 60.17, 24.94)])
    for i in range(args.warm_static):
        key = ("static", args.size, args.size, float(i), 0.0, 90.0)
        srv._cache[key] = jpeg(world_perspective(args.size, args.size, float(i), 0.0, 90.0))
    srv.latency_s = args.latency_ms / 1000.0
    srv.start()
    print(srv.url, srv.api_key, flush=True)
    sys.stdin.read()
    srv.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
