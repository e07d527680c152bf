"""The evaluator's bounded-memory parts: the release's episodes as flat arrays, and running sums of the metrics.

:mod:`navigation.evaluate` scores a release in chunks of at most
:data:`CHUNK_EPISODES` episodes (one chunk never mixes two random-walk
repeats) and keeps of each chunk only what the report needs:

* :class:`Golds` holds the ground truth of every episode of the split (id,
  level, start heading and node path, read straight from the release's JSON
  lines without building :class:`~navigation.release.RouteRecord` objects);
* :class:`Tally` adds up every metric per level, per budget and threshold of
  the figure's sweeps and per repeat, and turns the sums into the report's
  ``levels`` and ``sweeps``: the same means, counts and spread over repeats
  as one pass over every episode at once, up to the last bit of a float sum
  (the sums of the chunks are added exactly, with :func:`math.fsum`).

So the evaluator's memory is that of one chunk plus the ground truth, whatever
the number of repeats, and its time grows linearly with episodes x repeats.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pj

from .errors import ConfigError, InputFileError
from .options import LEVEL_KEYS, SPLIT_CHOICES

#: The figure's x axes: extra trajectory length (0-300%) and the destination threshold.
SWEEP_EXTRA = (0.0, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0)
SWEEP_THRESHOLD_M = (10.0, 25.0, 50.0, 75.0, 100.0, 150.0, 200.0, 250.0, 300.0)
#: Per-episode metrics, in the order the table prints them.
METRICS = ("spl", "ne_m", "steps", "success", "tc", "spd_m", "sed", "ndtw", "sdtw", "ne_graph_m", "path_length_m",
           "shortest_m", "truncated")
#: What the sweeps plot (besides ``steps_success``), and what ``sd_over_repeats`` spreads.
SWEEP_KEYS = ("spl", "ne_m", "steps", "success")
SD_KEYS = ("spl", "ne_m", "steps", "success")
#: Episodes scored at once: the evaluator's working memory is about 100 bytes per node of one chunk's trajectories.
CHUNK_EPISODES = 16_384


@numba.njit(cache=True, nogil=True)
def segment_cumsum(ptr, x):
    """Return the running sum of ``x`` restarted at every ``ptr[e]``: each segment's sums as if it were alone."""
    out = np.empty(x.shape[0])
    for e in range(ptr.shape[0] - 1):
        s = 0.0
        for i in range(ptr[e], ptr[e + 1]):
            s += x[i]
            out[i] = s
    return out


def chunks(n: int, size: int | None = None) -> list[tuple[int, int]]:
    """Split ``range(n)`` into consecutive ``(start, stop)`` slices of at most ``size`` (:data:`CHUNK_EPISODES`)."""
    size = max(int(CHUNK_EPISODES if size is None else size), 1)
    return [(a, min(a + size, n)) for a in range(0, n, size)]


# --------------------------------------------------------------------------- the ground truth


@dataclass(frozen=True, slots=True)
class Gold:
    """One episode's ground truth, what the prediction checks read (``id``, ``level``, ``nodes``, ``start_heading``)."""

    id: str
    level: int
    nodes: np.ndarray
    start_heading: float


_GOLD_SCHEMA = pa.schema([("id", pa.string()), ("level", pa.int64()), ("nodes", pa.list_(pa.int64())),
                          ("start_heading", pa.float64())])


def _read_columns(path: Path, schema: pa.Schema) -> pa.Table:
    """Read only ``schema``'s fields of a release's JSON-lines file (pyarrow's reader: the rest is parsed, not kept)."""
    if not path.is_file():
        msg = f"{str(path)!r} does not exist; the release is incomplete: export it again (`python -m pipeline export`)."
        raise InputFileError(msg)
    if path.stat().st_size == 0:
        return schema.empty_table()
    opts = pj.ParseOptions(explicit_schema=schema, unexpected_field_behavior="ignore")
    try:
        return pj.read_json(path, read_options=pj.ReadOptions(block_size=16 << 20), parse_options=opts)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
        msg = f"{str(path)!r} is not valid JSON lines of release records ({e}); export the release again."
        raise InputFileError(msg) from e


def level_file(root: Path, split: str, level: int) -> Path:
    """The release file of one split at one difficulty level (4: ``routes/``, 1-3: ``levels/<k>/``)."""
    return root / ("routes" if level == 4 else f"levels/{level}") / f"{split}.jsonl"


class Golds:
    """The ground truth of a list of episodes as flat arrays: ``ids``, ``level``, ``heading``, ``ptr`` and ``nodes``.

    Episode ``e`` walks ``nodes[ptr[e]:ptr[e + 1]]`` from heading ``heading[e]``.
    """

    def __init__(self, ids: list[str], level: np.ndarray, heading: np.ndarray, ptr: np.ndarray, nodes: np.ndarray):
        self.ids, self.level, self.heading, self.ptr, self.nodes = ids, level, heading, ptr, nodes

    @classmethod
    def read(cls, root: str | Path, splits: tuple[str, ...], levels: tuple[int, ...]) -> Golds:
        """Read the episodes of ``splits`` at ``levels``, level by level then split by split (the evaluator's order).

        An id that appears twice is kept once, at its first place.
        """
        root = Path(root)
        tables = []
        for k in levels:
            for s in splits:
                path = level_file(root, s, k)
                t = _read_columns(path, _GOLD_SCHEMA)
                for name in _GOLD_SCHEMA.names:
                    if t.column(name).null_count:
                        msg = (f"{str(path)!r}: {t.column(name).null_count:,} records have no {name!r}; "
                               "export the release again.")
                        raise InputFileError(msg)
                tables.append(t)
        t = pa.concat_tables(tables) if tables else _GOLD_SCHEMA.empty_table()
        ids = t.column("id").to_pylist()
        lens = pc.list_value_length(t.column("nodes")).to_numpy().astype(np.int64)
        out = cls(ids, t.column("level").to_numpy().astype(np.int64),
                  t.column("start_heading").to_numpy().astype(float),
                  np.concatenate([[0], np.cumsum(lens)]).astype(np.int64),
                  pc.list_flatten(t.column("nodes")).to_numpy().astype(np.int64))
        if len(set(ids)) == len(ids):
            return out
        seen: set[str] = set()
        first = []
        for i, x in enumerate(ids):
            if x not in seen:
                seen.add(x)
                first.append(i)
        return out.take(np.asarray(first, dtype=np.int64))

    @staticmethod
    def read_ids(root: str | Path, splits: tuple[str, ...], levels: tuple[int, ...]) -> frozenset[str]:
        """Return the ids of the episodes of ``splits`` at ``levels`` (nothing else is kept)."""
        schema = pa.schema([("id", pa.string())])
        return frozenset(x for k in levels for s in splits
                         for x in _read_columns(level_file(Path(root), s, k), schema).column("id").to_pylist())

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, idx: np.ndarray) -> Golds:
        """The episodes ``idx``, in that order."""
        lens = np.diff(self.ptr)[idx]
        ptr = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        src = np.repeat(self.ptr[idx] - ptr[:-1], lens) + np.arange(int(ptr[-1]))
        return Golds([self.ids[i] for i in idx.tolist()], self.level[idx], self.heading[idx], ptr, self.nodes[src])

    def record(self, e: int) -> Gold:
        return Gold(self.ids[e], int(self.level[e]), self.nodes[self.ptr[e] : self.ptr[e + 1]], float(self.heading[e]))

    def records(self) -> dict[str, Gold]:
        """Episode id -> its :class:`Gold`."""
        return {x: self.record(e) for e, x in enumerate(self.ids)}

    def flat(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """``(ptr, nodes)`` of episodes ``a..b-1``, ``ptr`` from 0."""
        return self.ptr[a : b + 1] - self.ptr[a], self.nodes[self.ptr[a] : self.ptr[b]]

    def counts(self) -> dict[str, int]:
        """Episodes per level key (``"1"``..``"4"``)."""
        return {str(k): int(n) for k, n in zip(*np.unique(self.level, return_counts=True))}


# --------------------------------------------------------------------------- options and rows


def check_options(levels, split: str, predictions, baseline: str | None, repeats: int) -> None:
    """Raise one ConfigError for levels, split, predictions or baseline, and repeats that do not fit."""
    bad = [k for k in levels if k not in LEVEL_KEYS]
    if bad or not levels or split not in SPLIT_CHOICES:
        msg = (f"levels must be some of {LEVEL_KEYS} and split one of {SPLIT_CHOICES}, "
               f"got {tuple(levels)!r} and {split!r}.")
        raise ConfigError(msg)
    if (predictions is None) == (baseline is None):
        msg = "Give either predictions or a baseline ('random' or 'oracle'), not both or neither."
        raise ConfigError(msg)
    if baseline is not None and baseline not in ("random", "oracle"):
        msg = f"baseline must be 'random' or 'oracle', got {baseline!r}."
        raise ConfigError(msg)
    if repeats < 1 or (repeats > 1 and baseline != "random"):
        msg = f"repeats must be 1, or more for the random baseline only; got {repeats!r}."
        raise ConfigError(msg)


def _json_number(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def episode_rows(per: dict[str, np.ndarray], ids, levels: np.ndarray, missing: np.ndarray,
                 repeat: int | None = None) -> list[dict]:
    """One row per episode: ``id``, ``level``, ``submitted``, ``success``, its ``metrics`` (and ``repeat``)."""
    cols = {k: per[k].tolist() for k in METRICS}
    out = []
    for e, (iid, level) in enumerate(zip(ids, np.asarray(levels).tolist())):
        m = {k: _json_number(cols[k][e]) for k in METRICS}
        m["steps"] = int(m["steps"])
        m["truncated"] = bool(m["truncated"])
        row = {"id": iid, "level": int(level), "submitted": not bool(missing[e]),
               "success": bool(cols["success"][e] > 0), "metrics": m}
        if repeat is not None:
            row["repeat"] = int(repeat)
        out.append(row)
    return out


# --------------------------------------------------------------------------- running sums


def level_masks(levels: np.ndarray, wanted: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Level key (``"1"``..``"4"``, ``"all"``) -> which episodes it averages."""
    return {key: np.ones(levels.size, dtype=bool) if key == "all" else levels == int(key) for key in wanted}


def _total(parts: list[float]) -> float:
    """The sum of partial sums, exactly rounded when all are finite (inf and NaN propagate)."""
    if all(math.isfinite(p) for p in parts):
        return math.fsum(parts)
    return float(np.sum(parts))


def _mean(parts: list[float], n: int) -> float | None:
    """The mean of ``n`` values given as partial sums; None for none, or when one is not finite."""
    if n == 0:
        return None
    m = _total(parts) / n
    return m if math.isfinite(m) else None


class Tally:
    """Running sums of every per-episode metric: per level, per (budget, threshold) setting, per repeat.

    Setting 0 is the report's (``extra``, ``threshold_m``); with ``sweeps``
    the figure's settings follow, :data:`SWEEP_EXTRA` at ``threshold_m`` then
    :data:`SWEEP_THRESHOLD_M` at ``extra``. Feed it chunks with :meth:`add`;
    :meth:`report` gives ``levels`` and ``sweeps``.
    """

    def __init__(self, wanted: tuple[str, ...], *, extra: float | None, threshold_m: float, sweeps: bool = True):
        self.wanted = tuple(wanted)
        self.extra, self.threshold_m, self.sweeps = extra, threshold_m, sweeps
        self.settings = [(extra, threshold_m)]
        if sweeps:
            self.settings += [(x, threshold_m) for x in SWEEP_EXTRA] + [(extra, t) for t in SWEEP_THRESHOLD_M]
        self._sum: dict[tuple, list[float]] = defaultdict(list)  # (setting, level key, metric) -> partial sums
        self._n: dict[tuple, int] = defaultdict(int)  # (setting, level key[, "ok"]) -> episodes (successful ones)
        self._missing: dict[str, int] = defaultdict(int)
        self._rep: dict[tuple, list[float]] = defaultdict(list)  # (level key, repeat, metric) -> partial sums
        self._rep_n: dict[tuple, int] = defaultdict(int)
        self._max_repeat = -1

    def add(self, scores, levels: np.ndarray, repeats: np.ndarray) -> dict[str, np.ndarray]:
        """Add a chunk (a :class:`~navigation.evaluate.Scores`, its episodes' levels and repeats).

        Returns the chunk's per-episode metrics at setting 0 (for the report's ``per_episode``).
        """
        masks = level_masks(np.asarray(levels), self.wanted)
        repeats = np.asarray(repeats)
        reps = np.unique(repeats).tolist()
        if reps:
            self._max_repeat = max(self._max_repeat, int(reps[-1]))
        fixed = {}
        for s, (x, t) in enumerate(self.settings):
            per = scores.at(extra=x, threshold_m=t)
            if s == 0:
                fixed = per
            ok_all = per["success"] > 0
            for key, m in masks.items():
                n = int(m.sum())
                if n == 0:
                    continue
                ok = m & ok_all
                self._n[s, key] += n
                self._n[s, key, "ok"] += int(ok.sum())
                for k in METRICS if s == 0 else SWEEP_KEYS:
                    self._sum[s, key, k].append(float(np.sum(per[k][m])))
                self._sum[s, key, "steps_success"].append(float(np.sum(per["steps"][ok])))
                if s == 0:
                    self._missing[key] += int((m & scores.missing).sum())
                    self._add_repeats(per, m, repeats, reps, key)
        return fixed

    def _add_repeats(self, per: dict, m: np.ndarray, repeats: np.ndarray, reps: list[int], key: str) -> None:
        for j in reps:
            mj = m if len(reps) == 1 else m & (repeats == j)
            nj = int(mj.sum())
            if nj:
                self._rep_n[key, j] += nj
                for k in SD_KEYS:
                    self._rep[key, j, k].append(float(np.sum(per[k][mj])))

    def means(self, s: int, key: str, keys=METRICS) -> dict:
        """The means of ``keys`` and ``steps_success`` at setting ``s`` over level ``key``."""
        n = self._n[s, key]
        out = {k: _mean(self._sum[s, key, k], n) for k in keys}
        out["steps_success"] = _mean(self._sum[s, key, "steps_success"], self._n[s, key, "ok"])
        return out

    def _sd(self, key: str, n_rep: int) -> dict[str, float]:
        def rep_mean(j: int, k: str) -> float:
            n = self._rep_n[key, j]
            return _total(self._rep[key, j, k]) / n if n else math.nan

        return {k: float(np.std([rep_mean(j, k) for j in range(n_rep)])) for k in SD_KEYS}

    def report(self, gold_counts: dict[str, int]) -> dict:
        """Return ``{"levels": ..., "sweeps": ...}`` (sweeps only when asked for) from what was added."""
        n_rep = self._max_repeat + 1 if self._max_repeat >= 0 else 1
        out: dict = {"levels": {}}
        for key in self.wanted:
            row = self.means(0, key)
            row["episodes"] = self._n[0, key] // n_rep
            # Submitted = scored minus the missing ones scored as failures; missing = the level's records not submitted.
            row["submitted"] = row["episodes"] - self._missing[key] // n_rep
            row["missing"] = max(gold_counts.get(key, 0) - row["submitted"], 0)
            if n_rep > 1 and self._n[0, key]:
                row["repeats"] = n_rep
                row["sd_over_repeats"] = self._sd(key, n_rep)
            out["levels"][key] = row
        if self.sweeps:
            sw = {"extra": list(SWEEP_EXTRA), "threshold_m": list(SWEEP_THRESHOLD_M), "fixed_extra": self.extra,
                  "fixed_threshold_m": self.threshold_m, "by_extra": {}, "by_threshold": {}}
            ranges = {"by_extra": range(1, 1 + len(SWEEP_EXTRA)),
                      "by_threshold": range(1 + len(SWEEP_EXTRA), 1 + len(SWEEP_EXTRA) + len(SWEEP_THRESHOLD_M))}
            for key in self.wanted:
                if not self._n[0, key]:
                    continue
                for name, settings in ranges.items():
                    rows = [self.means(s, key, SWEEP_KEYS) for s in settings]
                    sw[name][key] = {k: [r[k] for r in rows]
                                     for k in ("spl", "ne_m", "steps", "steps_success", "success")}
            out["sweeps"] = sw
        return out
