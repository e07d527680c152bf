"""Import and publish speed: the load test's generated region into SQLite and PostgreSQL.

Usage::

    BENCH_PG_URL=postgresql+psycopg://... .venv/bin/python bench/import_speed.py \
        [--pairs 20000] [--routes 240] [--repeat 3]

Generates the region of ``bench/load.py`` (``--pairs`` ranking pairs, ``--routes``
routes, small JPEGs), then times ``prepare_db`` (Alembic schema, import of every
item, publish of 3 slots per item) on a fresh SQLite file and on the scratch
PostgreSQL database (its public schema is dropped and recreated). Prints the
median of ``--repeat`` runs per database. To compare two commits, run it on each.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import load as L  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pg-url", default=os.environ.get("BENCH_PG_URL", L.DEFAULT_PG_URL))
    p.add_argument("--pairs", type=int, default=20_000)
    p.add_argument("--routes", type=int, default=240)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="t2n-import-"))
    data = tmp / "data"
    L.make_region(data, n_pairs=args.pairs, n_routes=args.routes, seed=0)
    urls = {"sqlite": None}
    why = L.pg_available(args.pg_url)
    if why:
        print(f"PostgreSQL at {args.pg_url.split('@')[-1]} is not reachable ({why}); SQLite only.", flush=True)
    else:
        urls["postgres"] = args.pg_url
    for name, url in urls.items():
        times = []
        for k in range(args.repeat):
            db_url = url or f"sqlite:///{tmp / f'import-{k}.db'}"
            t = time.perf_counter()
            L.prepare_db(data, db_url, tmp / f"inst-{name}-{k}", workers_per_item=3)
            times.append(time.perf_counter() - t)
        print(f"{name}: import + publish of {args.pairs:,} pairs and {args.routes:,} routes, median "
              f"{statistics.median(times):.1f} s ({', '.join(f'{x:.1f}' for x in times)})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
