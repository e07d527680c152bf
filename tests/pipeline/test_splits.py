"""Splits by route, the geographically unseen split, and the difficulty-level sub-routes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.errors import ConfigError, Talk2NavError
from navigation import levels
from pipeline import splits
from pipeline.curate import assemble_instruction


def test_random_split_is_seeded_order_free_and_70_10_20():
    ids = [f"r{i}" for i in range(100)]
    a = splits.split_routes(ids, seed=3)
    assert a == splits.split_routes(list(reversed(ids)), seed=3)
    assert a != splits.split_routes(ids, seed=4)
    counts = {s: sum(v == s for v in a.values()) for s in splits.SPLITS}
    assert counts == {"train": 70, "val": 10, "test": 20}


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 400), st.integers(0, 10_000))
def test_random_split_covers_every_route_once(n, seed):
    a = splits.split_routes(range(n), seed=seed)
    assert sorted(a) == list(range(n)) and set(a.values()) <= set(splits.SPLITS)
    assert abs(sum(v == "test" for v in a.values()) - 0.2 * n) <= 1


@pytest.mark.parametrize(
    ("fractions", "message"),
    [((0.7, 0.3), "got [0.7, 0.3]"), ((0.8, 0.1, 0.2), "got [0.8, 0.1, 0.2]"), ((1.1, -0.1, 0.0), "non-negative")],
)
def test_bad_fractions_are_rejected(fractions, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        splits.split_routes(["a"], fractions=fractions)


def _grid_routes(n_routes: int, seed: int, size: int = 30):
    """Short random staircase routes on a size x size grid of 50 m cells."""
    rng = np.random.default_rng(seed)
    rr, cc = np.divmod(np.arange(size * size), size)
    xy = np.column_stack([cc * 50.0, rr * 50.0])
    routes = []
    for i in range(n_routes):
        r, c = int(rng.integers(0, size - 6)), int(rng.integers(0, size - 6))
        nodes = [r * size + c]
        for step in rng.permutation([0] * 5 + [1] * 5):
            r, c = (r + 1, c) if step == 0 else (r, c + 1)
            nodes.append(r * size + c)
        routes.append({"route_id": f"r{i}", "nodes": nodes})
    return routes, xy


@pytest.mark.parametrize("by", ["cluster", "grid"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unseen_split_holds_out_whole_areas_and_is_node_disjoint(by, seed):
    routes, xy = _grid_routes(300, seed)
    us = splits.unseen_split(routes, xy, seed=seed, by=by, k=8, cell_m=300.0)
    assert set(us.assign) | set(us.excluded) == {r["route_id"] for r in routes}
    assert not set(us.assign) & set(us.excluded)
    train_nodes = {n for r in routes if us.assign.get(r["route_id"]) == "train" for n in r["nodes"]}
    held = [r for r in routes if us.assign.get(r["route_id"]) in ("val", "test")]
    assert held and all(not train_nodes.intersection(r["nodes"]) for r in held)
    counts = {s: sum(v == s for v in us.assign.values()) for s in splits.SPLITS}
    assert counts["test"] >= 0.2 * 300 and counts["val"] >= 0.1 * 300 and counts["train"] > 0
    assert us.held_out["test"] and us.held_out["val"] and not set(us.held_out["test"]) & set(us.held_out["val"])
    assert splits.unseen_split(routes, xy, seed=seed, by=by, k=8, cell_m=300.0).assign == us.assign


def test_check_disjoint_names_the_offending_routes():
    routes = [{"route_id": "a", "nodes": [1, 2, 3]}, {"route_id": "b", "nodes": [3, 4]}]
    with pytest.raises(Talk2NavError, match=r"held-out routes \['b'\] share nodes with train routes"):
        splits.check_disjoint(routes, {"a": "train", "b": "test"})


def test_unseen_split_rejects_a_bad_area_kind():
    routes, xy = _grid_routes(10, 0)
    with pytest.raises(ConfigError, match="by 'cluster' or 'grid', got 'hexagon'"):
        splits.unseen_split(routes, xy, by="hexagon")


def test_windows_are_four_three_two_one():
    w = levels.subroute_windows(4)
    assert [k for k, _ in w].count(1) == 4 and [k for k, _ in w].count(2) == 3
    assert [k for k, _ in w].count(3) == 2 and [k for k, _ in w].count(4) == 1


def _record():
    # 13 nodes; landmarks at positions 3, 6, 9 and the destination 12.
    lms = ["red church", "blue kiosk", "tall tower", "green park"]
    drs = ["go north", "turn east", "keep east", "turn south"]
    ins = assemble_instruction(lms, drs)
    segments = ins.pop("segments")
    bounds = [[0, 3], [3, 6], [6, 9], [9, 12]]
    return {
        "id": "d1", "route_id": "r1", "split": "val", "level": 4, "nodes": list(range(100, 113)),
        "pano_ids": [f"p{i}" for i in range(13)], "coordinates": [[60 + i * 1e-4, 24.0] for i in range(13)],
        "headings_deg": [float(i) for i in range(13)], "start_heading": 0.0, "end_heading": 12.0,
        "landmarks": [{"index": j + 1, "position": p, "node_id": 100 + p, "pano_id": f"p{p}", "lat": 0.0, "lon": 0.0,
                       "description": lms[j]} for j, p in enumerate([3, 6, 9, 12])],
        "sub_routes": bounds, "segments": segments, "instruction": ins,
        "memory": [{"segment": j, "path": f"m{j}.png", "scale_m_per_px": 5.0} for j in range(1, 5)],
        "actions": [0] * 12 + [8], "provenance": "simulated",
    }


def test_difficulty_subroutes_keep_their_own_segments_and_ground_truth():
    subs = levels.difficulty_subroutes(_record())
    assert [(s["level"], s["first_segment"]) for s in subs] == [(1, 1), (1, 2), (1, 3), (1, 4), (2, 1), (2, 2), (2, 3),
                                                                 (3, 1), (3, 2)]
    s = {x["id"]: x for x in subs}
    two = s["d1/L2-2"]  # segments 2 and 3: from landmark 1 (pos 3) to landmark 3 (pos 9)
    assert two["nodes"] == list(range(103, 110)) and two["pano_ids"][0] == "p3"
    assert two["segments"] == [{"landmark": "blue kiosk", "direction": "turn east"},
                               {"landmark": "tall tower", "direction": "keep east"}]
    assert two["instruction"]["text"] == "turn east blue kiosk keep east tall tower"
    assert two["sub_routes"] == [[0, 3], [3, 6]]
    assert [lm["position"] for lm in two["landmarks"]] == [3, 6]
    assert two["actions"] == [0] * 6 + [8]  # stops at its own end
    assert [m["segment"] for m in two["memory"]] == [2, 3]
    assert two["split"] == "val" and two["parent_id"] == "d1"
    assert (two["start_heading"], two["end_heading"]) == (3.0, 9.0)
    last = s["d1/L1-4"]
    assert last["nodes"][-1] == 112 and last["actions"][-1] == 8 and len(last["actions"]) == len(last["nodes"])


_seg_text = st.sampled_from(["", "go", "turn left.", "a red church", "walk ahead to the blue kiosk", "Kiasma!"])


@settings(max_examples=150, deadline=None)
@given(st.lists(_seg_text, min_size=4, max_size=4), st.lists(_seg_text, min_size=4, max_size=4))
def test_sliced_instruction_equals_assembling_the_segments_alone(lms, drs):
    parent = assemble_instruction(lms, drs)
    for k, j in levels.subroute_windows(4):
        want = assemble_instruction(lms[j - 1 : j + k - 1], drs[j - 1 : j + k - 1])
        want.pop("segments")
        assert levels.slice_instruction(parent, j, k) == want
