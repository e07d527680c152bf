"""The simulated crowd pass through the app on PostgreSQL: this working tree beside a baseline git ref.

    BENCH_PG_URL=postgresql+psycopg://postgres:postgres@127.0.0.1:5432/postgres \\
    .venv/bin/python bench/crowd_pass.py --from bench/out/paper_scale/0.125 [--region sf-paper] [--routes 200]
        [--baseline HEAD] [--set follow_share=0.2] [--repeats 1] [--out bench/out/crowd_pass.json]

``--from`` is a data folder a paper-scale fraction (``bench/paper_scale.py``) or
``make demo`` built, holding ``<region>/`` with its graph, panoramas, routes and
landmarks, and ``regions/<region>.toml``. A scratch data folder is made with the
first ``--routes`` routes and their landmarks (the graph, panoramas and ranker
are linked, read only), then, for each side, a fresh PostgreSQL database on
``$BENCH_PG_URL``'s server: ``python -m annotation_ui import --publish`` and
``python -m annotation_ui.simulated --through-app`` (what ``make demo`` and the
harness run), timed as processes (wall, and CPU of the process and every child:
the forked servers count). The baseline is the committed tree at ``--baseline``
(a ``git worktree``), run with the same interpreter, data, seed and server,
interleaved with this tree ``--repeats`` times; medians and ratios are reported.
``--set KEY=VALUE`` adds ``[crowd]`` settings to the scratch region TOML for
both sides; a baseline older than the ``[crowd]`` section ignores it (so
``--set follow_share=0.2`` compares the paper preset's pass with the old one
that followed every route; leave it out for a like-for-like run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def scratch_region(src: Path, region: str, n_routes: int, dst: Path, crowd: dict[str, str]) -> str:
    """Make ``dst`` a data folder holding the first ``n_routes`` routes of ``src/<region>``; return its region name."""
    name = "crowdbench"
    s, d = src / region, dst / name
    (d / "crowd").mkdir(parents=True)
    for sub in ("graph", "panos", "osm", "ranker", "pairs", "secrets"):
        if (s / sub).exists():
            (d / sub).symlink_to((s / sub).resolve())
    routes = (s / "routes.jsonl").read_text().splitlines()[:n_routes]
    (d / "routes.jsonl").write_text("\n".join(routes) + "\n")
    ids = {json.loads(line)["route_id"] for line in routes}
    marks = [line for line in (s / "landmarks.jsonl").read_text().splitlines() if json.loads(line)["route_id"] in ids]
    (d / "landmarks.jsonl").write_text("\n".join(marks) + "\n")
    toml = (src / "regions" / f"{region}.toml").read_text()
    toml = toml.replace(f'name = "{region}"', f'name = "{name}"', 1)
    if crowd:
        toml += "\n[crowd]\n" + "".join(f"{k} = {v}\n" for k, v in crowd.items())
    (dst / "regions").mkdir()
    (dst / "regions" / f"{name}.toml").write_text(toml)
    (dst / "instance").mkdir()
    (dst / "instance" / "config.py").write_text("WORKERS_PER_ITEM = 1\n")
    return name


def _psql(server_url: str, sql: str) -> None:
    import sqlalchemy as sa  # noqa: PLC0415  (only when a database is made)

    eng = sa.create_engine(server_url, isolation_level="AUTOCOMMIT")
    try:
        with eng.connect() as c:
            c.execute(sa.text(sql))
    finally:
        eng.dispose()


def timed(argv: list[str], *, cwd: Path, env: dict, log) -> dict:
    """Run ``argv``; return its wall and CPU seconds (RUSAGE_CHILDREN delta) and exit code."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    rc = subprocess.run(argv, cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT, check=False).returncode
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"rc": rc, "wall_s": wall, "cpu_s": cpu}


def one_side(tree: Path, data: Path, name: str, server_url: str, tag: str, log_dir: Path) -> dict:
    """Import, publish and run the crowd pass with the code of ``tree`` on a fresh database; return the timings."""
    dbname = f"crowdbench_{tag}_{os.getpid()}"
    _psql(server_url, f"DROP DATABASE IF EXISTS {dbname}")
    _psql(server_url, f"CREATE DATABASE {dbname}")
    base, _, _ = server_url.rpartition("/")
    crowd = data / name / "crowd"
    shutil.rmtree(crowd, ignore_errors=True)
    crowd.mkdir()
    env = {**os.environ, "TALK2NAV_DATA": str(data), "DATA_DIR": str(data), "DATABASE_URL": f"{base}/{dbname}",
           "ANNOTATION_UI_INSTANCE": str(data / "instance"), "REGION": name, "TQDM_DISABLE": "1",
           "PYTHONPATH": str(tree)}
    try:
        with open(log_dir / f"{tag}.log", "w") as log:
            imp = timed([PY, "-m", "annotation_ui", "import", "--region", name, "--publish"], cwd=tree, env=env,
                        log=log)
            run = timed([PY, "-m", "annotation_ui.simulated", "--region", name, "--through-app", "--out",
                         str(crowd) + "/"], cwd=tree, env=env, log=log)
        lines = (crowd / "follows.jsonl").read_text().splitlines() if (crowd / "follows.jsonl").exists() else []
        descs = (crowd / "descriptions.jsonl").read_text().splitlines() if (crowd / "descriptions.jsonl").exists() \
            else []
        return {"import": imp, "crowd": run, "descriptions": len(descs), "walks": len(lines)}
    finally:
        _psql(server_url, f"DROP DATABASE IF EXISTS {dbname}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--from", dest="src", required=True, type=Path, help="a data folder holding <region>/ and regions/")
    p.add_argument("--region", default="sf-paper")
    p.add_argument("--routes", type=int, default=200)
    p.add_argument("--baseline", default="HEAD", help="git ref of the baseline tree")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a [crowd] setting, both sides")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "crowd_pass.json")
    args = p.parse_args(argv)
    server_url = os.environ.get("BENCH_PG_URL")
    if not server_url:
        print("error: set BENCH_PG_URL to a PostgreSQL URL whose user may create databases.", file=sys.stderr)
        return 2
    if not (args.src / args.region / "landmarks.jsonl").exists():
        print(f"error: --from {str(args.src)!r} holds no {args.region}/landmarks.jsonl; build it first "
              "(bench/paper_scale.py --stop-after landmarks).", file=sys.stderr)
        return 2
    crowd = dict(kv.split("=", 1) for kv in args.set)
    with tempfile.TemporaryDirectory(prefix="crowdbench-") as tmp:
        tmp = Path(tmp)
        wt = tmp / "baseline"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(wt), args.baseline], cwd=ROOT, check=True)
        try:
            data = tmp / "data"
            name = scratch_region(args.src, args.region, args.routes, data, crowd)
            rows = {"baseline": [], "this tree": []}
            for i in range(args.repeats):
                for side, tree in (("baseline", wt), ("this tree", ROOT)):
                    r = one_side(tree, data, name, server_url, f"{side.replace(' ', '_')}_{i}", tmp)
                    rows[side].append(r)
                    print(f"{side:<10} import {r['import']['wall_s']:6.1f} s  crowd {r['crowd']['wall_s']:7.1f} s wall "
                          f"{r['crowd']['cpu_s']:7.1f} s CPU  ({r['descriptions']} descriptions, {r['walks']} walks, "
                          f"exit {r['crowd']['rc']})", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(wt)], cwd=ROOT, check=False)

    def med(side: str, stage: str, key: str) -> float:
        return statistics.median(r[stage][key] for r in rows[side])

    summary = {"routes": args.routes, "baseline": args.baseline, "set": crowd, "repeats": args.repeats,
               "machine": f"{platform.node()} ({os.cpu_count()} CPUs), Python {platform.python_version()}",
               "rows": rows,
               "median": {s: {st: {k: med(s, st, k) for k in ("wall_s", "cpu_s")} for st in ("import", "crowd")}
                          for s in rows}}
    b, t = summary["median"]["baseline"]["crowd"], summary["median"]["this tree"]["crowd"]
    summary["ratio_wall"] = b["wall_s"] / t["wall_s"]
    summary["per_route_s"] = {s: summary["median"][s]["crowd"]["wall_s"] / args.routes for s in rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2))
    print(f"crowd pass on {args.routes} routes: baseline {b['wall_s']:.1f} s wall / {b['cpu_s']:.1f} s CPU, this tree "
          f"{t['wall_s']:.1f} s / {t['cpu_s']:.1f} s: {summary['ratio_wall']:.2f}x (medians of {args.repeats}) "
          f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
