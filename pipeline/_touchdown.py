"""The release's Touchdown view: ``graph/nodes.txt``, ``graph/links.txt`` and ``touchdown/{train,dev,test}.json``.

Touchdown (lil-lab/touchdown, ``graph_loader.py`` and ``base_navigator.py``)
and ORAR (raphael-sch/map2seq_vln, ``vln/graph_loader.py``, ``vln/env.py``,
``vln/utils.py``) read a street graph from two comma-separated text files
with **no header row**:

* ``nodes.txt``: ``panoid,pano_yaw_angle,lat,lng``; the yaw is parsed with
  ``int()``;
* ``links.txt``: ``start_panoid,heading,end_panoid``; the heading is parsed
  with ``int()`` (ORAR: ``float()``), and a node's neighbours are a dict
  keyed by that heading, so two links out of one node with the same heading
  leave only the later one.

Their navigator's state is ``(panoid, heading)``: ``forward`` follows the link
whose heading *equals* the current heading (else it stays put) and then faces
the new node's link nearest that heading; ``left`` / ``right`` face the next
link counter-clockwise / clockwise. A move into a node with fewer than two
links is refused (their graph boundary). Episodes start at
``(route_panoids[0], start_heading)``.

What this module guarantees, so that both navigators walk every gold path:

* one panoid per graph node (its first panorama id, else ``node-<id>``), free
  of commas and whitespace, and unique;
* integer headings, each link's great-circle bearing rounded half up
  (``359.5`` -> ``0``), and **distinct per node**: when two links out of one
  node round to the same degree, the link nearest that degree keeps it and
  the other takes the nearest free degree to its own bearing (a tie goes
  clockwise, as rounding half up does), usually a 1 degree nudge. Every nudge is recorded in
  ``graph/links_precise.csv`` (``nudge_deg``) and counted in the manifest
  (``graph.touchdown.heading_nudges``);
* ``start_heading`` / ``end_heading`` of a Touchdown record are the integer
  headings of the route's first and last link, so the first gold action is
  ``forward``.

What it cannot change: a route that enters a node with fewer than two links
(a dead end, or a one-way street when the graph honours ``oneway``) cannot be
walked by their navigators. The route sampler never ends a route at such a
node (``dead_end_destination``); on a pedestrian graph (``ignore_oneway =
true``, as Touchdown's is) that leaves none. On a one-way graph the records
that pass through a one-way street are written anyway (the same episodes as
``routes/``) and counted in ``graph.touchdown.records_not_walkable`` with a
warning.

The exact values stay beside the Touchdown files: ``graph/nodes_precise.csv``
(``panoid,node_id,yaw,yaw_deg,lat,lng``) and ``graph/links_precise.csv``
(``start,heading,end,u,v,bearing_deg,nudge_deg``), each with a header row.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import InputFileError
from core.geo import bearing_deg
from navigation.release import panoid_nodes  # noqa: F401  (moved: the evaluator reads it)

#: What a panoid may not hold: the files are comma-separated lines.
_BAD_PANOID = re.compile(r"[,\s]")


def node_panoids(n_nodes: int, panos) -> list[str]:
    """Return one Touchdown panoid per graph node: its first panorama id, else ``node-<id>``."""
    ids = [f"node-{i}" for i in range(n_nodes)]
    first = panos.sort_values("pano_id").drop_duplicates("node_id")
    for nid, pid in zip(first["node_id"].to_numpy(), first["pano_id"].to_numpy()):
        if 0 <= int(nid) < n_nodes:
            ids[int(nid)] = str(pid)
    return ids


def round_deg(x) -> np.ndarray:
    """Round degrees half up to integers in 0..359 (``359.5`` -> 0, ``0.5`` -> 1)."""
    return (np.floor(np.asarray(x, dtype=float) + 0.5).astype(np.int64)) % 360


def _circ(a, b) -> np.ndarray:
    d = np.abs((np.asarray(a, dtype=float) - np.asarray(b, dtype=float)) % 360.0)
    return np.minimum(d, 360.0 - d)


def distinct_headings(u: np.ndarray, bearing: np.ndarray) -> np.ndarray:
    """Return an integer heading per link, distinct among the links leaving each node.

    Each link gets its bearing rounded half up. Where two links of one node
    share a degree, the links of that node are placed in order of how close
    each is to its rounded degree (then bearing, then position), each taking
    the free degree nearest its own bearing (a tie goes to the degree clockwise
    of it, as rounding half up does).
    Deterministic; a node has at most 360 links.
    """
    u = np.asarray(u, dtype=np.int64)
    bearing = np.asarray(bearing, dtype=float) % 360.0
    h = round_deg(bearing)
    if u.size == 0:
        return h
    key = u * 360 + h
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    clash = counts[inv] > 1
    if not clash.any():
        return h
    out = h.copy()
    degrees = np.arange(360)
    # Each clashing node's links in link order, found by binary search (not one pass over all links per node).
    by_node = np.argsort(u, kind="stable")
    sorted_u = u[by_node]
    nodes = np.unique(u[clash])
    lo, hi = np.searchsorted(sorted_u, nodes, side="left"), np.searchsorted(sorted_u, nodes, side="right")
    for node, a, b in zip(nodes.tolist(), lo.tolist(), hi.tolist()):
        idx = by_node[a:b]
        if idx.size > 360:
            msg = f"Node {node} has {idx.size} links; Touchdown's integer headings allow at most 360."
            raise ValueError(msg)
        order = sorted(idx.tolist(), key=lambda i: (float(_circ(bearing[i], h[i])), float(bearing[i]), i))
        taken: set[int] = set()
        for i in order:
            free = np.asarray([d for d in degrees.tolist() if d not in taken])
            dist = _circ(free, bearing[i])
            anticlockwise = ((free - bearing[i]) % 360.0) > 180.0  # a tie goes clockwise, as rounding half up does
            best = int(free[np.lexsort((free, anticlockwise, dist))[0]])
            out[i] = best
            taken.add(best)
    return out


@dataclass
class TouchdownGraph:
    """The Touchdown view of a city graph: one panoid and yaw per node, integer distinct headings per link."""

    panoid: list[str]
    yaw_deg: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    u: np.ndarray
    v: np.ndarray
    bearing: np.ndarray
    heading: np.ndarray
    dropped: dict = field(default_factory=dict)
    #: Filled by :meth:`record`: ids of records their navigators cannot walk, with why.
    not_walkable: dict = field(default_factory=dict)

    @classmethod
    def build(cls, nodes, edges, panos) -> TouchdownGraph:
        """Build from the release's nodes/edges and the panorama index (``node_id, pano_id, north_offset_deg``).

        A node's yaw is its panorama's: the compass heading of the image's centre column.
        """
        nodes = nodes.sort_values("node_id")
        n = len(nodes)
        panoid = node_panoids(n, panos)
        bad = [p for p in panoid if not p or _BAD_PANOID.search(p)]
        if bad:
            msg = (f"Panorama id {bad[0]!r} holds a comma or whitespace ({len(bad):,} such ids); Touchdown's "
                   "graph/nodes.txt and links.txt are comma-separated, so rename them in panos/index.parquet.")
            raise InputFileError(msg)
        if len(set(panoid)) != n:
            msg = ("Two graph nodes got the same Touchdown panoid; a panorama id must name one node "
                   "(panos/index.parquet).")
            raise InputFileError(msg)
        yaw = np.zeros(n)
        first = panos.sort_values("pano_id").drop_duplicates("node_id")
        ids = first["node_id"].to_numpy(dtype=np.int64)
        ok = (ids >= 0) & (ids < n)
        yaw_col = "north_offset_deg" if "north_offset_deg" in first.columns else "heading_deg"
        yaw[ids[ok]] = first[yaw_col].to_numpy(dtype=float)[ok] % 360.0
        lat, lon = nodes["lat"].to_numpy(dtype=float), nodes["lon"].to_numpy(dtype=float)
        e = edges.sort_values(["u", "v"], kind="stable")
        u, v = e["u"].to_numpy(dtype=np.int64), e["v"].to_numpy(dtype=np.int64)
        b = (e["bearing_deg"].to_numpy(dtype=float) if "bearing_deg" in e.columns
             else bearing_deg(lat[u], lon[u], lat[v], lon[v])) % 360.0
        loop = u == v
        dup = np.zeros(u.size, dtype=bool)
        dup[1:] = (u[1:] == u[:-1]) & (v[1:] == v[:-1])
        keep = ~(loop | dup)
        dropped = {"self_loops": int(loop.sum()), "parallel_links": int((dup & ~loop).sum())}
        u, v, b = u[keep], v[keep], b[keep]
        return cls(panoid=panoid, yaw_deg=yaw, lat=lat, lon=lon, u=u, v=v, bearing=b,
                   heading=distinct_headings(u, b), dropped=dropped)

    # ---------------------------------------------------------------- lookups

    @property
    def n_links(self) -> np.ndarray:
        """Links leaving each node (Touchdown's ``len(node.neighbors)``)."""
        return np.bincount(self.u, minlength=len(self.panoid))

    def link_heading(self, a: int, b: int) -> int:
        """Return the integer heading of link ``a -> b`` (KeyError when there is none)."""
        if not hasattr(self, "_by_link"):
            self._by_link = dict(zip(zip(self.u.tolist(), self.v.tolist()), self.heading.tolist()))
        return int(self._by_link[(int(a), int(b))])

    def why_not_walkable(self, nodes) -> str | None:
        """Return why Touchdown's navigator cannot walk ``nodes`` from its first link's heading, or None."""
        if not hasattr(self, "_deg"):
            self._deg = self.n_links
        deg = self._deg
        for k, (a, b) in enumerate(zip(nodes[:-1], nodes[1:]), 1):
            try:
                self.link_heading(a, b)
            except KeyError:
                return f"move {k} from node {a} to node {b} is not a link"
            if deg[int(b)] < 2:
                return (f"node {b} (position {k}) has {int(deg[int(b)])} link(s) out; their navigator does not "
                        "enter a node with fewer than 2")
        return None

    def record(self, rec: dict) -> dict:
        """Return the Touchdown record of a release route record (and note whether it can be walked)."""
        nodes = [int(x) for x in rec["nodes"]]
        if len(nodes) > 1:
            try:
                start, end = self.link_heading(nodes[0], nodes[1]), self.link_heading(nodes[-2], nodes[-1])
            except KeyError as e:
                msg = (f"Route record {rec['id']!r} moves along {e.args[0]}, which is not an edge of "
                       "graph/edges.parquet; run `python -m pipeline routes` again on this graph.")
                raise InputFileError(msg) from e
        else:
            start = end = int(round_deg(self.yaw_deg[nodes[0]]))
        why = self.why_not_walkable(nodes)
        if why is not None:
            self.not_walkable[rec["id"]] = why
        return {"route_id": rec["id"], "route_panoids": [self.panoid[n] for n in nodes],
                "navigation_text": rec["instruction"]["text"], "start_heading": start, "end_heading": end}

    # ---------------------------------------------------------------- files

    def write(self, graph_dir: Path) -> dict:
        """Write nodes.txt / links.txt (Touchdown's format) and the *_precise.csv files; return their stats."""
        g = Path(graph_dir)
        g.mkdir(parents=True, exist_ok=True)
        pid = self.panoid
        yaw = round_deg(self.yaw_deg).tolist()
        lat, lon = self.lat.tolist(), self.lon.tolist()
        yd = self.yaw_deg.tolist()
        (g / "nodes.txt").write_text("".join(f"{pid[i]},{yaw[i]},{lat[i]:.7f},{lon[i]:.7f}\n" for i in range(len(pid))),
                                     encoding="utf-8")
        (g / "nodes_precise.csv").write_text(
            "panoid,node_id,yaw,yaw_deg,lat,lng\n"
            + "".join(f"{pid[i]},{i},{yaw[i]},{yd[i]:.3f},{lat[i]:.7f},{lon[i]:.7f}\n" for i in range(len(pid))),
            encoding="utf-8")
        u, v, h, b = self.u.tolist(), self.v.tolist(), self.heading.tolist(), self.bearing.tolist()
        nudge = (((self.heading - round_deg(self.bearing)) + 180) % 360 - 180).tolist()
        (g / "links.txt").write_text("".join(f"{pid[a]},{hh},{pid[c]}\n" for a, hh, c in zip(u, h, v)),
                                     encoding="utf-8")
        (g / "links_precise.csv").write_text(
            "start,heading,end,u,v,bearing_deg,nudge_deg\n"
            + "".join(f"{pid[a]},{hh},{pid[c]},{a},{c},{bb:.3f},{nd}\n" for a, hh, c, bb, nd in zip(u, h, v, b, nudge)),
            encoding="utf-8")
        return self.stats()

    def stats(self) -> dict:
        nudged = int((self.heading != round_deg(self.bearing)).sum())
        return {"format": "Touchdown graph_loader: no header, integer yaw and heading, distinct headings per node",
                "nodes": len(self.panoid), "links": int(self.u.size), "heading_nudges": nudged,
                "nodes_with_fewer_than_2_links": int((self.n_links < 2).sum()),
                "links_dropped": dict(self.dropped), "records_not_walkable": len(self.not_walkable),
                "not_walkable_examples": dict(sorted(self.not_walkable.items())[:5])}


def for_inputs(inputs) -> TouchdownGraph:
    """Return the Touchdown view of an export's inputs, built once per export."""
    td = getattr(inputs, "_touchdown_graph", None)
    if td is None:
        td = TouchdownGraph.build(inputs.nodes, inputs.edges, inputs.panos)
        inputs._touchdown_graph = td
    return td
