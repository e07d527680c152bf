"""The action space, the graph environment, the random walk and the gym-style episodes of a release."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.errors import ConfigError
from navigation import env


def star(bearings: list[float]) -> env.Graph:
    """A node 0 with one road to node i+1 at each bearing; coordinates only matter for lengths."""
    n = len(bearings) + 1
    nodes = pd.DataFrame({"node_id": range(n), "lat": [60.0] * n, "lon": [24.0 + 1e-4 * i for i in range(n)]})
    edges = pd.DataFrame({"u": [0] * len(bearings), "v": list(range(1, n)), "length_m": [10.0] * len(bearings),
                          "bearing_deg": bearings})
    return env.Graph(nodes, edges)


# ---------------------------------------------------------------- the action space


@pytest.mark.parametrize(
    ("bearing", "action"),
    [(0.0, 0), (22.4, 0), (22.5, 1), (44.0, 1), (90.0, 2), (180.0, 4), (270.0, 6), (337.4, 7), (337.5, 0), (359.9, 0)],
)
def test_action_bins_are_45_degree_sectors(bearing, action):
    assert env.action_from_bearing(bearing) == action


def test_actions_for_path_on_a_hand_built_square():
    lat = np.array([60.0, 60.001, 60.001, 60.0])
    lon = np.array([24.0, 24.0, 24.002, 24.002])
    assert env.actions_for_path(lat, lon) == [0, 2, 4, 8]


def test_relative_actions_turn_from_the_road_the_agent_came_by():
    # North, then east (a right turn), then south (right again), then south (straight on).
    assert env.relative_actions([0.0, 90.0, 180.0, 180.0], start_heading=0.0) == [0, 2, 2, 0, env.STOP]
    assert env.relative_actions([0.0], start_heading=180.0) == [4, env.STOP]  # facing south, the road goes north


# Roads from node 0: to node 1 at 10 degrees, node 2 at 100, node 3 at 200.
@pytest.mark.parametrize(
    ("mode", "heading", "action", "node"),
    [
        ("absolute", 0.0, 0, 1), ("absolute", 0.0, 2, 2), ("absolute", 0.0, 5, 3),
        ("absolute", 0.0, 7, 1),  # 315: 10 is 55 away, 200 is 115
        ("absolute", 250.0, 2, 2),  # absolute ignores the heading
        ("relative", 90.0, 0, 2),  # straight ahead is 90: 100 is closest
        ("relative", 90.0, 2, 3),  # right of 90 is 180: 200 is closest
        ("relative", 90.0, 6, 1),  # left of 90 is 0: 10 is closest
        ("relative", 0.0, 0, 1), ("relative", 180.0, 4, 1),  # facing south, behind is north
    ],
)
def test_moving_action_takes_the_road_nearest_its_direction(mode, heading, action, node):
    genv = env.GraphEnv(star([10.0, 100.0, 200.0]), mode=mode)
    s, done = genv.step(env.State(0, heading), action)
    assert not done and s.node == node
    assert s.heading_deg == [10.0, 100.0, 200.0][node - 1]  # the agent now faces along the road it took


@pytest.mark.parametrize(
    ("mode", "heading", "action", "nearest", "stay"),
    [
        ("absolute", 0.0, 4, 3, 3),  # 180: the road at 200 lies in [157.5, 202.5)
        ("absolute", 0.0, 6, 3, 0),  # 270: no road in [247.5, 292.5); nearest is 200 (70 away)
        ("absolute", 0.0, 1, 1, 0),  # 45: 10 is 35 away, outside [22.5, 67.5)
        ("relative", 90.0, 4, 3, 0),  # behind is 270: no road in the sector; 200 is 70 away, 10 is 100
    ],
)
def test_no_road_in_the_sector_takes_the_nearest_or_stays(mode, heading, action, nearest, stay):
    g = star([10.0, 100.0, 200.0])
    s, _ = env.GraphEnv(g, mode=mode, no_road="nearest").step(env.State(0, heading), action)
    assert s.node == nearest
    s, done = env.GraphEnv(g, mode=mode, no_road="stay").step(env.State(0, heading), action)
    assert (s.node, done) == (stay, False)
    if stay == 0:
        assert s.heading_deg == heading  # staying put keeps the heading


def test_ties_go_to_the_smaller_turn_then_the_lower_node():
    # A mid-block node: the road ahead (node 1, 0 degrees) and back (node 2, 180). "Right" (90) is 90 from both.
    genv = env.GraphEnv(star([0.0, 180.0]), mode="relative")
    assert genv.step(env.State(0, 0.0), 2)[0].node == 1
    assert genv.step(env.State(0, 180.0), 2)[0].node == 2
    # Facing east, both are 90 degrees away from the heading too: the lower node id wins.
    assert genv.step(env.State(0, 90.0), 0)[0].node == 1


def test_stop_and_bad_actions_and_dead_ends():
    g = star([10.0])
    genv = env.GraphEnv(g)
    s, done = genv.step(env.State(0, 0.0), env.STOP)
    assert done and s.node == 0
    for bad in (9, -1, True, 2.0):
        with pytest.raises(ValueError, match=r"An action is 0\.\.8 \(8 = stop\), got "):
            genv.step(env.State(0, 0.0), bad)
    # Node 1 has no road out: every moving action leaves the agent there, in both no-road modes.
    for no_road in env.NO_ROAD:
        assert env.GraphEnv(g, no_road=no_road).step(env.State(1, 0.0), 0) == (env.State(1, 0.0), False)
    assert genv.rollout(env.State(0, 0.0), [0, 0, 0, env.STOP, 0]) == [0, 1]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"mode": "north"}, "Environment settings: mode must be one of ('relative', 'absolute'), got 'north'."),
     ({"no_road": "wait"}, "Environment settings: no_road must be one of ('nearest', 'stay'), got 'wait'."),
     ({"extra": -0.1}, "extra must be a number >= 0 (0.3 = 30% longer than the ground truth), got -0.1.")],
)
def test_bad_settings_are_one_clear_error(kwargs, message):
    with pytest.raises(ConfigError) as e:
        env.EnvConfig(**kwargs)
    assert str(e.value) == message


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 359.999), st.floats(0.0, 359.999), st.integers(0, 7))
def test_a_road_inside_the_sector_is_taken_in_strict_mode_exactly_when_its_bin_is_the_action(bearing, heading, action):
    s, _ = env.GraphEnv(star([bearing]), mode="relative", no_road="stay").step(env.State(0, heading), action)
    assert (s.node == 1) == (env.action_from_bearing((bearing - heading) % 360.0) == action)


# ---------------------------------------------------------------- the graph


def test_graph_reads_a_region_graph_folder_or_a_release(rel, tmp_path):
    from core.errors import InputFileError

    a, b = env.Graph.read(rel.root), env.Graph.read(rel.root / "graph")
    assert a.n == b.n and np.array_equal(a.indices, b.indices) and np.array_equal(a.weights, b.weights)
    edges = pd.read_parquet(rel.root / "graph" / "edges.parquet")
    assert a.indices.size == len(edges) and all(a.has_edge(int(u), int(v)) for u, v in zip(edges.u[:50], edges.v[:50]))
    with pytest.raises(InputFileError, match=r"^No city graph in '.*empty' \("):
        env.Graph.read(tmp_path / "empty")


def test_shortest_path_and_distances_to_a_goal_agree(rel):
    g = env.Graph.read(rel.root)
    r = rel.records("train")[0]
    path = g.shortest_path(r.nodes[0], r.nodes[-1])
    assert path[0] == r.nodes[0] and path[-1] == r.nodes[-1]
    assert g.path_length(path) == pytest.approx(g.to_goal(r.nodes[-1])[r.nodes[0]], rel=1e-12)
    assert g.path_length(path) <= g.path_length(list(r.nodes)) + 1e-9


# ---------------------------------------------------------------- ground truth replays


def test_ground_truth_actions_replay_every_route_in_both_modes(rel):
    g = env.Graph.read(rel.root)
    absolute, relative = env.GraphEnv(g, mode="absolute"), env.GraphEnv(g, mode="relative")
    for rec in rel.records("train") + rel.records("test", 1):
        start = env.State(rec.nodes[0], rec.start_heading)
        assert absolute.rollout(start, list(rec.actions)) == list(rec.nodes)
        bearings = [g.bearings[g.edge_index(a, b)] for a, b in zip(rec.nodes, rec.nodes[1:])]
        assert relative.rollout(start, env.relative_actions(bearings, rec.start_heading)) == list(rec.nodes)


# ---------------------------------------------------------------- the random walk


def test_random_walk_is_reproducible_per_seed_and_independent_of_the_batch(rel):
    g = env.Graph.read(rel.root)
    recs = rel.records("train", 2)
    starts, heads = [r.nodes[0] for r in recs], [r.start_heading for r in recs]
    budgets = [g.path_length(list(r.nodes)) * 1.3 for r in recs]
    keys = [env.random_walk_key(7, r.id) for r in recs]
    walks = env.random_walks(g, starts, heads, budgets, keys)
    assert walks == env.random_walks(g, starts, heads, budgets, keys)
    other = env.random_walks(g, starts, heads, budgets, [env.random_walk_key(8, r.id) for r in recs])
    assert walks != other
    alone = env.random_walk(g, starts[3], heads[3], budgets[3], seed=7, instr_id=recs[3].id)
    assert alone == walks[3]
    for w, b in zip(walks, budgets):
        assert w[0] in starts and g.path_length(w) <= b  # every move is an edge and the walk keeps to its budget


def test_random_walk_is_the_environment_stepped_with_random_actions_until_the_budget(rel):
    g = env.Graph.read(rel.root)
    r = rel.records("train", 4)[0]
    budget = g.path_length(list(r.nodes)) * 1.3
    key = env.random_walk_key(3, r.id)
    for mode in env.MODES:
        for no_road in env.NO_ROAD:
            walk = env.random_walks(g, [r.nodes[0]], [r.start_heading], [budget], [key], mode=mode,
                                    no_road=no_road, max_actions=[400])[0]
            genv = env.GraphEnv(g, mode=mode, no_road=no_road)
            s, used, nodes = env.State(r.nodes[0], r.start_heading), 0.0, [r.nodes[0]]
            for a in env.random_actions(key, 400):
                k = genv.edge_for(s, a)
                if k < 0:
                    continue
                if used + g.weights[k] > budget:
                    break
                s, _ = genv.step(s, a)
                used += g.weights[k]
                nodes.append(s.node)
            assert walk == nodes
            # The next move would have gone over: the walk used its budget up to one edge.
            assert budget - g.path_length(walk) <= g.weights.max()


def test_random_actions_are_uniform_over_the_eight_moves():
    counts = np.bincount(env.random_actions(env.random_walk_key(0, "x"), 80_000), minlength=8)
    assert counts.size == 8 and abs(counts / 80_000 - 1 / 8).max() < 0.01


# ---------------------------------------------------------------- gym-style episodes


def test_following_the_ground_truth_ends_at_the_goal_with_positive_progress(rel):
    nav = env.NavEnv(rel, split="train", level=2, config=env.EnvConfig(mode="relative"))
    r = nav.records[1]
    obs, info = nav.reset(options={"episode": r.id})
    assert obs["node"] == r.nodes[0] and obs["pano_id"] == r.pano_ids[0] and info["instr_id"] == r.id
    assert info["budget_m"] == pytest.approx(1.3 * nav.graph.path_length(list(r.nodes)))
    g = nav.graph
    bearings = [g.bearings[g.edge_index(a, b)] for a, b in zip(r.nodes, r.nodes[1:])]
    total = 0.0
    for a in env.relative_actions(bearings, r.start_heading)[:-1]:
        obs, reward, terminated, truncated, info = nav.step(a)
        assert not (terminated or truncated) and info["moved"]
        total += reward
    assert obs["node"] == r.nodes[-1] and info["distance_to_goal_m"] == 0.0
    with pytest.raises(ValueError, match=r"^An action is 0\.\.8 \(8 = stop\), got 9\.$"):
        nav.step(9)  # refused before anything changes
    assert total == pytest.approx(g.to_goal(r.nodes[-1])[r.nodes[0]])  # rewards add up to the distance covered
    _, reward, terminated, truncated, _ = nav.step(env.STOP)
    assert terminated and not truncated and reward == 0.0
    assert nav.trajectory == list(r.nodes)
    with pytest.raises(RuntimeError, match=r"^The episode is over \(or never began\); call reset\(\) first\.$"):
        nav.step(0)


def test_a_move_past_the_budget_is_not_made_and_truncates(rel):
    nav = env.NavEnv(rel, split="train", level=1, config=env.EnvConfig(extra=0.0))
    r = nav.records[0]
    nav.reset(options={"episode": r.id})
    g = nav.graph
    bearings = [g.bearings[g.edge_index(a, b)] for a, b in zip(r.nodes, r.nodes[1:])]
    actions = env.relative_actions(bearings, r.start_heading)[:-1]
    nav.step(4)  # turn back: one edge spent, so the gold route no longer fits the budget
    truncated = False
    for a in [0] + actions:
        before = nav.trajectory
        _, _, _, truncated, info = nav.step(a)
        if truncated:
            assert nav.trajectory == before and not info["moved"]
            break
    assert truncated and info["path_length_m"] <= info["budget_m"] * (1 + 1e-9)


def test_observations_recentre_the_panorama_on_the_heading_and_draw_the_memory(rel):
    from PIL import Image

    from navigation.projection import roll_to_heading

    nav = env.NavEnv(rel, split="train", level=4, config=env.EnvConfig(images=True, view_size=16))
    r = nav.records[0]
    obs, _ = nav.reset(options={"episode": r.id})
    row = rel.panoramas[obs["pano_id"]]
    with Image.open(rel.root / row["path"]) as img:
        raw = np.asarray(img.convert("RGB"))
    # At the start the agent faces the route heading, which is where the released image is centred.
    assert obs["heading_deg"] == pytest.approx(row["heading_deg"], abs=1e-3)
    assert np.array_equal(obs["panorama"], roll_to_heading(raw, row["heading_deg"], obs["heading_deg"]))
    assert set(obs["views"]) == {"left", "front", "right", "rear"} and obs["views"]["front"].shape == (16, 16, 3)
    assert obs["memory"].shape == (200, 200, 3) and obs["memory_scale"] == 5.0

    def red(m):
        return ((m[..., 0] == 255) & (m[..., 1] == 0) & (m[..., 2] == 0)).sum()

    assert red(obs["memory"]) == 0  # no path yet
    # Turn back and walk three nodes (60 m, 12 px): the path shows in red between the blue markers.
    for a in (4, 0, 0):
        obs, *_ = nav.step(a)
    assert len(nav.trajectory) == 4 and red(obs["memory"]) > 0
    nav.landmark_reached()
    assert red(nav.observe()["memory"]) == 0  # the memory restarts at a landmark
    here = obs["pano_id"]
    if here is not None:
        row = rel.panoramas[here]
        with Image.open(rel.root / row["path"]) as img:
            raw = np.asarray(img.convert("RGB"))
        assert np.array_equal(obs["panorama"], roll_to_heading(raw, row["heading_deg"], obs["heading_deg"]))
