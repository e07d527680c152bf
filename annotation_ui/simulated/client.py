"""The simulated crowd's HTTP client: a worker session that drives the app's own pages, as a browser would.

``SimWorker`` talks plain HTTP to a local app over one kept-alive connection,
reads the app's pages with regular expressions (``parse_page``: its own markup,
double-quoted attributes; fast enough for load tests), follows only the links
and redirects the app gives it, and answers like the labelled simulated crowd:
ranking pairs by ``ranking.simulate``'s salience rule, routes with the
simulated describer. The load test (bench/) drives the same class against
self-hosted invites; the simulated crowd (``annotation_ui.simulated.runner``)
arrives on the ``simulated`` platform, so the app stores ``source = simulated``.
"""

from __future__ import annotations

import contextlib
import html
import http.client
import io
import json
import random
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping
from urllib.parse import quote, urlencode, urlsplit

import numpy as np

from core.geo import haversine_m
from ranking.simulate import CrowdConfig, salience

from .describer import describe_route, metres
from .wording import worker_seed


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


def find_form(page: Page, *, action_part: str | None = None, form_id: str | None = None) -> dict | None:
    """Return the first form of ``page`` with id ``form_id`` or whose action holds ``action_part``; else None."""
    for f in page.forms:
        if form_id is not None and f["id"] == form_id:
            return f
        if action_part is not None and action_part in f["action"]:
            return f
    return None


_ROUTE_DATA_RE = re.compile(r'<script type="application/json" id="route-data">(.*?)</script>', re.S)
_MEDIA_BASE_RE = re.compile(r'data-media-base="([^"]*)"')
_QUAL_REASONS_RE = re.compile(r'<ul id="qual-reasons">(.*?)</ul>', re.S)
_QUAL_FAILED_RE = re.compile(r'<div class="notice" id="qual-failed">.*?<ul>(.*?)</ul>', re.S)


def _list_items(html_text: str) -> list[str]:
    """The texts of the ``<li>`` items of a list's inner HTML."""
    return [html.unescape(re.sub(r"<[^>]+>", "", x)).strip() for x in re.findall(r"<li>(.*?)</li>", html_text, re.S)]


class SimWorker:
    """One simulated worker driving the app over HTTP, as a browser would.

    ``record(label, seconds, status)`` is called for every request (the load test's
    latency log). ``think(what)`` is called where a person would pause: ``"rank"``
    before a ranking answer, ``"step"`` before each route step, ``"write"`` before
    a route submit. The worker follows the app's own pages and forms; it knows the
    worker URLs only from the redirects and links the app gives it.
    """

    #: Seconds a request may take before the worker gives up on it.
    timeout_s: float = 30.0

    def __init__(self, base_url: str, worker_id: str, *, seed: int, graph_dir: str | Path | None = None,
                 record=None, think=None, fetch_media: bool = True, cache_media: bool = True):
        parts = urlsplit(base_url)
        if parts.scheme != "http" or not parts.hostname:
            msg = f"The simulated crowd talks plain HTTP to a local app; got base URL {base_url!r}."
            raise ValueError(msg)
        self.host, self.port = parts.hostname, parts.port or 80
        self.worker_id = worker_id
        self.seed = seed
        self.rng = random.Random(f"sim-worker:{seed}:{worker_id}")
        self.graph_dir = graph_dir
        self.record = record or (lambda label, seconds, status: None)
        self.think = think or (lambda what: None)
        self.fetch_media = fetch_media
        # Whether a describer fetches every step's panorama and views (a browser does; the texts never use
        # them): the crowd pass turns it off, keeping the images of the ranking pairs it judges.
        self.route_media = True
        # ``turn()`` is held around every request that may lease a task (asking for one, an answer the app
        # answers with the next): a crowd pass runs its workers at once but lets them lease in a fixed order.
        self.turn = contextlib.nullcontext
        # Like a browser cache: each image URL is fetched once (the app sends max-age for images).
        self.cache_media = cache_media
        self._media_cache: dict[str, bytes | None] = {}
        self.replays = 0
        self.replay_bad = 0
        self.ticket: str | None = None
        self.stored: dict[str, list[str]] = {"rank": [], "describe": []}
        #: Why the last qualification attempt failed (the result page's list); empty when it passed.
        self.qual_reasons: list[str] = []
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
    def arrive(self, invite_token: str, *, platform: str = "selfhosted") -> str:
        """Open the invite link; keep the signed ticket the app puts in the worker URLs.

        ``platform`` names the entry the token is for: ``"selfhosted"`` opens
        ``/?token=...`` (the links ``invite_url`` makes), any other ``/start/<platform>?token=...``
        (``"simulated"``: the simulated crowd's own platform, ``platforms.simulated``).
        """
        entry = "/" if platform == "selfhosted" else f"/start/{platform}"
        r = self._expect(self.request("GET", f"{entry}?" + urlencode({"token": invite_token}), label="arrive"),
                         302, 303, what="the invite link")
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
        home = self.home().text
        page = parse_page(home)
        start = find_form(page, action_part="/qualify")
        self.qual_reasons = []
        if start is None:
            failed = _QUAL_FAILED_RE.search(home)
            if failed is None:
                return True  # qualified already, or no qualification in this app
            # Failed before and waiting for a retry, or out of attempts: the home page says why.
            self.qual_reasons = _list_items(failed.group(1)) or ["the qualification is closed to this worker"]
            return False
        r = self._expect(self.request("POST", start["action"], form=start["fields"], label="qualify"), 302, 303,
                         what="starting the qualification")
        for _ in range(6):
            loc = r.location or ""
            if "/result" in loc:
                res = self._expect(self.request("GET", loc, label="qualify"), 200, what="the qualification result")
                m = _QUAL_REASONS_RE.search(res.text)
                self.qual_reasons = _list_items(m.group(1)) if m else []
                return m is None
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
            f = find_form(page, action_part=loc.split("?")[0])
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
        self.qual_reasons = ["the qualification did not reach its result page in 6 steps"]
        return False

    def take_task(self, kind: str, *, double_submit: bool = False) -> str:
        """Do one task of ``kind``; return ``"stored"``, ``"none"`` (nothing left) or ``"lost"``.

        ``double_submit`` posts the answer a second time (a double click); the app must
        store nothing more and answer with a redirect (counted in ``replays``/``replay_bad``).
        """
        task_path = self._next_task.pop(kind, None)
        page_r = self.request("GET", task_path, label=f"{kind}_page") if task_path else None
        if page_r is None or page_r.status == 404:  # no next task yet, or it went to someone else meanwhile
            with self.turn():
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
        f = find_form(page, form_id="rank-form" if kind == "rank" else "describe-form")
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
        with self.turn():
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
        f = find_form(page, action_part="/finish")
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
            if self.fetch_media and self.route_media and media_base:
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
        seed = worker_seed(self.seed, self.worker_id)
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
        from PIL import Image  # heavy: only when an image is looked at

        with Image.open(io.BytesIO(data)) as im:
            return salience(np.asarray(im.convert("RGB")))
    except Exception:  # an image the simulated eye cannot read: answer without it
        return None
