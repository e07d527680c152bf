"""Route sampling: A* optimality against networkx, the bounded A*, the pair sampler's bounds and distribution,
constraints, determinism, bad input; on the bundled Helsinki graph and, when ../shared is present, San Francisco."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from dataclasses import replace

import networkx as nx
import numpy as np
import pytest
from _paths import ROOT, shared_file

from core.errors import GraphTooSmallError
from core.geo import haversine_m
from pipeline.config import NetworkConfig, RoutesConfig
from pipeline.routes import (
    SLACK,
    LandmarkBound,
    PairSampler,
    Router,
    cluster_nodes,
    haversine_heuristic,
    sample_routes,
    straight_line_too_long,
)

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
        assert sum(u == nodes[-1] for u, _ in length) >= 2, "the destination has 2 links out"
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


# --------------------------------------------------------------------------- the bounded A*


def _bounded_agrees(csr, pairs, bounds):
    """Every bounded answer is the unbounded one when that is within the bound, and "too long" otherwise."""
    n_within = n_over = 0
    for a, b in pairs:
        full = csr.route(int(a), int(b))
        assert full is not None
        for bound in bounds:
            got = csr.search(int(a), int(b), bound)
            if full[1] <= bound:
                assert got == full  # the same nodes and the same length, to the bit
                n_within += 1
            else:
                assert got == "too_long" and csr.route(int(a), int(b), bound) is None
                n_over += 1
    assert n_within > 20 and n_over > 20, "the sample exercises both sides of the bound"


def test_bounded_astar_agrees_with_unbounded(helsinki_graph):
    csr = helsinki_graph.csr()
    rng = np.random.default_rng(5)
    pairs = rng.integers(0, csr.n, size=(120, 2))
    _bounded_agrees(csr, pairs, (0.0, 300.0, 900.0, 1500.0))
    # A bound exactly at the path's length keeps the path.
    a, b = map(int, pairs[0])
    full = csr.route(a, b)
    assert csr.route(a, b, full[1]) == full
    assert Router(helsinki_graph).route(a, b, full[1] - 1e-3) is None


def test_bounded_astar_tells_unreachable_from_too_long():
    import pandas as pd

    from pipeline.graph import CityGraph

    nodes = pd.DataFrame({"node_id": [0, 1, 2], "lat": [50.0, 50.0, 50.001], "lon": [8.0, 8.001, 8.0]})
    edges = pd.DataFrame({"u": [0, 1], "v": [1, 0], "length_m": [71.5, 71.5]})
    csr = CityGraph(nodes, edges, {}).csr()
    assert csr.search(0, 2, 1e9) == "unreachable"
    assert csr.search(0, 1, 50.0) == "too_long"
    assert csr.search(0, 1, 71.5) == ([0, 1], 71.5)


# --------------------------------------------------------------------------- the pair sampler's bounds


def _helsinki_sampler(g, max_length_m=SETTINGS.max_length_m):
    labels = cluster_nodes(g, 5, 0)
    lat, lon = g.nodes["lat"].to_numpy(), g.nodes["lon"].to_numpy()
    return PairSampler(lat, lon, labels, 5, max_length_m), labels


def test_lower_bounds_never_reject_a_feasible_pair(helsinki_graph):
    """Brute force: every node's true distance to a few goals against both bounds used before A*."""
    csr = helsinki_graph.csr()
    bound = LandmarkBound(csr, 16)
    rng = np.random.default_rng(2)
    src = np.arange(csr.n)
    caught = 0
    for goal in rng.integers(0, csr.n, size=12):
        true = csr.to_goal(int(goal))  # d(v, goal) for every v, by Dijkstra
        dst = np.full(csr.n, goal)
        for max_len in (300.0, 800.0, 1500.0):
            feasible = true <= max_len
            assert not straight_line_too_long(csr.lat, csr.lon, src[feasible], dst[feasible], max_len).any()
            assert not bound.too_long(src[feasible], dst[feasible], max_len).any()
            lb = bound.lower_bound_m(src, dst)
            assert (lb <= true * (1 + 1e-9) + 1e-6).all()
            caught += int(bound.too_long(src, dst, max_len).sum())
    assert caught > 1000, "the landmarks do reject too-long pairs"


def _assert_cover_holds_reach(sampler, lat, lon, sources):
    for s in sources:
        d = haversine_m(lat[s], lon[s], lat, lon)
        reach = np.flatnonzero(d <= sampler.max_length_m * (1 + SLACK))
        cover = sampler.cover(int(s))
        assert len(np.unique(cover)) == len(cover)
        assert np.isin(reach, cover).all(), f"source {s}: a node in reach is missing from its cover"
        assert len(cover) == sampler.cover_sizes(np.array([s]))[0]


def test_cover_holds_every_node_in_reach(helsinki_graph):
    for max_len in (SETTINGS.max_length_m, 150.0):
        sampler, _ = _helsinki_sampler(helsinki_graph, max_len)
        lat, lon = sampler.lat, sampler.lon
        _assert_cover_holds_reach(sampler, lat, lon, np.random.default_rng(0).integers(0, len(lat), 60))
        if max_len < 1000:  # the grid does narrow the proposals down
            assert sampler.cover_sizes(np.arange(len(lat))).max() < 0.5 * len(lat)


def test_cover_holds_reach_at_high_latitude_and_across_the_antimeridian():
    rng = np.random.default_rng(1)
    for lat0, lon0 in ((78.2, 15.6), (-16.5, 179.99), (0.0, 0.0)):
        lat = lat0 + rng.uniform(-0.03, 0.03, 3000)
        lon = (lon0 + rng.uniform(-0.1, 0.1, 3000) + 180) % 360 - 180
        labels = rng.integers(0, 3, 3000)
        sampler = PairSampler(lat, lon, labels, 3, 1200.0)
        _assert_cover_holds_reach(sampler, lat, lon, rng.integers(0, 3000, 40))


def _target(lat, lon, labels, max_len):
    """The paper's pair distribution, P(s, t) ~ 1 / (|C_a| |C_b|) for a != b, restricted to pairs in reach."""
    sizes = np.bincount(labels)
    d = haversine_m(lat[:, None], lon[:, None], lat[None, :], lon[None, :])
    w = (labels[:, None] != labels[None, :]) & (d <= max_len * (1 + SLACK))
    p = w / (sizes[labels][:, None] * sizes[labels][None, :])
    return p / p.sum()


def test_pair_distribution_is_the_papers_restricted_to_reach():
    """Exactly (from the sampler's own weights) and by drawing: the candidates follow the target distribution."""
    rng = np.random.default_rng(4)
    n = 40
    lat = 60.17 + rng.uniform(0, 0.012, n)
    lon = 24.93 + rng.uniform(0, 0.03, n)
    labels = np.repeat([0, 1, 2], [8, 12, 20])
    sampler = PairSampler(lat, lon, labels, 3, 700.0)
    target = _target(lat, lon, labels, 700.0)
    # Exact: P(s) ~ |cover(s)| / |C_a|, then t uniform in cover(s), kept with keep[b] when in reach and a != b.
    cdf = np.concatenate([[0.0], sampler._source_cdf])
    exact = np.zeros((n, n))
    for s in range(n):
        cover = sampler.cover(s)
        ok = (labels[cover] != labels[s]) & ~straight_line_too_long(lat, lon, s, cover, 700.0)
        exact[s, cover[ok]] = (cdf[s + 1] - cdf[s]) / len(cover) * sampler.keep[labels[cover[ok]]]
    exact /= exact.sum()
    assert np.abs(exact - target).max() < 1e-12
    # Drawn: 600k proposals (~175k candidates over ~460 pairs). Chi-square per degree of freedom is ~1 (sd 0.07)
    # for the target; dropping the 1/|C_b| thinning gives ~90, dropping the |cover(s)| source weight ~30.
    draws = Counter()
    gen = np.random.default_rng(9)
    for _ in range(300):
        src, dst, _ = sampler.propose(gen, 2048)
        draws.update(zip(src.tolist(), dst.tolist()))
    emp = np.zeros((n, n))
    for (s, t), c in draws.items():
        emp[s, t] = c
    assert emp[target == 0].sum() == 0, "no candidate outside the target's support"
    support = target > 0
    expected = target[support] * emp.sum()
    chi2_per_df = ((emp[support] - expected) ** 2 / expected).sum() / (support.sum() - 1)
    assert chi2_per_df < 1.5


# --------------------------------------------------------------------------- determinism whatever the speed-up


def test_speed_ups_change_no_route(helsinki_graph):
    csr = helsinki_graph.csr()
    s = replace(SETTINGS, seed=7)
    fast, labels, reasons = sample_routes(helsinki_graph, 12, settings=s, progress=False)
    plain, _, plain_reasons = sample_routes(
        helsinki_graph, 12, settings=s, progress=False, landmarks=0, router=lambda a, b, _m: csr.search(a, b)
    )
    assert fast == plain
    # The rejections only move between "too long before A*" and "too long after it".
    assert plain_reasons.get("too_long_landmarks", 0) == 0
    assert reasons.get("too_long_landmarks", 0) + reasons.get("too_long", 0) == plain_reasons.get("too_long", 0)
    prefix, _, _ = sample_routes(helsinki_graph, 5, settings=s, progress=False)
    assert prefix == fast[:5], "--n 5 gives the first five routes of --n 12"


def test_no_pair_in_reach_is_one_clear_error(helsinki_graph, monkeypatch):
    import pipeline.routes as stage

    monkeypatch.setattr(stage, "MAX_FRUITLESS_PROPOSALS", 20_000)
    s = replace(SETTINGS, min_length_m=0.0, max_length_m=0.5)
    with pytest.raises(GraphTooSmallError, match=r"No two nodes in different K-means clusters lie within "
                       r"max_length_m = 0\.5 m .* Raise \[routes\] max_length_m"):
        sample_routes(helsinki_graph, 3, settings=s, progress=False)


# --------------------------------------------------------------------------- San Francisco (a ~40k-node graph)


def _check_routes(g, routes, labels, s):
    e = g.edges
    length = dict(zip(zip(e["u"].tolist(), e["v"].tolist()), e["length_m"].tolist()))
    inter = g.nodes["is_intersection"].to_numpy()
    out_links = np.bincount(e["u"].to_numpy(), minlength=len(g.nodes))
    for r in routes:
        nodes = r["nodes"]
        assert len(set(nodes)) == len(nodes)
        assert out_links[nodes[-1]] >= 2, "Touchdown's navigator can enter the destination"
        assert r["length_m"] == pytest.approx(sum(length[a, b] for a, b in zip(nodes[:-1], nodes[1:])), abs=1e-2)
        assert s.min_length_m <= r["length_m"] <= s.max_length_m
        assert inter[nodes[1:-1]].sum() == r["n_intersections"] >= s.min_intersections
        assert labels[nodes[0]] == r["source_cluster"] != r["dest_cluster"] == labels[nodes[-1]]
        assert len(r["headings_deg"]) == len(nodes)
    assert len({tuple(r["nodes"]) for r in routes}) == len(routes)
    assert len({r["route_id"] for r in routes}) == len(routes)


@pytest.fixture(scope="module")
def sf_graph():
    from pipeline.graph import graph_from_osm
    from pipeline.osm import load_osm

    src = shared_file("san-francisco-roads.overpass.json.gz")
    highways = (*NetworkConfig().highway, "service")
    return graph_from_osm(load_osm(src), NetworkConfig(highway=highways, spacing_m=5.0), progress=False)


def test_san_francisco_routes_obey_constraints_and_repeat(sf_graph):
    assert len(sf_graph.nodes) >= 40_000
    s = RoutesConfig(seed=1)  # the defaults
    routes, labels, reasons = sample_routes(sf_graph, 300, settings=s, region="sf", progress=False)
    assert len(routes) == 300
    _check_routes(sf_graph, routes, labels, s)
    again, _, again_reasons = sample_routes(sf_graph, 300, settings=s, region="sf", progress=False)
    assert again == routes and again_reasons == reasons
    assert reasons["dead_end_destination"] > 0, "the one-way graph has destinations a navigator cannot enter"
    unrouted = ("too_long_straight_line", "too_long_landmarks", "dead_end_destination")
    routed = sum(v for k, v in reasons.items() if k not in unrouted)
    assert routed < 2 * len(routes), f"most A* searches give a route ({reasons})"


def test_san_francisco_bounds_are_safe(sf_graph):
    csr = sf_graph.csr()
    rng = np.random.default_rng(3)
    pairs = rng.integers(0, csr.n, size=(40, 2))
    _bounded_agrees(csr, pairs, (1000.0, 2000.0, 4000.0))
    bound = LandmarkBound(csr, 16)
    src = np.arange(csr.n)
    for goal in rng.integers(0, csr.n, size=3):
        true = csr.to_goal(int(goal))
        dst = np.full(csr.n, goal)
        feasible = true <= 2000.0
        assert not straight_line_too_long(csr.lat, csr.lon, src[feasible], dst[feasible], 2000.0).any()
        assert not bound.too_long(src[feasible], dst[feasible], 2000.0).any()
    labels = cluster_nodes(sf_graph, 5, 0)
    sampler = PairSampler(csr.lat, csr.lon, labels, 5, 2000.0)
    _assert_cover_holds_reach(sampler, csr.lat, csr.lon, rng.integers(0, csr.n, 20))
