"""Helpers for the annotation app tests: a tiny region built under tmp_path (the fixtures are in conftest.py).

The region "testville" is a 6 x 6 street grid in Helsinki with named streets,
two routes of 16 nodes with landmarks and sub-routes, rendered-looking
panoramas and views made with Pillow, and a pairs table with gold pairs.
Import what a test needs by name: ``from app_helpers import make_app, arrive``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
import os
import re
from pathlib import Path

import pandas as pd
import pytest
import sqlalchemy as sa

REGION = "testville"
STREETS_EW = ["Testikatu", "Mannerheimintie", "Kaivokatu", "Aleksanterinkatu", "Bulevardi", "Esplanadi"]
STREETS_NS = ["Mallitie", "Fredrikinkatu", "Yrjonkatu", "Annankatu", "Kalevankatu", "Lonnrotinkatu"]
N = 6
LAT0, LON0 = 60.1690, 24.9330
DLAT, DLON = 0.00036, 0.00072  # about 40 m each way
PASSWORD = "correct horse battery staple"
SECRET = "test-secret-key-for-the-annotation-app"
PAYLOADS = ['<script>alert(1)</script>', '<img src=x onerror=alert(1)>', '"><svg onload=alert(1)>',
            'javascript:alert(1)']


def node_id(r: int, c: int) -> int:
    return r * N + c


def _bearing(lat1, lon1, lat2, lon2) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dl = math.radians(lon2 - lon1)
    x = math.sin(dl) * math.cos(p2)
    y = math.cos(p1) * math.sin(p2) - math.sin(p1) * math.cos(p2) * math.cos(dl)
    return (math.degrees(math.atan2(x, y)) + 360) % 360


def _pano_image(seed: int, w: int = 256, h: int = 128):
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (w, h), (135, 185, 235))
    d = ImageDraw.Draw(img)
    d.rectangle([0, h // 2, w, h], fill=(95, 95, 100))
    for i in range(8):
        x0 = i * w // 8
        col = ((seed * 37 + i * 53) % 200 + 30, (seed * 17 + i * 91) % 200 + 30, (i * 29 + seed * 7) % 200 + 30)
        top = h // 2 - 10 - ((seed + i * 13) % 40)
        d.rectangle([x0 + 2, top, x0 + w // 8 - 2, h // 2], fill=col)
    d.rectangle([w // 2 - 3, h // 2 - 50, w // 2 + 3, h // 2], fill=(250, 220, 0))  # forward marker
    d.text((w // 2 + 6, 8), f"node {seed}", fill=(0, 0, 0))
    return img


def build_region(data_dir: Path, *, gold: bool = True) -> Path:
    """Write the testville artifacts under ``data_dir/testville``; return that folder."""
    root = data_dir / REGION
    (root / "graph").mkdir(parents=True, exist_ok=True)
    (root / "pairs").mkdir(parents=True, exist_ok=True)
    (root / "panos" / "pano").mkdir(parents=True, exist_ok=True)
    (root / "panos" / "views").mkdir(parents=True, exist_ok=True)
    rows = []
    for r in range(N):
        for c in range(N):
            rows.append({"node_id": node_id(r, c), "lat": LAT0 + r * DLAT, "lon": LON0 + c * DLON,
                         "is_intersection": True, "out_bearings": [0.0], "degree": 4, "osm_id": 1000 + node_id(r, c)})
    nodes = pd.DataFrame(rows)
    nodes.to_parquet(root / "graph" / "nodes.parquet", index=False)
    edges = []
    for r in range(N):
        for c in range(N):
            for (r2, c2, name) in ((r, c + 1, STREETS_EW[r]), (r + 1, c, STREETS_NS[c])):
                if r2 < N and c2 < N:
                    for u, v in ((node_id(r, c), node_id(r2, c2)), (node_id(r2, c2), node_id(r, c))):
                        a, b = rows[u], rows[v]
                        edges.append({"u": u, "v": v, "length_m": 40.0, "way_id": 1, "highway": "residential",
                                      "bearing_deg": _bearing(a["lat"], a["lon"], b["lat"], b["lon"]), "name": name})
    pd.DataFrame(edges).to_parquet(root / "graph" / "edges.parquet", index=False)

    paths = {
        f"{REGION}-0-0": [(0, c) for c in range(N)] + [(r, N - 1) for r in range(1, N)]
        + [(N - 1, c) for c in range(N - 2, 0, -1)],
        f"{REGION}-0-1": [(r, 0) for r in range(N)] + [(N - 1, c) for c in range(1, N)]
        + [(r, N - 1) for r in range(N - 2, 1, -1)],
    }
    routes, lms, index = [], [], []
    seen = set()
    for rid, cells in paths.items():
        ids = [node_id(r, c) for r, c in cells]
        heads = [_bearing(rows[a]["lat"], rows[a]["lon"], rows[b]["lat"], rows[b]["lon"]) for a, b in zip(ids, ids[1:])]
        heads.append(heads[-1])
        routes.append({"route_id": rid, "nodes": ids, "length_m": 40.0 * (len(ids) - 1), "headings_deg": heads,
                       "source_cluster": 0, "dest_cluster": 1, "n_intersections": 4, "seed": 0})
        pano_ids = []
        for nid, h in zip(ids, heads):
            pid = f"render-{nid}-h{int(round(h)) % 360:03d}"
            pano_ids.append(pid)
            if pid in seen:
                continue
            seen.add(pid)
            img = _pano_image(nid)
            img.save(root / "panos" / "pano" / f"{pid}.jpg", quality=85)
            views = {}
            for k, v in enumerate(("left", "front", "right", "rear")):
                x = [3, 0, 1, 2][k] * 64 + 32  # left = -90, front = 0, right = +90, rear = 180
                crop = img.crop(((x + 64) % 256 - 32 + 0, 24, (x + 64) % 256 + 32, 88)).resize((96, 96))
                rel = f"views/{pid}_{v}.jpg"
                crop.save(root / "panos" / rel, quality=85)
                views[f"view_{v}"] = rel
            index.append({"pano_id": pid, "source_pano_id": pid, "node_id": nid, "lat": rows[nid]["lat"],
                          "lon": rows[nid]["lon"], "pano_lat": rows[nid]["lat"], "pano_lon": rows[nid]["lon"],
                          "heading_deg": h, "north_offset_deg": h, "capture_date": None, "attribution": "test",
                          "license": "CC0", "provider": "render", "path": f"pano/{pid}.jpg", "sha256": "0" * 64,
                          **views})
        m = len(ids)
        marks = [4, 8, 12]
        bounds = [0] + marks + [m - 1]
        lms.append({"route_id": rid, "nodes": ids, "pano_ids": pano_ids, "landmarks": marks,
                    "sub_routes": [list(range(bounds[t], bounds[t + 1] + 1)) for t in range(4)], "solver": "test"})
    (root / "routes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in routes))
    (root / "landmarks.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lms))
    pd.DataFrame(index).to_parquet(root / "panos" / "index.parquet", index=False)
    fronts = [r["view_front"] for r in index]
    ids_ = [r["pano_id"] for r in index]
    tasks = []
    for i in range(10):
        a, b = i, (i + 7) % len(ids_)
        tasks.append({"pair_id": f"{REGION}-front-{i:03d}", "image_a": ids_[a], "image_b": ids_[b],
                      "path_a": fronts[a], "path_b": fronts[b], "region": REGION, "unit": "front",
                      "criteria": ["describability", "memorability", "recognizability"],
                      "left": "a" if i % 2 == 0 else "b",
                      "gold": (("a" if i % 3 else "b") if gold and i >= 6 else None)})
    (root / "pairs" / "tasks.jsonl").write_text("".join(json.dumps(t) + "\n" for t in tasks))
    return root


def reset_postgres(url: str) -> None:
    eng = sa.create_engine(url)
    with eng.begin() as conn:
        conn.execute(sa.text("DROP SCHEMA IF EXISTS public CASCADE"))
        conn.execute(sa.text("CREATE SCHEMA public"))
    eng.dispose()


_SHARED_DATA: list[Path] = []


def shared_region_data() -> Path:
    """Build testville once per test process (read-only for tests); return its data dir."""
    if not _SHARED_DATA:
        import atexit
        import shutil
        import tempfile

        d = Path(tempfile.mkdtemp(prefix="t2n-testville-"))
        atexit.register(shutil.rmtree, d, True)
        build_region(d)
        _SHARED_DATA.append(d)
    return _SHARED_DATA[0]


def _template_db() -> Path:
    path = shared_region_data() / "template.db"
    if not path.exists():
        from annotation_ui import db

        eng = db.make_engine(f"sqlite:///{path}")
        db.upgrade(eng)
        with eng.connect() as conn:
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        eng.dispose()
    return path


def app_config(tmp_path: Path, db_url: str | None = None, *, own_data: bool = False, **extra) -> dict:
    if own_data:
        data = tmp_path / "data"
        if not (data / REGION).exists():
            build_region(data)
    else:
        data = shared_region_data()
    if db_url is None:
        # A copy of a database migrated once per process: the app's own upgrade is then a no-op.
        import shutil

        dest = tmp_path / "annotations.db"
        if not dest.exists():
            shutil.copyfile(_template_db(), dest)
        db_url = f"sqlite:///{dest}"
    cfg = {"TESTING": True, "SECRET_KEY": SECRET, "ADMIN_PASSWORD": PASSWORD, "DATA_DIR": str(data),
           "REGION": REGION, "INSTANCE_PATH": str(tmp_path / "instance"),
           "DATABASE_URL": db_url, "WORKERS_PER_ITEM": 2,
           "QUAL_RETRY_DELAY_S": 3600, "FAST_DESCRIBE_S": 0.0, "FAST_RANK_S": 0.0}
    cfg.update(extra)
    return cfg


def make_app(tmp_path: Path, db_url: str | None = None, *, publish: bool = True, own_data: bool = False, **extra):
    from annotation_ui import create_app
    from annotation_ui.cli import import_and_publish

    app = create_app(app_config(tmp_path, db_url, own_data=own_data, **extra))
    if publish:
        with app.app_context():
            import_and_publish(REGION, publish=True, workers=None)
    return app


DB_PARAMS = [pytest.param("sqlite", id="sqlite"),
             pytest.param("postgres", id="postgres", marks=pytest.mark.postgres)]


def db_url_for(kind: str, tmp_path: Path) -> str | None:
    if kind == "sqlite":
        return None
    url = os.environ.get("DATABASE_URL_TEST")
    if not url:
        pytest.skip("set DATABASE_URL_TEST=postgresql+psycopg://... to run the PostgreSQL tests")
    reset_postgres(url)
    return url


# -- helpers ------------------------------------------------------------------------
def invite_token(worker_id: str) -> str:
    from annotation_ui.platforms import make_invite_token

    return make_invite_token(worker_id, SECRET)


def arrive(client, worker_id: str) -> str:
    """Follow a worker's invite link; return their worker URL prefix ``/w/<ticket>``."""
    r = client.get("/", query_string={"token": invite_token(worker_id)})
    assert r.status_code == 303, r.get_data(as_text=True)
    m = re.match(r"^(/w/[^/]+)/", r.headers["Location"])
    assert m, r.headers["Location"]
    return m.group(1)


def qualify_directly(app, worker_id: str, platform: str = "selfhosted") -> None:
    from annotation_ui.models import Worker, utcnow

    with app.app_context():
        from annotation_ui import db

        s = db.session()
        w = s.get(Worker, f"{platform}:{worker_id}")
        w.qualified_at = utcnow()
        s.commit()


def qualified_worker(app, client, worker_id: str) -> str:
    base = arrive(client, worker_id)
    qualify_directly(app, worker_id)
    return base


def csrf_of(html: str, form_id: str | None = None) -> str:
    if form_id:
        i = html.index(f'id="{form_id}"')
        html = html[i:]
    m = re.search(r'name="csrf_token" value="([^"]+)"', html)
    assert m, "no csrf token on the page"
    return m.group(1)


def claim(client, base: str, kind: str) -> tuple[str, str]:
    """Ask for the next task; return (task path, page html)."""
    r = client.get(f"{base}/next/{kind}")
    assert r.status_code == 303, r.get_data(as_text=True)
    path = r.headers["Location"]
    page = client.get(path)
    assert page.status_code == 200
    return path, page.get_data(as_text=True)


def route_form(html: str, texts: dict | None = None, n: int = 4) -> dict:
    data = json.loads(re.search(r'id="route-data">(.*?)</script>', html, re.S).group(1))
    form = {"csrf_token": csrf_of(html, "describe-form"), "visited_max": str(len(data["steps"]) - 1),
            "keystrokes": "400", "paste_events": "0", "client_ms": "150000"}
    for k in range(1, n + 1):
        form[f"landmark_{k}"] = f"A tall yellow building with a clock number {k}"
        form[f"direction_{k}"] = f"Walk straight on and turn left at crossing {k}"
    form.update(texts or {})
    return form


def count(app, model) -> int:
    with app.app_context():
        from annotation_ui import db

        s = db.session()
        n = s.scalar(sa.select(sa.func.count()).select_from(model))
        s.rollback()
        return n


def now_utc() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def describe_as(app, client, worker_id: str, route: str = f"{REGION}-0-0") -> int:
    """Have ``worker_id`` describe routes through the app until ``route`` is done; return its submission id."""
    from annotation_ui import db
    from annotation_ui.models import Submission

    base = qualified_worker(app, client, worker_id)
    for _ in range(4):
        path, html = claim(client, base, "describe")
        rid = json.loads(re.search(r'id="route-data">(.*?)</script>', html, re.S).group(1))["route_id"]
        r = client.post(path, data=route_form(html))
        assert r.status_code == 303, r.get_data(as_text=True)
        if rid == route:
            with app.app_context():
                s = db.session()
                sid = s.scalar(sa.select(Submission.id).where(Submission.assignment_id == path.rsplit("/", 1)[-1]))
                s.rollback()
            return sid
    raise AssertionError(f"{worker_id} was never offered {route}")


def publish_follows(app, workers: int = 2) -> None:
    """Make follow items from the stored descriptions and publish them."""
    from annotation_ui import db, importer

    with app.app_context():
        s = db.session()
        rep = importer.follow_items_from_descriptions(s, region=REGION, data_dir=app.config["DATA_DIR"])
        assert rep.items >= 1
        importer.publish(s, region=REGION, kind="follow", workers_per_item=workers, reward_cents=25)
        s.commit()


@contextlib.contextmanager
def live_server(app):
    """Serve ``app`` on a free local port in a thread (the simulated crowd's ``local_server``); yield its base URL.

    Its database engine is disposed afterwards, so no test leaves a pooled connection open.
    """
    from annotation_ui.simulated.serving import local_server

    try:
        with local_server(app) as base:
            yield base
    finally:
        app.extensions["t2n_db"]["engine"].dispose()


def textbook_levenshtein(a: str, b: str) -> int:
    """The textbook Levenshtein DP (full table), for checking ``annotation_ui.draft.levenshtein``."""
    d = [[i + j if i * j == 0 else 0 for j in range(len(b) + 1)] for i in range(len(a) + 1)]
    for i in range(1, len(a) + 1):
        for j in range(1, len(b) + 1):
            d[i][j] = min(d[i - 1][j] + 1, d[i][j - 1] + 1, d[i - 1][j - 1] + (a[i - 1] != b[j - 1]))
    return d[-1][-1]


#: Debian's Chromium, which the browser tests drive (``playwright install`` cannot download browsers here).
CHROMIUM = "/usr/bin/chromium"


def browser_marks() -> list:
    """The ``pytestmark`` of a browser test module: marked ``browser``, and skipped, saying why, without Chromium."""
    marks = [pytest.mark.browser]
    if not Path(CHROMIUM).exists():
        marks.append(pytest.mark.skip(reason=f"{CHROMIUM} is missing; install it with `apt-get install -y chromium` "
                                             "to run the browser tests"))
    return marks


@contextlib.contextmanager
def headless_chromium():
    """Yield Debian's chromium (``CHROMIUM``) driven by Playwright, headless and sandbox-free."""
    from playwright import sync_api

    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run"])
        try:
            yield b
        finally:
            b.close()
