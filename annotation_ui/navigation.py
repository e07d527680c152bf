"""The street graph a follower walks on, and the metrics a walk is scored with.

This module is the app's only contact with ``navigation.graph`` (the project's
one street graph), ``navigation.env`` (the paper's action space) and
``navigation.evaluate`` (NE, SR, SPL, nDTW, SDTW, TC, SPD, SED), so humans and
models move and are scored by the same code, on the same graph.

Which graph: when the panos stage wrote the environment graph
(``panos/env/``, pipeline/envgraph.py: the nodes with a panorama, the
image-less ones contracted out), the follower walks that, as the models do:
one move is one environment edge, to the next node with a panorama, its length
the road's summed over the contracted nodes and its heading the road's first
segment. Without one (a region imaged before every node had a panorama) it
walks the city graph (``graph/``). Either way the nodes are named by their
city-graph ids, the ids the rest of the app stores (route payloads, follow
steps, the panorama index): :meth:`RegionGraph.on_environment` relabels the
environment's edges once, and :meth:`RegionGraph.express` re-expresses a city
route on the walk graph (the nodes without a panorama dropped).

Actions are the paper's nine (section 4): ``i = 0..7`` moves towards
``i * 45`` degrees *relative to the agent's heading* (0 = straight on, 2 = right,
4 = back, 6 = left; each covers +-22.5 degrees), 8 = stop. A move turns onto the
outgoing road with the least angular distance to that direction and goes one
node along it; the new heading is that road's bearing.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from core.errors import InputFileError
from navigation.env import GraphEnv, State
from navigation.evaluate import score_episode
from navigation.graph import Graph
from pipeline.artifacts import RegionPaths
from pipeline.envgraph import EnvGraph

from .reloading import Reloading

N_MOVES = 8
STOP = 8
#: What each action is called on the page (relative to the heading).
ACTION_NAMES = ("forward", "forward-right", "right", "back-right", "back", "back-left", "left", "forward-left", "stop")
#: How far (degrees) an environment node may sit from its city-graph node before the two are called different graphs.
_SAME_PLACE_DEG = 1e-5


class GraphMissingError(FileNotFoundError):
    """A region has no graph to walk on (or one that cannot be read)."""


@dataclass(frozen=True)
class Move:
    node: int
    heading_deg: float
    length_m: float
    moved: bool


class RegionGraph:
    """A region's walk graph (directed): stepping, road bearings, lengths and scoring, in city-graph node ids.

    A thin front of the project's one graph, :class:`navigation.graph.Graph`
    (``graph``), and the paper's relative-action environment on it (``env``):
    humans step and are scored by the same code as the models. Built from the
    city graph's ``nodes`` and ``edges``, or with :meth:`on_environment` from
    the environment graph, whose nodes it names by their city ids (a city node
    without a panorama is then no node of the walk: :meth:`has_node` is False).
    """

    def __init__(self, nodes, edges, *, walkable: np.ndarray | None = None):
        self.graph = Graph(nodes, edges)
        self.env = GraphEnv(self.graph, mode="relative", no_road="nearest")
        #: Node coordinates, indexed by (city) node id.
        self.lat, self.lon = self.graph.lat, self.graph.lon
        self.n_nodes = self.graph.n
        #: Per city node: is it a node of the walk (has a panorama)? None: every node (the city graph).
        self.walkable = None if walkable is None else np.asarray(walkable, dtype=bool)

    @property
    def on_env(self) -> bool:
        """Is this the environment graph (``panos/env/``) rather than the city graph?"""
        return self.walkable is not None

    @classmethod
    def on_environment(cls, nodes: pd.DataFrame, env: EnvGraph, *, where: str = "panos/env") -> RegionGraph:
        """The environment graph ``env`` with its nodes named by city id; ``nodes`` are the city graph's.

        Raises ``ValueError`` (one line naming ``where``) when ``env`` was built
        from another graph: a node outside the city graph, or somewhere else.
        """
        nodes = nodes.sort_values("node_id").reset_index(drop=True)
        n = len(nodes)
        gid = env.graph_ids
        if gid.size and (gid.min() < 0 or gid.max() >= n):
            msg = (f"{where} names city node {int(gid.max())}, but graph/nodes.parquet has {n:,} nodes; the graph "
                   "was rebuilt after the panoramas: run the panos stage again (`make panos`).")
            raise ValueError(msg)
        lat, lon = nodes["lat"].to_numpy(float), nodes["lon"].to_numpy(float)
        off = np.maximum(np.abs(lat[gid] - env.nodes["lat"].to_numpy(float)),
                         np.abs(lon[gid] - env.nodes["lon"].to_numpy(float))) if gid.size else np.zeros(0)
        if (off > _SAME_PLACE_DEG).any():
            k = int(np.argmax(off))
            msg = (f"{where} node {k} (city node {int(gid[k])}) is not where graph/nodes.parquet puts that node; the "
                   "graph was rebuilt after the panoramas: run the panos stage again (`make panos`).")
            raise ValueError(msg)
        e = env.edges
        edges = pd.DataFrame({"u": gid[e["u"].to_numpy(np.int64)], "v": gid[e["v"].to_numpy(np.int64)],
                              "length_m": e["length_m"].to_numpy(float),
                              "bearing_deg": e["bearing_deg"].to_numpy(float)})
        walkable = np.zeros(n, dtype=bool)
        walkable[gid] = True
        return cls(nodes[["node_id", "lat", "lon"]], edges, walkable=walkable)

    @classmethod
    def read(cls, graph_dir: str | os.PathLike) -> RegionGraph:
        """The walk graph of the region whose city graph is ``graph_dir`` (``data/<region>/graph``), as the app has it.

        The environment graph beside it (``data/<region>/panos/env/``) when the
        panos stage wrote one, else the city graph. Raises :class:`GraphMissingError`.
        """
        g = Path(graph_dir)
        return _load(g / "nodes.parquet", g / "edges.parquet", RegionPaths(g.parent).env_dir)

    def has_node(self, node: int) -> bool:
        node = int(node)
        return 0 <= node < self.n_nodes and (self.walkable is None or bool(self.walkable[node]))

    def express(self, nodes) -> list[int]:
        """Re-express a city-graph node sequence on the walk graph: its nodes that are nodes of the walk, in order.

        On the environment graph this is the route through its panoramas (as
        ``EnvGraph.env_ids``, in city ids); a node repeated at once counts once.
        On the city graph a route comes back as it is.
        """
        out: list[int] = []
        for x in nodes:
            x = int(x)
            if self.has_node(x) and (not out or out[-1] != x):
                out.append(x)
        return out

    def is_path(self, nodes) -> bool:
        """Is every node a node of the walk and every step an edge of it?"""
        nodes = [int(x) for x in nodes]
        return all(self.has_node(x) for x in nodes) and all(
            self.graph.edge_index(a, b) >= 0 for a, b in itertools.pairwise(nodes))

    def roads(self, node: int) -> list[tuple[int, float]]:
        """Return ``(next node, bearing)`` of every road leaving ``node``."""
        if not self.has_node(node):
            return []
        return [(v, b) for v, b, _ in self.graph.out_edges(int(node))]

    def step(self, node: int, heading_deg: float, action: int) -> Move:
        """Apply a moving action (0..7, relative to the heading); a dead end leaves the agent in place."""
        if isinstance(action, bool) or not 0 <= int(action) < N_MOVES:
            msg = f"A moving action is 0..{N_MOVES - 1}, got {action!r}."
            raise ValueError(msg)
        if not self.has_node(node):
            return Move(int(node), float(heading_deg), 0.0, False)
        k = self.env.edge_for(State(int(node), float(heading_deg)), int(action))
        if k < 0 or int(self.graph.indices[k]) == int(node):
            return Move(int(node), float(heading_deg), 0.0, False)
        return Move(int(self.graph.indices[k]), float(self.graph.bearings[k]) % 360.0, float(self.graph.weights[k]),
                    True)

    def moves(self, node: int, heading_deg: float) -> list[dict]:
        """For each of the 8 moving actions: where it leads (relative bearing of the road taken), or None."""
        out = []
        for i in range(N_MOVES):
            m = self.step(node, heading_deg, i)
            out.append({"action": i, "to": m.node if m.moved else None,
                        "rel_deg": round((m.heading_deg - heading_deg) % 360.0, 1) if m.moved else None})
        return out

    def path_length(self, nodes: list[int]) -> float:
        """Return the length in metres of a node path on the walk graph (:meth:`express` first).

        A stay or a step that is no edge adds nothing.
        """
        g, total = self.graph, 0.0
        for a, b in itertools.pairwise(self.express(nodes)):
            k = g.edge_index(a, b)
            total += float(g.weights[k]) if k >= 0 else 0.0
        return total

    def score(self, gold: list[int], pred: list[int], *, threshold_m: float = 100.0, extra: float = 0.3) -> dict:
        """Score one walk on the walk graph with ``navigation.evaluate`` (the metrics the models are scored with).

        Both sequences are :meth:`express`-ed first, so a gold route stored
        with the city graph's every node scores as its environment route.
        """
        return score_episode(self.graph, self.express(gold), self.express(pred), threshold_m=threshold_m, extra=extra)


def _load(nodes_path: Path, edges_path: Path, env_dir: Path) -> RegionGraph:
    """Read the walk graph: the environment graph in ``env_dir`` when there is one, else the city graph."""
    try:
        nodes = pd.read_parquet(nodes_path, columns=["node_id", "lat", "lon"])
        if (env_dir / "nodes.parquet").exists() or (env_dir / "edges.parquet").exists():
            return RegionGraph.on_environment(nodes, EnvGraph.read(env_dir, n_graph=len(nodes)), where=str(env_dir))
        return RegionGraph(nodes, pd.read_parquet(edges_path, columns=["u", "v", "length_m", "bearing_deg"]))
    except (InputFileError, OSError, ValueError, KeyError) as e:
        msg = f"The graph to walk on ({str(nodes_path.parent)!r}) cannot be read: {e}"
        raise GraphMissingError(msg) from e


_GRAPHS: Reloading[RegionGraph] = Reloading()


def region_graph(data_dir: str | Path, region: str) -> RegionGraph:
    """Load the region's walk graph once per process (reloaded when its files change: ``annotation_ui.reloading``).

    That is ``data/<region>/panos/env/`` (the environment graph) with the city
    graph's coordinates when the panos stage wrote it, else ``data/<region>/graph``.
    """

    def files() -> tuple[Path, ...]:
        paths = RegionPaths.of(region, data_dir)
        return paths.nodes, paths.edges, paths.env_dir / "nodes.parquet", paths.env_dir / "edges.parquet"

    def build(times: tuple[float, ...]) -> RegionGraph:
        nodes, edges, env_nodes, _ = files()
        if not times[0] or not times[1]:
            msg = (f"Region {region!r} has no graph ({str(nodes.parent)!r}); run the graph stage before "
                   "publishing follow tasks.")
            raise GraphMissingError(msg)
        return _load(nodes, edges, env_nodes.parent)

    return _GRAPHS.get((str(data_dir), region), files, build)


def sector_of(rel_deg: float) -> int:
    """Return the moving action whose 45-degree sector holds a relative bearing."""
    return int(((float(rel_deg) % 360.0) + 22.5) // 45.0) % N_MOVES


#: The metrics averaged into the Human row (Table 3 reports SPL, navigation error, total steps).
ROW_METRICS = ("spl", "ne_m", "success", "ndtw", "sdtw", "tc", "spd_m", "sed", "steps")


def human_row(results: list[dict]) -> list[dict]:
    """Average walks into rows per ``source`` (human / simulated) and ``level``, plus each source's all-levels row.

    ``results`` are ``{"source", "level", "metrics"}`` dicts. SPL, SR, TC, nDTW,
    SDTW and SED are fractions (the paper prints SPL in percent); NE and SPD in metres.
    """
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        m = r.get("metrics") or {}
        if not m:
            continue
        groups.setdefault((r.get("source") or "human", str(r.get("level") or "?")), []).append(m)
        groups.setdefault((r.get("source") or "human", "all"), []).append(m)
    rows = []
    for (source, level), ms in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] == "all", kv[0][1])):
        row = {"source": source, "level": level, "n": len(ms)}
        for k in ROW_METRICS:
            vals = [float(m[k]) for m in ms if m.get(k) is not None]
            row[k] = round(float(np.mean(vals)), 4) if vals else None
        rows.append(row)
    return rows
