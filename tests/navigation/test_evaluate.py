"""Navigation metrics on hand-built trajectories, the budget, prediction checks, baselines and the CLI."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core import io as _io
from core.errors import InputFileError
from navigation import env, evaluate
from pipeline.__main__ import main

ROOT = Path(__file__).resolve().parents[2]
EARTH_RADIUS_M = 6_371_008.8


def meridian(n: int, step_m: float) -> env.Graph:
    """Nodes 0..n-1 on one meridian, ``step_m`` apart (great-circle), joined both ways."""
    dlat = np.degrees(step_m / EARTH_RADIUS_M)
    nodes = pd.DataFrame({"node_id": range(n), "lat": 60.0 + dlat * np.arange(n), "lon": [24.0] * n})
    u = [a for i in range(n - 1) for a in (i, i + 1)]
    v = [b for i in range(n - 1) for b in (i + 1, i)]
    return env.Graph(nodes, pd.DataFrame({"u": u, "v": v, "length_m": [step_m] * len(u)}))


@pytest.fixture
def line():
    return meridian(6, 50.0)


# ---------------------------------------------------------------- metrics by hand


def test_metrics_worked_by_hand_from_the_published_formulas(line):
    # Nodes sit at y = 0, 50, 100, 150, 200, 250 m on one meridian; every edge is 50 m.
    # Gold R = 0 1 2 3 (y 0..150). The agent doubles back once and overshoots: Q = 0 1 2 1 2 3 4.
    m = evaluate.score_episode(line, [0, 1, 2, 3], [0, 1, 2, 1, 2, 3, 4], threshold_m=100.0)
    # NE: the stop (y 200) to the goal (y 150) = 50 m <= 100 m, so S = 1.
    assert m["ne_m"] == pytest.approx(50.0, abs=1e-6) and m["success"] == 1.0
    # SPL = S * l / max(p, l) with l = 150 m (0 -> 3) and p = 6 moves * 50 m = 300 m: 150 / 300 = 0.5.
    assert m["shortest_m"] == 150.0 and m["path_length_m"] == 300.0 and m["spl"] == 0.5
    assert m["steps"] == 6
    # TC: the stop (4) is joined to the goal (3) by an edge. SPD: one 50 m edge away.
    assert m["tc"] == 1.0 and m["spd_m"] == 50.0 and m["ne_graph_m"] == 50.0
    # SED = TC * (1 - lev(R, Q) / max(|R|, |Q|)): Q is R with "1 2" inserted and "4" appended, 3 edits:
    # 1 - 3 / 7 = 4/7.
    assert m["sed"] == pytest.approx(4 / 7)
    # DTW, cost |y_r - y_q|: 0-0, 50-50, 100-100 cost 0; Q's 4th node (y 50) must pair with R's 100 (cost 50)
    # or Q's 3rd with R's 50 (cost 50); 100-100 and 150-150 cost 0; Q's last (y 200) pairs with 150 (cost 50).
    # DTW = 100, so nDTW = exp(-DTW / (|R| * d_th)) = exp(-100 / (4 * 100)) = exp(-0.25) = 0.7788; SDTW = S * nDTW.
    assert m["ndtw"] == pytest.approx(np.exp(-0.25), rel=1e-9) and m["sdtw"] == m["ndtw"]
    assert m["truncated"] is False


def test_the_budget_cuts_the_trajectory_at_its_longest_prefix_within_it(line):
    # Same episode with 30% extra: the budget is 150 * 1.3 = 195 m, so 3 moves (150 m) fit and the 4th does not.
    # Kept: 0 1 2 1, which stops at y 50, 100 m from the goal: still a success (within, not beyond, 100 m).
    m = evaluate.score_episode(line, [0, 1, 2, 3], [0, 1, 2, 1, 2, 3, 4], extra=0.3)
    assert m["truncated"] is True and m["steps"] == 3 and m["path_length_m"] == 150.0
    assert m["ne_m"] == pytest.approx(100.0) and m["success"] == 1.0 and m["tc"] == 0.0
    assert m["spl"] == 1.0  # p = l = 150 m
    assert evaluate.score_episode(line, [0, 1, 2, 3], [0, 1, 2, 1, 2, 3, 4], extra=0.3, threshold_m=99.0)["spl"] == 0.0
    # A trajectory of exactly the gold length fits a budget with no extra at all.
    assert evaluate.score_episode(line, [0, 1, 2, 3], [0, 1, 2, 3], extra=0.0)["truncated"] is False


def test_staying_put_is_not_a_move(line):
    a = evaluate.score_episode(line, [0, 1, 2, 3], [0, 0, 1, 1, 1, 2, 3])
    assert a == evaluate.score_episode(line, [0, 1, 2, 3], [0, 1, 2, 3]) and a["steps"] == 3 and a["sed"] == 1.0


D = EARTH_RADIUS_M * np.radians(0.001)  # 0.001 degree of latitude: 111.195 m


@pytest.fixture
def line4():
    nodes = pd.DataFrame({"node_id": range(4), "lat": [60.0, 60.001, 60.002, 60.003], "lon": [24.0] * 4})
    u, v = [0, 1, 1, 2, 2, 3], [1, 0, 2, 1, 3, 2]
    return env.Graph(nodes, pd.DataFrame({"u": u, "v": v, "length_m": [D] * 6}))


def test_metrics_stopping_one_node_short(line4):
    m = evaluate.score_episode(line4, [0, 1, 2, 3], [0, 1, 2])
    assert m["ne_m"] == pytest.approx(D, rel=1e-6) and m["ne_m"] > 100
    assert m["success"] == 0 and m["spl"] == 0 and m["sdtw"] == 0
    assert m["tc"] == 1  # node 2 is adjacent to the goal
    assert m["spd_m"] == pytest.approx(D) and m["sed"] == pytest.approx(0.75)
    assert m["ndtw"] == pytest.approx(np.exp(-D / (4 * 100)), rel=1e-6)


def test_metrics_detour_that_ends_at_the_goal(line4):
    m = evaluate.score_episode(line4, [0, 1, 2, 3], [0, 1, 2, 3, 2, 3])
    assert m["success"] == 1 and m["ne_m"] == pytest.approx(0, abs=1e-6)
    assert m["spl"] == pytest.approx(3 / 5) and m["path_length_m"] == pytest.approx(5 * D)
    assert m["ndtw"] == pytest.approx(np.exp(-D / 400), rel=1e-6) and m["sdtw"] == m["ndtw"]
    assert m["sed"] == pytest.approx(1 - 2 / 6) and m["tc"] == 1


def test_means_over_episodes(line4):
    out = evaluate.evaluate(line4, [([0, 1, 2, 3], [0]), ([0, 1, 2, 3], [0, 1, 2, 3])])
    assert out["episodes"] == 2 and out["success"] == 0.5 and out["tc"] == 0.5 and out["sed"] == 0.5
    assert out["spd_m"] == pytest.approx(3 * D / 2) and out["spl"] == 0.5 and out["steps_success"] == 3.0
    assert "straight-line" in out["ne_kind"]


@pytest.mark.parametrize(
    ("gold", "pred", "message"),
    [([0, 1, 2, 3], [0, 2, 3], "The trajectory steps from node 0 to node 2, which no edge joins."),
     ([0, 1, 2, 3], [1, 2, 3], "The trajectory starts at node 1, not at the route's start node 0."),
     ([0, 1, 2, 3], [0, 9], "The trajectory visits node 9, which is not in the graph (0..3)."),
     ([0, 1, 2, 3], [], "Every trajectory needs at least one node; 1 are empty.")],
)
def test_a_trajectory_off_the_graph_is_rejected(line4, gold, pred, message):
    with pytest.raises(ValueError) as e:
        evaluate.score_episode(line4, gold, pred)
    assert str(e.value) == message


# ---------------------------------------------------------------- the batch scorer against plain Python


def _dtw(cost: np.ndarray) -> float:
    R, Q = cost.shape
    acc = np.full((R + 1, Q + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, R + 1):
        for j in range(1, Q + 1):
            acc[i, j] = cost[i - 1, j - 1] + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return float(acc[R, Q])


def _lev(a, b) -> int:
    prev = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        cur = [i]
        for j, y in enumerate(b, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != y)))
        prev = cur
    return prev[-1]


def _grid(n: int = 6, step: float = 30.0) -> env.Graph:
    from core.geo import LocalProjection

    rr, cc = np.divmod(np.arange(n * n), n)
    lat, lon = LocalProjection(60.0, 24.0).to_latlon(cc * step, rr * step)
    u, v = [], []
    for a in range(n * n):
        r, c = divmod(a, n)
        for b in ([a + 1] if c + 1 < n else []) + ([a + n] if r + 1 < n else []):
            u += [a, b]
            v += [b, a]
    edges = pd.DataFrame({"u": u, "v": v, "length_m": [step] * len(u)})
    return env.Graph(pd.DataFrame({"node_id": range(n * n), "lat": lat, "lon": lon}), edges)


GRID = _grid()


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 35), st.integers(0, 35), st.integers(0, 2**31)), min_size=1, max_size=6),
       st.sampled_from([0.0, 0.3, 1.0, None]), st.sampled_from([20.0, 100.0]))
def test_batch_scores_equal_plain_python_on_the_explicitly_cut_trajectories(eps, extra, threshold):
    golds = [GRID.shortest_path(a, b) for a, b, _ in eps]
    preds = [env.random_walk(GRID, g[0], 90.0, 4 * GRID.path_length(g) + 30, seed=s)
             for g, (_, _, s) in zip(golds, eps)]
    per = evaluate.score_trajectories(GRID, golds, preds).at(extra=extra, threshold_m=threshold)
    for e, (gold, pred) in enumerate(zip(golds, preds)):
        budget = np.inf if extra is None else GRID.path_length(gold) * (1 + extra) + 1e-6
        cut = [pred[0]]
        for x in pred[1:]:
            if GRID.path_length(cut + [x]) > budget:
                break
            cut.append(x)
        ne = float(GRID.dist_m(cut[-1], gold[-1]))
        s = float(ne <= threshold)
        gold_len, p = GRID.path_length(gold), GRID.path_length(cut)
        assert per["ne_m"][e] == pytest.approx(ne, abs=1e-6) and per["success"][e] == s
        assert per["spl"][e] == pytest.approx(s * gold_len / max(p, gold_len) if max(p, gold_len) > 0 else s)
        assert per["steps"][e] == len(cut) - 1 and per["truncated"][e] == float(len(cut) < len(pred))
        cost = GRID.dist_m(np.asarray(gold)[:, None], np.asarray(cut)[None, :])
        assert per["ndtw"][e] == pytest.approx(np.exp(-_dtw(cost) / (len(gold) * threshold)), rel=1e-9)
        tc = float(cut[-1] == gold[-1] or cut[-1] in GRID.neighbours(gold[-1]))
        assert per["tc"][e] == tc
        assert per["sed"][e] == pytest.approx(tc * (1 - _lev(gold, cut) / max(len(gold), len(cut))))
        assert per["spd_m"][e] == pytest.approx(GRID.to_goal(gold[-1])[cut[-1]])


# ---------------------------------------------------------------- checking predictions


RECS = {"a": SimpleNamespace(id="a", nodes=(0, 1, 2, 3), start_heading=0.0, level=1),
        "b": SimpleNamespace(id="b", nodes=(3, 2), start_heading=180.0, level=1)}


@pytest.mark.parametrize(
    ("entries", "message"),
    [
        ([{"instr_id": "zzz", "trajectory": [0]}], "entry 1: instr_id 'zzz' is not a record of this split"),
        ([{"instr_id": "a", "trajectory": [0, 1]}, {"instr_id": "a", "trajectory": [0]}],
         "entry 2: instr_id 'a' repeats entry 1"),
        ([{"instr_id": "a", "trajectory": [1, 2]}],
         "entry 1 ('a'): the trajectory starts at node 1, not at the start node 0"),
        ([{"instr_id": "a", "trajectory": [0, 1, 3]}], "entry 1 ('a'): move 2 from node 1 to node 3 is not an edge"),
        ([{"instr_id": "a", "trajectory": [0, 7]}], "entry 1 ('a'): node 7 is not in the graph (0..5)"),
        ([{"instr_id": "a", "trajectory": []}],
         "entry 1 ('a'): 'trajectory' must be a non-empty list of node ids or panorama ids"),
        ([{"instr_id": "a", "trajectory": {"0": 1}}],
         "entry 1 ('a'): 'trajectory' must be a non-empty list of node ids or panorama ids"),
        ([{"instr_id": "a", "trajectory": [0, "x"]}],
         "entry 1 ('a'): trajectory item 2, 'x', is neither a node id nor a panorama id of this release (use "
         "routes/*.jsonl 'nodes' or touchdown/*.json 'route_panoids')"),
        ([{"instr_id": "a", "trajectory": [0, 1.5]}],
         "entry 1 ('a'): trajectory item 2, 1.5, is not a node id (int) or a panorama id (string)"),
        ([{"instr_id": "a"}], "entry 1 ('a') needs a 'trajectory' (node ids) or 'actions'"),
        ([{"instr_id": "a", "actions": [0, 9]}], "entry 1 ('a'): 'actions' must be a list of actions 0..8"),
        ([{"trajectory": [0]}], "entry 1 has no 'instr_id'"),
        (["a"], "entry 1 is not an object"),
    ],
)
def test_bad_predictions_are_reported_with_the_file_name(line, entries, message):
    with pytest.raises(InputFileError) as e:
        evaluate.validate_predictions(entries, RECS, line, source="'p.json'")
    assert str(e.value) == f"'p.json' has 1 problem: {message}."


def test_every_problem_is_collected_and_reported_once(line):
    entries = [{"instr_id": "a", "trajectory": [0, 2]}, {"instr_id": "b", "trajectory": [2]}] + \
              [{"instr_id": f"x{i}", "trajectory": [0]} for i in range(6)]
    with pytest.raises(InputFileError) as e:
        evaluate.validate_predictions(entries, RECS, line, source="'p.json'")
    assert str(e.value) == ("'p.json' has 8 problems: entry 1 ('a'): move 1 from node 0 to node 2 is not an edge; "
                            "entry 2 ('b'): the trajectory starts at node 2, not at the start node 3; "
                            "entry 3: instr_id 'x0' is not a record of this split; "
                            "entry 4: instr_id 'x1' is not a record of this split; "
                            "entry 5: instr_id 'x2' is not a record of this split; and 3 more.")


def test_good_predictions_in_every_accepted_form(line):
    entries = [{"instr_id": "a", "trajectory": [[0, 0.0, 0.0], [1, 0.0, 0.0], [1, 1.5, 0.0], [2, 0, 0], [3, 0, 0]]},
               {"id": "b", "actions": [4, 8]}, {"instr_id": "c", "trajectory": [5]}]
    pairs, skipped = evaluate.validate_predictions(entries, RECS, line, source="'p.json'", skip=frozenset({"c"}),
                                                   mode="absolute")
    assert [(r.id, t) for r, t in pairs] == [("a", [0, 1, 1, 2, 3]), ("b", [3, 2])] and skipped == 1


def test_trajectories_of_panorama_ids_or_node_id_strings_are_accepted(line):
    panoids = {"pano-zero": 0, "render-1-h000": 1, "node-2": 2, "7": 3}  # a pano id made of digits wins over the node
    entries = [{"instr_id": "a", "trajectory": ["pano-zero", "render-1-h000", "node-2", "7"]},
               {"instr_id": "b", "trajectory": [["3", 90, 0], "2"]}]
    pairs, _ = evaluate.validate_predictions(entries, RECS, line, source="'p.json'", panoids=panoids)
    assert [(r.id, t) for r, t in pairs] == [("a", [0, 1, 2, 3]), ("b", [3, 2])]
    with pytest.raises(InputFileError,
                       match=r"trajectory item 3, 'render-9-h000', is neither a node id nor a panorama"):
        evaluate.validate_predictions([{"instr_id": "a", "trajectory": ["pano-zero", 1, "render-9-h000", "zz"]}],
                                      RECS, line, source="'p.json'", panoids=panoids)


def test_path_length_is_the_length_walked_and_spl_keeps_its_formula(line):
    # Stopping 50 m short of the goal (y 100 of 150) is within 100 m: a success. p = 100 m walked, l = 150 m.
    m = evaluate.score_episode(line, [0, 1, 2, 3], [0, 1, 2])
    assert m["path_length_m"] == 100.0 and m["shortest_m"] == 150.0  # not overstated as l
    assert m["success"] == 1.0 and m["spl"] == 1.0  # S * l / max(p, l) = 150 / 150
    assert evaluate.score_episode(line, [0, 1, 2, 3], [0])["path_length_m"] == 0.0


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [("p.json", '{"a": 1}', ('must hold a JSON list of {"instr_id", "trajectory"} objects (the R2R submission '
                             "shape), got a JSON dict.")),
     ("p.json", "[1, 2", "is not valid JSON ("),
     ("p.jsonl", '{"instr_id": "a"}\n{oops', "line 2 is not valid JSON")],
)
def test_unreadable_predictions_files(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(InputFileError, match=f"^'{tmp_path / name}'.*") as e:
        evaluate.read_predictions(tmp_path / name)
    assert message in str(e.value)


def test_json_lines_and_a_single_object_are_read_too(tmp_path):
    _io.write_jsonl(tmp_path / "p.jsonl", [{"instr_id": "a", "trajectory": [0]}, {"instr_id": "b", "trajectory": [3]}])
    assert [e["instr_id"] for e in evaluate.read_predictions(tmp_path / "p.jsonl")[0]] == ["a", "b"]
    (tmp_path / "lines.json").write_text('{"instr_id": "a", "trajectory": [0]}\n{"instr_id": "b", "trajectory": [3]}\n')
    entries, unit = evaluate.read_predictions(tmp_path / "lines.json")
    assert len(entries) == 2 and unit == "line"


# ---------------------------------------------------------------- baselines and the stage


def test_oracle_scores_spl_one_at_every_level(rel):
    report = evaluate.evaluate_release(rel, split="all", baseline="oracle", sweeps=False)
    for row in report["levels"].values():
        assert row["episodes"] > 0 and row["missing"] == 0
        assert row["spl"] == 1.0 and row["success"] == 1.0 and row["ne_m"] == pytest.approx(0.0, abs=1e-6)
        assert row["truncated"] == 0.0 and row["tc"] == 1.0


def test_random_baseline_is_reproducible_per_seed(rel):
    g = env.Graph.read(rel.root)
    recs = rel.records("train", 1)
    a = evaluate.random_predictions(g, recs, seed=1)
    assert a == evaluate.random_predictions(g, recs, seed=1)
    assert a != evaluate.random_predictions(g, recs, seed=2)
    assert evaluate.random_predictions(g, recs[2:3], seed=1) == a[2:3]  # a walk does not depend on the others
    r1 = evaluate.evaluate_release(rel, split="all", baseline="random", seed=1, graph=g)
    assert r1 == evaluate.evaluate_release(rel, split="all", baseline="random", seed=1, graph=g)
    row = r1["levels"]["4"]
    assert row["truncated"] > 0.9 and row["steps"] > 0  # the walk spends its budget
    # The figure's walks at +300% are cut back to +30% for the table: the same as walking with the +30% budget.
    short = evaluate.random_predictions(g, recs, seed=1, extra=0.3)
    long = evaluate.random_predictions(g, recs, seed=1, extra=3.0)
    cut = evaluate.score_trajectories(g, [list(r.nodes) for r in recs], [p["trajectory"] for p in long])
    assert cut.trajectories(extra=0.3) == [p["trajectory"] for p in short]


def _cli(*args) -> int:
    return main(["-q", "evaluate", *map(str, args)])


def test_cli_scores_gold_predictions_perfectly_and_writes_json_and_the_figure(rel, tmp_path, capsys):
    from PIL import Image

    recs = [r for k in (1, 2, 3, 4) for r in rel.records("test", k)]
    (tmp_path / "p.json").write_text(json.dumps([{"instr_id": r.id, "trajectory": list(r.nodes)} for r in recs]))
    out = tmp_path / "m.json"
    assert _cli("--release", rel.root, "--split", "test", "--predictions", tmp_path / "p.json", "--out", out) == 0
    printed = capsys.readouterr().out
    assert printed.splitlines()[1].split()[:4] == ["level", "episodes", "SPL%", "NE"]
    m = json.loads(out.read_text())
    assert list(m["levels"]) == ["1", "2", "3", "4", "all"] and m["levels"]["all"]["episodes"] == len(recs)
    for row in m["levels"].values():
        assert row["spl"] == row["success"] == row["ndtw"] == row["tc"] == row["sed"] == 1.0 and row["missing"] == 0
    assert m["settings"] == {"extra": 0.3, "threshold_m": 100.0, "mode": "relative", "no_road": "nearest",
                             "seed": None, "repeats": 1}
    assert len(m["sweeps"]["by_extra"]["all"]["spl"]) == len(evaluate.SWEEP_EXTRA)
    with Image.open(tmp_path / "m.png") as img:
        assert img.size == (900, 950)


def test_cli_one_level_skips_the_others_and_counts_missing(rel, tmp_path, capsys):
    recs = rel.records("test", 4) + rel.records("test", 2)[:1]
    n2 = len(rel.records("test", 2))
    _io.write_jsonl(tmp_path / "p.jsonl", [{"id": r.id, "actions": list(r.actions)} for r in recs])
    out = tmp_path / "m.json"
    assert _cli("--release", rel.root, "--predictions", tmp_path / "p.jsonl", "--level", "2", "--mode", "absolute",
                "--out", out, "--plots", tmp_path / "fig", "--only-submitted") == 0
    m = json.loads(out.read_text())
    assert list(m["levels"]) == ["2"] and m["skipped_other_levels"] == len(rel.records("test", 4))
    assert m["levels"]["2"]["episodes"] == 1 and m["levels"]["2"]["missing"] == n2 - 1
    assert m["levels"]["2"]["spl"] == 1.0 and (tmp_path / "fig" / "evaluate.png").is_file()
    assert "only submitted episodes are scored (--only-submitted)" in capsys.readouterr().out
    # By default the level's other records are failures.
    assert _cli("--release", rel.root, "--predictions", tmp_path / "p.jsonl", "--level", "2", "--mode", "absolute",
                "--out", out) == 0
    m = json.loads(out.read_text())
    row = m["levels"]["2"]
    assert (row["episodes"], row["submitted"], row["missing"]) == (n2, 1, n2 - 1)
    assert row["spl"] == pytest.approx(1 / n2) and row["success"] == pytest.approx(1 / n2)


def test_missing_episodes_are_failures_unless_only_submitted(rel, tmp_path, capsys):
    recs = [r for k in (1, 2, 3, 4) for r in rel.records("test", k)]
    half = recs[: len(recs) // 2]
    (tmp_path / "p.json").write_text(json.dumps([{"instr_id": r.id, "trajectory": list(r.nodes)} for r in half]))
    out = tmp_path / "m.json"
    assert _cli("--release", rel.root, "--predictions", tmp_path / "p.json", "--out", out) == 0
    printed = capsys.readouterr().out
    assert f"missing: {len(recs) - len(half):,} episodes without a prediction are scored as failures" in printed
    m = json.loads(out.read_text())
    allrow = m["levels"]["all"]
    assert (allrow["episodes"], allrow["submitted"], allrow["missing"]) == (len(recs), len(half), len(recs) - len(half))
    assert allrow["spl"] == pytest.approx(len(half) / len(recs)) and allrow["success"] == allrow["spl"]
    g = env.Graph.read(rel.root)
    left = {r.id: r for r in recs[len(half):]}
    for e in m["per_episode"]:
        if e["id"] in left:
            r = left[e["id"]]
            assert not e["submitted"] and not e["success"] and e["metrics"]["spl"] == 0.0
            assert e["metrics"]["ne_m"] == pytest.approx(float(g.dist_m(r.nodes[0], r.nodes[-1])))
            assert e["metrics"]["steps"] == 0 and e["metrics"]["ndtw"] == 0.0
    assert m["missing"]["scored_as"] == "failure" and m["missing"]["count"] == len(left)
    assert _cli("--release", rel.root, "--predictions", tmp_path / "p.json", "--out", out, "--only-submitted") == 0
    assert "only submitted episodes are scored" in capsys.readouterr().out
    m = json.loads(out.read_text())
    assert m["levels"]["all"]["spl"] == 1.0 and m["levels"]["all"]["episodes"] == len(half)
    assert m["missing"] == {"count": len(left), "scored_as": None, "rule": "left out (--only-submitted)"}


def test_out_json_holds_every_episode(rel, tmp_path):
    recs = [r for k in (1, 2, 3, 4) for r in rel.records("test", k)]
    (tmp_path / "p.json").write_text(json.dumps([{"instr_id": r.id, "trajectory": list(r.nodes)} for r in recs]))
    out = tmp_path / "m.json"
    assert _cli("--release", rel.root, "--predictions", tmp_path / "p.json", "--out", out) == 0
    rows = json.loads(out.read_text())["per_episode"]
    assert [(e["id"], e["level"]) for e in rows] == [(r.id, r.level) for r in recs]
    for e in rows:
        assert set(e) == {"id", "level", "submitted", "success", "metrics"}
        assert set(e["metrics"]) == set(evaluate.METRICS)
        assert e["submitted"] and e["success"] and e["metrics"]["spl"] == 1.0


def test_touchdown_trajectories_of_pano_ids_score_like_node_ids(rel, tmp_path, capsys):
    td = _io.read_jsonl(rel.root / "touchdown" / "test.jsonl")
    (tmp_path / "td.json").write_text(json.dumps([{"instr_id": t["route_id"], "trajectory": t["route_panoids"]}
                                                  for t in td]))
    out = tmp_path / "m.json"
    assert _cli("--release", rel.root, "--predictions", tmp_path / "td.json", "--level", "4", "--out", out) == 0
    row = json.loads(out.read_text())["levels"]["4"]
    assert row["episodes"] == len(td) and row["missing"] == 0 and row["spl"] == 1.0
    # Node ids written as strings, too; an unknown id is named.
    recs = rel.records("test", 4)
    (tmp_path / "s.json").write_text(json.dumps([{"instr_id": r.id, "trajectory": [str(n) for n in r.nodes]}
                                                 for r in recs]))
    assert _cli("--release", rel.root, "--predictions", tmp_path / "s.json", "--level", "4", "--out", out) == 0
    assert json.loads(out.read_text())["levels"]["4"]["spl"] == 1.0
    bad = [{"instr_id": td[0]["route_id"], "trajectory": [td[0]["route_panoids"][0], "no-such-pano"]}]
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert _cli("--release", rel.root, "--predictions", tmp_path / "bad.json", "--level", "4") == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: '{tmp_path / 'bad.json'}' has 1 problem: entry 1 ({td[0]['route_id']!r}): "
                          "trajectory item 2, 'no-such-pano', is neither a node id nor a panorama id")
    assert "\n" not in err


def test_cli_random_baseline_prints_the_paper_beside_it(rel, tmp_path, capsys):
    assert _cli("--release", rel.root, "--split", "all", "--baseline", "random", "--repeats", "3",
                "--out", tmp_path / "r.json") == 0
    printed = capsys.readouterr().out
    assert "paper SPL%" in printed and " 31.05 " in printed and "1986.2" in printed
    m = json.loads((tmp_path / "r.json").read_text())
    assert m["settings"]["seed"] == 0 and m["levels"]["1"]["repeats"] == 3
    assert "spl" in m["levels"]["1"]["sd_over_repeats"]
    assert m["paper_random"]["4"]["spl"] == 0.0288


def test_cli_bad_predictions_exit_2_with_one_line(rel, tmp_path, capsys):
    r = rel.records("test")[0]
    (tmp_path / "bad.json").write_text(json.dumps([{"instr_id": "nope", "trajectory": [1]},
                                                   {"instr_id": r.id, "trajectory": [r.nodes[1]]}]))
    assert _cli("--release", rel.root, "--predictions", tmp_path / "bad.json") == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"error: '{tmp_path / 'bad.json'}' has 2 problems: entry 1: instr_id 'nope' is not a record of "
                   f"this split; entry 2 ({r.id!r}): the trajectory starts at node {r.nodes[1]}, not at the start "
                   f"node {r.nodes[0]}.")
    assert _cli("--release", rel.root, "--baseline", "oracle", "--threshold", "0") == 2
    assert capsys.readouterr().err.strip() == ("error: Evaluation settings: --threshold must be a positive number "
                                               "of metres, got 0.0.")


def test_the_old_stage_name_still_works(rel, tmp_path):
    assert main(["-q", "eval", "--release", str(rel.root), "--baseline", "oracle", "--level", "4"]) == 0


# ---------------------------------------------------------------- the docs


def _json_blocks(text: str) -> list[str]:
    return [b.split("```", 1)[0] for b in text.split("```json")[1:]]


def test_the_docs_examples_have_the_shapes_a_release_writes(rel, tmp_path):
    import re

    from annotation_ui.importer import new_id
    from pipeline._touchdown import panoid_nodes

    doc = (ROOT / "docs" / "EVALUATION.md").read_text(encoding="utf-8")
    preds, row = (json.loads(b) for b in _json_blocks(doc.split("## Predictions", 1)[1])[:2])
    # Full-route ids: the app writes description_id = "desc-" + the assignment id, made by importer.new_id("a").
    assert 'f"desc-{sub.assignment_id}"' in (ROOT / "annotation_ui" / "export.py").read_text(encoding="utf-8")
    app_id = re.sub(r"[0-9a-f]", "h", "desc-" + new_id("a"))
    for e in preds:
        assert set(e) == {"instr_id", "trajectory"}
        full, _, sub = e["instr_id"].partition("/")
        assert re.sub(r"[0-9a-f]", "h", full) == app_id
        if sub:  # a sub-route id: the same suffix the release gives its first test route's sub-routes
            k, j = map(int, re.fullmatch(r"L(\d)-(\d)", sub).groups())
            first = rel.records("test")[0]
            assert any(r.id == f"{first.id}/L{k}-{j}" and r.first_segment == j for r in rel.records("test", k))
    # Panorama ids in trajectories: the shapes the release's panoids and pano ids have.
    shapes = {re.sub(r"\d+", "N", p) for p in panoid_nodes(rel.root)}
    named = [x for e in preds for x in e["trajectory"] if isinstance(x, str)]
    assert named and all(re.sub(r"\d+", "N", x) in shapes for x in named)
    # The per-episode row: the fields --out writes.
    recs = rel.records("test", 2)[:1]
    (tmp_path / "p.json").write_text(json.dumps([{"instr_id": r.id, "trajectory": list(r.nodes)} for r in recs]))
    report = evaluate.evaluate_release(rel, predictions=tmp_path / "p.json", levels=("2",), sweeps=False)
    written = report["per_episode"][0]
    assert set(row) == set(written) and set(row["metrics"]) == set(written["metrics"])
    assert {k for k, v in row["metrics"].items() if isinstance(v, bool)} == {"truncated"}
