"""The environment graph: the city graph's locations that have a panorama, with the others contracted out.

The paper's environment (section 4) is a graph whose every node has its
street-view image: of 43,630 locations, the 21,233 with an image were kept and
joined by the roads between them. The graph stage samples a location every
``[network] spacing_m`` metres; the panos stage decides which of them get a
panorama (:func:`select_locations`: every node, or one every ``[panos]
spacing_m`` metres with every intersection, dead end and route end kept, over
the whole graph or a corridor around the routes; the routes stage draws the
route ends among those locations, so 10,714 routes do not densify the
environment), fetches or renders them, and
then :func:`contract` builds the graph of the nodes that have one:

* a node without imagery is removed and the roads through it are joined: an
  edge ``a -> b`` of the environment is the shortest road from panorama node
  ``a`` to panorama node ``b`` through image-less nodes only, its length the
  sum of theirs (at most :data:`MAX_GAP_M`);
* its heading is taken from the geometry: ``bearing_deg`` is the bearing of
  the first road segment leaving ``a`` (the direction an agent at ``a`` turns
  to), ``end_bearing_deg`` the bearing of the last one, arriving at ``b``;
* a U-turn through a removed node (``a -> x -> a``) is no edge.

The environment's nodes are numbered ``0..N-1`` in the order of their city
graph ids (``graph_node_id``), as every release reader expects; routes,
landmarks and the panorama index are re-expressed on it with
:meth:`EnvGraph.env_ids` / :meth:`EnvGraph.positions`. Written by the panos
stage as ``panos/env/nodes.parquet`` and ``panos/env/edges.parquet``.
"""

from __future__ import annotations

import heapq
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from core.errors import InputFileError
from core.io import write_parquet

#: The longest image-less stretch joined into one environment edge, in metres. A longer gap in the
#: imagery leaves the two sides unjoined there (the paper's graph has no edges across missing coverage).
MAX_GAP_M = 250.0
#: ``[panos] coverage`` values: every node of the graph, or those within ``corridor_m`` of a route.
COVERAGES = ("graph", "corridor")
#: Node columns recomputed on the environment graph (the rest are carried from the city graph).
_DERIVED = ("node_id", "graph_node_id", "degree", "is_intersection", "out_bearings")


# --------------------------------------------------------------------------- which locations get a panorama


def _undirected(edges: pd.DataFrame, n: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """The road lengths between neighbours (symmetric, the shorter direction's) and each node's neighbour count."""
    u, v = edges["u"].to_numpy(np.int64), edges["v"].to_numpy(np.int64)
    w = edges["length_m"].to_numpy(float)
    ok = u != v
    a, b = np.minimum(u[ok], v[ok]), np.maximum(u[ok], v[ok])
    pairs = pd.DataFrame({"a": a, "b": b, "w": w[ok]}).groupby(["a", "b"], sort=True)["w"].min().reset_index()
    pa, pb, pw = (pairs[c].to_numpy() for c in ("a", "b", "w"))
    adj = sp.csr_matrix((np.r_[pw, pw], (np.r_[pa, pb], np.r_[pb, pa])), shape=(n, n))
    return adj, np.diff(adj.indptr)


def thin_chains(nodes: pd.DataFrame, edges: pd.DataFrame, spacing_m: float, anchors=()) -> np.ndarray:
    """Return a mask of the nodes kept at one every ``spacing_m`` metres along each road.

    Every node that is not in the middle of a road (an intersection or a dead
    end: not exactly two neighbours) and every node of ``anchors`` is kept.
    Between two kept nodes the road of length ``L`` keeps ``round(L / spacing_m) - 1``
    more, the nodes nearest its equally spaced marks. Deterministic.
    """
    n = len(nodes)
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    adj, deg = _undirected(edges, n)
    keep[deg != 2] = True
    keep[np.asarray(list(anchors), dtype=np.int64)] = True
    visited = keep.copy()
    indptr, indices, lengths = adj.indptr, adj.indices, adj.data

    def walk(a: int, first: int) -> None:
        chain, cum, prev, cur, d = [], [], a, first, 0.0
        while True:
            row = slice(indptr[prev], indptr[prev + 1])
            d += float(lengths[row][indices[row] == cur][0])
            if keep[cur] or (visited[cur] and cur != first):
                break
            visited[cur] = True
            chain.append(cur)
            cum.append(d)
            nxt = [int(x) for x in indices[indptr[cur]:indptr[cur + 1]] if int(x) != prev]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
        if not chain:
            return
        m = max(0, int(round(d / spacing_m)) - 1)
        if m == 0:
            return
        cum_a = np.asarray(cum)
        marks = np.arange(1, m + 1) * d / (m + 1)
        picks = np.unique(np.abs(cum_a[None, :] - marks[:, None]).argmin(axis=1))
        keep[np.asarray(chain)[picks]] = True

    for a in np.flatnonzero(keep).tolist():
        for w in indices[indptr[a]:indptr[a + 1]].tolist():
            if not visited[w]:
                walk(a, int(w))
    # Loops of middle-of-road nodes only (a roundabout with no way out): start each at its lowest node.
    for a in np.flatnonzero(~visited).tolist():
        if not visited[a]:
            keep[a] = visited[a] = True
            for w in indices[indptr[a]:indptr[a + 1]].tolist():
                if not visited[w]:
                    walk(a, int(w))
    return keep


def corridor_mask(n: int, edges: pd.DataFrame, on_route: np.ndarray, corridor_m: float) -> np.ndarray:
    """Mask of the nodes within ``corridor_m`` metres along the graph (either direction) of a route node."""
    mask = np.zeros(n, dtype=bool)
    on_route = np.unique(np.asarray(on_route, dtype=np.int64))
    if on_route.size == 0 or n == 0:
        return mask
    mask[on_route] = True
    if corridor_m <= 0:
        return mask
    adj, _ = _undirected(edges, n)
    dist = dijkstra(adj, directed=False, indices=on_route, limit=float(corridor_m), min_only=True)
    mask |= np.isfinite(dist)
    return mask


@dataclass(frozen=True)
class Coverage:
    """Which nodes get a panorama: ``coverage`` graph or corridor, thinned to one every ``spacing_m`` (0 = all)."""

    coverage: str = "graph"
    spacing_m: float = 0.0
    corridor_m: float = 0.0


def select_locations(nodes: pd.DataFrame, edges: pd.DataFrame, routes: list[dict], cov: Coverage) -> np.ndarray:
    """Return the sorted node ids that get a panorama under ``cov`` (see the module docstring)."""
    n = len(nodes)
    ids = nodes["node_id"].to_numpy(np.int64)
    if not np.array_equal(np.sort(ids), np.arange(n)):
        msg = "graph/nodes.parquet node ids must be 0..N-1; build the graph again (`python -m pipeline graph`)."
        raise InputFileError(msg)
    on_route = np.asarray(sorted({int(x) for r in routes for x in r["nodes"]}), dtype=np.int64)
    ends = np.asarray([int(x) for r in routes for x in (r["nodes"][0], r["nodes"][-1])], dtype=np.int64)
    keep = np.ones(n, dtype=bool) if cov.spacing_m <= 0 else thin_chains(nodes.sort_values("node_id"), edges,
                                                                          cov.spacing_m)
    # The routes stage draws the ends among these locations (pipeline/cli/routes.py), so this adds
    # nothing; routes sampled otherwise get their ends added, one node each, the marks unmoved.
    keep[ends] = True
    if cov.coverage == "corridor":
        keep &= corridor_mask(n, edges, on_route, cov.corridor_m)
    return np.flatnonzero(keep)


# --------------------------------------------------------------------------- contraction


def _csr(n: int, edges: pd.DataFrame):
    e = edges.sort_values(["u", "v"], kind="stable")
    u = e["u"].to_numpy(np.int64)
    indptr = np.searchsorted(u, np.arange(n + 1)).astype(np.int64)
    return indptr, e["v"].to_numpy(np.int64), e["length_m"].to_numpy(float), e["bearing_deg"].to_numpy(float), e


def _joined_edges(n: int, edges: pd.DataFrame, keep: np.ndarray, max_gap_m: float) -> pd.DataFrame:
    """Every environment edge: for each kept node and road leaving it, the kept nodes reached through image-less ones.

    Returns ``u, v, length_m, bearing_deg, end_bearing_deg, hops, first`` (city graph ids; ``first`` is the
    row of the first road segment in the sorted city edges, for its attributes).
    """
    indptr, indices, weights, bearings, _ = _csr(n, edges)
    best: dict[tuple[int, int], tuple] = {}
    for a in np.flatnonzero(keep).tolist():
        for k in range(indptr[a], indptr[a + 1]):
            w0, b = int(indices[k]), int(k)
            if w0 == a:
                continue
            if keep[w0]:
                cand = [(float(weights[k]), w0, float(bearings[k]), 1)]
            else:
                cand = _through_blind(a, w0, float(weights[k]), float(bearings[k]), indptr, indices, weights, bearings,
                                      keep, max_gap_m)
            for d, v, end_b, hops in cand:
                key = (a, v)
                if key not in best or d < best[key][0]:
                    best[key] = (d, float(bearings[b]), end_b, hops, b)
    rows = sorted((a, v, *val) for (a, v), val in best.items())
    return pd.DataFrame(rows, columns=["u", "v", "length_m", "bearing_deg", "end_bearing_deg", "hops", "first"])


def _through_blind(a, w0, d0, b0, indptr, indices, weights, bearings, keep, max_gap_m):  # noqa: PLR0913  (the CSR arrays of one search)
    """Dijkstra from ``w0`` (reached from ``a`` by a road of ``d0`` m) through image-less nodes to kept ones."""
    dist = {w0: d0}
    last = {w0: b0}
    hops = {w0: 1}
    heap = [(d0, w0)]
    out = []
    done = set()
    while heap:
        d, x = heapq.heappop(heap)
        if x in done:
            continue
        done.add(x)
        if keep[x]:
            if x != a:
                out.append((d, x, last[x], hops[x]))
            continue
        for k in range(indptr[x], indptr[x + 1]):
            y = int(indices[k])
            nd = d + float(weights[k])
            if y == x or nd > max_gap_m or y in done or nd >= dist.get(y, np.inf):
                continue
            dist[y], last[y], hops[y] = nd, float(bearings[k]), hops[x] + 1
            heapq.heappush(heap, (nd, y))
    return out


@dataclass
class EnvGraph:
    """The environment graph (nodes ``0..N-1``) and its map to the city graph."""

    nodes: pd.DataFrame  # node_id, graph_node_id, lat, lon, degree, is_intersection, out_bearings, + city columns
    edges: pd.DataFrame  # u, v, length_m, bearing_deg, end_bearing_deg, hops, + the first segment's way columns
    #: City graph id -> environment id, or -1 for a location without a panorama.
    env_of: np.ndarray

    @property
    def graph_ids(self) -> np.ndarray:
        """Environment id -> city graph id."""
        return self.nodes["graph_node_id"].to_numpy(np.int64)

    def positions(self, graph_nodes) -> np.ndarray:
        """Map the positions of a city-graph node sequence to positions of its environment sequence.

        Position ``i`` maps to the last environment position at or before it (-1 before the first),
        so a landmark at an imaged node keeps its node; consecutive nodes that are one environment node
        (merged onto one panorama) count once.
        """
        env = self.env_of[np.asarray(graph_nodes, dtype=np.int64)]
        new = env >= 0
        prev = np.full(env.shape, -1)
        if env.size:
            seen = np.maximum.accumulate(np.where(new, np.arange(env.size), -1))
            prev = np.where(seen >= 0, env[np.maximum(seen, 0)], -1)
        step = new.copy()
        step[1:] &= env[1:] != prev[:-1]
        return np.cumsum(step) - 1

    def env_ids(self, graph_nodes) -> list[int]:
        """The environment node sequence of a city-graph node sequence (image-less nodes dropped, merges once)."""
        env = self.env_of[np.asarray(graph_nodes, dtype=np.int64)]
        env = env[env >= 0]
        if env.size > 1:
            env = env[np.r_[True, env[1:] != env[:-1]]]
        return env.tolist()

    # ---------------------------------------------------------------- files

    def write(self, folder: Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        write_parquet(folder / "nodes.parquet", self.nodes)
        write_parquet(folder / "edges.parquet", self.edges)

    @classmethod
    def read(cls, folder: str | os.PathLike, *, n_graph: int | None = None) -> EnvGraph:
        folder = Path(folder)
        try:
            nodes = pd.read_parquet(folder / "nodes.parquet")
            edges = pd.read_parquet(folder / "edges.parquet")
        except (OSError, ValueError) as e:
            msg = f"No environment graph in {str(folder)!r} ({e}); run `make panos` first."
            raise InputFileError(msg) from e
        gid = nodes["graph_node_id"].to_numpy(np.int64)
        env_of = np.full(max(int(n_graph or 0), int(gid.max()) + 1 if gid.size else 0), -1, dtype=np.int64)
        env_of[gid] = nodes["node_id"].to_numpy(np.int64)
        return cls(nodes=nodes, edges=edges, env_of=env_of)


def contract(nodes: pd.DataFrame, edges: pd.DataFrame, keep, *, max_gap_m: float = MAX_GAP_M) -> EnvGraph:
    """Build the environment graph of the city graph's nodes where ``keep`` (a mask or node ids) is true."""
    nodes = nodes.sort_values("node_id").reset_index(drop=True)
    n = len(nodes)
    mask = np.zeros(n, dtype=bool)
    keep = np.asarray(keep)
    mask[keep if keep.dtype != bool else np.flatnonzero(keep)] = True
    if "bearing_deg" not in edges.columns:
        msg = "graph/edges.parquet lacks 'bearing_deg'; build the graph again (`python -m pipeline graph`)."
        raise InputFileError(msg)
    joined = _joined_edges(n, edges, mask, max_gap_m)
    gids = np.flatnonzero(mask)
    env_of = np.full(n, -1, dtype=np.int64)
    env_of[gids] = np.arange(gids.size)
    _, _, _, _, sorted_edges = _csr(n, edges)
    extra = [c for c in sorted_edges.columns if c not in ("u", "v", "length_m", "bearing_deg")]
    first = joined.pop("first").to_numpy(np.int64)
    e = joined.assign(u=env_of[joined["u"].to_numpy(np.int64)], v=env_of[joined["v"].to_numpy(np.int64)])
    for c in extra:
        e[c] = sorted_edges[c].to_numpy()[first] if len(first) else sorted_edges[c].iloc[:0].to_numpy()
    e["length_m"] = e["length_m"].round(3)
    e = e.sort_values(["u", "v"], kind="stable").reset_index(drop=True)
    nd = nodes.iloc[gids].reset_index(drop=True)
    carried = nd[[c for c in nd.columns if c not in _DERIVED]]
    out = pd.DataFrame({"node_id": np.arange(gids.size, dtype=np.int64), "graph_node_id": gids.astype(np.int64)})
    out = pd.concat([out, carried.reset_index(drop=True)], axis=1)
    eu, ev = e["u"].to_numpy(np.int64), e["v"].to_numpy(np.int64)
    pairs = np.unique(np.sort(np.column_stack([eu, ev]), axis=1), axis=0) if eu.size else np.zeros((0, 2), np.int64)
    degree = np.bincount(pairs[:, 0], minlength=gids.size) + np.bincount(pairs[:, 1], minlength=gids.size)
    out["degree"] = degree.astype(np.int64)
    out["is_intersection"] = degree >= 3
    splits = np.searchsorted(eu, np.arange(1, gids.size))
    out["out_bearings"] = [list(x) for x in np.split(np.round(e["bearing_deg"].to_numpy(float), 3), splits)]
    return EnvGraph(nodes=out, edges=e, env_of=env_of)
