"""Sample long navigation routes (paper section 3.1, "Path Generation").

K-means (k = 5) runs on the node coordinates; a source and a destination are
drawn from two different clusters so they are not too close, and the route is
the A* shortest path between them on the directed city graph, with the
great-circle distance to the goal as the (admissible, consistent) heuristic.
"""

from __future__ import annotations

import argparse
import logging
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from core.errors import ConfigError, GraphTooSmallError
from core.geo import EARTH_RADIUS_M, LocalProjection
from core.io import write_jsonl
from .config import RoutesConfig
from .graph import CityGraph

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- A*


class Router:
    """A* shortest paths on a city graph, compiled with numba.

    The graph is held as CSR arrays; one query touches only the nodes A*
    expands, so thousands of routes per second are possible on a city graph.
    """

    def __init__(self, graph: CityGraph):
        from navigation._astar import astar  # numba compiles (and caches) on first use

        self._astar = astar
        self.indptr, self.indices, self.weights = graph.csr()
        self.weights = np.ascontiguousarray(self.weights, dtype=np.float64)
        self.lat_r = np.radians(graph.nodes["lat"].to_numpy(dtype=np.float64))
        self.lon_r = np.radians(graph.nodes["lon"].to_numpy(dtype=np.float64))
        self.coslat = np.cos(self.lat_r)
        n = len(self.lat_r)
        self._g = np.zeros(n, dtype=np.float64)
        self._parent = np.zeros(n, dtype=np.int64)
        self._stamp = np.zeros(n, dtype=np.int64)
        self._closed = np.zeros(n, dtype=np.int64)
        self._tag = 0

    def route(self, src: int, dst: int) -> tuple[list[int], float] | None:
        """Return (nodes, length_m) of the shortest path, or None if unreachable."""
        self._tag += 1
        d = self._astar(
            self.indptr, self.indices, self.weights, self.lat_r, self.lon_r, self.coslat,
            int(src), int(dst), self._g, self._parent, self._stamp, self._closed, self._tag,
        )
        if d < 0:
            return None
        path = [int(dst)]
        parent = self._parent
        while path[-1] != src:
            path.append(int(parent[path[-1]]))
        path.reverse()
        return path, float(d)


def haversine_heuristic(lat_r: np.ndarray, lon_r: np.ndarray):
    """Return ``h(a, b)`` in metres for networkx-style A* (used by tests and the benchmark)."""
    import math

    cos = np.cos(lat_r)

    def h(a, b):
        dlat = lat_r[b] - lat_r[a]
        dlon = lon_r[b] - lon_r[a]
        x = math.sin(dlat * 0.5) ** 2 + cos[a] * cos[b] * math.sin(dlon * 0.5) ** 2
        return 2.0 * EARTH_RADIUS_M * math.asin(math.sqrt(min(1.0, x)))

    return h


# --------------------------------------------------------------------------- sampling


def cluster_nodes(graph: CityGraph, k: int, seed: int) -> np.ndarray:
    """Return the K-means cluster label of every node (on local metric coordinates)."""
    import warnings

    from sklearn.cluster import KMeans

    lat = graph.nodes["lat"].to_numpy()
    lon = graph.nodes["lon"].to_numpy()
    if len(lat) < k:
        msg = f"The graph has {len(lat):,} nodes, fewer than k_clusters = {k}; use a larger region."
        raise GraphTooSmallError(msg)
    x, y = LocalProjection(lat.mean(), lon.mean()).to_xy(lat, lon)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        km = KMeans(n_clusters=k, random_state=seed, n_init=10).fit(np.column_stack([x, y]))
    return km.labels_.astype(np.int64)


def sample_routes(
    graph: CityGraph, n: int, *, settings: RoutesConfig = RoutesConfig(), region: str = "region", progress: bool = True
) -> tuple[list[dict], np.ndarray, dict]:
    """Sample ``n`` distinct routes; return (routes, cluster labels, rejection counts)."""
    from tqdm import tqdm

    s = settings
    labels = cluster_nodes(graph, s.k_clusters, s.seed)
    members = [np.flatnonzero(labels == c) for c in range(s.k_clusters)]
    router = Router(graph)
    lat = graph.nodes["lat"].to_numpy()
    lon = graph.nodes["lon"].to_numpy()
    is_inter = graph.nodes["is_intersection"].to_numpy()
    edge_bearing = {
        (int(a), int(b)): float(br)
        for a, b, br in zip(graph.edges["u"].to_numpy(), graph.edges["v"].to_numpy(), graph.edges["bearing_deg"].to_numpy())
    }
    ext = LocalProjection(lat.mean(), lon.mean()).to_xy(lat, lon)
    diag = float(np.hypot(np.ptp(ext[0]), np.ptp(ext[1])))

    rng = np.random.default_rng(s.seed)
    routes: list[dict] = []
    seen_seq: set[tuple[int, ...]] = set()
    seen_pair: set[tuple[int, int]] = set()
    reasons: Counter = Counter()
    longest = 0.0
    max_attempts = s.max_attempts_per_route * n
    attempts = 0
    last_found = 0
    # Stop early when new routes have stopped turning up: the graph has no more to give.
    stall_limit = max(10 * s.max_attempts_per_route, 2_000)
    bar = tqdm(total=n, desc="routes", unit="route", disable=not progress, leave=False)
    while len(routes) < n and attempts < max_attempts and attempts - last_found < stall_limit:
        attempts += 1
        ca, cb = rng.choice(s.k_clusters, size=2, replace=False)
        src = int(members[ca][rng.integers(len(members[ca]))])
        dst = int(members[cb][rng.integers(len(members[cb]))])
        if (src, dst) in seen_pair:
            reasons["duplicate"] += 1
            continue
        seen_pair.add((src, dst))
        res = router.route(src, dst)
        if res is None:
            reasons["unreachable"] += 1
            continue
        path, length = res
        longest = max(longest, length)
        if length < s.min_length_m:
            reasons["too_short"] += 1
            continue
        if length > s.max_length_m:
            reasons["too_long"] += 1
            continue
        if len(set(path)) != len(path):
            reasons["repeated_node"] += 1
            continue
        n_inter = int(is_inter[path[1:-1]].sum())
        if n_inter < s.min_intersections:
            reasons["few_intersections"] += 1
            continue
        key = tuple(path)
        if key in seen_seq:
            reasons["duplicate"] += 1
            continue
        seen_seq.add(key)
        headings = [edge_bearing[(a, b)] for a, b in zip(path[:-1], path[1:])]
        headings.append(headings[-1])
        routes.append(
            {
                "route_id": f"{region}-{s.seed}-{len(routes):05d}",
                "nodes": path,
                "length_m": round(length, 3),
                "headings_deg": [round(h, 3) for h in headings],
                "source_cluster": int(ca),
                "dest_cluster": int(cb),
                "n_intersections": n_inter,
                "seed": int(s.seed),
            }
        )
        last_found = attempts
        bar.update(1)
    bar.close()
    if len(routes) < n:
        why = ", ".join(f"{k.replace('_', ' ')} {v:,}" for k, v in reasons.most_common())
        if not routes and longest < s.min_length_m:
            msg = (
                f"The graph is too small for routes of at least min_length_m = {s.min_length_m:g} m: "
                f"the longest path found in {attempts:,} tries is {longest:,.0f} m (graph extent {diag:,.0f} m). "
                "Lower [routes] min_length_m or use a larger region."
            )
        else:
            msg = (
                f"--n {n:,} is more than the {len(routes):,} distinct routes found in {attempts:,} tries ({why}); "
                "lower --n, or relax [routes] min_length_m, max_length_m or min_intersections."
            )
        raise GraphTooSmallError(msg)
    return routes, labels, dict(reasons)


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--graph", type=Path, help="graph folder (default: data/<region>/graph)")
    parser.add_argument("--out", type=Path, help="routes JSONL (default: data/<region>/routes.jsonl)")
    parser.add_argument("--region", help="region config for the route settings (default: helsinki when --graph is not given)")
    parser.add_argument("--n", type=int, help="number of routes (default from the region config)")
    parser.add_argument("--seed", type=int, help="random seed (default from the region config)")
    parser.add_argument("--min-length-m", type=float, help="shortest route in metres")
    parser.add_argument("--max-length-m", type=float, help="longest route in metres")
    parser.add_argument("--min-intersections", type=int, help="intersections a route must pass")
    parser.add_argument("--no-plot", action="store_true", help="skip routes.png")


def run(args) -> int:
    from .config import load_region

    cfg = load_region(args.region) if args.region or args.graph is None else None
    settings = cfg.routes if cfg else RoutesConfig()
    over = {
        "n": args.n, "seed": args.seed, "min_length_m": args.min_length_m,
        "max_length_m": args.max_length_m, "min_intersections": args.min_intersections,
    }
    settings = replace(settings, **{k: v for k, v in over.items() if v is not None})
    if settings.n < 1:
        raise ConfigError(f"--n must be at least 1, got {settings.n!r}.")
    if not 0 <= settings.min_length_m < settings.max_length_m:
        msg = f"Need 0 <= --min-length-m < --max-length-m, got {settings.min_length_m!r} and {settings.max_length_m!r}."
        raise ConfigError(msg)
    graph_dir = args.graph or cfg.out_dir / "graph"
    out = args.out or (cfg.out_dir / "routes.jsonl" if cfg else None)
    if out is None:
        raise ConfigError("Pass --out FILE.jsonl (or --region NAME) to say where the routes go.")
    graph = CityGraph.read(graph_dir)
    region = (cfg.name if cfg else None) or graph.stats.get("region") or Path(graph_dir).resolve().parent.name
    routes, labels, reasons = sample_routes(graph, settings.n, settings=settings, region=region, progress=not args.quiet)
    write_jsonl(out, routes)
    if not args.no_plot:
        from .graph import plot_graph

        png = Path(out).with_suffix(".png")
        plot_graph(
            graph, png, clusters=labels, routes=routes[:12],
            title=f"{region}: {len(routes):,} routes (first {min(12, len(routes))} drawn), "
            f"{settings.k_clusters} K-means clusters",
        )
    lengths = np.array([r["length_m"] for r in routes])
    log.info(
        "Sampled %s routes from %s nodes (median %.0f m, %.0f-%.0f m; %s rejected) -> %s",
        f"{len(routes):,}", f"{len(graph.nodes):,}", np.median(lengths), lengths.min(), lengths.max(),
        f"{sum(reasons.values()):,}", out,
    )
    return 0
