"""CPU per ranking pair of this tree against a baseline commit, side by side under gunicorn.

Usage::

    .venv/bin/python bench/request_cpu.py [--baseline HEAD~1] [--db-url URL] [--pairs 800] [--blocks 6]

``bench/load.py`` measures throughput with many clients, where the machine's
other load moves every figure. This isolates what one change does to the cost
of a request: the baseline commit (checked out into a temporary ``git
worktree``) and this tree each run under ``gunicorn -w 1`` on the same
database, each driven by one simulated worker doing ranking pairs (task page
plus answer) with no pause. Blocks of ``--pairs`` alternate between the two
(A B, B A, ...), and for each block the script reads the CPU seconds of the
server's processes, of the local ``postgres`` processes and of the client. It
prints the medians per pair and their ratio.

Both trees must be at the same migration head (one database serves both). The
database is the load test's generated region: a SQLite file by default, or
PostgreSQL at ``--db-url`` (its public schema is dropped and recreated, so
point it at a scratch database, as for ``bench/load.py``).
"""

from __future__ import annotations

import argparse
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import load as L  # noqa: E402  (the load test's region, servers and CPU counters)


def _head(tree: Path) -> str:
    heads = set()
    for f in (tree / "annotation_ui" / "migrations" / "versions").glob("*.py"):
        m = re.search(r'^revision\s*=\s*["\']([^"\']+)', f.read_text(), re.M)
        if m:
            heads.add(m.group(1))
    return max(heads) if heads else ""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--baseline", default="HEAD~1", help="git revision to compare with (default HEAD~1)")
    p.add_argument("--db-url", default=None, help="database for both servers (default: a SQLite file)")
    p.add_argument("--pairs", type=int, default=800, help="pairs per block")
    p.add_argument("--blocks", type=int, default=6, help="blocks per tree, alternating")
    args = p.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="t2n-request-cpu-"))
    base_tree = tmp / "baseline"
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base_tree), args.baseline],
                       check=True)
    except subprocess.CalledProcessError:
        print(f"request_cpu: could not check out --baseline {args.baseline!r}; name a commit of this repository.",
              file=sys.stderr)
        return 2
    servers: dict[str, L.Server] = {}
    try:
        if _head(base_tree) != _head(ROOT):
            print(f"request_cpu: --baseline {args.baseline} is at migration {_head(base_tree)}, this tree at "
                  f"{_head(ROOT)}; both must share one schema. Pick a baseline after the last migration.",
                  file=sys.stderr)
            return 2
        db_url = args.db_url or f"sqlite:///{tmp / 'bench.db'}"
        data = tmp / "data"
        L.make_region(data, n_pairs=20_000, n_routes=40, seed=0)
        L.prepare_db(data, db_url, tmp / "inst", workers_per_item=3)
        env = L.app_env(data, db_url, tmp / "inst")
        for name, tree in (("baseline", base_tree), ("this tree", ROOT)):
            # gunicorn runs from (and imports) that tree
            servers[name] = L.Server("annotation_ui:create_app()", {**env, "PYTHONPATH": str(tree)}, workers=1,
                                     health="/api/health", log_path=tmp / f"{name.replace(' ', '-')}.log", cwd=tree)
        from annotation_ui.simulated.client import SimWorker

        ids = L.sign_in(servers["this tree"].base_url, 2, prefix="sim-cpu-", graph_dir=data / "bench" / "graph", seed=0)
        clients = {}
        for (name, srv), (wid, ticket) in zip(servers.items(), ids):
            clients[name] = SimWorker(srv.base_url, wid, seed=0, fetch_media=False)
            clients[name].ticket = ticket

        def run(name: str, n: int) -> None:
            for _ in range(n):
                if clients[name].take_task("rank") != "stored":
                    raise RuntimeError(f"{name}: a ranking answer was not stored; see {tmp}")

        for name in servers:
            run(name, 200)  # warm up: imports, prepared statements, caches
        pg = db_url.startswith("postgresql")
        res: dict[str, list[tuple[float, float, float]]] = {k: [] for k in servers}
        for b in range(args.blocks):
            for name in (list(servers) if b % 2 == 0 else list(servers)[::-1]):
                s0, p0, c0 = servers[name].cpu_s(), L.postgres_cpu_s() if pg else 0.0, time.process_time()
                run(name, args.pairs)
                s1, p1, c1 = servers[name].cpu_s(), L.postgres_cpu_s() if pg else 0.0, time.process_time()
                res[name].append(tuple(1000 * x / args.pairs for x in (s1 - s0, p1 - p0, c1 - c0)))
        med = {k: [statistics.median(x[i] for x in v) for i in range(3)] for k, v in res.items()}
        print(f"{'':10s} {'app ms/pair':>12s} {'postgres':>9s} {'client':>7s}   (medians of {args.blocks} blocks "
              f"of {args.pairs} pairs; db {'postgresql' if pg else 'sqlite'})")
        for name, (app_ms, pg_ms, cl_ms) in med.items():
            print(f"{name:10s} {app_ms:12.2f} {pg_ms:9.2f} {cl_ms:7.2f}   per block: "
                  + ", ".join(f"{x[0]:.2f}" for x in res[name]))
        b_app, t_app = med["baseline"][0], med["this tree"][0]
        print(f"this tree / baseline, app CPU per pair: {t_app / b_app:.2f}"
              + (f"; app + postgres: {(t_app + med['this tree'][1]) / (b_app + med['baseline'][1]):.2f}" if pg else ""))
        return 0
    finally:
        for srv in servers.values():
            srv.stop()
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base_tree)], check=False)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
