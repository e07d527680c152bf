"""The release's graph: ``graph/`` (GeoParquet layers, Touchdown's text files, GraphML) and ``map.gpkg``.

Every layer is GeoParquet 1.1 in EPSG:4326 (pipeline/_gis.py); POIs are linked
to the street edge they face; ``graph/nodes.txt`` and ``links.txt`` are
Touchdown's own format (pipeline/_touchdown.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import shapely
from scipy.spatial import cKDTree

from core.geo import LocalProjection

from . import _gis, _touchdown
from ._export_inputs import Inputs


def link_pois(pois_path: Path, nodes, edges) -> pd.DataFrame:
    """Link every POI to the street edge it faces: nearest undirected edge, distance, and side."""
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


def write_graph(out: Path, inputs: Inputs) -> dict:
    """Write graph/ as GeoParquet 1.1 (EPSG:4326, see pipeline/_gis.py) plus Touchdown-style nodes.txt and links.txt."""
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
    # Touchdown's own format (graph/nodes.txt, links.txt: no header, integer distinct headings) + *_precise.csv.
    td = _touchdown.for_inputs(inputs)
    td.write(g)
    return {"nodes": len(nodes), "edges": len(edges), "pois": n_pois, "trees": n_trees, "panoid": td.panoid}


def write_map_gpkg(out: Path, records: list[dict], subroutes: list[dict]) -> dict[str, int]:
    """Write ``map.gpkg`` (routes, landmarks, panoramas, POIs, nodes, edges; see pipeline/_gis.py) from the release.

    Reads back what the export already wrote in ``out`` (``graph/*.parquet``,
    ``panos/index.parquet``), so the map shows exactly the released data.
    """
    import geopandas as gpd

    layers = {"routes": _gis.routes_frame(records, subroutes), "landmarks": _gis.landmarks_frame(records),
              "panoramas": _gis.panoramas_frame(pd.read_parquet(out / "panos" / "index.parquet"))}
    if (out / "graph" / "pois.parquet").exists():
        layers["pois"] = gpd.read_parquet(out / "graph" / "pois.parquet")
    layers["nodes"] = gpd.read_parquet(out / "graph" / "nodes.parquet")
    layers["edges"] = gpd.read_parquet(out / "graph" / "edges.parquet")
    return _gis.write_map(out / "map.gpkg", layers)
