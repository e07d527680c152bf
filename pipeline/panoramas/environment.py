"""Which graph nodes the panos stage images, and the environment graph it leaves (``panos/env/``).

Every node of the navigation environment has a panorama (paper section 4). The
nodes to image come from ``[panos] coverage`` ("graph": every node of the
city graph; "corridor": the route nodes and those within ``corridor_m`` metres
of one along the graph) thinned by ``[panos] spacing_m`` (0: every node the
graph stage sampled; else one about every ``spacing_m`` metres of road, with
every intersection, dead end and route end kept; the paper's ~40 views per
route come from about 25 m). See pipeline/envgraph.py for the thinning and the
contraction.

A node gets one panorama however many routes and headings pass it: one
provider request and one equirectangular image (its yaw, the compass heading
of its centre column, in ``north_offset_deg``); the perspective views are cut
from it for each whole-degree route heading at the node, and north-centred for
a node no route passes.

After the fetch, locations that resolved to the same provider panorama are
merged (the one nearest the panorama keeps it, as the paper kept one node per
image), and the environment graph of the nodes with imagery is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from core.errors import GraphTooSmallError, InputFileError
from core.geo import LocalProjection
from core.io import atomic_path, write_json

from ..envgraph import Coverage, EnvGraph, contract, select_locations

#: Fewer panoramas than this on the median route leaves landmark selection nothing to choose from.
MIN_VIEWS_PER_ROUTE = 8


@dataclass(frozen=True)
class NodeJob:
    """One node to fetch, with every whole-degree heading it needs views for."""

    node_id: int
    lat: float
    lon: float
    headings: tuple[int, ...]


def pano_id_for(provider: str, node_id: int, heading: int) -> str:
    """The id of a node's views at one heading (``render-10-h176``)."""
    return f"{provider}-{node_id}-h{heading:03d}"


def image_rel(provider: str, node_id: int, image_format: str) -> str:
    """The node's one equirectangular panorama, relative to the panos folder."""
    return f"images/{node_id // 1000:03d}/{provider}-{node_id}.{image_format}"


def heading_key(heading_deg: float) -> int:
    return int(round(float(heading_deg))) % 360


def jobs_from_routes(routes: list[dict], nodes: dict[int, tuple[float, float]], *,
                     routes_path: Path | str = "routes") -> list[NodeJob]:
    """One job per distinct route node, in first-seen order, with its distinct whole-degree headings."""
    headings: dict[int, list[int]] = {}
    unknown = []
    for r in routes:
        for n, h in zip(r["nodes"], r["headings_deg"]):
            n = int(n)
            if n not in nodes:
                unknown.append((r["route_id"], n))
                continue
            k = heading_key(h)
            lst = headings.setdefault(n, [])
            if k not in lst:
                lst.append(k)
    if unknown:
        rid, n = unknown[0]
        msg = (
            f"{str(routes_path)!r}: {len(unknown):,} route nodes are not in the graph "
            f"(first: node {n} of route {rid!r}); the routes were sampled from a different graph: "
            "rerun the routes stage."
        )
        raise InputFileError(msg)
    return [NodeJob(n, nodes[n][0], nodes[n][1], tuple(hs)) for n, hs in headings.items()]


def plan_jobs(routes: list[dict], nodes: pd.DataFrame, edges: pd.DataFrame, cov: Coverage, *,
              routes_path: Path | str = "routes") -> list[NodeJob]:
    """Every node to image: the selected route nodes with their headings, then the other selected nodes, north."""
    pos = dict(zip(nodes["node_id"].astype(int).tolist(), zip(nodes["lat"].tolist(), nodes["lon"].tolist())))
    route_jobs = jobs_from_routes(routes, pos, routes_path=routes_path)  # checks the routes are of this graph
    selected = np.zeros(len(nodes), dtype=bool)
    selected[select_locations(nodes, edges, routes, cov)] = True
    on_route = np.zeros(len(nodes), dtype=bool)
    on_route[[j.node_id for j in route_jobs]] = True
    rest = np.flatnonzero(selected & ~on_route).tolist()
    return [j for j in route_jobs if selected[j.node_id]] + [NodeJob(n, pos[n][0], pos[n][1], (0,)) for n in rest]


def merge_shared(index: pd.DataFrame) -> pd.DataFrame:
    """Keep one node per provider panorama: the nodes that resolved to the same one keep only the nearest."""
    if index.empty:
        return index
    per_node = index.drop_duplicates("node_id")[["node_id", "source_pano_id", "distance_m"]]
    per_node = per_node.sort_values(["source_pano_id", "distance_m", "node_id"], kind="stable")
    keep = per_node.drop_duplicates("source_pano_id")["node_id"]
    return index[index["node_id"].isin(set(keep.tolist()))].reset_index(drop=True)


def write_environment(index: pd.DataFrame, nodes: pd.DataFrame, edges: pd.DataFrame, routes: list[dict],
                      out_dir: Path) -> tuple[EnvGraph, dict]:
    """Contract the graph to the nodes of ``index``, write ``out_dir/env/`` and return it with its counts."""
    env = contract(nodes, edges, np.unique(index["node_id"].to_numpy(np.int64)))
    env.write(out_dir / "env")
    views = np.asarray([len(env.env_ids(r["nodes"])) for r in routes], dtype=float)
    stats = {
        "nodes": len(env.nodes), "edges": len(env.edges), "graph_nodes": len(nodes),
        "nodes_share": round(len(env.nodes) / max(len(nodes), 1), 4),
        "contracted_edges": int((env.edges["hops"] > 1).sum()) if len(env.edges) else 0,
        "views_per_route": {"mean": round(float(views.mean()), 2) if views.size else 0.0,
                            "median": float(np.median(views)) if views.size else 0.0,
                            "min": int(views.min()) if views.size else 0, "max": int(views.max()) if views.size else 0},
    }
    write_json(out_dir / "env" / "summary.json", stats)
    return env, stats


def check_density(stats: dict, spacing_m: float) -> None:
    """Raise when thinning left the routes too few panoramas for landmark selection (one line naming the setting).

    Only with ``spacing_m`` > 0: without thinning, a route has a panorama at every node the routes stage
    sampled it on, and its length constraints are the routes stage's.
    """
    median = stats["views_per_route"]["median"]
    if spacing_m > 0 and stats["nodes"] and median < MIN_VIEWS_PER_ROUTE:
        msg = (f"The median route passes {median:g} panoramas, fewer than {MIN_VIEWS_PER_ROUTE} to choose "
               f"landmarks from; lower [panos] spacing_m (now {spacing_m:g}) or raise [routes] min_length_m.")
        raise GraphTooSmallError(msg)


#: Routes drawn in colour on ``env/map.png``.
PLOTTED_ROUTES = 40


def plot_environment(out_dir: Path, nodes: pd.DataFrame, edges: pd.DataFrame, routes: list[dict],
                     title: str = "") -> Path | None:
    """Draw ``env/map.png``: the city graph in grey, the panorama nodes and the routes on the environment graph."""
    folder = Path(out_dir) / "env"
    if not (folder / "nodes.parquet").exists():
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    env = EnvGraph.read(folder, n_graph=len(nodes))
    nodes = nodes.sort_values("node_id")
    proj = LocalProjection(float(nodes["lat"].mean()), float(nodes["lon"].mean()))
    x, y = proj.to_xy(nodes["lat"].to_numpy(), nodes["lon"].to_numpy())
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    u, v = edges["u"].to_numpy(), edges["v"].to_numpy()
    ax.add_collection(LineCollection(np.stack([np.column_stack([x[u], y[u]]), np.column_stack([x[v], y[v]])], axis=1),
                                     colors="#c8c8c8", linewidths=0.8, zorder=1))
    g = env.graph_ids
    on = np.zeros(len(nodes), dtype=bool)
    on[[int(n) for r in routes for n in r["nodes"]]] = True
    off = g[~on[g]]
    ax.scatter(x[off], y[off], s=3, c="#1f4e79", zorder=2, label=f"panorama off the routes ({len(off):,})")
    drawn = routes[:PLOTTED_ROUTES]
    if len(routes) > len(drawn):  # the panoramas of the routes not drawn, so the map still shows every node
        rest = g[on[g]]
        ax.scatter(x[rest], y[rest], s=3, c="#7f9fbf", zorder=2,
                   label=f"panorama on a route ({len(rest):,}; {len(drawn)} of {len(routes):,} routes drawn)")
    cmap = plt.get_cmap("tab20")
    for i, r in enumerate(drawn):
        idx = g[np.asarray(env.env_ids(r["nodes"]), dtype=np.int64)]
        ax.plot(x[idx], y[idx], "o-", color=cmap(i % 20), ms=2.5, lw=1.4, zorder=3)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or f"environment graph: {len(env.nodes):,} panorama nodes of {len(nodes):,} locations, "
                 f"{len(env.edges):,} edges (routes: dots are their panoramas)", fontsize=9)
    ax.legend(loc="lower right", fontsize=8, markerscale=3)
    fig.tight_layout()
    path = folder / "map.png"
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
