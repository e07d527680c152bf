"""Train/val/test splits of a release: by route, and geographically unseen (paper section 5).

* :func:`split_routes`: a seeded 70/10/20 split *by route* (all descriptions of a
  route land in the same split).
* :func:`unseen_split`: a geographically disjoint split. Nodes are grouped into
  areas (K-means clusters of their coordinates, or square grid cells); whole
  areas are held out for test and val; a route belongs to the area holding most
  of its nodes. A train route that shares even one node with a held-out route
  is left out (reported in ``excluded``), so :func:`check_disjoint` holds: no
  node of a held-out route is in train.

The difficulty levels (a route cut into its k-landmark sub-routes) are not a
split: they live in :mod:`navigation.levels`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.errors import ConfigError, Talk2NavError
from navigation.release import SPLITS  # noqa: F401  (one definition, shared with the release reader)

DEFAULT_FRACTIONS = (0.7, 0.1, 0.2)


def _check_fractions(fractions) -> tuple[float, float, float]:
    f = tuple(float(x) for x in fractions)
    if len(f) != 3 or any(x < 0 for x in f) or abs(sum(f) - 1.0) > 1e-9:
        msg = ("Split fractions must be three non-negative numbers summing to 1 (train, val, test), "
               f"got {list(fractions)!r}.")
        raise ConfigError(msg)
    return f  # type: ignore[return-value]


def _counts(n: int, fractions) -> tuple[int, int, int]:
    n_val = int(round(n * fractions[1]))
    n_test = int(round(n * fractions[2]))
    return n - n_val - n_test, n_val, n_test


def split_routes(route_ids, *, seed: int = 0, fractions=DEFAULT_FRACTIONS) -> dict[str, str]:
    """Assign each route id to train, val or test: a seeded shuffle cut 70/10/20.

    The result depends only on the set of ids and the seed, not on their order.
    """
    fractions = _check_fractions(fractions)
    ids = sorted(set(route_ids))
    order = np.random.default_rng(seed).permutation(len(ids))
    n_train, n_val, _ = _counts(len(ids), fractions)
    out = {}
    for rank, i in enumerate(order):
        out[ids[i]] = "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
    return out


@dataclass
class UnseenSplit:
    """A geographically disjoint split and how it was made."""

    assign: dict[str, str]
    excluded: dict[str, str]  # route id -> reason
    held_out: dict[str, list[int]]  # split -> area labels held out
    by: str
    n_areas: int
    notes: list[str] = field(default_factory=list)


def area_labels(node_xy: np.ndarray, *, by: str = "cluster", k: int = 8, cell_m: float = 500.0,
                seed: int = 0) -> np.ndarray:
    """Label every node with an area: a K-means cluster of its coordinates, or a grid cell.

    ``node_xy`` is (N, 2) metres (e.g. ``LocalProjection``).
    """
    xy = np.asarray(node_xy, dtype=float)
    if by == "grid":
        if not cell_m > 0:
            msg = f"The grid cell size must be positive, got {cell_m!r}."
            raise ConfigError(msg)
        cells = np.floor((xy - xy.min(axis=0)) / cell_m).astype(np.int64)
        _, labels = np.unique(cells[:, 0] * 1_000_003 + cells[:, 1], return_inverse=True)
        return labels.astype(np.int64)
    if by == "cluster":
        if k < 3:
            msg = f"An unseen split by cluster needs k >= 3 clusters (train, val, test), got {k!r}."
            raise ConfigError(msg)
        return kmeans_labels(xy, min(k, len(xy)), seed=seed)
    msg = f"An unseen split is by 'cluster' or 'grid', got {by!r}."
    raise ConfigError(msg)


def kmeans_labels(xy: np.ndarray, k: int, *, seed: int = 0, n_iter: int = 50) -> np.ndarray:
    """Cluster points with Lloyd's K-means from a seeded k-means++ start; return a label per point.

    Plain numpy (as in the paper's path generation, section 3.1): deterministic
    for a seed, and fast enough for a city's nodes.
    """
    rng = np.random.default_rng(seed)
    xy = np.asarray(xy, dtype=float)
    centres = [xy[rng.integers(len(xy))]]
    d2 = ((xy - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else None
        centres.append(xy[rng.choice(len(xy), p=p)])
        d2 = np.minimum(d2, ((xy - centres[-1]) ** 2).sum(1))
    c = np.array(centres)
    labels = np.zeros(len(xy), dtype=np.int64)
    for _ in range(n_iter):
        dist = ((xy[:, None, :] - c[None, :, :]) ** 2).sum(-1)  # (N, k)
        new = dist.argmin(1)
        if _ and np.array_equal(new, labels):
            break
        labels = new
        for j in range(k):
            members = xy[labels == j]
            if len(members):
                c[j] = members.mean(0)
    return labels.astype(np.int64)


def unseen_split(
    routes: list[dict],
    node_xy: np.ndarray,
    *,
    seed: int = 0,
    by: str = "cluster",
    k: int = 8,
    cell_m: float = 500.0,
    fractions=DEFAULT_FRACTIONS,
) -> UnseenSplit:
    """Hold out whole areas for test and val; keep train node-disjoint from them.

    ``routes`` are dicts with ``route_id`` and ``nodes``. Areas are taken in a
    seeded random order: test areas until at least the test fraction of routes
    is held out, then val areas likewise; the remaining areas are train.
    """
    fractions = _check_fractions(fractions)
    labels = area_labels(node_xy, by=by, k=k, cell_m=cell_m, seed=seed)
    home = {}
    for r in routes:
        lab = labels[np.asarray(r["nodes"], dtype=np.int64)]
        vals, cnt = np.unique(lab, return_counts=True)
        home[r["route_id"]] = int(vals[np.argmax(cnt)])  # ties -> smallest label
    areas = sorted(set(int(x) for x in labels))
    per_area = {a: 0 for a in areas}
    for h in home.values():
        per_area[h] += 1
    order = [areas[i] for i in np.random.default_rng(seed).permutation(len(areas))]
    n = len(routes)
    _, n_val, n_test = _counts(n, fractions)
    held: dict[str, list[int]] = {"test": [], "val": []}
    got = {"test": 0, "val": 0}
    remaining = [a for a in order if per_area[a] > 0]
    for split, target in (("test", n_test), ("val", n_val)):
        while got[split] < target and len(remaining) > 1:
            a = remaining.pop(0)
            held[split].append(a)
            got[split] += per_area[a]
    area_split = {a: s for s in ("test", "val") for a in held[s]}
    assign: dict[str, str] = {}
    excluded: dict[str, str] = {}
    held_nodes: set[int] = set()
    for r in routes:
        s = area_split.get(home[r["route_id"]])
        if s:
            assign[r["route_id"]] = s
            held_nodes.update(int(x) for x in r["nodes"])
    for r in routes:
        if r["route_id"] in assign:
            continue
        if held_nodes.intersection(int(x) for x in r["nodes"]):
            excluded[r["route_id"]] = "shares nodes with a held-out route"
        else:
            assign[r["route_id"]] = "train"
    notes = []
    if not held["test"] or not held["val"]:
        notes.append(f"only {len(areas)} areas; val or test got none")
    result = UnseenSplit(assign=assign, excluded=excluded, held_out=held, by=by, n_areas=len(areas), notes=notes)
    check_disjoint(routes, assign)
    return result


def check_disjoint(routes: list[dict], assign: dict[str, str]) -> None:
    """Raise when a node of a val or test route is also on a train route."""
    train_nodes: set[int] = set()
    for r in routes:
        if assign.get(r["route_id"]) == "train":
            train_nodes.update(int(x) for x in r["nodes"])
    bad = sorted(
        r["route_id"] for r in routes
        if assign.get(r["route_id"]) in ("val", "test") and train_nodes.intersection(map(int, r["nodes"]))
    )
    if bad:
        msg = f"The unseen split is not disjoint: held-out routes {bad[:5]!r} share nodes with train routes."
        raise Talk2NavError(msg)
