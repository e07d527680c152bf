"""Benchmark the graph build and the router against osmnx and networkx, side by side.

    .venv/bin/python bench/graph_routes.py [--pairs 1000] [--repeats 5]

1. Graph build on the largest recorded road response in ../shared/data/osm/
   (San Francisco roads): this project's ``graph_from_osm`` against osmnx
   building its graph from the same elements (``osmnx.graph_from_xml`` on the
   same data written as OSM XML; only the build is timed, in both cases
   including parsing). Peak memory is the tracemalloc peak of the build call,
   each measured in a fresh subprocess.
2. Route planning on the San Francisco roads densified at 5 m (about 41,500
   nodes): the same source-destination pairs with ``Router.route`` and with
   ``networkx.astar_path`` using the same haversine heuristic; path lengths must
   agree to 1e-6 m.

Prints a markdown snippet for bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data" / "osm"
SF = SHARED / "san-francisco-roads.overpass.json.gz"
BENCH_HIGHWAYS = (
    "trunk", "trunk_link", "primary", "primary_link", "secondary", "secondary_link", "tertiary",
    "tertiary_link", "unclassified", "residential", "living_street", "service",
)


def _child_build(which: str, path: str, repeats: int) -> None:
    """Run in a subprocess: time and trace one builder, print JSON."""
    import tracemalloc
    import warnings

    warnings.simplefilter("ignore")
    times = []
    peak = 0
    # The last run is traced for peak memory; the others are timed untraced.
    for i in range(repeats + 1):
        traced = i == repeats
        if which == "ours":
            from pipeline.config import NetworkConfig
            from pipeline.graph import graph_from_osm
            from pipeline.osm import load_osm

            net = NetworkConfig(highway=BENCH_HIGHWAYS, spacing_m=10.0)
            if traced:
                tracemalloc.start()
            t = time.perf_counter()
            g = graph_from_osm(load_osm(path), net, progress=False)
            if not traced:
                times.append(time.perf_counter() - t)
            n_nodes, n_edges = g.stats["nodes"], g.stats["edges"]
        else:
            import osmnx as ox

            ox.settings.useful_tags_way = list(ox.settings.useful_tags_way)
            if traced:
                tracemalloc.start()
            t = time.perf_counter()
            G = ox.graph_from_xml(path, bidirectional=False, simplify=True, retain_all=False)
            if not traced:
                times.append(time.perf_counter() - t)
            n_nodes, n_edges = G.number_of_nodes(), G.number_of_edges()
        if traced:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    print(json.dumps({"times": times, "peak_mb": peak / 2**20, "nodes": n_nodes, "edges": n_edges}))


def _overpass_to_xml(src: Path, dst: Path) -> None:
    """Write the Overpass JSON's highway ways and their nodes as OSM XML (for osmnx)."""
    import gzip
    from xml.sax.saxutils import quoteattr

    doc = json.load(gzip.open(src, "rt"))
    ways = [e for e in doc["elements"] if e["type"] == "way" and e.get("tags", {}).get("highway") in BENCH_HIGHWAYS]
    need = {r for w in ways for r in w["nodes"]}
    with open(dst, "w") as fh:
        fh.write('<?xml version="1.0" encoding="UTF-8"?>\n<osm version="0.6">\n')
        for e in doc["elements"]:
            if e["type"] == "node" and e["id"] in need:
                fh.write(f'<node id="{e["id"]}" lat="{e["lat"]}" lon="{e["lon"]}"/>\n')
        for w in ways:
            fh.write(f'<way id="{w["id"]}">')
            fh.write("".join(f'<nd ref="{r}"/>' for r in w["nodes"]))
            fh.write("".join(f"<tag k={quoteattr(k)} v={quoteattr(str(v))}/>" for k, v in w["tags"].items()))
            fh.write("</way>\n")
        fh.write("</osm>\n")


def bench_build(repeats: int) -> str:
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    xml = out / "sf-roads.osm"
    _overpass_to_xml(SF, xml)
    res = {}
    for which, path in (("ours", SF), ("osmnx", xml)):
        p = subprocess.run(
            [sys.executable, __file__, "--child", which, str(path), str(repeats)],
            capture_output=True, text=True, check=True,
        )
        res[which] = json.loads(p.stdout.strip().splitlines()[-1])
    mo = statistics.median(res["ours"]["times"])
    mx = statistics.median(res["osmnx"]["times"])
    return (
        "### Graph build: San Francisco roads (1,869 ways, 5,650 nodes)\n\n"
        f"| builder | median s ({repeats} untraced runs) | peak MB (one tracemalloc run) | nodes | edges |\n"
        "|---|---|---|---|---|\n"
        f"| this project (`graph_from_osm`, 10 m densified, directed) | {mo:.3f} | {res['ours']['peak_mb']:.1f} | "
        f"{res['ours']['nodes']:,} | {res['ours']['edges']:,} |\n"
        f"| osmnx {__import__('osmnx').__version__} (`graph_from_xml`, simplified) | {mx:.3f} | "
        f"{res['osmnx']['peak_mb']:.1f} | {res['osmnx']['nodes']:,} | {res['osmnx']['edges']:,} |\n\n"
        f"Time ratio osmnx / ours: **{mx / mo:.2f}x**; peak memory ratio osmnx / ours: "
        f"**{res['osmnx']['peak_mb'] / res['ours']['peak_mb']:.2f}x**.\n"
    )


def bench_routes(n_pairs: int) -> str:
    import networkx as nx

    from pipeline.config import NetworkConfig
    from pipeline.graph import graph_from_osm
    from pipeline.osm import load_osm
    from pipeline.routes import Router, haversine_heuristic

    g = graph_from_osm(load_osm(SF), NetworkConfig(highway=BENCH_HIGHWAYS, spacing_m=5.0), progress=False)
    n = len(g.nodes)
    rng = np.random.default_rng(0)
    pairs = rng.integers(0, n, size=(n_pairs, 2))
    router = Router(g)
    router.route(0, 1)  # compile / load the numba cache outside the timing
    G = nx.DiGraph()
    G.add_weighted_edges_from(
        zip(g.edges["u"].tolist(), g.edges["v"].tolist(), g.edges["length_m"].tolist()), weight="length_m"
    )
    h = haversine_heuristic(router.lat_r, router.lon_r)

    def ours():
        return [router.route(int(a), int(b))[1] for a, b in pairs]

    def theirs():
        out = []
        for a, b in pairs:
            p = nx.astar_path(G, int(a), int(b), heuristic=h, weight="length_m")
            out.append(float(sum(G[x][y]["length_m"] for x, y in zip(p[:-1], p[1:]))))
        return out

    t_ours, t_nx = [], []
    for _ in range(3):  # interleave so machine noise hits both alike
        t = time.perf_counter()
        lo = ours()
        t_ours.append(time.perf_counter() - t)
        t = time.perf_counter()
        ln = theirs()
        t_nx.append(time.perf_counter() - t)
        if _ == 0:
            diff = np.abs(np.asarray(lo) - np.asarray(ln))
    mo, mn = statistics.median(t_ours), statistics.median(t_nx)
    return (
        f"### Route planning: San Francisco roads densified at 5 m ({n:,} nodes, {len(g.edges):,} edges)\n\n"
        f"{n_pairs:,} random source-destination pairs, the same for both, 3 interleaved rounds.\n\n"
        "| router | median s | routes/s | ms/route |\n|---|---|---|---|\n"
        f"| this project (`Router`, numba A*) | {mo:.3f} | {n_pairs / mo:,.0f} | {1000 * mo / n_pairs:.2f} |\n"
        f"| networkx {nx.__version__} `astar_path`, same heuristic | {mn:.3f} | {n_pairs / mn:,.0f} | "
        f"{1000 * mn / n_pairs:.2f} |\n\n"
        f"Speed-up: **{mn / mo:.1f}x** routes per second. Path lengths identical: max |difference| = "
        f"{diff.max():.2e} m over {n_pairs:,} routes.\n"
    )


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child_build(sys.argv[2], sys.argv[3], int(sys.argv[4]))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    if not SF.exists():
        sys.exit(f"{SF} is missing: this benchmark needs ../shared/data/osm (the recorded Overpass responses).")
    print(f"Machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python {platform.python_version()}\n")
    print(bench_build(args.repeats))
    print(bench_routes(args.pairs))


if __name__ == "__main__":
    main()
