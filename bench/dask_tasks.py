"""Where a Dask render task's CPU goes, by nodes per task: inside the task, the rest of the worker, the client.

    .venv/bin/python bench/dask_tasks.py [--region data/regions/helsinki.toml] [--n 40] [--sizes 4,8,16,4,16]

On a ``--scheduler local:1`` cluster (``pipeline.compute.Cluster``, this
process hosting the scheduler as ``local:N`` does) it renders ``--n`` of the
region's planned nodes (every j-th; 8 more warm the worker up first) through
``pipeline.compute.Cluster.map_chunks`` and ``_cluster.run_chunk``, once per
chunk size of ``--sizes``, and reports per node: the task's own CPU (thread
time inside ``run_chunk``), the worker process's CPU beyond it (its event
loop, serialising and sending the results), and this process's CPU by thread
(``IO loop``: the scheduler, the nanny and the client's comms; ``MainThread``:
taking the results; nothing is written, so the stage's file writing is not in
it). The per-thread figures come from ``/proc/self/task`` in clock ticks (10 ms),
so small ones are coarse. The figures back ``RENDER_NODES_PER_TASK`` in
pipeline/panoramas/_cluster.py.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# With bench/ on the path, `import dask` (inside distributed) would find bench/dask.py.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
PINNED = {v: "1" for v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


def timed_chunk(inputs, jobs):
    """The stage's task, with the CPU its thread spent in it."""
    from pipeline.panoramas._cluster import run_chunk

    t = time.thread_time()
    out = run_chunk(inputs, jobs)
    return time.thread_time() - t, out


def process_cpu() -> float:
    t = os.times()
    return t.user + t.system


def threads_cpu() -> dict[str, float]:
    """CPU seconds of each thread of this process, by Python thread name (else the OS's)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
            comm = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
        except OSError:
            continue
        name = names.get(int(tid), comm)
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--region", default=str(ROOT / "data" / "regions" / "helsinki.toml"))
    ap.add_argument("--graph", help="graph folder (default data/<region>/graph)")
    ap.add_argument("--routes", help="routes.jsonl (default data/<region>/routes.jsonl)")
    ap.add_argument("--n", type=int, default=40, help="nodes per chunk size")
    ap.add_argument("--sizes", default="4,8,16,4,16", help="nodes per task, in the order they run")
    args = ap.parse_args(argv)
    os.environ.update(PINNED)
    sys.path.insert(0, str(ROOT))
    from pipeline import compute
    from pipeline.artifacts import read_edges, read_nodes, read_routes
    from pipeline.config import dataclass_from_section, load_region
    from pipeline.envgraph import Coverage
    from pipeline.panoramas import _cluster
    from pipeline.panoramas.base import PanosConfig
    from pipeline.panoramas.environment import plan_jobs

    region = load_region(args.region)
    cfg = dataclass_from_section(PanosConfig, region.section("panos"), where=f"{args.region} [panos]")
    graph = Path(args.graph or ROOT / "data" / region.name / "graph")
    routes = read_routes(Path(args.routes or ROOT / "data" / region.name / "routes.jsonl"))
    jobs = plan_jobs(routes, read_nodes(graph), read_edges(graph, columns=("u", "v", "length_m", "bearing_deg")),
                     Coverage(cfg.coverage, cfg.spacing_m, cfg.corridor_m))
    jobs = jobs[:: max(1, len(jobs) // (args.n + 8))][: args.n + 8]
    warm, sample = jobs[:8], jobs[8:]
    rows = []
    with compute.Cluster(compute.Scheduler("local:1", "bench/dask_tasks.py")) as cluster:
        inputs = _cluster.inputs_for(cfg, "bench", graph_dir=graph, provider=None, n_workers=1, todo=jobs)
        shared = cluster.share(inputs)
        for _ in cluster.map_chunks(timed_chunk, _cluster.chunked(warm, 4), shared, name="warm"):
            pass
        for size in (int(x) for x in args.sizes.split(",")):
            worker0 = next(iter(cluster.client.run(process_cpu).values()))
            client0, threads0 = process_cpu(), threads_cpu()
            t0, inside = time.perf_counter(), 0.0
            for _, (dt, _out) in cluster.map_chunks(timed_chunk, _cluster.chunked(sample, size), shared, name="x"):
                inside += dt
            wall = time.perf_counter() - t0
            worker = next(iter(cluster.client.run(process_cpu).values())) - worker0
            threads = {k: v - threads0.get(k, 0.0) for k, v in threads_cpu().items()}
            n = len(sample)
            row = {"nodes_per_task": size, "task_ms": 1000 * inside / n,
                   "worker_beyond_task_ms": 1000 * (worker - inside) / n,
                   "client_ms": 1000 * (process_cpu() - client0) / n,
                   "client_threads_ms": {k: round(1000 * v / n, 2) for k, v in threads.items() if v > 0},
                   "wall_ms": 1000 * wall / n, "load": os.getloadavg()[0]}
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    print(f"\n{region.name}: {len(sample)} nodes per size, {cfg.width} x {cfg.height}; CPU ms per node\n")
    print("| nodes a task | in the task | the worker beyond it | the client (scheduler, comms) | wall | load |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['nodes_per_task']} | {r['task_ms']:.1f} | {r['worker_beyond_task_ms']:.1f} | {r['client_ms']:.1f} "
              f"| {r['wall_ms']:.1f} | {r['load']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
