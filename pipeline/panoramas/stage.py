"""The ``panos`` stage: a heading-centred 360 degree panorama and four views per route node.

For every route node and the route's heading there (routes.jsonl
``headings_deg``, rounded to whole degrees) the provider's panorama is rolled so
that its centre column faces the heading (a yaw is a horizontal roll of an
equirectangular image: by ``heading - north_offset``), and the ``left``,
``front``, ``right`` and ``rear`` perspective views are cut from it. A node is
fetched once however many routes and headings pass it.

Output (docs/ARTIFACTS.md, "panos/"): ``images/<node // 1000>/<pano_id>.jpg``
with its views ``<pano_id>.<view>.jpg`` beside it, ``index.parquet``,
``sequences.jsonl``, ``missing.jsonl``, plus ``journal.jsonl`` (the append-only
record the index is rebuilt from), ``cache/`` (raw downloads by sha256) and
``summary.json`` (the counts; written last, only by a run that went through
every node, so it is the file for Make to depend on).

With ``corridor_m`` > 0 the nodes off the routes but within that distance of one
(along the graph) also get one north-centred panorama each, in ``corridor/``
with the same layout and files (its own index, journal and summary): the
annotation app's follow task shows them after a wrong turn.

Crash safety: every image is written to ``.tmp/``, decoded to prove it is whole
and renamed into place; only then is its record appended to the journal (written
through to the OS at once, fsync'ed in groups every ``JOURNAL_SYNC_S``; set
``durable = true`` to fsync every image too, against power cuts). A run killed
at any point, even by SIGKILL, is resumed by running the same command: finished
images are kept, the index is rebuilt from the journal, and only what is missing
is fetched. Settings an image depends on (size, views, provider, radius) are
fingerprinted; changing them makes the images again.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import hashlib
import io
import json
import logging
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import ConfigError, EmptyRegionError, InputFileError, Talk2NavError, ProviderError
from .base import PROVIDERS, OutputWriteError, PanoRequest, PanoResult, PanosConfig, get_provider, validate_config

log = logging.getLogger(__name__)

VIEWS = ("left", "front", "right", "rear")
FILE_KEYS = ("path", "view_left", "view_front", "view_right", "view_rear")
INDEX_COLUMNS = [
    "pano_id", "source_pano_id", "node_id", "lat", "lon", "pano_lat", "pano_lon", "distance_m",
    "heading_deg", "north_offset_deg", "capture_date", "attribution", "license", "provider",
    "path", "view_left", "view_front", "view_right", "view_rear", "sha256", "width", "height",
    "view_fov_deg", "view_size",
]
_DISK_FULL = {errno.ENOSPC, errno.EDQUOT} if hasattr(errno, "EDQUOT") else {errno.ENOSPC}
DEFAULT_NETWORK_WORKERS = 16
#: Group commit: the journal is fsync'ed at most this often (every line is
#: flushed to the OS at once, so a killed process loses nothing; an fsync per
#: line would cap a run at the disk's fsync rate, 25 a second on slow volumes).
JOURNAL_SYNC_S = 0.5


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--region", help="region name or path to its TOML: defaults for [panos] and for the paths below")
    parser.add_argument("--graph", type=Path, help="graph folder with nodes.parquet (default data/<region>/graph)")
    parser.add_argument("--routes", type=Path, help="routes.jsonl (default data/<region>/routes.jsonl)")
    parser.add_argument("--out", type=Path, help="output folder (default data/<region>/panos)")
    parser.add_argument(
        "--provider",
        choices=PROVIDERS,
        help="where panoramas come from (default: $PROVIDER, else the region's [panos] provider, else render)",
    )
    parser.add_argument("--workers", type=int, help="parallel workers (default: CPU count for render, 16 for network providers)")
    parser.add_argument("--limit-routes", type=int, metavar="N", help="only the first N routes (a quick look)")
    parser.add_argument("--width", type=int, help="panorama width in pixels (2:1; default 1024)")
    parser.add_argument("--height", type=int, help="panorama height in pixels (default width / 2)")
    parser.add_argument("--view-fov", type=float, help="horizontal field of view of the four views in degrees (default 90)")
    parser.add_argument("--view-size", type=int, help="side of the square views in pixels (default 256)")
    parser.add_argument("--radius-m", type=float, help="snap radius: no imagery within it means 'missing' (default 50)")
    parser.add_argument("--folder", help="for --provider folder: the directory of equirectangular images")
    parser.add_argument("--folder-csv", help="for --provider folder: the CSV file,lat,lon,heading[,date] (default <folder>/index.csv)")
    parser.add_argument("--refetch-missing", action="store_true", help="ask again for nodes an earlier run found no imagery for")


@dataclass(frozen=True)
class NodeJob:
    """One node to fetch, with every whole-degree route heading it needs an image for."""

    node_id: int
    lat: float
    lon: float
    headings: tuple[int, ...]


def pano_id_for(provider: str, node_id: int, heading: int) -> str:
    return f"{provider}-{node_id}-h{heading:03d}"


def heading_key(heading_deg: float) -> int:
    return int(round(float(heading_deg))) % 360


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    cfg, graph_dir, routes_path, out_dir = resolve_settings(args)
    routes = load_routes(routes_path, limit=args.limit_routes)
    nodes = load_nodes(graph_dir)
    jobs = jobs_from_routes(routes, nodes, routes_path=routes_path)
    if cfg.corridor_m > 0:
        # Before the route pass, whose summary.json marks the whole stage as done.
        t1 = time.perf_counter()
        cjobs = corridor_jobs(jobs, nodes, graph_dir, cfg.corridor_m)
        cs = fetch_panoramas(cjobs, [], cfg, out_dir=out_dir / "corridor", graph_dir=graph_dir,
                             refetch_missing=bool(args.refetch_missing))
        log.info("Corridor panoramas for %s nodes within %g m of a route: %s found, %s missing, %s failed; "
                 "wrote %s images in %.1f s -> %s", f"{cs['nodes']:,}", cfg.corridor_m, f"{cs['found']:,}",
                 f"{cs['missing']:,}", f"{cs['failed']:,}", f"{cs['written']:,}", time.perf_counter() - t1,
                 out_dir / "corridor")
    summary = fetch_panoramas(
        jobs, routes, cfg, out_dir=out_dir, graph_dir=graph_dir, refetch_missing=bool(args.refetch_missing)
    )
    dt = time.perf_counter() - t0
    log.info(
        "Panoramas for %s of %s route nodes from %s: %s found, %s missing, %s failed; "
        "wrote %s images (%s kept from an earlier run) in %.1f s -> %s",
        f"{summary['found']:,}", f"{summary['nodes']:,}", cfg.provider, f"{summary['found']:,}",
        f"{summary['missing']:,}", f"{summary['failed']:,}", f"{summary['written']:,}", f"{summary['reused']:,}",
        dt, out_dir,
    )
    check_outcome(summary, cfg, out_dir)
    return 0


def resolve_settings(args: argparse.Namespace) -> tuple[PanosConfig, Path, Path, Path]:
    """Merge defaults, the region's [panos] section, $PROVIDER and the command line."""
    from ..config import dataclass_from_section, load_region

    cfg = PanosConfig()
    where = "panos settings"
    region = None
    if getattr(args, "region", None):
        region = load_region(args.region)
        where = f"{region.path} [panos]"
        cfg = dataclass_from_section(PanosConfig, region.section("panos"), where=where)
    env_provider = os.environ.get("PROVIDER", "").strip()
    provider = args.provider or env_provider or cfg.provider
    width, height = args.width, args.height
    if width and not height:
        height = width // 2
    elif height and not width:
        width = height * 2
    cfg = cfg.replace(
        provider=provider,
        workers=args.workers,
        width=width,
        height=height,
        view_fov_deg=args.view_fov,
        view_size=args.view_size,
        radius_m=args.radius_m,
        folder=args.folder,
        folder_csv=args.folder_csv,
    )
    if args.provider is None and env_provider and env_provider not in PROVIDERS:
        msg = f"$PROVIDER is {env_provider!r}; pick one of {', '.join(PROVIDERS)}."
        raise ConfigError(msg)
    validate_config(cfg, where=where)

    def pick(value: Path | None, default: str, flag: str) -> Path:
        if value is not None:
            return Path(value)
        if region is None:
            msg = f"Give {flag} (or --region NAME for the default data/<region>/ paths)."
            raise ConfigError(msg)
        return region.out_dir / default

    return cfg, pick(args.graph, "graph", "--graph DIR"), pick(args.routes, "routes.jsonl", "--routes FILE"), pick(args.out, "panos", "--out DIR")


# --------------------------------------------------------------------------- inputs


def load_routes(path: Path, *, limit: int | None = None) -> list[dict]:
    from core.io import read_jsonl

    routes = read_jsonl(path)
    if limit is not None:
        if limit < 1:
            msg = f"--limit-routes must be at least 1, got {limit!r}."
            raise ConfigError(msg)
        routes = routes[:limit]
    problems = []
    for i, r in enumerate(routes, 1):
        nodes, heads = r.get("nodes"), r.get("headings_deg")
        if not isinstance(nodes, list) or not nodes:
            problems.append(f"line {i}: 'nodes' must be a non-empty list")
        elif not isinstance(heads, list) or len(heads) != len(nodes):
            problems.append(f"line {i}: 'headings_deg' must list one heading per node ({len(nodes)})")
        if "route_id" not in r:
            problems.append(f"line {i}: no 'route_id'")
    if problems:
        msg = f"{str(path)!r} is not a routes file: " + "; ".join(problems[:10]) + "; regenerate it with the routes stage."
        raise InputFileError(msg)
    if not routes:
        msg = f"{str(path)!r} has no routes; run the routes stage first."
        raise InputFileError(msg)
    return routes


def load_nodes(graph_dir: Path) -> dict[int, tuple[float, float]]:
    import pandas as pd

    path = Path(graph_dir) / "nodes.parquet"
    if not path.exists():
        msg = f"{str(path)!r} does not exist; run the graph stage first (or fix --graph)."
        raise InputFileError(msg)
    try:
        df = pd.read_parquet(path, columns=["node_id", "lat", "lon"])
    except Exception as e:  # pyarrow raises several types for a damaged file
        msg = f"{str(path)!r} cannot be read as a node table with node_id, lat, lon ({e}); rebuild the graph."
        raise InputFileError(msg) from e
    return {int(n): (float(a), float(b)) for n, a, b in zip(df["node_id"], df["lat"], df["lon"])}


def jobs_from_routes(routes: list[dict], nodes: dict[int, tuple[float, float]], *, routes_path: Path | str = "routes") -> list[NodeJob]:
    """One job per distinct node, in first-seen order, with its distinct whole-degree headings."""
    headings: dict[int, list[int]] = {}
    unknown = []
    for r in routes:
        for n, h in zip(r["nodes"], r["headings_deg"]):
            n = int(n)
            if n not in nodes:
                unknown.append((r["route_id"], n))
                continue
            k = heading_key(h)
            lst = headings.setdefault(n, [])
            if k not in lst:
                lst.append(k)
    if unknown:
        rid, n = unknown[0]
        msg = (
            f"{str(routes_path)!r}: {len(unknown):,} route nodes are not in the graph (first: node {n} of route {rid!r}); "
            "the routes were sampled from a different graph: rerun the routes stage."
        )
        raise InputFileError(msg)
    return [NodeJob(n, nodes[n][0], nodes[n][1], tuple(hs)) for n, hs in headings.items()]


def corridor_jobs(route_jobs: list[NodeJob], nodes: dict[int, tuple[float, float]], graph_dir: Path,
                  corridor_m: float) -> list[NodeJob]:
    """One north-centred job (heading 0) per node off the routes but within ``corridor_m`` of one along the graph.

    These are the nodes a follower reaches after a wrong turn (the annotation app's
    follow task); the viewer turns a panorama to any heading, so one image per node is enough.
    """
    import pandas as pd
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    path = Path(graph_dir) / "edges.parquet"
    try:
        edges = pd.read_parquet(path, columns=["u", "v", "length_m"])
    except (OSError, ValueError) as e:
        msg = f"{str(path)!r} cannot be read for the panorama corridor ({e}); rebuild the graph."
        raise InputFileError(msg) from e
    n = max(nodes) + 1 if nodes else 0
    on_route = sorted({j.node_id for j in route_jobs})
    if not on_route or n == 0:
        return []
    adj = sp.csr_matrix((edges["length_m"].to_numpy(float), (edges["u"].to_numpy(), edges["v"].to_numpy())), shape=(n, n))
    dist = dijkstra(adj, indices=on_route, limit=float(corridor_m), min_only=True)
    near = np.flatnonzero(np.isfinite(dist))
    keep = sorted(set(int(x) for x in near) - set(on_route))
    return [NodeJob(x, nodes[x][0], nodes[x][1], (0,)) for x in keep if x in nodes]


# --------------------------------------------------------------------------- journal


class Journal:
    """Append-only JSON-lines record of finished work, fsync'ed per node.

    A line is only written once every file it names is in place, so the file is
    the truth the index is rebuilt from. A line cut short by a kill is dropped
    (and cut off the file) when the journal is next opened.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fh = None

    def load(self) -> list[dict]:
        if not self.path.exists():
            return []
        data = self.path.read_bytes()
        end = data.rfind(b"\n") + 1
        if end != len(data):  # a partial last line from a kill: drop it
            with open(self.path, "r+b") as fh:
                fh.truncate(end)
                fh.flush()
                os.fsync(fh.fileno())
            data = data[:end]
        out = []
        for i, line in enumerate(data.splitlines(), 1):
            if not line.strip():
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                log.warning("%s line %d is damaged; ignoring it (the work it recorded will be redone)", self.path, i)
        return out

    def append(self, records: list[dict]) -> None:
        """Write ``records`` through to the OS at once (a kill loses nothing); fsync in groups."""
        if not records:
            return
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "ab")
            self._synced = time.monotonic()
        data = b"".join(json.dumps(r, sort_keys=True, ensure_ascii=False).encode("utf-8") + b"\n" for r in records)
        try:
            self._fh.write(data)
            self._fh.flush()  # in the kernel's hands now: SIGKILL cannot lose it
            if time.monotonic() - self._synced >= JOURNAL_SYNC_S:
                self.sync()
        except OSError as e:
            raise _write_error(e, self.path) from None

    def sync(self) -> None:
        """fsync the journal: what it holds survives a power cut too."""
        if self._fh is not None:
            os.fsync(self._fh.fileno())
            self._synced = time.monotonic()

    def close(self) -> None:
        if self._fh is not None:
            with contextlib.suppress(OSError):
                self.sync()
                self._fh.close()
            self._fh = None


def settings_fingerprint(cfg: PanosConfig) -> str:
    """Hash of the settings an image depends on: a change means the image is made again."""
    keys = ("provider", "width", "height", "view_fov_deg", "view_size", "image_format", "jpeg_quality", "radius_m")
    blob = json.dumps({k: getattr(cfg, k) for k in keys}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class State:
    panos: dict[str, dict]  # pano_id -> record
    nodes: dict[int, dict]  # node_id -> latest node status record
    _done: dict[str, bool] = field(default_factory=dict)

    @classmethod
    def from_records(cls, records: list[dict], fp: str) -> State:
        st = cls({}, {})
        for r in records:
            if r.get("fp") != fp:
                continue
            st.add(r)
        return st

    def add(self, r: dict) -> None:
        if r.get("kind") == "pano":
            self.panos[r["pano_id"]] = r
            self._done.pop(r["pano_id"], None)
        elif r.get("kind") == "node":
            self.nodes[int(r["node_id"])] = r

    @staticmethod
    def _file_ok(path: Path, expected_size: int | None) -> bool:
        size = _size(path)
        return size >= 0 and (expected_size is None or size == expected_size)

    def done(self, pano_id: str, out_dir: Path) -> bool:
        """Is ``pano_id`` recorded with every one of its five files on disk? (memoised per run)"""
        hit = self._done.get(pano_id)
        if hit is None:
            r = self.panos.get(pano_id)
            hit = r is not None and all(self._file_ok(out_dir / r[k], r.get("sizes", {}).get(k)) for k in FILE_KEYS)
            self._done[pano_id] = hit
        return hit


# --------------------------------------------------------------------------- the run


def fetch_panoramas(
    jobs: list[NodeJob],
    routes: list[dict],
    cfg: PanosConfig,
    *,
    out_dir: Path,
    graph_dir: Path | None = None,
    refetch_missing: bool = False,
    provider=None,
) -> dict[str, Any]:
    """Fetch, re-centre and cut every job's images into ``out_dir``; write the index files.

    ``provider`` overrides ``get_provider(cfg.provider, ...)`` (tests and
    benchmarks pass their own). Returns the counts for the summary line.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with _exclusive(out_dir):
        shutil.rmtree(out_dir / ".tmp", ignore_errors=True)
        with contextlib.suppress(FileNotFoundError):
            (out_dir / "summary.json").unlink()  # written again only when this run completes
        journal = Journal(out_dir / "journal.jsonl")
        fp = settings_fingerprint(cfg)
        prior = journal.load()
        state = State.from_records(prior, fp)
        live = len(state.panos) + len(state.nodes)
        if len(prior) > 2 * live + 1000:  # mostly superseded lines (many resumes, changed settings): compact
            from core.io import write_jsonl

            write_jsonl(journal.path, [*state.panos.values(), *state.nodes.values()])
        if prior:
            write_outputs(jobs, routes, state, cfg, out_dir)  # the index is whole again before any new work

        todo: list[NodeJob] = []
        reused = 0
        for job in jobs:
            want = [h for h in job.headings if not state.done(pano_id_for(cfg.provider, job.node_id, h), out_dir)]
            prev = state.nodes.get(job.node_id)
            if not want:
                reused += len(job.headings)
                continue
            if prev and prev.get("status") == "missing" and not refetch_missing:
                continue
            todo.append(NodeJob(job.node_id, job.lat, job.lon, tuple(want)))
            reused += len(job.headings) - len(want)

        cache_dir = (Path(cfg.cache_dir) if cfg.cache_dir else out_dir / "cache") if cfg.cache else None
        written = 0
        interrupted: BaseException | None = None
        first_failure = ""
        ctx = None
        started = bool(prior)  # a run refused before its first node (bad key) leaves no outputs behind
        try:
            if todo:
                if provider is None:
                    provider = get_provider(cfg.provider, cfg, graph_dir, cache_dir=cache_dir)
                    # A CPU-bound provider (the renderer) gets a process pool whose workers build their own.
                    cpu = bool(getattr(provider, "cpu_bound", False))
                else:
                    cpu = False  # a provider object handed in is shared by threads
                workers = cfg.workers or ((os.cpu_count() or 1) if cpu else DEFAULT_NETWORK_WORKERS)
                preflight = getattr(provider, "preflight", None)
                if callable(preflight):
                    j = todo[0]
                    preflight(PanoRequest(j.node_id, j.lat, j.lon, float(j.headings[0])))
                ctx = _Context(provider, cfg, out_dir, fp)
                for outcome in _execute(ctx, todo, workers=workers, cpu_bound=cpu, graph_dir=graph_dir, cache_dir=cache_dir):
                    started = True
                    journal.append(outcome["records"])
                    for r in outcome["records"]:
                        state.add(r)
                    written += sum(1 for r in outcome["records"] if r["kind"] == "pano")
                    if outcome["status"] == "failed" and not first_failure:
                        first_failure = outcome["reason"]
                        log.warning("node %d failed: %s", outcome["node_id"], outcome["reason"])
        except (Talk2NavError, KeyboardInterrupt) as e:
            interrupted = e
        finally:
            journal.close()
            close = getattr(provider, "close", None)
            if callable(close):
                with contextlib.suppress(Exception):
                    close()
            counts = {}
            try:
                if started or interrupted is None:
                    counts = write_outputs(jobs, routes, state, cfg, out_dir)
            except OSError as e:
                if interrupted is None:
                    raise _write_error(e, out_dir / "index.parquet") from None
            shutil.rmtree(out_dir / ".tmp", ignore_errors=True)
        if interrupted is not None:
            raise interrupted
        counts.update(written=written, reused=reused, first_failure=first_failure)
        try:
            from core.io import write_json

            if counts.get("found", 0) or not jobs:  # a run with no image at all is an error (check_outcome)
                write_json(
                    out_dir / "summary.json",
                    {**counts, "provider": cfg.provider, "fingerprint": fp, "settings": _public_settings(cfg)},
                )
        except OSError as e:
            raise _write_error(e, out_dir / "summary.json") from None
        return counts


def _public_settings(cfg: PanosConfig) -> dict[str, Any]:
    """The settings the images depend on, for summary.json (endpoints and limits left out)."""
    keys = ("provider", "width", "height", "view_fov_deg", "view_size", "image_format", "radius_m", "google_mode")
    return {k: getattr(cfg, k) for k in keys}


def check_outcome(summary: dict, cfg: PanosConfig, out_dir: Path) -> None:
    """Raise when a run produced no image at all (a region with no imagery, or every node failing)."""
    if summary["nodes"] == 0 or summary["found"] > 0:
        return
    if summary["failed"] == 0:
        msg = (
            f"None of the {summary['nodes']:,} route nodes has {cfg.provider} imagery within {cfg.radius_m:g} m; "
            f"every node is listed in {str(out_dir / 'missing.jsonl')!r}. Pick another region or provider, or a larger radius_m."
        )
        raise EmptyRegionError(msg)
    msg = (
        f"All {summary['nodes']:,} route nodes failed or have no imagery ({summary['failed']:,} failed; first reason: "
        f"{summary['first_failure'] or 'see missing.jsonl'}). Run the same command again to retry the failed ones."
    )
    raise ProviderError(msg)


@contextlib.contextmanager
def _exclusive(out_dir: Path):
    """Hold an advisory lock on ``out_dir`` so two runs never write the same journal."""
    import fcntl

    fh = open(out_dir / ".lock", "a+b")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            msg = f"Another panos run is writing {str(out_dir)!r}; wait for it or pick another --out."
            raise Talk2NavError(msg) from None
        yield
    finally:
        fh.close()


# --------------------------------------------------------------------------- workers


@dataclass
class _Context:
    provider: Any
    cfg: PanosConfig
    out_dir: Path
    fp: str


_WORKER_CTX: _Context | None = None


def _init_process_worker(name: str, cfg: PanosConfig, graph_dir, cache_dir, out_dir: Path, fp: str) -> None:
    global _WORKER_CTX
    _WORKER_CTX = _Context(get_provider(name, cfg, graph_dir, cache_dir=cache_dir), cfg, Path(out_dir), fp)


def _process_in_worker(job: NodeJob) -> dict:
    assert _WORKER_CTX is not None
    return process_job(_WORKER_CTX, job)


def _execute(ctx: _Context, todo: list[NodeJob], *, workers: int, cpu_bound: bool, graph_dir, cache_dir):
    """Yield each job's outcome: inline for one worker, else on a process (CPU) or thread pool."""
    from tqdm import tqdm

    from ._http import run_bounded

    bar = tqdm(total=len(todo), unit="node", desc=f"panos {ctx.cfg.provider}", dynamic_ncols=True, mininterval=0.5)
    try:
        if workers <= 1:
            for job in todo:
                outcome = process_job(ctx, job)
                bar.update(1)
                yield outcome
            return
        if cpu_bound:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # forkserver: workers fork from a clean server that imported the renderer once
            # (no threads are inherited, unlike fork; no per-worker imports, unlike spawn).
            mp_ctx = mp.get_context("forkserver")
            mp_ctx.set_forkserver_preload(["pipeline.panoramas.stage", f"pipeline.panoramas.{ctx.cfg.provider}"])
            executor = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=mp_ctx,
                initializer=_init_process_worker,
                initargs=(ctx.cfg.provider, ctx.cfg, graph_dir, cache_dir, ctx.out_dir, ctx.fp),
            )
            fn = _process_in_worker
        else:
            from concurrent.futures import ThreadPoolExecutor

            executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="panos")

            def fn(job):
                return process_job(ctx, job)

        try:
            for _, fut in run_bounded(executor, fn, todo, window=2 * workers):
                outcome = fut.result()  # a fatal error (bad key, disk full) stops the run here
                bar.update(1)
                yield outcome
        finally:
            executor.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()


def process_job(ctx: _Context, job: NodeJob) -> dict:
    """Fetch one node and write an image plus four views per heading; return journal records."""
    cfg = ctx.cfg
    req = PanoRequest(job.node_id, job.lat, job.lon, float(job.headings[0]))
    try:
        result = ctx.provider.fetch(req)
    except Talk2NavError:
        raise
    except OSError as e:
        if e.errno in _DISK_FULL:
            raise _write_error(e, ctx.out_dir / "cache") from None
        result = PanoResult.failed(_reason(e))
    except Exception as e:  # a provider bug fails this node, not a 400,000-node run
        result = PanoResult.failed(_reason(e))
    if result.status == "found":
        try:
            equi = prepare_image(result.image, cfg.width, cfg.height)
        except ValueError as e:
            result = PanoResult.failed(str(e))
    if result.status != "found":
        status = result.status if result.status in ("missing", "failed") else "failed"
        reason = result.reason or ("no imagery" if status == "missing" else "the provider gave no reason")
        rec = {"kind": "node", "fp": ctx.fp, "node_id": job.node_id, "status": status, "reason": _scrubbed(reason)}
        return {"node_id": job.node_id, "status": status, "reason": rec["reason"], "records": [rec]}

    from core.geo import haversine_m
    from navigation.projection import four_views, roll_to_heading

    records = []
    pano_lat = job.lat if result.pano_lat is None else float(result.pano_lat)
    pano_lon = job.lon if result.pano_lon is None else float(result.pano_lon)
    dist = float(haversine_m(job.lat, job.lon, pano_lat, pano_lon))
    for h in job.headings:
        pid = pano_id_for(cfg.provider, job.node_id, h)
        rolled = roll_to_heading(equi, from_centre_deg=float(result.north_offset_deg), to_centre_deg=float(h))
        views = four_views(rolled, fov_deg=cfg.view_fov_deg, size=cfg.view_size)
        shard = f"images/{job.node_id // 1000:03d}"
        rel = f"{shard}/{pid}.{cfg.image_format}"
        rel_views = {v: f"{shard}/{pid}.{v}.{cfg.image_format}" for v in VIEWS}
        sizes = {}
        for v in VIEWS:
            _, sizes[f"view_{v}"] = write_image(ctx.out_dir, rel_views[v], views[v], cfg)
        sha, sizes["path"] = write_image(ctx.out_dir, rel, rolled, cfg)
        records.append(
            {
                "kind": "pano",
                "fp": ctx.fp,
                "pano_id": pid,
                "source_pano_id": _scrubbed(result.source_pano_id or pid),
                "node_id": job.node_id,
                "lat": job.lat,
                "lon": job.lon,
                "pano_lat": pano_lat,
                "pano_lon": pano_lon,
                "distance_m": round(dist, 2),
                "heading_deg": float(h),
                "north_offset_deg": float(result.north_offset_deg) % 360.0,
                "capture_date": result.capture_date,
                "attribution": _scrubbed(result.attribution or ""),
                "license": result.license or "",
                "provider": cfg.provider,
                "path": rel,
                **{f"view_{v}": rel_views[v] for v in VIEWS},
                "sha256": sha,
                "width": int(rolled.shape[1]),
                "height": int(rolled.shape[0]),
                "view_fov_deg": float(cfg.view_fov_deg),
                "view_size": int(cfg.view_size),
                # Journal only: a file whose size differs on resume (cut short by a power cut) is made again.
                "sizes": sizes,
            }
        )
    records.append({"kind": "node", "fp": ctx.fp, "node_id": job.node_id, "status": "found", "reason": ""})
    return {"node_id": job.node_id, "status": "found", "reason": "", "records": records}


def prepare_image(image, width: int, height: int) -> np.ndarray:
    """Decode (if bytes) and check a provider image; return H x W x 3 uint8 at the configured size.

    Raises ``ValueError`` with a sentence for anything that is not a 2:1 image.
    """
    from PIL import Image

    if image is None:
        raise ValueError("the provider reported an image but returned none")
    if isinstance(image, (bytes, bytearray, memoryview)):
        from ._http import BadImageError, verify_image_bytes

        try:
            verify_image_bytes(bytes(image))
        except BadImageError as e:
            raise ValueError(f"the provider's image is not whole: {e}") from None
        with Image.open(io.BytesIO(bytes(image))) as im:
            arr = np.asarray(im.convert("RGB"))
    else:
        arr = np.asarray(image)
        if arr.ndim == 2:
            arr = np.repeat(arr[:, :, None], 3, axis=2)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise ValueError(f"the provider's image has shape {arr.shape!r}, not H x W x 3")
        arr = arr[:, :, :3]
        if arr.dtype != np.uint8:
            arr = np.clip(arr, 0, 255).astype(np.uint8)
    h, w = arr.shape[:2]
    if w != 2 * h:
        raise ValueError(f"the image is {w} x {h}, not a 2:1 equirectangular panorama")
    if (w, h) != (width, height):
        arr = np.asarray(Image.fromarray(arr).resize((width, height), Image.Resampling.LANCZOS))
    return np.ascontiguousarray(arr)


def encode_image(arr: np.ndarray, cfg: PanosConfig) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    im = Image.fromarray(np.ascontiguousarray(arr))
    if cfg.image_format == "png":
        im.save(buf, format="PNG", optimize=False, compress_level=6)
    else:
        im.save(buf, format="JPEG", quality=cfg.jpeg_quality, optimize=False)
    return buf.getvalue()


def _write_bytes(fh, data: bytes) -> None:
    """Write all of ``data`` to an open binary file (a seam tests use to simulate a full disk)."""
    fh.write(data)


def write_image(out_dir: Path, rel: str, arr: np.ndarray, cfg: PanosConfig) -> tuple[str, int]:
    """Encode ``arr`` and place it at ``out_dir/rel`` atomically; return the file's sha256 and size.

    The bytes go to ``out_dir/.tmp``, are decoded back with Pillow to prove the
    file is whole, and renamed; on any error nothing is left behind. With
    ``durable = true`` each file is also fsync'ed before the rename (safe
    against power cuts, at one disk flush per file).
    """
    from ._http import BadImageError, verify_image_file

    data = encode_image(arr, cfg)
    final = out_dir / rel
    tmp_dir = out_dir / ".tmp"
    tmp = tmp_dir / f"{final.name}.{os.getpid()}.{threading.get_ident()}.tmp"
    try:
        tmp_dir.mkdir(parents=True, exist_ok=True)
        final.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            _write_bytes(fh, data)
            fh.flush()
            if cfg.durable:
                os.fsync(fh.fileno())
        verify_image_file(tmp)
        os.replace(tmp, final)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise _write_error(e, final) from None
    except BadImageError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        msg = f"{str(final)!r} did not read back as a whole image after writing ({e}); is the disk failing?"
        raise OutputWriteError(msg) from None
    return hashlib.sha256(data).hexdigest(), len(data)


def _size(path: Path) -> int:
    try:
        return os.stat(path).st_size
    except OSError:
        return -1


def _write_error(e: OSError, path: Path) -> OutputWriteError:
    if e.errno in _DISK_FULL:
        msg = (
            f"No space left on the device while writing {str(path)!r}; free some space and run the same command "
            "again: finished images are kept and only the rest is fetched."
        )
    else:
        msg = f"Cannot write {str(path)!r} ({e.strerror or e}); check the output folder's permissions and space."
    err = OutputWriteError(msg)
    err.errno = e.errno
    return err


def _reason(e: BaseException) -> str:
    return _scrubbed(f"{type(e).__name__}: {e}")


def _scrubbed(text):
    if text is None:
        return None
    from ._http import scrub

    return scrub(text)


# --------------------------------------------------------------------------- outputs


def write_outputs(jobs: list[NodeJob], routes: list[dict], state: State, cfg: PanosConfig, out_dir: Path) -> dict[str, int]:
    """Write index.parquet, sequences.jsonl and missing.jsonl from the journal state (atomically)."""
    import pandas as pd

    from core.io import write_jsonl, write_parquet

    rows = []
    found = missing = failed = 0
    for job in jobs:
        ok = False
        for h in job.headings:
            pid = pano_id_for(cfg.provider, job.node_id, h)
            if state.done(pid, out_dir):
                rows.append({k: state.panos[pid].get(k) for k in INDEX_COLUMNS})
                ok = True
        if ok:
            found += 1
        else:
            st = (state.nodes.get(job.node_id) or {}).get("status")
            if st == "missing":
                missing += 1
            else:
                failed += 1
    rows.sort(key=lambda r: (r["node_id"], r["heading_deg"]))
    df = pd.DataFrame(rows, columns=INDEX_COLUMNS)
    df = df.astype(
        {
            "pano_id": "string", "source_pano_id": "string", "node_id": "int64", "lat": "float64", "lon": "float64",
            "pano_lat": "float64", "pano_lon": "float64", "distance_m": "float64", "heading_deg": "float64",
            "north_offset_deg": "float64", "capture_date": "string", "attribution": "string", "license": "string",
            "provider": "string", "path": "string", "view_left": "string", "view_front": "string",
            "view_right": "string", "view_rear": "string", "sha256": "string", "width": "int64", "height": "int64",
            "view_fov_deg": "float64", "view_size": "int64",
        }
    )
    write_parquet(out_dir / "index.parquet", df)

    sequences = []
    missing_recs: dict[tuple[str, int], dict] = {}
    for r in routes:
        ids = []
        for n, h in zip(r["nodes"], r["headings_deg"]):
            pid = pano_id_for(cfg.provider, int(n), heading_key(h))
            if state.done(pid, out_dir):
                ids.append(pid)
                continue
            ids.append(None)
            key = (r["route_id"], int(n))
            if key not in missing_recs:
                node_rec = state.nodes.get(int(n)) or {}
                st = node_rec.get("status")
                if st == "missing":
                    status, reason = "missing", node_rec.get("reason") or "no imagery"
                elif st == "failed":
                    status, reason = "failed", node_rec.get("reason") or "failed"
                else:
                    status, reason = "failed", "not fetched yet (the run was interrupted); run the same command again"
                missing_recs[key] = {"route_id": r["route_id"], "node_id": int(n), "status": status, "reason": reason}
        sequences.append({"route_id": r["route_id"], "nodes": [int(n) for n in r["nodes"]], "pano_ids": ids})
    write_jsonl(out_dir / "sequences.jsonl", sequences)
    write_jsonl(out_dir / "missing.jsonl", missing_recs.values())
    return {"nodes": len(jobs), "found": found, "missing": missing, "failed": failed, "images": len(rows)}


