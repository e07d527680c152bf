"""The simulated crowd's runs: over HTTP against an app, through an in-process app, or straight to a file.

- ``run_simulated_crowd(base_url, n_workers=..., seed=...)`` acts as simulated
  workers against a running app: each arrives on the app's ``simulated``
  platform (a token signed with the app's ``SECRET_KEY``; the app must run with
  ``SIMULATED_CROWD = True``), qualifies, ranks pairs, describes routes and finishes.
- ``run_simulated_followers(...)`` lets simulated followers walk the follow tasks
  (``follower.SimFollower``), handed the ground truth by ``app_oracle(app)``.
- ``crowd_pass_through_app(...)`` (``--through-app``, what ``make demo`` runs)
  starts the app in-process on a free local port with the simulated crowd on,
  lets the describers write every route and the followers walk them, then exports.
- ``simulated_records(...)`` writes ``descriptions.jsonl`` records directly in the
  docs/ARTIFACTS.md format (review ``pending``), for when no app is running.

Every record the simulated crowd leaves says ``source = simulated`` and
``platform = simulated``: the app stores its workers as simulated because they
arrive on the simulated platform, whatever their ids (``sim-001``, ...) say.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import logging
import os
import random
import shutil
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import sqlalchemy as sa

from core.errors import ConfigError
from core.io import read_jsonl, write_jsonl
from pipeline.artifacts import RegionPaths
from pipeline.config import DATA_DIR, dataclass_from_section, load_region

from .. import create_app, importer
from .. import export as export_mod
from ..cli import import_and_publish, make_follow_items, reward_for
from ..models import Assignment, Item
from ..platforms.simulated import NAME as SIMULATED_PLATFORM
from ..platforms.simulated import make_simulated_token
from .client import CrowdHTTPError, SimWorker
from .describer import describe_route
from .follower import SimFollower
from .serving import local_server, server_processes
from .wording import worker_seed

log = logging.getLogger(__name__)

SOURCE = "simulated"
PLATFORM = SIMULATED_PLATFORM


def read_app_secret(data_dir: str | Path | None = None) -> str:
    """Return the app's SECRET_KEY (environment, else the default instance's ``secret_key`` file)."""
    key = os.environ.get("SECRET_KEY")
    if key:
        return key
    inst = Path(os.environ.get("ANNOTATION_UI_INSTANCE") or Path(data_dir or DATA_DIR) / "annotation_ui")
    path = inst / "secret_key"
    if path.exists():
        return path.read_text().strip()
    msg = f"No SECRET_KEY in the environment and no {str(path)!r}; start the app once or set SECRET_KEY."
    raise FileNotFoundError(msg)


# -- the simulated crowd over HTTP ----------------------------------------------------------
@dataclass
class Crowd:
    """A pool of simulated workers acting on one app over HTTP: what every crowd pass shares.

    ``secret`` is the app's SECRET_KEY (default: ``read_app_secret()``); it signs
    each worker's token for the app's ``simulated`` platform. Worker ids are
    ``<prefix>001``, ``<prefix>002``, ... (names only: the platform, not the id,
    makes them simulated). ``parallel`` workers run at once; ``finish`` presses
    "I am done" at the end.
    """

    base_url: str
    n_workers: int
    seed: int
    secret: str | None = None
    graph_dir: str | Path | None = None
    prefix: str = "sim-"
    fetch_media: bool = True
    think: Callable[[str], None] | None = None
    parallel: int = 1
    finish: bool = True
    route_media: bool = True
    in_turns: bool = False

    def worker_id(self, i: int) -> str:
        return f"{self.prefix}{i + 1:03d}"

    def run(self, one: Callable[[SimWorker], None], make: Callable[[int], SimWorker], summary: dict) -> dict:
        """Arrive and qualify each worker ``make(i)`` makes, then ``one(worker)``; collect errors into ``summary``.

        ``in_turns``: the workers arrive and qualify one by one, then every qualified
        one works at once, but they lease tasks in turn (:class:`Turns`), so which
        worker gets which task, and so every text and walk, is the same run after run.
        """
        secret = self.secret or read_app_secret()
        lock = threading.Lock()

        summary.setdefault("not_qualified", {})

        def failed(w: SimWorker, e: Exception) -> None:
            with lock:
                if isinstance(e, CrowdHTTPError):
                    summary["errors"].append(str(e))
                else:  # the worker's own answer failed: say so, go on
                    summary["errors"].append(f"Simulated worker {w.worker_id}: {type(e).__name__}: {e}")

        def start(i: int) -> SimWorker | None:
            w = make(i)
            w.route_media = self.route_media
            try:
                w.arrive(make_simulated_token(w.worker_id, secret), platform=SIMULATED_PLATFORM)
                if not w.qualify():
                    with lock:
                        summary["not_qualified"][w.worker_id] = list(w.qual_reasons)
                    w.close()
                    return None
            except (CrowdHTTPError, ValueError, KeyError, TypeError, OSError) as e:
                failed(w, e)
                w.close()
                return None
            with lock:
                summary["qualified"] += 1
            return w

        def work(w: SimWorker) -> None:
            try:
                one(w)
                if self.finish:
                    w.finish()
            except (CrowdHTTPError, ValueError, KeyError, TypeError, OSError) as e:
                failed(w, e)
            finally:
                w.close()

        def each(i: int) -> None:
            w = start(i)
            if w is not None:
                work(w)

        if self.in_turns:
            self._run_in_turns([w for w in map(start, range(self.n_workers)) if w is not None], work)
        elif self.parallel <= 1:
            for i in range(self.n_workers):
                each(i)
        else:
            with ThreadPoolExecutor(max_workers=self.parallel) as ex:
                list(ex.map(each, range(self.n_workers)))
        return summary

    @staticmethod
    def _run_in_turns(ready: list[SimWorker], work: Callable[[SimWorker], None]) -> None:
        """Run ``work`` on every worker of ``ready`` at once, leasing in turn (in the order of ``ready``)."""
        turns = Turns([w.worker_id for w in ready])

        def in_turn(w: SimWorker) -> None:
            w.turn = lambda: turns.turn(w.worker_id)
            try:
                work(w)
            finally:
                turns.leave(w.worker_id)

        if ready:
            with ThreadPoolExecutor(max_workers=len(ready)) as ex:
                list(ex.map(in_turn, ready))


class Turns:
    """Workers that run at once but take turns, round and round in a fixed order, at the requests that lease tasks.

    ``with turns.turn(worker_id):`` waits for that worker's turn, and passes it on
    after; ``leave(worker_id)`` takes a worker out of the round (it has no more work).
    A worker whose turn comes while it is busy keeps the others waiting, so every
    lease is taken in the same order whatever the threads' timing.
    """

    def __init__(self, order: Sequence[str]):
        self._order = list(order)
        self._pos = 0
        self._cv = threading.Condition()

    @contextlib.contextmanager
    def turn(self, worker_id: str):
        with self._cv:
            self._cv.wait_for(lambda: self._order[self._pos] == worker_id)
        try:
            yield
        finally:
            with self._cv:
                self._pos = (self._pos + 1) % len(self._order)
                self._cv.notify_all()

    def leave(self, worker_id: str) -> None:
        with self._cv:
            k = self._order.index(worker_id)
            del self._order[k]
            if k < self._pos:
                self._pos -= 1
            if self._pos >= len(self._order):
                self._pos = 0
            self._cv.notify_all()


def run_simulated_crowd(base_url: str, *, n_workers: int, seed: int, kinds: Sequence[str] = ("rank", "describe"),
                        max_tasks: Mapping[str, int] | None = None, **crowd) -> dict:
    """Act as ``n_workers`` simulated workers over HTTP: arrive, qualify, do tasks, finish.

    The other keywords are :class:`Crowd`'s (``secret``, ``graph_dir``, ``prefix``,
    ``fetch_media``, ``think``, ``parallel``, ``finish``). The workers arrive on the
    app's ``simulated`` platform, so the app stores them ``source = simulated``.
    ``max_tasks`` caps tasks per worker and kind (default: until the app has none left).
    Returns counts: workers, qualified, stored per kind, lost, errors (every message), and
    not_qualified (each worker who did not qualify, with the reasons the app gave).
    """
    pool = Crowd(base_url, n_workers, seed, **crowd)
    caps = {k: (max_tasks or {}).get(k, 10**6) for k in kinds}
    summary = {"workers": n_workers, "qualified": 0, "stored": {k: 0 for k in kinds}, "lost": 0, "errors": []}
    lock = threading.Lock()

    def make(i: int) -> SimWorker:
        return SimWorker(base_url, pool.worker_id(i), seed=seed, graph_dir=pool.graph_dir,
                         fetch_media=pool.fetch_media, think=pool.think)

    def one(w: SimWorker) -> None:
        for kind in kinds:
            for _ in range(caps[kind]):
                res = w.take_task(kind)
                if res == "none":
                    break
                with lock:
                    if res == "stored":
                        summary["stored"][kind] += 1
                    else:
                        summary["lost"] += 1

    pool.run(one, make, summary)
    log.info("Simulated crowd: %s of %s workers qualified; stored %s", f"{summary['qualified']:,}",
             f"{n_workers:,}", ", ".join(f"{v:,} {k}" for k, v in summary["stored"].items()))
    return summary


def run_simulated_followers(base_url: str, *, n_workers: int, seed: int, graph_dir: str | Path, oracle,
                            p_wrong: float = 0.12, p_lost: float = 0.2, p_early: float = 0.1, **crowd) -> dict:
    """Act as ``n_workers`` simulated followers: arrive, qualify if asked, walk follow tasks until none are left.

    ``oracle`` and the ``p_*`` noise are :class:`~.follower.SimFollower`'s; the other
    keywords are :class:`Crowd`'s. Returns counts: workers, qualified, stored, lost,
    wrong turns, errors (every message), not_qualified (worker: reasons).
    """
    pool = Crowd(base_url, n_workers, seed, graph_dir=graph_dir, **crowd)
    summary = {"workers": n_workers, "qualified": 0, "stored": 0, "lost": 0, "wrong_turns": 0, "errors": []}
    lock = threading.Lock()

    def make(i: int) -> SimFollower:
        return SimFollower(base_url, pool.worker_id(i), seed=seed, graph_dir=graph_dir, oracle=oracle,
                           fetch_media=pool.fetch_media, think=pool.think, p_wrong=p_wrong, p_lost=p_lost,
                           p_early=p_early)

    def one(w: SimFollower) -> None:
        while True:
            res = w.follow_task()
            if res == "none":
                break
            with lock:
                summary["stored" if res == "stored" else "lost"] += 1
        with lock:
            summary["wrong_turns"] += sum(x["wrong_turns"] for x in w.walks)

    pool.run(one, make, summary)
    log.info("Simulated followers: %s of %s workers qualified; walked %s instructions (%s wrong turns taken)",
             f"{summary['qualified']:,}", f"{n_workers:,}", f"{summary['stored']:,}", f"{summary['wrong_turns']:,}")
    return summary


def app_oracle(app):
    """Return ``oracle(assignment_id) -> (gold nodes, start heading)``, read from the app's database.

    That is the harness's view: the follow page never shows the route.
    """
    def oracle(aid: str):
        s = app.extensions["t2n_db"]["sessionmaker"]()
        try:
            a = s.get(Assignment, aid)
            p = a.item.payload
            return [int(x) for x in p["gold"]], float(p["start_heading"])
        finally:
            s.close()

    return oracle


# -- the direct writer (no app) ---------------------------------------------------------------
def _route_workers(seed: int, route_id: str, k: int, n_workers: int) -> list[str]:
    """``k`` distinct workers of the pool of ``n_workers`` for one route (as the app never gives one a route twice)."""
    pool = [f"sim-{i + 1:03d}" for i in range(n_workers)]
    random.Random(f"workers:{seed}:{route_id}").shuffle(pool)
    return [pool[i % n_workers] for i in range(k)]


def simulated_records(routes: Sequence[Mapping], landmarks: Sequence[Mapping], graph_dir: str | Path, *,
                      seed: int, workers_per_route: int = 3, n_workers: int = 10,
                      now: dt.datetime | None = None) -> list[dict]:
    """Return descriptions.jsonl records (docs/ARTIFACTS.md), all marked simulated, review pending."""
    by_id = {r["route_id"]: r for r in routes}
    now = now or dt.datetime.now(dt.timezone.utc).replace(microsecond=0)
    out = []
    for rec in landmarks:
        route = by_id.get(rec["route_id"])
        if route is None:
            continue
        for k, worker in enumerate(_route_workers(seed, rec["route_id"], workers_per_route, n_workers)):
            text = describe_route(route, rec, graph_dir, seed=worker_seed(seed, worker))
            rng = random.Random(f"times:{seed}:{rec['route_id']}:{k}")
            time_s = round(rng.uniform(120, 260), 1)
            submitted = now - dt.timedelta(seconds=len(out) * 7)
            started = submitted - dt.timedelta(seconds=time_s)
            n_chars = sum(len(t) for t in text["landmarks"] + text["directions"])
            aid = f"sim-{rec['route_id']}-{k}"
            out.append({
                "description_id": f"desc-{aid}",
                "assignment_id": aid,
                "route_id": rec["route_id"],
                "worker_id": worker,
                "platform": PLATFORM,
                "source": SOURCE,
                "landmarks": text["landmarks"],
                "directions": text["directions"],
                "started_at": started.isoformat(),
                "submitted_at": submitted.isoformat(),
                "time_s": time_s,
                "keystrokes": n_chars + rng.randint(0, n_chars // 10),
                "paste_events": 0,
                "review": "pending",
                "feedback": None,
            })
    return out



# -- the command line's runs ----------------------------------------------------------------
@dataclass(frozen=True)
class CrowdPassConfig:
    """The region TOML's ``[crowd]`` section: how the simulated crowd pass (``--through-app``) samples its walks."""

    #: The share of the routes whose descriptions are followed (a fixed sample: ``importer.in_follow_share``).
    #: 1 follows every route (the demo); the paper measured its Human row on a sample.
    follow_share: float = 1.0


def crowd_config(region: str, data_dir: str | Path = DATA_DIR) -> CrowdPassConfig:
    """Read the ``[crowd]`` section of ``<data_dir>/regions/<region>.toml`` (the defaults when there is none)."""
    path = Path(data_dir) / "regions" / f"{region}.toml"
    if not path.exists():
        return CrowdPassConfig()
    cfg = load_region(path)
    where = f"{cfg._where()} [crowd]"
    out = dataclass_from_section(CrowdPassConfig, cfg.section("crowd"), where=where)
    check_follow_share(out.follow_share, where=f"{where} follow_share")
    return out


def check_follow_share(share: float, *, where: str) -> None:
    """Raise ``ConfigError`` naming ``where`` unless ``share`` is more than 0 and at most 1."""
    if not 0.0 < float(share) <= 1.0:
        msg = f"{where} must be more than 0 and at most 1 (the share of routes followed), got {share!r}."
        raise ConfigError(msg)


def run(args: argparse.Namespace) -> int:
    """Run what ``python -m annotation_ui.simulated`` asked for (``__main__.add_arguments``); return the exit code."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    root = Path(args.data_dir) if args.data_dir else DATA_DIR
    region = RegionPaths.of(args.region, root)
    out = Path(args.out) if args.out else region.crowd_dir
    if args.through_app:
        try:
            share = args.follow_share if args.follow_share is not None else crowd_config(args.region, root).follow_share
            check_follow_share(share, where="--follow-share" if args.follow_share is not None else "[crowd]")
            return crowd_pass_through_app(args.region, out, n_workers=args.n_workers, seed=args.seed,
                                          followers=args.followers, follows_per_route=args.follows_per_route or None,
                                          follow_share=share, processes=args.server_processes)
        except (ValueError, FileNotFoundError, CrowdHTTPError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if args.base_url:
        caps = {k: v for k, v in (("rank", args.max_rank), ("describe", args.max_describe)) if v is not None}
        has_graph = region.nodes.exists()
        try:
            summary = run_simulated_crowd(args.base_url, n_workers=args.n_workers, seed=args.seed,
                                          secret=read_app_secret(root),
                                          graph_dir=region.graph_dir if has_graph else None, max_tasks=caps)
        except (ValueError, FileNotFoundError, CrowdHTTPError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(summary, indent=2))
        _print_problems(summary["not_qualified"], summary["errors"])
        return 0 if not summary["errors"] and sum(summary["stored"].values()) else 1
    try:
        routes = read_jsonl(region.routes)
        landmarks = read_jsonl(region.landmarks)
        records = simulated_records(routes, landmarks, region.graph_dir, seed=args.seed,
                                    workers_per_route=args.workers_per_route, n_workers=args.n_workers)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n = write_jsonl(out / "descriptions.jsonl", records)
    log.info("Wrote %s simulated descriptions of %s routes to %s", f"{n:,}", f"{len(landmarks):,}",
             out / "descriptions.jsonl")
    return 0


def crowd_pass_through_app(region: str, out: Path, *, n_workers: int, seed: int, followers: int = 1,  # noqa: PLR0913  (keyword-only; one per flag of --through-app)
                           follows_per_route: int | None = 1, follow_share: float = 1.0,
                           processes: int | None = None) -> int:
    """Run the labelled simulated crowd through a real app on a local socket, then export; return the exit code.

    The app uses the region's own database (``data/<region>/crowd/annotations.db``
    unless DATABASE_URL says otherwise), so `make serve` afterwards shows these
    submissions to the requester; this run alone switches the simulated crowd's
    platform on (``SIMULATED_CROWD``). First the describers write every route,
    each taking about its share (a crowd spreads over its workers; the rest is
    mopped up after); then, with ``followers`` > 0, follow items are made from
    the stored descriptions (the first ``follows_per_route`` of each route; None:
    all; of a fixed sample of about ``follow_share`` of the routes, the paper's
    Human row being a sample) and the simulated followers walk them (never a
    route they described; no images fetched, to stay quick). ``processes``
    server processes serve the pass (:mod:`.serving`; None: one per core on
    PostgreSQL, one on SQLite). ``descriptions.jsonl``, ``follows.jsonl`` and
    ``follows_summary.json`` are copied to ``out``: the ranking judgements of the
    demo come from ``simulate-rank``.

    Every error and every failed qualification is printed (one line each, to
    stderr) and counted in the summary line. The exit code is 1 when the app ends
    with nothing to export: no description stored (in this pass or an earlier one
    on the same database), or no walk when followers were asked for. A rerun whose
    describe tasks were all done exports what the app holds.
    """
    os.environ.setdefault("REGION", region)
    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request is noise here
    logging.getLogger("alembic").setLevel(logging.WARNING)  # its plugin and context lines too
    app = create_app({"SIMULATED_CROWD": True})
    _import_once(app, region)
    _lazy_commits(app)
    follow = {"stored": 0, "wrong_turns": 0, "errors": [], "not_qualified": {}}
    with local_server(app, processes=server_processes(app, processes)) as base:
        paths = RegionPaths.of(region, app.config["DATA_DIR"])
        graph, has_graph = paths.graph_dir, paths.nodes.exists()
        crowd = {"n_workers": n_workers, "seed": seed, "secret": app.config["SECRET_KEY"],
                 "graph_dir": graph if has_graph else None, "kinds": ("describe",), "in_turns": True,
                 "route_media": False}
        share = -(-_open_slots(app, "describe") // max(1, n_workers))
        summary = run_simulated_crowd(base, max_tasks={"describe": share + 1}, **crowd)
        if summary["qualified"] and _open_slots(app, "describe"):
            rest = run_simulated_crowd(base, **crowd)
            summary["stored"]["describe"] += rest["stored"]["describe"]
            summary["errors"] += rest["errors"]
        if followers > 0 and has_graph and summary["stored"]["describe"]:
            _publish_follows(app, region, followers=followers, per_route=follows_per_route, share=follow_share)
            follow = run_simulated_followers(base, n_workers=n_workers, seed=seed, graph_dir=graph,
                                             oracle=app_oracle(app), secret=app.config["SECRET_KEY"], in_turns=True,
                                             fetch_media=False)
    errors = summary["errors"] + follow["errors"]
    _print_problems(summary["not_qualified"], errors)
    stored = summary["stored"]["describe"]
    # A rerun on a database whose describe tasks were all done stores nothing new: it exports what the app holds.
    held = stored or _slots(app, "describe", "submitted")
    counts = _export_to(app, region, out) if held else {"descriptions": 0, "follows": 0}
    rows = ([r for r in json.loads((out / "follows_summary.json").read_text())["rows"] if r["level"] == "all"]
            if held else [])
    row = "; ".join(f"{r['source']}: SPL {100 * r['spl']:.1f}%, NE {r['ne_m']:,.1f} m, SR {100 * r['success']:.1f}%"
                    for r in rows) or "no walks"
    log.info("Simulated crowd pass through the app: %s of %s workers qualified, %s route descriptions stored, %s walks "
             "(%s wrong turns), %s errors; exported %s descriptions and %s follows (source = simulated) -> %s; "
             "Human-row stand-in: %s", f"{summary['qualified']:,}", f"{n_workers:,}", f"{stored:,}",
             f"{follow['stored']:,}", f"{follow['wrong_turns']:,}", f"{len(errors):,}", f"{counts['descriptions']:,}",
             f"{counts['follows']:,}", out, row)
    if not counts["descriptions"]:
        print(f"error: the simulated crowd stored no route description ({summary['qualified']:,} of {n_workers:,} "
              f"workers qualified, {len(errors):,} errors, printed above).", file=sys.stderr)
        return 1
    if followers > 0 and has_graph and not follow["stored"] and not counts["follows"]:
        sampled = (f"; [crowd] follow_share = {follow_share:g} follows only a sample of the routes, which may hold "
                   "none of a small region's: raise it" if follow_share < 1 else "")
        print(f"error: the simulated followers walked no description ({follow.get('qualified', 0):,} of "
              f"{n_workers:,} qualified; a follower never walks a route it described, so at least two describers "
              f"must qualify; {len(errors):,} errors, printed above){sampled}.", file=sys.stderr)
        return 1
    return 0


def _print_problems(not_qualified: Mapping[str, list[str]], errors: Sequence[str]) -> None:
    """One line on stderr per worker who did not qualify (with the app's reasons) and per error."""
    for wid, reasons in sorted(not_qualified.items()):
        print(f"simulated crowd: {wid} did not qualify: {' '.join(reasons) or 'no reason given'}", file=sys.stderr)
    for e in errors:
        print(f"simulated crowd error: {e}", file=sys.stderr)


def _lazy_commits(app) -> None:
    """On PostgreSQL, let this pass's own app commit without waiting for the disk (``synchronous_commit = off``).

    A follow walk commits once a step; waiting for the WAL flush each time was a
    large part of a step. A crash loses at most the last moment of simulated
    submissions, never consistency, and a rerun makes them again; the apps that
    serve people keep PostgreSQL's default.
    """
    engine = app.extensions["t2n_db"]["engine"]
    if engine.dialect.name != "postgresql":
        return

    @sa.event.listens_for(engine, "connect")
    def _no_flush_wait(dbapi_conn, _record) -> None:
        with dbapi_conn.cursor() as cur:
            cur.execute("SET synchronous_commit TO off")
        dbapi_conn.commit()

    engine.dispose()  # the connections the import opened reconnect with it


def _open_slots(app, kind: str) -> int:
    """How many slots of ``kind`` are still open in the app's database."""
    return _slots(app, kind, "open")


def _slots(app, kind: str, status: str) -> int:
    """How many slots of ``kind`` have ``status`` (open, leased, submitted, ...) in the app's database."""
    s = app.extensions["t2n_db"]["sessionmaker"]()
    try:
        return int(s.scalar(sa.select(sa.func.count()).select_from(Assignment)
                            .where(Assignment.kind == kind, Assignment.status == status)) or 0)
    finally:
        s.close()


def _import_once(app, region: str) -> None:
    """Import and publish the region's tasks unless the app's database holds items already."""
    with app.app_context():
        s = app.extensions["t2n_db"]["sessionmaker"]()
        try:
            have = s.scalar(sa.select(sa.func.count()).select_from(Item))
        finally:
            s.close()
        if not have:  # the importer logs its own summary lines
            import_and_publish(region, publish=True, workers=None)


def _publish_follows(app, region: str, *, followers: int, per_route: int | None, share: float) -> None:
    """Make follow items from the stored descriptions and publish them, ``followers`` walks each."""
    with app.app_context():
        s = app.extensions["t2n_db"]["sessionmaker"]()
        try:
            make_follow_items(s, region, per_route=per_route, share=share)  # the importer logs its summary
            importer.publish(s, region=region, kind="follow", workers_per_item=followers,
                             reward_cents=reward_for("follow"))
            s.commit()
        finally:
            s.close()


def _export_to(app, region: str, out: Path) -> dict:
    """Export the app's descriptions and follows, then move each file into ``out`` atomically; return the counts."""
    names = ("descriptions.jsonl", "follows.jsonl", "follows_summary.json")
    with app.app_context(), tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        s = app.extensions["t2n_db"]["sessionmaker"]()
        try:
            counts = export_mod.export(s, tmp, region=region, write_empty=True)
        finally:
            s.close()
        out.mkdir(parents=True, exist_ok=True)
        # follows first, descriptions last: descriptions.jsonl is the file Make looks at.
        for name in names[::-1]:
            shutil.copyfile(Path(tmp) / name, out / f".{name}.tmp")
            os.replace(out / f".{name}.tmp", out / name)
    return counts
