"""The torch-free part of the release reader: the typed records, :class:`Release` and :func:`load_release`.

Everything here is public through :mod:`navigation.release`, which adds the
torch names (``NavigationDataset``, ``collate_routes``) of
:mod:`navigation.dataset`. The records live here so that the dataset module
reads releases without importing :mod:`navigation.release` back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import pyarrow.parquet as pq

from .errors import InputFileError

#: The release's splits (``pipeline.splits`` imports this).
SPLITS = ("train", "val", "test")
LEVELS = (1, 2, 3, 4, "all")
VIEWS = ("panorama", "front", "left", "right", "rear")


@dataclass(frozen=True)
class Segment:
    """One (L^j, D^j) pair of T(X): walk ``direction`` until you see ``landmark``."""

    landmark: str
    direction: str


@dataclass(frozen=True)
class Landmark:
    index: int
    position: int  # index into the record's nodes
    node_id: int
    pano_id: str | None
    lat: float
    lon: float
    description: str


@dataclass(frozen=True)
class MemoryRef:
    segment: int
    path: str  # relative to the release root
    scale_m_per_px: float
    steps: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class Instruction:
    text: str
    spans: tuple[dict, ...]
    tokens: tuple[str, ...]
    token_spans: tuple[tuple[int, int], ...]
    token_classes: tuple[int, ...]  # 0 landmark, 1 direction


@dataclass(frozen=True)
class RouteRecord:
    """A full route (level 4) or a k-landmark sub-route (levels 1-3) of a release."""

    id: str
    route_id: str
    split: str
    level: int
    nodes: tuple[int, ...]
    pano_ids: tuple[str | None, ...]
    coordinates: tuple[tuple[float, float], ...]
    headings_deg: tuple[float, ...]
    start_heading: float
    end_heading: float
    landmarks: tuple[Landmark, ...]
    sub_routes: tuple[tuple[int, int], ...]
    segments: tuple[Segment, ...]
    instruction: Instruction
    memory: tuple[MemoryRef, ...]
    actions: tuple[int, ...]
    provenance: str
    parent_id: str | None = None
    first_segment: int = 1
    #: Fields only full routes carry (descriptions, worker_id, timings, review, imagery ...).
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_json(cls, d: dict) -> "RouteRecord":
        ins = d["instruction"]
        known = {"id", "route_id", "split", "level", "nodes", "pano_ids", "coordinates", "headings_deg",
                 "start_heading", "end_heading", "landmarks", "sub_routes", "segments", "instruction", "memory",
                 "actions", "provenance", "parent_id", "first_segment"}
        return cls(
            id=d["id"], route_id=d["route_id"], split=d["split"], level=int(d["level"]),
            nodes=tuple(d["nodes"]), pano_ids=tuple(d["pano_ids"]),
            coordinates=tuple((float(a), float(b)) for a, b in d["coordinates"]),
            headings_deg=tuple(d["headings_deg"]), start_heading=d["start_heading"], end_heading=d["end_heading"],
            landmarks=tuple(Landmark(**lm) for lm in d["landmarks"]),
            sub_routes=tuple((int(a), int(b)) for a, b in d["sub_routes"]),
            segments=tuple(Segment(s["landmark"], s["direction"]) for s in d["segments"]),
            instruction=Instruction(ins["text"], tuple(ins["spans"]), tuple(ins["tokens"]),
                                    tuple((int(a), int(b)) for a, b in ins["token_spans"]),
                                    tuple(ins["token_classes"])),
            memory=tuple(MemoryRef(m["segment"], m["path"], m["scale_m_per_px"],
                                   tuple((s["path"], s["scale_m_per_px"]) for s in m.get("steps", ())))
                         for m in d["memory"]),
            actions=tuple(d["actions"]), provenance=d["provenance"], parent_id=d.get("parent_id"),
            first_segment=int(d.get("first_segment", 1)), extra={k: v for k, v in d.items() if k not in known},
        )


def _read_jsonl(path: Path) -> list[dict]:
    with open(path, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


class Release:
    """A release folder: its records per split and level, and its panorama index."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        for rel in ("schema.json", "manifest.json", "routes/train.jsonl"):
            if not (self.root / rel).exists():
                msg = f"{str(self.root)!r} is not a release folder (no {rel}); run `python -m pipeline export` first."
                raise InputFileError(msg)
        self.manifest = json.loads((self.root / "manifest.json").read_text(encoding="utf-8"))
        self._cache: dict[tuple, list[RouteRecord]] = {}

    @cached_property
    def stats(self) -> dict:
        return json.loads((self.root / "stats.json").read_text(encoding="utf-8"))

    def records(self, split: str, level: int | str = 4) -> list[RouteRecord]:
        """Return the records of ``split`` at difficulty ``level`` (4 = full routes, or 1, 2, 3, "all")."""
        if split not in SPLITS:
            msg = f"split must be one of {SPLITS}, got {split!r}."
            raise ValueError(msg)
        if level not in LEVELS:
            msg = f"level must be one of {LEVELS}, got {level!r}."
            raise ValueError(msg)
        key = (split, level)
        if key not in self._cache:
            if level == "all":
                out = [r for k in (1, 2, 3, 4) for r in self.records(split, k)]
            else:
                p = self.root / ("routes" if level == 4 else f"levels/{level}") / f"{split}.jsonl"
                out = [RouteRecord.from_json(d) for d in _read_jsonl(p)]
            self._cache[key] = out
        return self._cache[key]

    @cached_property
    def panoramas(self) -> dict[str, dict]:
        """pano_id -> its row of panos/index.parquet (paths are relative to the release root, or None)."""
        rows = pq.read_table(self.root / "panos" / "index.parquet").to_pylist()
        return {r["pano_id"]: r for r in rows}

    def view_path(self, pano_id: str | None, view: str = "front") -> Path | None:
        """Return the image file of a panorama (``view="panorama"``) or one of its 4 views, if released."""
        if view not in VIEWS:
            msg = f"view must be one of {VIEWS}, got {view!r}."
            raise ValueError(msg)
        row = self.panoramas.get(pano_id) if pano_id else None
        if not row:
            return None
        rel = row.get("path" if view == "panorama" else f"view_{view}")
        return self.root / rel if rel else None


def load_release(root: str | Path) -> Release:
    """Open a release folder written by ``python -m pipeline export``."""
    return Release(root)


def panoid_nodes(release_root: str | Path) -> dict[str, int]:
    """Return panorama id -> graph node of a release: every Touchdown panoid and every pano of panos/index.parquet."""
    root = Path(release_root)
    out: dict[str, int] = {}
    idx = root / "panos" / "index.parquet"
    if idx.exists():
        t = pq.read_table(idx, columns=["pano_id", "node_id"])
        out.update(zip((str(x) for x in t.column("pano_id").to_pylist()),
                       (int(x) for x in t.column("node_id").to_pylist())))
    precise, plain = root / "graph" / "nodes_precise.csv", root / "graph" / "nodes.txt"
    if precise.exists():
        with open(precise, encoding="utf-8") as fh:
            next(fh, None)
            for line in fh:
                p, nid = line.split(",", 2)[:2]
                out[p] = int(nid)
    elif plain.exists():  # line i is node i (releases before nodes_precise.csv had a header row here)
        with open(plain, encoding="utf-8") as fh:
            lines = [ln.split(",", 1)[0] for ln in fh if ln.strip()]
        if lines and lines[0] == "panoid":
            lines = lines[1:]
        out.update((p, i) for i, p in enumerate(lines))
    return out
