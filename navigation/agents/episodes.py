"""The torch-free side of the agents: vocabulary, per-node visual inputs, road sectors, batched rollouts.

Everything is read through the public model side: records from
:mod:`navigation.release`, moves from :class:`navigation.env.GraphEnv` (the
paper's nine actions, section 4.1.5), distances from :class:`navigation.graph.Graph`.

Visual inputs. No pretrained network can be downloaded, so the visual input
is computed from the release's own panoramas: each node's panorama is decoded
once, turned to face north (its centre column faces ``north_offset_deg``,
docs/ARTIFACTS.md) and shrunk to a small thumbnail (:func:`panorama_thumbnails`,
cached once per release and training run). The seq2seq agent reads a fixed,
cheap encoding of it (:func:`sector_features`: the mean colour of 4 elevation
bands x 2 columns in each of the 8 action sectors, 24 numbers a sector); the
paper's agent trains a CNN on the thumbnail itself. In relative mode both are
turned into the agent's frame (sector 0 = ahead) at every step.

Rollouts (:class:`Walks`) move a batch of episodes with the environment's
rules (:mod:`navigation.env`): the budget is the ground truth's length x (1 +
``extra``), a move past it ends the episode unmade, and ``stop`` ends it. The
teacher action at a node is the action whose road starts the shortest way to the
current goal (the route's end for seq2seq, as in R2R; the next landmark for the
paper's agent, section 4.2), and ``stop`` at the goal itself: student forcing
supervises the agent wherever its own actions took it.
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np

from ..env import N_MOVES, STOP, GraphEnv, State, action_from_bearing, default_max_actions
from ..errors import InputFileError
from ..graph import Graph
from ..projection import roll_to_heading
from ..release import Release, RouteRecord
from ._progress import bar

log = logging.getLogger(__name__)

PAD, UNK = 0, 1
#: Fixed sector encoding: elevation bands x columns per sector (x 3 colours).
BANDS, COLS = 4, 2
SECTOR_DIM = BANDS * COLS * 3
#: The "previous action" before the first step (the nine actions are 0..8).
START_ACTION = STOP + 1


# --------------------------------------------------------------------------- language


def tokens_of(record: RouteRecord) -> list[str]:
    """Return the instruction's tokens as the release splits them (``instruction.tokens``), lower-cased."""
    return [t.lower() for t in record.instruction.tokens]


class Vocab:
    """Token -> index, built from the training split (0 = padding, 1 = unknown)."""

    def __init__(self, words: list[str]):
        self.words = ["<pad>", "<unk>", *[w for w in words if w not in ("<pad>", "<unk>")]]
        self.index = {w: i for i, w in enumerate(self.words)}

    @classmethod
    def build(cls, records: list[RouteRecord]) -> Vocab:
        counts = Counter(t for r in records for t in tokens_of(r))
        return cls([w for w, _ in sorted(counts.items(), key=lambda wc: (-wc[1], wc[0]))])

    def __len__(self) -> int:
        return len(self.words)

    def encode(self, record: RouteRecord, max_tokens: int) -> list[int]:
        return [self.index.get(t, UNK) for t in tokens_of(record)[:max_tokens]] or [UNK]


def token_labels(record: RouteRecord, max_tokens: int) -> list[int]:
    """Return the release's token classes (0 landmark, 1 direction) of the kept tokens."""
    labels = list(record.instruction.token_classes)[:max_tokens]
    n = min(len(record.instruction.tokens), max_tokens)
    return (labels + [1] * n)[:n] or [1]


def segment_ids(labels: list[int]) -> list[int]:
    """Return the (L^j, D^j) pair index of each token from its classes (paper eq. 1, T(X)).

    The release's instructions may open with a direction (walk ... until you see
    the landmark), so a pair is a directional run and the landmark run that
    closes it: a new pair starts at a direction token that follows a landmark token.
    """
    out, j = [], 0
    for k, c in enumerate(labels):
        if k and c == 1 and labels[k - 1] == 0:
            j += 1
        out.append(j)
    return out


# --------------------------------------------------------------------------- vision


def node_panoramas(release: Release) -> dict[int, tuple[Path, float]]:
    """Return node -> (panorama image, compass heading of its centre column), the first panorama id of each node."""
    out: dict[int, tuple[Path, float]] = {}
    for pid in sorted(release.panoramas):
        row = release.panoramas[pid]
        node = int(row["node_id"])
        if node in out:
            continue
        path = release.view_path(pid, "panorama")
        if path is None or not path.exists():
            continue
        yaw = row.get("north_offset_deg")
        out[node] = (path, float(row["heading_deg"] if yaw is None else yaw))
    return out


def panorama_thumbnails(release: Release, n_nodes: int, hw: tuple[int, int], *, progress: bool = False):
    """Return ``(thumbs, has)``: (N, H, W, 3) uint8 north-centred panoramas of every node, and which nodes have one.

    The centre column of a thumbnail faces north; column ``c`` faces ``(c + 0.5) / W * 360 - 180`` degrees.
    """
    from PIL import Image

    h, w = hw
    thumbs = np.zeros((n_nodes, h, w, 3), dtype=np.uint8)
    has = np.zeros(n_nodes, dtype=bool)
    panos = node_panoramas(release)
    if not panos:
        msg = f"{str(release.root)!r} has no panorama images (panos/index.parquet 'path'); the agents need them."
        raise InputFileError(msg)
    for node, (path, yaw) in bar(sorted(panos.items()), desc="panoramas", unit="pano", disable=not progress):
        if node >= n_nodes:
            continue
        with Image.open(path) as img:
            img.draft("RGB", (w * 2, h * 2))  # JPEG: decode at a reduced scale
            small = np.asarray(img.convert("RGB").resize((w, h), Image.Resampling.BOX))
        thumbs[node] = roll_to_heading(small, yaw, 0.0)
        has[node] = True
    return thumbs, has


def sector_features(thumbs: np.ndarray) -> np.ndarray:
    """Return the fixed encoding (N, 8, 24) of north-centred thumbnails: block-mean colours of each 45-degree sector.

    Sector ``s`` is centred on compass bearing ``s * 45`` (the action sectors of :mod:`navigation.env`).
    """
    n, h, w, _ = thumbs.shape
    if w % (8 * COLS) or h % BANDS:
        msg = f"Thumbnails must be a multiple of {BANDS} px high and {8 * COLS} px wide, got {h}x{w}."
        raise ValueError(msg)
    x = thumbs.astype(np.float32) / 255.0
    half = w // 16
    out = np.empty((n, 8, SECTOR_DIM), dtype=np.float32)
    for s in range(8):
        cols = (w // 2 + s * w // 8 + np.arange(-half, half)) % w
        part = x[:, :, cols]  # (N, H, W/8, 3)
        part = part.reshape(n, BANDS, h // BANDS, COLS, (w // 8) // COLS, 3).mean(axis=(2, 4))  # (N, 4, 2, 3)
        out[:, s] = part.reshape(n, SECTOR_DIM)
    return out


def heading_bins(headings_deg: np.ndarray) -> np.ndarray:
    """Return the 45-degree sector of each heading (0 = north)."""
    return np.rint(np.asarray(headings_deg, dtype=float) / 45.0).astype(np.int64) % 8


def rotate_sectors(x: np.ndarray, headings_deg: np.ndarray) -> np.ndarray:
    """Turn per-sector arrays (B, 8, ...) from compass sectors into the agent's frame (sector 0 = ahead)."""
    idx = (np.arange(8)[None, :] + heading_bins(headings_deg)[:, None]) % 8  # (B, 8)
    return x[np.arange(len(x))[:, None], idx]


def roll_thumbnails(thumbs: np.ndarray, headings_deg: np.ndarray) -> np.ndarray:
    """Return north-centred thumbnails (B, H, W, 3) re-centred on each heading (the agent's view)."""
    w = thumbs.shape[2]
    shift = np.rint(np.asarray(headings_deg, dtype=float) / 360.0 * w).astype(np.int64) % w  # columns to the left
    idx = (np.arange(w)[None, :] + shift[:, None]) % w  # (B, W)
    return thumbs[np.arange(len(thumbs))[:, None, None], np.arange(thumbs.shape[1])[None, :, None], idx[:, None, :]]


def road_sectors(graph: Graph) -> np.ndarray:
    """Return (N, 8) float32: 1 where a road leaves the node within the compass sector."""
    mask = np.zeros((graph.n, N_MOVES), dtype=np.float32)
    u = np.repeat(np.arange(graph.n), np.diff(graph.indptr))
    mask[u, action_from_bearing(graph.bearings)] = 1.0
    return mask


# --------------------------------------------------------------------------- rollouts


class Walks:
    """A batch of episodes moved together with the environment's rules; see the module docstring.

    ``landmarks=True`` makes every landmark a goal in turn (the paper's agent);
    otherwise the only goal is the route's end (seq2seq).
    """

    def __init__(self, env: GraphEnv, records: list[RouteRecord], *, extra: float = 0.3, landmarks: bool = False,
                 distances: dict | None = None):
        g = env.graph
        self.env, self.graph, self.records = env, g, records
        self.states = [State(int(r.nodes[0]), float(r.start_heading) % 360.0) for r in records]
        gold_m = np.array([g.path_length(r.nodes) for r in records])
        self.budget = gold_m * (1.0 + extra) * (1 + 1e-9)
        moves = np.array([max(len(r.nodes) - 1, 1) for r in records])
        self.max_actions = default_max_actions(self.budget, np.maximum(gold_m, 1.0) / moves)
        self.path_m = np.zeros(len(records))
        self.n_actions = np.zeros(len(records), dtype=np.int64)
        self.done = np.zeros(len(records), dtype=bool)
        self.trajectories = [[int(r.nodes[0])] for r in records]
        ends = [[int(r.nodes[b]) for _, b in r.sub_routes] or [int(r.nodes[-1])] for r in records]
        self.goals = ends if landmarks else [[int(r.nodes[-1])] for r in records]
        self.goal_index = np.zeros(len(records), dtype=np.int64)
        self._dist = distances if distances is not None else {}

    def __len__(self) -> int:
        return len(self.records)

    @property
    def nodes(self) -> np.ndarray:
        return np.array([s.node for s in self.states], dtype=np.int64)

    @property
    def headings(self) -> np.ndarray:
        return np.array([s.heading_deg for s in self.states], dtype=float)

    def to_goal(self, goal: int) -> np.ndarray:
        d = self._dist.get(goal)
        if d is None:
            d = self._dist[goal] = self.graph.to_goal(goal)
        return d

    def at_goal(self) -> np.ndarray:
        """Return (B,) bool: the episode stands on its current goal."""
        return np.array([s.node == g[min(k, len(g) - 1)]
                         for s, g, k in zip(self.states, self.goals, self.goal_index)])

    def advance_goals(self) -> np.ndarray:
        """Move every active episode standing on a landmark that is not the last goal on to the next; return which."""
        reached = self.at_goal() & ~self.done & (self.goal_index < np.array([len(g) - 1 for g in self.goals]))
        self.goal_index[reached] += 1
        return reached

    def teacher(self) -> np.ndarray:
        """Return (B,) the teacher action of each episode (-100 where it is over): the shortest way to its goal."""
        out = np.full(len(self), -100, dtype=np.int64)
        g = self.graph
        for i in np.flatnonzero(~self.done):
            goal = self.goals[i][min(self.goal_index[i], len(self.goals[i]) - 1)]
            s = self.states[i]
            if s.node == goal:
                out[i] = STOP
                continue
            dist = self.to_goal(goal)
            best, best_cost = -1, np.inf
            for a in range(N_MOVES):
                k = self.env.edge_for(s, a)
                if k < 0:
                    continue
                cost = float(g.weights[k]) + float(dist[g.indices[k]])
                if cost < best_cost - 1e-9:
                    best, best_cost = a, cost
            out[i] = best if best >= 0 else STOP
        return out

    def step(self, actions) -> None:
        """Apply one action (0..8) to every active episode."""
        g = self.graph
        for i in np.flatnonzero(~self.done):
            a = int(actions[i])
            self.n_actions[i] += 1
            if a == STOP:
                self.done[i] = True
                continue
            k = self.env.edge_for(self.states[i], a)
            if k >= 0:
                length = float(g.weights[k])
                if self.path_m[i] + length > self.budget[i]:
                    self.done[i] = True  # the move would exceed the budget, so it is not made
                    continue
                self.path_m[i] += length
                self.states[i] = State(int(g.indices[k]), float(g.bearings[k]))
                self.trajectories[i].append(self.states[i].node)
            if self.n_actions[i] >= self.max_actions[i]:
                self.done[i] = True

    def predictions(self) -> list[dict]:
        """Return the R2R predictions of the batch (``instr_id``, ``trajectory``), as the evaluator reads them."""
        return [{"instr_id": r.id, "trajectory": list(t)} for r, t in zip(self.records, self.trajectories)]
