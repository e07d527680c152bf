"""The release as files people open: permissions, GeoParquet 1.1 in EPSG:4326, map.gpkg for QGIS."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import stat
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from core import io as _io
from core.errors import InputFileError, Talk2NavError
from pipeline import _gis, export

GEO_LAYERS = ("nodes", "edges", "pois", "buildings", "trees")
MAP_LAYERS = {"routes": "LineString", "landmarks": "Point", "panoramas": "Point", "pois": "Point", "nodes": "Point",
              "edges": "LineString"}


@pytest.fixture(scope="module")
def region(synthetic_region):
    """The session's synthetic region (tests/conftest.py); tests copy it before changing it."""
    return synthetic_region


def _export(region: Path, out: Path, umask: int) -> Path:
    old = os.umask(umask)
    try:
        export.export_release(region, out, region="synth", version="v1", progress=False)
    finally:
        os.umask(old)
    return out


@pytest.fixture(scope="module")
def release(synthetic_release):
    """The session's synthetic release (exported under the usual umask, 0o022)."""
    return synthetic_release


def _records(out: Path, pattern: str) -> list[dict]:
    return [r for p in sorted(out.glob(pattern)) for r in _io.read_jsonl(p)]


# --------------------------------------------------------------------------- permissions


@pytest.mark.parametrize("umask", [0o077, 0o022], ids=["umask077", "umask022"])
def test_release_files_are_0644_and_folders_0755_whatever_the_umask(region, tmp_path, monkeypatch, umask):
    monkeypatch.delenv("TALK2NAV_PSEUDONYM_KEY", raising=False)
    key = region / "secrets" / "pseudonym.key"
    key.unlink(missing_ok=True)  # made again under this umask
    out = _export(region, tmp_path / "v1", umask)
    _export(region, out, umask)  # and over an existing release
    wrong = [(p.relative_to(tmp_path).as_posix(), oct(stat.S_IMODE(p.stat().st_mode)))
             for p in [out, *out.rglob("*")]
             if stat.S_IMODE(p.stat().st_mode) != (0o755 if p.is_dir() else 0o644)]
    assert wrong == []
    assert sum(1 for p in out.rglob("*") if p.is_file()) > 50  # the walk saw the whole tree
    # The pseudonym key stays private and out of the release.
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    secret = key.read_text().strip()
    assert not any(p.name == "pseudonym.key" for p in out.rglob("*"))
    assert secret not in (out / "manifest.json").read_text() and secret not in (out / "DATASHEET.md").read_text()


@pytest.mark.parametrize(("umask", "expect"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)],
                         ids=["umask022", "umask077", "umask002"])
def test_atomic_writes_get_the_mode_open_would_give(tmp_path, umask, expect):
    old = os.umask(umask)
    try:
        assert _io.current_umask() == umask
        _io.write_text(tmp_path / "a.txt", "x")
        _io.write_parquet(tmp_path / "b.parquet", pd.DataFrame({"a": [1]}))
        _io.write_text(tmp_path / "secret", "k", mode=0o600)
        with open(tmp_path / "plain.txt", "w") as fh:
            fh.write("x")
    finally:
        os.umask(old)
    mode = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert mode == {"a.txt": expect, "b.parquet": expect, "plain.txt": expect, "secret": 0o600}


# --------------------------------------------------------------------------- GeoParquet


def test_graph_layers_are_geoparquet_1_1_in_wgs84(release):
    import geopandas as gpd
    import pyarrow.parquet as pq

    for name in GEO_LAYERS:
        path = release / "graph" / f"{name}.parquet"
        geo = json.loads(pq.read_schema(path).metadata[b"geo"])
        assert geo["version"] == "1.1.0" and geo["primary_column"] == "geometry", name
        gdf = gpd.read_parquet(path)
        assert gdf.crs is not None and gdf.crs.to_epsg() == 4326, name
        assert len(gdf) > 0 and gdf.geometry.notna().all() and gdf.geometry.is_valid.all(), name
    nodes = gpd.read_parquet(release / "graph" / "nodes.parquet")
    np.testing.assert_allclose(nodes.geometry.x, nodes["lon"])
    np.testing.assert_allclose(nodes.geometry.y, nodes["lat"])
    edges = gpd.read_parquet(release / "graph" / "edges.parquet")
    ll = nodes.set_index("node_id")[["lon", "lat"]]
    ends = np.array([np.asarray(g.coords) for g in edges.geometry])  # (E, 2, 2)
    np.testing.assert_allclose(ends[:, 0], ll.loc[edges["u"]].to_numpy())
    np.testing.assert_allclose(ends[:, 1], ll.loc[edges["v"]].to_numpy())
    pois = gpd.read_parquet(release / "graph" / "pois.parquet")
    np.testing.assert_allclose(pois.geometry.x, pois["lon"])
    np.testing.assert_allclose(pois.geometry.y, pois["lat"])
    assert (gpd.read_parquet(release / "graph" / "buildings.parquet").geom_type == "Polygon").all()


def test_geoparquet_graph_still_reads_as_plain_tables(release):
    from navigation.env import Graph

    nodes = pd.read_parquet(release / "graph" / "nodes.parquet")
    assert {"node_id", "lat", "lon", "is_intersection", "out_bearings", "degree", "osm_id"} <= set(nodes.columns)
    edges = pd.read_parquet(release / "graph" / "edges.parquet")
    assert {"u", "v", "length_m", "bearing_deg", "way_id", "highway", "name"} <= set(edges.columns)
    pois = pd.read_parquet(release / "graph" / "pois.parquet")
    assert {"edge_u", "edge_v", "distance_m", "side", "lat", "lon"} <= set(pois.columns)
    g = Graph.read(release)
    assert g.n == len(nodes)


# --------------------------------------------------------------------------- map.gpkg


def test_map_gpkg_has_every_layer_in_wgs84(release):
    import pyogrio

    path = release / "map.gpkg"
    assert {str(n): str(t) for n, t in pyogrio.list_layers(path)} == MAP_LAYERS
    for layer in MAP_LAYERS:
        info = pyogrio.read_info(path, layer=layer)
        assert info["crs"] == "EPSG:4326" and info["features"] > 0, layer
    with sqlite3.connect(path) as db:  # a fixed stamp, so two exports are byte-identical
        assert {r[0] for r in db.execute("SELECT last_change FROM gpkg_contents")} == {_gis.GPKG_TIMESTAMP}
    assert not [p.name for p in release.iterdir() if p.name.startswith(".") or p.name.endswith(("-journal", "-wal"))]


def test_map_gpkg_routes_match_the_records(release):
    import geopandas as gpd

    routes = gpd.read_file(release / "map.gpkg", layer="routes").set_index("id")
    full = _records(release, "routes/*.jsonl")
    subs = _records(release, "levels/*/*.jsonl")
    assert len(routes) == len(full) + len(subs) == 100
    for r in [*full, *subs]:
        row = routes.loc[r["id"]]
        assert (row["split"], int(row["level"]), row["route_id"]) == (r["split"], r["level"], r["route_id"])
        np.testing.assert_allclose(np.asarray(row.geometry.coords), [[lon, lat] for lat, lon in r["coordinates"]])
        if r["level"] == 4:
            assert row["length_m"] == pytest.approx(r["length_m"], abs=1e-3)
    # The synthetic grid has 20 m edges: a sub-route's haversine length is 20 m per step.
    lvl = routes[routes["level"] < 4]
    np.testing.assert_allclose(lvl["length_m"], 20.0 * (lvl["n_nodes"] - 1), rtol=1e-3)


def test_map_gpkg_landmarks_and_panoramas_match_the_records(release):
    import geopandas as gpd

    lms = gpd.read_file(release / "map.gpkg", layer="landmarks").set_index("id")
    full = _records(release, "routes/*.jsonl")
    assert len(lms) == sum(len(r["landmarks"]) for r in full) == 40
    for r in full:
        for lm in r["landmarks"]:
            row = lms.loc[f"{r['id']}/{lm['index']}"]
            assert (row["record_id"], row["route_id"], int(row["position"])) == (r["id"], r["route_id"], lm["position"])
            lat, lon = r["coordinates"][lm["position"]]
            assert (lm["lon"], lm["lat"]) == pytest.approx((lon, lat))
            assert (row.geometry.x, row.geometry.y) == pytest.approx((lon, lat), abs=1e-9)
    panos = gpd.read_file(release / "map.gpkg", layer="panoramas")
    index = pd.read_parquet(release / "panos" / "index.parquet")
    assert panos["pano_id"].tolist() == index["pano_id"].tolist()
    np.testing.assert_allclose(panos["heading_deg"], index["heading_deg"])
    assert panos["provider"].tolist() == index["provider"].tolist()
    np.testing.assert_allclose(np.column_stack([panos.geometry.x, panos.geometry.y]), index[["pano_lon", "pano_lat"]])
    nodes = gpd.read_file(release / "map.gpkg", layer="nodes")
    assert json.loads(nodes["out_bearings"].iloc[0]) == pytest.approx(
        list(pd.read_parquet(release / "graph" / "nodes.parquet")["out_bearings"].iloc[0]))


# --------------------------------------------------------------------------- bad inputs


def test_graph_layers_without_geometry_or_crs_are_one_clear_error(region, tmp_path):
    import geopandas as gpd

    r = tmp_path / "r"
    shutil.copytree(region, r, ignore=shutil.ignore_patterns("release"))
    pois = gpd.read_parquet(r / "graph" / "pois.parquet")
    pd.DataFrame(pois.drop(columns="geometry")).to_parquet(r / "graph" / "pois.parquet")
    with pytest.raises(InputFileError, match=r"pois.parquet' \(POIs\) has no 'geometry' column; build the graph again"):
        export.export_release(r, r / "release" / "v1", region="r", progress=False)
    pois.to_parquet(r / "graph" / "pois.parquet")
    trees = gpd.read_parquet(r / "graph" / "trees.parquet")
    trees.set_crs(None, allow_override=True).to_parquet(r / "graph" / "trees.parquet")
    with pytest.raises(InputFileError, match=r"trees.parquet' \(trees\) has no CRS in its GeoParquet metadata; build"):
        export.export_release(r, r / "release" / "v1", region="r", progress=False)
    pd.DataFrame({"osm_id": [1], "geometry": [b"x"]}).to_parquet(r / "graph" / "trees.parquet")
    with pytest.raises(InputFileError, match=r"trees.parquet' \(trees\) is not GeoParquet with a geometry column"):
        export.export_release(r, r / "release" / "v1", region="r", progress=False)
    assert not (r / "release" / "v1").exists() and not list((r / "release").glob(".v1.tmp-*"))


def test_no_gis_engine_is_one_clear_error(monkeypatch):
    import importlib.util

    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    with pytest.raises(Talk2NavError, match=r"Writing map.gpkg needs pyogrio \(or fiona\): `pip install pyogrio`"):
        _gis.gis_engine()
