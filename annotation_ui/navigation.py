"""The street graph a follower walks on, and the metrics a walk is scored with.

This module is the app's only contact with ``navigation.graph`` (the project's
one street graph), ``navigation.env`` (the paper's action space) and
``navigation.evaluate`` (NE, SR, SPL, nDTW, SDTW, TC, SPD, SED), so humans and
models move and are scored by the same code, on the same graph.

Actions are the paper's nine (section 4): ``i = 0..7`` moves towards
``i * 45`` degrees *relative to the agent's heading* (0 = straight on, 2 = right,
4 = back, 6 = left; each covers +-22.5 degrees), 8 = stop. A move turns onto the
outgoing road with the least angular distance to that direction and goes one
node along it; the new heading is that road's bearing.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from navigation.env import GraphEnv, State
from navigation.evaluate import score_episode
from navigation.graph import Graph
from pipeline.artifacts import RegionPaths

N_MOVES = 8
STOP = 8
#: What each action is called on the page (relative to the heading).
ACTION_NAMES = ("forward", "forward-right", "right", "back-right", "back", "back-left", "left", "forward-left", "stop")


class GraphMissingError(FileNotFoundError):
    """A region has no graph to walk on."""


@dataclass(frozen=True)
class Move:
    node: int
    heading_deg: float
    length_m: float
    moved: bool


class RegionGraph:
    """A region's directed street graph: stepping, road bearings, lengths and scoring.

    A thin front of the project's one graph, :class:`navigation.graph.Graph`
    (``graph``), and the paper's relative-action environment on it (``env``):
    humans step and are scored by the same code as the models.
    """

    def __init__(self, nodes, edges):
        self.graph = Graph(nodes, edges)
        self.env = GraphEnv(self.graph, mode="relative", no_road="nearest")
        #: Node coordinates, indexed by node id.
        self.lat, self.lon = self.graph.lat, self.graph.lon
        self.n_nodes = self.graph.n

    def has_node(self, node: int) -> bool:
        return 0 <= int(node) < self.n_nodes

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
        """Return the length in metres of a node path; a stay or a step that is no edge adds nothing."""
        g, total = self.graph, 0.0
        for a, b in itertools.pairwise(int(x) for x in nodes):
            k = g.edge_index(a, b) if a != b and self.has_node(a) and self.has_node(b) else -1
            total += float(g.weights[k]) if k >= 0 else 0.0
        return total

    def score(self, gold: list[int], pred: list[int], *, threshold_m: float = 100.0, extra: float = 0.3) -> dict:
        """Score one walk with ``navigation.evaluate`` (the metrics the models are scored with)."""
        return score_episode(self.graph, list(gold), list(pred), threshold_m=threshold_m, extra=extra)


_CACHE: dict[tuple[str, float, float], RegionGraph] = {}
_LOCK = threading.Lock()


def region_graph(data_dir: str | Path, region: str) -> RegionGraph:
    """Load ``data/<region>/graph`` once per process (reloaded when the files change)."""
    paths = RegionPaths.of(region, data_dir)
    g, nodes_path, edges_path = paths.graph_dir, paths.nodes, paths.edges
    if not nodes_path.exists() or not edges_path.exists():
        msg = f"Region {region!r} has no graph ({str(g)!r}); run the graph stage before publishing follow tasks."
        raise GraphMissingError(msg)
    key = (str(g.resolve()), nodes_path.stat().st_mtime, edges_path.stat().st_mtime)
    with _LOCK:
        hit = _CACHE.get(key)
        if hit is None:
            for k in [k for k in _CACHE if k[0] == key[0]]:
                del _CACHE[k]
            hit = RegionGraph(pd.read_parquet(nodes_path),
                              pd.read_parquet(edges_path, columns=["u", "v", "length_m", "bearing_deg"]))
            _CACHE[key] = hit
        return hit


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
