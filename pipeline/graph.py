"""Build the densified, directed city graph (paper section 3.1, "Path Generation").

The road ways are split at their junctions, and each stretch between two
junctions is resampled into "densely sampled atomic unit nodes" at equal
arc-length steps of about ``spacing_m`` along the road geometry. Edges join
consecutive atomic nodes in every direction the way allows (``oneway`` is
honoured), and only the largest strongly connected component is kept, so every
node can reach every other node.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from tqdm import tqdm

from core.errors import EmptyRegionError, InputFileError
from core.geo import LocalProjection, bearing_deg, haversine_m
from core.io import atomic_path, write_json, write_parquet
from navigation.graph import Graph

from ._graphml import write_graphml
from .config import NetworkConfig
from .osm import OSMExtract, buildings_frame, points_frame

log = logging.getLogger(__name__)

# OSM wiki "Key:oneway": yes/true/1 is forward, -1/reverse is backward.
_ONEWAY_FWD = {"yes", "true", "1"}
_ONEWAY_REV = {"-1", "reverse"}
# Roundabouts and motorways are one-way by definition (OSM wiki "Tag:junction=roundabout").
_IMPLIED_ONEWAY_JUNCTION = {"roundabout", "circular"}
_IMPLIED_ONEWAY_HIGHWAY = {"motorway"}


@dataclass
class CityGraph:
    """A directed graph with contiguous node ids ``0..N-1``: the frames the graph stage writes, and their stats.

    The frames carry everything the later stages read (OSM ids, road names,
    intersections). For planning on the graph, :meth:`csr` hands out the
    project's one adjacency structure, :class:`navigation.graph.Graph`.
    """

    nodes: pd.DataFrame  # node_id, lat, lon, is_intersection, degree, out_bearings, osm_id
    edges: pd.DataFrame  # u, v, length_m, bearing_deg, way_id, highway, name
    stats: dict
    _csr: Graph | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def read(cls, graph_dir: str | Path) -> "CityGraph":
        """Load a graph written by ``write``; raise ``InputFileError`` if it is missing."""
        d = Path(graph_dir)
        try:
            nodes = pd.read_parquet(d / "nodes.parquet")
            edges = pd.read_parquet(d / "edges.parquet")
            stats = json.loads((d / "stats.json").read_text())
        except (FileNotFoundError, OSError, ValueError) as e:
            msg = f"No city graph in {str(d)!r} ({e}); build it with `make graph` or `python -m pipeline graph`."
            raise InputFileError(msg) from e
        return cls(nodes, edges, stats)

    def csr(self) -> Graph:
        """Return the graph as the shared CSR :class:`navigation.graph.Graph` (built on first use, then kept)."""
        if self._csr is None:
            self._csr = Graph(self.nodes, self.edges)
        return self._csr


def _is_oneway(tags: dict, ignore: bool) -> int:
    """Return 1 (forward only), -1 (backward only) or 0 (both ways)."""
    if ignore:
        return 0
    ow = str(tags.get("oneway", "")).strip().lower()
    if ow in _ONEWAY_FWD:
        return 1
    if ow in _ONEWAY_REV:
        return -1
    if ow == "no":
        return 0
    if tags.get("junction") in _IMPLIED_ONEWAY_JUNCTION or tags.get("highway") in _IMPLIED_ONEWAY_HIGHWAY:
        return 1
    return 0


def graph_from_osm(ext: OSMExtract, network: NetworkConfig = NetworkConfig(), *, progress: bool = True) -> CityGraph:
    """Build the densified directed graph from an OSM extract."""
    allowed = set(network.highway)
    roads = [w for w in ext.roads if w.tags.get("highway") in allowed and w.tags.get("area") != "yes"]
    if not roads:
        found = sorted({str(w.tags.get("highway")) for w in ext.roads})[:12]
        msg = (
            f"{ext.source!r} has no ways of the highway classes {sorted(allowed)}; "
            f"it has {found}. Widen [network] highway in the region config."
        )
        raise EmptyRegionError(msg)

    # A vertex is a junction where two ways meet, or where a way ends.
    all_refs = np.concatenate([w.refs for w in roads])
    uniq, counts = np.unique(all_refs, return_counts=True)
    # Self-touching ways (a loop) count their repeated vertex twice; that is a junction too.
    shared = set(uniq[counts >= 2].tolist())

    spacing = float(network.spacing_m)
    node_index: dict[int, int] = {}  # OSM id -> graph node (junctions only)
    lat_out: list[float] = []
    lon_out: list[float] = []
    osm_out: list[int] = []
    eu: list[np.ndarray] = []
    ev: list[np.ndarray] = []
    ew: list[np.ndarray] = []  # way index per edge
    ed: list[np.ndarray] = []  # direction flag per edge pair: 1 fwd, -1 back, 0 both

    def junction_node(ref: int, lat: float, lon: float) -> int:
        idx = node_index.get(ref)
        if idx is None:
            idx = len(lat_out)
            node_index[ref] = idx
            lat_out.append(lat)
            lon_out.append(lon)
            osm_out.append(int(ref))
        return idx

    for wi, w in enumerate(tqdm(roads, desc="densify", unit="way", disable=not progress, leave=False)):
        refs, lat, lon = w.refs, w.lat, w.lon
        # Drop consecutive duplicate vertices (zero-length pieces), a real OSM quirk.
        keep = np.ones(len(refs), dtype=bool)
        keep[1:] = refs[1:] != refs[:-1]
        refs, lat, lon = refs[keep], lat[keep], lon[keep]
        if len(refs) < 2:
            continue
        is_j = np.fromiter((r in shared for r in refs.tolist()), dtype=bool, count=len(refs))
        is_j[0] = is_j[-1] = True
        seg = haversine_m(lat[:-1], lon[:-1], lat[1:], lon[1:])
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        jpos = np.flatnonzero(is_j)
        direction = _is_oneway(w.tags, network.ignore_oneway)
        chain: list[int] = [junction_node(int(refs[0]), float(lat[0]), float(lon[0]))]
        for a, b in zip(jpos[:-1], jpos[1:]):
            length = cum[b] - cum[a]
            n_pieces = max(1, int(round(length / spacing)))
            if n_pieces > 1:
                t = cum[a] + length * np.arange(1, n_pieces) / n_pieces
                ilat = np.interp(t, cum[a : b + 1], lat[a : b + 1])
                ilon = np.interp(t, cum[a : b + 1], lon[a : b + 1])
                start = len(lat_out)
                lat_out.extend(ilat.tolist())
                lon_out.extend(ilon.tolist())
                osm_out.extend([-1] * (n_pieces - 1))
                chain.extend(range(start, start + n_pieces - 1))
            chain.append(junction_node(int(refs[b]), float(lat[b]), float(lon[b])))
        c = np.asarray(chain, dtype=np.int64)
        eu.append(c[:-1])
        ev.append(c[1:])
        ew.append(np.full(len(c) - 1, wi, dtype=np.int64))
        ed.append(np.full(len(c) - 1, direction, dtype=np.int8))

    lat_a = np.asarray(lat_out)
    lon_a = np.asarray(lon_out)
    u0, v0, w0, d0 = (np.concatenate(x) for x in (eu, ev, ew, ed))
    # Expand to directed edges: forward where allowed, backward where allowed.
    # direction 1 = forward only, -1 = backward only, 0 = both ways.
    fwd = d0 != -1
    back = d0 != 1
    u = np.concatenate([u0[fwd], v0[back]])
    v = np.concatenate([v0[fwd], u0[back]])
    way = np.concatenate([w0[fwd], w0[back]])
    ok = u != v
    u, v, way = u[ok], v[ok], way[ok]
    length = haversine_m(lat_a[u], lon_a[u], lat_a[v], lon_a[v])
    # Parallel ways between the same two junctions: keep the shortest edge.
    order = np.lexsort((length, v, u))
    u, v, way, length = u[order], v[order], way[order], length[order]
    first = np.ones(len(u), dtype=bool)
    first[1:] = (u[1:] != u[:-1]) | (v[1:] != v[:-1])
    u, v, way, length = u[first], v[first], way[first], length[first]

    n_all = len(lat_a)
    keep_nodes, dropped = _largest_scc(n_all, u, v)
    if keep_nodes.sum() < 2:
        msg = f"{ext.source!r}: the road network has no strongly connected part of two or more nodes."
        raise EmptyRegionError(msg)
    remap = np.full(n_all, -1, dtype=np.int64)
    remap[keep_nodes] = np.arange(int(keep_nodes.sum()))
    ek = keep_nodes[u] & keep_nodes[v]
    n_edges_before = len(u)
    u, v, way, length = remap[u[ek]], remap[v[ek]], way[ek], length[ek]
    lat_k, lon_k = lat_a[keep_nodes], lon_a[keep_nodes]
    osm_k = np.asarray(osm_out, dtype=np.int64)[keep_nodes]
    n = len(lat_k)

    bearing = bearing_deg(lat_k[u], lon_k[u], lat_k[v], lon_k[v])
    highway = np.array([roads[i].tags.get("highway", "") for i in range(len(roads))], dtype=object)
    names = np.array([str(roads[i].tags.get("name", "") or "") for i in range(len(roads))], dtype=object)
    way_ids = np.array([roads[i].way_id for i in range(len(roads))], dtype=np.int64)
    edges = pd.DataFrame(
        {
            "u": u.astype(np.int64),
            "v": v.astype(np.int64),
            "length_m": length,
            "bearing_deg": bearing,
            "way_id": way_ids[way],
            "highway": highway[way].astype(str),
            "name": names[way].astype(str),
        }
    ).sort_values(["u", "v"], kind="stable", ignore_index=True)

    # Distinct undirected neighbours decide what an intersection is.
    a = np.minimum(edges["u"].to_numpy(), edges["v"].to_numpy())
    b = np.maximum(edges["u"].to_numpy(), edges["v"].to_numpy())
    key = np.unique(a * np.int64(n) + b)  # one int64 per undirected pair: faster than unique(axis=0)
    pairs = np.stack([key // n, key % n], axis=1)
    degree = np.bincount(pairs[:, 0], minlength=n) + np.bincount(pairs[:, 1], minlength=n)
    out_deg = np.bincount(edges["u"].to_numpy(), minlength=n)
    splits = np.cumsum(out_deg)[:-1]
    out_bearings = np.split(np.round(edges["bearing_deg"].to_numpy(), 3), splits)
    nodes = pd.DataFrame(
        {
            "node_id": np.arange(n, dtype=np.int64),
            "lat": lat_k,
            "lon": lon_k,
            "is_intersection": degree >= 3,
            "degree": degree.astype(np.int64),
            "out_bearings": out_bearings,
            "osm_id": osm_k,
        }
    )
    und_len = haversine_m(lat_k[pairs[:, 0]], lon_k[pairs[:, 0]], lat_k[pairs[:, 1]], lon_k[pairs[:, 1]])
    stats = {
        "source": ext.source,
        "spacing_m": spacing,
        "highway": sorted(allowed),
        "ignore_oneway": bool(network.ignore_oneway),
        "ways_used": len(roads),
        "nodes": int(n),
        "edges": int(len(edges)),
        "road_km": round(float(und_len.sum()) / 1000.0, 3),
        "intersections": int((degree >= 3).sum()),
        "dead_ends": int((degree == 1).sum()),
        # Navigable directions at a node = its out-edges (what the agent can choose).
        "mean_navigable_directions": round(float(out_deg.mean()), 3),
        "mean_undirected_degree": round(float(degree.mean()), 3),
        "mean_directions_at_intersections": round(float(out_deg[degree >= 3].mean()), 3)
        if (degree >= 3).any()
        else 0.0,
        "mean_edge_length_m": round(float(length.mean()), 3),
        "dropped_outside_largest_scc": {"nodes": int(dropped), "edges": int(n_edges_before - len(edges))},
        "bbox": [float(lat_k.min()), float(lon_k.min()), float(lat_k.max()), float(lon_k.max())],
        "paper_nyc": {"nodes": 43630, "edges": 80000, "mean_navigable_directions": 3.4},
    }
    return CityGraph(nodes, edges, stats)


def _largest_scc(n: int, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, int]:
    """Return a mask of the largest strongly connected component and the count dropped."""
    m = coo_matrix((np.ones(len(u), dtype=np.int8), (u, v)), shape=(n, n)).tocsr()
    _, labels = connected_components(m, directed=True, connection="strong")
    sizes = np.bincount(labels)
    keep = labels == int(np.argmax(sizes))
    return keep, int(n - keep.sum())


def write_graph(g: CityGraph, ext: OSMExtract, out_dir: str | Path, *, region: str | None = None) -> None:
    """Write nodes, edges, ``graph.graphml``, features, stats and the map PNG into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bld = buildings_frame(ext)
    pois = points_frame(ext.pois.astype({"name": object, "brand": object}).where(ext.pois.notna(), None))
    trees = points_frame(ext.trees)
    write_parquet(out / "buildings.parquet", bld)
    write_parquet(out / "pois.parquet", pois)
    write_parquet(out / "trees.parquet", trees)
    stats = {**g.stats, "region": region, "buildings": len(bld), "pois": len(pois),
             "named_pois": int(pois["name"].notna().sum()), "trees": len(trees)}
    g.stats = stats
    write_parquet(out / "nodes.parquet", g.nodes)
    write_parquet(out / "edges.parquet", g.edges)
    # The same graph for osmnx / networkx (``osmnx.load_graphml``); see pipeline/_graphml.py.
    write_graphml(out / "graph.graphml", g.nodes, g.edges, name=region)
    plot_graph(g, out / "map.png", buildings=bld, pois=pois)
    # stats.json last: its presence means the graph is complete (the Make target).
    write_json(out / "stats.json", stats)


def plot_graph(g: CityGraph, path: str | Path, *, buildings=None, pois=None, routes=None, clusters=None,
               title=None) -> None:
    """Draw the graph (and optionally buildings, POIs, clusters and routes) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    nodes = g.nodes
    proj = LocalProjection(nodes["lat"].mean(), nodes["lon"].mean())
    x, y = proj.to_xy(nodes["lat"].to_numpy(), nodes["lon"].to_numpy())
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    if buildings is not None and len(buildings):
        from matplotlib.collections import PolyCollection

        polys = []
        for geom in buildings.geometry:
            lon_b, lat_b = np.asarray(geom.exterior.coords).T
            bx, by = proj.to_xy(lat_b, lon_b)
            polys.append(np.column_stack([bx, by]))
        ax.add_collection(PolyCollection(polys, facecolor="#d9d0c7", edgecolor="#b8aca0", linewidths=0.3, zorder=0))
    u = g.edges["u"].to_numpy()
    v = g.edges["v"].to_numpy()
    segs = np.stack([np.column_stack([x[u], y[u]]), np.column_stack([x[v], y[v]])], axis=1)
    ax.add_collection(LineCollection(segs, colors="#7a7a7a", linewidths=0.6, zorder=1))
    if clusters is not None:
        sc = ax.scatter(x, y, c=clusters, s=2.5, cmap="tab10", zorder=2, vmin=0, vmax=9)
        del sc
    else:
        inter = nodes["is_intersection"].to_numpy()
        ax.scatter(x[inter], y[inter], s=3, c="#1f4e79", zorder=2, label="intersection")
    if pois is not None and len(pois):
        px, py = proj.to_xy(pois.geometry.y.to_numpy(), pois.geometry.x.to_numpy())
        ax.scatter(px, py, s=4, marker="s", c="#d4561e", alpha=0.6, zorder=2, label="POI")
    if routes:
        cmap = plt.get_cmap("tab20")
        for i, r in enumerate(routes):
            idx = np.asarray(r["nodes"])
            col = cmap(i % 20)
            ax.plot(x[idx], y[idx], "-", color=col, lw=2.2, alpha=0.9, zorder=3)
            ax.plot(x[idx[0]], y[idx[0]], "o", color=col, mec="k", ms=6, zorder=4)
            ax.plot(x[idx[-1]], y[idx[-1]], "*", color=col, mec="k", ms=11, zorder=4)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    s = g.stats
    ax.set_title(
        title
        or f"{s.get('region') or ''} city graph: {s['nodes']:,} nodes, {s['edges']:,} edges, "
        f"{s['road_km']:.1f} km, {s['intersections']:,} intersections",
        fontsize=10,
    )
    if clusters is None:
        ax.legend(loc="lower right", fontsize=8, markerscale=3)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
