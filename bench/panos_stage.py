"""Benchmark the ``panos`` stage with the render provider on a sample of a region's real jobs, beside a baseline tree.

    .venv/bin/python bench/panos_stage.py --region data/regions/sf-prof.toml [--n 120] \\
        [--baseline /tmp/wt-old] [--repeats 2]

It plans the region's jobs exactly as the stage does (``[panos] coverage`` and
``spacing_m`` over the region's graph and routes: every environment node, each
with its whole-degree route headings), takes every k-th of them (``--n``, so
the sample has the full plan's mix of headings per node), and runs
``stage.fetch_panoramas`` on them in one process (``workers = 1``, threads
pinned to one: the figures are per core) into a scratch folder. Per run it
reports the scene build and first render (kernel compile / cache load), the
per-node time of the fetch loop (render, views, JPEG encode and write,
journal), and the stage's closing ``write_outputs`` (index, sequences of every
route, missing list; its cost grows with the routes, not the sample).

With ``--baseline DIR`` (a checkout of an older commit, e.g. ``git worktree add
/tmp/wt-old HEAD`` before the change, with ``.venv`` linked in) each repeat runs
the baseline and this tree back to back on the same jobs, and the two output
folders are compared file by file (sha256 of every panorama and view).

The projection for the whole stage is ``jobs x per-node CPU time / workers +
write_outputs`` with ``--workers`` (default 2, this machine's cores), an ideal
that assumes the cores are free (CPU time, not wall time, so that other work on
a shared machine inflates it less). Writes ``bench/out/panos_stage.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"
PINNED = {v: "1" for v in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


def _child(args: argparse.Namespace) -> None:
    """Run the sample in the tree ``args.child`` and print one JSON line of timings."""
    sys.path.insert(0, str(Path(args.child).resolve()))
    import pipeline.panoramas.stage as stage
    from pipeline.artifacts import read_edges, read_nodes, read_routes
    from pipeline.config import dataclass_from_section, load_region
    from pipeline.envgraph import Coverage
    from pipeline.panoramas.base import PanoRequest, PanosConfig
    from pipeline.panoramas.environment import plan_jobs
    from pipeline.panoramas.registry import get_provider

    assert Path(stage.__file__).resolve().is_relative_to(Path(args.child).resolve()), stage.__file__
    region = load_region(args.region)
    cfg = dataclass_from_section(PanosConfig, region.section("panos"), where=f"{args.region} [panos]")
    cfg = cfg.replace(workers=1)
    graph, routes_path = Path(args.graph), Path(args.routes)
    routes = read_routes(routes_path)
    nodes = read_nodes(graph)
    edges = read_edges(graph, columns=("u", "v", "length_m", "bearing_deg"))
    jobs = plan_jobs(routes, nodes, edges, Coverage(cfg.coverage, cfg.spacing_m, cfg.corridor_m))
    sample = jobs[:: max(1, len(jobs) // args.n)][: args.n]

    t = time.perf_counter()
    provider = get_provider(cfg.provider, cfg, graph)
    provider.preflight(None)
    scene_s = time.perf_counter() - t
    t = time.perf_counter()
    j = sample[0]
    image = provider.fetch(PanoRequest(j.node_id, j.lat, j.lon, 0.0)).image
    if hasattr(stage, "cut_views"):  # compile (or load) the view kernel outside the timed loop
        stage.cut_views(image, 0.0, 90.0, fov_deg=cfg.view_fov_deg, size=cfg.view_size)
    first_s = time.perf_counter() - t

    closing, closing_cpu = [], []
    real_write_outputs = stage.write_outputs

    def timed_write_outputs(*a, **k):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            return real_write_outputs(*a, **k)
        finally:
            closing.append(time.perf_counter() - t0)
            closing_cpu.append(time.process_time() - c0)

    stage.write_outputs = timed_write_outputs
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    t, c = time.perf_counter(), time.process_time()
    counts = stage.fetch_panoramas(sample, routes, cfg, out_dir=out, provider=provider)
    total, total_cpu = time.perf_counter() - t, time.process_time() - c
    print(json.dumps({
        "tree": str(args.child), "jobs": len(jobs), "job_headings": sum(len(x.headings) for x in jobs),
        "sample": len(sample), "sample_headings": sum(len(x.headings) for x in sample), "written": counts["written"],
        "scene_s": scene_s, "first_render_s": first_s, "write_outputs_s": sum(closing),
        "per_node_s": (total - sum(closing)) / len(sample), "routes": len(routes),
        "per_node_cpu_s": (total_cpu - sum(closing_cpu)) / len(sample),
    }))


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((folder / "images").rglob("*")) if p.is_file()}


def _run(tree: Path, args: argparse.Namespace, out: Path) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(tree), "--out", str(out),
           "--region", args.region, "--graph", args.graph, "--routes", args.routes, "--n", str(args.n)]
    res = subprocess.run(cmd, env={**os.environ, **PINNED}, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"{tree}: the sample run failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--region", required=True, help="region TOML whose [panos] settings are used")
    ap.add_argument("--graph", help="graph folder (default data/<region>/graph)")
    ap.add_argument("--routes", help="routes.jsonl (default data/<region>/routes.jsonl)")
    ap.add_argument("--n", type=int, default=120, help="nodes in the sample (every k-th planned job)")
    ap.add_argument("--baseline", help="a checkout of the code to compare with (run first in each repeat)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2, help="worker processes assumed for the projection")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        _child(args)
        return 0
    sys.path.insert(0, str(ROOT))
    from pipeline.config import load_region

    name = load_region(args.region).name
    args.graph = args.graph or str(ROOT / "data" / name / "graph")
    args.routes = args.routes or str(ROOT / "data" / name / "routes.jsonl")
    trees = ([("baseline", Path(args.baseline))] if args.baseline else []) + [("this tree", ROOT)]
    runs: dict[str, list[dict]] = {label: [] for label, _ in trees}
    same = None
    with tempfile.TemporaryDirectory(prefix="panos-bench-") as tmp:
        for _ in range(args.repeats):
            for label, tree in trees:
                runs[label].append(_run(tree, args, Path(tmp) / label.replace(" ", "-")))
        if args.baseline:
            a, b = (_hashes(Path(tmp) / label.replace(" ", "-")) for label, _ in trees)
            same = {"files": len(b), "identical": a == b,
                    "differing": sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))[:10]}

    first = runs[trees[-1][0]][0]
    jobs, heads = first["jobs"], first["job_headings"]
    print(f"{name}: {jobs:,} panorama nodes, {heads:,} view sets, {first['routes']:,} routes; sample of "
          f"{first['sample']} nodes ({first['sample_headings']} view sets), one process, best of {args.repeats}\n")
    print("| code | per node, wall (ms) | per node, CPU (ms) | scene build (s) | first render (s) | write_outputs (s) "
          f"| projected stage, {args.workers} workers, from CPU time (s) |")
    print("|---|---|---|---|---|---|---|")
    summary = {}
    for label, _ in trees:
        best = min(runs[label], key=lambda r: r["per_node_s"])
        wo = min(r["write_outputs_s"] for r in runs[label])
        cpu = min(r["per_node_cpu_s"] for r in runs[label])
        proj = jobs * cpu / args.workers + wo + best["scene_s"] + best["first_render_s"]
        summary[label] = {**best, "write_outputs_s": wo, "per_node_cpu_s": cpu, "projected_s": proj,
                          "all_per_node_s": [r["per_node_s"] for r in runs[label]]}
        print(f"| {label} | {best['per_node_s'] * 1000:.1f} | {cpu * 1000:.1f} | {best['scene_s']:.2f} | "
              f"{best['first_render_s']:.2f} | "
              f"{wo:.2f} | {proj:.0f} ({proj / 60:.1f} min) |")
    if args.baseline:
        b, n = summary["baseline"], summary["this tree"]
        print(f"\nper node: {b['per_node_s'] / n['per_node_s']:.2f}x faster (wall), "
              f"{b['per_node_cpu_s'] / n['per_node_cpu_s']:.2f}x (CPU); projected stage "
              f"{b['projected_s'] / n['projected_s']:.2f}x; images byte-identical to the baseline: "
              f"{same['identical']} ({same['files']:,} files)")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "panos_stage.json").write_text(json.dumps({
        "region": name, "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "python": platform.python_version(), "runs": summary, "compare": same,
        "load_avg": os.getloadavg()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
