"""Train/val/test splits and the difficulty-level datasets (paper section 5).

* :func:`split_routes`: a seeded 70/10/20 split *by route* (all descriptions of a
  route land in the same split).
* :func:`unseen_split`: a geographically disjoint split. Nodes are grouped into
  areas (K-means clusters of their coordinates, or square grid cells); whole
  areas are held out for test and val; a route belongs to the area holding most
  of its nodes. A train route that shares even one node with a held-out route
  is left out (reported in ``excluded``), so :func:`check_disjoint` holds: no
  node of a held-out route is in train.
* :func:`difficulty_subroutes`: from each 4-landmark route, four 1-landmark,
  three 2-landmark and two 3-landmark sub-routes, each with its own segments,
  instruction and ground truth. The mixed "All" set is the union of levels 1-4.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from navigation.release import SPLITS  # noqa: F401  (one definition, shared with the release reader)

DEFAULT_FRACTIONS = (0.7, 0.1, 0.2)
LEVELS = (1, 2, 3, 4)


def _check_fractions(fractions) -> tuple[float, float, float]:
    from core.errors import ConfigError

    f = tuple(float(x) for x in fractions)
    if len(f) != 3 or any(x < 0 for x in f) or abs(sum(f) - 1.0) > 1e-9:
        msg = f"Split fractions must be three non-negative numbers summing to 1 (train, val, test), got {list(fractions)!r}."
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


def area_labels(node_xy: np.ndarray, *, by: str = "cluster", k: int = 8, cell_m: float = 500.0, seed: int = 0) -> np.ndarray:
    """Label every node with an area: a K-means cluster of its coordinates, or a grid cell.

    ``node_xy`` is (N, 2) metres (e.g. ``LocalProjection``).
    """
    from core.errors import ConfigError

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
    from core.errors import Talk2NavError

    train_nodes: set[int] = set()
    for r in routes:
        if assign.get(r["route_id"]) == "train":
            train_nodes.update(int(x) for x in r["nodes"])
    bad = sorted(
        r["route_id"] for r in routes if assign.get(r["route_id"]) in ("val", "test") and train_nodes.intersection(map(int, r["nodes"]))
    )
    if bad:
        msg = f"The unseen split is not disjoint: held-out routes {bad[:5]!r} share nodes with train routes."
        raise Talk2NavError(msg)


# --------------------------------------------------------------------------- difficulty levels


def subroute_windows(n_segments: int = 4) -> list[tuple[int, int]]:
    """Return every (level, first segment) window: 4 x 1, 3 x 2, 2 x 3, 1 x 4 for 4 segments."""
    return [(k, j) for k in range(1, n_segments + 1) for j in range(1, n_segments - k + 2)]


def slice_instruction(ins: dict, first: int, k: int) -> dict:
    """Cut segments ``first .. first+k-1`` out of an assembled instruction.

    Gives exactly what ``curate.assemble_instruction`` would build from those
    segments alone (the parent joins non-empty segments with one space), by
    slicing the text and shifting offsets instead of re-tokenising.
    """
    spans = [s for s in ins["spans"] if first <= s["index"] < first + k]
    full = [s for s in spans if s["end"] > s["start"]]
    a = full[0]["start"] if full else spans[0]["start"]
    b = full[-1]["end"] if full else a
    out_spans = [{**s, "index": s["index"] - first + 1, "start": min(max(s["start"] - a, 0), b - a),
                  "end": min(max(s["end"] - a, 0), b - a)} for s in spans]
    # Tokens are in text order and never straddle a segment boundary: cut by binary search.
    starts = [x for x, _ in ins["token_spans"]]
    lo, hi = bisect.bisect_left(starts, a), bisect.bisect_left(starts, b)
    return {"text": ins["text"][a:b], "spans": out_spans, "tokens": ins["tokens"][lo:hi],
            "token_spans": [[x - a, y - a] for x, y in ins["token_spans"][lo:hi]],
            "token_classes": ins["token_classes"][lo:hi]}


def difficulty_subroutes(record: dict, *, levels=(1, 2, 3)) -> list[dict]:
    """Cut a release route record into its k-landmark sub-routes (paper section 5).

    Each sub-route covers segments ``j .. j+k-1``: it starts at landmark ``j-1``
    (the source for ``j = 1``) and ends at landmark ``j+k-1``. It keeps its own
    nodes, panoramas, coordinates, headings, landmarks, segments T(X), the
    instruction assembled from just those segments, memory images and action
    targets (stop at its own end). Ids are ``<instruction_id>/L<k>-<j>``.
    """
    from navigation.env import STOP

    segs = record["segments"]
    bounds = record["sub_routes"]  # [[start_pos, end_pos]] per segment, inclusive
    out = []
    for k, j in subroute_windows(len(segs)):
        if k not in levels:
            continue
        a = bounds[j - 1][0]
        b = bounds[j + k - 2][1]
        sl = slice(a, b + 1)
        segments = [dict(s) for s in segs[j - 1 : j + k - 1]]
        ins = slice_instruction(record["instruction"], j, k)
        actions = list(record["actions"][a:b]) + [STOP]
        out.append(
            {
                "id": f"{record['id']}/L{k}-{j}",
                "parent_id": record["id"],
                "route_id": record["route_id"],
                "split": record["split"],
                "level": k,
                "first_segment": j,
                "nodes": record["nodes"][sl],
                "pano_ids": record["pano_ids"][sl],
                "coordinates": record["coordinates"][sl],
                "headings_deg": record["headings_deg"][sl],
                "start_heading": record["headings_deg"][a],
                "end_heading": record["headings_deg"][b],
                "landmarks": [dict(lm, position=lm["position"] - a) for lm in record["landmarks"][j - 1 : j + k - 1]],
                "sub_routes": [[s - a, e - a] for s, e in bounds[j - 1 : j + k - 1]],
                "segments": segments,
                "instruction": ins,
                "memory": record["memory"][j - 1 : j + k - 1],
                "actions": actions,
                "provenance": record["provenance"],
            }
        )
    return out
