"""Benchmark: export a release of 10,000 generated routes of the paper's size.

Usage::

    .venv/bin/python bench/export.py [--routes 10000] [--seed 0] [--keep]

The input is generated (``synthesize_region``) in the formats of
docs/ARTIFACTS.md: a grid city of about the paper's 43,630 nodes, routes of
about 40 panoramas each (paper Table 1: 40.0 views per path), 3 landmarks and
4 sub-routes per route, and one simulated description per route with the
paper's mean lengths (about 8 words per landmark and 7 per direction). No
images are written, so the timing excludes image copying, as the issue asks;
memory images *are* rendered and written (they are part of the export).

``synthesize_region`` is also what the tests use to build small regions in
``tmp_path``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

LAT0, LON0 = 60.1699, 24.9384
STREET_WORDS = ["Mannerheimintie", "Aleksanterinkatu", "Esplanadi", "Bulevardi", "Fredrikinkatu", "Annankatu",
                "Lönnrotinkatu", "Kalevankatu", "Simonkatu", "Kaivokatu", "Yrjönkatu", "Uudenmaankatu"]
POI_NAMES = [("Starbucks", "Starbucks", "cafe"), ("Kiasma", None, "museum"), ("Stockmann", "Stockmann", "department_store"),
             ("Fazer Café", "Fazer", "cafe"), ("Alko", "Alko", "alcohol"), ("R-kioski", "R-kioski", "kiosk")]
COLOURS = ["red", "blue", "green", "yellow", "white", "grey", "brown", "orange", "black", "pink"]
THINGS = ["building", "church", "store", "restaurant", "bank", "tower", "hotel", "bus stop", "park", "statue",
          "fountain", "bridge", "cafe", "pharmacy", "kiosk", "school", "bakery", "bookshop", "gallery", "theatre"]
EXTRAS = ["with large windows", "with a glass front", "next to a tree", "behind a fence", "with a tall chimney",
          "with a striped awning", "with a clock", "near the corner", "with flags outside", "with a green roof"]
SIDES = ["on your left", "on your right", "in front of you", "across the street"]
MOVES = ["go straight", "walk ahead", "continue forward", "keep going", "head straight"]
TURNS = ["turn left", "turn right", "go straight", "take a slight left", "take a slight right"]
SITES = ["at the intersection", "at the next corner", "after the traffic light", "at the junction", "past the crossing"]


def _landmark_text(rng) -> str:
    extra = f" {rng.choice(EXTRAS)}" if rng.random() < 0.5 else ""
    return f"a {rng.choice(COLOURS)} {rng.choice(THINGS)}{extra} {rng.choice(SIDES)}"


def _direction_text(rng, metres: int) -> str:
    site = f" {rng.choice(SITES)}" if rng.random() < 0.3 else ""
    return f"{rng.choice(MOVES)} for {metres} meters then {rng.choice(TURNS)}{site}"


def synthesize_region(
    region_dir: str | os.PathLike,
    *,
    n_routes: int = 20,
    seed: int = 0,
    grid: tuple[int, int] = (30, 30),
    spacing_m: float = 20.0,
    route_nodes: tuple[int, int] = (30, 50),
    descriptions_per_route: int = 1,
    write_images: bool = True,
    provider: str = "render",
    review: str = "approved",
) -> dict:
    """Write a generated region (graph, routes, panos, landmarks, descriptions) under ``region_dir``.

    Returns a small summary. Deterministic for a given seed.
    """
    import geopandas as gpd
    import pandas as pd
    from shapely.geometry import Point, box

    from core import io as _io
    from core.geo import LocalProjection, bearing_deg

    root = Path(region_dir)
    rng = np.random.default_rng(seed)
    ny, nx = grid
    proj = LocalProjection(LAT0, LON0)
    rr, cc = np.divmod(np.arange(ny * nx), nx)
    lat, lon = proj.to_latlon(cc * spacing_m, rr * spacing_m)
    # Edges: 4-neighbour grid, both directions. Rows are named streets, columns unnamed.
    u, v, names = [], [], []
    for r in range(ny):
        for c in range(nx):
            a = r * nx + c
            if c + 1 < nx:
                u += [a, a + 1]
                v += [a + 1, a]
                names += [STREET_WORDS[r % len(STREET_WORDS)]] * 2
            if r + 1 < ny:
                u += [a, a + nx]
                v += [a + nx, a]
                names += [""] * 2
    u, v = np.array(u), np.array(v)
    lengths = np.full(len(u), spacing_m)
    bearings = bearing_deg(lat[u], lon[u], lat[v], lon[v])
    out_b: list[list[float]] = [[] for _ in range(ny * nx)]
    for a, b in zip(u, bearings):
        out_b[a].append(float(b))
    degree = np.bincount(u, minlength=ny * nx)
    nodes = pd.DataFrame({"node_id": np.arange(ny * nx, dtype=np.int64), "lat": lat, "lon": lon,
                          "is_intersection": degree >= 3, "out_bearings": out_b, "degree": degree,
                          "osm_id": np.arange(ny * nx, dtype=np.int64) + 1000})
    edges = pd.DataFrame({"u": u, "v": v, "length_m": lengths, "bearing_deg": bearings,
                          "way_id": (u // nx).astype(np.int64), "highway": "residential", "name": names})
    _io.write_parquet(root / "graph" / "nodes.parquet", nodes)
    _io.write_parquet(root / "graph" / "edges.parquet", edges)
    n_poi = max(6, (ny * nx) // 50)
    pr = rng.integers(0, ny, n_poi)
    pc = rng.integers(0, nx, n_poi)
    px, py = pc * spacing_m + spacing_m * 0.4, pr * spacing_m + 6.0
    plat, plon = proj.to_latlon(px, py)
    pick = [POI_NAMES[i % len(POI_NAMES)] for i in range(n_poi)]
    pois = gpd.GeoDataFrame(
        {"osm_id": np.arange(n_poi, dtype=np.int64) + 10_000, "category": "amenity",
         "kind": [p[2] for p in pick], "name": [p[0] for p in pick], "brand": [p[1] for p in pick]},
        geometry=[Point(a, b) for a, b in zip(plon, plat)], crs="EPSG:4326")
    with _io.atomic_path(root / "graph" / "pois.parquet") as tmp:
        pois.to_parquet(tmp, index=False)
    blat, blon = proj.to_latlon(np.array([5.0, 45.0]), np.array([5.0, 45.0]))
    buildings = gpd.GeoDataFrame(
        {"osm_id": [1, 2], "height_m": [20.0, 10.0], "height_source": ["height", "default"], "levels": [None, None],
         "colour": [None, "red"], "name": ["Ateneum", None], "building": ["yes", "yes"]},
        geometry=[box(blon[0], blat[0], blon[1], blat[1]), box(blon[0], blat[0], blon[1] + 1e-5, blat[1])], crs="EPSG:4326")
    with _io.atomic_path(root / "graph" / "buildings.parquet") as tmp:
        buildings.to_parquet(tmp, index=False)
    tlat, tlon = proj.to_latlon(np.array([10.0, 30.0, 50.0]), np.array([3.0, 3.0, 3.0]))  # street trees, as the graph stage writes them
    trees = gpd.GeoDataFrame({"osm_id": np.arange(3, dtype=np.int64) + 20_000},
                             geometry=[Point(a, b) for a, b in zip(tlon, tlat)], crs="EPSG:4326")
    with _io.atomic_path(root / "graph" / "trees.parquet") as tmp:
        trees.to_parquet(tmp, index=False)

    routes, seqs, lms, descs, index_rows = [], [], [], [], []
    seen_pano = set()
    for i in range(n_routes):
        n = int(rng.integers(route_nodes[0], route_nodes[1] + 1))
        steps = n - 1
        dr_n = int(rng.integers(steps // 4, 3 * steps // 4 + 1))
        dc_n = steps - dr_n
        dr_n, dc_n = min(dr_n, ny - 1), min(dc_n, nx - 1)
        steps = dr_n + dc_n
        r0 = int(rng.integers(0, ny - dr_n))
        c0 = int(rng.integers(0, nx - dc_n))
        sr = 1 if rng.random() < 0.5 else -1
        sc = 1 if rng.random() < 0.5 else -1
        if sr < 0:
            r0 += dr_n
        if sc < 0:
            c0 += dc_n
        moves = np.array([0] * dr_n + [1] * dc_n)
        rng.shuffle(moves)
        r, c = r0, c0
        path = [r * nx + c]
        for m in moves:
            if m == 0:
                r += sr
            else:
                c += sc
            path.append(r * nx + c)
        path_a = np.array(path)
        hd = list(bearing_deg(lat[path_a[:-1]], lon[path_a[:-1]], lat[path_a[1:]], lon[path_a[1:]]))
        hd.append(hd[-1])
        rid = f"synth-{seed}-{i}"
        routes.append({"route_id": rid, "nodes": [int(x) for x in path], "length_m": float(steps * spacing_m),
                       "headings_deg": [float(h) for h in hd], "source_cluster": int(r0 * 2 // ny * 2 + c0 * 2 // nx),
                       "dest_cluster": int(r * 2 // ny * 2 + c * 2 // nx), "n_intersections": int(steps), "seed": seed})
        pano_ids = []
        for k, (node, h) in enumerate(zip(path, hd)):
            pid = f"{provider}-{node}-h{int(round(h)) % 360:03d}"
            pano_ids.append(pid)
            if pid in seen_pano:
                continue
            seen_pano.add(pid)
            index_rows.append({"pano_id": pid, "source_pano_id": f"src{node}", "node_id": int(node),
                               "lat": float(lat[node]), "lon": float(lon[node]), "pano_lat": float(lat[node]),
                               "pano_lon": float(lon[node]), "heading_deg": float(h), "north_offset_deg": 0.0,
                               "capture_date": "2024-06" if provider != "render" else None,
                               "attribution": {"render": "Rendered from OpenStreetMap data (ODbL)",
                                               "mapillary": "Mapillary contributors", "google": "Google"}[provider],
                               "license": {"render": "ODbL-1.0", "mapillary": "CC-BY-SA-4.0", "google": "proprietary"}[provider],
                               "provider": provider, "path": f"images/{pid}.jpg",
                               **{f"view_{s}": f"views/{pid}_{s}.jpg" for s in ("left", "front", "right", "rear")},
                               "sha256": "0" * 64})
        seqs.append({"route_id": rid, "nodes": routes[-1]["nodes"], "pano_ids": pano_ids})
        pos = sorted(int(x) for x in np.linspace(0, steps, 5)[1:4].round())
        bounds = [0, *pos, steps]
        sub = [list(range(bounds[j], bounds[j + 1] + 1)) for j in range(4)]
        lms.append({"route_id": rid, "nodes": routes[-1]["nodes"], "pano_ids": pano_ids, "landmarks": pos,
                    "objective": 1.0, "f1": 1.0, "f2": 1.0, "f3": 1.0, "weights": [1.0, 1.0, 3.0], "min_gap_m": 60.0,
                    "f1_scale": 1.0, "sigma_m": 15.0, "candidates": [], "sub_routes": sub, "solver": "synthetic"})
        for d in range(descriptions_per_route):
            t = int(rng.integers(120, 300))
            descs.append({
                "description_id": f"d-{seed}-{i}-{d}", "assignment_id": f"a-{seed}-{i}-{d}", "route_id": rid,
                "worker_id": f"worker{int(rng.integers(0, 25)):02d}", "platform": "simulated", "source": "simulated",
                "landmarks": [_landmark_text(rng) for _ in range(4)],
                "directions": [_direction_text(rng, int(len(s) * spacing_m)) for s in sub],
                "started_at": "2026-01-01T10:00:00Z", "submitted_at": f"2026-01-01T10:{t // 60:02d}:{t % 60:02d}Z",
                "time_s": float(t), "keystrokes": int(rng.integers(200, 600)), "paste_events": 0,
                "review": review, "feedback": None})
    _io.write_jsonl(root / "routes.jsonl", routes)
    index = pd.DataFrame(index_rows)
    _io.write_parquet(root / "panos" / "index.parquet", index)
    _io.write_jsonl(root / "panos" / "sequences.jsonl", seqs)
    _io.write_jsonl(root / "panos" / "missing.jsonl", [])
    _io.write_jsonl(root / "landmarks.jsonl", lms)
    _io.write_jsonl(root / "crowd" / "descriptions.jsonl", descs)
    if write_images:
        from PIL import Image

        img = Image.new("RGB", (16, 8), (120, 130, 140))
        for row in index_rows:
            for rel in [row["path"], *(row[f"view_{s}"] for s in ("left", "front", "right", "rear"))]:
                p = root / "panos" / rel
                p.parent.mkdir(parents=True, exist_ok=True)
                img.save(p, format="JPEG", quality=80)
    return {"nodes": ny * nx, "edges": len(u), "routes": n_routes, "panos": len(index_rows), "descriptions": len(descs)}


def write_region_config(regions_dir: str | os.PathLike, name: str, extra: str = "") -> Path:
    """Write ``<regions_dir>/<name>.toml`` for a generated region."""
    p = Path(regions_dir) / f"{name}.toml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(f'[region]\nname = "{name}"\ndescription = "generated benchmark region"\n{extra}', encoding="utf-8")
    return p


def _children_cpu() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--routes", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a fresh one under bench/out/)")
    ap.add_argument("--keep", action="store_true", help="keep the generated input and the release")
    args = ap.parse_args(argv)
    os.environ.setdefault("TQDM_DISABLE", "1")
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from pipeline import curate, export
    from pipeline._spell import protected_vocabulary, SymSpellCorrector

    if args.out is None:
        import tempfile

        base = Path(__file__).resolve().parent / "out"
        base.mkdir(parents=True, exist_ok=True)
        args.out = Path(tempfile.mkdtemp(prefix="export-", dir=base))
    data = args.out / "data"
    region_dir = data / "bench"
    t0 = time.perf_counter()
    summary = synthesize_region(region_dir, n_routes=args.routes, seed=args.seed, grid=(209, 209),
                                route_nodes=(36, 44), write_images=False)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    streets, names = curate.region_names(region_dir / "graph")
    protected = protected_vocabulary(names)
    from core import io as _io

    records = _io.read_jsonl(region_dir / "crowd" / "descriptions.jsonl")
    cur = curate.curate_descriptions(records, streets=streets, protected=protected,
                                     corrector=SymSpellCorrector(protected), progress=False)
    _io.write_jsonl(region_dir / "curated" / "descriptions.jsonl", cur)
    t_cur = time.perf_counter() - t0
    t0 = time.perf_counter()
    c0 = time.process_time()
    children0 = _children_cpu()
    result = export.export_release(region_dir, region_dir / "release" / "bench", region="bench", version="bench",
                                   copy_images=False, progress=False)
    t_exp = time.perf_counter() - t0
    cpu_exp = time.process_time() - c0  # this process only; memory-image workers are extra
    out = {"machine": f"{os.cpu_count()} cores", **summary, "generate_s": round(t_gen, 2), "curate_s": round(t_cur, 2),
           "export_s": round(t_exp, 2), "export_main_process_cpu_s": round(cpu_exp, 2), "release_records": result["records"], "sub_routes": sum(
               v for k, v in result["levels"].items() if k != "4"), "memory_images": result["memory_images"],
           "export_phases_s": result.get("timings_s"), "export_phases_main_cpu_s": result.get("cpu_s"),
           "export_cpu_s_incl_workers": round(cpu_exp + _children_cpu() - children0, 2),
           "load_average": os.getloadavg()}
    print(json.dumps(out, indent=2))
    if not args.keep:
        import shutil

        shutil.rmtree(args.out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
