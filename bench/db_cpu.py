"""Database CPU per ranking pair over time: the app in-process, several clients, no HTTP.

Usage::

    BENCH_PG_URL=postgresql+psycopg://... .venv/bin/python bench/db_cpu.py [--pairs 8000] [--clients 8] [--block 1000]

``bench/load.py`` measures the app under gunicorn; this isolates what the
database itself costs per pair. It generates the load test's region, publishes
it into the database at ``--db-url`` (default ``$BENCH_PG_URL``; the public
schema is dropped and recreated, so point it at a scratch database), signs in
``--clients`` simulated workers and lets each answer ranking pairs through the
Flask test client in its own thread. Every ``--block`` pairs it prints the
CPU seconds of all local ``postgres`` processes (autovacuum and the WAL writer
included) per pair, and the rate. A SQLite URL works too; it then shows the
rate alone.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import load as L  # noqa: E402  (the load test's region, sign-in and CPU counters)

_INPUT = re.compile(r'<input[^>]*name="([^"]+)"[^>]*value="([^"]*)"')


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--db-url", default=os.environ.get("BENCH_PG_URL", L.DEFAULT_PG_URL))
    p.add_argument("--pairs", type=int, default=8000)
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--block", type=int, default=1000, help="print a line every this many pairs")
    args = p.parse_args(argv)
    if args.db_url.startswith("postgresql") and (why := L.pg_available(args.db_url)):
        print(f"PostgreSQL at {args.db_url.split('@')[-1]} is not reachable ({why}).", file=sys.stderr)
        return 2

    from werkzeug.serving import make_server

    tmp = Path(tempfile.mkdtemp(prefix="t2n-dbcpu-"))
    data = tmp / "data"
    L.make_region(data, n_pairs=20_000, n_routes=40, seed=0)
    inst = tmp / "inst"
    L.prepare_db(data, args.db_url, inst, workers_per_item=3)
    os.environ.update(L.app_env(data, args.db_url, inst))
    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    from annotation_ui import create_app

    app = create_app()
    srv = make_server("127.0.0.1", 0, app, threaded=True)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    ids = L.sign_in(f"http://127.0.0.1:{srv.server_port}", args.clients, prefix="sim-cpu-",
                    graph_dir=data / "bench" / "graph", seed=0)
    srv.shutdown()

    done, lock, stop = [0], threading.Lock(), threading.Event()

    def loop(ticket: str) -> None:
        c = app.test_client()
        path = c.get(f"/w/{ticket}/next/rank").headers["Location"]
        while not stop.is_set():
            html = c.get(path).get_data(as_text=True)
            form = html[html.index('id="rank-form"'):]
            fields = dict(_INPUT.findall(form[:form.index("</form>")]))
            fields["choice"] = "left"
            r = c.post(path, data=fields)
            if r.status_code not in (302, 303) or "/task/" not in r.headers.get("Location", ""):
                return  # nothing left for this worker
            path = r.headers["Location"]
            with lock:
                done[0] += 1

    threads = [threading.Thread(target=loop, args=(t,), daemon=True) for _, t in ids]
    for t in threads:
        t.start()
    last_n, last_cpu, last_t = 0, L.postgres_cpu_s(), time.time()
    while done[0] < args.pairs and any(t.is_alive() for t in threads):
        time.sleep(0.2)
        if done[0] - last_n >= args.block:
            n, cpu, now = done[0], L.postgres_cpu_s(), time.time()
            print(f"pairs {n:7,}: database CPU {1000 * (cpu - last_cpu) / (n - last_n):.2f} ms/pair, "
                  f"{(n - last_n) / (now - last_t):.0f} pairs/s", flush=True)
            last_n, last_cpu, last_t = n, cpu, now
    stop.set()
    for t in threads:
        t.join()
    app.extensions["t2n_db"]["engine"].dispose()
    return 0


if __name__ == "__main__":
    sys.exit(main())
