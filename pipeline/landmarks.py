"""Choose three visual landmarks per route (Talk2Nav section 3.2.1, "Landmark Mining").

For every route the source is fixed and the destination is landmark 4; the stage
picks ``l = 3`` intermediate landmarks among the route's nodes that have a view,
maximising equation 1 of the paper, ``w1*f1 + w2*f2 + w3*f3`` with weights
(1, 1, 3). The three terms are normalised to [0, 1] per route so the weights
mean what the paper intends:

- ``f1 = min_gap / f1_scale``: ``min_gap`` is the shortest travel distance along
  the route between consecutive selected points, source and destination
  included (four gaps); ``f1_scale = route length / 4``, the largest min gap
  any four gaps summing to the route length can have, so ``f1 <= 1``.
- ``f2 = mean(f2_norm)`` over the three landmarks, ``f2_norm = sigma / (d + sigma)``,
  i.e. the paper's ``1/(d + sigma)`` times ``sigma`` so that ``d = 0`` gives 1.
  ``d`` is the distance along the route from the candidate to the closest
  intersection ahead (the approaching side): the first position at or after
  the candidate whose node has ``is_intersection``; the destination counts as
  the end of the route. ``sigma = 15`` m as in the paper.
- ``f3 = mean(f3_norm)``, ``f3_norm`` the ranker score min-max scaled over the
  route's candidates (lowest 0, highest 1; 0.5 for all when the scores are all
  equal).

Admissible selections have every one of the four gaps ``>= min_gap_m``. Routes
with fewer than three candidate views, or with no admissible selection, are
skipped and counted in ``landmarks_skipped.jsonl``.

Every output record carries the per-candidate ``f2_norm`` and ``f3_norm`` and
the along-route distances ``cum_m``, so anyone can recompute
``w1*min_gap/f1_scale + w2*mean(f2_norm) + w3*mean(f3_norm)`` for any admissible
triple and check that the chosen one is optimal (see :func:`objective_from_record`).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from core.errors import ConfigError, EmptyRegionError, InputFileError, Talk2NavError
from core.geo import LocalProjection
from core.io import atomic_path, write_jsonl

from . import _select
from .artifacts import read_edges, read_jsonl_artifact, read_nodes, read_pano_index
from .compute import Cluster, Scheduler, chunked, connected

log = logging.getLogger(__name__)

#: Intermediate landmarks per route (the paper's ``l``); the destination is landmark 4.
N_LANDMARKS = 3


class RankerMissingError(Talk2NavError, FileNotFoundError):
    """No trained ranker and no ``--scores`` file: nothing to score the views with."""


@dataclass(frozen=True)
class LandmarksConfig:
    """The ``[landmarks]`` section of a region config."""

    #: (w1, w2, w3) for spread, intersection proximity and ranker score (paper: 1, 1, 3).
    weights: tuple[float, ...] = (1.0, 1.0, 3.0)
    #: The paper's sigma in ``1/(d + sigma)``, metres.
    sigma_m: float = 15.0
    #: Every gap (source -> L1, ..., L3 -> destination) must be at least this long, metres.
    min_gap_m: float = 50.0
    #: ``exact`` (provably optimal) or ``greedy`` (for comparison).
    solver: str = "exact"
    #: Routes to draw (the first N selected), 0 for none.
    plots: int = 6

    def validated(self, where: str) -> LandmarksConfig:
        problems = []
        w = self.weights
        if len(w) != 3 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in w):
            problems.append(f"weights must be three numbers [w1, w2, w3], got {list(w)!r}")
        elif any(x < 0 for x in w) or not any(x > 0 for x in w):
            problems.append(f"weights must be non-negative and not all zero, got {list(w)!r}")
        if not self.sigma_m > 0:
            problems.append(f"sigma_m must be positive, got {self.sigma_m!r}")
        if not self.min_gap_m >= 0:
            problems.append(f"min_gap_m must be zero or more, got {self.min_gap_m!r}")
        if self.solver not in ("exact", "greedy"):
            problems.append(f"solver must be 'exact' or 'greedy', got {self.solver!r}")
        if self.plots < 0:
            problems.append(f"plots must be zero or more, got {self.plots!r}")
        if problems:
            msg = f"{where}: " + "; ".join(problems) + "."
            raise ConfigError(msg)
        return replace(self, weights=tuple(float(x) for x in w), sigma_m=float(self.sigma_m),
                       min_gap_m=float(self.min_gap_m))


# ---------------------------------------------------------------------------
# Route geometry


class EdgeLengths:
    """Look up graph edge lengths for consecutive route nodes (vectorised)."""

    def __init__(self, edges: pd.DataFrame):
        u = edges["u"].to_numpy(np.int64)
        v = edges["v"].to_numpy(np.int64)
        length = edges["length_m"].to_numpy(np.float64)
        self._n = int(max(u.max(initial=-1), v.max(initial=-1))) + 1
        keys = u * self._n + v
        order = np.lexsort((length, keys))  # by key, shortest parallel edge first
        keys, length = keys[order], length[order]
        first = np.concatenate(([True], keys[1:] != keys[:-1]))
        self._keys, self._len = keys[first], length[first]

    def _find(self, u, v):
        if self._keys.size == 0:
            return np.full(u.shape, np.nan)
        ok = (u >= 0) & (v >= 0) & (u < self._n) & (v < self._n)
        keys = np.where(ok, u * self._n + v, -1)
        i = np.clip(np.searchsorted(self._keys, keys), 0, self._keys.size - 1)
        return np.where(ok & (self._keys[i] == keys), self._len[i], np.nan)

    def along(self, nodes, *, route_id: str = "?") -> np.ndarray:
        """Return the cumulative travel distance (metres) at each position of ``nodes``."""
        nodes = np.asarray(nodes, dtype=np.int64)
        u, v = nodes[:-1], nodes[1:]
        seg = self._find(u, v)
        back = np.isnan(seg)
        if back.any():  # an undirected graph may store one direction only
            seg[back] = self._find(v[back], u[back])
        if np.isnan(seg).any():
            bad = int(np.flatnonzero(np.isnan(seg))[0])
            msg = (f"Route {route_id!r} steps from node {int(u[bad])} to {int(v[bad])}, which is not an "
                   "edge of the graph; the routes and the graph are out of step, so rerun the routes stage.")
            raise InputFileError(msg)
        return np.concatenate(([0.0], np.cumsum(seg)))


def distance_to_intersection_ahead(cum_m, is_intersection) -> np.ndarray:
    """Return ``d`` per route position: metres along the route to the closest intersection ahead.

    An intersection at the position itself gives 0; the last position (the
    destination) counts as the end of the route, so ``d`` is never undefined.
    """
    cum_m = np.asarray(cum_m, dtype=np.float64)
    is_int = np.asarray(is_intersection, dtype=bool).copy()
    if is_int.size:
        is_int[-1] = True
    # index of the next True at or after each position: reverse running minimum
    idx = np.where(is_int, np.arange(is_int.size), is_int.size)
    nxt = np.minimum.accumulate(idx[::-1])[::-1]
    return cum_m[nxt] - cum_m


def f3_normalise(scores) -> np.ndarray:
    """Min-max scale one route's candidate scores to [0, 1] (all 0.5 when they are equal)."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.size == 0:
        return scores
    lo, hi = scores.min(), scores.max()
    if not hi > lo:
        return np.full(scores.shape, 0.5)
    return (scores - lo) / (hi - lo)


# ---------------------------------------------------------------------------
# One route


@dataclass(frozen=True)
class Skip:
    route_id: str
    reason: str
    detail: str

    def record(self) -> dict[str, Any]:
        return {"route_id": self.route_id, "reason": self.reason, "detail": self.detail}


def select_landmarks(
    route_id: str,
    nodes: list[int],
    pano_ids: list[str | None],
    cum_m: np.ndarray,
    is_intersection: np.ndarray,
    score_of: dict[str, float],
    cfg: LandmarksConfig,
) -> dict[str, Any] | Skip:
    """Choose the landmarks of one route; return its landmarks.jsonl record, or why it was skipped.

    ``is_intersection`` is per route position; ``score_of`` maps pano ids to raw ranker scores.
    """
    m = len(nodes)
    length = float(cum_m[-1]) if m else 0.0
    positions = [p for p in range(1, m - 1) if pano_ids[p] is not None]
    if len(positions) < N_LANDMARKS:
        return Skip(route_id, "too_few_views",
                    f"{len(positions)} intermediate node(s) with a view, need {N_LANDMARKS}")
    pos = np.asarray(positions, dtype=np.int64)
    s = cum_m[pos]
    d = distance_to_intersection_ahead(cum_m, is_intersection)[pos]
    raw = np.array([score_of[pano_ids[p]] for p in positions], dtype=np.float64)
    w1, w2, w3 = cfg.weights
    f2n = cfg.sigma_m / (d + cfg.sigma_m)
    f3n = f3_normalise(raw)
    a = w2 * f2n + w3 * f3n
    f1_scale = length / (N_LANDMARKS + 1)
    if length < (N_LANDMARKS + 1) * cfg.min_gap_m or f1_scale <= 0:
        return Skip(route_id, "min_gap_infeasible",
                    f"route is {length:,.1f} m, shorter than {N_LANDMARKS + 1} gaps of {cfg.min_gap_m:g} m")
    sel = _select.SOLVERS[cfg.solver](s, a, length, c=w1 / f1_scale, min_gap_m=cfg.min_gap_m, k=N_LANDMARKS)
    if not sel.feasible:
        if cfg.solver == "greedy":
            # tell apart "no admissible triple exists" from "greedy stopped short"
            if _select.solve_exact(s, a, length, c=w1 / f1_scale, min_gap_m=cfg.min_gap_m).feasible:
                return Skip(route_id, "greedy_stuck",
                            "greedy found no admissible third landmark; the exact solver would")
        return Skip(route_id, "min_gap_infeasible",
                    f"no 3 of the {len(positions)} views keep every gap >= {cfg.min_gap_m:g} m")
    idx = list(sel.indices)
    chosen = [int(pos[i]) for i in idx]
    gaps = _select.gaps_of(s, length, idx)
    min_gap = float(gaps.min())
    f1 = min_gap / f1_scale
    f2 = float(f2n[idx].mean())
    f3 = float(f3n[idx].mean())
    bounds = [0, *chosen, m - 1]
    return {
        "route_id": route_id,
        "nodes": [int(x) for x in nodes],
        "pano_ids": list(pano_ids),
        "landmarks": chosen,
        "landmark_pano_ids": [pano_ids[p] for p in chosen] + [pano_ids[m - 1]],
        "objective": w1 * f1 + w2 * f2 + w3 * f3,
        "f1": f1,
        "f2": f2,
        "f3": f3,
        "f1_m": min_gap,
        "f2_raw": float((1.0 / (d[idx] + cfg.sigma_m)).mean()),
        "f3_raw": float(raw[idx].mean()),
        "gaps_m": [float(g) for g in gaps],
        "weights": [w1, w2, w3],
        "min_gap_m": cfg.min_gap_m,
        "f1_scale": f1_scale,
        "sigma_m": cfg.sigma_m,
        "f3_norm_method": "minmax",
        "length_m": length,
        "cum_m": [float(x) for x in cum_m],
        "candidates": [
            {"position": int(p), "pano_id": pano_ids[p], "d_m": float(d[i]), "score": float(raw[i]),
             "f2_norm": float(f2n[i]), "f3_norm": float(f3n[i])}
            for i, p in enumerate(positions)
        ],
        "sub_routes": [list(range(bounds[t], bounds[t + 1] + 1)) for t in range(N_LANDMARKS + 1)],
        "solver": cfg.solver,
    }


def objective_from_record(rec: dict[str, Any], landmarks: list[int]) -> float:
    """Recompute the objective of any triple of candidate positions from a landmarks.jsonl record.

    Returns ``-inf`` when the triple is not admissible (a gap below ``min_gap_m``,
    a position that is not a candidate, or positions out of order).
    """
    cand = {c["position"]: c for c in rec["candidates"]}
    if (len(landmarks) != N_LANDMARKS or any(p not in cand for p in landmarks)
            or list(landmarks) != sorted(set(landmarks))):
        return float("-inf")
    cum = rec["cum_m"]
    pts = [0.0] + [cum[p] for p in landmarks] + [cum[-1]]
    gaps = [b - x for x, b in zip(pts, pts[1:])]
    if min(gaps) < rec["min_gap_m"]:
        return float("-inf")
    w1, w2, w3 = rec["weights"]
    f2 = sum(cand[p]["f2_norm"] for p in landmarks) / N_LANDMARKS
    f3 = sum(cand[p]["f3_norm"] for p in landmarks) / N_LANDMARKS
    return w1 * min(gaps) / rec["f1_scale"] + w2 * f2 + w3 * f3


# ---------------------------------------------------------------------------
# Inputs


def read_scores_file(path: str | Path) -> pd.DataFrame:
    """Read a ``--scores`` table (Parquet or CSV with columns ``pano_id, score``)."""
    path = Path(path)
    if not path.exists():
        msg = f"--scores file {str(path)!r} does not exist."
        raise InputFileError(msg)
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        elif suffix == ".csv":
            df = pd.read_csv(path, dtype={"pano_id": str})
        else:
            msg = f"--scores file {str(path)!r} must end in .parquet or .csv, got {suffix or 'no suffix'!r}."
            raise InputFileError(msg)
    except InputFileError:
        raise
    except Exception as e:
        msg = f"--scores file {str(path)!r} could not be read ({e})."
        raise InputFileError(msg) from e
    return _check_scores(df, f"--scores file {str(path)!r}")


def _check_scores(df: pd.DataFrame, where: str) -> pd.DataFrame:
    missing = [c for c in ("pano_id", "score") if c not in df.columns]
    if missing:
        msg = f"{where} lacks column(s) {missing}; it needs pano_id and score."
        raise InputFileError(msg)
    df = df[["pano_id", "score"]].copy()
    df["score"] = pd.to_numeric(df["score"], errors="coerce")
    problems = []
    if df["pano_id"].isna().any():
        problems.append(f"{int(df['pano_id'].isna().sum()):,} row(s) have no pano_id")
    bad = df["score"].isna() | ~np.isfinite(df["score"].to_numpy(dtype=float, na_value=np.nan))
    if bad.any():
        problems.append(f"{int(bad.sum()):,} score(s) are missing or not finite, "
                        f"e.g. pano {df.loc[bad, 'pano_id'].iloc[0]!r}")
    dup = df["pano_id"].duplicated(keep=False)
    if dup.any():
        problems.append(f"pano {df.loc[dup, 'pano_id'].iloc[0]!r} and {int(dup.sum()) - 1:,} other row(s) "
                        "repeat a pano_id")
    if problems:
        msg = f"{where}: " + "; ".join(problems) + "."
        raise InputFileError(msg)
    df["pano_id"] = df["pano_id"].astype(str)
    return df


def ranker_scores(panos_dir: Path, ranker_dir: Path, cluster: Cluster | None = None) -> pd.DataFrame:
    """Score every indexed view with the trained ranker (``ranking.score.scores_for``), on ``cluster`` if given."""
    hint = "train one with `make ranker`, or pass --scores FILE (Parquet or CSV with columns pano_id, score)"
    if not (ranker_dir / "model.pt").exists():
        cached = ranker_dir / "scores.parquet"
        also = f" ({str(cached)!r} exists: --scores {cached} uses it as is)" if cached.exists() else ""
        msg = f"No trained ranker in {str(ranker_dir)!r} (no model.pt); {hint}{also}."
        raise RankerMissingError(msg)
    try:
        # Imported here: the ranker is optional (its code needs torch), and ranking imports the pipeline.
        from ranking.score import scores_for  # noqa: PLC0415
    except ImportError as e:
        msg = f"The ranker code (ranking.score) cannot be imported ({e}); {hint}."
        raise RankerMissingError(msg) from e
    scores = scores_for(panos_dir, ranker_dir) if cluster is None else scores_for(panos_dir, ranker_dir,
                                                                                  scheduler=cluster)
    return _check_scores(scores, f"ranker scores from {str(ranker_dir)!r}")


# ---------------------------------------------------------------------------
# Plots


def plot_landmarks(rec: dict[str, Any], *, nodes: pd.DataFrame, edges: pd.DataFrame, index: pd.DataFrame,
                   panos_dir: Path, out: Path) -> Path:
    """Draw one route: the map with its numbered landmarks, and a strip of the four landmark views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from PIL import Image

    by_id = nodes.set_index("node_id")
    lat = by_id.loc[rec["nodes"], "lat"].to_numpy(float)
    lon = by_id.loc[rec["nodes"], "lon"].to_numpy(float)
    proj = LocalProjection(float(lat.mean()), float(lon.mean()))
    x, y = proj.to_xy(lat, lon)
    pad = 0.15 * max(np.ptp(x), np.ptp(y), 100.0)
    x0, x1, y0, y1 = x.min() - pad, x.max() + pad, y.min() - pad, y.max() + pad

    ex_all, ey_all = proj.to_xy(by_id["lat"].to_numpy(float), by_id["lon"].to_numpy(float))
    pos_of = pd.Series(np.arange(len(by_id)), index=by_id.index)
    iu = pos_of.reindex(edges["u"]).to_numpy()
    iv = pos_of.reindex(edges["v"]).to_numpy()
    ok = ~(np.isnan(iu) | np.isnan(iv))
    iu, iv = iu[ok].astype(int), iv[ok].astype(int)
    segs = np.stack([np.c_[ex_all[iu], ey_all[iu]], np.c_[ex_all[iv], ey_all[iv]]], axis=1)

    fig = plt.figure(figsize=(12, 9.6), dpi=100)
    grid = fig.add_gridspec(2, 4, height_ratios=[3.2, 1.0], hspace=0.24, wspace=0.05)
    ax = fig.add_subplot(grid[0, :])
    # widen the short side so the map fills its panel at 1 m = 1 m
    box = ax.get_position()
    target = (box.width * fig.get_figwidth()) / (box.height * fig.get_figheight())
    cx, cy, wx, wy = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
    wx, wy = max(wx, wy * target), max(wy, wx / target)
    x0, x1, y0, y1 = cx - wx / 2, cx + wx / 2, cy - wy / 2, cy + wy / 2
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    inside = ((segs[..., 0] >= x0) & (segs[..., 0] <= x1)
              & (segs[..., 1] >= y0) & (segs[..., 1] <= y1)).any(axis=1)
    ax.add_collection(LineCollection(segs[inside], colors="#bbbbbb", linewidths=0.8, zorder=1))
    ax.plot(x, y, color="#1f77b4", lw=2.5, zorder=2, label="route")
    on_int = by_id.loc[rec["nodes"], "is_intersection"].to_numpy(bool)
    ax.scatter(x[on_int], y[on_int], s=18, color="black", zorder=3, label="intersection on route")
    ax.scatter([x[0]], [y[0]], s=140, marker="s", color="#2ca02c", zorder=4, label="source")
    labels = ["1", "2", "3", "4"]
    lm = list(rec["landmarks"]) + [len(rec["nodes"]) - 1]
    for k, p in enumerate(lm):
        colour = "#d62728" if k == 3 else "#ff7f0e"
        label = "destination (L4)" if k == 3 else ("landmark" if k == 0 else None)
        ax.scatter([x[p]], [y[p]], s=320, marker="*" if k == 3 else "o", color=colour,
                   edgecolors="black", zorder=5, label=label)
        ax.annotate(labels[k], (x[p], y[p]), xytext=(9, 9), textcoords="offset points", fontsize=13,
                    weight="bold", zorder=6, bbox={"boxstyle": "round,pad=0.2", "fc": "white", "alpha": 0.85})
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(loc="best", fontsize=9)
    ax.set_title(f"{rec['route_id']}: {rec['length_m']:,.0f} m, objective {rec['objective']:.3f} "
                 f"(f1 {rec['f1']:.2f}, f2 {rec['f2']:.2f}, f3 {rec['f3']:.2f}; min gap {rec['f1_m']:,.0f} m)")

    view = index.set_index("pano_id")["view_front"] if "view_front" in index.columns else pd.Series(dtype=object)
    cand = {c["position"]: c for c in rec["candidates"]}
    for k, p in enumerate(lm):
        vax = fig.add_subplot(grid[1, k])
        vax.set_xticks([])
        vax.set_yticks([])
        pid = rec["pano_ids"][p]
        rel = view.get(pid) if pid is not None else None
        path = panos_dir / rel if isinstance(rel, str) and rel else None
        if path is not None and path.exists():
            with Image.open(path) as im:
                vax.imshow(np.asarray(im.convert("RGB")))
        else:
            vax.text(0.5, 0.5, "no view", ha="center", va="center", transform=vax.transAxes)
        c = cand.get(p)
        info = f"d {c['d_m']:.0f} m, score {c['score']:.2f}" if c else "destination"
        vax.set_title(f"L{k + 1} (pos {p}): {info}", fontsize=9)

    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
    return out


# ---------------------------------------------------------------------------
# The stage


@dataclass(frozen=True)
class StagePaths:
    """What the landmarks stage reads and writes (the command line's --graph, --routes, --panos, --out ...)."""

    graph_dir: Path
    routes: Path
    panos_dir: Path
    out: Path
    #: A table of ``pano_id, score`` to use instead of the ranker, or None.
    scores: Path | None = None
    #: The trained ranker to score the views with when ``scores`` is None.
    ranker_dir: Path | None = None

    @property
    def skipped(self) -> Path:
        """``landmarks_skipped.jsonl`` beside the output: the routes skipped and why."""
        return self.out.with_name(f"{self.out.stem}_skipped{self.out.suffix or '.jsonl'}")


#: What to do when the panorama files are missing or stale.
PANOS_HINT = "attach panoramas with the panos stage (`make panos`)"


def _read_routes(path: Path) -> list[dict]:
    routes = read_jsonl_artifact(path, hint="sample routes first (`make routes`)")
    if not routes:
        msg = f"{str(path)!r} holds no routes; sample routes first (`make routes`)."
        raise EmptyRegionError(msg)
    return routes


def _pair_with_views(routes: list[dict], paths: StagePaths,
                     known_panos: set[str]) -> tuple[list[tuple[dict, list]], int]:
    """Pair each route with its views (``sequences.jsonl``), collecting every mismatch before reporting.

    Returns the (route, pano ids) pairs and the number of candidate views (views at intermediate nodes).
    """
    seq_path = paths.panos_dir / "sequences.jsonl"
    sequences = {r["route_id"]: r for r in read_jsonl_artifact(seq_path, hint=PANOS_HINT)}
    problems, jobs, seen = [], [], set()
    for k, r in enumerate(routes, 1):
        rid = r.get("route_id")
        if not isinstance(rid, str) or not isinstance(r.get("nodes"), list):
            msg = f"{str(paths.routes)!r} line {k} lacks a route_id string or a nodes list; regenerate it."
            raise InputFileError(msg)
        if rid in seen:
            msg = f"{str(paths.routes)!r} repeats route_id {rid!r} (line {k}); regenerate it."
            raise InputFileError(msg)
        seen.add(rid)
        seq = sequences.get(rid)
        pano_ids = seq.get("pano_ids") if seq else None
        if seq is not None and (list(seq.get("nodes", [])) != list(r["nodes"])
                                or len(pano_ids or []) != len(r["nodes"])):
            problems.append(f"route {rid!r} has different nodes in {str(seq_path)!r}")
            continue
        if pano_ids is None:
            pano_ids = [None] * len(r["nodes"])
        unknown = [p for p in pano_ids if p is not None and p not in known_panos]
        if unknown:
            problems.append(f"route {rid!r} names pano {unknown[0]!r}, which is not in index.parquet")
            continue
        jobs.append((r, pano_ids))
    if problems:
        more = f" (and {len(problems) - 3:,} more)" if len(problems) > 3 else ""
        msg = (f"{str(paths.panos_dir)!r} does not match {str(paths.routes)!r}: " + "; ".join(problems[:3]) + more
               + f"; {PANOS_HINT} again.")
        raise InputFileError(msg)
    n_views = sum(sum(p is not None for p in ids[1:-1]) for _, ids in jobs)
    if n_views == 0:
        msg = (f"None of the {len(routes):,} routes in {str(paths.routes)!r} has a view at an intermediate node "
               f"in {str(seq_path)!r}; {PANOS_HINT}, and check its missing.jsonl.")
        raise EmptyRegionError(msg)
    return jobs, n_views


def _score_views(paths: StagePaths, known_panos: set[str], jobs: list[tuple[dict, list]],
                 cluster: Cluster | None = None) -> dict[str, float]:
    """Every candidate view's raw score, from the --scores table or the trained ranker."""
    if paths.scores is not None:
        scores = read_scores_file(paths.scores)
        where = f"--scores file {str(paths.scores)!r}"
        unknown = sorted(set(scores["pano_id"]) - known_panos)
        if unknown:
            index = paths.panos_dir / "index.parquet"
            msg = (f"{where} names {len(unknown):,} pano id(s) that are not in {str(index)!r}, "
                   f"e.g. {unknown[0]!r}; score the views of this panos dir.")
            raise InputFileError(msg)
    else:
        scores = ranker_scores(paths.panos_dir, paths.ranker_dir, cluster)
        where = f"the ranker in {str(paths.ranker_dir)!r}"
    score_of = dict(zip(scores["pano_id"], scores["score"].astype(float)))
    needed = {p for _, ids in jobs for p in ids[1:-1] if p is not None}
    unscored = sorted(needed - score_of.keys())
    if unscored:
        msg = (f"{where} has no score for {len(unscored):,} of the {len(needed):,} candidate views, "
               f"e.g. {unscored[0]!r}.")
        raise InputFileError(msg)
    return score_of


#: Routes per task on a Dask cluster: about 64 ms of solving against a few ms of Dask per task.
ROUTES_PER_TASK = 64


@dataclass(frozen=True)
class _RouteInputs:
    """What every route's selection needs besides the route: sent once to each worker on a cluster."""

    is_int: np.ndarray
    lengths: EdgeLengths
    cfg: LandmarksConfig


def _select_one(r: dict, pano_ids: list, score_of: dict[str, float], inputs: _RouteInputs) -> dict[str, Any] | Skip:
    node_list = [int(x) for x in r["nodes"]]
    if len(node_list) < 2:
        return Skip(r["route_id"], "too_few_views", "route has fewer than two nodes")
    if max(node_list) >= inputs.is_int.size or min(node_list) < 0:
        msg = f"Route {r['route_id']!r} names node ids outside the graph; rerun the routes stage."
        raise InputFileError(msg)
    cum = inputs.lengths.along(node_list, route_id=r["route_id"])
    return select_landmarks(r["route_id"], node_list, pano_ids, cum, inputs.is_int[node_list], score_of, inputs.cfg)


def _select_chunk(inputs: _RouteInputs, chunk: list[tuple[dict, list, dict]]) -> list:
    """The task on a Dask worker: :func:`_select_one` for each (route, its pano ids, their scores) of ``chunk``."""
    return [_select_one(r, pano_ids, scores, inputs) for r, pano_ids, scores in chunk]


def _select_all(jobs: list[tuple[dict, list]], nodes: pd.DataFrame, edges: pd.DataFrame,
                score_of: dict[str, float], cfg: LandmarksConfig,
                cluster: Cluster | None = None) -> tuple[list[dict], list[Skip]]:
    """Run :func:`select_landmarks` on every route, here or on ``cluster``; return the records and the skips."""
    is_int = np.zeros(int(nodes["node_id"].max()) + 1, dtype=bool)
    is_int[nodes["node_id"].to_numpy(np.int64)] = nodes["is_intersection"].to_numpy(bool)
    inputs = _RouteInputs(is_int, EdgeLengths(edges), cfg)
    bar = tqdm(total=len(jobs), desc="landmarks" if cluster is None else "landmarks (dask)", unit="route",
               leave=False)
    if cluster is None:
        results = []
        for r, pano_ids in jobs:
            results.append(_select_one(r, pano_ids, score_of, inputs))
            bar.update(1)
    else:  # a route and the scores of its views per task; the graph once per worker
        chunks = [[(r, ids, {p: score_of[p] for p in ids[1:-1] if p is not None}) for r, ids in chunk]
                  for chunk in chunked(jobs, ROUTES_PER_TASK)]
        by_chunk = {}
        for i, part in cluster.map_chunks(_select_chunk, chunks, cluster.share(inputs), name="landmarks"):
            by_chunk[i] = part
            bar.update(len(part))
        results = [res for i in range(len(chunks)) for res in by_chunk[i]]
    bar.close()
    records = [res for res in results if not isinstance(res, Skip)]
    return records, [res for res in results if isinstance(res, Skip)]


def choose_landmarks(cfg: LandmarksConfig, paths: StagePaths, *,
                     scheduler: Scheduler | Cluster | None = None) -> list[dict]:
    """Run the landmarks stage: check the inputs, choose every route's landmarks, write them and the plots.

    Returns the written records. Every problem with the inputs raises one
    :class:`~core.errors.InputFileError` (or ``EmptyRegionError``) and writes nothing.
    ``scheduler`` (a Dask address or an open cluster, pipeline/compute.py)
    scores the views and selects the landmarks on its workers, with the same output.
    """
    t0 = time.perf_counter()
    nodes = read_nodes(paths.graph_dir, ("node_id", "lat", "lon", "is_intersection"))
    edges = read_edges(paths.graph_dir)
    routes = _read_routes(paths.routes)
    index = read_pano_index(paths.panos_dir, ("pano_id", "node_id"))
    known_panos = set(index["pano_id"].astype(str))
    jobs, n_views = _pair_with_views(routes, paths, known_panos)
    with connected(scheduler) as cluster:
        score_of = _score_views(paths, known_panos, jobs, cluster)
        records, skips = _select_all(jobs, nodes, edges, score_of, cfg, cluster)

    reasons = Counter(s.reason for s in skips)
    if not records:
        why = ", ".join(f"{k} {v:,}" for k, v in reasons.most_common())
        msg = (f"No route of {len(routes):,} can hold {N_LANDMARKS} landmarks ({why}); "
               f"lower --min-gap-m (now {cfg.min_gap_m:g} m) or attach more imagery.")
        raise EmptyRegionError(msg)
    write_jsonl(paths.out, records)
    write_jsonl(paths.skipped, [s.record() for s in skips])

    n_plots = min(cfg.plots, len(records))
    plot_dir = paths.out.parent / "landmark_plots"
    for rec in records[:n_plots]:
        plot_landmarks(rec, nodes=nodes, edges=edges, index=index, panos_dir=paths.panos_dir,
                       out=plot_dir / f"{rec['route_id']}.png")

    skip_txt = ", ".join(f"{k} {v:,}" for k, v in reasons.most_common()) or "none"
    mean_obj = float(np.mean([r["objective"] for r in records]))
    log.info("Chose %d landmarks on %s of %s routes from %s candidate views (%s solver, mean objective %.3f; "
             "skipped: %s; %s plots) in %.1f s -> %s",
             N_LANDMARKS, f"{len(records):,}", f"{len(routes):,}", f"{n_views:,}", cfg.solver, mean_obj,
             skip_txt, f"{n_plots:,}", time.perf_counter() - t0, paths.out)
    return records
