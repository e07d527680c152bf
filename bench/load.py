"""Load test: the annotation app under gunicorn, driven by simulated workers over HTTP.

Usage::

    .venv/bin/python bench/load.py [--db sqlite|postgres|both] [--saturation-s 20] [--rounds 2] [--crowd-s 60]
                                   [--crowd-workers 200] [--gunicorn-workers 4] [--worker-class sync|gthread]
                                   [--json out.json]

Two measurements, each a bounded loop that stops by itself, all traffic on 127.0.0.1:

1. **Saturation throughput.** Closed-loop clients with no think time, each a
   signed-in, qualified simulated worker doing ranking tasks: load the task page,
   post the answer. The answer's 303 leads straight to the next pair's task page
   (the app leases it in the answer's transaction), so a pair is two requests, as
   for the anchor. Reported as task-page-plus-submit pairs per second. Beside it,
   with the same client and the same gunicorn settings, the *anchor*
   (``bench/_anchor_app.py``: bare Flask + SQLite-WAL, render a page, insert one
   row); the two alternate in ``--rounds`` slices so that other load on the
   machine falls on both alike. Every 25th answer is posted twice (a double
   click) to check that replays store nothing under load.
2. **Crowd-like load.** ``--crowd-workers`` workers pacing like people: rankers
   answer every 2-5 s; describers step along a route every 1-3 s (fetching the
   panorama and the four views of each step, as the page does, with a browser
   cache per worker), then submit the route. Latency of every request is logged;
   the goal is p95 < 200 ms. A worker whose next pause would end after the window
   stops there (as a person leaving); it does not rush the rest of its task.
   Each client process also reports its own lag (how late a 10 ms sleep wakes up),
   the part of every latency that is the client's, not the server's.

After each phase the submissions are counted in the database: every answer the
app acknowledged must be there exactly once (``lost`` and ``duplicated`` must be 0).

The input is a generated region in the formats of docs/ARTIFACTS.md
(``make_region``): pairs, routes, landmarks and small JPEG panoramas, so the
test needs no pipeline run. PostgreSQL is used when ``--db postgres`` (or both)
and a server answers at ``--pg-url`` (default ``$BENCH_PG_URL``, else
``postgresql+psycopg://bench:bench@127.0.0.1:5432/talk2nav_bench``); the bench
drops and recreates that database's ``public`` schema, so point it at a scratch database.
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import multiprocessing as mp
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

VENV_BIN = Path(sys.executable).parent
LAT0, LON0 = 60.17, 24.94
SECRET = "bench-secret-not-for-production"
DEFAULT_PG_URL = "postgresql+psycopg://bench:bench@127.0.0.1:5432/talk2nav_bench"


# -- the generated region ------------------------------------------------------------------
def _jpegs(n: int, size: tuple[int, int], seed: int) -> list[bytes]:
    """Return ``n`` small JPEGs of different salience (saturated blocks on grey)."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        h, w = size
        img = np.full((h, w, 3), 120, np.uint8) + rng.integers(0, 20, (h, w, 3), dtype=np.uint8)
        for _ in range(k % 5):
            y, x = rng.integers(0, h - 8), rng.integers(0, w - 8)
            img[y:y + 8, x:x + 8] = rng.choice([(230, 30, 30), (30, 60, 230), (240, 200, 20)])
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=80)
        out.append(buf.getvalue())
    return out


def make_region(data_dir: Path, name: str = "bench", *, n_pairs: int = 20_000, n_routes: int = 240,
                nodes_per_route: int = 17, seed: int = 0) -> Path:
    """Write a small region (graph, routes, landmarks, panos, pairs) under ``data_dir/name``."""
    import pandas as pd

    rng = random.Random(seed)
    root = data_dir / name
    (root / "graph").mkdir(parents=True, exist_ok=True)
    (root / "panos" / "img").mkdir(parents=True, exist_ok=True)
    (root / "pairs").mkdir(parents=True, exist_ok=True)
    m_lat = 1 / 111_195.0
    m_lon = 1 / (111_195.0 * np.cos(np.radians(LAT0)))
    lat, lon, inter, routes, lms, rows = [], [], [], [], [], []
    eu, ev, eb, en = [], [], [], []
    panos = _jpegs(6, (64, 128), seed)
    views = _jpegs(6, (48, 48), seed + 1)
    step = 12.0
    for r in range(n_routes):
        x0, y0 = (r % 20) * 400.0, (r // 20) * 400.0
        ids = []
        for i in range(nodes_per_route):
            # North for the first half, then east: one right turn at an intersection.
            half = nodes_per_route // 2
            x, y = (x0, y0 + i * step) if i <= half else (x0 + (i - half) * step, y0 + half * step)
            nid = len(lat)
            lat.append(LAT0 + y * m_lat)
            lon.append(LON0 + x * m_lon)
            inter.append(i % 4 == 0 or i == half)
            ids.append(nid)
        for a, b in zip(ids[:-1], ids[1:]):
            eu += [a, b]
            ev += [b, a]
            north = (a - ids[0]) < nodes_per_route // 2
            eb += [0.0 if north else 90.0, 180.0 if north else 270.0]
            en += [f"Penkkikatu {r}" if north else f"Mallitie {r}"] * 2
        headings = [0.0 if i < nodes_per_route // 2 else 90.0 for i in range(nodes_per_route)]
        rid = f"{name}-{seed}-{r:05d}"
        pano_ids = [f"render-{n}-h{int(headings[k]):03d}" for k, n in enumerate(ids)]
        routes.append({"route_id": rid, "nodes": ids, "headings_deg": headings,
                       "length_m": step * (nodes_per_route - 1), "source_cluster": 0, "dest_cluster": 1,
                       "n_intersections": 4, "seed": seed})
        q = (nodes_per_route - 1) // 4
        marks = [q, 2 * q, 3 * q]
        cuts = [0, *marks, nodes_per_route - 1]
        lms.append({"route_id": rid, "nodes": ids, "pano_ids": pano_ids, "landmarks": marks,
                    "sub_routes": [list(range(a, b + 1)) for a, b in zip(cuts[:-1], cuts[1:])]})
        for k, (n, pid) in enumerate(zip(ids, pano_ids)):
            rel = {"path": f"img/{pid}.jpg"}
            (root / "panos" / rel["path"]).write_bytes(panos[(n * 7 + k) % len(panos)])
            for j, v in enumerate(("left", "front", "right", "rear")):
                rel[f"view_{v}"] = f"img/{pid}_{v}.jpg"
                (root / "panos" / rel[f"view_{v}"]).write_bytes(views[(n + j) % len(views)])
            rows.append({"pano_id": pid, "source_pano_id": pid, "node_id": n, "lat": lat[n], "lon": lon[n],
                         "pano_lat": lat[n], "pano_lon": lon[n], "heading_deg": headings[k], "north_offset_deg": 0.0,
                         "capture_date": None, "attribution": "generated", "license": "CC0", "provider": "render",
                         "sha256": "", **rel})
    n = len(lat)
    pd.DataFrame({"node_id": np.arange(n), "lat": lat, "lon": lon, "is_intersection": inter,
                  "out_bearings": [[0.0]] * n, "degree": [4 if x else 2 for x in inter],
                  "osm_id": np.arange(n)}).to_parquet(root / "graph" / "nodes.parquet")
    pd.DataFrame({"u": eu, "v": ev, "length_m": step, "bearing_deg": eb, "way_id": 1, "highway": "residential",
                  "name": en}).to_parquet(root / "graph" / "edges.parquet")
    pd.DataFrame(rows).to_parquet(root / "panos" / "index.parquet")
    with open(root / "routes.jsonl", "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in routes)
    with open(root / "landmarks.jsonl", "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in lms)
    with open(root / "pairs" / "tasks.jsonl", "w") as fh:
        for k in range(n_pairs):
            a, b = rng.sample(rows, 2)
            fh.write(json.dumps({"pair_id": f"{name}-front-{k:06d}", "image_a": a["pano_id"], "image_b": b["pano_id"],
                                 "path_a": a["view_front"], "path_b": b["view_front"], "region": name, "unit": "front",
                                 "criteria": ["describability", "memorability", "recognizability"],
                                 "left": "a" if k % 2 else "b", "gold": None}) + "\n")
    return root


# -- servers ----------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def postgres_cpu_s() -> float:
    """Return the CPU seconds used so far by every process named ``postgres`` (the local cluster)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            raw = (d / "stat").read_text()
        except OSError:
            continue
        comm = raw[raw.index("(") + 1 : raw.rindex(")")]
        if comm == "postgres":
            fields = raw.rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
    return total / tick


class Server:
    """A gunicorn process group on 127.0.0.1 that this script started (and stops)."""

    def __init__(self, app_spec: str, env: dict, *, workers: int, health: str, log_path: Path,
                 worker_class: str = "sync", threads: int = 2, cwd: Path = ROOT):
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.log = open(log_path, "w")
        cmd = [str(VENV_BIN / "gunicorn"), "-w", str(workers), "-b", f"127.0.0.1:{self.port}",
               "--worker-class", worker_class, "--backlog", "2048", "--timeout", "60", "--log-level", "warning"]
        if worker_class == "gthread":
            # Kept-alive connections: a paced worker's next request reuses its socket.
            cmd += ["--threads", str(threads), "--keep-alive", "10"]
        cmd.append(app_spec)
        self.proc = subprocess.Popen(cmd, env={**os.environ, **env}, cwd=str(cwd), stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self._wait(health)

    def _wait(self, health: str, timeout_s: float = 60.0) -> None:
        import http.client

        deadline = time.time() + timeout_s
        while time.time() < deadline:
            if self.proc.poll() is not None:
                msg = f"gunicorn exited with {self.proc.returncode}; see {self.log.name}"
                raise RuntimeError(msg)
            try:
                c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=2)
                c.request("GET", health)
                if c.getresponse().status == 200:
                    c.close()
                    return
                c.close()
            except OSError:
                pass
            time.sleep(0.2)
        self.stop()
        msg = f"gunicorn did not answer {health} within {timeout_s:.0f} s; see {self.log.name}"
        raise RuntimeError(msg)

    def cpu_s(self) -> float:
        """Return the CPU seconds (user + system) used so far by this server's process group."""
        tick = os.sysconf("SC_CLK_TCK")
        total = 0
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            # Fields after the command: state ppid pgrp ... utime(12) stime(13) (0-based from state).
            if int(fields[2]) == self.proc.pid:
                total += int(fields[11]) + int(fields[12])
        return total / tick

    def stop(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.log.close()


# -- clients (run in child processes) -----------------------------------------------------------
def _percentiles(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    a = np.sort(np.asarray(xs)) * 1000.0
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 1),
            "p95_ms": round(float(np.percentile(a, 95)), 1), "p99_ms": round(float(np.percentile(a, 99)), 1),
            "max_ms": round(float(a[-1]), 1)}


def _loadavg() -> list[float] | None:
    """Return the 1, 5 and 15 minute load averages (other work on the machine shows here)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _anchor_clients(args) -> dict:
    base_url, names, t_start, t_end, warm_s = args
    from annotation_ui.simulated.client import SimWorker

    out = {"pairs": 0, "pairs_in_window": 0, "keys": [], "lat": [], "errors": 0}
    lock = threading.Lock()
    cpu0 = time.process_time()

    def loop(name: str):
        w = SimWorker(base_url, name, seed=0, fetch_media=False)
        n = 0
        while time.time() < t_end:
            try:
                r = w.request("GET", f"/task/{n}?worker={name}", label="page")
                key = f"{name}-{n}"
                r2 = w.request("POST", "/submit", form={"n": str(n), "worker": name, "key": key, "choice": "left"},
                               label="submit")
            except Exception:
                with lock:
                    out["errors"] += 1
                continue
            done = time.time()
            ok = r.status == 200 and r2.status == 303
            with lock:
                if ok:
                    out["pairs"] += 1
                    out["keys"].append(key)
                    out["lat"].append(r.seconds + r2.seconds)
                    if t_start + warm_s <= done <= t_end:
                        out["pairs_in_window"] += 1
                else:
                    out["errors"] += 1
            n += 1
        w.close()

    _start_and_join([threading.Thread(target=loop, args=(nm,)) for nm in names])
    out["client_cpu_s"] = time.process_time() - cpu0
    return out


class _WindowClosed(Exception):
    """Raised in a paced worker's pause that would end after the measuring window."""


def _crowd_pause(rng: random.Random, rush: bool, t_end: float, what: str) -> None:
    """A paced worker's pause before answering ``what``, as a person reads and decides."""
    lo, hi = (2.0, 5.0) if what == "rank" else (1.0, 3.0)
    pause = rng.uniform(lo, hi)
    if rush:  # the old ending: cut the pause short and finish the task at once
        time.sleep(min(pause, max(0.0, t_end - time.time())))
        return
    if time.time() + pause > t_end:
        # The window closes during this pause: the person leaves here. (Cutting the
        # pause short instead sent every worker's remaining requests at once.)
        time.sleep(max(0.0, t_end - time.time()))
        raise _WindowClosed
    time.sleep(pause)


def _tally(out: dict, lock: threading.Lock, res: str, in_window: bool = False, error: Exception | None = None) -> None:
    """Count one task's outcome: a failed request (the first few messages kept), a stored answer or a lost lease."""
    with lock:
        if error is not None:
            out["errors"] += 1
            if len(out["error_msgs"]) < 5:
                out["error_msgs"].append(str(error))
        elif res == "stored":
            out["pairs"] += 1
            if in_window:
                out["pairs_in_window"] += 1
        elif res == "lost":
            out["lost"] += 1


def _start_and_join(threads: list[threading.Thread]) -> None:
    """Start every thread, then wait for all of them."""
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def _app_clients(args) -> dict:
    """Closed-loop (saturation) or paced (crowd) simulated workers; returns counts and latencies."""
    base_url, idents, t_start, t_end, warm_s, mode, graph_dir, seed, rush = args
    from annotation_ui.simulated.client import CrowdHTTPError, SimWorker

    out = {"pairs": 0, "pairs_in_window": 0, "stored": {"rank": [], "describe": []}, "lat": {}, "errors": 0,
           "error_msgs": [], "replays": 0, "replay_bad": 0, "lost": 0}
    lock = threading.Lock()
    cpu0 = time.process_time()

    def loop(ident):
        worker_id, ticket, kind = ident
        lat: dict[str, list[float]] = {}
        rng = random.Random(f"{seed}:{worker_id}")

        def record(label, seconds, status):
            lat.setdefault(label, []).append(seconds)

        think = functools.partial(_crowd_pause, rng, rush, t_end) if mode == "crowd" else None
        w = SimWorker(base_url, worker_id, seed=seed, graph_dir=graph_dir, record=record, think=think,
                      fetch_media=(mode == "crowd"), cache_media=True)
        w.ticket = ticket
        n = 0
        if mode == "crowd":
            # Start spread over a few seconds, as people do.
            time.sleep(rng.uniform(0, 3))
        while time.time() < t_end:
            try:
                res = w.take_task(kind, double_submit=(mode == "saturation" and n % 25 == 24))
            except _WindowClosed:
                break  # mid-task: nothing was acknowledged, so nothing is counted
            except CrowdHTTPError as e:
                _tally(out, lock, "error", error=e)
                time.sleep(0.05)
                continue
            done = time.time()
            if res == "none":
                break
            _tally(out, lock, res, in_window=t_start + warm_s <= done <= t_end)
            n += 1
        with lock:
            for k, v in w.stored.items():
                out["stored"][k].extend(v)
            out["replays"] += w.replays
            out["replay_bad"] += w.replay_bad
            for k, v in lat.items():
                out["lat"].setdefault(k, []).extend(v)
        w.close()

    threads = [threading.Thread(target=loop, args=(i,)) for i in idents]
    done = threading.Event()
    # The lag is reported for the crowd-like load only; in a saturation slice its 100
    # wake-ups a second would be client work that the anchor's slices do not have.
    probe = threading.Thread(target=_lag_probe, args=(done, out), daemon=True) if mode == "crowd" else None
    if probe is not None:
        probe.start()
    _start_and_join(threads)
    done.set()
    if probe is not None:
        probe.join()
    out["client_cpu_s"] = time.process_time() - cpu0
    return out


def _lag_probe(done: threading.Event, out: dict, period_s: float = 0.01) -> None:
    """Record how late a 10 ms sleep wakes up in this client process.

    A client thread that waits for the GIL or a CPU reads its response late, and the
    latency it records grows by as much; this lag is that part, measured apart.
    """
    lags = []
    while not done.is_set():
        t0 = time.perf_counter()
        time.sleep(period_s)
        lags.append(max(0.0, time.perf_counter() - t0 - period_s))
    out["client_lag"] = lags


def _merge(results: list[dict]) -> dict:
    out = {"pairs": 0, "pairs_in_window": 0, "errors": 0, "client_cpu_s": 0.0, "stored": {"rank": [], "describe": []},
           "lat": {}, "keys": [], "replays": 0, "replay_bad": 0, "lost": 0, "error_msgs": [], "client_lag": []}
    for r in results:
        for k in ("pairs", "pairs_in_window", "errors", "replays", "replay_bad", "lost", "client_cpu_s"):
            out[k] += r.get(k, 0)
        out["keys"] += r.get("keys", [])
        out["error_msgs"] += r.get("error_msgs", [])
        lat = r.get("lat")
        if isinstance(lat, list):
            out["lat"].setdefault("pair", []).extend(lat)
        else:
            for k, v in (lat or {}).items():
                out["lat"].setdefault(k, []).extend(v)
        for k, v in (r.get("stored") or {}).items():
            out["stored"][k] += v
        out["client_lag"] += r.get("client_lag", [])
    return out


def _run_pool(fn, chunks: list, ctx) -> dict:
    with ctx.Pool(len(chunks)) as pool:
        return _merge(pool.map(fn, chunks))


def _split(items: list, n: int) -> list[list]:
    return [items[i::n] for i in range(n) if items[i::n]]


# -- the app side ----------------------------------------------------------------------------
def app_env(data_dir: Path, db_url: str, inst: Path) -> dict:
    return {"DATABASE_URL": db_url, "TALK2NAV_DATA": str(data_dir), "DATA_DIR": str(data_dir), "REGION": "bench",
            "SECRET_KEY": SECRET, "ANNOTATION_UI_INSTANCE": str(inst), "CROWD_PLATFORMS": "selfhosted"}


def prepare_db(data_dir: Path, db_url: str, inst: Path, *, workers_per_item: int) -> None:
    """Create the schema (Alembic), import the region and publish every item."""
    import sqlalchemy as sa

    if db_url.startswith("postgresql"):
        eng = sa.create_engine(db_url)
        with eng.begin() as c:
            c.execute(sa.text("DROP SCHEMA public CASCADE"))
            c.execute(sa.text("CREATE SCHEMA public"))
        eng.dispose()
    from annotation_ui import create_app
    from annotation_ui.cli import import_and_publish

    app = create_app({"DATABASE_URL": db_url, "DATA_DIR": str(data_dir), "REGION": "bench", "SECRET_KEY": SECRET,
                      "INSTANCE_PATH": str(inst), "CROWD_PLATFORMS": "selfhosted", "AUTO_MIGRATE": True})
    with app.app_context():
        out = import_and_publish("bench", publish=True, workers=workers_per_item)
    app.extensions["t2n_db"]["engine"].dispose()
    for line in out["lines"]:
        print("  " + line, flush=True)


def sign_in(base_url: str, n: int, *, prefix: str, graph_dir: Path, seed: int) -> list[tuple[str, str]]:
    """Arrive and qualify ``n`` simulated workers (not timed); return (worker id, ticket) pairs."""
    from concurrent.futures import ThreadPoolExecutor

    from annotation_ui.platforms.selfhosted import make_invite_token
    from annotation_ui.simulated.client import SimWorker

    def one(i):
        w = SimWorker(base_url, f"{prefix}{i:04d}", seed=seed, graph_dir=graph_dir, fetch_media=False)
        try:
            w.arrive(make_invite_token(w.worker_id, SECRET))
            if not w.qualify():
                msg = f"simulated worker {w.worker_id} failed the qualification"
                raise RuntimeError(msg)
            return w.worker_id, w.ticket
        finally:
            w.close()

    with ThreadPoolExecutor(8) as ex:
        return list(ex.map(one, range(n)))


def count_db(db_url: str) -> dict:
    import sqlalchemy as sa

    eng = sa.create_engine(db_url)
    with eng.connect() as c:
        per_kind = dict(c.execute(sa.text("SELECT kind, COUNT(*) FROM submissions GROUP BY kind")).all())
        dup = c.execute(sa.text("SELECT COUNT(*) FROM (SELECT assignment_id FROM submissions GROUP BY assignment_id "
                                "HAVING COUNT(*) > 1) d")).scalar()
        ids = {r[0] for r in c.execute(sa.text("SELECT assignment_id FROM submissions"))}
        submitted = c.execute(sa.text("SELECT COUNT(*) FROM assignments WHERE status = 'submitted' "
                                      "AND kind IN ('rank', 'describe')")).scalar()
    eng.dispose()
    return {"per_kind": per_kind, "duplicated": int(dup), "ids": ids, "assignments_submitted": int(submitted)}


def check_counts(before: dict, after: dict, acked: dict) -> dict:
    """Compare what the clients were told was stored with what the database holds."""
    new_ids = after["ids"] - before["ids"]
    acked_ids = set(acked["rank"]) | set(acked["describe"])
    n_acked = len(acked["rank"]) + len(acked["describe"])
    return {
        "acknowledged": n_acked,
        "acknowledged_unique": len(acked_ids),
        "in_database": len(new_ids),
        "lost": len(acked_ids - new_ids),
        "unacknowledged_extra": len(new_ids - acked_ids),
        "duplicated": after["duplicated"] + (n_acked - len(acked_ids)),
        "assignments_vs_submissions": after["assignments_submitted"] - sum(after["per_kind"].get(k, 0)
                                                                          for k in ("rank", "describe")),
    }


# -- phases -----------------------------------------------------------------------------------
def server_opts(args) -> dict:
    """The gunicorn settings of a run: the same for the app and the anchor."""
    return {"worker_class": args.worker_class, "threads": args.threads}


def saturation(args, ctx, data_dir: Path, db_url: str, tmp: Path, label: str) -> dict:
    """Closed-loop rate of the app beside the anchor's, in alternating slices (``--rounds``).

    Both servers stay up; each round runs the anchor, then the app, for
    ``saturation_s / rounds`` seconds each (the first ``warm_s`` of a slice not
    counted), so a change in the machine's other load falls on both alike.
    """
    inst = tmp / f"inst-{label}"
    prepare_db(data_dir, db_url, inst, workers_per_item=args.workers_per_item)
    graph_dir = data_dir / "bench" / "graph"
    res: dict = {"database": label, "rounds": []}
    n_clients = args.client_procs * args.client_threads
    anchor_db = tmp / f"anchor-{label}.db"
    from bench._anchor_app import init_db

    init_db(str(anchor_db))
    slice_s = args.saturation_s / args.rounds
    window = (slice_s - args.warm_s) * args.rounds
    app = Server("annotation_ui:create_app()", app_env(data_dir, db_url, inst), workers=args.gunicorn_workers,
                 health="/api/health", log_path=tmp / f"app-{label}.log", **server_opts(args))
    anchor = None
    try:
        idents = sign_in(app.base_url, n_clients, prefix="sim-sat-", graph_dir=graph_dir, seed=args.seed)
        before = count_db(db_url)
        anchor = Server("bench._anchor_app:app", {"ANCHOR_DB": str(anchor_db)}, workers=args.gunicorn_workers,
                        health="/health", log_path=tmp / f"anchor-{label}.log", **server_opts(args))
        a_runs, r_runs, anchor_cpu, app_cpu, pg_cpu = [], [], 0.0, 0.0, 0.0
        for k in range(args.rounds):
            t0 = time.time() + 1.0
            names = [f"anchor-r{k}-{i:03d}" for i in range(n_clients)]
            cpu0 = anchor.cpu_s()
            a_runs.append(_run_pool(_anchor_clients, [(anchor.base_url, ch, t0, t0 + slice_s, args.warm_s)
                                                      for ch in _split(names, args.client_procs)], ctx))
            anchor_cpu += anchor.cpu_s() - cpu0
            t0 = time.time() + 1.0
            chunks = [(app.base_url, [(w, t, "rank") for w, t in ch], t0, t0 + slice_s, args.warm_s,
                       "saturation", str(graph_dir), args.seed, False) for ch in _split(idents, args.client_procs)]
            cpu0, pg0 = app.cpu_s(), postgres_cpu_s()
            r_runs.append(_run_pool(_app_clients, chunks, ctx))
            app_cpu, pg_cpu = app_cpu + app.cpu_s() - cpu0, pg_cpu + postgres_cpu_s() - pg0
            counted = slice_s - args.warm_s
            a_rate, r_rate = a_runs[-1]["pairs_in_window"] / counted, r_runs[-1]["pairs_in_window"] / counted
            res["rounds"].append({"anchor_pairs_per_s": round(a_rate, 1), "app_pairs_per_s": round(r_rate, 1),
                                  "ratio": round(r_rate / a_rate, 3) if a_rate else None, "load_average": _loadavg()})
        a, r = _merge(a_runs), _merge(r_runs)
        after = count_db(db_url)
    finally:
        if anchor is not None:
            anchor.stop()
        app.stop()
    import sqlite3

    conn = sqlite3.connect(anchor_db)
    anchor_rows = conn.execute("SELECT COUNT(*) FROM submissions").fetchone()[0]
    conn.close()
    res["anchor"] = {"pairs_per_s": round(a["pairs_in_window"] / window, 1), "pairs": a["pairs"],
                     "errors": a["errors"], "rows": anchor_rows, "lost": a["pairs"] - anchor_rows,
                     "server_cpu_ms_per_pair": round(1000 * anchor_cpu / max(1, a["pairs"]), 2),
                     "client_cpu_ms_per_pair": round(1000 * a["client_cpu_s"] / max(1, a["pairs"]), 2),
                     "latency": _percentiles(a["lat"].get("pair", []))}
    print(f"  anchor: {res['anchor']['pairs_per_s']:,} pairs/s ({a['pairs']:,} pairs, rows {anchor_rows:,}, "
          f"errors {a['errors']})", flush=True)
    rate = r["pairs_in_window"] / window
    res["app"] = {"pairs_per_s": round(rate, 1), "pairs": r["pairs"], "errors": r["errors"],
                  "error_msgs": r["error_msgs"][:3], "replays": r["replays"], "replay_bad": r["replay_bad"],
                  "lost_leases": r["lost"], "latency": {k: _percentiles(v) for k, v in sorted(r["lat"].items())},
                  "server_cpu_ms_per_pair": round(1000 * app_cpu / max(1, r["pairs"]), 2),
                  # All local postgres processes (other databases on the cluster included).
                  "postgres_cpu_ms_per_pair": (round(1000 * pg_cpu / max(1, r["pairs"]), 2)
                                               if db_url.startswith("postgresql") else None),
                  "client_cpu_ms_per_pair": round(1000 * r["client_cpu_s"] / max(1, r["pairs"]), 2),
                  "db": check_counts(before, after, r["stored"])}
    res["ratio_to_anchor"] = round(rate / res["anchor"]["pairs_per_s"], 3) if res["anchor"]["pairs_per_s"] else None
    res["load_average"] = _loadavg()
    per_round = ", ".join(f"{x['ratio']:.0%}" for x in res["rounds"] if x["ratio"] is not None)
    print(f"  app:    {res['app']['pairs_per_s']:,} pairs/s ({r['pairs']:,} pairs, errors {r['errors']}, "
          f"app CPU {res['app']['server_cpu_ms_per_pair']} ms/pair, postgres CPU "
          f"{res['app']['postgres_cpu_ms_per_pair']} ms/pair, "
          f"{res['ratio_to_anchor']:.0%} of the anchor; by round {per_round}); db {res['app']['db']}", flush=True)
    return res


def crowd(args, ctx, data_dir: Path, db_url: str, tmp: Path, label: str) -> dict:
    inst = tmp / f"inst-crowd-{label}"
    prepare_db(data_dir, db_url, inst, workers_per_item=args.workers_per_item)
    graph_dir = data_dir / "bench" / "graph"
    app = Server("annotation_ui:create_app()", app_env(data_dir, db_url, inst), workers=args.gunicorn_workers,
                 health="/api/health", log_path=tmp / f"app-crowd-{label}.log", **server_opts(args))
    try:
        idents = sign_in(app.base_url, args.crowd_workers, prefix="sim-crowd-", graph_dir=graph_dir, seed=args.seed)
        n_rank = int(round(args.crowd_workers * args.rank_share))
        kinds = ["rank"] * n_rank + ["describe"] * (args.crowd_workers - n_rank)
        random.Random(args.seed).shuffle(kinds)
        before = count_db(db_url)
        t0 = time.time() + 1.0
        allid = [(w, t, k) for (w, t), k in zip(idents, kinds)]
        chunks = [(app.base_url, ch, t0, t0 + args.crowd_s, 0.0, "crowd", str(graph_dir), args.seed,
                   args.rush_at_end) for ch in _split(allid, args.crowd_procs)]
        cpu0, w0 = app.cpu_s(), time.time()
        r = _run_pool(_app_clients, chunks, ctx)
        server_cores = (app.cpu_s() - cpu0) / max(1e-9, time.time() - w0)
        after = count_db(db_url)
        all_lat = [x for v in r["lat"].values() for x in v]
        pages = [x for k, v in r["lat"].items() if k != "media" for x in v]
        res = {"database": label, "workers": args.crowd_workers, "rankers": n_rank, "duration_s": args.crowd_s,
               "requests": len(all_lat), "requests_per_s": round(len(all_lat) / args.crowd_s, 1),
               "stored_rank": len(r["stored"]["rank"]), "stored_describe": len(r["stored"]["describe"]),
               "errors": r["errors"], "error_msgs": r["error_msgs"][:3], "lost_leases": r["lost"],
               "server_cores_busy": round(server_cores, 2),
               "client_cores_busy": round(r["client_cpu_s"] / max(1e-9, time.time() - w0), 2),
               # How late the client processes themselves ran (GIL, CPU): part of every latency above.
               "client_lag": _percentiles(r["client_lag"]), "load_average": _loadavg(),
               "latency_all": _percentiles(all_lat), "latency_pages_and_posts": _percentiles(pages),
               "latency": {k: _percentiles(v) for k, v in sorted(r["lat"].items())},
               "db": check_counts(before, after, r["stored"])}
        print(f"  crowd: {res['requests']:,} requests ({res['requests_per_s']}/s), p95 "
              f"{res['latency_all'].get('p95_ms')} ms (pages and posts {res['latency_pages_and_posts'].get('p95_ms')} "
              f"ms; client lag p95 {res['client_lag'].get('p95_ms')} ms); stored {res['stored_rank']:,} rank + "
              f"{res['stored_describe']:,} routes; errors {r['errors']}; db {res['db']}", flush=True)
    finally:
        app.stop()
    return res


def pg_available(url: str) -> str | None:
    import sqlalchemy as sa

    try:
        eng = sa.create_engine(url)
        with eng.connect() as c:
            c.execute(sa.text("SELECT 1"))
        eng.dispose()
    except Exception as e:  # report why, then skip
        return f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
    return None


def markdown(results: dict) -> str:
    lines = ["| database | anchor pairs/s | app pairs/s | app / anchor (by round) | anchor server CPU ms/pair "
             "| app server CPU ms/pair | client CPU ms/pair (anchor, app) | app request p95 ms | lost | duplicated "
             "| double-click replays (wrong answers) | load average |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for s in results.get("saturation", []):
        lat = s["app"]["latency"]
        p95 = max((v.get("p95_ms", 0) for k, v in lat.items() if k in ("rank_page", "rank_submit", "next")), default=0)
        rounds = ", ".join(f"{r['ratio']:.0%}" for r in s.get("rounds", []) if r.get("ratio") is not None)
        lines.append(f"| {s['database']} | {s['anchor']['pairs_per_s']:,} | {s['app']['pairs_per_s']:,} | "
                     f"{s['ratio_to_anchor']:.0%} ({rounds}) | {s['anchor']['server_cpu_ms_per_pair']} | "
                     f"{s['app']['server_cpu_ms_per_pair']} | {s['anchor']['client_cpu_ms_per_pair']}, "
                     f"{s['app']['client_cpu_ms_per_pair']} | {p95} | {s['app']['db']['lost']} | "
                     f"{s['app']['db']['duplicated']} | {s['app']['replay_bad']} of {s['app']['replays']} | "
                     f"{s.get('load_average')} |")
    lines += ["", "| database | workers | requests/s | p50 ms | p95 ms | p99 ms | pages+posts p95 ms | rank stored "
              "| routes stored | lost | duplicated | errors | server cores busy | client cores busy "
              "| client lag p95 ms | load average |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for c in results.get("crowd", []):
        la = c["latency_all"]
        lines.append(f"| {c['database']} | {c['workers']} | {c['requests_per_s']} | {la.get('p50_ms')} | "
                     f"{la.get('p95_ms')} | {la.get('p99_ms')} | {c['latency_pages_and_posts'].get('p95_ms')} | "
                     f"{c['stored_rank']:,} | {c['stored_describe']:,} | {c['db']['lost']} | {c['db']['duplicated']} | "
                     f"{c['errors']} | {c.get('server_cores_busy', '')} | {c.get('client_cores_busy', '')} | "
                     f"{(c.get('client_lag') or {}).get('p95_ms')} | {c.get('load_average')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db", choices=["sqlite", "postgres", "both"], default="sqlite")
    p.add_argument("--pg-url", default=os.environ.get("BENCH_PG_URL", DEFAULT_PG_URL))
    p.add_argument("--pg-commit", choices=["sync", "async", "both"], default="both",
                   help="PostgreSQL synchronous_commit on (sync: fsync per commit) or off (async: the same "
                        "durability as SQLite's WAL with synchronous=NORMAL, no corruption, the last commits "
                        "may be lost on an OS crash); 'both' runs each")
    p.add_argument("--phase", choices=["saturation", "crowd", "both"], default="both")
    p.add_argument("--gunicorn-workers", type=int, default=4)
    p.add_argument("--worker-class", choices=["sync", "gthread"], default="sync",
                   help="gunicorn worker class, for the app and the anchor alike (gthread keeps connections alive)")
    p.add_argument("--threads", type=int, default=2, help="threads per gunicorn worker (gthread)")
    p.add_argument("--saturation-s", type=float, default=20.0)
    p.add_argument("--warm-s", type=float, default=2.0, help="first seconds of each saturation slice not counted")
    p.add_argument("--rounds", type=int, default=2,
                   help="saturation alternates anchor and app this many times (saturation-s is split among them)")
    p.add_argument("--client-procs", type=int, default=2)
    p.add_argument("--client-threads", type=int, default=8)
    p.add_argument("--crowd-s", type=float, default=60.0)
    p.add_argument("--crowd-workers", type=int, default=200)
    p.add_argument("--crowd-procs", type=int, default=4)
    p.add_argument("--rush-at-end", action="store_true",
                   help="the crowd's old ending: when the window closes, each worker finishes its task without "
                        "pauses (every worker's remaining requests land in the last second)")
    p.add_argument("--rank-share", type=float, default=0.5, help="share of crowd workers who rank (the rest describe)")
    p.add_argument("--workers-per-item", type=int, default=3)
    p.add_argument("--pairs", type=int, default=20_000)
    p.add_argument("--routes", type=int, default=240)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="write the full results here")
    p.add_argument("--keep", action="store_true", help="keep the temporary folder (logs, databases)")
    args = p.parse_args(argv)

    ctx = mp.get_context("fork")  # children start at once (spawn re-imports for seconds)
    tmp = Path(tempfile.mkdtemp(prefix="t2n-load-"))
    data_dir = tmp / "data"
    t = time.time()
    make_region(data_dir, n_pairs=args.pairs, n_routes=args.routes, seed=args.seed)
    print(f"Generated region in {time.time() - t:.1f} s under {tmp}", flush=True)
    dbs = []
    if args.db in ("sqlite", "both"):
        dbs.append(("sqlite", None))
    if args.db in ("postgres", "both"):
        why = pg_available(args.pg_url)
        if why:
            print(f"PostgreSQL at {args.pg_url.split('@')[-1]} is not reachable ({why}); skipping it.", flush=True)
        else:
            sep = "&" if "?" in args.pg_url else "?"
            if args.pg_commit in ("sync", "both"):
                dbs.append(("postgres", args.pg_url))
            if args.pg_commit in ("async", "both"):
                dbs.append(("postgres-async-commit", f"{args.pg_url}{sep}options=-c%20synchronous_commit%3Doff"))
    results: dict = {"machine": {"cpus": os.cpu_count(), "platform": sys.platform}, "args": vars(args),
                     "saturation": [], "crowd": []}
    try:
        for label, url in dbs:
            if args.phase in ("saturation", "both"):
                db_url = url or f"sqlite:///{tmp / 'sat.db'}"
                print(f"Saturation on {label} ({args.client_procs * args.client_threads} closed-loop clients, "
                      f"{args.gunicorn_workers} gunicorn workers, {args.saturation_s:.0f} s)", flush=True)
                results["saturation"].append(saturation(args, ctx, data_dir, db_url, tmp, label))
            if args.phase in ("crowd", "both"):
                db_url = url or f"sqlite:///{tmp / 'crowd.db'}"
                print(f"Crowd-like load on {label} ({args.crowd_workers} workers, {args.crowd_s:.0f} s)", flush=True)
                results["crowd"].append(crowd(args, ctx, data_dir, db_url, tmp, label))
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    print()
    print(markdown(results))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=str) + "\n")
    bad = [s for s in results["saturation"] if s["app"]["db"]["lost"] or s["app"]["db"]["duplicated"]]
    bad += [c for c in results["crowd"] if c["db"]["lost"] or c["db"]["duplicated"]]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
