"""Write the versioned dataset release: ``data/<region>/release/<version>/``.

Inputs (docs/ARTIFACTS.md): ``graph/``, ``routes.jsonl``, ``panos/index.parquet``
and ``sequences.jsonl``, ``landmarks.jsonl`` and ``curated/descriptions.jsonl``
(run ``curate`` first). One release record is one annotated description of a
4-landmark route (paper: one navigational description per path).

What is left out, and why, is counted and reported: by default only
``approved`` annotations are released; ``--allow-unreviewed`` adds ``pending``
ones (recorded in the manifest and the datasheet); ``rejected`` ones never go
out. Routes without landmarks or without a panorama sequence are left out too.

The export is deterministic: the same inputs give byte-identical files, except
``manifest.json``'s ``created_at`` (and so the manifest's line in
``checksums.sha256``, which lists every file but itself; the manifest holds
no release file's hash, so nothing is circular). The release is assembled in a
temporary folder beside the target and renamed into place, so a crash never
leaves half a release; its files are made 0644 and its folders 0755 whatever
the umask, so other users, a web server or a tarball can read it.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import logging
import os
import re
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: Which providers' panoramas may be redistributed (their terms of use):
#: our OSM renderer yes (ODbL-derived), Mapillary yes (CC-BY-SA, with
#: attribution), Google no (Street View terms forbid it: ship ids, coordinates
#: and dates with a fetch script instead), a local folder no (unknown terms).
REDISTRIBUTABLE = {"render": True, "mapillary": True, "google": False, "folder": False}
TOUCHDOWN_SPLITS = {"train": "train", "val": "dev", "test": "test"}
SPLITS = ("train", "val", "test")
ODBL = "https://opendatacommons.org/licenses/odbl/1-0/"
CC_BY_SA = "https://creativecommons.org/licenses/by-sa/4.0/"


@dataclass(frozen=True)
class ExportConfig:
    """Settings of the ``[export]`` section of a region config."""

    version: str = "v1"
    seed: int = 0
    fractions: tuple = (0.7, 0.1, 0.2)
    #: ``random`` (seeded 70/10/20 by route) or ``unseen`` (whole areas held out).
    split: str = "random"
    unseen_by: str = "cluster"  # cluster | grid
    unseen_k: int = 8
    unseen_cell_m: float = 500.0
    #: Also write one memory image per step (not only one per sub-route end).
    memory_steps: bool = False
    copy_images: bool = True
    #: What a route description paid, in US dollars, for the datasheet (negative = not recorded).
    pay_usd_per_description: float = -1.0


# --------------------------------------------------------------------------- helpers


def _sha256(path: Path) -> str:
    from core.io import sha256_file

    return sha256_file(path)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", str(name))


def pseudonymise(worker_id: str, key: bytes) -> str:
    """Return a stable pseudonym for a worker: ``w-`` + 16 hex of HMAC-SHA256(key, id)."""
    return "w-" + hmac.new(key, str(worker_id).encode("utf-8"), hashlib.sha256).hexdigest()[:16]


def pseudonym_key(region_dir: Path) -> tuple[bytes, str]:
    """Return the HMAC key for worker pseudonyms and where it came from.

    ``$TALK2NAV_PSEUDONYM_KEY`` wins; otherwise a random key is made once in
    ``data/<region>/secrets/pseudonym.key`` (mode 0600, never released) and
    reused, so re-exports give the same pseudonyms.
    """
    env = os.environ.get("TALK2NAV_PSEUDONYM_KEY")
    if env:
        return env.encode("utf-8"), "environment (TALK2NAV_PSEUDONYM_KEY)"
    p = region_dir / "secrets" / "pseudonym.key"
    if not p.exists():
        import secrets

        from core.io import write_text

        write_text(p, secrets.token_hex(32) + "\n", mode=0o600)  # never readable by others, not even briefly
        os.chmod(p, 0o600)
    return p.read_text(encoding="utf-8").strip().encode("utf-8"), "key file data/<region>/secrets/pseudonym.key"


def _write_parquet_table(path: Path, table) -> None:
    import pyarrow.parquet as pq

    from core.io import atomic_path

    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def _jsonl_bytes(records) -> bytes:
    """Encode records as JSON lines with sorted keys (orjson when installed: ~10x faster on a release)."""
    try:
        import orjson
    except ImportError:  # same content; numbers may be spelled differently (1e-05 vs 1e-5)
        return "".join(json.dumps(r, sort_keys=True, ensure_ascii=False, separators=(",", ":")) + "\n"
                       for r in records).encode("utf-8")
    opt = orjson.OPT_SORT_KEYS | orjson.OPT_APPEND_NEWLINE
    return b"".join(orjson.dumps(r, option=opt) for r in records)


# --------------------------------------------------------------------------- inputs


@dataclass
class Inputs:
    nodes: "object"
    edges: "object"
    pois_path: Path | None
    routes: dict[str, dict]
    sequences: dict[str, dict]
    landmarks: dict[str, dict]
    descriptions: list[dict]
    panos: "object"
    files: dict[str, Path]
    hashes: dict[str, str]
    graph_dir: Path
    #: The follow task's Human row (``crowd/follows_summary.json``), when the crowd export has one.
    follows: dict | None = None


def read_inputs(region_dir: Path) -> Inputs:
    """Read and check every input of the export; a missing one names the stage to run."""
    import pandas as pd

    from core.errors import InputFileError
    from core.io import read_jsonl

    need = {
        "graph/nodes.parquet": "graph",
        "graph/edges.parquet": "graph",
        "routes.jsonl": "routes",
        "panos/index.parquet": "panos",
        "panos/sequences.jsonl": "panos",
        "landmarks.jsonl": "landmarks",
        "curated/descriptions.jsonl": "curate",
    }
    missing = [f"{rel!r} (run `python -m pipeline {stage}`)" for rel, stage in need.items() if not (region_dir / rel).exists()]
    if missing:
        msg = f"The export of {str(region_dir)!r} lacks " + ", ".join(missing) + "."
        raise InputFileError(msg)
    files = {rel: region_dir / rel for rel in need}
    follows = read_follow_summary(region_dir / "crowd" / "follows_summary.json")
    if follows is not None:
        files["crowd/follows_summary.json"] = region_dir / "crowd" / "follows_summary.json"
    pois = region_dir / "graph" / "pois.parquet"
    return Inputs(
        nodes=pd.read_parquet(region_dir / "graph" / "nodes.parquet"),
        edges=pd.read_parquet(region_dir / "graph" / "edges.parquet"),
        pois_path=pois if pois.exists() else None,
        routes={r["route_id"]: r for r in read_jsonl(region_dir / "routes.jsonl")},
        sequences={r["route_id"]: r for r in read_jsonl(region_dir / "panos" / "sequences.jsonl")},
        landmarks={r["route_id"]: r for r in read_jsonl(region_dir / "landmarks.jsonl")},
        descriptions=read_jsonl(region_dir / "curated" / "descriptions.jsonl"),
        panos=pd.read_parquet(region_dir / "panos" / "index.parquet"),
        files=files,
        # Hashed as read, so the manifest describes exactly what this export used.
        hashes={rel: _sha256(p) for rel, p in sorted(files.items())},
        graph_dir=region_dir / "graph",
        follows=follows,
    )


def read_follow_summary(path: Path) -> dict | None:
    """Read the follow task's Human row (``crowd/follows_summary.json``); None when there is none."""
    import json

    from core.errors import InputFileError

    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        msg = f"{str(path)!r} is not readable JSON ({e}); export the crowd data again (`python -m annotation_ui export`)."
        raise InputFileError(msg) from e
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        msg = f"{str(path)!r} has no 'rows' list (see docs/ARTIFACTS.md); export the crowd data again."
        raise InputFileError(msg)
    return data


def follow_rows_markdown(summary: dict) -> str:
    """Return the Human row of the follow task as a Markdown table, beside the paper's."""
    head = "| followers | level | walks | SPL % | NE m | success % | nDTW | steps |\n|---|---|---:|---:|---:|---:|---:|---:|"
    lines = [head]

    def pct(x):
        return f"{100 * x:.1f}" if isinstance(x, (int, float)) else "-"

    def num(x, fmt):
        return format(x, fmt) if isinstance(x, (int, float)) else "-"

    for r in summary.get("rows", []):
        lines.append(f"| {r.get('source', '?')} | {r.get('level', '?')} | {r.get('n', 0):,} | {pct(r.get('spl'))} | "
                     f"{num(r.get('ne_m'), ',.1f')} | {pct(r.get('success'))} | {num(r.get('ndtw'), '.3f')} | "
                     f"{num(r.get('steps'), '.1f')} |")
    paper = summary.get("paper_human_row") or {}
    if paper:
        lines.append(f"| paper (Table 3, people) | 4 | - | {pct(paper.get('spl'))} | {num(paper.get('ne_m'), ',.1f')} "
                     f"| - | - | {num(paper.get('steps'), '.1f')} |")
    return "\n".join(lines)


def select_descriptions(inputs: Inputs, *, allow_unreviewed: bool) -> tuple[list[dict], Counter]:
    """Return the releasable descriptions (sorted) and a count of the others by reason."""
    left_out: Counter = Counter()
    keep = []
    for d in inputs.descriptions:
        review = d.get("review", "pending")
        rid = d["route_id"]
        if review == "rejected":
            left_out["rejected in review"] += 1
        elif review != "approved" and not allow_unreviewed:
            left_out[f"not reviewed ({review}; use --allow-unreviewed)"] += 1
        elif rid not in inputs.routes:
            left_out["route not in routes.jsonl"] += 1
        elif rid not in inputs.landmarks:
            left_out["route has no landmarks (landmarks_skipped)"] += 1
        elif rid not in inputs.sequences:
            left_out["route has no panorama sequence"] += 1
        else:
            keep.append(d)
    keep.sort(key=lambda d: (d["route_id"], str(d["description_id"])))
    return keep, left_out


# --------------------------------------------------------------------------- records


def build_record(d: dict, *, route: dict, seq: dict, lm: dict, coords: np.ndarray, split: str, region: str,
                 key: bytes, providers: list[str], images_included: bool) -> dict:
    """Assemble one release route record from its inputs."""
    from navigation.env import actions_for_path

    nodes = [int(x) for x in route["nodes"]]
    latlon = coords[np.asarray(nodes)]
    headings = [float(h) % 360.0 for h in route["headings_deg"]]
    positions = [int(p) for p in lm["landmarks"]] + [len(nodes) - 1]
    subs = [[int(s[0]), int(s[-1])] for s in lm["sub_routes"]]
    corrected = {"landmarks": list(d["landmarks"]), "directions": list(d["directions"])}
    ins = dict(d["instruction"])
    segments = ins.pop("segments")
    pano_ids = list(seq["pano_ids"])
    rid = route["route_id"]
    return {
        "id": str(d["description_id"]),
        "route_id": rid,
        "region": region,
        "split": split,
        "level": 4,
        "nodes": nodes,
        "pano_ids": pano_ids,
        "coordinates": [[float(a), float(b)] for a, b in latlon],
        "headings_deg": headings,
        "start_heading": headings[0],
        "end_heading": headings[-1],
        "length_m": float(route["length_m"]),
        "landmarks": [
            {"index": j, "position": p, "node_id": nodes[p], "pano_id": pano_ids[p], "lat": float(latlon[p, 0]),
             "lon": float(latlon[p, 1]), "description": corrected["landmarks"][j - 1]}
            for j, p in enumerate(positions, 1)
        ],
        "sub_routes": subs,
        "segments": segments,
        "instruction": ins,
        "memory": [],  # filled by the memory step
        "actions": actions_for_path(latlon[:, 0], latlon[:, 1]),
        "provenance": "simulated" if d.get("source") == "simulated" else "human",
        "descriptions": {
            "raw": d["raw"],
            "corrected": corrected,
            "corrections": d.get("corrections", []),
            "cleanup": d.get("cleanup", []),
            "flags": d.get("flags", []),
            "corrector": d.get("corrector", "offline-symspell"),
        },
        "worker_id": pseudonymise(d["worker_id"], key),
        "platform": d.get("platform"),
        "review": d.get("review", "pending"),
        "timings": {k: d.get(k) for k in ("started_at", "submitted_at", "time_s", "keystrokes", "paste_events")},
        "imagery": {"providers": providers, "included": images_included},
    }


def _route_memory(job: tuple[str, list[list[float]], list[list[int]], bool]) -> list[tuple[dict, list[tuple[str, bytes]]]]:
    """Render one route's memory images: (entry, [(relative path, PNG bytes)]) per segment.

    A pure function of the route, so it runs in a worker process unchanged.
    """
    from navigation import memory

    rid, coordinates, sub_routes, steps = job
    coords = np.asarray(coordinates)
    out = []
    for j, (a, b) in enumerate(sub_routes, 1):
        xy = memory.xy_from_latlon(coords[a : b + 1, 0], coords[a : b + 1, 1])
        m = memory.render_memory(xy)
        rel = f"memory/{_safe(rid)}/seg{j}.png"
        files = [(rel, m.png_bytes())]
        e = {"segment": j, "path": rel, "scale_m_per_px": m.scale_m_per_px}
        if steps:
            e["steps"] = []
            for t, ms in enumerate(memory.render_memory_steps(xy)):
                srel = f"memory/{_safe(rid)}/seg{j}/step{t:03d}.png"
                files.append((srel, ms.png_bytes()))
                e["steps"].append({"path": srel, "scale_m_per_px": ms.scale_m_per_px})
        out.append((e, files))
    return out


def write_memory_images(records: list[dict], out: Path, *, steps: bool, workers: int | None = None,
                        digests: dict[str, str] | None = None, pool_min_routes: int = 200) -> int:
    """Render each route's memory image at every sub-route end (and per step); fill ``record["memory"]``.

    Routes are rendered on a pool of ``workers`` processes (default: the CPUs
    this process may use, at most 4; 1 = in this process). Results come back in
    route order, so the output does not depend on the pool. The SHA-256 of each
    written file goes into ``digests`` (relative path -> hex) for the checksums.
    """
    first: dict[str, dict] = {}
    for rec in records:
        first.setdefault(rec["route_id"], rec)
    jobs = [(rid, r["coordinates"], r["sub_routes"], steps) for rid, r in first.items()]
    if workers is None:
        avail = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = max(1, min(4, avail))
    if workers > 1 and len(jobs) >= pool_min_routes:  # below that, starting a pool costs more than it saves
        import multiprocessing as mp

        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
        with ctx.Pool(workers) as pool:
            results = pool.map(_route_memory, jobs, chunksize=64)
    else:
        results = [_route_memory(j) for j in jobs]
    cache: dict[str, list[dict]] = {}
    n = 0
    for (rid, *_), res in zip(jobs, results):
        cache[rid] = [e for e, _ in res]
        for _, files in res:
            for rel, data in files:
                _put(out / rel, data)
                if digests is not None:
                    digests[rel] = hashlib.sha256(data).hexdigest()
                n += 1
    for rec in records:
        rec["memory"] = cache[rec["route_id"]]
    return n


def _put(path: Path, data: bytes) -> None:
    # Inside the temporary release folder, which is renamed as a whole: plain writes suffice.
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


# --------------------------------------------------------------------------- graph


def link_pois(pois_path: Path, nodes, edges) -> "object":
    """Link every POI to the street edge it faces: nearest undirected edge, distance, and side."""
    import pandas as pd
    import pyarrow.parquet as pq
    import shapely
    from scipy.spatial import cKDTree

    from core.geo import LocalProjection

    table = pq.read_table(pois_path)
    df = table.drop([c for c in table.column_names if c == "geometry"]).to_pandas()
    geom = shapely.from_wkb(table.column("geometry").to_numpy(zero_copy_only=False))
    pts = shapely.get_coordinates(shapely.point_on_surface(geom))  # (n, 2) lon, lat
    proj = LocalProjection(float(nodes["lat"].mean()), float(nodes["lon"].mean()))
    nx_, ny_ = proj.to_xy(nodes["lat"].to_numpy(), nodes["lon"].to_numpy())
    nxy = np.column_stack([nx_, ny_])
    uv = np.sort(edges[["u", "v"]].to_numpy(dtype=np.int64), axis=1)
    uv = np.unique(uv, axis=0)
    out = df[[c for c in ("osm_id", "category", "kind", "name", "brand") if c in df.columns]].copy()
    out["lat"] = pts[:, 1]
    out["lon"] = pts[:, 0]
    if len(uv) == 0 or len(out) == 0:
        for c in ("edge_u", "edge_v", "distance_m", "side"):
            out[c] = pd.Series(dtype="float64" if c == "distance_m" else "object")
        return out
    a, b = nxy[uv[:, 0]], nxy[uv[:, 1]]
    tree = cKDTree((a + b) / 2)
    px, py = proj.to_xy(pts[:, 1], pts[:, 0])
    p = np.column_stack([px, py])
    k = min(16, len(uv))
    _, idx = tree.query(p, k=k)
    idx = idx.reshape(len(p), k)
    A, B = a[idx], b[idx]  # (n, k, 2)
    AB = B - A
    AP = p[:, None, :] - A
    t = np.clip((AP * AB).sum(-1) / np.maximum((AB * AB).sum(-1), 1e-12), 0.0, 1.0)
    closest = A + t[..., None] * AB
    dist = np.linalg.norm(p[:, None, :] - closest, axis=-1)
    best = np.argmin(dist, axis=1)
    rows = np.arange(len(p))
    e = idx[rows, best]
    cross = AB[rows, best, 0] * AP[rows, best, 1] - AB[rows, best, 1] * AP[rows, best, 0]
    out["edge_u"] = uv[e, 0]
    out["edge_v"] = uv[e, 1]
    out["distance_m"] = np.round(dist[rows, best], 3)
    out["side"] = np.where(cross > 0, "left", "right")  # as seen walking from edge_u to edge_v
    return out.reset_index(drop=True)


def write_map_gpkg(out: Path, records: list[dict], subroutes: list[dict]) -> dict[str, int]:
    """Write ``map.gpkg`` (routes, landmarks, panoramas, POIs, nodes, edges; see pipeline/_gis.py) from the release.

    Reads back what the export already wrote in ``out`` (``graph/*.parquet``,
    ``panos/index.parquet``), so the map shows exactly the released data.
    """
    import geopandas as gpd
    import pandas as pd

    from . import _gis

    layers = {"routes": _gis.routes_frame(records, subroutes), "landmarks": _gis.landmarks_frame(records),
              "panoramas": _gis.panoramas_frame(pd.read_parquet(out / "panos" / "index.parquet"))}
    if (out / "graph" / "pois.parquet").exists():
        layers["pois"] = gpd.read_parquet(out / "graph" / "pois.parquet")
    layers["nodes"] = gpd.read_parquet(out / "graph" / "nodes.parquet")
    layers["edges"] = gpd.read_parquet(out / "graph" / "edges.parquet")
    return _gis.write_map(out / "map.gpkg", layers)


def node_panoids(n_nodes: int, panos) -> list[str]:
    """Return one Touchdown panoid per graph node: its first panorama id, else ``node-<id>``."""
    ids = [f"node-{i}" for i in range(n_nodes)]
    first = panos.sort_values("pano_id").drop_duplicates("node_id")
    for nid, pid in zip(first["node_id"].to_numpy(), first["pano_id"].to_numpy()):
        if 0 <= int(nid) < n_nodes:
            ids[int(nid)] = str(pid)
    return ids


def write_graph(out: Path, inputs: Inputs) -> dict:
    """Write graph/ as GeoParquet 1.1 (EPSG:4326, see pipeline/_gis.py) plus Touchdown-style nodes.txt and links.txt."""
    from . import _gis

    nodes, edges = inputs.nodes.sort_values("node_id"), inputs.edges.sort_values(["u", "v"])
    g = out / "graph"
    g.mkdir(parents=True, exist_ok=True)
    _gis.write_geoparquet(g / "nodes.parquet", _gis.nodes_frame(nodes))
    _gis.write_geoparquet(g / "edges.parquet", _gis.edges_frame(edges, nodes))
    n_pois = 0
    if inputs.pois_path is not None:
        _gis.check_geoparquet(inputs.pois_path, "POIs")
        pois = link_pois(inputs.pois_path, nodes, edges)
        pois = pois.sort_values([c for c in ("osm_id",) if c in pois.columns] or list(pois.columns[:1]))
        _gis.write_geoparquet(g / "pois.parquet", _gis.latlon_points_frame(pois))
        n_pois = len(pois)
    n_trees = 0
    for name, what in (("buildings.parquet", "buildings"), ("trees.parquet", "trees")):
        src = inputs.graph_dir / name
        if src.exists():  # re-written, so every layer is GeoParquet 1.1 whatever version the graph stage wrote
            layer = _gis.read_geoparquet(src, what)
            _gis.write_geoparquet(g / name, layer.sort_values("osm_id") if "osm_id" in layer.columns else layer)
            n_trees = len(layer) if what == "trees" else n_trees
    from . import _touchdown

    # Touchdown's own format (graph/nodes.txt, links.txt: no header, integer distinct headings) + *_precise.csv.
    td = _touchdown.for_inputs(inputs)
    td.write(g)
    panoid = td.panoid
    return {"nodes": len(nodes), "edges": len(edges), "pois": n_pois, "trees": n_trees, "panoid": panoid}


# --------------------------------------------------------------------------- panoramas

_FETCH_GOOGLE = '''"""Fetch the Google Street View imagery of this release (not redistributable, so not included).

Usage: GOOGLE_MAPS_API_KEY=... python fetch_google_panos.py [--out images] [--size 640x640] [--fov 90]

Reads google_panos.csv (pano_id, source_pano_id, lat, lon, pano_lat, pano_lon,
heading_deg, capture_date) and saves one Street View Static API image per
(pano, view): front, right, rear and left, relative to the route heading.
Pano ids change over time; when one is gone the script falls back to the
coordinates. Your use must follow Google's terms.
"""
import argparse, csv, os, sys, time, urllib.parse, urllib.request
from pathlib import Path

API = "https://maps.googleapis.com/maps/api/streetview"
VIEWS = {"front": 0, "right": 90, "rear": 180, "left": 270}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="images")
    ap.add_argument("--size", default="640x640")
    ap.add_argument("--fov", type=int, default=90)
    args = ap.parse_args()
    key = os.environ.get("GOOGLE_MAPS_API_KEY")
    if not key:
        sys.exit("Set GOOGLE_MAPS_API_KEY to a key with the Street View Static API enabled.")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(Path(__file__).with_name("google_panos.csv"), newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            for view, offset in VIEWS.items():
                target = out / f"{row['pano_id']}_{view}.jpg"
                if target.exists():
                    continue
                q = {"size": args.size, "fov": args.fov, "heading": (float(row["heading_deg"]) + offset) % 360, "key": key}
                q.update({"pano": row["source_pano_id"]} if row["source_pano_id"] else {"location": f"{row['lat']},{row['lon']}"})
                with urllib.request.urlopen(API + "?" + urllib.parse.urlencode(q), timeout=60) as r:
                    target.write_bytes(r.read())
                time.sleep(0.02)


if __name__ == "__main__":
    main()
'''


def write_panoramas(out: Path, panos_dir: Path, panos, used: set[str], *, copy_images: bool) -> dict:
    """Write panos/index.parquet; copy images whose provider allows it; a fetch script for Google."""
    import pyarrow as pa

    sub = panos[panos["pano_id"].isin(used)].sort_values("pano_id").reset_index(drop=True)
    allowed = sub["provider"].map(lambda p: REDISTRIBUTABLE.get(str(p), False)).to_numpy(dtype=bool)
    view_cols = [c for c in ("view_left", "view_front", "view_right", "view_rear") if c in sub.columns]
    included = np.zeros(len(sub), dtype=bool)
    missing = 0
    rel_paths: dict[str, list] = {c: [None] * len(sub) for c in ["path", *view_cols]}
    for i, row in enumerate(sub.itertuples(index=False)):
        if not (allowed[i] and copy_images):
            continue
        ok = True
        for c in ["path", *view_cols]:
            src = getattr(row, c)
            if not isinstance(src, str) or not src:
                continue
            s = panos_dir / src
            if not s.exists():
                ok = False
                missing += 1
                continue
            rel = f"panos/{src}"
            d = out / rel
            d.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(s, d)
            rel_paths[c][i] = rel
        included[i] = ok
    table = sub.drop(columns=[c for c in ["path", *view_cols, "sha256"] if c in sub.columns]).copy()
    for c, vals in rel_paths.items():
        table[c] = vals
    table["included"] = included
    (out / "panos").mkdir(parents=True, exist_ok=True)
    _write_parquet_table(out / "panos" / "index.parquet", pa.Table.from_pandas(table, preserve_index=False))
    providers = sorted(set(sub["provider"].astype(str)))
    if "mapillary" in providers:
        m = sub[sub["provider"] == "mapillary"]
        lines = ["# Attribution", "", "Mapillary imagery, licensed CC-BY-SA 4.0 (" + CC_BY_SA + ").", "",
                 "| pano_id | source image | attribution | captured |", "|---|---|---|---|"]
        lines += [f"| {r.pano_id} | {r.source_pano_id} | {r.attribution} | {r.capture_date or ''} |" for r in m.itertuples()]
        (out / "panos" / "ATTRIBUTION.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    if "google" in providers:
        gdf = sub[sub["provider"] == "google"]
        cols = ["pano_id", "source_pano_id", "lat", "lon", "pano_lat", "pano_lon", "heading_deg", "capture_date"]
        gdf[[c for c in cols if c in gdf.columns]].to_csv(out / "panos" / "google_panos.csv", index=False, lineterminator="\n")
        (out / "panos" / "fetch_google_panos.py").write_text(_FETCH_GOOGLE, encoding="utf-8")
    return {"panoramas": len(sub), "included": int(included.sum()), "missing_files": missing, "providers": providers,
            "by_provider": dict(sorted(Counter(sub["provider"].astype(str)).items()))}


# --------------------------------------------------------------------------- parquet view, croissant


PARQUET_COLUMNS = [
    ("id", "string"), ("route_id", "string"), ("split", "string"), ("text", "string"),
    ("landmarks", "list<string>"), ("directions", "list<string>"), ("nodes", "list<int64>"),
    ("pano_ids", "list<string>"), ("lat", "list<double>"), ("lon", "list<double>"),
    ("headings_deg", "list<double>"), ("start_heading", "double"), ("end_heading", "double"),
    ("actions", "list<int64>"), ("tokens", "list<string>"), ("token_classes", "list<int64>"),
    ("provenance", "string"), ("worker_id", "string"), ("length_m", "double"),
]


def parquet_table(records: list[dict]):
    """Return the flat Parquet view of route records (one row per record)."""
    import pyarrow as pa

    cols = {
        "id": [r["id"] for r in records],
        "route_id": [r["route_id"] for r in records],
        "split": [r["split"] for r in records],
        "text": [r["instruction"]["text"] for r in records],
        "landmarks": [[s["landmark"] for s in r["segments"]] for r in records],
        "directions": [[s["direction"] for s in r["segments"]] for r in records],
        "nodes": [r["nodes"] for r in records],
        "pano_ids": [r["pano_ids"] for r in records],
        "lat": [[c[0] for c in r["coordinates"]] for r in records],
        "lon": [[c[1] for c in r["coordinates"]] for r in records],
        "headings_deg": [r["headings_deg"] for r in records],
        "start_heading": [r["start_heading"] for r in records],
        "end_heading": [r["end_heading"] for r in records],
        "actions": [r["actions"] for r in records],
        "tokens": [r["instruction"]["tokens"] for r in records],
        "token_classes": [r["instruction"]["token_classes"] for r in records],
        "provenance": [r["provenance"] for r in records],
        "worker_id": [r["worker_id"] for r in records],
        "length_m": [r["length_m"] for r in records],
    }
    types = {"string": pa.string(), "double": pa.float64(), "list<string>": pa.list_(pa.string()),
             "list<int64>": pa.list_(pa.int64()), "list<double>": pa.list_(pa.float64())}
    schema = pa.schema([(name, types[t]) for name, t in PARQUET_COLUMNS])
    return pa.table(cols, schema=schema)


def _semver(version: str) -> str:
    """Croissant wants MAJOR.MINOR.PATCH: 'v1' -> '1.0.0', 'v2.1' -> '2.1.0'; other names -> '0.0.0'."""
    m = re.fullmatch(r"v?(\d+)(?:\.(\d+))?(?:\.(\d+))?", version)
    return ".".join(g or "0" for g in m.groups()) if m else "0.0.0"


def release_licenses(providers) -> list[str]:
    """The release's licences (URLs): ODbL for everything derived from OSM, plus CC-BY-SA 4.0 with Mapillary imagery."""
    return [ODBL] + ([CC_BY_SA] if "mapillary" in set(providers) else [])


def croissant_metadata(out: Path, *, region: str, version: str, description: str, url: str | None = None,
                       licenses: list[str] | None = None) -> dict:
    """Build croissant.json (Croissant 1.1, JSON-LD) describing every data file of the release in ``out``.

    One FileObject and one RecordSet per file (pipeline/_croissant.py); ``url`` is
    the dataset's web page (``--url`` / ``[release] url``), left out when not given.
    """
    from . import _croissant

    return _croissant.croissant_metadata(
        out, name=f"talk2nav-{region}", description=description, version=_semver(version),
        licenses=licenses or [ODBL], url=url, cite_as=(
            "Vasudevan, Dai, Van Gool. Talk2Nav: Long-Range Vision-and-Language Navigation with Dual "
            "Attention and Spatial Memory. IJCV 2021."), date_published="2026-01-01")


def validate_croissant(path: Path) -> None:
    """Load croissant.json back with mlcroissant and raise on any error it reports."""
    import warnings

    import mlcroissant as mlc

    with warnings.catch_warnings():
        # rdflib (under mlcroissant) warns that its ConjunctiveGraph is deprecated; not ours to fix.
        warnings.simplefilter("ignore", DeprecationWarning)
        ds = mlc.Dataset(jsonld=str(path))
    if ds.metadata.issues.errors:
        msg = f"{str(path)!r} fails Croissant validation: {sorted(ds.metadata.issues.errors)[:3]!r}."
        raise RuntimeError(msg)


# --------------------------------------------------------------------------- datasheet


def datasheet(*, region: str, version: str, stats: dict, records: list[dict], manifest: dict, cfg: ExportConfig,
              panos: dict, key_source: str, follows_summary: dict | None = None) -> str:
    """Write a datasheet in the style of Gebru et al. (2021), from what the export knows."""
    n = len(records)
    sim = sum(1 for r in records if r["provenance"] == "simulated")
    times = [r["timings"]["time_s"] for r in records if isinstance(r["timings"].get("time_s"), (int, float))]
    med = float(np.median(times)) if times else None
    workers = len({r["worker_id"] for r in records})
    platforms = Counter(str(r.get("platform")) for r in records)
    flags = Counter(f["flag"] for r in records for f in r["descriptions"]["flags"])
    corrected = sum(1 for r in records if r["descriptions"]["corrections"])
    correctors = Counter(r["descriptions"]["corrector"] for r in records)
    v = stats["values"]
    if cfg.pay_usd_per_description >= 0 and med:
        pay = (f"US${cfg.pay_usd_per_description:.2f} per route description; at the median time of {med / 60:.1f} min "
               f"that is US${cfg.pay_usd_per_description / med * 3600:.2f} per hour.")
    else:
        pay = ("Not recorded in this export's config (`[export] pay_usd_per_description`). The paper paid US$0.50 "
               "per route description of about 3 minutes (US$10 per hour) and US$0.01 per 5-second ranking task.")
    left = manifest["left_out"]
    left_lines = "\n".join(f"  - {k}: {c:,}" for k, c in sorted(left.items())) or "  - none"
    prov = ", ".join(f"{p} ({c:,})" for p, c in panos["by_provider"].items()) or "none"
    if follows_summary:
        sim_rows = any(r.get("source") == "simulated" for r in follows_summary.get("rows", []))
        follows = ("Other workers followed the instructions in the street view with the paper's nine actions and were "
                   "scored with the evaluation metrics (`python -m pipeline evaluate`); descriptions most followers "
                   "fail were flagged for review.\n\n" + follow_rows_markdown(follows_summary)
                   + ("\n\n**Rows with `simulated` followers come from the toolkit's stand-in follower, which knows "
                      "the true route and errs on purpose; they say nothing about the instructions' quality.**"
                      if sim_rows else ""))
    else:
        follows = "No follow task was run for this release (no `crowd/follows_summary.json`)."
    return f"""# Datasheet: Talk2Nav-style release `{region}` {version}

Following *Datasheets for Datasets* (Gebru et al., 2021).

## Motivation
- **Purpose.** Long-range outdoor vision-and-language navigation (VLN): an agent follows a natural-language
  instruction through a city street graph with street-level imagery, as in Talk2Nav (Vasudevan et al., IJCV 2021).
  Each route is split at 4 landmarks into sub-routes with their own landmark and directional descriptions, so the
  data offers sub-unit correspondence and difficulty levels (1 to 4 landmarks).
- **Creators.** Built with the talk2nav-toolkit from OpenStreetMap data, routes, panoramas and crowd (or simulated)
  descriptions of region `{region}`.

## Composition
- {v['routes']:,} routes, {n:,} navigational descriptions ({v['descriptions_per_path']} per route),
  {v['panoramic_views']:,} panoramic views ({v['views_per_path']} per path), vocabulary {v['vocabulary']:,} words.
- Each record: node ids, panorama ids, coordinates, start and end headings, 4 landmarks, the segments
  T(X) = ((L1, D1), ..., (L4, D4)), the full instruction (route order D1 L1 ... D4 L4) with character spans and
  token classes, raw and corrected descriptions with every correction, curation flags, a pseudonymised worker id,
  timings, provenance, ground-truth actions (8 directions + stop) and memory images.
- **Share of simulated records: {sim:,} of {n:,} ({(100 * sim / n if n else 0):.1f} %).** Simulated descriptions
  come from the toolkit's describer, not from people; each is marked `provenance = "simulated"`.
- Splits: `{cfg.split}` ({manifest['split']['counts']}); difficulty levels in `levels/` (L1: 4 per route,
  L2: 3, L3: 2; "All" = L1 + L2 + L3 + the full routes).
- Panoramas by provider: {prov}; {panos['included']:,} of {panos['panoramas']:,} included as images.
- Left out of this release:
{left_lines}
- Curation flags on released records (flagged, not removed): {dict(sorted(flags.items())) or 'none'}.
- **Personal data.** Worker ids are replaced by keyed HMAC-SHA256 pseudonyms (key from {key_source}; the key is not
  released). Free text may still contain what a worker typed; no other personal data is collected.

## Collection process
- Routes are sampled on the OSM street graph (K-means source/destination clusters, A* paths); landmarks are chosen
  by the submodular objective of the paper with a learned landmark ranker.
- Descriptions: workers on {dict(sorted(platforms.items()))} wrote 4 landmark and 4 directional descriptions per
  route, with the route, the landmarks and the street-level views in front of them. {workers:,} distinct
  (pseudonymised) workers.
- **Time.** Median time per route description: {f'{med:.0f} s ({med / 60:.1f} min)' if med else 'not recorded'}.
- **Pay.** {pay}
- **Review.** {'Only approved annotations are released.' if not manifest['allow_unreviewed'] else
  '**This release includes UNREVIEWED (pending) annotations (--allow-unreviewed, demo use).** Rejected ones are left out.'}

## Validation: following the instructions
{follows}

## Preprocessing and cleaning
- Non-printable characters removed (control, zero-width, U+FFFD), whitespace and Unicode (NFC) normalised.
- Spelling corrected by {dict(sorted(correctors.items()))} ({corrected:,} descriptions changed), protecting the
  region's OSM street, POI, brand and building names. Raw text is kept beside the corrected text.
- Flags: descriptions naming a street (against the guideline), empty or very short, non-English, and duplicates
  across workers.

## Uses
- Intended: training and evaluating VLN agents (full routes and difficulty levels), instruction segmentation
  (token classes), landmark-grounding and spatial-memory research.
- Not intended: identifying or profiling crowd workers; navigation of real vehicles or people without safeguards.
- Limitations: a single city region; the instruction is assembled formulaically (paper section 3.2.2), which costs
  fluency; simulated records do not reflect human language.

## Distribution and licences
- Everything derived from OpenStreetMap (graph, POIs, routes, rendered panoramas, memory images) is licensed under
  the **Open Database License (ODbL) 1.0** ({ODBL}); attribution: "© OpenStreetMap contributors".
- Panorama images are included only where the provider's terms allow: the OSM renderer (ODbL) and Mapillary
  (CC-BY-SA 4.0, with attribution in `panos/ATTRIBUTION.md`). Google Street View imagery is never redistributed:
  its ids, coordinates and capture dates ship in `panos/google_panos.csv` with `panos/fetch_google_panos.py`.
  This release: {prov}.
- Descriptions: released under the same ODbL terms as the database they belong to.

## Maintenance
- Versioned as `{version}`; files are listed with SHA-256 in `checksums.sha256`; `manifest.json` records inputs and
  settings.
"""


# --------------------------------------------------------------------------- the export


def export_release(*args, **kwargs) -> dict:
    """Export the release of ``region_dir`` into ``out_dir``; return a summary (see :func:`_export_release`)."""
    import gc

    # The export holds ~10^7 small objects (records, sub-routes) that live to the
    # end; the cyclic collector re-scanning them costs more than the export itself.
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        return _export_release(*args, **kwargs)
    finally:
        if was_enabled:
            gc.enable()


def _export_release(
    region_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    region: str,
    version: str = "v1",
    allow_unreviewed: bool = False,
    config: ExportConfig | None = None,
    copy_images: bool | None = None,
    progress: bool = True,
    url: str | None = None,
) -> dict:
    """Export the release of ``region_dir`` into ``out_dir``; return a summary.

    ``url`` is where the release is published (Croissant's ``url``, the dataset card's link).
    """
    import datetime

    from tqdm import tqdm

    import time

    from core import io as _io
    from . import _release_schema, _stats, splits
    from core.errors import EmptyRegionError, Talk2NavError

    clock = [time.perf_counter(), time.process_time()]
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}

    def lap(name: str) -> None:
        now, now_cpu = time.perf_counter(), time.process_time()
        timings[name] = round(now - clock[0], 3)
        cpu[name] = round(now_cpu - clock[1], 3)
        clock[:] = [now, now_cpu]

    cfg = config or ExportConfig()
    copy_images = cfg.copy_images if copy_images is None else copy_images
    if url:
        from .config import check_url

        check_url(url, where="url")
    region_dir, out_dir = Path(region_dir), Path(out_dir)
    inputs = read_inputs(region_dir)
    lap("read")
    chosen, left_out = select_descriptions(inputs, allow_unreviewed=allow_unreviewed)
    if not chosen:
        why = ", ".join(f"{k}: {v:,}" for k, v in sorted(left_out.items())) or "no descriptions"
        msg = f"Nothing to release from {str(region_dir)!r}: all {len(inputs.descriptions):,} descriptions were left out ({why})."
        raise EmptyRegionError(msg)

    # Splits are by route, so all descriptions of a route share one split.
    route_ids = sorted({d["route_id"] for d in chosen})
    coords = inputs.nodes.sort_values("node_id")[["lat", "lon"]].to_numpy(dtype=float)
    if cfg.split == "random":
        assign = splits.split_routes(route_ids, seed=cfg.seed, fractions=cfg.fractions)
        split_info = {"mode": "random", "seed": cfg.seed, "fractions": list(cfg.fractions)}
    elif cfg.split == "unseen":
        from core.geo import LocalProjection

        proj = LocalProjection(float(coords[:, 0].mean()), float(coords[:, 1].mean()))
        xy = np.column_stack(proj.to_xy(coords[:, 0], coords[:, 1]))
        us = splits.unseen_split([inputs.routes[r] for r in route_ids], xy, seed=cfg.seed, by=cfg.unseen_by,
                                 k=cfg.unseen_k, cell_m=cfg.unseen_cell_m, fractions=cfg.fractions)
        assign = us.assign
        for rid in us.excluded:
            n_desc = sum(1 for d in chosen if d["route_id"] == rid)
            left_out["unseen split: route shares nodes with a held-out area's route"] += n_desc
        chosen = [d for d in chosen if d["route_id"] in assign]
        split_info = {"mode": "unseen", "by": us.by, "areas": us.n_areas, "held_out": us.held_out, "seed": cfg.seed,
                      "excluded_routes": len(us.excluded), "notes": us.notes}
    else:
        from core.errors import ConfigError

        msg = f"[export] split must be 'random' or 'unseen', got {cfg.split!r}."
        raise ConfigError(msg)

    key, key_source = pseudonym_key(region_dir)
    pano_provider = dict(zip(inputs.panos["pano_id"].astype(str).tolist(), inputs.panos["provider"].astype(str).tolist()))
    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        records = []
        for d in tqdm(chosen, desc="records", unit="route", disable=not progress or os.environ.get("TQDM_DISABLE") == "1"):
            rid = d["route_id"]
            seq = inputs.sequences[rid]
            provs = sorted({pano_provider.get(p, "unknown") for p in seq["pano_ids"] if p})
            records.append(build_record(d, route=inputs.routes[rid], seq=seq, lm=inputs.landmarks[rid], coords=coords,
                                        split=assign[rid], region=region, key=key, providers=provs,
                                        images_included=bool(copy_images) and all(REDISTRIBUTABLE.get(p, False) for p in provs)))
        lap("records")
        digests: dict[str, str] = {}
        n_memory = write_memory_images(records, tmp, steps=cfg.memory_steps, digests=digests)
        lap("memory")
        subroutes = [s for r in records for s in splits.difficulty_subroutes(r)]
        lap("subroutes")

        # Validate everything before writing; collect every problem, report once.
        val = _release_schema.validators()
        problems = []
        for kind, recs in (("route", records), ("subroute", subroutes)):
            check = val[kind]
            for r in recs:
                problems.extend(f"{kind} {r['id']!r}: {m}" for m in check(r))
        # Touchdown panoids are per graph node (graph/nodes.txt), so routes use the same ids as links.txt;
        # start/end headings are the integer headings of the first/last link (pipeline/_touchdown.py).
        from . import _touchdown

        tdg = _touchdown.for_inputs(inputs)
        td = {s: [] for s in SPLITS}
        for r in records:
            t = tdg.record(r)
            problems.extend(f"touchdown {r['id']!r}: {m}" for m in val["touchdown"](t))
            td[r["split"]].append(t)
        if problems:
            more = f" (and {len(problems) - 5:,} more)" if len(problems) > 5 else ""
            msg = "Release records fail schema.json: " + "; ".join(problems[:5]) + more + "."
            raise Talk2NavError(msg)

        lap("validate")
        _io.write_json(tmp / "schema.json", _release_schema.release_schema())
        counts = {}
        for s in SPLITS:
            recs = [r for r in records if r["split"] == s]
            counts[s] = len(recs)
            _put(tmp / "routes" / f"{s}.jsonl", _jsonl_bytes(recs))
            _put(tmp / "touchdown" / f"{TOUCHDOWN_SPLITS[s]}.jsonl", _jsonl_bytes(td[s]))
            # Touchdown's and ORAR's own name for the same JSON lines (their data/{train,dev,test}.json).
            _put(tmp / "touchdown" / f"{TOUCHDOWN_SPLITS[s]}.json", _jsonl_bytes(td[s]))
            _write_parquet_table(tmp / "parquet" / f"{s}.parquet", parquet_table(recs))
            for k in (1, 2, 3):
                _put(tmp / "levels" / str(k) / f"{s}.jsonl",
                     _jsonl_bytes([x for x in subroutes if x["split"] == s and x["level"] == k]))
        level_counts = {str(k): sum(1 for x in subroutes if x["level"] == k) for k in (1, 2, 3)}
        level_counts["4"] = len(records)
        _io.write_json(tmp / "levels" / "all.json", {
            "description": "The mixed 'All' difficulty set (paper section 5) is the union of these files per split.",
            "splits": {s: ["levels/1/" + f"{s}.jsonl", "levels/2/" + f"{s}.jsonl", "levels/3/" + f"{s}.jsonl",
                           f"routes/{s}.jsonl"] for s in SPLITS},
            "counts": level_counts})
        from . import _hfcard  # Parquet copies of levels/ and touchdown/ for the dataset card's configs

        _hfcard.write_parquet_views(tmp, subroutes, {TOUCHDOWN_SPLITS[s]: td[s] for s in SPLITS})

        lap("write_records")
        graph = write_graph(tmp, inputs)
        from . import _graphml  # the same graph for osmnx.load_graphml / networkx.read_graphml

        _graphml.write_graphml(tmp / "graph" / "graph.graphml", inputs.nodes, inputs.edges, name=region, atomic=False)
        graph["touchdown"] = tdg.stats()
        if tdg.not_walkable:
            log.warning("%s of %s Touchdown records enter a node with fewer than 2 links, which Touchdown's and "
                        "ORAR's navigators refuse (e.g. %s); a pedestrian graph ([network] ignore_oneway = true) "
                        "avoids that.", f"{len(tdg.not_walkable):,}", f"{len(records):,}",
                        next(iter(sorted(tdg.not_walkable.items()))))
        lap("graph")
        used = {p for r in records for p in r["pano_ids"] if p}
        panos = write_panoramas(tmp, region_dir / "panos", inputs.panos, used, copy_images=bool(copy_images))
        if panos["missing_files"]:
            log.warning("%s panorama files named in panos/index.parquet do not exist; those panoramas are not included.",
                        f"{panos['missing_files']:,}")
        write_map_gpkg(tmp, records, subroutes)

        lap("panoramas")
        stats = _stats.release_stats(records)
        _stats.write_histograms(stats["lengths"], tmp / "figures")
        notes = [
            "Word counts exclude punctuation; the vocabulary is lower-cased words of the corrected instructions.",
            "A navigational description is the instruction assembled from 4 directional and 4 landmark descriptions.",
            f"Simulated records: {sum(r['provenance'] == 'simulated' for r in records):,} of {len(records):,}.",
        ]
        human = None
        if inputs.follows is not None:
            human = {"rows": inputs.follows["rows"], "walks": inputs.follows.get("walks"),
                     "paper_human_row": inputs.follows.get("paper_human_row"),
                     "note": "The follow task's walks (crowd/follows_summary.json); rows with source = simulated "
                             "are the toolkit's stand-in follower, not people."}
        _io.write_json(tmp / "stats.json", {"table1": stats["table1"], "values": stats["values"],
                                            "levels": level_counts, "splits": counts, "notes": notes,
                                            "human_follow": human})
        _io.write_text(tmp / "STATS.md", _stats.stats_markdown(stats, title=f"Statistics of `{region}` {version}", notes=notes))

        manifest = {
            "created_at": datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat(),
            "region": region, "version": version, "allow_unreviewed": bool(allow_unreviewed),
            "records": len(records), "left_out": dict(sorted(left_out.items())), "split": {**split_info, "counts": counts},
            "levels": level_counts, "memory_images": n_memory, "panoramas": {k: v for k, v in panos.items()},
            "graph": {k: v for k, v in graph.items() if k != "panoid"},
            "inputs": inputs.hashes,
            "pseudonym_key": key_source,
        }
        lap("stats")
        _io.write_text(tmp / "DATASHEET.md", datasheet(region=region, version=version, stats=stats, records=records,
                                                       manifest=manifest, cfg=cfg, panos=panos, key_source=key_source,
                                                       follows_summary=inputs.follows))
        desc = (f"Talk2Nav-style long-range outdoor vision-and-language navigation routes in {region}: "
                f"{len(records):,} descriptions of 4-landmark routes with landmark and directional sub-descriptions.")
        licenses = release_licenses(panos["providers"])
        _io.write_json(tmp / "croissant.json", croissant_metadata(tmp, region=region, version=version, description=desc,
                                                                  url=url, licenses=licenses))
        validate_croissant(tmp / "croissant.json")
        from . import _hfcard  # README.md: the Hugging Face card (datasets.load_dataset(release_dir)), the datasheet as body

        _io.write_text(tmp / "README.md", _hfcard.dataset_card(
            tmp, pretty_name=f"Talk2Nav-style navigation routes: {region} {version}", licenses=licenses,
            datasheet=(tmp / "DATASHEET.md").read_text(encoding="utf-8"), url=url))
        lap("croissant")

        log.debug("Export phases (s): %s", timings)
        _io.write_json(tmp / "manifest.json", manifest)  # before the checksums, which list it too
        files = sorted(p for p in tmp.rglob("*") if p.is_file() and p.relative_to(tmp).as_posix() != "checksums.sha256")
        rels = [p.relative_to(tmp).as_posix() for p in files]
        _io.write_text(tmp / "checksums.sha256",
                       "".join(f"{digests.get(r) or _sha256(tmp / r)}  {r}\n" for r in rels))
        lap("checksums")
        _io.publish_tree(tmp)  # 0644 files, 0755 folders (the temporary folder included), whatever the umask

        if out_dir.exists():
            old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"records": len(records), "routes": len({r['route_id'] for r in records}), "left_out": dict(left_out),
            "splits": counts, "levels": level_counts, "memory_images": n_memory, "panoramas": panos, "out": str(out_dir),
            "timings_s": timings, "cpu_s": cpu}


# --------------------------------------------------------------------------- stage


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--region", required=True, help="region config name (data/regions/<name>.toml) or path")
    parser.add_argument("--version", default=None, help="release version (default: [export] version, else v1)")
    parser.add_argument("--allow-unreviewed", action="store_true",
                        help="also release pending (unreviewed) annotations; recorded in the manifest and datasheet")
    parser.add_argument("--out", type=Path, default=None, help="release folder (default data/<region>/release/<version>)")
    parser.add_argument("--split", choices=["random", "unseen"], default=None,
                        help="random 70/10/20 by route, or unseen: whole areas held out (default: [export] split)")
    parser.add_argument("--memory-steps", action="store_true", help="also write one memory image per step")
    parser.add_argument("--no-images", action="store_true", help="do not copy panorama images")
    parser.add_argument("--url", default=None,
                        help="the release's web page, an absolute http(s) URL, for croissant.json and the dataset card "
                             "(default: [release] url)")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from .config import check_url, dataclass_from_section, load_region, release_config

    region = load_region(args.region)
    url = check_url(args.url, where="--url") if args.url is not None else (release_config(region).url or None)
    cfg = dataclass_from_section(ExportConfig, region.section("export"), where=f"{region._where()} [export]")
    overrides = {}
    if args.split:
        overrides["split"] = args.split
    if args.memory_steps:
        overrides["memory_steps"] = True
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    version = args.version or cfg.version
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", version):
        from core.errors import ConfigError

        msg = f"--version must be letters, digits, '.', '_' or '-', got {version!r}."
        raise ConfigError(msg)
    out = args.out or region.out_dir / "release" / version
    res = export_release(region.out_dir, out, region=region.name, version=version,
                         allow_unreviewed=args.allow_unreviewed, config=cfg,
                         copy_images=False if args.no_images else None, url=url)
    left = sum(res["left_out"].values())
    why = "; ".join(f"{k}: {v:,}" for k, v in sorted(res["left_out"].items()))
    log.info(
        "Released %s descriptions of %s routes (train %s, val %s, test %s; %s sub-routes; %s memory images; "
        "%s of %s panoramas included) -> %s; left out %s%s",
        f"{res['records']:,}", f"{res['routes']:,}", f"{res['splits']['train']:,}", f"{res['splits']['val']:,}",
        f"{res['splits']['test']:,}", f"{sum(v for k, v in res['levels'].items() if k != '4'):,}",
        f"{res['memory_images']:,}", f"{res['panoramas']['included']:,}", f"{res['panoramas']['panoramas']:,}", out,
        f"{left:,}", f" ({why})" if why else "",
    )
    return 0
