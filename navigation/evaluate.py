"""Score navigation predictions against a release: SPL, NE, steps, SR, TC, SPD, SED, nDTW, SDTW.

``python -m navigation evaluate --release DIR --split test --predictions FILE.json``
prints a table per difficulty level (1-4 landmarks and All) and, with
``--out``, writes the same as JSON, plus the paper's figure (SPL, navigation
error and steps against the extra trajectory length 0-300% and against the
destination threshold) as a PNG. ``--baseline random|oracle`` makes the
predictions itself. ``python -m pipeline evaluate`` (and its alias ``eval``) is the
same command, as a pipeline stage.

Predictions are the R2R submission shape: a JSON list (or JSON lines) of
``{"instr_id": ..., "trajectory": [node_id, ...]}``. ``instr_id`` is the
release record id itself (``desc-...-0`` for a full route, ``desc-...-0/L2-1``
for a 2-landmark sub-route): one record is one instruction, so R2R's
``<path_id>_<k>`` has nothing left to encode, and a single file can hold every
level. ``id`` is read as a synonym (the earlier JSON-lines format). A
trajectory item is a node id (an int or its digits), a panorama id of the
release (Touchdown's ``route_panoids``, so a Touchdown-style trajectory of
pano ids scores as it is), or an R2R ``[node_id, heading, elevation]`` triple
of either; only the node is used. Instead of ``trajectory`` an entry may give
``actions`` (0-8), rolled out from the start node and heading with
``--mode`` and ``--no-road`` (see :mod:`navigation.env`).

Every trajectory is checked before anything is scored: its instr_id is a
record of the split, appears once, it starts at the start node, every node
exists and every move is an edge. All problems are collected and reported in
one line that names the file. Ids of the split at a level not asked for are
skipped. A record without a prediction is ``missing`` and, as leaderboards do,
scores as a failure (SR and SPL 0, NE the start's distance to the goal);
``--only-submitted`` scores only the submitted episodes and says so. ``--out``
holds every episode's metrics (``per_episode``; for ``--repeats`` > 1, those
of repeat 0, every repeat entering the means and ``sd_over_repeats``).

Budget: a trajectory longer than the ground truth x (1 + ``extra``) metres
is cut to its longest prefix within the budget (paper section 5: 30% extra).
A repeated node (the agent stayed put) is not a move and is dropped first.

Definitions (/work/shared/DESIGN.md, "Metrics"), per episode, then averaged:

* **NE** ``ne_m``: the *straight-line* (great-circle) distance in metres from
  the final node to the goal; ``ne_graph_m`` is the same along the graph.
* **Success** ``success``: NE <= ``threshold_m`` (100 m in the paper).
* **SPL**: S * l / max(p, l), l the shortest-path length start -> goal along
  the graph, p the length of the (truncated) trajectory; ``path_length_m`` is
  that p as walked (a path that stops short is shorter than l).
* **Steps** ``steps``: moves made (all episodes; ``steps_success``: over
  successful episodes only, the paper's wording).
* **TC** (Touchdown): the final node is the goal or joined to it by an edge.
* **SPD** ``spd_m``: the shortest-path distance along the graph from the final
  node to the goal, in metres (Touchdown's code counts edges; ours are weighted).
* **SED**: TC * (1 - Levenshtein(Q, R) / max(|Q|, |R|)) over node sequences.
* **nDTW**: exp(-DTW(R, Q) / (|R| * d_th)), the DTW step cost the great-circle
  distance between nodes, d_th = ``threshold_m``; **SDTW** = S * nDTW.

Rates are fractions in the JSON and percentages in the printed table (as in
the paper's tables).

Speed: everything runs on flat arrays. One Dijkstra per distinct goal (on the
reversed graph, stopped once the episodes' nodes are settled) gives the graph
distances, and one numba pass computes DTW and Levenshtein for *every prefix*
of every trajectory at once, so the budget and threshold sweeps of the figure
are array lookups, not re-scoring. A release is scored in chunks of episodes
whose sums are added up (:mod:`navigation._evalchunks`): memory is one chunk's,
whatever the number of episodes and repeats.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from core.io import atomic_path, read_jsonl

from . import _navkernels as K
from ._evalchunks import (
    CHUNK_EPISODES,  # noqa: F401  (public here, with the metrics' names and the sweeps' x values)
    METRICS,
    SWEEP_EXTRA,
    SWEEP_THRESHOLD_M,  # noqa: F401
    Golds,
    Tally,
    check_options,
    chunks,
    episode_rows,
    segment_cumsum,
)
from .env import STOP, GraphEnv, State, default_max_actions, random_walk_key, random_walks
from .errors import ConfigError, InputFileError
from .graph import Graph
from .options import DEFAULT_EXTRA, DEFAULT_THRESHOLD_M, LEVEL_KEYS
from .release import Release, load_release, panoid_nodes

log = logging.getLogger(__name__)

RATES = ("spl", "success", "tc", "sed", "ndtw", "sdtw", "truncated")
#: The paper's "Random" rows: Table 5 (SPL by landmarks) and Table 3 (4 landmarks: SPL, NE, total steps).
PAPER_RANDOM = {"1": {"spl": 0.3105}, "2": {"spl": 0.1695}, "3": {"spl": 0.0904},
                "4": {"spl": 0.0288, "ne_m": 1986.23, "steps": 52.1}}
_EPS = 1e-9


# --------------------------------------------------------------------------- scoring


def _flatten(seqs, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(ptr, nodes)`` of node sequences with consecutive repeats (stays) dropped."""
    lens = np.fromiter((len(s) for s in seqs), dtype=np.int64, count=len(seqs))
    flat = np.concatenate([np.asarray(s, dtype=np.int64).reshape(-1) for s in seqs]) if seqs else np.zeros(0, np.int64)
    return _drop_stays(np.concatenate([[0], np.cumsum(lens)]).astype(np.int64), flat, what)


def _drop_stays(ptr: np.ndarray, flat: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(ptr, nodes)`` of flat node sequences (``flat[ptr[e]:ptr[e + 1]]``) with consecutive repeats dropped."""
    lens = np.diff(ptr)
    if (lens == 0).any():
        msg = f"Every {what} needs at least one node; {int((lens == 0).sum()):,} are empty."
        raise ValueError(msg)
    if lens.size == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int64)
    starts = ptr[:-1]
    keep = np.ones(flat.size, dtype=bool)
    keep[1:] = flat[1:] != flat[:-1]
    keep[starts] = True
    if keep.all():
        return np.asarray(ptr, dtype=np.int64), np.asarray(flat, dtype=np.int64)
    counts = np.add.reduceat(keep.astype(np.int64), starts)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), flat[keep]


def _step_lengths(graph: Graph, ptr: np.ndarray, nodes: np.ndarray, what: str) -> np.ndarray:
    """Return the length of the move into each position (0 at each start); raise on a node or move off the graph."""
    bad = (nodes < 0) | (nodes >= graph.n)
    if bad.any():
        msg = f"The {what} visits node {int(nodes[bad][0])}, which is not in the graph (0..{graph.n - 1})."
        raise ValueError(msg)
    inner = np.ones(nodes.size, dtype=bool)
    inner[ptr[:-1]] = False  # the first node of an episode is reached by no move
    pos = np.flatnonzero(inner)
    k = K.find_edges(graph.indptr, graph.indices, nodes[pos - 1], nodes[pos])
    if (k < 0).any():
        i = int(pos[k < 0][0])
        msg = f"The {what} steps from node {int(nodes[i - 1])} to node {int(nodes[i])}, which no edge joins."
        raise ValueError(msg)
    out = np.zeros(nodes.size)
    out[pos] = graph.weights[k]
    return out


def _cumsum_within(ptr: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Running sums restarted at each sequence: a sequence's lengths do not depend on the others scored with it."""
    return segment_cumsum(np.asarray(ptr, dtype=np.int64), np.asarray(x, dtype=np.float64))


class Scores:
    """Every metric of a batch of episodes at every prefix of its trajectories; :meth:`at` applies a budget.

    ``golds[e]`` and ``preds[e]`` are node sequences. A prediction must start
    at its gold start node and move along edges; anything else raises
    ``ValueError``. ``missing[e]`` marks an episode with no prediction (its
    ``preds[e]`` is the start node alone): it scores as a failure, SR, SPL,
    TC, SED, nDTW and SDTW 0, with NE, SPD and ``ne_graph_m`` the start's
    distance to the goal and no steps, as leaderboards score a missing entry.
    """

    def __init__(self, graph: Graph, golds, preds, missing=None):
        if len(golds) != len(preds):
            msg = f"golds and preds must pair up, got {len(golds):,} and {len(preds):,}."
            raise ValueError(msg)
        self._score(graph, _flatten(golds, "ground-truth route"), _flatten(preds, "trajectory"), missing)

    @classmethod
    def from_flat(cls, graph: Graph, golds: tuple[np.ndarray, np.ndarray], preds: tuple[np.ndarray, np.ndarray],
                  missing=None) -> Scores:
        """Score episodes given as flat arrays: ``golds`` and ``preds`` are ``(ptr, nodes)``, episode ``e`` at
        ``nodes[ptr[e]:ptr[e + 1]]`` (no lists of Python ints are made)."""
        if len(golds[0]) != len(preds[0]):
            msg = f"golds and preds must pair up, got {len(golds[0]) - 1:,} and {len(preds[0]) - 1:,}."
            raise ValueError(msg)
        self = cls.__new__(cls)
        self._score(graph, _drop_stays(*golds, "ground-truth route"), _drop_stays(*preds, "trajectory"), missing)
        return self

    def _score(self, graph: Graph, golds: tuple[np.ndarray, np.ndarray], preds: tuple[np.ndarray, np.ndarray],
               missing) -> None:
        self.gptr, self.gold = golds
        self.pptr, self.pred = preds
        E = len(self.gptr) - 1
        self.missing = np.zeros(E, dtype=bool) if missing is None else np.asarray(missing, dtype=bool)
        if self.missing.shape != (E,):
            msg = f"missing must flag each of the {E:,} episodes, got shape {self.missing.shape}."
            raise ValueError(msg)
        self.graph = graph
        self.n = E
        g_first, p_first = self.gold[self.gptr[:-1]], self.pred[self.pptr[:-1]]
        if (g_first != p_first).any():
            e = int(np.flatnonzero(g_first != p_first)[0])
            msg = f"The trajectory starts at node {int(p_first[e])}, not at the route's start node {int(g_first[e])}."
            raise ValueError(msg)
        self.gold_m = _cumsum_within(self.gptr, _step_lengths(graph, self.gptr, self.gold, "ground-truth route"))
        self.gold_len_m = self.gold_m[self.gptr[1:] - 1]
        self.cum_m = _cumsum_within(self.pptr, _step_lengths(graph, self.pptr, self.pred, "trajectory"))
        self.plen = np.diff(self.pptr)
        self.glen = np.diff(self.gptr)
        self.goal = self.gold[self.gptr[1:] - 1]
        goal_at = np.repeat(self.goal, self.plen)
        # Graph distances to the goal: each trajectory's nodes, then its start (for l).
        tptr = self.pptr + np.arange(E + 1)
        targets = np.empty(self.pred.size + E, dtype=np.int64)
        targets[np.arange(self.pred.size) + np.repeat(np.arange(E), self.plen)] = self.pred
        targets[tptr[1:] - 1] = g_first
        order = np.argsort(self.goal, kind="stable").astype(np.int64)
        d = K.distances_to_goals(graph.rindptr, graph.rindices, graph.rweights, self.goal, order, tptr, targets)
        self.shortest_m = d[tptr[1:] - 1]
        self.graph_m = np.delete(d, tptr[1:] - 1)
        self.ne_at = K.great_circle_m(graph.xyz, self.pred, goal_at)
        self.tc_at = K.adjacent_or_equal(graph.indptr, graph.indices, self.pred, goal_at)
        self.dtw_at, self.lev_at = K.prefix_dtw_levenshtein(self.gptr, self.gold, self.pptr, self.pred, graph.xyz)

    def __len__(self) -> int:
        return self.n

    def cut(self, extra: float | None) -> np.ndarray:
        """Return how many nodes of each trajectory the budget keeps (``extra=None``: no budget)."""
        if extra is None or self.n == 0:
            return self.plen.copy()
        budget = self.gold_len_m * (1.0 + float(extra)) * (1.0 + _EPS) + _EPS
        ok = self.cum_m <= np.repeat(budget, self.plen)
        return np.add.reduceat(ok.astype(np.int64), self.pptr[:-1])  # cum_m grows along a trajectory

    def trajectories(self, extra: float | None = None) -> list[list[int]]:
        """Return the scored trajectories (stays dropped, cut at the budget)."""
        keep = self.cut(extra)
        return [self.pred[a : a + k].tolist() for a, k in zip(self.pptr[:-1].tolist(), keep.tolist())]

    def at(self, *, extra: float | None = DEFAULT_EXTRA,
           threshold_m: float = DEFAULT_THRESHOLD_M) -> dict[str, np.ndarray]:
        """Return every per-episode metric for one budget and one destination threshold."""
        keep = self.cut(extra)
        idx = self.pptr[:-1] + keep - 1
        ne = self.ne_at[idx]
        s = (ne <= threshold_m + 1e-6).astype(float)  # 1 micrometre of rounding in the great-circle distance
        ell, walked = self.shortest_m, self.cum_m[idx]  # SPL's l and p
        p = np.where(walked <= ell * (1.0 + _EPS) + _EPS, ell, walked)  # the shortest path up to rounding is shortest
        denom = np.maximum(p, ell)
        with np.errstate(invalid="ignore", divide="ignore"):
            spl = np.where(denom > 0, s * ell / np.where(denom > 0, denom, 1.0), s)
        ndtw = np.exp(-self.dtw_at[idx] / (self.glen * threshold_m))
        tc = self.tc_at[idx].astype(float)
        sed = tc * (1.0 - self.lev_at[idx] / np.maximum(self.glen, keep))
        steps = (keep - 1).astype(float)
        out = {"spl": spl, "ne_m": ne, "steps": steps, "success": s, "tc": tc, "spd_m": self.graph_m[idx], "sed": sed,
               "ndtw": ndtw, "sdtw": s * ndtw, "ne_graph_m": self.graph_m[idx], "path_length_m": walked.copy(),
               "shortest_m": ell.copy(), "truncated": (keep < self.plen).astype(float)}
        if self.missing.any():  # no prediction: a failure, whatever the start's distance to the goal
            for k in ("spl", "success", "tc", "sed", "ndtw", "sdtw"):
                out[k] = np.where(self.missing, 0.0, out[k])
        return out


def score_trajectories(graph: Graph, golds, preds) -> Scores:
    """Score a batch of (gold, predicted) node sequences at every prefix; see :class:`Scores`."""
    return Scores(graph, golds, preds)


def score_episode(graph: Graph, gold_nodes, pred_nodes, *, threshold_m: float = DEFAULT_THRESHOLD_M,
                  extra: float | None = None) -> dict:
    """Return every metric of one episode; ``extra`` cuts the trajectory at the budget (None: no budget)."""
    per = Scores(graph, [list(gold_nodes)], [list(pred_nodes)]).at(extra=extra, threshold_m=threshold_m)
    out = {k: float(v[0]) for k, v in per.items()}
    out["steps"] = int(out["steps"])
    out["truncated"] = bool(out["truncated"])
    return out


def _finite_mean(x: np.ndarray) -> float | None:
    if x.size == 0:
        return None
    m = float(np.mean(x))
    return m if np.isfinite(m) else None


def mean_metrics(per: dict[str, np.ndarray], mask: np.ndarray | None = None) -> dict:
    """Average per-episode metrics (over ``mask``); ``steps_success`` averages over successful episodes."""
    sel = {k: (v if mask is None else v[mask]) for k, v in per.items()}
    out = {k: _finite_mean(sel[k]) for k in METRICS}
    ok = sel["success"] > 0
    out["steps_success"] = _finite_mean(sel["steps"][ok])
    out["episodes"] = int(sel["spl"].size)
    return out


def evaluate(graph: Graph, episodes, *, threshold_m: float = DEFAULT_THRESHOLD_M, extra: float | None = None) -> dict:
    """Average the metrics over ``episodes`` of (gold, predicted) node sequences."""
    golds, preds = [g for g, _ in episodes], [p for _, p in episodes]
    out = mean_metrics(Scores(graph, golds, preds).at(extra=extra, threshold_m=threshold_m)) if episodes else \
        {**{k: None for k in METRICS}, "steps_success": None, "episodes": 0}
    out["threshold_m"] = threshold_m
    out["extra"] = extra
    out["ne_kind"] = "straight-line (great-circle); ne_graph_m and spd_m are along the graph"
    return out


# --------------------------------------------------------------------------- predictions


def read_predictions(path: str | Path) -> tuple[list, str]:
    """Read a predictions file: a JSON list (R2R) or JSON lines; return the entries and how to name one."""
    path = Path(path)
    if not path.is_file():
        msg = f"Predictions file {str(path)!r} does not exist."
        raise InputFileError(msg)
    if path.suffix not in (".jsonl", ".gz"):
        text = path.read_text(encoding="utf-8")
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            if not text.lstrip().startswith("{"):
                msg = f"{str(path)!r} is not valid JSON ({e.msg} at line {e.lineno}); write a list of " \
                      '{"instr_id", "trajectory"} objects.'
                raise InputFileError(msg) from e
        else:
            if isinstance(doc, dict) and ("instr_id" in doc or "id" in doc):
                return [doc], "entry"
            if not isinstance(doc, list):
                msg = f'{str(path)!r} must hold a JSON list of {{"instr_id", "trajectory"}} objects (the R2R ' \
                      f"submission shape), got a JSON {type(doc).__name__}."
                raise InputFileError(msg)
            return doc, "entry"
    return read_jsonl(path), "line"


_DIGITS = re.compile(r"[0-9]+")


def trajectory_nodes(traj, panoids: dict[str, int] | None = None) -> tuple[list[int] | None, str | None]:
    """Return ``(node ids, None)`` for a trajectory, or ``(None, what is wrong)``.

    An item is a node id (an int, or its digits as a string), a panorama id
    of the release (``panoids``: Touchdown's ``route_panoids`` of
    ``graph/nodes.txt``, or any ``pano_id`` of ``panos/index.parquet``), or an
    R2R ``[viewpoint, heading, elevation]`` triple of either. A string that is
    a panorama id is read as one, else as node digits.
    """
    if not isinstance(traj, list) or not traj:
        return None, "'trajectory' must be a non-empty list of node ids or panorama ids"
    out = []
    for k, x in enumerate(traj, 1):
        if isinstance(x, list) and x:
            x = x[0]  # R2R: [viewpoint, heading, elevation]
        if isinstance(x, float) and x.is_integer():
            x = int(x)
        if isinstance(x, str):
            if panoids and x in panoids:
                out.append(int(panoids[x]))
                continue
            if _DIGITS.fullmatch(x):
                out.append(int(x))
                continue
            return None, (f"trajectory item {k}, {x!r}, is neither a node id nor a panorama id of this release "
                          "(use routes/*.jsonl 'nodes' or touchdown/*.json 'route_panoids')")
        if isinstance(x, bool) or not isinstance(x, int):
            return None, f"trajectory item {k}, {x!r}, is not a node id (int) or a panorama id (string)"
        out.append(x)
    return out, None


def _entry_record(p, loc: str, records: dict, seen: dict[str, str]) -> tuple[object | None, str | None, str | None]:
    """Return ``(record, instr_id, problem)`` of one prediction entry; the record is None when it names none."""
    if not isinstance(p, dict):
        return None, None, f"{loc} is not an object"
    iid = p.get("instr_id", p.get("id"))
    if not isinstance(iid, (str, int)) or isinstance(iid, bool):
        return None, None, f"{loc} has no 'instr_id'"
    iid = str(iid)
    if iid in seen:
        return None, iid, f"{loc}: instr_id {iid!r} repeats {seen[iid]}"
    seen[iid] = loc
    return records.get(iid), iid, None


def _entry_trajectory(p: dict, r, graph: Graph, env: Callable[[], GraphEnv],
                      panoids) -> tuple[list[int] | None, str | None]:
    """Return ``(trajectory, None)`` of one entry for record ``r``, or ``(None, ": what is wrong")``.

    ``env()`` returns the environment that rolls out an entry's ``actions``.
    """
    start = int(r.nodes[0])
    if "trajectory" in p:
        traj, why = trajectory_nodes(p["trajectory"], panoids)
        if traj is None:
            return None, f": {why}"
    elif "actions" in p:
        acts = p["actions"]
        if not isinstance(acts, list) or any(isinstance(a, bool) or not isinstance(a, int) or not 0 <= a <= STOP
                                             for a in acts):
            return None, f": 'actions' must be a list of actions 0..{STOP}"
        traj = env().rollout(State(start, float(r.start_heading) % 360.0), acts)
    else:
        return None, " needs a 'trajectory' (node ids) or 'actions'"
    off = [x for x in traj if not 0 <= x < graph.n]
    if off:
        return None, f": node {off[0]} is not in the graph (0..{graph.n - 1})"
    if traj[0] != start:
        return None, f": the trajectory starts at node {traj[0]}, not at the start node {start}"
    return traj, None


def _off_edge_problems(ok: list, graph: Graph) -> list[tuple[int, str]]:
    """Check every move of every trajectory at once; return each trajectory's first move that is not an edge."""
    if not ok:
        return []
    ptr = np.cumsum([0] + [len(t) for _, t, _, _ in ok])
    flat = np.fromiter((x for _, t, _, _ in ok for x in t), dtype=np.int64, count=int(ptr[-1]))
    a, b = flat[:-1], flat[1:]
    bad = (graph.edge_indices(a, b) < 0) & (a != b)
    bad[ptr[1:-1] - 1] = False  # pairs that straddle two trajectories
    first: dict[int, int] = {}
    for e, pos in zip((np.searchsorted(ptr, np.flatnonzero(bad), side="right") - 1).tolist(),
                      np.flatnonzero(bad).tolist()):
        first.setdefault(e, pos)
    out = []
    for e, pos in first.items():
        r, _, i, loc = ok[e]
        out.append((i, f"{loc} ({r.id!r}): move {pos - ptr[e] + 1} from node {int(flat[pos])} to node "
                       f"{int(flat[pos + 1])} is not an edge"))
    return out


def validate_predictions(entries: list, records: dict, graph: Graph, *, source: str, unit: str = "entry",  # noqa: PLR0913  (keyword-only options; the evaluator and tests pass them by name)
                         skip: frozenset = frozenset(), mode: str = "relative", no_road: str = "nearest",
                         limit: int = 5, panoids: dict[str, int] | None = None
                         ) -> tuple[list[tuple[object, list[int]]], int]:
    """Check every prediction against ``records`` (id -> record) and the graph; return (record, trajectory) pairs.

    Every problem is collected first; then one ``InputFileError`` names
    ``source`` and lists the first ``limit`` of them. Ids in ``skip`` (records
    of the split at levels not asked for) are passed over; their count is returned.
    Entries that give ``actions`` are rolled out with ``mode`` and ``no_road``.
    ``panoids`` (panorama id -> node) lets a trajectory name panoramas
    (:func:`trajectory_nodes`).
    """
    problems: list[tuple[int, str]] = []
    seen: dict[str, str] = {}
    ok: list[tuple[object, list[int], int, str]] = []
    skipped = 0
    env = functools.cache(lambda: GraphEnv(graph, mode=mode, no_road=no_road))  # made for the first entry of actions
    for i, p in enumerate(entries, 1):
        loc = f"{unit} {i}"
        r, iid, why = _entry_record(p, loc, records, seen)
        if why is None and r is None:
            if iid in skip:
                skipped += 1
                continue
            why = f"{loc}: instr_id {iid!r} is not a record of this split"
        if why is not None:
            problems.append((i, why))
            continue
        traj, why = _entry_trajectory(p, r, graph, env, panoids)
        if traj is None:
            problems.append((i, f"{loc} ({iid!r}){why}"))
            continue
        ok.append((r, traj, i, loc))
    problems += _off_edge_problems(ok, graph)
    if problems:
        problems.sort(key=lambda x: x[0])
        n = len(problems)
        more = f"; and {n - limit:,} more" if n > limit else ""
        noun = "problem" if n == 1 else "problems"
        msg = f"{source} has {n:,} {noun}: " + "; ".join(t for _, t in problems[:limit]) + more + "."
        raise InputFileError(msg)
    return [(r, t) for r, t, _, _ in ok], skipped


# --------------------------------------------------------------------------- baselines


def oracle_predictions(graph: Graph, records) -> list[dict]:
    """Return the shortest-path oracle's predictions: an A* path from each start to its goal."""
    return [{"instr_id": r.id, "trajectory": graph.shortest_path(int(r.nodes[0]), int(r.nodes[-1]))} for r in records]


def route_lengths(graph: Graph, routes) -> np.ndarray:
    """Return the length in metres of each node path (raises ``ValueError`` on a move off the graph)."""
    if not len(routes):
        return np.zeros(0)
    ptr, nodes = _flatten(routes, "route")
    return _cumsum_within(ptr, _step_lengths(graph, ptr, nodes, "route"))[ptr[1:] - 1]


def random_predictions(graph: Graph, records, *, seed: int = 0, extra: float = DEFAULT_EXTRA, repeat: int = 0,
                       mode: str = "relative", no_road: str = "nearest") -> list[dict]:
    """Return the seeded random walk's predictions: random moving actions until the budget runs out."""
    gold_m = route_lengths(graph, [r.nodes for r in records])
    moves = np.array([max(len(r.nodes) - 1, 1) for r in records])
    budget = gold_m * (1.0 + extra) * (1.0 + _EPS) + _EPS
    walks = random_walks(graph, [int(r.nodes[0]) for r in records], [float(r.start_heading) for r in records],
                         budget, [random_walk_key(seed, r.id, repeat) for r in records], mode=mode, no_road=no_road,
                         max_actions=default_max_actions(budget, np.maximum(gold_m, 1.0) / moves))
    return [{"instr_id": r.id, "trajectory": w} for r, w in zip(records, walks)]


def _gold_lengths(graph: Graph, ptr: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """The length in metres of each flat node path, as :func:`route_lengths` gives it."""
    if ptr.size < 2:
        return np.zeros(0)
    ptr, nodes = _drop_stays(ptr, nodes, "route")
    return _cumsum_within(ptr, _step_lengths(graph, ptr, nodes, "route"))[ptr[1:] - 1]


class _Walk(NamedTuple):
    """The random walk's settings: its seed, budget (``extra``) and action modes."""

    seed: int
    extra: float
    mode: str
    no_road: str


def _random_chunk(graph: Graph, golds: Golds, a: int, b: int, walk: _Walk, repeat: int) -> Scores:
    """Walk and score episodes ``a..b-1`` of ``golds``: :func:`random_predictions`, on flat arrays."""
    seed, extra, mode, no_road = walk
    gold = golds.flat(a, b)
    gold_m = _gold_lengths(graph, *gold)
    moves = np.maximum(np.diff(gold[0]) - 1, 1)
    budget = gold_m * (1.0 + extra) * (1.0 + _EPS) + _EPS
    keys = np.fromiter((random_walk_key(seed, x, repeat) for x in golds.ids[a:b]), dtype=np.uint64, count=b - a)
    episodes = (gold[1][gold[0][:-1]], golds.heading[a:b] % 360.0, budget, keys,
                default_max_actions(budget, np.maximum(gold_m, 1.0) / moves))
    walks = K.random_walks((graph.indptr, graph.indices, graph.weights, graph.bearings), episodes, mode == "relative",
                           no_road == "stay")
    return Scores.from_flat(graph, gold, walks)


def _oracle_chunk(graph: Graph, golds: Golds, a: int, b: int) -> Scores:
    """Plan and score episodes ``a..b-1`` of ``golds``: :func:`oracle_predictions`."""
    gptr, gnodes = golds.flat(a, b)
    paths = [graph.shortest_path(int(gnodes[i]), int(gnodes[j - 1])) for i, j in zip(gptr[:-1], gptr[1:])]
    return Scores(graph, [gnodes[i:j] for i, j in zip(gptr[:-1], gptr[1:])], paths)


# --------------------------------------------------------------------------- reports


def build_report(scores: Scores, levels: np.ndarray, repeats: np.ndarray, *, wanted: tuple[str, ...],
                 gold_counts: dict[str, int], extra: float, threshold_m: float, sweeps: bool = True) -> dict:
    """Average the metrics per level (and their spread over repeats), plus the figure's sweeps.

    One batch of episodes; :func:`evaluate_release` feeds the same sums chunk by chunk (:class:`Tally`).
    """
    tally = Tally(wanted, extra=extra, threshold_m=threshold_m, sweeps=sweeps)
    tally.add(scores, levels, repeats)
    return tally.report(gold_counts)


def format_table(report: dict, *, paper: bool = False) -> str:
    """Return the report's levels as a fixed-width table (rates in percent), optionally beside the paper's Random."""
    cols = [("SPL%", "spl", 100, 2), ("NE m", "ne_m", 1, 1), ("steps", "steps", 1, 1), ("SR%", "success", 100, 1),
            ("TC%", "tc", 100, 1), ("SPD m", "spd_m", 1, 1), ("SED%", "sed", 100, 1), ("nDTW%", "ndtw", 100, 1),
            ("SDTW%", "sdtw", 100, 1)]
    head = f"{'level':<6}{'episodes':>9}" + "".join(f"{c[0]:>9}" for c in cols) + f"{'missing':>9}"
    if paper:
        head += f"{'paper SPL%':>12}{'paper NE m':>12}{'paper steps':>12}"
    lines = [head]
    for key, row in report["levels"].items():
        line = f"{key:<6}{row['episodes']:>9,}"
        for _, k, scale, nd in cols:
            v = row.get(k)
            line += f"{v * scale:>9.{nd}f}" if v is not None else f"{'-':>9}"
        line += f"{row.get('missing', 0):>9,}"
        if paper:
            ref = PAPER_RANDOM.get(key, {})
            line += "".join(f"{ref[k] * s:>12.{nd}f}" if k in ref else f"{'-':>12}"
                            for k, s, nd in (("spl", 100, 2), ("ne_m", 1, 1), ("steps", 1, 1)))
        lines.append(line)
    miss = report.get("missing") or {}
    if miss.get("scored_as") == "failure" and miss.get("count"):
        lines.append(f"missing: {miss['count']:,} episodes without a prediction are scored as failures "
                     "(SR 0, SPL 0, NE = start-to-goal distance); --only-submitted scores only the submitted ones")
    elif miss.get("scored_as") is None and "count" in miss:
        lines.append(f"only submitted episodes are scored (--only-submitted): {miss['count']:,} episodes without a "
                     "prediction are left out of these means")
    return "\n".join(lines)


def plot_sweeps(sweeps: dict, path: str | Path, *, title: str = "") -> Path:
    """Draw the paper's figure: SPL, navigation error and steps against extra length and against the threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"1": "#2e64c0", "2": "#27ae60", "3": "#e67e22", "4": "#c0392b", "all": "#222222"}
    rows = [("spl", "SPL (%)", 100.0), ("ne_m", "navigation error (m)", 1.0), ("steps", "total steps", 1.0)]
    fig, axes = plt.subplots(3, 2, figsize=(9, 9.5), dpi=100, sharex="col")
    xs = {"by_extra": np.asarray(sweeps["extra"]) * 100.0, "by_threshold": np.asarray(sweeps["threshold_m"])}
    for c, name in enumerate(("by_extra", "by_threshold")):
        for r, (key, label, scale) in enumerate(rows):
            ax = axes[r, c]
            for level, series in sweeps[name].items():
                y = np.array([np.nan if v is None else v * scale for v in series[key]])
                lab = "All" if level == "all" else f"{level} landmark{'s' if level != '1' else ''}"
                ax.plot(xs[name], y, marker="o", markersize=3, linewidth=2 if level == "all" else 1.3,
                        color=colours.get(level, "grey"), label=lab)
                if key == "steps":
                    ys = np.array([np.nan if v is None else v for v in series["steps_success"]])
                    ax.plot(xs[name], ys, linestyle="--", linewidth=0.9, color=colours.get(level, "grey"))
            ax.grid(True, alpha=0.3)
            if c == 0:
                ax.set_ylabel(label)
            if r == 0:
                fixed = (f"threshold {sweeps['fixed_threshold_m']:g} m" if name == "by_extra"
                         else f"extra length {sweeps['fixed_extra'] * 100:g}%")
                ax.set_title(("Trajectory length" if name == "by_extra" else "Destination threshold") + f" ({fixed})")
        axes[2, c].set_xlabel("extra trajectory length (%)" if name == "by_extra" else "destination threshold (m)")
    axes[0, 0].legend(frameon=False, fontsize=8)
    fig.text(0.99, 0.005, "total steps: solid over all episodes, dashed over successful ones", ha="right",
             va="bottom", fontsize=7, color="#555555")
    if title:
        fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.015, 1, 1))
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", metadata={"Software": None})
    plt.close(fig)
    return path


def _score_baseline(tally: Tally, graph: Graph, golds: Golds, baseline: str, repeats: int, walk: _Walk) -> list[dict]:
    """Score a baseline chunk by chunk into ``tally``; return the per-episode rows of its first repeat."""
    if baseline == "random":
        GraphEnv(graph, mode=walk.mode, no_road=walk.no_road)  # checks the modes before any walk
    rows: list[dict] = []
    for j in range(repeats):
        for a, b in chunks(len(golds)):
            if baseline == "oracle":
                scores = _oracle_chunk(graph, golds, a, b)
            else:
                scores = _random_chunk(graph, golds, a, b, walk, j)
            per = tally.add(scores, golds.level[a:b], np.full(b - a, j, dtype=np.int64))
            if j == 0:
                rows += episode_rows(per, golds.ids[a:b], golds.level[a:b], scores.missing,
                                     repeat=0 if repeats > 1 else None)
            del scores, per  # before the next chunk is made: one chunk in memory at a time
    return rows


def _score_pairs(tally: Tally, graph: Graph, pairs: list, n_missing: int) -> list[dict]:
    """Score (record, trajectory) pairs chunk by chunk into ``tally`` (the last ``n_missing`` are missing)."""
    rows: list[dict] = []
    for a, b in chunks(len(pairs)):
        part = pairs[a:b]
        missing = np.arange(a, b) >= len(pairs) - n_missing
        scores = Scores(graph, [r.nodes for r, _ in part], [t for _, t in part], missing=missing)
        levels = np.array([r.level for r, _ in part], dtype=np.int64)
        per = tally.add(scores, levels, np.zeros(b - a, dtype=np.int64))
        rows += episode_rows(per, [r.id for r, _ in part], levels, missing)
        del scores, per
    return rows


def evaluate_release(release, *, split: str = "test", levels: tuple[str, ...] = LEVEL_KEYS,  # noqa: PLR0913  (one keyword-only option per flag of `python -m navigation evaluate`; callers pass them by name)
                     predictions: str | Path | None = None, baseline: str | None = None, seed: int = 0,
                     repeats: int = 1, extra: float = DEFAULT_EXTRA, threshold_m: float = DEFAULT_THRESHOLD_M,
                     mode: str = "relative", no_road: str = "nearest", graph: Graph | None = None,
                     sweeps: bool = True, only_submitted: bool = False) -> dict:
    """Score a predictions file (or a baseline) on ``split`` of a release; return the report.

    Records of the split (at the levels asked for) without a prediction are
    scored as failures (see :class:`Scores`), unless ``only_submitted``.
    ``report["per_episode"]`` lists every scored episode (of the first repeat
    only, for the random baseline's ``repeats``: the other repeats enter the
    means and ``sd_over_repeats``). Episodes are scored in chunks of
    :data:`CHUNK_EPISODES`, so memory does not grow with ``repeats``.
    """
    check_options(levels, split, predictions, baseline, repeats)
    rel = release if isinstance(release, Release) else load_release(release)
    graph = graph if graph is not None else Graph.read(rel.root)
    splits = ("train", "val", "test") if split == "all" else (split,)
    want_levels = tuple(k for k in levels if k != "all") or ("1", "2", "3", "4")
    golds = Golds.read(rel.root, splits, tuple(int(k) for k in want_levels))
    gold_counts = {k: golds.counts().get(k, 0) for k in want_levels}
    gold_counts["all"] = len(golds)
    tally = Tally(tuple(levels), extra=extra, threshold_m=threshold_m, sweeps=sweeps)
    skipped, absent = 0, []
    if baseline is not None:
        # Walk with the largest budget the figure needs: a walk stopped at a smaller budget is a prefix of it.
        walk = _Walk(seed, max(extra, max(SWEEP_EXTRA)), mode, no_road)
        rows = _score_baseline(tally, graph, golds, baseline, repeats, walk)
        source = f"baseline {baseline}" + (f" (seed {seed}" + (f", {repeats} repeats)" if repeats > 1 else ")")
                                            if baseline == "random" else "")
    else:
        records = golds.records()
        others = Golds.read_ids(rel.root, splits, tuple(int(k) for k in ("1", "2", "3", "4") if k not in want_levels))
        entries, unit = read_predictions(predictions)
        pairs, skipped = validate_predictions(entries, records, graph, source=repr(str(predictions)), unit=unit,
                                              skip=others, mode=mode, no_road=no_road, panoids=panoid_nodes(rel.root))
        del entries
        given = {r.id for r, _ in pairs}
        absent = [r for r in records.values() if r.id not in given]
        if only_submitted and not pairs:
            msg = (f"{str(predictions)!r} holds no prediction for a record of the {split} split at levels "
                   f"{', '.join(levels)}; nothing to score (drop --only-submitted to score all as failures).")
            raise InputFileError(msg)
        if not only_submitted:  # a missing episode stays at its start and scores as a failure
            pairs += [(r, [int(r.nodes[0])]) for r in absent]
        rows = _score_pairs(tally, graph, pairs, 0 if only_submitted else len(absent))
        source = str(predictions)
    report = tally.report(gold_counts)
    report["per_episode"] = rows
    report["missing"] = {"count": len(absent), "scored_as": None if only_submitted else "failure",
                         "rule": ("left out (--only-submitted)" if only_submitted else
                                  "scored as failures: SR, SPL, TC, SED, nDTW, SDTW 0; NE, SPD = the start's distance "
                                  "to the goal; 0 steps")}
    definitions = {"ne_m": "straight-line (great-circle) metres; ne_graph_m and spd_m along the graph",
                   "budget": "trajectories are cut to their longest prefix within gold length x (1 + extra)",
                   "rates": "fractions (spl, success, tc, sed, ndtw, sdtw, truncated)",
                   "steps": "moves made, all episodes; steps_success over successful episodes"}
    if repeats > 1:
        definitions["per_episode"] = (f"the episodes of repeat 0 of {repeats}; every repeat enters the means and "
                                      "sd_over_repeats")
    report = {"release": str(rel.root), "split": split, "predictions": source, "skipped_other_levels": skipped,
              "settings": {"extra": extra, "threshold_m": threshold_m, "mode": mode, "no_road": no_road,
                           "seed": seed if baseline == "random" else None, "repeats": repeats},
              "definitions": definitions, **report}
    if baseline == "random":
        report["paper_random"] = PAPER_RANDOM
    return report


def per_episode(scores: Scores, pairs, repeats, *, extra: float | None, threshold_m: float,
                with_repeat: bool = False) -> list[dict]:
    """Return one row per scored episode: ``id``, ``level``, ``submitted``, ``success`` and its ``metrics``."""
    per = scores.at(extra=extra, threshold_m=threshold_m)
    rows = episode_rows(per, [r.id for r, _ in pairs], np.array([r.level for r, _ in pairs], dtype=np.int64),
                        scores.missing)
    if with_repeat:
        for row, j in zip(rows, repeats):
            row["repeat"] = int(j)
    return rows


# --------------------------------------------------------------------------- the stage


def write_report(path: str | Path, report: dict) -> None:
    """Write the report as :func:`core.io.write_json` does (the same bytes), streamed: no copy as one string."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        json.dump(report, fh, indent=2, sort_keys=True, ensure_ascii=False)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())


def run(args: argparse.Namespace) -> int:
    """Score what ``args`` asks for (the options of :mod:`navigation.cli.evaluate`) and print the table."""
    problems = []
    if not args.extra >= 0:
        problems.append(f"--extra must be >= 0 (0.3 = 30% longer than the ground truth), got {args.extra!r}")
    if not args.threshold > 0:
        problems.append(f"--threshold must be a positive number of metres, got {args.threshold!r}")
    if problems:
        msg = "Evaluation settings: " + "; ".join(problems) + "."
        raise ConfigError(msg)
    levels = LEVEL_KEYS if args.level is None else (args.level,)
    report = evaluate_release(args.release, split=args.split, levels=levels, predictions=args.predictions,
                              baseline=args.baseline, seed=args.seed, repeats=args.repeats, extra=args.extra,
                              threshold_m=args.threshold, mode=args.mode, no_road=args.no_road,
                              only_submitted=args.only_submitted)
    print(f"{report['predictions']} on {args.split} of {report['release']}: budget +{args.extra * 100:g}%, "
          f"threshold {args.threshold:g} m, {args.mode} actions")
    print(format_table(report, paper=args.baseline == "random"))
    if args.out:
        write_report(args.out, report)
    figure = None
    if (args.plots or args.out) and importlib.util.find_spec("matplotlib") is None:
        log.info("No figure: matplotlib is not installed (pip install 'talk2nav-toolkit[viz]').")
    elif args.plots or args.out:
        figure = (args.plots / "evaluate.png") if args.plots else args.out.with_suffix(".png")
        plot_sweeps(report["sweeps"], figure, title=f"{report['predictions']}, {args.split} split")
    lv = report["levels"]
    allrow = lv.get("all") or next(iter(lv.values()))
    log.info("Scored %s episodes (%s missing, %s; %s at other levels skipped): SPL %.2f%%, NE %s m, SR %.1f%%%s",
             f"{allrow['episodes']:,}", f"{allrow['missing']:,}",
             "left out" if args.only_submitted else "scored as failures", f"{report['skipped_other_levels']:,}",
             100 * (allrow["spl"] or 0.0), f"{allrow['ne_m'] or 0.0:,.1f}", 100 * (allrow["success"] or 0.0),
             f"; wrote {args.out}" + (f" and {figure}" if figure else "") if args.out else
             (f"; wrote {figure}" if figure else ""))
    return 0
