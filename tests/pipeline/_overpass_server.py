"""A scripted stand-in for an Overpass API server, on a real 127.0.0.1 socket.

``OverpassStub`` answers each POST with the next behaviour of its script (and
with ``default`` once the script is used up), and records every query it saw.
Behaviours are small callables ``(handler, query) -> None``; the constructors
below cover what public Overpass servers really do: JSON answers, 429 with
``Retry-After``, 5xx, HTML error pages, remarks, dropped connections, slowness.

``emulate(doc)`` answers like Overpass would from a recorded response: it parses
the tile's bbox and tag filters out of the query and returns the matching
elements of ``doc`` (``out body``) followed by the nodes of the matched ways
(``out skel``), so neighbouring tiles overlap exactly as they do for real.
"""

from __future__ import annotations

import gzip
import json
import re
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Callable

SHARED_OSM = Path(__file__).resolve().parents[3] / "shared" / "data" / "osm"

# A real Overpass 400 page (osm3s 0.7.x), as sent for a syntax error.
HTML_400 = b"""<?xml version="1.0" encoding="UTF-8"?>
<!DOCTYPE html PUBLIC "-//W3C//DTD XHTML 1.0 Strict//EN"
    "http://www.w3.org/TR/xhtml1/DTD/xhtml1-strict.dtd">
<html xmlns="http://www.w3.org/1999/xhtml" xml:lang="en" lang="en">
<head>
  <meta http-equiv="content-type" content="text/html; charset=utf-8" lang="en"/>
  <title>OSM3S Response</title>
</head>
<body>

<p>The data included in this document is from www.openstreetmap.org. The data is made available under ODbL.</p>
<p><strong style="color:#FF0000">Error</strong>: line 3: parse error: Unknown type "wya" </p>

</body>
</html>
"""

REMARK_OOM = (
    'runtime error: Query ran out of memory in "query" at line 1. '
    "It would need at least 0 MB of RAM to continue."
)
REMARK_TIMEOUT = 'runtime error: Query timed out in "query" at line 3 after 181 seconds.'

Behaviour = Callable[[BaseHTTPRequestHandler, str], None]

_STATEMENT = re.compile(r'^\s*(node|way|relation|nwr)\["([^"]+)"(?:="([^"]*)")?\]((?:\([^()]*\))+);\s*$', re.M)
_FILTER = re.compile(r"\(([^()]*)\)")


def parse_query(query: str) -> list[dict]:
    """Parse the union statements of an Overpass QL query into their filters.

    Each statement ``way["building"](s,w,n,e)(poly:"...");`` becomes
    ``{"type": "way", "key": "building", "value": None, "bbox": (s, w, n, e),
    "poly": [(lat, lon), ...] or None}``.
    """
    out = []
    for m in _STATEMENT.finditer(query):
        typ, key, value, filters = m.groups()
        bbox = poly = None
        for f in _FILTER.findall(filters):
            if f.startswith("poly:"):
                nums = [float(x) for x in f[len("poly:") :].strip('"').split()]
                poly = list(zip(nums[0::2], nums[1::2]))
            else:
                bbox = tuple(float(x) for x in f.split(","))
        out.append({"type": typ, "key": key, "value": value, "bbox": bbox, "poly": poly})
    return out


def settings(query: str) -> dict[str, str]:
    """Return the ``[name:value]`` settings at the head of a query."""
    head = query.split(";", 1)[0]
    return dict(re.findall(r"\[(\w+):([^\]]+)\]", head))


def load_recorded(name: str) -> dict:
    """Load a recorded response from ../shared/data/osm (the caller skips if absent)."""
    with gzip.open(SHARED_OSM / f"{name}.overpass.json.gz", "rb") as fh:
        return json.load(fh)


# --------------------------------------------------------------------------- behaviours


def _send(h: BaseHTTPRequestHandler, status: int, body: bytes, content_type: str, headers=None) -> None:
    h.send_response(status)
    h.send_header("Content-Type", content_type)
    h.send_header("Content-Length", str(len(body)))
    for k, v in (headers or {}).items():
        h.send_header(k, v)
    h.end_headers()
    h.wfile.write(body)


def ok(doc: dict | bytes) -> Behaviour:
    """Answer 200 with a JSON document (a dict, or raw bytes sent as they are)."""
    body = doc if isinstance(doc, bytes) else json.dumps(doc).encode()

    def run(h, query):
        _send(h, 200, body, "application/json")

    return run


def status(code: int, body: bytes = b"", *, headers: dict | None = None, content_type: str = "text/html") -> Behaviour:
    def run(h, query):
        _send(h, code, body, content_type, headers)

    return run


def remark(text: str, elements: list | None = None) -> Behaviour:
    """Answer 200 with a JSON body that carries an Overpass ``remark``."""
    return ok({"version": 0.6, "generator": "Overpass API", "elements": elements or [], "remark": text})


def drop(doc: dict) -> Behaviour:
    """Promise the whole body in Content-Length, send half of it, then hang up."""
    body = json.dumps(doc).encode()

    def run(h, query):
        h.send_response(200)
        h.send_header("Content-Type", "application/json")
        h.send_header("Content-Length", str(len(body)))
        h.end_headers()
        h.wfile.write(body[: len(body) // 2])
        h.wfile.flush()
        h.close_connection = True

    return run


def slow(seconds: float, then: Behaviour) -> Behaviour:
    def run(h, query):
        time.sleep(seconds)
        then(h, query)

    return run


def _in_box(lat: float, lon: float, bbox) -> bool:
    s, w, n, e = bbox
    return s <= lat <= n and w <= lon <= e


def emulate(doc: dict) -> Behaviour:
    """Answer like Overpass from a recorded response: filter it by the query's bbox and tags."""
    nodes = {el["id"]: el for el in doc["elements"] if el["type"] == "node"}

    def run(h, query):
        stmts = parse_query(query)
        matched: dict[tuple[str, int], dict] = {}
        for el in doc["elements"]:
            tags = el.get("tags", {})
            for st in stmts:
                if st["type"] != el["type"] or st["key"] not in tags:
                    continue
                if st["value"] is not None and tags[st["key"]] != st["value"]:
                    continue
                if el["type"] == "node":
                    inside = _in_box(el["lat"], el["lon"], st["bbox"])
                else:
                    inside = any(
                        n in nodes and _in_box(nodes[n]["lat"], nodes[n]["lon"], st["bbox"])
                        for n in el.get("nodes", [])
                    )
                if inside:
                    matched[(el["type"], el["id"])] = el
                    break
        body_part = list(matched.values())
        skel = {}
        for el in body_part:
            for n in el.get("nodes", []):
                if n in nodes:
                    skel[n] = {"type": "node", "id": n, "lat": nodes[n]["lat"], "lon": nodes[n]["lon"]}
        answer = {
            "version": 0.6,
            "generator": "Overpass API",
            "osm3s": doc.get("osm3s", {}),
            "elements": body_part + list(skel.values()),
        }
        h.server.stub.served_elements += len(answer["elements"])
        _send(h, 200, json.dumps(answer).encode(), "application/json")

    return run


# --------------------------------------------------------------------------- server


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def do_POST(self):  # noqa: N802 (http.server's naming)
        length = int(self.headers.get("Content-Length", 0))
        query = self.rfile.read(length).decode("utf-8")
        stub = self.server.stub
        with stub.lock:
            stub.queries.append(query)
            behaviour = stub.script.popleft() if stub.script else stub.default
        if behaviour is None:
            _send(self, 500, b"script exhausted", "text/plain")
            return
        behaviour(self, query)

    def log_message(self, format, *args):  # keep test output clean
        pass


class _Server(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address):
        # A client that gave up (read timeout) makes the handler write to a
        # closed socket; that is the scenario under test, not a failure.
        pass


class OverpassStub:
    """A local Overpass stand-in: ``with OverpassStub([behaviour, ...]) as s: s.url``."""

    def __init__(self, script: list[Behaviour] | None = None, *, default: Behaviour | None = None):
        self.script: deque[Behaviour] = deque(script or [])
        self.default = default
        self.queries: list[str] = []
        self.served_elements = 0
        self.lock = threading.Lock()
        self._server = _Server(("127.0.0.1", 0), _Handler)
        self._server.stub = self
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.02}, name="overpass-stub", daemon=True
        )

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}/api/interpreter"

    def __enter__(self) -> "OverpassStub":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
