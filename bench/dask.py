"""Benchmark the ``panos`` stage (render provider) on a Dask ``LocalCluster`` beside this machine's local pool.

    .venv/bin/python bench/dask.py [--region data/regions/helsinki.toml] [--n 160] [--workers 2] [--repeats 2]
        [--nodes-per-task N] [--nanny-default]

It plans the region's jobs as the stage does, takes every j-th of them (``--n``
nodes, the plan's mix of headings) and runs ``stage.fetch_panoramas`` on them
into scratch folders, side by side in one run (the order alternates between
repeats, so the machine's load falls on every mode alike):

- ``local pool``: today's path, ``[panos] workers = 2`` (the forkserver
  process pool; its workers write the files);
- ``local, 1 process``: ``workers = 1`` (inline: the per-node cost with no pool);
- ``dask 1 worker`` and ``dask 2 workers``: ``--scheduler`` on a fresh
  ``LocalCluster(processes=True, threads_per_worker=1)`` configured as
  ``--scheduler local:N`` configures it (``pipeline.compute.LOCAL_CLUSTER_CONFIG``;
  its start is timed apart), the workers computing and this process writing;
- with ``--nanny-default``, ``dask 2 workers, the nanny's
  MALLOC_TRIM_THRESHOLD_``: the same with the environment Dask's nanny gives
  its workers by default, which ``local:N`` leaves out (a ``dask worker``
  elsewhere has it unless told otherwise, docs/CLUSTER.md).

CPU ms per panorama counts every process of the run (this one, with the
in-process scheduler, and the pool's or the cluster's workers, sampled every
100 ms; a process that has exited is counted by the one that reaped it; the
sampler's own CPU, which grows with the wall time, is left out).
"Marginal" is the CPU of a run of ``--n`` nodes less that of a run of ``--k``
(fresh folders), per node of the difference: the fixed cost of a run (the
pool's start, the workers' imports and scenes, the index) cancels out. Every
mode is warmed by one more ``--k`` run first (the pool's forkserver and its
imports, this process's renderer, a cluster's workers), so that what only the
first run of a process pays counts in neither. On free cores throughput is the
cores over it, so it is the figure that survives a shared machine's load;
"whole run" is the n-node run's CPU over its nodes, start-up included. The
client's share ("of which this process") is what a cluster run needs of the
machine the stage runs on. Every figure is the median over the repeats; "vs
local pool" is the median of each repeat's ratio to that repeat's pool.

Panoramas/s is the steady wall rate of the n-node run: the nodes journalled
between the 20th and the 90th percentile of its completions over the time
between them (this process writes the journal in every mode), so neither the
start nor the tail and the index count. The overhead per task is the 1-worker
cluster's time (wall, and marginal CPU) per node less the inline process's,
times the nodes per task, beside the round trip of an empty task on the same
cluster. Bytes per panorama are ``pipeline.compute.Cluster``'s counters for
the n-node run: the shared inputs (pickled, once per worker), the chunks
(pickled) and the results (``dask.sizeof``). Every output folder is checked
byte for byte against the local pool's. Writes ``bench/out/dask.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"
# This file is bench/dask.py: with bench/ on the path, `import dask` (inside distributed) would find it.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
#: The Dask setting that keeps the nanny's MALLOC_TRIM_THRESHOLD_ from the workers (pipeline.compute).
MALLOC = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"
PINNED = {v: "1" for v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in ("journal.jsonl", ".lock")}


class _Clock:
    """When each node's records reached the journal (the client's writer, in every mode)."""

    def __init__(self, stage):
        self.times: list[float] = []
        real = stage.Journal.append

        def append(journal, records):
            real(journal, records)
            self.times.extend(time.perf_counter() for r in records if r.get("kind") == "node")

        stage.Journal.append = append

    def window(self) -> tuple[int, float, float]:
        """Nodes completed between the 20th and the 90th percentile of completions, and when those two were."""
        t = self.times
        a, b = int(0.2 * len(t)), int(0.9 * len(t)) - 1
        return b - a, t[a], t[b]


class _CPU:
    """CPU seconds of this process and every process below it (pool workers, Dask workers), sampled while it runs.

    Each process counts its own CPU and that of its children it has reaped
    (``children_user``, ``children_system``), so a pool worker that exits is
    still counted, by the process that waited for it (this one, or the pool's
    forkserver).
    """

    def __init__(self):
        import psutil

        self._psutil, self._me = psutil, psutil.Process()
        self._stop = threading.Event()
        self._t0, self._c0 = self._tree(), self._cpu(self._me)
        self.timeline: list[tuple[float, float]] = []  # (time, CPU seconds so far, every process)
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    @staticmethod
    def _cpu(proc, reaped: bool = False) -> float:
        t = proc.cpu_times()
        return t.user + t.system + ((t.children_user + t.children_system) if reaped else 0.0)

    def _tree(self) -> float:
        total = 0.0
        for proc in (self._me, *self._me.children(recursive=True)):
            try:
                total += self._cpu(proc, reaped=True)
            except self._psutil.Error:  # gone between listing and reading: its parent counts it once reaped
                pass
        return total

    def _poll(self) -> None:
        while not self._stop.wait(0.1):
            self.timeline.append((time.perf_counter(), self._tree() - self._t0 - time.thread_time()))
        self.own = time.thread_time()  # this sampler's CPU (some ms a sample): not the stage's

    def stop(self) -> tuple[float, float]:
        """CPU seconds since the start, less this sampler's own: every process, and this one alone."""
        self._stop.set()
        self._thread.join()
        time.sleep(0.2)  # the pool's last workers reaped
        return self._tree() - self._t0 - self.own, self._cpu(self._me) - self._c0 - self.own

    def at(self, t: float) -> float:
        """CPU seconds used by ``t`` (interpolated between samples)."""
        import numpy as np

        ts, cs = zip(*self.timeline)
        return float(np.interp(t, ts, cs))


def _run(stage, clock, ctx, label: str, scheduler=None, workers: int = 1) -> dict:
    sample, routes, cfg, graph, tmp = ctx
    out = tmp / label
    shutil.rmtree(out, ignore_errors=True)
    clock.times.clear()
    cpu = _CPU()
    t = time.perf_counter()
    stage.fetch_panoramas(sample, routes, cfg.replace(workers=workers), out_dir=out, graph_dir=graph,
                          scheduler=scheduler)
    wall = time.perf_counter() - t
    total, client = cpu.stop()
    nodes, ta, tb = clock.window()
    return {"wall_s": wall, "panos_per_s": nodes / (tb - ta), "cpu_s": total, "client_cpu_s": client,
            "cpu_s_per_pano": total / len(sample),
            "steady_cpu_s_per_pano": (cpu.at(tb) - cpu.at(ta)) / nodes}


def _local_mode(stage, clock, ctx, label: str, workers: int, k: int) -> dict:
    """Warm up (the pool's forkserver and its imports, this process's renderer), then run k and then n nodes."""
    sample = ctx[0]
    _run(stage, clock, (sample[:k], *ctx[1:]), f"{label}-k", workers=workers)
    k_run = _run(stage, clock, (sample[:k], *ctx[1:]), f"{label}-k", workers=workers)
    return _marginal(k_run, _run(stage, clock, ctx, label, workers=workers), len(sample), k)


def _noop(x):
    return x


def _rss() -> int:
    import psutil

    return psutil.Process().memory_info().rss


def _minflt() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _marginal(k_run: dict, n_run: dict, n: int, k: int) -> dict:
    """``n_run`` with the marginal CPU per panorama of the nodes it has beyond ``k_run``'s."""
    return {**n_run, "marginal_cpu_s_per_pano": (n_run["cpu_s"] - k_run["cpu_s"]) / (n - k),
            "marginal_client_cpu_s_per_pano": (n_run["client_cpu_s"] - k_run["client_cpu_s"]) / (n - k)}


def _dask_mode(stage, compute, clock, workers: int, ctx, k: int, config: dict | None = None) -> dict:
    """Start a LocalCluster of ``workers`` processes (as ``--scheduler local:N`` does), warm it, run k then n nodes.

    ``config``: Dask settings instead of ``compute.LOCAL_CLUSTER_CONFIG``.
    """
    import dask
    import distributed

    t = time.perf_counter()
    with dask.config.set(config or compute.LOCAL_CLUSTER_CONFIG), distributed.LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
            silence_logs=40) as local, distributed.Client(local) as client:
        start_s = time.perf_counter() - t
        cluster = compute.Cluster.attach(client)
        sample = ctx[0]
        warm = _run(stage, clock, (sample[:k], *ctx[1:]), f"dask{workers}-k", cluster)
        k_run = _run(stage, clock, (sample[:k], *ctx[1:]), f"dask{workers}-k", cluster)
        cluster.bytes_shared = cluster.bytes_sent = cluster.bytes_received = cluster.tasks = 0  # the n-node run's
        faults = sum(client.run(_minflt).values())
        res = _marginal(k_run, _run(stage, clock, ctx, f"dask{workers}" + ("-env" if config else ""), cluster),
                        len(sample), k)
        faults = (sum(client.run(_minflt).values()) - faults) / len(sample)
        futures = client.map(_noop, range(200), pure=False)
        t = time.perf_counter()
        client.gather(futures)
        noop_ms = (time.perf_counter() - t) / 200 * 1000
        rss = max(client.run(_rss).values())
        return {**res, "start_s": start_s, "warm_s": warm["wall_s"], "tasks": cluster.tasks, "noop_task_ms": noop_ms,
                "bytes_shared": cluster.bytes_shared, "bytes_sent": cluster.bytes_sent,
                "bytes_received": cluster.bytes_received, "worker_rss_mib": rss / 2**20,
                "worker_page_faults_per_pano": faults}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--region", default=str(ROOT / "data" / "regions" / "helsinki.toml"),
                    help="region TOML whose [panos] settings are used (default: helsinki)")
    ap.add_argument("--graph", help="graph folder (default data/<region>/graph)")
    ap.add_argument("--routes", help="routes.jsonl (default data/<region>/routes.jsonl)")
    ap.add_argument("--n", type=int, default=160, help="nodes in the sample (every j-th planned job)")
    ap.add_argument("--k", type=int, default=32, help="nodes of the short run the marginal CPU subtracts")
    ap.add_argument("--workers", type=int, default=2, help="processes of the local pool and of the bigger cluster")
    ap.add_argument("--repeats", type=int, default=2, help="runs of every mode (the medians are reported)")
    ap.add_argument("--nodes-per-task", type=int, help="nodes a render task (default: the stage's)")
    ap.add_argument("--nanny-default", action="store_true",
                    help="also run the bigger cluster with the Dask nanny's MALLOC_TRIM_THRESHOLD_=65536, which "
                         "--scheduler local:N leaves out")
    args = ap.parse_args(argv)
    os.environ.update(PINNED)
    os.environ.setdefault("TQDM_DISABLE", "1")
    sys.path.insert(0, str(ROOT))
    from pipeline import compute
    from pipeline.artifacts import read_edges, read_nodes, read_routes
    from pipeline.config import dataclass_from_section, load_region
    from pipeline.envgraph import Coverage
    from pipeline.panoramas import _cluster, stage
    from pipeline.panoramas.base import PanosConfig
    from pipeline.panoramas.environment import plan_jobs

    if args.nodes_per_task:
        _cluster.RENDER_NODES_PER_TASK = args.nodes_per_task

    region = load_region(args.region)
    cfg = dataclass_from_section(PanosConfig, region.section("panos"), where=f"{args.region} [panos]")
    graph = Path(args.graph or ROOT / "data" / region.name / "graph")
    routes = read_routes(Path(args.routes or ROOT / "data" / region.name / "routes.jsonl"))
    jobs = plan_jobs(routes, read_nodes(graph), read_edges(graph, columns=("u", "v", "length_m", "bearing_deg")),
                     Coverage(cfg.coverage, cfg.spacing_m, cfg.corridor_m))
    sample = jobs[:: max(1, len(jobs) // args.n)][: args.n]
    runs: dict[str, list[dict]] = {}
    same = {}
    clock = _Clock(stage)
    w = args.workers
    env_label = f"dask {w} workers, the nanny's MALLOC_TRIM_THRESHOLD_"
    with tempfile.TemporaryDirectory(prefix="dask-bench-") as tmp_s:
        tmp = Path(tmp_s)
        ctx = (sample, routes, cfg, graph, tmp)

        def nanny_default() -> dict:
            try:
                return _dask_mode(stage, compute, clock, w, ctx, args.k,
                                  config={**compute.LOCAL_CLUSTER_CONFIG, MALLOC: 65536})
            finally:  # the nanny sets it in this process too: keep it from the other modes' workers
                os.environ.pop("MALLOC_TRIM_THRESHOLD_", None)

        for rep in range(args.repeats):
            order = [("local pool", lambda: _local_mode(stage, clock, ctx, "pool", w, args.k)),
                     ("local, 1 process", lambda: _local_mode(stage, clock, ctx, "inline", 1, args.k)),
                     ("dask 1 worker", lambda: _dask_mode(stage, compute, clock, 1, ctx, args.k)),
                     (f"dask {w} workers", lambda: _dask_mode(stage, compute, clock, w, ctx, args.k))]
            if args.nanny_default:
                order.append((env_label, nanny_default))
            for label, fn in order if rep % 2 == 0 else order[::-1]:  # alternate, so the machine's load evens out
                runs.setdefault(label, []).append({**fn(), "load_avg": os.getloadavg()[0], "repeat": rep})
                print(f"  repeat {rep + 1}: {label}: {json.dumps(runs[label][-1])}", file=sys.stderr)
        ref = _hashes(tmp / "pool")
        for name in ("inline", "dask1", f"dask{w}", f"dask{w}-env"):
            if (tmp / name).exists():
                got = _hashes(tmp / name)
                same[name] = {"files": len(got), "identical": got == ref}

    n, per_task = len(sample), _cluster.RENDER_NODES_PER_TASK
    pool_rate = {r["repeat"]: r["panos_per_s"] for r in runs["local pool"]}
    pool_cpu = statistics.median(r["marginal_cpu_s_per_pano"] for r in runs["local pool"])
    rows = {}
    for label, rs in runs.items():
        row = {key: statistics.median(r[key] for r in rs) for key in rs[0] if isinstance(rs[0][key], (int, float))}
        row["vs_pool"] = statistics.median(r["panos_per_s"] / pool_rate[r["repeat"]] for r in rs)
        row["all_panos_per_s"] = [r["panos_per_s"] for r in rs]
        rows[label] = row
    inline_ms = 1000 / rows["local, 1 process"]["panos_per_s"]
    d1_ms = 1000 / rows["dask 1 worker"]["panos_per_s"]
    dn = rows[f"dask {w} workers"]
    print(f"\n{region.name}: {len(jobs):,} planned nodes; sample {n} nodes "
          f"({sum(len(j.headings) for j in sample)} view sets), {cfg.width} x {cfg.height}, {cfg.view_size} px views; "
          f"steady rate (20th to 90th percentile of completions); medians of {args.repeats} repeats; "
          f"{per_task} nodes a task\n")
    print("| mode | panoramas/s (steady, wall) | vs local pool (same repeat) | CPU ms per panorama, marginal (all "
          "processes) | of which this process (the client) | local pool's CPU / this | CPU ms per panorama, whole run "
          "| run wall (s) | cluster start (s) | bytes per panorama (shared + chunks + results) | worker page faults "
          "per panorama | worker RSS (MiB) | load |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|")
    for label, r in rows.items():
        b = ""
        if "bytes_sent" in r:
            tot = (r["bytes_shared"] + r["bytes_sent"] + r["bytes_received"]) / n
            b = (f"{tot / 1024:,.1f} KiB ({r['bytes_shared'] / n / 1024:,.1f} KiB + {r['bytes_sent'] / n:,.0f} B + "
                 f"{r['bytes_received'] / n / 1024:,.1f} KiB)")
        start = f"{r['start_s']:.1f}" if "start_s" in r else ""
        rss = f"{r['worker_rss_mib']:,.0f}" if "worker_rss_mib" in r else ""
        faults = f"{r['worker_page_faults_per_pano']:,.0f}" if "worker_page_faults_per_pano" in r else ""
        cpu, client = r["marginal_cpu_s_per_pano"], r["marginal_client_cpu_s_per_pano"]
        print(f"| {label} | {r['panos_per_s']:.2f} | {r['vs_pool']:.0%} | {cpu * 1000:.0f} | {client * 1000:.0f} | "
              f"{pool_cpu / cpu:.0%} | {r['cpu_s_per_pano'] * 1000:.0f} | {r['wall_s']:.1f} | {start} | {b} | "
              f"{faults} | {rss} | {r['load_avg']:.1f} |")
    overhead = (d1_ms - inline_ms) * per_task
    cpu_overhead = (rows["dask 1 worker"]["marginal_cpu_s_per_pano"]
                    - rows["local, 1 process"]["marginal_cpu_s_per_pano"]) * per_task * 1000
    print(f"\n{w} workers: {dn['vs_pool']:.0%} of the local pool's steady wall rate, "
          f"{pool_cpu / dn['marginal_cpu_s_per_pano']:.0%} of its CPU efficiency (goal >= 85 %); the client's CPU: "
          f"{dn['marginal_client_cpu_s_per_pano'] * 1000:.1f} ms a panorama; overhead per task (1 worker against one "
          f"local process, {per_task} nodes a task): {overhead:+.1f} ms wall, {cpu_overhead:+.1f} ms CPU; an empty "
          f"task's round trip: {rows['dask 1 worker']['noop_task_ms']:.1f} ms (1 worker), {dn['noop_task_ms']:.1f} ms "
          f"({w}); outputs byte-identical to the local pool's: "
          + ", ".join(f"{k_} {v['identical']} ({v['files']} files)" for k_, v in same.items()))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "dask.json").write_text(json.dumps({
        "region": region.name, "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "python": platform.python_version(), "n": n, "nodes_per_task": per_task, "runs": rows, "all_runs": runs,
        "compare": same, "load_avg": os.getloadavg()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
