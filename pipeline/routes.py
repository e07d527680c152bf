"""Sample long navigation routes (paper section 3.1, "Path Generation").

The paper runs K-means (k = 5) on the GPS coordinates of all nodes, picks two
nodes from different clusters "to ensure that the source node and the
destination node are not too close", and takes the A* shortest path between
them on the city graph. It states no length or intersection constraints; this
project adds them (``[routes]`` ``min_length_m``, ``max_length_m``,
``min_intersections``, see :class:`pipeline.config.RoutesConfig`).

The sampling distribution
-------------------------
A candidate pair is an ordered pair of distinct clusters ``(a, b)`` drawn
uniformly, a source ``s`` uniform among the nodes of ``a`` and a destination
``t`` uniform among the nodes of ``b``::

    P(s, t) = 1 / (k (k - 1) |C_a| |C_b|)      for label(s) = a != b = label(t).

Its route is the A* shortest path (great-circle distance to the goal as the
admissible, consistent heuristic). A route is kept when its length lies in
``[min_length_m, max_length_m]``, it passes at least ``min_intersections``
intersections (endpoints excluded), it repeats no node and neither its pair nor
its node sequence was drawn before. The routes are therefore i.i.d. draws from
``P`` conditioned on those constraints, in the order they are found.

How it is made fast without changing that distribution
-------------------------------------------------------
Most candidate pairs of a city are further apart than ``max_length_m``. Every
edge is as long as the great-circle distance between its ends, so no path is
shorter than the straight line: a pair whose great-circle distance exceeds
``max_length_m`` is too long and needs no A*. :class:`PairSampler` draws the
candidates from ``P`` restricted to pairs within that distance, directly:

* the nodes are binned into a latitude-longitude grid whose cells are a
  fraction of ``max_length_m`` on a side (bounds that are exact on the
  sphere), so the destinations within reach of ``s`` all lie in the block
  ``cover(s)`` of cells around the cell of ``s``;
* ``s`` is drawn with weight ``|cover(s)| / |C_label(s)|``, ``t`` uniformly
  in ``cover(s)``, and the pair is accepted when ``t`` is in another cluster,
  within ``max_length_m`` of ``s``, and with probability
  ``min_c |C_c| / |C_label(t)|``; a rejected proposal is dropped whole (the
  next one draws a new ``s``).

The accepted pairs have density proportional to ``1 / (|C_a| |C_b|)`` on the
pairs of different clusters within reach: ``P`` restricted to them. Proposals
are drawn in fixed-size vectorised batches, so the candidates, and with them
the routes, are a deterministic function of the graph, the ``[routes]``
settings and the seed, and ``--n 5`` gives the first five routes of ``--n 10``.

Two more exact bounds spare A* searches. :class:`LandmarkBound` rejects a pair
whose landmark lower bound on its road distance (ALT) exceeds ``max_length_m``
(about 70 % of the pairs within reach that are still too long), and each A*
is bounded by ``max_length_m``: it stops once the smallest ``f = g + h`` on
its frontier exceeds it, and within the bound returns exactly the unbounded
path. The candidates are routed in the order they are drawn, one at a time, so
no speed-up reorders them. There is deliberately no lower distance band: a pair
closer than ``min_length_m`` in a straight line may still have a long enough
road path, so dropping it would change ``P``; such pairs are routed (on the
San Francisco graph about 1 % of the A* searches end "too short").

The rejection counts returned beside the routes name each reason:
``too_long_straight_line`` and ``too_long_landmarks`` (no A* run), ``too_long``,
``too_short``, ``repeated_node``, ``few_intersections``, ``unreachable`` and
``duplicate`` (a pair or a node sequence drawn before).
"""

from __future__ import annotations

import logging
import math
import warnings
from collections import Counter
from collections.abc import Callable, Iterator

import numpy as np
from tqdm import tqdm

from core.errors import GraphTooSmallError
from core.geo import EARTH_RADIUS_M, LocalProjection, haversine_m
from navigation.graph import Graph

from .config import RoutesConfig
from .graph import CityGraph

log = logging.getLogger(__name__)

#: Proposals drawn per vectorised batch. Fixed, so the candidate pairs of a seed do not depend on ``n``.
BATCH = 2048
#: Grid cells per ``max_length_m`` along each axis (4: the cover block is 9 x 9 cells, about 60 % of it in reach).
CELLS_PER_REACH = 4
#: The grid never has many more cells than this (a region far larger than ``max_length_m`` gets coarser cells).
MAX_CELLS = 4_000_000
#: Relative slack on the straight-line bound, as on the A* heuristic: rounding never rejects a feasible pair.
SLACK = 1e-6
#: Landmarks of the :class:`LandmarkBound` that rejects too-long pairs before A* (16 catch ~70 % of them).
LANDMARKS = 16
#: Proposals in a row without a single candidate pair before giving up (the clusters are out of each other's reach).
MAX_FRUITLESS_PROPOSALS = 2_000_000

#: ``router(src, dst, max_length_m)``: ``(nodes, length_m)``, or ``"unreachable"`` / ``"too_long"``.
RouteFn = Callable[[int, int, float], "tuple[list[int], float] | str"]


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

    def route(self, src: int, dst: int, max_length_m: float | None = None) -> tuple[list[int], float] | None:
        """Return (nodes, length_m) of the shortest path, or None if unreachable (or longer than ``max_length_m``)."""
        return self.graph.route(src, dst, max_length_m)


def haversine_heuristic(lat_r: np.ndarray, lon_r: np.ndarray):
    """Return ``h(a, b)`` in metres for networkx-style A* (used by tests and the benchmark)."""
    cos = np.cos(lat_r)

    def h(a, b):
        dlat = lat_r[b] - lat_r[a]
        dlon = lon_r[b] - lon_r[a]
        x = math.sin(dlat * 0.5) ** 2 + cos[a] * cos[b] * math.sin(dlon * 0.5) ** 2
        return 2.0 * EARTH_RADIUS_M * math.asin(math.sqrt(min(1.0, x)))

    return h


def straight_line_too_long(lat: np.ndarray, lon: np.ndarray, src, dst, max_length_m: float) -> np.ndarray:
    """True where the great-circle distance from ``src`` to ``dst`` alone exceeds ``max_length_m`` (arrays).

    Such a pair has no path within ``max_length_m``: every edge is as long as
    the straight line between its ends. The test keeps :data:`SLACK` for rounding.
    """
    src, dst = np.asarray(src), np.asarray(dst)
    d = haversine_m(lat[src], lon[src], lat[dst], lon[dst])
    return d > max_length_m * (1.0 + SLACK)


# --------------------------------------------------------------------------- sampling


def cluster_nodes(graph: CityGraph, k: int, seed: int) -> np.ndarray:
    """Return the K-means cluster label of every node (on local metric coordinates)."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits  # noqa: PLC0415  (installed with scikit-learn, an optional extra)

    lat = graph.nodes["lat"].to_numpy()
    lon = graph.nodes["lon"].to_numpy()
    if len(lat) < k:
        msg = f"The graph has {len(lat):,} nodes, fewer than k_clusters = {k}; use a larger region."
        raise GraphTooSmallError(msg)
    x, y = LocalProjection(lat.mean(), lon.mean()).to_xy(lat, lon)
    # One thread: the labels do not depend on the core count, and OpenMP threads on a busy machine
    # spin-wait for each other (10x slower on 2 shared cores than one thread).
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore")
        km = KMeans(n_clusters=k, random_state=seed, n_init=10).fit(np.column_stack([x, y]))
    return km.labels_.astype(np.int64)


class PairSampler:
    """Draw candidate (source, destination) pairs: the paper's cluster-pair distribution, within straight-line reach.

    See the module docstring for the distribution and why it is exact. The
    grid is on latitude and longitude: two points ``d`` metres apart differ in
    latitude by at most ``d / R`` and in longitude by at most ``2 asin(sin(d /
    2R) / cos(phi_max))``, ``phi_max`` the largest absolute latitude of the
    graph, so the block of cells within those bounds covers every node in reach.
    """

    def __init__(self, lat: np.ndarray, lon: np.ndarray, labels: np.ndarray, k: int, max_length_m: float):
        self.lat = np.asarray(lat, dtype=float)
        self.lon = np.asarray(lon, dtype=float)
        self.labels = np.asarray(labels, dtype=np.int64)
        self.max_length_m = float(max_length_m)
        sizes = np.bincount(self.labels, minlength=k)
        self.cluster_sizes = sizes
        #: The destination of cluster ``b`` is kept with probability ``keep[b]``: weights ``1 / |C_b|``.
        self.keep = sizes[sizes > 0].min() / np.maximum(sizes, 1)
        self._build_grid()
        w = self.cover_sizes(np.arange(len(self.lat))) / sizes[self.labels]
        self._source_cdf = np.cumsum(w)

    def _build_grid(self) -> None:
        phi = np.radians(self.lat)
        lam = np.radians(self.lon)
        lam = (lam - lam[0] + np.pi) % (2 * np.pi) - np.pi  # no break at the antimeridian
        reach = min(self.max_length_m * (1.0 + 2 * SLACK) / EARTH_RADIUS_M, np.pi)
        cos_min = float(np.cos(np.abs(phi).max()))
        ratio = math.sin(reach / 2) / cos_min if cos_min > 0 else np.inf
        d_lam = 2 * math.asin(ratio) if ratio < 1 else 2 * np.pi
        span_phi = float(np.ptp(phi)) + 1e-12
        span_lam = float(np.ptp(lam)) + 1e-12
        cell_phi, cell_lam = reach / CELLS_PER_REACH, d_lam / CELLS_PER_REACH
        cells = (span_phi / cell_phi + 1) * (span_lam / cell_lam + 1)
        if cells > MAX_CELLS:
            grow = math.sqrt(cells / MAX_CELLS)
            cell_phi, cell_lam = cell_phi * grow, cell_lam * grow
        row = np.floor((phi - phi.min()) / cell_phi).astype(np.int64)
        col = np.floor((lam - lam.min()) / cell_lam).astype(np.int64)
        self._rows, self._cols = int(row.max()) + 1, int(col.max()) + 1
        # |floor(x) - floor(y)| <= ceil(|x - y|): the cells a node in reach can be in, either way.
        self._reach_rows = max(1, math.ceil(reach / cell_phi))
        self._reach_cols = max(1, math.ceil(d_lam / cell_lam))
        self._row, self._col = row, col
        cell = row * self._cols + col
        self._order = np.argsort(cell, kind="stable")
        self._cell_start = np.searchsorted(cell[self._order], np.arange(self._rows * self._cols + 1))

    def _cover_ranges(self, src: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(start, count)``, shape (len(src), rows): the runs of ``_order`` that make up ``cover(src)``."""
        rows = self._row[src][:, None] + np.arange(-self._reach_rows, self._reach_rows + 1)
        valid = (rows >= 0) & (rows < self._rows)
        rows = np.clip(rows, 0, self._rows - 1) * self._cols
        c0 = np.maximum(self._col[src] - self._reach_cols, 0)[:, None]
        c1 = np.minimum(self._col[src] + self._reach_cols, self._cols - 1)[:, None]
        start = self._cell_start[rows + c0]
        count = np.where(valid, self._cell_start[rows + c1 + 1] - start, 0)
        return start, count

    def cover_sizes(self, src: np.ndarray, chunk: int = 65_536) -> np.ndarray:
        """Return ``|cover(s)|`` for every node ``s`` of ``src``."""
        out = np.empty(len(src), dtype=np.int64)
        for i in range(0, len(src), chunk):
            out[i : i + chunk] = self._cover_ranges(src[i : i + chunk])[1].sum(axis=1)
        return out

    def cover(self, src: int) -> np.ndarray:
        """Return the nodes a destination of ``src`` is proposed from (every node within reach is one of them)."""
        start, count = self._cover_ranges(np.array([src]))
        return np.concatenate([self._order[a : a + c] for a, c in zip(start[0], count[0])])

    def propose(self, rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray, int]:
        """Draw ``size`` proposals; return the accepted ``(src, dst)`` in draw order and how many were out of reach.

        The count is of proposals in another cluster that the straight-line
        bound rejected (pairs too long without any A*).
        """
        cdf = self._source_cdf
        src = np.minimum(np.searchsorted(cdf, rng.random(size) * cdf[-1], side="right"), len(cdf) - 1)
        start, count = self._cover_ranges(src)
        ends = np.cumsum(count, axis=1)
        u = rng.integers(0, ends[:, -1])
        k = (ends <= u[:, None]).sum(axis=1)
        i = np.arange(size)
        dst = self._order[start[i, k] + u - (ends[i, k] - count[i, k])]
        other = self.labels[dst] != self.labels[src]
        far = straight_line_too_long(self.lat, self.lon, src, dst, self.max_length_m)
        ok = other & ~far & (rng.random(size) < self.keep[self.labels[dst]])
        return src[ok], dst[ok], int((other & far).sum())

    def batches(self, rng: np.random.Generator, reasons: Counter) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield the candidate pairs of successive batches of :data:`BATCH` proposals; stop when none turn up."""
        fruitless = 0
        while fruitless < MAX_FRUITLESS_PROPOSALS:
            src, dst, n_far = self.propose(rng, BATCH)
            reasons["too_long_straight_line"] += n_far
            fruitless = 0 if len(src) else fruitless + BATCH
            yield src, dst


class LandmarkBound:
    """Lower bounds on the path length from landmarks (ALT: Goldberg and Harrelson, SODA 2005).

    For a landmark ``L`` the triangle inequality gives ``d(s, t) >= d(s, L) -
    d(t, L)`` on the directed graph, with ``d(., L)`` one Dijkstra on the
    reversed graph (:meth:`navigation.graph.Graph.to_goal`). The landmarks are
    picked farthest-first: the node farthest from the centroid, then each time
    the node farthest by road from those already picked. A pair whose bound
    exceeds ``max_length_m`` is too long without A*; the bound never exceeds
    the true distance, so no pair that has a path within ``max_length_m`` is lost.
    """

    def __init__(self, csr: Graph, k: int):
        far = haversine_m(csr.lat, csr.lon, csr.lat.mean(), csr.lon.mean())
        picked = [int(np.argmax(far))]
        cols = [csr.to_goal(picked[0])]
        nearest = np.where(np.isfinite(cols[0]), cols[0], 0.0)
        while len(picked) < min(k, csr.n):
            picked.append(int(np.argmax(nearest)))
            cols.append(csr.to_goal(picked[-1]))
            nearest = np.minimum(nearest, np.where(np.isfinite(cols[-1]), cols[-1], 0.0))
        self.landmarks = picked
        self._to = np.ascontiguousarray(np.column_stack(cols))  # (nodes, landmarks): d(v, L)

    def lower_bound_m(self, src, dst) -> np.ndarray:
        """Return a lower bound on the shortest-path length from ``src[i]`` to ``dst[i]`` (inf: no path)."""
        with np.errstate(invalid="ignore"):
            gap = self._to[np.asarray(src)] - self._to[np.asarray(dst)]
        return np.where(np.isnan(gap), -np.inf, gap).max(axis=-1)

    def too_long(self, src, dst, max_length_m: float) -> np.ndarray:
        """True where every path from ``src[i]`` to ``dst[i]`` is longer than ``max_length_m`` (with :data:`SLACK`).

        A pair without any path is left to A* (which names it unreachable).
        """
        lb = self.lower_bound_m(src, dst)
        return np.isfinite(lb) & (lb > max_length_m * (1.0 + SLACK))


def _candidates(sampler: PairSampler, ends: np.ndarray, bound: LandmarkBound | None, rng: np.random.Generator,
                reasons: Counter) -> Iterator[tuple[int, int, bool]]:
    """Yield ``(src, dst, too long by the landmarks)`` for every candidate pair, in draw order.

    The sampler draws among ``ends`` (its rows are positions in ``ends``); the pairs are graph node ids.
    """
    for i, j in sampler.batches(rng, reasons):
        src, dst = ends[i], ends[j]
        far = bound.too_long(src, dst, sampler.max_length_m) if bound else np.zeros(len(src), dtype=bool)
        yield from zip(src.tolist(), dst.tolist(), far.tolist())


def _rejection(path: list[int], length: float, is_inter: np.ndarray, s: RoutesConfig) -> tuple[str | None, int]:
    """Return (the constraint a routed path breaks, or None; its intersections)."""
    if length < s.min_length_m:
        return "too_short", 0
    if length > s.max_length_m:
        return "too_long", 0
    if len(set(path)) != len(path):
        return "repeated_node", 0
    n_inter = int(is_inter[path[1:-1]].sum())
    if n_inter < s.min_intersections:
        return "few_intersections", n_inter
    return None, n_inter


def _record(csr: Graph, path: list[int], length: float, n_inter: int, clusters: tuple[int, int], route_id: str,
            seed: int) -> dict:
    headings = np.round(csr.bearings[csr.edge_indices(path[:-1], path[1:])], 3).tolist()  # the road each step takes
    headings.append(headings[-1])
    return {
        "route_id": route_id,
        "nodes": path,
        "length_m": round(length, 3),
        "headings_deg": headings,
        "source_cluster": clusters[0],
        "dest_cluster": clusters[1],
        "n_intersections": n_inter,
        "seed": int(seed),
    }


def sample_routes(
    graph: CityGraph, n: int, *, settings: RoutesConfig = RoutesConfig(), region: str = "region", progress: bool = True,
    router: RouteFn | None = None, landmarks: int = LANDMARKS, endpoints: np.ndarray | None = None,
) -> tuple[list[dict], np.ndarray, dict]:
    """Sample ``n`` distinct routes; return (routes, cluster labels, rejection counts).

    ``router`` replaces the bounded numba A* (:meth:`navigation.graph.Graph.search`),
    for instance by networkx in ``bench/route_sampler.py``, and ``landmarks``
    sets the landmarks of the :class:`LandmarkBound` (0: none). The routes
    depend on neither, only on the graph, ``settings`` and its seed.
    ``endpoints`` (node ids) are the nodes a route may start and end at, by
    default all: the K-means still clusters every node, and the source and
    destination are drawn uniformly among the endpoints of their clusters (the
    routes stage passes the nodes that will have a panorama, so a route starts
    and ends at a location of the environment).

    A destination has at least two links out: Touchdown's and ORAR's
    navigators refuse to enter a node with fewer (a dead end, or the inside of
    a one-way street), so a route ending there could not be walked by them.
    Such pairs are dropped before any A* (``dead_end_destination``).
    """
    s = settings
    labels = cluster_nodes(graph, s.k_clusters, s.seed)
    csr = graph.csr()
    route = router or csr.search
    is_inter = graph.nodes["is_intersection"].to_numpy()
    rng = np.random.default_rng(s.seed)
    reasons: Counter = Counter()
    ends = (np.arange(len(csr.lat), dtype=np.int64) if endpoints is None
            else np.unique(np.asarray(endpoints, dtype=np.int64)))
    sampler = PairSampler(csr.lat[ends], csr.lon[ends], labels[ends], s.k_clusters, s.max_length_m)
    bound = LandmarkBound(csr, landmarks) if landmarks > 0 else None
    out_links = np.diff(csr.indptr)
    routes: list[dict] = []
    seen_seq: set[tuple[int, ...]] = set()
    seen_pair: set[tuple[int, int]] = set()
    longest = 0.0
    max_attempts = s.max_attempts_per_route * n
    attempts = 0
    last_found = 0
    # Stop early when new routes have stopped turning up: the graph has no more to give.
    stall_limit = max(10 * s.max_attempts_per_route, 2_000)
    bar = tqdm(total=n, desc="routes", unit="route", disable=not progress, leave=False)
    for src, dst, far in _candidates(sampler, ends, bound, rng, reasons):
        if len(routes) >= n or attempts >= max_attempts or attempts - last_found >= stall_limit:
            break
        attempts += 1
        if (src, dst) in seen_pair:
            reasons["duplicate"] += 1
            continue
        seen_pair.add((src, dst))
        if out_links[dst] < 2:  # a dead end (or a one-way street's interior): see the docstring
            reasons["dead_end_destination"] += 1
            continue
        found = "too_long_landmarks" if far else route(src, dst, s.max_length_m)
        if isinstance(found, str):
            reasons[found] += 1
            longest = longest if found == "unreachable" else math.inf
            continue
        path, length = found
        longest = max(longest, length)
        why, n_inter = _rejection(path, length, is_inter, s)
        if why is None and tuple(path) in seen_seq:
            why = "duplicate"
        if why is not None:
            reasons[why] += 1
            continue
        seen_seq.add(tuple(path))
        route_id = f"{region}-{s.seed}-{len(routes):05d}"
        routes.append(_record(csr, path, length, n_inter, (int(labels[src]), int(labels[dst])), route_id, s.seed))
        last_found = attempts
        bar.update(1)
    bar.close()
    if len(routes) < n:
        raise GraphTooSmallError(_shortfall(graph, n, len(routes), attempts, longest, reasons, s))
    return routes, labels, dict(reasons)


def _shortfall(graph: CityGraph, n: int, found: int, attempts: int, longest: float, reasons: Counter,
               s: RoutesConfig) -> str:
    """The one-line message for a graph that gave fewer than ``n`` routes."""
    lat = graph.nodes["lat"].to_numpy()
    lon = graph.nodes["lon"].to_numpy()
    ext = LocalProjection(lat.mean(), lon.mean()).to_xy(lat, lon)
    diag = float(np.hypot(np.ptp(ext[0]), np.ptp(ext[1])))
    if attempts == 0:
        return (
            f"No two nodes in different K-means clusters lie within max_length_m = {s.max_length_m:g} m of each "
            f"other (straight line; graph extent {diag:,.0f} m). Raise [routes] max_length_m or use a larger region."
        )
    if not found and longest < s.min_length_m:
        return (
            f"The graph is too small for routes of at least min_length_m = {s.min_length_m:g} m: "
            f"the longest path found in {attempts:,} tries is {longest:,.0f} m (graph extent {diag:,.0f} m). "
            "Lower [routes] min_length_m or use a larger region."
        )
    tried = Counter({k: v for k, v in reasons.items() if k != "too_long_straight_line"})
    tried["too_long"] += tried.pop("too_long_landmarks", 0)
    why = ", ".join(f"{k.replace('_', ' ')} {v:,}" for k, v in tried.most_common() if v)
    return (
        f"--n {n:,} is more than the {found:,} distinct routes found in {attempts:,} tries ({why}); "
        "lower --n, or relax [routes] min_length_m, max_length_m or min_intersections."
    )
