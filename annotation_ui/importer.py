"""Import pipeline artifacts into the app's database, and publish them as assignments.

Ranking items come from ``pairs/tasks.jsonl`` (pairs with a ``gold`` answer
become qualification pairs). Description items come from ``landmarks.jsonl``
joined with ``routes.jsonl`` (headings), ``graph/nodes.parquet`` (coordinates),
``panos/index.parquet`` (images) and ``graph/edges.parquet`` (the road layer of
the map and the street names the checks look for). Each item's payload holds
everything its page shows, so the app needs only the images at run time.
Follow items (instructions to follow through the street view) come from the
stored route descriptions or from a release's instructions; their payload also
holds the ground-truth route, which the page never sees.
Import is idempotent: items are keyed by (region, kind, key).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import secrets
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import sqlalchemy as sa
from sqlalchemy.orm import Session

from navigation.release import load_release
from pipeline.artifacts import RegionPaths
from pipeline.curate import assemble_instruction

from .models import Assignment, Batch, Item, Region, Submission, utcnow
from .navigation import GraphMissingError, region_graph

log = logging.getLogger(__name__)

REGION_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
VIEWS = ("left", "front", "right", "rear")


class ImportFilesError(ValueError):
    """A region's artifacts are missing or inconsistent."""


@dataclass
class ImportReport:
    region: str
    rank_items: int = 0
    gold_items: int = 0
    describe_items: int = 0
    qual_routes: int = 0
    street_names: int = 0
    problems: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (f"Imported region {self.region!r}: {self.rank_items:,} ranking pairs, {self.gold_items:,} gold pairs, "
                f"{self.describe_items:,} routes, {self.qual_routes:,} qualification route(s), "
                f"{self.street_names:,} street names.")


def check_region_name(region: str) -> str:
    if not isinstance(region, str) or not REGION_RE.fullmatch(region):
        msg = f"Region name {region!r} is not valid; use lower-case letters, digits, '-' and '_'."
        raise ImportFilesError(msg)
    return region


def new_id(prefix: str) -> str:
    return prefix + secrets.token_hex(8)


def street_names_from_edges(edges) -> list[str]:
    """Return the distinct street names (OSM ``name``; ``;`` separates several)."""
    names: set[str] = set()
    if "name" not in edges.columns:
        return []
    for raw in edges["name"].dropna().unique():
        for part in str(raw).split(";"):
            part = part.strip()
            if len(part) >= 3:
                names.add(part)
    return sorted(names)


def _basemap_segments(nodes, edges, bbox: tuple[float, float, float, float], *,
                      arrays: tuple | None = None) -> list[list[float]]:
    """Return road segments ``[lat1, lon1, lat2, lon2]`` inside ``bbox`` (south, west, north, east).

    Densification nodes (``osm_id == -1``, degree 2) lie on straight lines between
    OSM nodes, so chains through them are merged into one segment. ``arrays`` is
    ``_graph_arrays(nodes, edges)``, computed once per import rather than per route.
    """
    s, w, n, e = bbox
    lat, lon, osm, eu, ev = arrays or _graph_arrays(nodes, edges)
    inside = (lat >= s) & (lat <= n) & (lon >= w) & (lon <= e)
    adj: dict[int, set[int]] = defaultdict(set)
    # The edges touching the box, picked in one vectorised pass (a Python loop over every edge of the
    # region per route made an import of 10,000 routes take half an hour), in the file's order.
    sel = np.flatnonzero((eu != ev) & (inside[eu] | inside[ev])) if len(eu) else np.zeros(0, np.int64)
    for u, v in zip(eu[sel].tolist(), ev[sel].tolist()):
        adj[u].add(v)
        adj[v].add(u)
    dense = set() if osm is None else {x for x, near in adj.items() if len(near) == 2 and osm[x] == -1}

    seen: set[tuple[int, int]] = set()
    walked: set[tuple[int, int]] = set()  # (end, last hop) of every chain walked: the same chain backwards
    out = []
    for a in list(adj):
        if a in dense:
            continue
        for b0 in adj[a]:
            if (a, b0) in walked:
                continue  # walking it back would reach a segment already kept (or a loop)
            prev, cur = a, b0
            guard = 0
            while cur in dense and guard < 100_000:
                x, y = adj[cur]
                prev, cur = cur, (y if x == prev else x)
                guard += 1
            if cur not in dense:
                walked.add((cur, prev))
            key = (min(a, cur), max(a, cur), )
            if key in seen or a == cur:
                continue
            seen.add(key)
            out.append([round(float(lat[a]), 6), round(float(lon[a]), 6),
                        round(float(lat[cur]), 6), round(float(lon[cur]), 6)])
    # Pure loops of densified nodes have no kept node; they are rare and dropped.
    return out


def _graph_arrays(nodes, edges) -> tuple:
    """``(lat, lon, osm_id or None, u, v)`` as NumPy arrays: what ``_basemap_segments`` reads for every route."""
    osm = nodes["osm_id"].to_numpy(np.int64) if "osm_id" in nodes.columns else None
    return (nodes["lat"].to_numpy(np.float64), nodes["lon"].to_numpy(np.float64), osm,
            edges["u"].to_numpy(np.int64), edges["v"].to_numpy(np.int64))


def _route_payload(rec: dict, route: dict | None, nodes, edges, pano_rows: dict, region: str, *,
                   arrays: tuple | None = None) -> dict:
    arrays = arrays or _graph_arrays(nodes, edges)
    node_lat, node_lon = arrays[0], arrays[1]
    node_ids = [int(x) for x in rec["nodes"]]
    pano_ids = rec.get("pano_ids") or [None] * len(node_ids)
    headings = (route or {}).get("headings_deg") or [0.0] * len(node_ids)
    steps = []
    for pos, nid in enumerate(node_ids):
        row = pano_rows.get(pano_ids[pos]) if pano_ids[pos] else None
        steps.append({
            "node": nid,
            "lat": round(float(node_lat[nid]), 7),
            "lon": round(float(node_lon[nid]), 7),
            "heading": round(float(headings[pos]) if pos < len(headings) else 0.0, 2),
            "pano": row["path"] if row else None,
            "views": {v: row.get(f"view_{v}") for v in VIEWS} if row else None,
            "pano_id": pano_ids[pos],
        })
    lats = [st["lat"] for st in steps]
    lons = [st["lon"] for st in steps]
    # A margin of about 120 m around the route.
    dlat = 120 / 111_320
    dlon = 120 / (111_320 * max(0.1, math.cos(math.radians(sum(lats) / len(lats)))))
    bbox = (min(lats) - dlat, min(lons) - dlon, max(lats) + dlat, max(lons) + dlon)
    sub_routes = [[int(sr[0]), int(sr[-1])] for sr in rec["sub_routes"]]
    landmarks = [int(p) for p in rec["landmarks"]] + [len(node_ids) - 1]
    return {
        "route_id": rec["route_id"],
        "region": region,
        "length_m": float((route or {}).get("length_m") or 0.0),
        "steps": steps,
        "sub_routes": sub_routes,
        "landmarks": landmarks,
        "bbox": list(bbox),
        "basemap": _basemap_segments(nodes, edges, bbox, arrays=arrays),
    }


def _trim_route(payload: dict, n_sub: int) -> dict:
    """Return a copy of a route payload cut after its first ``n_sub`` sub-routes."""
    n_sub = max(1, min(n_sub, len(payload["sub_routes"])))
    end = payload["sub_routes"][n_sub - 1][1]
    out = dict(payload)
    out["steps"] = payload["steps"][: end + 1]
    out["sub_routes"] = payload["sub_routes"][:n_sub]
    out["landmarks"] = [p for p in payload["landmarks"] if p <= end][:n_sub]
    if len(out["landmarks"]) < n_sub:
        out["landmarks"].append(end)
    out["route_id"] = payload["route_id"] + ":qual"
    return out


def _known_items(s: Session, region: str, kinds: tuple[str, ...]) -> dict[tuple[str, str], Item]:
    """The region's items of ``kinds`` by (kind, key), read in one query for ``_upsert_item``.

    An import then makes no query per item: a lookup per item was a round trip (and
    a flush) each, and on PostgreSQL, planned while the table was still empty, it
    walked every item of the kind so far, so an import took time quadratic in its size.
    """
    return {(it.kind, it.key): it for it in s.scalars(sa.select(Item).where(Item.region == region,
                                                                           Item.kind.in_(kinds)))}


def _upsert_item(s: Session, known: dict[tuple[str, str], Item], region: str, kind: str, key: str, payload: dict,
                 gold: str | None = None) -> Item:
    """Insert or update one item; ``known`` is ``_known_items`` of the region (kept up to date here)."""
    item = known.get((kind, key))
    if item is None:
        item = known[(kind, key)] = Item(region=region, kind=kind, key=key, payload=payload, gold=gold)
        s.add(item)
    else:
        item.payload = payload
        item.gold = gold
    return item


def check_region_files(data_dir: str | Path, region: str) -> Path:
    """Check the region's name and that it has tasks to import; return its folder (nothing is read or made)."""
    check_region_name(region)
    paths = RegionPaths.of(region, data_dir)
    root, tasks_path, lm_path = paths.root, paths.pair_tasks, paths.landmarks
    if not tasks_path.exists() and not lm_path.exists():
        msg = (f"Region {region!r} has neither {str(tasks_path)!r} nor {str(lm_path)!r}; "
               f"run the pipeline (`make demo` or the pairs and landmarks stages) first.")
        raise ImportFilesError(msg)
    return root


def _jsonl_records(path: Path, remedy: str) -> list[tuple[int, object]]:
    """Read a JSONL artifact as ``(line number, value)``; a bad line is an ImportFilesError naming file and line."""
    out = []
    try:
        with open(path, encoding="utf-8") as fh:
            for i, line in enumerate(fh, 1):
                line = line.strip()
                if not line:
                    continue
                try:
                    out.append((i, json.loads(line)))
                except json.JSONDecodeError as e:
                    msg = f"{str(path)!r} line {i} is not valid JSON ({e.msg}); {remedy}."
                    raise ImportFilesError(msg) from e
    except UnicodeDecodeError as e:
        raise ImportFilesError(f"{str(path)!r} is not UTF-8 text; {remedy}.") from e
    except OSError as e:
        raise ImportFilesError(f"{str(path)!r} cannot be read ({e.strerror or e}); {remedy}.") from e
    return out


def _read_parquet(path: Path, columns: tuple[str, ...], remedy: str):
    """Read a Parquet artifact that must have ``columns``; anything else is an ImportFilesError naming the file."""
    try:
        df = pd.read_parquet(path)
    except Exception as e:  # pyarrow raises its own (ArrowInvalid, ...) for a file that is not Parquet
        raise ImportFilesError(f"{str(path)!r} is not a readable Parquet file ({type(e).__name__}); {remedy}.") from e
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ImportFilesError(f"{str(path)!r} has no column {', '.join(map(repr, missing))}; {remedy}.")
    return df


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_pair(t, where: str) -> None:
    remedy = "regenerate it (the pairs stage: make pairs)"
    if not isinstance(t, dict):
        raise ImportFilesError(f"{where} is not a JSON object (a pair with pair_id, path_a and path_b); {remedy}.")
    pid = t.get("pair_id")
    if not isinstance(pid, str) or not pid.strip() or len(pid) > 200:
        raise ImportFilesError(f"{where} has no pair_id (a text of 1-200 characters); {remedy}.")
    for k in ("path_a", "path_b"):
        if not isinstance(t.get(k), str) or not t[k]:
            raise ImportFilesError(f"{where} (pair {pid!r}) has no {k} (the image's path under panos/); {remedy}.")
    reg = t.get("region")
    if reg is not None and not (isinstance(reg, str) and REGION_RE.fullmatch(reg)):
        raise ImportFilesError(f"{where} (pair {pid!r}) has region {reg!r}, which is not a region name; {remedy}.")


def _check_route(rec, where: str, n_nodes: int) -> None:
    remedy = "regenerate it (the landmarks stage: make landmarks)"
    if not isinstance(rec, dict):
        raise ImportFilesError(f"{where} is not a JSON object (a route with route_id, nodes, landmarks and "
                               f"sub_routes); {remedy}.")
    rid = rec.get("route_id")
    if not isinstance(rid, str) or not rid.strip() or len(rid) > 190:
        raise ImportFilesError(f"{where} has no route_id (a text of 1-190 characters); {remedy}.")
    nodes = rec.get("nodes")
    if not isinstance(nodes, list) or not nodes or not all(_is_int(x) and 0 <= x < n_nodes for x in nodes):
        raise ImportFilesError(f"{where} (route {rid!r}): nodes must be a list of node ids of graph/nodes.parquet "
                               f"(0 to {n_nodes - 1:,}); {remedy}.")
    subs = rec.get("sub_routes")
    if not isinstance(subs, list) or not all(isinstance(sr, list) and sr and all(_is_int(x) and 0 <= x < len(nodes)
                                                                                  for x in sr) for sr in subs):
        raise ImportFilesError(f"{where} (route {rid!r}): sub_routes must be lists of positions along nodes; {remedy}.")
    marks = rec.get("landmarks")
    if not isinstance(marks, list) or not all(_is_int(x) and 0 <= x < len(nodes) for x in marks):
        raise ImportFilesError(f"{where} (route {rid!r}): landmarks must be positions along nodes; {remedy}.")
    pano_ids = rec.get("pano_ids")
    if pano_ids is not None and not (isinstance(pano_ids, list) and len(pano_ids) == len(nodes)):
        raise ImportFilesError(f"{where} (route {rid!r}): pano_ids must be a list as long as nodes; {remedy}.")


@dataclass
class RegionFiles:
    """A region's artifacts, read and checked by ``read_region``: what ``import_region`` writes."""

    region: str
    street_names: list[str]
    pairs: list[tuple[str, dict, str | None]]  # (pair_id, payload, gold answer or None)
    routes: list[dict]  # the describe items' payloads
    qual_route: dict | None
    problems: list[str] = field(default_factory=list)


def read_region(data_dir: str | Path, region: str, *, qual_subroutes: int = 2) -> RegionFiles:
    """Read and check every artifact of ``data/<region>/`` the import needs; touch no database.

    Anything missing or malformed raises ImportFilesError naming the file (and line)
    and what to run, before a database is opened or written.
    """
    paths = RegionPaths(check_region_files(data_dir, region))
    tasks_path, lm_path = paths.pair_tasks, paths.landmarks
    out = RegionFiles(region=region, street_names=[], pairs=[], routes=[], qual_route=None)

    edges = None
    edges_path = paths.edges
    if edges_path.exists():
        edges = _read_parquet(edges_path, ("u", "v"), "rerun the graph stage")
        out.street_names = street_names_from_edges(edges)
    else:
        out.problems.append(f"{str(edges_path)!r} is missing: street-name checks are off for {region!r}.")

    if tasks_path.exists():
        for line, t in _jsonl_records(tasks_path, "regenerate it (the pairs stage: make pairs)"):
            _check_pair(t, f"{str(tasks_path)!r} line {line}")
            keys = ("pair_id", "image_a", "image_b", "path_a", "path_b", "unit", "criteria", "left")
            payload = {k: t.get(k) for k in keys}
            payload["left"] = payload["left"] if payload["left"] in ("a", "b") else "a"
            payload["region"] = t.get("region") or region
            gold = t.get("gold")
            out.pairs.append((t["pair_id"], payload, gold if gold in ("a", "b", "tie") else None))

    if lm_path.exists():
        nodes_path, index_path = paths.nodes, paths.pano_index
        for p in (nodes_path, index_path):
            if not p.exists():
                msg = f"{str(p)!r} is missing; the route pages need it. Run the graph and panos stages."
                raise ImportFilesError(msg)
        nodes = _read_parquet(nodes_path, ("node_id", "lat", "lon"), "rerun the graph stage")
        nodes = nodes.sort_values("node_id").reset_index(drop=True)
        if edges is None:
            edges = pd.DataFrame({"u": [], "v": []})
        index = _read_parquet(index_path, ("pano_id", "path"), "rerun the panos stage")
        pano_rows = {r["pano_id"]: r for r in index.to_dict("records")}
        arrays = _graph_arrays(nodes, edges)
        routes = {}
        routes_path = paths.routes
        if routes_path.exists():
            for line, r in _jsonl_records(routes_path, "regenerate it (the routes stage: make routes)"):
                if not isinstance(r, dict) or not isinstance(r.get("route_id"), str):
                    raise ImportFilesError(f"{str(routes_path)!r} line {line} is not a route with a route_id; "
                                           "regenerate it (the routes stage: make routes).")
                routes[r["route_id"]] = r
        for line, rec in _jsonl_records(lm_path, "regenerate it (the landmarks stage: make landmarks)"):
            where = f"{str(lm_path)!r} line {line}"
            if isinstance(rec, dict) and len(rec.get("sub_routes") or []) < 1:
                out.problems.append(f"Route {rec.get('route_id')!r} has no sub-routes; skipped.")
                continue
            _check_route(rec, where, len(nodes))
            try:
                payload = _route_payload(rec, routes.get(rec["route_id"]), nodes, edges, pano_rows, region,
                                         arrays=arrays)
            except (KeyError, TypeError, ValueError, IndexError) as e:
                msg = (f"{where} (route {rec['route_id']!r}) does not fit routes.jsonl, the graph or the panoramas "
                       f"({type(e).__name__}: {e}); regenerate the route and landmark files (make routes landmarks).")
                raise ImportFilesError(msg) from e
            out.routes.append(payload)
        if out.routes:
            shortest = min(out.routes, key=lambda p: (p["length_m"] or len(p["steps"]), p["route_id"]))
            out.qual_route = _trim_route(shortest, qual_subroutes)
    return out


def import_region(s: Session, data_dir: str | Path, region: str, *, qual_subroutes: int = 2,
                  files: RegionFiles | None = None) -> ImportReport:
    """Load ``data/<region>/`` artifacts into items (idempotent); the caller commits.

    ``files`` is ``read_region``'s result when the caller read (and so checked) them
    before opening the database; otherwise they are read here first.
    """
    if files is None:
        files = read_region(data_dir, region, qual_subroutes=qual_subroutes)
    rep = ImportReport(region=region, problems=list(files.problems))
    names = files.street_names
    reg = s.get(Region, region)
    if reg is None:
        s.add(Region(name=region, street_names=names))
    else:
        reg.street_names = names
        reg.imported_at = utcnow()
    rep.street_names = len(names)
    known = _known_items(s, region, ("rank", "qual_rank", "describe", "qual_route"))
    for pair_id, payload, gold in files.pairs:
        if gold is not None:
            _upsert_item(s, known, region, "qual_rank", pair_id, payload, gold)
            rep.gold_items += 1
        else:
            _upsert_item(s, known, region, "rank", pair_id, payload)
            rep.rank_items += 1
    for payload in files.routes:
        _upsert_item(s, known, region, "describe", payload["route_id"], payload)
        rep.describe_items += 1
    if files.qual_route is not None:
        _upsert_item(s, known, region, "qual_route", files.qual_route["route_id"], files.qual_route)
        rep.qual_routes = 1
    s.flush()
    log.info(rep.summary())
    return rep


def publish(s: Session, *, region: str, kind: str, workers_per_item: int, reward_cents: int,
            name: str | None = None) -> tuple[Batch, int]:
    """Give every item of ``kind`` at least ``workers_per_item`` slots; return the batch and new slot count."""
    if kind not in ("rank", "describe", "follow"):
        msg = f"Only 'rank', 'describe' and 'follow' items are published, got {kind!r}."
        raise ValueError(msg)
    if not 1 <= int(workers_per_item) <= 100:
        msg = f"Workers per item must be 1-100, got {workers_per_item!r}."
        raise ValueError(msg)
    batch = Batch(name=name or f"{region} {kind} x{workers_per_item}", region=region, kind=kind,
                  workers_per_item=int(workers_per_item), reward_cents=int(reward_cents))
    s.add(batch)
    s.flush()
    # An ``excluded`` row (a description's author kept off its follow item) is not a slot.
    counts = dict(s.execute(
        sa.select(Item.id, sa.func.count(Assignment.id))
        .outerjoin(Assignment, sa.and_(Assignment.item_id == Item.id, Assignment.status != "excluded"))
        .where(Item.region == region, Item.kind == kind).group_by(Item.id)).all())
    maxslot = dict(s.execute(sa.select(Assignment.item_id, sa.func.max(Assignment.slot))
                             .join(Item, Item.id == Assignment.item_id)
                             .where(Item.region == region, Item.kind == kind).group_by(Assignment.item_id)).all())
    rows = []
    for item_id, c in counts.items():
        start = (maxslot.get(item_id) if maxslot.get(item_id) is not None else -1) + 1
        for k in range(max(0, int(workers_per_item) - int(c))):
            rows.append({"id": new_id("a"), "item_id": item_id, "batch_id": batch.id, "kind": kind,
                         "slot": start + k, "status": "open", "lease_count": 0})
    if rows:
        s.execute(sa.insert(Assignment), rows)
        if s.get_bind().dialect.name == "postgresql":
            # Planner statistics for the new rows now, not at autovacuum's next round: the
            # ranking loop's statements are prepared (and their generic plans chosen) on the
            # first answers, which come at once after a publish.
            s.execute(sa.text("ANALYZE items, assignments"))
    log.info("Published %s slots of %s items (%s, %s workers per item).", f"{len(rows):,}", f"{len(counts):,}", kind,
             workers_per_item)
    return batch, len(rows)


def add_slot(s: Session, item: Item, batch_id: int | None) -> Assignment:
    """Add one more open slot to ``item`` (used when a rejected answer is to be redone)."""
    top = s.scalar(sa.select(sa.func.max(Assignment.slot)).where(Assignment.item_id == item.id))
    a = Assignment(id=new_id("a"), item_id=item.id, batch_id=batch_id, kind=item.kind,
                   slot=(top if top is not None else -1) + 1, status="open", lease_count=0)
    s.add(a)
    return a


def gold_from_consensus(s: Session, *, region: str, min_votes: int = 3) -> int:
    """Promote ranking pairs whose approved judgements all agree (no ties) to qualification gold.

    The pairs stage proposes gold from OSM facts (or takes the requester's own);
    this adds gold the crowd itself agrees on, as many crowd pipelines do.
    Returns how many gold pairs were added.
    """
    votes: dict[int, list[str]] = defaultdict(list)
    approved = (sa.select(Submission.item_id, Submission.answer).join(Item, Item.id == Submission.item_id)
                .where(Item.region == region, Item.kind == "rank", Submission.review == "approved"))
    for item_id, answer in s.execute(approved):
        votes[item_id].append((answer or {}).get("winner"))
    added = 0
    for item_id, ws in votes.items():
        if len(ws) >= min_votes and len(set(ws)) == 1 and ws[0] in ("a", "b"):
            item = s.get(Item, item_id)
            exists = s.scalar(sa.select(Item.id).where(Item.region == region, Item.kind == "qual_rank",
                                                       Item.key == item.key))
            if exists is None:
                s.add(Item(region=region, kind="qual_rank", key=item.key, payload=dict(item.payload), gold=ws[0]))
                added += 1
    s.flush()
    log.info("Promoted %s ranking pairs to gold (%s or more agreeing approved judgements).", f"{added:,}", min_votes)
    return added


# -- follow items ---------------------------------------------------------------------
@dataclass
class FollowReport:
    region: str
    items: int = 0
    excluded: int = 0
    skipped: list[str] = field(default_factory=list)
    not_sampled: int = 0

    def summary(self) -> str:
        sample = f", {self.not_sampled:,} descriptions outside the follow sample" if self.not_sampled else ""
        return (f"Made {self.items:,} follow items for region {self.region!r} ({len(self.skipped):,} skipped{sample}); "
                f"{self.excluded:,} describers kept off the instructions of routes they described.")


def exclude_worker(s: Session, item_id: int, worker_id: str, *, kind: str = "follow") -> bool:
    """Keep ``worker_id`` off ``item_id`` for good: an ``excluded`` assignment row in their name.

    The claim never hands out an excluded row (it has no batch and is not open), and
    a worker is never offered an item they hold a row of, so this is the whole rule.
    Returns False when the worker already has a row for the item.
    """
    if s.scalar(sa.select(Assignment.id).where(Assignment.item_id == item_id, Assignment.worker_id == worker_id)):
        return False
    low = s.scalar(sa.select(sa.func.min(Assignment.slot)).where(Assignment.item_id == item_id))
    s.add(Assignment(id=new_id("x"), item_id=item_id, batch_id=None, kind=kind, slot=min(-1, (low or 0) - 1),
                     status="excluded", worker_id=worker_id, lease_count=0))
    s.flush()
    return True


def describers_of(s: Session, region: str, route_id: str) -> list[str]:
    """Return the app workers who submitted a description of ``route_id`` (they know the route)."""
    return sorted(set(s.scalars(sa.select(Submission.worker_id).join(Item, Item.id == Submission.item_id)
                                .where(Item.region == region, Item.kind == "describe", Item.key == route_id))))


def describe_item_id(s: Session, region: str, route_id: str) -> int | None:
    """Return the id of the route's describe item, if the app has one."""
    return s.scalar(sa.select(Item.id).where(Item.region == region, Item.kind == "describe", Item.key == route_id))


def holds_or_did(s: Session, item_id: int, worker_id: str) -> bool:
    """Has the worker held (or done) a slot of the item? Then they have seen what it shows."""
    return s.scalar(sa.select(Assignment.id).where(
        Assignment.item_id == item_id, Assignment.worker_id == worker_id,
        Assignment.status.in_(("leased", "submitted")))) is not None


def _exclude_describers(s: Session, item: Item, region: str, route_id: str, extra: list[str] = ()) -> int:
    return sum(exclude_worker(s, item.id, w) for w in sorted(set(describers_of(s, region, route_id)) | set(extra)))


def _follow_gold(graph, nodes: list[int]) -> tuple[list[int], str]:
    """The follow item's ground truth: ``nodes`` (city ids) on the graph the follower walks, or why it cannot be.

    On the environment graph (``panos/env/``) that is the route through its
    panoramas, the nodes without one dropped (navigation.RegionGraph.express):
    one step of the gold path is one move of the follower. The route must start
    and end at a node with a panorama, and each step must be an edge of the walk.
    Without a graph the route is kept as it is (the follow page needs the graph anyway).
    """
    if graph is None:
        return nodes, ""
    gold = graph.express(nodes)
    if len(gold) < 2 or gold[0] != nodes[0] or gold[-1] != nodes[-1]:
        return gold, "its start or end is not a node of the region's graph (no panorama there)"
    if not graph.is_path(gold):
        return gold, ("it is not a path in the region's graph" + (" (it crosses a gap in the panoramas)"
                                                                    if graph.on_env else ""))
    return gold, ""


def _graph_kind(graph) -> str | None:
    """Which graph a follow item's gold path is expressed on: ``environment`` (``panos/env/``) or ``city``."""
    return None if graph is None else ("environment" if graph.on_env else "city")


def _release_city_ids(release_root: Path):
    """Environment id -> city id for a release on the environment graph (``graph/nodes.parquet`` ``graph_node_id``).

    None for a release whose node ids are the city graph's (no such column).
    """
    path = Path(release_root) / "graph" / "nodes.parquet"
    if not path.exists():
        return None
    names = pq.read_schema(path).names
    if "graph_node_id" not in names:
        return None
    t = pd.read_parquet(path, columns=["node_id", "graph_node_id"]).sort_values("node_id")
    return dict(zip(t["node_id"].astype(int).tolist(), t["graph_node_id"].astype(int).tolist()))


def _gold_length(graph, nodes: list[int], fallback: float) -> float:
    if graph is not None:
        try:
            length = graph.path_length(nodes)
        except (KeyError, ValueError):
            length = 0.0
        if length > 0:
            return round(length, 3)
    return float(fallback or 0.0)


def in_follow_share(route_id: str, share: float) -> bool:
    """Whether route ``route_id`` is in the follow sample of ``share`` (0..1): a hash of the id, no state.

    A route in the sample at one share is in it at every larger share.
    """
    u = int.from_bytes(hashlib.sha256(f"follow-share:{route_id}".encode()).digest()[:8], "big") / 2.0**64
    return u < share


def follow_items_from_descriptions(s: Session, *, region: str, data_dir: str | Path,
                                   reviews: tuple[str, ...] = ("pending", "approved"),
                                   per_route: int | None = None, share: float = 1.0) -> FollowReport:
    """Make one follow item per stored route description in ``reviews`` (idempotent; the caller commits).

    ``per_route`` keeps only the first that many descriptions of each route (the
    offline demo follows one per route to stay quick). ``share`` < 1 follows the
    routes of a fixed sample, about that share of them (:func:`in_follow_share`:
    the same routes whatever else is stored), as the paper measured its Human row
    on a sample; the others are counted in the report as not sampled.

    The item's key is the description's export id (``desc-<assignment>``); its payload
    holds the instruction (D1 L1 D2 L2 ... as the curate stage assembles it), the
    route's nodes (the ground truth, never sent to a page), the start heading and the
    route length. Every worker who described the same route is kept off the item.
    """
    check_region_name(region)
    rep = FollowReport(region=region)
    known = _known_items(s, region, ("follow",))
    try:
        graph = region_graph(data_dir, region)
    except GraphMissingError:
        graph = None  # lengths come from the route records; the follow page needs the graph anyway
    rows = s.execute(sa.select(Submission, Item).join(Item, Item.id == Submission.item_id)
                     .where(Item.region == region, Item.kind == "describe", Submission.review.in_(list(reviews)))
                     .order_by(Submission.id)).all()
    taken: dict[str, int] = defaultdict(int)
    for sub, item in rows:
        if per_route is not None and taken[item.key] >= per_route:
            continue
        if share < 1.0 and not in_follow_share(item.key, share):
            rep.not_sampled += 1
            continue
        taken[item.key] += 1
        p = item.payload
        landmarks = list(sub.answer.get("landmarks") or [])
        directions = list(sub.answer.get("directions") or [])
        route = [int(st["node"]) for st in p.get("steps") or []]
        if len(route) < 2 or not landmarks or len(landmarks) != len(directions):
            rep.skipped.append(f"description of submission {sub.id} has no route or no texts")
            continue
        gold, why = _follow_gold(graph, route)
        if why:
            rep.skipped.append(f"route {item.key!r}: {why}")
            continue
        ins = assemble_instruction(landmarks, directions)
        payload = {
            "origin": "description", "description_id": f"desc-{sub.assignment_id}",
            "description_submission_id": sub.id, "describer": sub.worker_id, "description_source": sub.source,
            "route_id": item.key, "region": region, "level": len(landmarks), "instruction": ins["text"],
            "parts": [{"direction": d, "landmark": lm} for d, lm in zip(directions, landmarks)],
            "gold": gold, "start_node": gold[0], "start_heading": float(p["steps"][0].get("heading") or 0.0),
            "gold_length_m": _gold_length(graph, gold, p.get("length_m")), "graph": _graph_kind(graph),
        }
        fitem = _upsert_item(s, known, region, "follow", payload["description_id"], payload)
        s.flush()
        rep.excluded += _exclude_describers(s, fitem, region, item.key, [sub.worker_id])
        rep.items += 1
    log.info(rep.summary())
    return rep


def follow_items_from_release(s: Session, release_dir: str | Path, *, region: str, data_dir: str | Path,
                              split: str = "test", levels: tuple[int, ...] = (4,)) -> FollowReport:
    """Make one follow item per release record of ``split`` at ``levels`` (idempotent; the caller commits).

    The paper measured its Human row on the test split. Keys are
    ``rel-<version>-<record id>``; describers of the record's route known to this
    app are kept off it.
    """
    check_region_name(region)
    rel = load_release(release_dir)
    version = str(rel.manifest.get("version") or Path(release_dir).name)
    rep = FollowReport(region=region)
    known = _known_items(s, region, ("follow",))
    try:
        graph = region_graph(data_dir, region)
    except GraphMissingError:
        graph = None
    city_of = _release_city_ids(rel.root)  # a release on the environment graph names its nodes 0..N-1
    for level in levels:
        for r in rel.records(split, int(level)):
            try:
                route = [int(n) if city_of is None else city_of[int(n)] for n in r.nodes]
            except KeyError:
                route = []
            gold, why = _follow_gold(graph, route) if len(route) >= 2 else (route, "")
            if len(route) < 2 or why:
                rep.skipped.append(f"release record {r.id!r} has no route in the region's graph"
                                   + (f": {why}" if why else ""))
                continue
            desc_id = r.parent_id or r.id
            # A release made from this app's export names the description it came from.
            desc = (s.scalar(sa.select(Submission).where(Submission.assignment_id == desc_id[5:]))
                    if desc_id.startswith("desc-") else None)
            payload = {
                "origin": "release", "release": version, "release_id": r.id, "split": split,
                "description_id": desc_id, "description_submission_id": desc.id if desc else None,
                "describer": desc.worker_id if desc else None,
                "description_source": r.provenance, "route_id": r.route_id, "region": region, "level": r.level,
                "instruction": r.instruction.text,
                "parts": [{"direction": seg.direction, "landmark": seg.landmark} for seg in r.segments],
                "gold": gold, "start_node": gold[0], "start_heading": float(r.start_heading),
                "gold_length_m": _gold_length(graph, gold, r.extra.get("length_m")), "graph": _graph_kind(graph),
            }
            fitem = _upsert_item(s, known, region, "follow", f"rel-{version}-{r.id}", payload)
            s.flush()
            rep.excluded += _exclude_describers(s, fitem, region, r.route_id, [desc.worker_id] if desc else [])
            rep.items += 1
    log.info(rep.summary())
    return rep
