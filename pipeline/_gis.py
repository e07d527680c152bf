"""GIS files of the release: GeoParquet 1.1 layers in ``graph/`` and one GeoPackage ``map.gpkg``.

Everything is WGS84 longitude/latitude (EPSG:4326), the coordinates of the
JSON records.

- ``graph/nodes.parquet``, ``edges.parquet``, ``pois.parquet``,
  ``buildings.parquet``, ``trees.parquet``: GeoParquet 1.1 (WKB ``geometry``
  column plus the ``geo`` metadata with the CRS). The other columns are those
  of the graph stage, so ``pandas.read_parquet`` keeps working (``geometry``
  reads as bytes there); ``geopandas.read_parquet`` gives a GeoDataFrame.
- ``map.gpkg`` opens in QGIS as it is: ``routes`` (a LineString per full route
  record, level 4, and per difficulty sub-route, levels 1-3), ``landmarks``
  (a Point per landmark of each full route record), ``panoramas`` (a Point per
  released panorama), ``pois``, ``nodes`` and ``edges``.

A GeoPackage is an SQLite file whose ``gpkg_contents.last_change`` GDAL stamps
with the current time; it is written with GDAL's ``OGR_CURRENT_DATE`` set to
:data:`GPKG_TIMESTAMP` so that two exports of the same inputs stay
byte-identical.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import shapely
from shapely.geometry import Point

from core.errors import InputFileError, Talk2NavError
from core.geo import haversine_m
from core.io import atomic_path, default_file_mode

CRS = "EPSG:4326"
GEOPARQUET_VERSION = "1.1.0"
#: What GDAL writes as every layer's ``last_change`` (a real time would make exports differ).
GPKG_TIMESTAMP = "2000-01-01T00:00:00.000Z"
MAP_LAYERS = ("routes", "landmarks", "panoramas", "pois", "nodes", "edges")


# --------------------------------------------------------------------------- frames


def _gdf(df, geometry):
    import geopandas as gpd

    return gpd.GeoDataFrame(df.reset_index(drop=True), geometry=geometry, crs=CRS)


def nodes_frame(nodes):
    """Graph nodes as Points (lon, lat), every column kept."""
    import geopandas as gpd

    return _gdf(nodes.copy(), gpd.points_from_xy(nodes["lon"].to_numpy(float), nodes["lat"].to_numpy(float)))


def edges_frame(edges, nodes):
    """Graph edges as two-point LineStrings from node ``u`` to node ``v``, every column kept."""
    ids = nodes["node_id"].to_numpy(np.int64)
    order = np.argsort(ids, kind="stable")
    lon, lat = nodes["lon"].to_numpy(float)[order], nodes["lat"].to_numpy(float)[order]
    ends = []
    for col in ("u", "v"):
        x = edges[col].to_numpy(np.int64)
        k = np.clip(np.searchsorted(ids[order], x), 0, max(len(ids) - 1, 0))
        if len(x) and (len(ids) == 0 or not np.array_equal(ids[order][k], x)):
            msg = (f"graph/edges.parquet column {col!r} names nodes that are not in graph/nodes.parquet; "
                   "build the graph again (`python -m pipeline graph`).")
            raise InputFileError(msg)
        ends.append(k)
    a, b = ends
    coords = np.stack([np.column_stack([lon[a], lat[a]]), np.column_stack([lon[b], lat[b]])], axis=1)
    geom = shapely.linestrings(coords.reshape(-1, 2), indices=np.repeat(np.arange(len(a)), 2)) if len(a) else []
    return _gdf(edges.copy(), geom)


def latlon_points_frame(df, lat: str = "lat", lon: str = "lon"):
    """A table with latitude/longitude columns as Points, every column kept."""
    import geopandas as gpd

    return _gdf(df.copy(), gpd.points_from_xy(df[lon].to_numpy(float), df[lat].to_numpy(float)))


def read_geoparquet(path: Path, what: str):
    """Read a GeoParquet file of the graph stage in EPSG:4326; a file without geometry or CRS is one clear error."""
    import geopandas as gpd

    hint = "build the graph again (`python -m pipeline graph`), which writes GeoParquet in EPSG:4326"
    try:
        gdf = gpd.read_parquet(path)
    except (ValueError, OSError, KeyError, TypeError) as e:
        msg = f"{str(path)!r} ({what}) is not GeoParquet with a geometry column ({e}); {hint}."
        raise InputFileError(msg) from e
    if gdf.crs is None:
        msg = f"{str(path)!r} ({what}) has no CRS in its GeoParquet metadata; {hint}."
        raise InputFileError(msg)
    return gdf if gdf.crs.to_epsg() == 4326 else gdf.to_crs(CRS)


def check_geoparquet(path: Path, what: str) -> None:
    """Raise one clear error unless ``path`` has a WKB ``geometry`` column (what :func:`link_pois` reads)."""
    try:
        names = pq.read_schema(path).names
    except (OSError, ValueError) as e:
        msg = (f"{str(path)!r} ({what}) is not a readable Parquet file ({e}); "
               "build the graph again (`python -m pipeline graph`).")
        raise InputFileError(msg) from e
    if "geometry" not in names:
        msg = (f"{str(path)!r} ({what}) has no 'geometry' column; build the graph again (`python -m pipeline graph`), "
               "which writes GeoParquet in EPSG:4326.")
        raise InputFileError(msg)


def write_geoparquet(path: Path, gdf) -> None:
    """Write GeoParquet 1.1 (WKB, EPSG:4326, zstd) atomically."""
    with atomic_path(path) as tmp:
        gdf.to_parquet(tmp, index=False, compression="zstd", schema_version=GEOPARQUET_VERSION)


# --------------------------------------------------------------------------- map.gpkg layers


def routes_frame(records: list[dict], subroutes: list[dict]):
    """One LineString per full route record (level 4) and per difficulty sub-route (levels 1-3).

    ``length_m`` is the record's own for a full route, the haversine length of
    its coordinates for a sub-route. A one-node route is a degenerate line
    (its point twice), not an invalid one.
    """
    items = [*records, *subroutes]
    parts = [np.asarray(r["coordinates"], dtype=float).reshape(-1, 2) for r in items]
    parts = [c if len(c) >= 2 else np.repeat(c, 2, axis=0) for c in parts]
    sizes = np.array([len(c) for c in parts], dtype=np.int64)
    latlon = np.concatenate(parts) if parts else np.zeros((0, 2))
    seg = haversine_m(latlon[:-1, 0], latlon[:-1, 1], latlon[1:, 0], latlon[1:, 1]) if len(latlon) > 1 else np.zeros(0)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    # The length of item i sums seg[starts[i] : starts[i] + sizes[i] - 1] (no step across two items).
    csum = np.concatenate([[0.0], np.cumsum(seg)])
    lengths = csum[starts + sizes - 1] - csum[starts] if len(items) else np.zeros(0)
    geom = (shapely.linestrings(latlon[:, ::-1], indices=np.repeat(np.arange(len(items)), sizes)) if len(items) else [])
    df = pd.DataFrame({
        "id": [r["id"] for r in items],
        "route_id": [r["route_id"] for r in items],
        "parent_id": [r.get("parent_id") for r in items],
        "split": [r["split"] for r in items],
        "level": np.array([int(r["level"]) for r in items], dtype=np.int64),
        "length_m": np.round([float(r["length_m"]) if r.get("length_m") is not None else float(x)
                              for r, x in zip(items, lengths)], 3),
        "n_nodes": np.array([len(r["nodes"]) for r in items], dtype=np.int64),
        "start_heading": np.array([float(r["start_heading"]) for r in items]),
        "end_heading": np.array([float(r["end_heading"]) for r in items]),
        "provenance": [r["provenance"] for r in items],
        "text": [r["instruction"]["text"] for r in items],
    })
    return _gdf(df, geom)


def landmarks_frame(records: list[dict]):
    """One Point per landmark of each full route record, with its record, route and position."""
    rows, geom = [], []
    for r in records:
        for lm in r["landmarks"]:
            rows.append({"id": f"{r['id']}/{lm['index']}", "record_id": r["id"], "route_id": r["route_id"],
                         "split": r["split"], "index": int(lm["index"]), "position": int(lm["position"]),
                         "node_id": int(lm["node_id"]), "pano_id": lm.get("pano_id"),
                         "description": lm.get("description")})
            geom.append(Point(float(lm["lon"]), float(lm["lat"])))
    cols = ["id", "record_id", "route_id", "split", "index", "position", "node_id", "pano_id", "description"]
    return _gdf(pd.DataFrame(rows, columns=cols), geom)


def panoramas_frame(index):
    """One Point per released panorama: where it was taken (``pano_lat``/``pano_lon``), else at its node."""
    import geopandas as gpd

    df = index.copy()
    lat, lon = df["lat"].to_numpy(float), df["lon"].to_numpy(float)
    if "pano_lat" in df.columns and "pano_lon" in df.columns:
        plat = pd.to_numeric(df["pano_lat"], errors="coerce").to_numpy(float)
        plon = pd.to_numeric(df["pano_lon"], errors="coerce").to_numpy(float)
        ok = np.isfinite(plat) & np.isfinite(plon)
        lat, lon = np.where(ok, plat, lat), np.where(ok, plon, lon)
    return _gdf(df, gpd.points_from_xy(lon, lat))


def _for_gpkg(gdf):
    """GeoPackage columns are scalars: lists and dicts become JSON text."""
    out = gdf.copy()
    for c in out.columns:
        if c == out.geometry.name or out[c].dtype != object:
            continue
        vals = out[c].tolist()
        if any(isinstance(v, (list, tuple, dict, np.ndarray)) for v in vals):
            out[c] = [None if v is None else json.dumps(v.tolist() if isinstance(v, np.ndarray) else v,
                                                        sort_keys=True, ensure_ascii=False) for v in vals]
    return out


@contextlib.contextmanager
def _fixed_gdal_date(engine: str):
    """Set GDAL's ``OGR_CURRENT_DATE`` (the GeoPackage ``last_change``) for the duration, then restore it."""
    if engine == "pyogrio":
        import pyogrio  # noqa: PLC0415  (optional: whichever GDAL binding is installed, see gis_engine)

        old = pyogrio.get_gdal_config_option("OGR_CURRENT_DATE")
        pyogrio.set_gdal_config_options({"OGR_CURRENT_DATE": GPKG_TIMESTAMP})
        try:
            yield
        finally:
            pyogrio.set_gdal_config_options({"OGR_CURRENT_DATE": old})
    else:
        import fiona  # noqa: PLC0415  (optional: whichever GDAL binding is installed, see gis_engine)

        with fiona.Env(OGR_CURRENT_DATE=GPKG_TIMESTAMP):
            yield


def gis_engine() -> str:
    """``pyogrio`` when installed, else ``fiona``; neither is one clear error."""
    for name in ("pyogrio", "fiona"):
        if importlib.util.find_spec(name) is not None:
            return name
    msg = "Writing map.gpkg needs pyogrio (or fiona): `pip install pyogrio`."
    raise Talk2NavError(msg)


def write_map(path: Path, layers: dict) -> dict[str, int]:
    """Write the GeoDataFrames of ``layers`` (name -> frame) as one GeoPackage, atomically; return feature counts.

    The file is built under a temporary name beside ``path`` (GDAL creates
    it, so it must not exist yet) and renamed over ``path`` when complete.
    """
    engine = gis_engine()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.gpkg")
    side = [tmp.with_name(tmp.name + s) for s in ("-journal", "-wal", "-shm")]

    def clean():
        for p in (tmp, *side):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()

    clean()
    counts = {}
    try:
        with _fixed_gdal_date(engine):
            for name, gdf in layers.items():
                _for_gpkg(gdf).to_file(tmp, layer=name, driver="GPKG", engine=engine, index=False)
                counts[name] = len(gdf)
        for p in side:  # GDAL removes these on close; never ship one
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except BaseException:
        clean()
        raise
    return counts
