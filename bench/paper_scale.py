"""Time the whole chain, stage by stage, at fractions of a route count: the paper-scale build.

Usage::

    DATABASE_URL_TEST=postgresql+psycopg://postgres:postgres@127.0.0.1:5432/t2n_test \\
    .venv/bin/python bench/paper_scale.py [--region data/regions/sf-paper.toml] [--routes N]
        [--fractions 0.125,0.25,0.5,1] [--out bench/out/paper_scale] [--database-url URL]
        [--workers-per-item 1] [--set SECTION.KEY=VALUE ...] [--stop-after STAGE] [--resume] [--keep-db]
        [--scheduler ADDRESS|local:N]

For each fraction ``f`` the chain runs from scratch on ``round(f * N)`` routes
(``N``: ``--routes``, default the config's ``[routes] n``) in a data folder of
its own, ``<out>/<f>/``: the region's TOML is copied to ``<out>/<f>/regions/``
with ``[routes] n`` set (and ``--set`` applied, source paths made absolute), and
every stage runs with ``TALK2NAV_DATA=<out>/<f>``, so nothing is written under
``data/``. The stages, each its own subprocess, are those of ``make demo`` with
the Makefile's commands and arguments: ``python -m pipeline osm``, ``graph``,
``routes``, ``panos`` (every environment node), ``pairs``, ``simulate-rank``,
``ranker``, ``landmarks``; ``python -m annotation_ui import --publish`` (every
ranking and route task into the app: what the crowd pass does first on an
empty database, timed on its own here); ``python -m annotation_ui.simulated
--through-app`` (the labelled simulated crowd describes every route and follows
the descriptions through the real app over HTTP); ``curate``; ``export
--allow-unreviewed``; ``evaluate`` with the oracle and with the random walk.
With ``--scheduler ADDRESS`` (or ``local:N``) the panos, ranker, landmarks and
export stages run their work on that Dask cluster (docs/CLUSTER.md), as
``make ... SCHEDULER=ADDRESS`` does; it is part of the settings a ``--resume``
compares and is named in the results' header.

The app runs on PostgreSQL: ``--database-url`` (default ``$DATABASE_URL_TEST``)
names a server and a database whose credentials may create databases; each
fraction gets a fresh database of its own, ``<database>_paper_scale`` (the
named database itself is never touched), dropped at the end unless
``--keep-db``. The app's instance folder (its secret key, ``WORKERS_PER_ITEM``)
is ``<out>/<f>/instance``. ``--workers-per-item`` sets how many describers each
route gets (1, the default: one description per route as in the paper's Table
1, 10,714 descriptions for 10,714 routes; the app's own default, which ``make
demo`` uses, is 3).

Per stage it records wall time; CPU time (the RUSAGE_CHILDREN delta: the
stage's process and every process under it, a forkserver's pool included, since
this process adopts orphans as a Linux subreaper); peak RSS of the largest
single process (``ru_maxrss``) and of the whole stage (the sum over its live
processes, sampled every 0.5 s with psutil); the bytes of the files the stage
wrote or changed under the region's folder; the growth of the database; and
the load average (the machine may be shared). Progress is one line per stage.
After every fraction it writes ``<out>/RESULTS.md`` (one table per fraction;
the growth table with each stage's exponent, the least-squares slope of log
time against log route count, for wall and for CPU time, its fixed cost and
cost per route, and its wall time projected at ``N``; the total against the
60-minute goal), ``<out>/summary.json`` and ``<out>/growth.png``. A stage that
fails stops its fraction with its log's last lines; the tables keep what was
measured, and ``--resume`` reruns only the fractions that did not finish.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import resource
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
PY = sys.executable
DEFAULT_OUT = ROOT / "bench" / "out" / "paper_scale"
MARKER = ".paper_scale"
GOAL_S = 60 * 60.0
MAX_EXPONENT = 1.1


class HarnessError(Exception):
    """A bad option or setting: one line, exit status 2."""


# ----------------------------------------------------------------- the region copy


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    msg = f"cannot write {v!r} ({type(v).__name__}) to TOML"
    raise HarnessError(msg)


def dump_toml(doc: dict) -> str:
    """Write a parsed region TOML back (tables of scalars and lists, one level of nesting, as region files are)."""
    lines = []
    for section, table in doc.items():
        if not isinstance(table, dict):
            lines.append(f"{_toml_key(section)} = {_toml_value(table)}")
            continue
        lines.append(f"\n[{_toml_key(section)}]")
        for k, v in table.items():
            if isinstance(v, dict):
                msg = f"[{section}] {k} is a nested table, which this harness does not copy"
                raise HarnessError(msg)
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    return "\n".join(lines).lstrip() + "\n"


def parse_set(items: list[str]) -> list[tuple[str, str, object]]:
    """``SECTION.KEY=VALUE`` overrides; VALUE is read as TOML (a number, true, [..]), else as a string."""
    out = []
    for item in items:
        m = re.fullmatch(r"([A-Za-z0-9_-]+)\.([A-Za-z0-9_-]+)=(.*)", item)
        if not m:
            msg = f"--set {item!r} is not SECTION.KEY=VALUE (e.g. --set panos.spacing_m=25)"
            raise HarnessError(msg)
        try:
            value = tomllib.loads(f"v = {m.group(3)}")["v"]
        except tomllib.TOMLDecodeError:
            value = m.group(3)
        out.append((m.group(1), m.group(2), value))
    return out


def region_copy(region_toml: Path, *, n_routes: int, overrides: list[tuple[str, str, object]]) -> dict:
    """The region's TOML as a dict with ``[routes] n`` set, the overrides applied and file sources absolute."""
    try:
        doc = tomllib.loads(region_toml.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        msg = f"{str(region_toml)!r} is not a readable TOML file ({e})"
        raise HarnessError(msg) from e
    src = doc.setdefault("source", {})
    for key in ("path", "paths"):
        if key in src:
            names = [src[key]] if key == "path" else list(src[key])
            resolved = [str((region_toml.parent / Path(q).expanduser()).resolve()) for q in names]
            src[key] = resolved[0] if key == "path" else resolved
    for section, key, value in overrides:
        doc.setdefault(section, {})[key] = value
    doc.setdefault("routes", {})["n"] = int(n_routes)
    return doc


# ----------------------------------------------------------------- the database


def _engine(url: str):
    import sqlalchemy as sa

    return sa.create_engine(url, isolation_level="AUTOCOMMIT", pool_pre_ping=True)


def fresh_database(server_url: str) -> str:
    """Create (or empty) ``<database>_paper_scale`` on the server of ``server_url``; return its URL."""
    import sqlalchemy as sa

    u = sa.engine.make_url(server_url)
    if not u.drivername.startswith("postgresql"):
        msg = f"--database-url must be a PostgreSQL URL (postgresql+psycopg://...), got a {u.drivername!r} one"
        raise HarnessError(msg)
    own = u.set(database=f"{u.database}_paper_scale")
    eng = _engine(server_url)
    try:
        with eng.connect() as c:
            c.execute(sa.text(f'DROP DATABASE IF EXISTS "{own.database}" WITH (FORCE)'))
            c.execute(sa.text(f'CREATE DATABASE "{own.database}"'))
    except sa.exc.SQLAlchemyError as e:
        first = str(e).splitlines()[0][:200]
        msg = (f"cannot create the database {own.database!r} on {u.host}:{u.port} ({first}); pass a "
               "--database-url whose user may create databases")
        raise HarnessError(msg) from e
    finally:
        eng.dispose()
    return own.render_as_string(hide_password=False)


def drop_database(url: str, server_url: str) -> None:
    import sqlalchemy as sa

    name = sa.engine.make_url(url).database
    eng = _engine(server_url)
    try:
        with eng.connect() as c:
            c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    finally:
        eng.dispose()


def database_bytes(url: str) -> int:
    import sqlalchemy as sa

    eng = _engine(url)
    try:
        with eng.connect() as c:
            return int(c.scalar(sa.text("SELECT pg_database_size(current_database())")))
    finally:
        eng.dispose()


# ----------------------------------------------------------------- the stages


def stages(region: str, d: Path, scheduler: str | None = None) -> list[tuple[str, list[str]]]:
    """The chain of ``make demo`` (Makefile recipes, same modules and arguments) for region ``region`` in ``d``.

    ``scheduler`` (``--scheduler``: a Dask address or ``local:N``) goes to the stages that take it, as
    ``make ... SCHEDULER=...`` passes it: panos, ranker, landmarks and export.
    """
    st = [PY, "-m", "pipeline"]
    rel = d / "release" / "v1"
    dask = ["--scheduler", scheduler] if scheduler else []
    return [
        ("osm", [*st, "osm", "--region", region]),
        ("graph", [*st, "graph", "--region", region]),
        ("routes", [*st, "routes", "--region", region]),
        ("panos", [*st, "panos", "--region", region, *dask]),
        ("pairs", [*st, "pairs", "--region", region, "--panos", str(d / "panos"), "--out",
                   str(d / "pairs" / "tasks.jsonl")]),
        ("simulate-rank", [*st, "simulate-rank", "--tasks", str(d / "pairs" / "tasks.jsonl"), "--panos",
                           str(d / "panos"), "--region", region, "--out", str(d / "crowd" / "judgements.jsonl")]),
        ("ranker", [*st, "ranker", "--region", region, "--judgements", str(d / "crowd" / "judgements.jsonl"),
                    "--panos", str(d / "panos"), "--out", str(d / "ranker"), *dask]),
        ("landmarks", [*st, "landmarks", "--region", region, "--graph", str(d / "graph"), "--routes",
                       str(d / "routes.jsonl"), "--panos", str(d / "panos"), "--out", str(d / "landmarks.jsonl"),
                       *dask]),
        ("import+publish", [PY, "-m", "annotation_ui", "import", "--region", region, "--publish"]),
        ("crowd", [PY, "-m", "annotation_ui.simulated", "--region", region, "--through-app", "--out",
                   str(d / "crowd") + "/"]),
        ("curate", [*st, "curate", "--region", region]),
        ("export", [*st, "export", "--region", region, "--version", "v1", "--allow-unreviewed", *dask]),
        ("evaluate-oracle", [*st, "evaluate", "--release", str(rel), "--split", "all", "--baseline", "oracle",
                             "--out", str(d / "eval" / "oracle.json")]),
        ("evaluate-random", [*st, "evaluate", "--release", str(rel), "--split", "all", "--baseline", "random",
                             "--repeats", "20", "--out", str(d / "eval" / "random.json")]),
    ]


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root``: (size, mtime_ns)."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            try:
                st = os.stat(os.path.join(dirpath, f))
            except FileNotFoundError:
                continue
            out[os.path.join(dirpath, f)] = (st.st_size, st.st_mtime_ns)
    return out


def written_bytes(before: dict, after: dict) -> int:
    """Bytes of the files that are new or changed between two snapshots."""
    return sum(size for p, (size, mt) in after.items() if before.get(p) != (size, mt))


def become_subreaper() -> bool:
    """Adopt the stages' orphans (Linux ``PR_SET_CHILD_SUBREAPER``), so that their CPU time is counted.

    A stage's worker pool may run under a forkserver that the stage never waits
    for; once the stage exits, the forkserver and its workers' rusage would go to
    init. As a subreaper this process reaps them, and RUSAGE_CHILDREN holds them.
    """
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class _TreeMemory:
    """Sample the summed RSS of every descendant of this process every ``interval_s`` (the stage's whole tree)."""

    def __init__(self, interval_s: float = 0.5):
        import threading

        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval_s,), daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def _run(self, interval_s: float) -> None:
        import psutil

        me = psutil.Process()
        while not self._stop.is_set():
            total = 0
            for c in me.children(recursive=True):
                try:
                    total += c.memory_info().rss
                except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                    pass
            self.peak = max(self.peak, total)
            self._stop.wait(interval_s)


def _reap_orphans(timeout_s: float = 30.0) -> int:
    """Wait for every adopted process that is left (a forkserver exits once its stage has); return the max RSS, KB."""
    peak, deadline = 0, time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pid, _, ru = os.wait4(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            time.sleep(0.05)
            continue
        peak = max(peak, ru.ru_maxrss)
    return peak


def run_stage(argv: list[str], *, env: dict, log: Path) -> dict:
    """Run one stage as a subprocess; return its exit code, wall and CPU seconds and peak RSS.

    CPU: the RUSAGE_CHILDREN delta over the stage (the stage, what it waited for and,
    as subreaper, what it left behind). Peak RSS: ``ru_maxrss``, the largest single
    process; tree RSS: the largest sum over the stage's live processes, sampled.
    """
    load0 = os.getloadavg()[0]
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    with open(log, "wb") as fh, _TreeMemory() as tree:
        t0 = time.perf_counter()
        p = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        orphan_rss = _reap_orphans()
    p.returncode = os.waitstatus_to_exitcode(status)
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    return {"rc": p.returncode, "wall_s": wall, "cpu_s": cpu, "peak_rss_mb": max(ru.ru_maxrss, orphan_rss) / 1024.0,
            "tree_rss_mb": tree.peak / 2**20, "load": (load0 + os.getloadavg()[0]) / 2}


def _tail(log: Path, n: int = 15) -> str:
    try:
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(lines[-n:])


def _read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def facts(d: Path) -> dict:
    """What the fraction built: graph size, panoramas, routes, held-out accuracy, Table 1 figures."""
    g = _read_json(d / "graph" / "stats.json")
    pano = _read_json(d / "panos" / "summary.json")
    rk = _read_json(d / "ranker" / "metrics.json")
    table1 = {r.get("key"): r.get("this_release") for r in _read_json(d / "release" / "v1" / "stats.json")
              .get("table1", [])}
    routes = d / "routes.jsonl"
    n_routes = sum(1 for _ in routes.open()) if routes.exists() else None
    return {"graph_nodes": g.get("nodes"), "graph_edges": g.get("edges"), "panorama_nodes": pano.get("nodes"),
            "panorama_images": pano.get("images"), "routes": n_routes, "ranker_val_accuracy": rk.get("val_accuracy"),
            "ranker_pairs": rk.get("n_pairs"), "views_per_path": table1.get("views_per_path"),
            "descriptions": table1.get("descriptions")}


def _prepare_dir(fdir: Path) -> None:
    """Empty ``fdir`` for a fresh run: only a folder this harness made (it holds MARKER), or an empty one."""
    if fdir.exists():
        if not (fdir / MARKER).exists() and any(fdir.iterdir()):
            msg = f"{str(fdir)!r} exists and was not made by this harness; pass another --out or empty it"
            raise HarnessError(msg)
        shutil.rmtree(fdir)
    (fdir / "regions").mkdir(parents=True)
    (fdir / MARKER).write_text("made by bench/paper_scale.py; deleted and remade by its next run\n")


def run_fraction(args, fraction: float, n_routes: int, name: str) -> dict:
    """Run every stage for one fraction in its own data folder; return its rows and facts."""
    fdir = args.out / f"{fraction:g}"
    _prepare_dir(fdir)
    doc = region_copy(args.region, n_routes=n_routes, overrides=args.overrides)
    (fdir / "regions" / f"{name}.toml").write_text(dump_toml(doc), encoding="utf-8")
    inst = fdir / "instance"
    inst.mkdir()
    (inst / "config.py").write_text(f"WORKERS_PER_ITEM = {int(args.workers_per_item)}\n")
    (fdir / "logs").mkdir()
    db_url = fresh_database(args.database_url)
    env = {**os.environ, "TALK2NAV_DATA": str(fdir), "DATA_DIR": str(fdir), "DATABASE_URL": db_url,
           "ANNOTATION_UI_INSTANCE": str(inst), "REGION": name, "TQDM_DISABLE": "1", "PYTHONUNBUFFERED": "1"}
    d = fdir / name
    rows, failed = [], None
    try:
        for stage, argv in stages(name, d, args.scheduler):
            if args.stop_after and rows and rows[-1]["stage"] == args.stop_after:
                break
            before, db0 = snapshot(fdir / name), database_bytes(db_url)
            log = fdir / "logs" / f"{len(rows) + 1:02d}-{stage}.log"
            r = run_stage(argv, env=env, log=log)
            r.update(stage=stage, out_mb=written_bytes(before, snapshot(fdir / name)) / 1e6,
                     db_mb=(database_bytes(db_url) - db0) / 1e6, command=" ".join(argv[1:]), log=str(log))
            rows.append(r)
            status = "" if r["rc"] == 0 else f"  FAILED (exit {r['rc']})"
            print(f"[{fraction:g}: {n_routes:,} routes] {stage:<16} {r['wall_s']:8.1f} s wall {r['cpu_s']:8.1f} s CPU "
                  f"{r['peak_rss_mb']:6.0f} MiB peak ({r['tree_rss_mb']:6.0f} MiB tree) {r['out_mb']:9.1f} MB out "
                  f"{r['db_mb']:7.1f} MB db  "
                  f"load {r['load']:.1f}{status}", flush=True)
            if r["rc"] != 0:
                failed = stage
                print(f"--- last lines of {log}:\n{_tail(log)}", file=sys.stderr, flush=True)
                break
    finally:
        if not args.keep_db:
            drop_database(db_url, args.database_url)
    return {"fraction": fraction, "routes_asked": n_routes, "dir": str(fdir), "rows": rows, "failed": failed,
            "facts": facts(d), "total_wall_s": sum(r["wall_s"] for r in rows),
            "total_cpu_s": sum(r["cpu_s"] for r in rows)}


# ----------------------------------------------------------------- the tables and the fit


def fit_exponent(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of log y against log x (None with fewer than two distinct x)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y > 0]
    if len({p[0] for p in pts}) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx


def fit_affine(xs: list[float], ys: list[float]) -> tuple[float, float] | None:
    """Least-squares ``y = a + b x`` with ``a, b >= 0`` (a fixed cost plus a cost per route); None without two x."""
    if len(set(xs)) < 2:
        return None
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    if b < 0:
        return my, 0.0
    a = my - b * mx
    if a < 0:
        return 0.0, sum(x * y for x, y in zip(xs, ys)) / sum(x * x for x in xs)
    return a, b


def _points(results: list[dict], stage: str, key: str) -> tuple[list[float], list[float]]:
    """(routes, ``key``) of ``stage`` wherever it succeeded (also in a fraction stopped later); the total only where
    every stage did."""
    xs, ys = [], []
    for r in results:
        if stage == "total":
            y = None if r["failed"] else sum(row[key] for row in r["rows"])
        else:
            y = next((row[key] for row in r["rows"] if row["stage"] == stage and row["rc"] == 0), None)
        if y is not None:
            xs.append(r["routes_asked"])
            ys.append(y)
    return xs, ys


def growth(results: list[dict], full_routes: int) -> dict:
    """Per stage: wall times by route count, the wall and CPU exponents, and the wall time projected at full_routes."""
    names = list(dict.fromkeys(row["stage"] for r in results for row in r["rows"] if row["rc"] == 0))
    out = {}
    for stage in [*names, "total"]:
        xs, ys = _points(results, stage, "wall_s")
        k, ab = fit_exponent(xs, ys), fit_affine(xs, ys)
        k_cpu = fit_exponent(*_points(results, stage, "cpu_s"))
        proj = None
        if full_routes in xs:  # measured, not projected
            proj = ys[xs.index(full_routes)]
        elif len(xs) >= 2:  # the larger of the power law from the largest fraction and the fixed-plus-per-route line
            last = max(range(len(xs)), key=xs.__getitem__)
            proj = ys[last] * (full_routes / xs[last]) ** max(k or 0.0, 0.0)
            if ab is not None:
                proj = max(proj, ab[0] + ab[1] * full_routes)
        out[stage] = {"routes": xs, "wall_s": ys, "exponent": k, "cpu_exponent": k_cpu,
                      "fixed_s": ab[0] if ab else None, "per_route_ms": 1e3 * ab[1] if ab else None,
                      "projected_s": proj}
    if names and all(out[s]["projected_s"] is not None for s in names):  # stage by stage: each at its own rate
        out["total"]["projected_s"] = sum(out[s]["projected_s"] for s in names)
    elif names:  # one fraction below the full count: no growth to project with
        out["total"]["projected_s"] = None
    return out


def _fmt_s(s: float | None) -> str:
    if s is None:
        return "-"
    return f"{s:,.1f}" if s < 600 else f"{s:,.0f} ({s / 60:.1f} min)"


def fraction_table(r: dict) -> str:
    f = r["facts"]
    merged = f" (merged from the run in {r['merged_from']})" if r.get("merged_from") else ""
    lines = [f"### Fraction {r['fraction']:g}: {r['routes_asked']:,} routes asked, {f.get('routes') or 0:,} sampled"
             + merged, "",
             f"Graph {f.get('graph_nodes') or 0:,} nodes / {f.get('graph_edges') or 0:,} edges; "
             f"{f.get('panorama_nodes') or 0:,} panorama nodes ({f.get('panorama_images') or 0:,} images); ranker "
             f"held-out accuracy {f.get('ranker_val_accuracy') or float('nan'):.3f} ({f.get('ranker_pairs') or 0:,}"
             f" pairs, a fifth held out); views per path {f.get('views_per_path') or '-'}; "
             f"{f.get('descriptions') or 0:,} descriptions."
             + (f" **Stopped: {r['failed']} failed** (log in `{r['dir']}/logs/`)." if r["failed"] else ""),
             "",
             "| stage | wall s | CPU s | CPU / wall | peak RSS MiB (one process) | peak RSS MiB (all its processes) "
             "| files written MB | database MB | load |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in r["rows"]:
        lines.append(f"| {row['stage']} | {row['wall_s']:,.1f} | {row['cpu_s']:,.1f} | "
                     f"{row['cpu_s'] / max(row['wall_s'], 1e-9):.2f} | {row['peak_rss_mb']:,.0f} | "
                     f"{row['tree_rss_mb']:,.0f} | "
                     f"{row['out_mb']:,.1f} | {row['db_mb']:,.1f} | {row['load']:.1f} |")
    lines.append(f"| **total** | **{r['total_wall_s']:,.1f}** | {r['total_cpu_s']:,.1f} | | | | "
                 f"{sum(x['out_mb'] for x in r['rows']):,.1f} | {sum(x['db_mb'] for x in r['rows']):,.1f} | |")
    return "\n".join(lines)


def growth_table(g: dict, full_routes: int) -> str:
    counts = sorted({n for v in g.values() for n in v["routes"]})
    head = " | ".join(f"{n:,} routes, s" for n in counts)
    lines = [f"| stage | {head} | exponent (wall) | exponent (CPU) | fixed s + ms per route | projected at "
             f"{full_routes:,} routes, s | flag |",
             "|---|" + "---:|" * (len(counts) + 4) + "---|"]
    for stage, v in g.items():
        k = v["exponent"]
        flag = []
        if k is not None and k > MAX_EXPONENT:
            flag.append(f"grows faster than linear (> {MAX_EXPONENT})")
        if stage == "total" and v["projected_s"] is not None:
            flag.append("within the 60-minute goal" if v["projected_s"] <= GOAL_S else
                        f"over the 60-minute goal by {(v['projected_s'] - GOAL_S) / 60:.1f} min")
        by_n = dict(zip(v["routes"], v["wall_s"]))
        cells = " | ".join(f"{by_n[n]:,.1f}" if n in by_n else "-" for n in counts)
        name = f"**{stage}**" if stage == "total" else stage
        affine = "-" if v["fixed_s"] is None else f"{v['fixed_s']:,.1f} + {v['per_route_ms']:,.1f}"
        kc = v["cpu_exponent"]
        lines.append(f"| {name} | {cells} | {'-' if k is None else f'{k:.2f}'} | {'-' if kc is None else f'{kc:.2f}'} "
                     f"| {affine} | {_fmt_s(v['projected_s'])} | {'; '.join(flag)} |")
    return "\n".join(lines)


def plot_growth(g: dict, full_routes: int, path: Path) -> None:
    """Log-log wall time against routes per stage, each with its projection to ``full_routes`` (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 6.5), dpi=110)
    colours = plt.get_cmap("tab20").colors
    for i, (stage, v) in enumerate(g.items()):
        if not v["routes"]:
            continue
        k = v["exponent"]
        style = {"color": "black", "linewidth": 2.5} if stage == "total" else {"color": colours[i % len(colours)]}
        ax.plot(v["routes"], v["wall_s"], marker="os^vD"[i % 5], label=f"{stage} ({'-' if k is None else f'{k:.2f}'})",
                **style)
        last = max(range(len(v["routes"])), key=v["routes"].__getitem__)
        if v["projected_s"] is not None and v["routes"][last] < full_routes:
            ax.plot([v["routes"][last], full_routes], [v["wall_s"][last], v["projected_s"]], linestyle="--",
                    alpha=0.6, **style)
    xs = [x for v in g.values() for x in v["routes"]]
    if xs:
        ax.axhline(GOAL_S, color="red", linestyle=":", label="60-minute goal")
        ax.axvline(full_routes, color="grey", linestyle="-.", label=f"{full_routes:,} routes (dashed: projected)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("routes")
    ax.set_ylabel("wall time, s")
    ax.set_title("Stage wall time against route count (legend: fitted exponent)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_results(args, results: list[dict], full_routes: int) -> Path:
    g = growth(results, full_routes)
    cmd = " ".join([".venv/bin/python", "bench/paper_scale.py", *sys.argv[1:]])
    fractions = ", ".join(f"{r['fraction']:g}" for r in results)
    parts = [f"# Paper-scale build: {args.region.name}, {full_routes:,} routes at fractions {fractions}", "",
             f"Command: `{cmd}`", "",
             f"Machine: {os.cpu_count()} CPUs, load average at the end {os.getloadavg()[0]:.1f}; describers per "
             f"route {args.workers_per_item}; overrides: {', '.join(args.set) or 'none'}; panos, ranker, landmarks "
             f"and export on {f'--scheduler {args.scheduler}' if args.scheduler else 'this machine'}.", ""]
    for r in results:
        parts += [fraction_table(r), ""]
    parts += ["### Growth with the route count", "",
              "Exponent: least-squares slope of log wall time against log routes over the fractions that "
              "finished (flagged above 1.1). Fixed + per route: the least-squares line a + b * routes (a, b >= 0). "
              "Projection: the larger of the largest fraction's time scaled by (routes ratio) ** max(exponent, 0) "
              "and the line at the full route count (small fractions are dominated by fixed costs, whose "
              "exponent understates the per-route growth); the total is the sum of the stages' projections.", "",
              growth_table(g, full_routes), ""]
    md = args.out / "RESULTS.md"
    md.write_text("\n".join(parts), encoding="utf-8")
    doc = {"command": cmd, "settings": settings_key(args, full_routes), "full_routes": full_routes,
           "fractions": results, "growth": g}
    (args.out / "summary.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
    if any(v["routes"] for v in g.values()):
        plot_growth(g, full_routes, args.out / "growth.png")
    return md


# ----------------------------------------------------------------- the command line


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--region", type=Path, default=ROOT / "data" / "regions" / "sf-paper.toml",
                   help="region TOML (default: the paper preset data/regions/sf-paper.toml)")
    p.add_argument("--routes", type=int, help="route count of the full run (default: the config's [routes] n)")
    p.add_argument("--fractions", default="0.125,0.25,0.5,1", help="comma-separated fractions of --routes")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--database-url", default=os.environ.get("DATABASE_URL_TEST"),
                   help="PostgreSQL server whose user may create databases (default: $DATABASE_URL_TEST)")
    p.add_argument("--workers-per-item", type=int, default=1,
                   help="describers per route and slots per ranking pair (default 1, the paper's one "
                        "description per route; the app's default is 3)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a setting of the region copy (repeatable), e.g. --set pairs.n=400")
    p.add_argument("--stop-after", help="stop each fraction after this stage (a partial chain)")
    p.add_argument("--keep-db", action="store_true", help="keep each fraction's database (the last one survives)")
    p.add_argument("--resume", action="store_true",
                   help="keep the fractions of <out>/summary.json that finished under the same settings; run the rest")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run panos, ranker, landmarks and export on this Dask scheduler (tcp://host:8786) or on "
                        "local:N, N worker processes here (docs/CLUSTER.md; default: this machine's pools)")
    p.add_argument("--merge", type=Path, action="append", default=[], metavar="DIR",
                   help="add the finished fractions of DIR/summary.json, another run of the same region file and "
                        "options (an earlier day's, say), to the tables and the growth fit; this run's fractions "
                        "win (repeatable)")
    args = p.parse_args(argv)
    args.region = args.region.resolve()
    args.out = args.out.resolve()
    return args


def check_args(args) -> tuple[list[float], int, str]:
    """Validate the options; return the fractions, the full route count and the region's name."""
    if not args.region.is_file():
        msg = f"--region {str(args.region)!r} does not exist; pass a region TOML such as data/regions/sf-paper.toml"
        raise HarnessError(msg)
    data = (ROOT / "data").resolve()
    if args.out == data or data in args.out.parents:
        msg = f"--out {str(args.out)!r} is inside data/; pick a folder of its own (default {DEFAULT_OUT})"
        raise HarnessError(msg)
    if not args.database_url:
        msg = ("no PostgreSQL server: set DATABASE_URL_TEST=postgresql+psycopg://USER:PASS@HOST:PORT/DB or pass "
               "--database-url (the app's import, crowd and export run on it)")
        raise HarnessError(msg)
    try:
        fractions = sorted({float(x) for x in args.fractions.split(",") if x.strip()})
    except ValueError as e:
        msg = f"--fractions {args.fractions!r} must be comma-separated numbers such as 0.125,0.25,0.5,1"
        raise HarnessError(msg) from e
    if not fractions or any(not 0 < f <= 1 for f in fractions):
        msg = f"--fractions {args.fractions!r}: each must be in (0, 1]"
        raise HarnessError(msg)
    if args.workers_per_item < 1:
        raise HarnessError(f"--workers-per-item must be at least 1, got {args.workers_per_item!r}")
    names = [s for s, _ in stages("x", Path("x"))]
    if args.stop_after and args.stop_after not in names:
        msg = f"--stop-after {args.stop_after!r} is not a stage (one of {', '.join(names)})"
        raise HarnessError(msg)
    args.overrides = parse_set(args.set)
    from pipeline.config import check_scheduler, load_region

    if args.scheduler:
        args.scheduler = check_scheduler(args.scheduler, where="--scheduler")

    cfg = load_region(args.region)  # the region's own checks, before anything is written
    full = args.routes if args.routes is not None else cfg.routes.n
    if full < 1:
        raise HarnessError(f"--routes must be at least 1, got {full!r}")
    return fractions, full, cfg.name


def settings_key(args, full: int) -> dict:
    """What makes two runs of a fraction comparable: the region file and its content, the routes, the options."""
    return {"region": str(args.region), "region_sha256": _sha256(args.region), "full_routes": full,
            "set": list(args.set), "workers_per_item": args.workers_per_item, "stop_after": args.stop_after,
            **({"scheduler": args.scheduler} if args.scheduler else {})}  # absent without: older runs still match


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def resumable(args, full: int) -> dict[float, dict]:
    """The fractions of ``<out>/summary.json`` that finished under the same settings (``--resume``)."""
    old = _read_json(args.out / "summary.json")
    if _comparable(old.get("settings", {})) != _comparable(settings_key(args, full)):
        return {}
    return {r["fraction"]: r for r in old.get("fractions", []) if not r["failed"]}


def _comparable(settings: dict) -> dict:
    """``settings`` without the region file's path, which differs by checkout (its SHA-256 stays)."""
    return {k: v for k, v in settings.items() if k != "region"}


def merged_runs(args, full: int) -> dict[float, dict]:
    """The finished fractions of each ``--merge DIR``; a run under other settings is an error."""
    mine = _comparable(settings_key(args, full))
    out: dict[float, dict] = {}
    for d in args.merge:
        old = _read_json(d / "summary.json")
        theirs = _comparable(old.get("settings", {}))
        if theirs != mine:
            msg = (f"--merge {str(d)!r}: its summary.json was not run with this region file and these options "
                   f"({theirs or 'no summary'} against {mine}); merge only runs of the same settings")
            raise HarnessError(msg)
        for r in old.get("fractions", []):
            if not r["failed"]:
                out.setdefault(r["fraction"], {**r, "merged_from": str(d)})
    return out


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from core.errors import Talk2NavError

    if not become_subreaper():
        print("note: cannot become a subreaper (not Linux?); a worker pool's CPU time may be missed", flush=True)

    try:
        fractions, full, name = check_args(args)
        args.out.mkdir(parents=True, exist_ok=True)
        kept = resumable(args, full) if args.resume else {}
        merged = merged_runs(args, full)
        results = []

        def tables() -> Path:  # this run's fractions and the merged ones it did not run, in order
            extra = [r for f, r in merged.items() if f not in fractions]
            return write_results(args, sorted(results + extra, key=lambda r: r["fraction"]), full)

        print(f"paper-scale build of {name}: {full:,} routes at fractions {fractions} -> {args.out}", flush=True)
        for f in fractions:
            if f in kept:
                print(f"[{f:g}] kept from {args.out / 'summary.json'} (--resume): "
                      f"{kept[f]['total_wall_s']:,.1f} s wall", flush=True)
                results.append(kept[f])
                md = tables()
                continue
            r = run_fraction(args, f, max(1, round(f * full)), name)
            results.append(r)
            print(f"[{f:g}] total {r['total_wall_s']:,.1f} s wall, {r['total_cpu_s']:,.1f} s CPU"
                  + (f"; stopped at {r['failed']}" if r["failed"] else ""), flush=True)
            md = tables()  # after every fraction: an interrupted run keeps its tables
    except (HarnessError, Talk2NavError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"tables: {md}; growth curve: {args.out / 'growth.png'}", flush=True)
    return 1 if any(r["failed"] for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
