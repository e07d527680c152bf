"""The panos stage on a Dask cluster (``--scheduler``; pipeline/compute.py): the shared inputs, the chunks, the task.

A task is a chunk of consecutive nodes of the run's to-do list (the same
chunks every run). It returns, per node, what :func:`._node.make_node` gives
the local pool's workers, the journal records and the encoded panorama and
views, and writes nothing; the stage places the files with its atomic writer
and then journals them, as for a local run.

What each worker is sent once (:class:`Inputs`, scattered): the settings, and

- ``render``: the graph folder's tables the renderer's scene is built from
  (``buildings``, ``pois``, ``trees``, ``edges``, ``nodes`` as Parquet bytes,
  about 0.4 MB for Helsinki); each worker builds the scene once;
- ``google``, ``mapillary``: nothing more: each worker builds its own client
  and reads the key or token from its own environment (keys never travel); the
  ``rate_per_s`` limit is shared out among the workers the scheduler has when
  the stage starts; the download cache is not used (workers write no file);
- ``folder``: the folder's path, which must be readable at that path on every
  worker.

Per task: the chunk's node ids, coordinates and headings (a few hundred
bytes) out, and the encoded images and records back.
"""

from __future__ import annotations

import hashlib
import io
import threading
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Iterator

import pandas as pd
from tqdm import tqdm

from core.errors import InputFileError

from ..compute import Cluster, Scheduler, chunked
from ._node import NodeContext, make_node
from .base import PanoRequest, PanosConfig
from .environment import NodeJob
from .registry import get_provider

#: Nodes per task for the renderer: 0.4 to 0.8 s of work at 1024 x 512. Each task costs about 10 ms of CPU on the
#: client (its scheduler and receiving) and as much on the worker: 8 nodes a task took 2.8 ms of the client's CPU
#: and 2 ms of the worker's beyond the rendering per node, against 5 and 4 ms with 4 (16: no better than 8).
RENDER_NODES_PER_TASK = 8
#: Concurrent fetches per task for the network providers (``[panos] workers`` sets it).
NETWORK_NODES_PER_TASK = 16
#: The graph folder's files the renderer's scene is built from (``Scene.from_graph_dir``).
SCENE_TABLES = ("buildings.parquet", "pois.parquet", "trees.parquet", "edges.parquet", "nodes.parquet")
GEO_TABLES = ("buildings.parquet", "pois.parquet", "trees.parquet")


@dataclass(frozen=True)
class Inputs:
    """What every task of one panos run shares, scattered once to each worker."""

    #: Names these inputs: a worker builds the provider once per token.
    token: str
    cfg: PanosConfig
    fp: str
    #: The renderer's tables (file name -> bytes), or None.
    tables: dict[str, bytes] | None = None
    #: A provider object handed to the stage (tests, benchmarks), pickled to the workers as it is.
    provider: Any = None
    #: Nodes of a chunk fetched at once (network providers); 1 runs them one after the other.
    threads: int = 1


def read_tables(graph_dir: Path | None) -> dict[str, bytes]:
    """The scene's tables of ``graph_dir`` as bytes, checked as ``Scene.from_graph_dir`` checks them."""
    if graph_dir is None:
        msg = "The render provider needs the graph folder (--graph DIR) for buildings, POIs and trees."
        raise InputFileError(msg)
    path = Path(graph_dir)
    if not (path / "buildings.parquet").exists():
        msg = f"{str(path / 'buildings.parquet')!r} does not exist; run the graph stage first."
        raise InputFileError(msg)
    return {name: (path / name).read_bytes() for name in SCENE_TABLES if (path / name).exists()}


def scene_from_tables(tables: dict[str, bytes]):
    """The renderer's ``Scene`` from :func:`read_tables`' bytes: the tables ``Scene.from_graph_dir`` reads."""
    import geopandas as gpd

    from ._scene import Scene  # noqa: PLC0415  (the renderer's modules load when it is built, as in .registry)

    def table(name):
        data = tables.get(name)
        if data is None:
            return None
        return (gpd.read_parquet if name in GEO_TABLES else pd.read_parquet)(io.BytesIO(data))

    return Scene(buildings=table("buildings.parquet"), pois=table("pois.parquet"), trees=table("trees.parquet"),
                 edges=table("edges.parquet"), nodes=table("nodes.parquet"))


def inputs_for(cfg: PanosConfig, fp: str, *, graph_dir: Path | None, provider: Any, n_workers: int,
               todo: list[NodeJob]) -> Inputs:
    """The run's shared inputs; a network provider is built here once to prove its key (``preflight``)."""
    if provider is not None:
        threads = 1 if getattr(provider, "cpu_bound", False) else (cfg.workers or NETWORK_NODES_PER_TASK)
        return Inputs(uuid.uuid4().hex, cfg, fp, provider=provider, threads=threads)
    if cfg.provider == "render":
        tables = read_tables(graph_dir)
        h = hashlib.sha256(fp.encode())
        for name in sorted(tables):
            h.update(name.encode() + hashlib.sha256(tables[name]).digest())
        return Inputs(h.hexdigest(), cfg, fp, tables=tables)
    here = get_provider(cfg.provider, cfg, graph_dir, cache_dir=None)
    try:
        preflight = getattr(here, "preflight", None)
        if callable(preflight):
            j = todo[0]
            preflight(PanoRequest(j.node_id, j.lat, j.lon, float(j.headings[0])))
        rate = float(getattr(getattr(getattr(here, "http", None), "settings", None), "rate_per_s", -1.0) or -1.0)
    finally:
        close = getattr(here, "close", None)
        if callable(close):
            close()
    worker_cfg = cfg.replace(rate_per_s=rate / max(1, n_workers)) if rate > 0 else cfg
    return Inputs(uuid.uuid4().hex, worker_cfg, fp, threads=cfg.workers or NETWORK_NODES_PER_TASK)


# --------------------------------------------------------------------------- on a worker

_BUILT: dict[str, NodeContext] = {}
_LOCK = threading.Lock()


def _context(inputs: Inputs) -> NodeContext:
    """This worker's provider for ``inputs``, built on its first task (one run's at a time)."""
    with _LOCK:
        ctx = _BUILT.get(inputs.token)
        if ctx is None:
            _BUILT.clear()
            cfg = inputs.cfg
            if inputs.provider is not None:
                provider = inputs.provider
            elif inputs.tables is not None:
                from .render import RenderProvider  # noqa: PLC0415  (the renderer pulls in numba; as in .registry)

                provider = RenderProvider(scene=scene_from_tables(inputs.tables), width=cfg.width,
                                          height=cfg.height, settings=cfg)
            else:
                provider = get_provider(cfg.provider, cfg, None, cache_dir=None)
            ctx = _BUILT[inputs.token] = NodeContext(provider, cfg, Path("."), inputs.fp)
    return ctx


def run_chunk(inputs: Inputs, jobs: list[NodeJob]) -> list[dict]:
    """The task: every node of ``jobs`` through :func:`make_node`, in order; the outcomes with their files."""
    ctx = _context(inputs)
    if inputs.threads <= 1 or len(jobs) == 1:
        return [make_node(ctx, job) for job in jobs]
    with ThreadPoolExecutor(max_workers=min(inputs.threads, len(jobs)), thread_name_prefix="panos") as pool:
        return list(pool.map(partial(make_node, ctx), jobs))


# --------------------------------------------------------------------------- on the client


def outcomes(scheduler: Scheduler | Cluster, todo: list[NodeJob], cfg: PanosConfig, fp: str, *,
             graph_dir: Path | None, provider: Any = None) -> Iterator[dict]:
    """Yield every node's outcome (records and ``files``), computed on the cluster, as its chunk comes back.

    ``scheduler`` is where to connect (the stage opens and closes the
    connection) or an open :class:`~pipeline.compute.Cluster` (left open).
    """
    own = isinstance(scheduler, Scheduler)
    cluster = Cluster(scheduler) if own else scheduler
    bar = None
    try:
        if own:
            cluster.__enter__()
        cpu = (provider is None and cfg.provider == "render") or bool(getattr(provider, "cpu_bound", False))
        inputs = inputs_for(cfg, fp, graph_dir=graph_dir, provider=provider, n_workers=cluster.n_workers, todo=todo)
        size = RENDER_NODES_PER_TASK if cpu else max(1, inputs.threads)
        chunks = chunked(todo, size)
        shared = cluster.share(inputs)
        bar = tqdm(total=len(todo), unit="node", desc=f"panos {cfg.provider} (dask)", dynamic_ncols=True,
                   mininterval=0.5)
        for _, results in cluster.map_chunks(run_chunk, chunks, shared, name="panos"):
            for outcome in results:
                yield outcome
            bar.update(len(results))
    finally:
        if bar is not None:
            bar.close()
        if own:
            cluster.close()

