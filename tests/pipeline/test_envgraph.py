"""The environment graph: which locations get a panorama, and the contraction of the others (pipeline/envgraph.py)."""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import pandas as pd
import pytest

from core.geo import haversine_m
from navigation.graph import Graph
from pipeline.config import RoutesConfig
from pipeline.envgraph import MAX_GAP_M, Coverage, contract, select_locations, thin_chains
from pipeline.panoramas.environment import merge_shared
from pipeline.routes import sample_routes


@pytest.fixture(scope="module")
def helsinki(helsinki_graph):
    """The bundled Helsinki graph (10 m), its node and edge tables, and 6 routes sampled on it."""
    nodes = helsinki_graph.nodes.sort_values("node_id").reset_index(drop=True)
    edges = helsinki_graph.edges
    routes, _, _ = sample_routes(helsinki_graph, 6, settings=RoutesConfig(n=6, seed=3, min_length_m=400.0),
                                 progress=False)
    return nodes, edges, routes


def _undirected_neighbours(edges) -> dict[int, set[int]]:
    nb: dict[int, set[int]] = {}
    for u, v in zip(edges["u"].tolist(), edges["v"].tolist()):
        if u != v:
            nb.setdefault(u, set()).add(v)
            nb.setdefault(v, set()).add(u)
    return nb


def test_thinning_keeps_every_intersection_dead_end_and_route_end_and_spaces_the_rest(helsinki):
    nodes, edges, routes = helsinki
    ends = {int(x) for r in routes for x in (r["nodes"][0], r["nodes"][-1])}
    keep = thin_chains(nodes, edges, 25.0, anchors=ends)
    nb = _undirected_neighbours(edges)
    middle = np.asarray([len(nb.get(i, ())) == 2 for i in range(len(nodes))])
    assert keep[~middle].all() and keep[sorted(ends)].all()
    assert 0.25 < keep.mean() < 0.5  # ~a third of the 10 m nodes at 25 m
    # Along every route, consecutive kept nodes are at most ~1.5 spacings apart unless an anchor forced a short gap.
    g = Graph(nodes, edges)
    for r in routes:
        path = [n for n in r["nodes"] if keep[n]]
        assert path[0] == r["nodes"][0] and path[-1] == r["nodes"][-1]
        idx = [i for i, n in enumerate(r["nodes"]) if keep[n]]
        cum = np.r_[0.0, np.cumsum(g.weights[g.edge_indices(r["nodes"][:-1], r["nodes"][1:])])]
        gaps = np.diff(cum[idx])
        assert gaps.max() < 1.5 * 25.0 + 10.0, gaps.max()
    assert np.array_equal(thin_chains(nodes, edges, 25.0, anchors=ends), keep)  # deterministic


def test_contraction_matches_brute_force_shortest_blind_paths(helsinki):
    """Edge a -> b exists iff a path from a to b runs through image-less nodes only, with the shortest such length."""
    nodes, edges, routes = helsinki
    rng = np.random.default_rng(0)
    keep = thin_chains(nodes, edges, 25.0)
    keep[rng.random(len(nodes)) < 0.15] = False  # and some imagery missing at random, intersections included
    env = contract(nodes, edges, keep)
    gids = env.graph_ids
    assert np.array_equal(gids, np.flatnonzero(keep)) and np.array_equal(env.nodes["node_id"], np.arange(len(gids)))
    dense = nx.DiGraph()
    for u, v, w in zip(edges["u"], edges["v"], edges["length_m"]):
        if u != v and (not dense.has_edge(u, v) or w < dense[u][v]["w"]):
            dense.add_edge(int(u), int(v), w=float(w))
    got = {(int(gids[u]), int(gids[v])): w for u, v, w in zip(env.edges["u"], env.edges["v"], env.edges["length_m"])}
    for a in rng.choice(gids, size=60, replace=False).tolist():
        # Brute force: Dijkstra from a on the graph whose kept nodes (other than a) are sinks.
        sub = dense.copy()
        sub.remove_edges_from([(x, y) for x, y in dense.out_edges() if keep[x] and x != a])
        dist = nx.single_source_dijkstra_path_length(sub, a, cutoff=MAX_GAP_M, weight="w")
        want = {(a, b): d for b, d in dist.items() if b != a and keep[b]}
        have = {k: w for k, w in got.items() if k[0] == a}
        assert have.keys() == want.keys(), a
        for k in want:
            assert have[k] == pytest.approx(want[k], abs=2e-3)
    # Headings from the geometry: the first segment leaving u; no self-loops.
    e = env.edges
    assert (e["u"] != e["v"]).all()
    first = edges.set_index(["u", "v"])["bearing_deg"]
    direct = e[e["hops"] == 1]
    assert np.allclose(first.loc[list(zip(gids[direct["u"]], gids[direct["v"]]))].to_numpy(), direct["bearing_deg"])
    assert (e["hops"] > 1).any()


def test_routes_reexpressed_on_the_environment_keep_their_length_and_ends(helsinki):
    nodes, edges, routes = helsinki
    sel = select_locations(nodes, edges, routes, Coverage(spacing_m=25.0))
    env = contract(nodes, edges, sel)
    g = Graph(env.nodes, env.edges)
    for r in routes:
        path = env.env_ids(r["nodes"])
        k = g.edge_indices(path[:-1], path[1:])
        assert (k >= 0).all()
        assert g.weights[k].sum() == pytest.approx(r["length_m"], abs=0.01)
        assert env.graph_ids[path[0]] == r["nodes"][0] and env.graph_ids[path[-1]] == r["nodes"][-1]
        pos = env.positions(r["nodes"])
        assert pos[0] == 0 and pos[-1] == len(path) - 1 and (np.diff(pos) >= 0).all()
        for i, n in enumerate(r["nodes"]):
            if env.env_of[n] >= 0:
                assert path[pos[i]] == env.env_of[n]
    # Every node of the graph is imaged with spacing 0: the environment is the graph itself.
    full = contract(nodes, edges, select_locations(nodes, edges, routes, Coverage()))
    assert len(full.nodes) == len(nodes) and len(full.edges) == len(edges[edges["u"] != edges["v"]])


def test_a_corridor_is_the_routes_and_their_reach_and_a_spur_gives_no_u_turn():
    # A line 0-1-2-3 with a spur 1-4; the route is 0 -> 1; node 4 has no imagery.
    lat = [60.0 + i * 1e-4 for i in range(5)]
    nodes = pd.DataFrame({"node_id": range(5), "lat": lat, "lon": [25.0] * 5})
    pairs = [(0, 1), (1, 2), (2, 3), (1, 4)]
    edges = pd.DataFrame([{"u": a, "v": b, "length_m": 11.1, "bearing_deg": 0.0 if b > a else 180.0}
                          for x, y in pairs for a, b in ((x, y), (y, x))])
    routes = [{"route_id": "r", "nodes": [0, 1], "headings_deg": [0.0, 0.0]}]
    assert select_locations(nodes, edges, routes, Coverage("corridor", corridor_m=12.0)).tolist() == [0, 1, 2, 4]
    env = contract(nodes, edges, [0, 1, 2, 3])
    pairs_env = set(zip(env.graph_ids[env.edges["u"]].tolist(), env.graph_ids[env.edges["v"]].tolist()))
    assert pairs_env == {(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)}  # 1 -> 4 -> 1 is no edge


def test_locations_that_resolve_to_one_panorama_are_merged_onto_the_nearest():
    idx = pd.DataFrame({"pano_id": ["g-1-h000", "g-1-h090", "g-2-h000", "g-3-h000"], "node_id": [1, 1, 2, 3],
                        "source_pano_id": ["A", "A", "A", "B"], "distance_m": [4.0, 4.0, 1.5, 2.0]})
    out = merge_shared(idx)
    assert out["node_id"].tolist() == [2, 3]


def test_the_panos_stage_writes_the_environment_and_every_node_has_its_files(tmp_path, helsinki_graph_dir, helsinki):
    """On the real Helsinki graph: the stage images every selected node, and env/ is exactly those nodes."""
    from pipeline.panoramas import stage
    from pipeline.panoramas.base import PanosConfig

    nodes, edges, routes = helsinki
    routes_path = tmp_path / "routes.jsonl"
    routes_path.write_text("".join(json.dumps(r) + "\n" for r in routes[:2]))
    cfg = PanosConfig(width=64, height=32, view_size=16, spacing_m=25.0, coverage="corridor", corridor_m=40.0,
                      workers=1)
    out = tmp_path / "panos"
    summary = stage.attach_panoramas(cfg, graph_dir=helsinki_graph_dir, routes_path=routes_path, out_dir=out)
    idx = pd.read_parquet(out / "index.parquet")
    env_nodes = pd.read_parquet(out / "env" / "nodes.parquet")
    assert summary["found"] == summary["nodes"] == len(env_nodes) == idx["node_id"].nunique()
    assert set(env_nodes["graph_node_id"]) == set(idx["node_id"])
    for row in idx.itertuples():
        for rel in (row.path, row.view_front, row.view_left, row.view_right, row.view_rear):
            assert (out / rel).is_file()
    assert idx.groupby("node_id")["path"].nunique().eq(1).all()
    seqs = [json.loads(x) for x in (out / "sequences.jsonl").read_text().splitlines()]
    env = Graph(env_nodes, pd.read_parquet(out / "env" / "edges.parquet"))
    for s, r in zip(seqs, routes):
        assert len(s["env_nodes"]) == sum(p is not None for p in s["pano_ids"])
        k = env.edge_indices(s["env_nodes"][:-1], s["env_nodes"][1:])
        assert (k >= 0).all() and env.weights[k].sum() == pytest.approx(r["length_m"], abs=0.01)
    # Off-route nodes of the corridor: north-centred views; every one is within 40 m (+ one spacing) of a route.
    on = {n for r in routes[:2] for n in r["nodes"]}
    off = idx[~idx["node_id"].isin(on)]
    assert len(off) and (off["heading_deg"] == 0).all()
    lat, lon = nodes["lat"].to_numpy(), nodes["lon"].to_numpy()
    route_nodes = np.asarray(sorted(on))
    for n in off["node_id"].tolist():
        assert haversine_m(lat[n], lon[n], lat[route_nodes], lon[route_nodes]).min() < 40.0 + 1.0


def test_routes_drawn_among_the_panorama_locations_leave_the_environment_as_sparse_as_asked(helsinki_graph):
    """The routes stage draws route ends among the thinned locations: 60 routes add no panorama node."""
    from types import SimpleNamespace

    from pipeline.cli.routes import environment_locations

    nodes = helsinki_graph.nodes.sort_values("node_id").reset_index(drop=True)
    edges = helsinki_graph.edges
    cfg = SimpleNamespace(section=lambda name: {"spacing_m": 25.0} if name == "panos" else {})
    ends = environment_locations(helsinki_graph, cfg)
    assert np.array_equal(ends, np.flatnonzero(thin_chains(nodes, edges, 25.0)))
    assert environment_locations(helsinki_graph, SimpleNamespace(section=lambda name: {})) is None
    s = RoutesConfig(n=60, seed=1, min_length_m=400.0)
    routes, _, _ = sample_routes(helsinki_graph, 60, settings=s, progress=False, endpoints=ends)
    assert {int(x) for r in routes for x in (r["nodes"][0], r["nodes"][-1])} <= set(ends.tolist())
    assert np.array_equal(select_locations(nodes, edges, routes, Coverage(spacing_m=25.0)), ends)
    # Without the restriction, the same count of routes anchors its ends and densifies the environment.
    free, _, _ = sample_routes(helsinki_graph, 60, settings=s, progress=False)
    assert len(select_locations(nodes, edges, free, Coverage(spacing_m=25.0))) > len(ends)
    # Every route is still a valid path of the same sampler (the ends restricted, nothing else).
    assert all(s.min_length_m <= r["length_m"] <= s.max_length_m for r in routes)
