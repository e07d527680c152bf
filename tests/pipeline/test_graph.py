"""The densified directed city graph: structure, geometry, oneway, SCC, outputs."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from _paths import ROOT, shared_file

from core.errors import EmptyRegionError
from core.geo import bearing_deg, haversine_m
from pipeline.config import NetworkConfig
from pipeline.graph import CityGraph, graph_from_osm
from pipeline.osm import _extract_from_elements


def _grid_osm(oneway: dict[int, str] | None = None, junction: dict[int, str] | None = None) -> list[dict]:
    """A 3x3 street grid of 100 m blocks around (0.001 deg ~ 111 m): ways 1-3 run east, 4-6 north."""
    oneway = oneway or {}
    junction = junction or {}
    els = []
    d = 0.001
    for i in range(3):
        for j in range(3):
            els.append({"type": "node", "id": 100 + 10 * i + j, "lat": 50 + i * d, "lon": 8 + j * d})
    wid = 1
    for i in range(3):  # rows, west -> east
        tags = {"highway": "residential", "name": f"Row {i}"}
        if wid in oneway:
            tags["oneway"] = oneway[wid]
        if wid in junction:
            tags["junction"] = junction[wid]
        els.append({"type": "way", "id": wid, "nodes": [100 + 10 * i + j for j in range(3)], "tags": tags})
        wid += 1
    for j in range(3):  # columns, south -> north
        tags = {"highway": "residential", "name": f"Col {j}"}
        if wid in oneway:
            tags["oneway"] = oneway[wid]
        els.append({"type": "way", "id": wid, "nodes": [100 + 10 * i + j for i in range(3)], "tags": tags})
        wid += 1
    return els


def _build(els, **net):
    return graph_from_osm(_extract_from_elements(els, "grid"), NetworkConfig(**net), progress=False)


def test_grid_densified_every_spacing():
    g = _build(_grid_osm(), spacing_m=10.0)
    # 12 block edges, each ~111 m (rows) or ~71.5 m (columns at lat 50), both ways.
    assert g.edges["length_m"].max() <= 10.0 * 1.5
    assert g.edges["length_m"].min() > 5.0
    # Junctions: the 9 grid nodes; the 4 corners have degree 2, edges 3, centre 4.
    inter = g.nodes[g.nodes["is_intersection"]]
    assert len(inter) == 5
    centre = g.nodes[(g.nodes["osm_id"] == 111)].iloc[0]
    assert centre["degree"] == 4 and len(centre["out_bearings"]) == 4
    assert sorted(round(b / 90) % 4 for b in centre["out_bearings"]) == [0, 1, 2, 3]
    # Total road length ~ 6 streets: 3 x 2 x 71.5 m (east) + 3 x 2 x 111.2 m (north).
    assert g.stats["road_km"] == pytest.approx((6 * 71.47 + 6 * 111.19) / 1000, rel=0.01)


def test_edge_lengths_and_bearings_are_haversine():
    g = _build(_grid_osm())
    n, e = g.nodes, g.edges
    lat, lon = n["lat"].to_numpy(), n["lon"].to_numpy()
    u, v = e["u"].to_numpy(), e["v"].to_numpy()
    assert np.allclose(e["length_m"], haversine_m(lat[u], lon[u], lat[v], lon[v]))
    assert np.allclose(e["bearing_deg"], bearing_deg(lat[u], lon[u], lat[v], lon[v]))
    # Due east is 90 degrees, due north 0.
    east = e[(e["name"] == "Row 0") & (lon[v] > lon[u])]
    assert np.allclose(east["bearing_deg"], 90.0, atol=0.05)


@pytest.mark.parametrize("value, forward_only", [("yes", True), ("-1", False), ("no", None)])
def test_oneway_is_honoured(value, forward_only):
    g = _build(_grid_osm(oneway={1: value}))
    lon = g.nodes["lon"].to_numpy()
    row0 = g.edges[g.edges["name"] == "Row 0"]
    eastward = (lon[row0["v"].to_numpy()] > lon[row0["u"].to_numpy()])
    if forward_only is None:
        assert eastward.sum() == (~eastward).sum() > 0
    elif forward_only:
        assert eastward.all()
    else:
        assert not eastward.any()


def test_roundabout_implies_oneway_and_ignore_oneway_overrides():
    g = _build(_grid_osm(junction={2: "roundabout"}))
    lon = g.nodes["lon"].to_numpy()
    row1 = g.edges[g.edges["name"] == "Row 1"]
    assert (lon[row1["v"].to_numpy()] > lon[row1["u"].to_numpy()]).all()
    g2 = _build(_grid_osm(junction={2: "roundabout"}, oneway={1: "yes"}), ignore_oneway=True)
    row = g2.edges[g2.edges["name"] == "Row 1"]
    assert len(row) == 2 * len(row1)


def test_largest_scc_only_and_drop_reported():
    # Make the outer east street one-way north and cut it off: a dangling one-way spur.
    els = _grid_osm()
    els.append({"type": "node", "id": 999, "lat": 50.0, "lon": 8.005})
    els.append({"type": "way", "id": 77, "nodes": [102, 999], "tags": {"highway": "residential", "oneway": "yes"}})
    g = _build(els)
    assert g.stats["dropped_outside_largest_scc"]["nodes"] > 0
    assert 999 not in set(g.nodes["osm_id"])
    _assert_strongly_connected(g)


def _assert_strongly_connected(g: CityGraph):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(g.nodes)
    m = coo_matrix((np.ones(len(g.edges)), (g.edges["u"], g.edges["v"])), shape=(n, n))
    k, _ = connected_components(m, directed=True, connection="strong")
    assert k == 1
    assert g.nodes["node_id"].tolist() == list(range(n))


def test_highway_filter_names_what_exists():
    els = _grid_osm()
    with pytest.raises(EmptyRegionError, match=r"residential"):
        _build(els, highway=("motorway",))


def test_helsinki_graph_outputs(helsinki_graph_dir, helsinki_graph):
    g = helsinki_graph
    _assert_strongly_connected(g)
    nodes = pd.read_parquet(helsinki_graph_dir / "nodes.parquet")
    edges = pd.read_parquet(helsinki_graph_dir / "edges.parquet")
    assert {"node_id", "lat", "lon", "is_intersection", "out_bearings"} <= set(nodes.columns)
    assert {"u", "v", "length_m", "bearing_deg"} <= set(edges.columns)
    stats = json.loads((helsinki_graph_dir / "stats.json").read_text())
    for k in ("nodes", "edges", "road_km", "intersections", "mean_navigable_directions"):
        assert k in stats
    assert stats["nodes"] == len(nodes) and stats["edges"] == len(edges)
    # out_bearings agree with the edge table.
    first = edges[edges["u"] == 0]["bearing_deg"].round(3).tolist()
    assert sorted(nodes.loc[0, "out_bearings"]) == sorted(first)
    # Intersections are nodes with >= 3 distinct undirected neighbours.
    nb = pd.concat([edges[["u", "v"]], edges[["v", "u"]].set_axis(["u", "v"], axis=1)]).drop_duplicates()
    deg = nb.groupby("u").size().reindex(nodes["node_id"], fill_value=0).to_numpy()
    assert ((deg >= 3) == nodes["is_intersection"].to_numpy()).all()
    import geopandas as gpd

    b = gpd.read_parquet(helsinki_graph_dir / "buildings.parquet")
    p = gpd.read_parquet(helsinki_graph_dir / "pois.parquet")
    assert len(b) > 100 and (b["height_m"] > 0).all() and set(b["height_source"]) <= {"height", "levels", "default"}
    assert p["name"].notna().sum() > 100
    assert (helsinki_graph_dir / "map.png").stat().st_size > 10_000


def test_graph_is_deterministic(helsinki_pbf):
    from pipeline.config import load_region
    from pipeline.osm import load_osm

    ext = load_osm(helsinki_pbf)
    net = load_region("helsinki").network
    a = graph_from_osm(ext, net, progress=False)
    b = graph_from_osm(ext, net, progress=False)
    pd.testing.assert_frame_equal(a.nodes, b.nodes)
    pd.testing.assert_frame_equal(a.edges, b.edges)


def test_san_francisco_recorded_response(tmp_path):
    src = shared_file("san-francisco-roads.overpass.json.gz")
    out = tmp_path / "g"
    r = subprocess.run(
        [sys.executable, "-m", "pipeline", "-q", "graph", "--osm", str(src), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr
    g = CityGraph.read(out)
    assert g.stats["nodes"] > 10_000
    _assert_strongly_connected(g)
    assert "Built graph of" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_helsinki_graph_loads_with_osmnx(helsinki_graph_dir, artifacts_dir):
    """graph.graphml is what osmnx.load_graphml expects: a MultiDiGraph osmnx's stats, bearings and plots take."""
    import warnings

    import networkx as nx
    import osmnx as ox

    path = helsinki_graph_dir / "graph.graphml"
    assert path.is_file() and not list(helsinki_graph_dir.glob(".graph.graphml.*"))  # written atomically
    nodes = pd.read_parquet(helsinki_graph_dir / "nodes.parquet")
    edges = pd.read_parquet(helsinki_graph_dir / "edges.parquet")
    G = ox.load_graphml(path)
    assert isinstance(G, nx.MultiDiGraph) and G.graph["crs"] == "epsg:4326" and G.graph["simplified"] is False
    ox.convert.validate_graph(G, strict=True)
    assert len(G) == len(nodes) and G.number_of_edges() == len(edges)
    assert sorted(G.nodes) == nodes["node_id"].tolist()
    assert [G.nodes[i]["x"] for i in nodes["node_id"]] == nodes["lon"].tolist()
    assert [G.nodes[i]["y"] for i in nodes["node_id"]] == nodes["lat"].tolist()
    assert [G.nodes[i]["street_count"] for i in nodes["node_id"]] == nodes["degree"].tolist()
    got = [(u, v, k, d["length"], d["bearing"], d["osmid"]) for u, v, k, d in G.edges(keys=True, data=True)]
    assert sorted(got) == sorted(zip(edges["u"], edges["v"], [0] * len(edges), edges["length_m"], edges["bearing_deg"],
                                     edges["way_id"]))
    # The bundled region is a pedestrian graph (ignore_oneway): every street goes both ways.
    assert not any(d["oneway"] for _, _, d in G.edges(data=True))
    named = edges[edges["name"] != ""].iloc[0]
    assert G.edges[int(named["u"]), int(named["v"]), 0]["name"] == named["name"]
    # osmnx reproduces our bearings and lengths, and its statistics see the same graph.
    ours = nx.get_edge_attributes(G, "bearing")
    ox.bearing.add_edge_bearings(G)
    theirs = nx.get_edge_attributes(G, "bearing")
    assert max(abs((ours[e] - theirs[e] + 180) % 360 - 180) for e in ours) < 1e-6
    lat, lon = nodes["lat"].to_numpy(), nodes["lon"].to_numpy()
    gc = ox.distance.great_circle(lat[edges["u"]], lon[edges["u"]], lat[edges["v"]], lon[edges["v"]])
    assert np.allclose(gc, edges["length_m"], rtol=1e-6)
    stats = ox.stats.basic_stats(G)
    assert stats["n"] == len(nodes) and stats["m"] == len(edges)
    assert stats["edge_length_total"] == pytest.approx(edges["length_m"].sum())
    import matplotlib

    matplotlib.use("Agg")
    png = artifacts_dir / "osmnx_helsinki.png"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        ox.plot_graph(G, show=False, close=True, save=True, filepath=str(png), node_size=0, dpi=80)
    assert png.stat().st_size > 10_000
    # Plain networkx reads it too (values stay strings there, as osmnx writes them).
    H = nx.read_graphml(path)
    assert H.number_of_nodes() == len(nodes) and H.number_of_edges() == len(edges)
