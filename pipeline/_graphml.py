"""The city graph as GraphML in osmnx's layout: ``graph.graphml``.

``osmnx.load_graphml(path)`` (and ``networkx.read_graphml``) load it into a
MultiDiGraph keyed ``(u, v, 0)`` that osmnx's plotting, stats and routing take
as is. The layout is the one ``osmnx.save_graphml`` writes (osmnx 2.x,
``osmnx/io.py``): every value is a string (``load_graphml`` parses them back
and calls ``str`` methods on each), and ``load_graphml`` converts these names:

- graph: ``crs`` (``epsg:4326``; osmnx's plotting, bearings and projection
  read it) and ``simplified`` (``False``: our graph is densified, the opposite
  of simplified, so ``osmnx.simplify_graph`` may still be applied);
- nodes: the id (an int: our contiguous ``node_id``), ``x`` = longitude,
  ``y`` = latitude (WGS84 degrees), ``street_count`` (int: distinct undirected
  neighbours, our ``degree``); kept as strings: ``osm_id`` (the OSM node id,
  ``-1`` for a densified node: pass ``node_dtypes={"osm_id": int}``);
- edges: ``osmid`` (int: the OSM way id), ``length`` (float, metres,
  haversine), ``bearing`` (float, degrees, 0 = north, clockwise: the initial
  great-circle bearing, which ``osmnx.bearing.add_edge_bearings`` reproduces),
  ``oneway`` (bool: True when the graph has no edge back from ``v`` to ``u``);
  kept as strings: ``highway`` and ``name`` (left out when the way has none, as
  osmnx does).

Not written: ``reversed`` (osmnx's flag for an edge drawn against its OSM way's
node order), because ``edges.parquet`` does not record the way's direction and
nothing in osmnx's analysis reads it; ``geometry`` (every edge is straight
between densified nodes ~10 m apart). The file is a pure function of
``nodes.parquet`` and ``edges.parquet``, so exports stay byte-identical.
"""

from __future__ import annotations

import re
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from core.io import write_bytes

_HEAD = ('<?xml version="1.0" encoding="utf-8"?>\n'
         '<graphml xmlns="http://graphml.graphdrawing.org/xmlns" '
         'xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
         'xsi:schemaLocation="http://graphml.graphdrawing.org/xmlns '
         'http://graphml.graphdrawing.org/xmlns/1.0/graphml.xsd">\n')
#: (GraphML key id, element, attribute name), in the order they are declared.
_KEYS = [
    ("g0", "graph", "crs"), ("g1", "graph", "simplified"), ("g2", "graph", "created_with"), ("g3", "graph", "name"),
    ("n0", "node", "y"), ("n1", "node", "x"), ("n2", "node", "street_count"), ("n3", "node", "osm_id"),
    ("e0", "edge", "osmid"), ("e1", "edge", "length"), ("e2", "edge", "bearing"), ("e3", "edge", "oneway"),
    ("e4", "edge", "highway"), ("e5", "edge", "name"),
]
#: Characters XML 1.0 does not allow, even escaped.
_BAD_XML = re.compile("[\x00-\x08\x0b\x0c\x0e-\x1f\ufffe\uffff]")


def _text(value) -> str:
    return escape(_BAD_XML.sub("", str(value)))


def graphml_text(nodes, edges, *, name: str | None = None) -> str:
    """Return the GraphML document of a graph given as ``nodes.parquet`` / ``edges.parquet`` frames."""
    nodes = nodes.sort_values("node_id", kind="stable")
    edges = edges.sort_values(["u", "v"], kind="stable")
    node_id = nodes["node_id"].to_numpy(dtype=np.int64)
    n = int(node_id.max()) + 1 if len(node_id) else 0
    if "degree" in nodes.columns:
        street_count = nodes["degree"].to_numpy(dtype=np.int64)
    else:  # distinct undirected neighbours, from the edges
        a = np.minimum(edges["u"].to_numpy(), edges["v"].to_numpy()).astype(np.int64)
        b = np.maximum(edges["u"].to_numpy(), edges["v"].to_numpy()).astype(np.int64)
        key = np.unique(a * n + b)
        cnt = np.bincount(key // n, minlength=n) + np.bincount(key % n, minlength=n)
        street_count = cnt[node_id]
    osm = nodes["osm_id"].to_numpy(dtype=np.int64) if "osm_id" in nodes.columns else np.full(len(nodes), -1)
    u = edges["u"].to_numpy(dtype=np.int64)
    v = edges["v"].to_numpy(dtype=np.int64)
    fwd = u * n + v
    oneway = ~np.isin(v * n + u, fwd)
    way = edges["way_id"].to_numpy(dtype=np.int64) if "way_id" in edges.columns else np.full(len(edges), -1)
    highway = edges["highway"].astype(str).tolist() if "highway" in edges.columns else [""] * len(edges)
    names = edges["name"].fillna("").astype(str).tolist() if "name" in edges.columns else [""] * len(edges)

    out = [_HEAD]
    out += [f'<key id="{k}" for="{el}" attr.name="{a}" attr.type="string"/>\n' for k, el, a in _KEYS]
    out.append('<graph edgedefault="directed">\n')
    out.append('<data key="g0">epsg:4326</data>\n<data key="g1">False</data>\n'
               '<data key="g2">talk2nav-toolkit</data>\n')
    if name:
        out.append(f'<data key="g3">{_text(name)}</data>\n')
    for i, lat, lon, sc, o in zip(node_id.tolist(), nodes["lat"].astype(float).tolist(),
                                  nodes["lon"].astype(float).tolist(), street_count.tolist(), osm.tolist()):
        out.append(f'<node id="{i}"><data key="n0">{lat!r}</data><data key="n1">{lon!r}</data>'
                   f'<data key="n2">{sc}</data><data key="n3">{o}</data></node>\n')
    lengths, bearings = edges["length_m"].astype(float).tolist(), edges["bearing_deg"].astype(float).tolist()
    for a, b, w, ln, br, ow, hw, nm in zip(u.tolist(), v.tolist(), way.tolist(), lengths, bearings, oneway.tolist(),
                                           highway, names):
        out.append(f'<edge source="{a}" target="{b}"><data key="e0">{w}</data><data key="e1">{ln!r}</data>'
                   f'<data key="e2">{br!r}</data><data key="e3">{ow}</data>')
        if hw:
            out.append(f'<data key="e4">{_text(hw)}</data>')
        if nm:
            out.append(f'<data key="e5">{_text(nm)}</data>')
        out.append("</edge>\n")
    out.append("</graph>\n</graphml>\n")
    return "".join(out)


def write_graphml(path: str | Path, nodes, edges, *, name: str | None = None, atomic: bool = True) -> None:
    """Write ``graph.graphml`` (atomically unless ``atomic=False``, e.g. inside a folder renamed as a whole)."""
    data = graphml_text(nodes, edges, name=name).encode("utf-8")
    if atomic:
        write_bytes(path, data)
    else:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
