"""Sample long navigation routes (paper section 3.1, "Path Generation").

K-means (k = 5) runs on the node coordinates; a source and a destination are
drawn from two different clusters so they are not too close, and the route is
the A* shortest path between them on the directed city graph, with the
great-circle distance to the goal as the (admissible, consistent) heuristic.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections import Counter

import numpy as np
from tqdm import tqdm

from core.errors import GraphTooSmallError
from core.geo import EARTH_RADIUS_M, LocalProjection
from navigation.graph import Graph

from .config import RoutesConfig
from .graph import CityGraph

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- A*


class Router:
    """A* shortest paths on a city graph: the numba A* of :meth:`navigation.graph.Graph.route`.

    The graph is the shared CSR :class:`navigation.graph.Graph`; one query
    touches only the nodes A* expands, so thousands of routes per second are
    possible on a city graph.
    """

    def __init__(self, graph: CityGraph | Graph):
        self.graph = graph if isinstance(graph, Graph) else graph.csr()

    @property
    def lat_r(self) -> np.ndarray:
        """Node latitudes in radians (for :func:`haversine_heuristic`)."""
        return self.graph.lat_r

    @property
    def lon_r(self) -> np.ndarray:
        """Node longitudes in radians (for :func:`haversine_heuristic`)."""
        return self.graph.lon_r

    def route(self, src: int, dst: int) -> tuple[list[int], float] | None:
        """Return (nodes, length_m) of the shortest path, or None if unreachable."""
        return self.graph.route(src, dst)


def haversine_heuristic(lat_r: np.ndarray, lon_r: np.ndarray):
    """Return ``h(a, b)`` in metres for networkx-style A* (used by tests and the benchmark)."""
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
    s = settings
    labels = cluster_nodes(graph, s.k_clusters, s.seed)
    members = [np.flatnonzero(labels == c) for c in range(s.k_clusters)]
    csr = graph.csr()
    lat = graph.nodes["lat"].to_numpy()
    lon = graph.nodes["lon"].to_numpy()
    is_inter = graph.nodes["is_intersection"].to_numpy()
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
        res = csr.route(src, dst)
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
        headings = csr.bearings[csr.edge_indices(path[:-1], path[1:])].tolist()  # the road each step takes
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
