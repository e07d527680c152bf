"""Route sampling: A* optimality against networkx, constraints, determinism, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import networkx as nx
import numpy as np
import pytest
from _paths import ROOT

from core.errors import GraphTooSmallError
from pipeline.config import RoutesConfig
from pipeline.routes import Router, cluster_nodes, haversine_heuristic, sample_routes

SETTINGS = RoutesConfig(n=10, seed=3, min_length_m=400, max_length_m=1800, min_intersections=3)


@pytest.fixture(scope="module")
def nx_graph(helsinki_graph):
    G = nx.DiGraph()
    e = helsinki_graph.edges
    G.add_weighted_edges_from(zip(e["u"].tolist(), e["v"].tolist(), e["length_m"].tolist()), weight="w")
    return G


def test_astar_matches_networkx_on_random_pairs(helsinki_graph, nx_graph):
    router = Router(helsinki_graph)
    h = haversine_heuristic(router.lat_r, router.lon_r)
    rng = np.random.default_rng(11)
    n = len(helsinki_graph.nodes)
    for a, b in rng.integers(0, n, size=(200, 2)):
        nodes, length = router.route(int(a), int(b))
        ref = nx.astar_path_length(nx_graph, int(a), int(b), heuristic=h, weight="w")
        assert length == pytest.approx(ref, abs=1e-6)
        assert nodes[0] == a and nodes[-1] == b
        assert sum(nx_graph[x][y]["w"] for x, y in zip(nodes[:-1], nodes[1:])) == pytest.approx(length, abs=1e-6)


def test_router_reports_unreachable():
    import pandas as pd

    from pipeline.graph import CityGraph

    nodes = pd.DataFrame({"node_id": [0, 1, 2], "lat": [50.0, 50.0, 50.001], "lon": [8.0, 8.001, 8.0]})
    edges = pd.DataFrame({"u": [0, 1], "v": [1, 0], "length_m": [71.5, 71.5]})
    r = Router(CityGraph(nodes, edges, {}))
    assert r.route(0, 2) is None
    assert r.route(0, 0) == ([0], 0.0)


def test_routes_obey_constraints(helsinki_graph):
    routes, labels, _ = sample_routes(helsinki_graph, SETTINGS.n, settings=SETTINGS, region="hel", progress=False)
    e = helsinki_graph.edges
    length = {(u, v): w for u, v, w in zip(e["u"].tolist(), e["v"].tolist(), e["length_m"].tolist())}
    bearing = {(u, v): b for u, v, b in zip(e["u"].tolist(), e["v"].tolist(), e["bearing_deg"].tolist())}
    inter = helsinki_graph.nodes["is_intersection"].to_numpy()
    seqs = set()
    for r in routes:
        nodes = r["nodes"]
        assert len(set(nodes)) == len(nodes), "no repeated node"
        assert all((a, b) in length for a, b in zip(nodes[:-1], nodes[1:])), "consecutive nodes are edges"
        assert r["length_m"] == pytest.approx(sum(length[a, b] for a, b in zip(nodes[:-1], nodes[1:])), abs=1e-2)
        assert SETTINGS.min_length_m <= r["length_m"] <= SETTINGS.max_length_m
        assert inter[nodes[1:-1]].sum() >= SETTINGS.min_intersections
        assert labels[nodes[0]] == r["source_cluster"] != r["dest_cluster"] == labels[nodes[-1]]
        assert len(r["headings_deg"]) == len(nodes)
        assert r["headings_deg"][0] == pytest.approx(bearing[nodes[0], nodes[1]], abs=1e-3)
        seqs.add(tuple(nodes))
    assert len(seqs) == len(routes) == SETTINGS.n


def test_same_seed_same_routes_other_seed_other_routes(helsinki_graph):
    a, _, _ = sample_routes(helsinki_graph, 5, settings=SETTINGS, progress=False)
    b, _, _ = sample_routes(helsinki_graph, 5, settings=SETTINGS, progress=False)
    from dataclasses import replace

    c, _, _ = sample_routes(helsinki_graph, 5, settings=replace(SETTINGS, seed=4), progress=False)
    assert a == b
    assert [r["nodes"] for r in a] != [r["nodes"] for r in c]


def test_kmeans_clusters_cover_the_city(helsinki_graph):
    labels = cluster_nodes(helsinki_graph, 5, 0)
    sizes = np.bincount(labels)
    assert len(sizes) == 5 and sizes.min() > 0.05 * len(labels)


def test_graph_too_small_for_length(helsinki_graph):
    from dataclasses import replace

    s = replace(SETTINGS, min_length_m=20_000, max_length_m=30_000, max_attempts_per_route=20)
    with pytest.raises(GraphTooSmallError, match=r"too small for routes of at least min_length_m = 20000 m"):
        sample_routes(helsinki_graph, 3, settings=s, progress=False)


def test_n_larger_than_distinct_routes(helsinki_graph):
    from dataclasses import replace

    # Long routes with many intersections are rare in the small Helsinki extract.
    s = replace(SETTINGS, min_length_m=1900, max_length_m=2000, min_intersections=30, max_attempts_per_route=5)
    with pytest.raises(GraphTooSmallError, match=r"--n 50 is more than the \d+ distinct routes found"):
        sample_routes(helsinki_graph, 50, settings=s, progress=False)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "pipeline", "-q", *args], cwd=ROOT, capture_output=True, text=True)


def test_cli_interface(helsinki_graph_dir, tmp_path):
    out = tmp_path / "r.jsonl"
    r = _cli("routes", "--graph", str(helsinki_graph_dir), "--n", "4", "--seed", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(recs) == 4
    for rec in recs:
        assert {"route_id", "nodes", "length_m"} <= set(rec)
    assert out.with_suffix(".png").exists()
    assert r.stderr.strip().startswith("Sampled 4 routes")


def test_cli_n_too_large_leaves_no_file(helsinki_graph_dir, tmp_path):
    out = tmp_path / "r.jsonl"
    r = _cli(
        "routes", "--graph", str(helsinki_graph_dir), "--n", "40", "--min-length-m", "1950",
        "--max-length-m", "2000", "--min-intersections", "40", "--out", str(out),
    )
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error: --n 40 is more than")
    assert not out.exists() and not list(tmp_path.iterdir())


def test_cli_missing_graph(tmp_path):
    r = _cli("routes", "--graph", str(tmp_path / "nope"), "--n", "3", "--out", str(tmp_path / "r.jsonl"))
    assert r.returncode == 2 and "make graph" in r.stderr
