"""The export on the environment graph: every id of the release is a node that has its panorama.

The region's routes, panorama sequences, landmarks and panorama index name
city-graph nodes (``graph/``, a location every ``[network] spacing_m``). The
release's navigation graph is the environment graph the panos stage wrote
(``panos/env/``, pipeline/envgraph.py): the nodes with a panorama, numbered
``0..N-1``, the image-less ones contracted out. :func:`on_environment`
re-expresses every input on it before anything is written, so the records,
sub-routes, memory images, Touchdown files, GraphML and GeoPackage all name
environment nodes, and ``graph/nodes.txt`` is exactly the set of nodes with
imagery.

A route is re-expressed as its imaged nodes in order (a node merged onto a
neighbour's panorama counts once); its headings are the environment edges'
bearings (the road leaving each node) and its length their sum. A route that
crosses a gap in the imagery longer than ``envgraph.MAX_GAP_M`` has no
environment path and is left out with that reason.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from navigation.graph import Graph

from .envgraph import EnvGraph


def _route_on(env: EnvGraph, graph: Graph, route: dict) -> tuple[dict | None, np.ndarray, str]:
    """The route on the environment graph, its position map, and why it cannot be (or "")."""
    pos = env.positions(route["nodes"])
    nodes = env.env_ids(route["nodes"])
    if len(nodes) < 2:
        return None, pos, "fewer than 2 of its nodes have imagery"
    k = graph.edge_indices(nodes[:-1], nodes[1:])
    if (k < 0).any():
        at = nodes[int(np.argmin(k))]
        return None, pos, f"it crosses an imagery gap longer than the environment joins (after node {at})"
    headings = np.round(graph.bearings[k], 3).tolist()
    headings.append(headings[-1])
    return dict(route, nodes=nodes, headings_deg=headings, length_m=round(float(graph.weights[k].sum()), 3)), pos, ""


def _kept_positions(pos: np.ndarray) -> np.ndarray:
    """The city-sequence positions that start each environment position."""
    if pos.size == 0:
        return pos
    first = np.r_[True, pos[1:] != pos[:-1]] & (pos >= 0)
    return np.flatnonzero(first)


def _landmarks_on(lm: dict, pos: np.ndarray) -> dict:
    """Landmark positions and sub-routes mapped onto the environment route (what the records use, nothing else).

    The rest of a ``landmarks.jsonl`` row (candidates, objective terms, city
    nodes) is dropped: it is most of the row's size, and the export holds every
    route's row until the end.
    """
    last = int(pos[-1])

    def at(p: int) -> int:
        return max(0, min(last, int(pos[int(p)])))

    subs = []
    for s in lm["sub_routes"]:
        a, b = at(s[0]), at(s[-1])
        subs.append(list(range(a, b + 1)))
    return {"route_id": lm.get("route_id"), "landmarks": [at(p) for p in lm["landmarks"]], "sub_routes": subs}


def on_environment(inputs, env: EnvGraph):
    """Return ``inputs`` re-expressed on ``env`` (see the module docstring), with ``env_dropped`` filled."""
    graph = Graph(env.nodes, env.edges)
    routes, sequences, landmarks, dropped = {}, {}, {}, {}
    for rid, r in inputs.routes.items():
        new, pos, why = _route_on(env, graph, r)
        if new is None:
            dropped[rid] = why
            continue
        routes[rid] = new
        keep = _kept_positions(pos)
        if rid in inputs.sequences:
            seq = inputs.sequences[rid]
            sequences[rid] = dict(seq, nodes=new["nodes"], pano_ids=[seq["pano_ids"][i] for i in keep.tolist()])
        if rid in inputs.landmarks:
            landmarks[rid] = _landmarks_on(inputs.landmarks[rid], pos)
    panos = inputs.panos
    node = env.env_of[panos["node_id"].to_numpy(np.int64)]
    panos = panos[node >= 0].assign(node_id=node[node >= 0]).reset_index(drop=True)
    return replace(inputs, nodes=env.nodes, edges=env.edges, routes=routes, sequences=sequences,
                   landmarks=landmarks, panos=panos, env_dropped=dropped)
