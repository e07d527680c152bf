"""The landmarks stage: f2 distances, per-route selection, the CLI end to end, and bad input."""

from __future__ import annotations

import itertools
import json
import sys
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from core.geo import LocalProjection, haversine_m
from pipeline import landmarks
from pipeline.__main__ import main
from pipeline.landmarks import (
    LandmarksConfig,
    distance_to_intersection_ahead,
    f3_normalise,
    objective_from_record,
    select_landmarks,
)

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts" / "landmarks"

# ---------------------------------------------------------------------------
# A small hand-made city: a straight main street of 80 nodes 10 m apart (west to
# east), with a side street north at main nodes 20, 45 and 60, which makes those
# three nodes intersections (three distinct neighbours).

MAIN = 80
SIDE_AT = (20, 45, 60)


def _graph(tmp: Path) -> Path:
    proj = LocalProjection(60.17, 24.94)
    xs = [float(10 * i) for i in range(MAIN)] + [float(10 * i) for i in SIDE_AT]
    ys = [0.0] * MAIN + [40.0] * len(SIDE_AT)
    lat, lon = proj.to_latlon(np.array(xs), np.array(ys))
    n = len(xs)
    pairs = [(i, i + 1) for i in range(MAIN - 1)] + [(at, MAIN + k) for k, at in enumerate(SIDE_AT)]
    pairs += [(v, u) for u, v in pairs]
    u = np.array([p[0] for p in pairs])
    v = np.array([p[1] for p in pairs])
    deg = np.bincount(np.concatenate([u, v]), minlength=n) // 2
    nodes = pd.DataFrame({
        "node_id": np.arange(n, dtype=np.int64), "lat": lat, "lon": lon,
        "is_intersection": deg >= 3, "degree": deg, "osm_id": np.full(n, -1, dtype=np.int64),
    })
    edges = pd.DataFrame({
        "u": u.astype(np.int64), "v": v.astype(np.int64),
        "length_m": haversine_m(lat[u], lon[u], lat[v], lon[v]),
        "bearing_deg": 0.0, "way_id": 1, "highway": "residential", "name": "",
    })
    g = tmp / "graph"
    g.mkdir(parents=True)
    nodes.to_parquet(g / "nodes.parquet", index=False)
    edges.to_parquet(g / "edges.parquet", index=False)
    return g


def _route(rid, nodes):
    return {"route_id": rid, "nodes": nodes, "length_m": 10.0 * (len(nodes) - 1),
            "headings_deg": [90.0] * len(nodes), "source_cluster": 0, "dest_cluster": 1,
            "n_intersections": 3, "seed": 0}


def _score(node: int) -> float:
    return float(np.sin(0.7 * node) + 0.01 * node)


@pytest.fixture
def city(tmp_path):
    """Graph, routes, panos (every main node has a view except 30..34) and a scores CSV."""
    graph = _graph(tmp_path)
    east = list(range(MAIN))
    routes = [
        _route("fx-0-0", east),
        _route("fx-0-1", east[::-1]),
        _route("fx-0-2", east[:12]),  # 110 m: cannot hold four gaps of 60 m
        _route("fx-0-3", [MAIN, 20, 21, 22]),  # in from the side street; no imagery at all
    ]
    (tmp_path / "routes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in routes))
    panos = tmp_path / "panos"
    (panos / "views").mkdir(parents=True)
    rows = []
    rng = np.random.default_rng(0)
    for node in range(MAIN):
        if 30 <= node <= 34:
            continue
        pid = f"render-{node}-h090"
        rel = f"views/{pid}_front.png"
        colour = rng.integers(0, 255, 3).astype(np.uint8)
        Image.fromarray(np.tile(colour, (48, 64, 1))).save(panos / rel)
        rows.append({"pano_id": pid, "source_pano_id": pid, "node_id": node, "heading_deg": 90.0,
                     "path": rel, "view_front": rel, "provider": "render"})
    index = pd.DataFrame(rows)
    index.to_parquet(panos / "index.parquet", index=False)
    have = set(index["node_id"])
    seqs = [{"route_id": r["route_id"], "nodes": r["nodes"],
             "pano_ids": [f"render-{n}-h090" if n in have else None for n in r["nodes"]]} for r in routes]
    seqs[3]["pano_ids"] = [None, None, None, None]
    (panos / "sequences.jsonl").write_text("".join(json.dumps(s) + "\n" for s in seqs))
    scores = tmp_path / "scores.csv"
    index.assign(score=index["node_id"].map(_score))[["pano_id", "score"]].to_csv(scores, index=False)
    region = tmp_path / "fixture.toml"
    region.write_text('[region]\nname = "fixture"\n\n[landmarks]\nweights = [1.0, 1.0, 3.0]\n'
                      "sigma_m = 15.0\nmin_gap_m = 60.0\n")
    return types.SimpleNamespace(root=tmp_path, graph=graph, routes=tmp_path / "routes.jsonl", panos=panos,
                                 scores=scores, region=region, out=tmp_path / "out" / "landmarks.jsonl")


def _argv(city, *extra):
    return ["-q", "landmarks", "--region", str(city.region), "--graph", str(city.graph), "--routes", str(city.routes),
            "--panos", str(city.panos), "--out", str(city.out), *extra]


def _read(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


# ---------------------------------------------------------------------------
# f2 and normalisation


def test_distance_to_intersection_ahead_by_hand():
    # positions 0..7 at 0, 10, 25, 40, 50, 70, 80, 100 m; an intersection at position 3.
    cum = np.array([0.0, 10.0, 25.0, 40.0, 50.0, 70.0, 80.0, 100.0])
    is_int = np.array([0, 0, 0, 1, 0, 0, 0, 0], dtype=bool)
    d = distance_to_intersection_ahead(cum, is_int)
    # before it: 40 - x; at it: 0; after it only the destination (100 m) lies ahead
    assert d.tolist() == [40.0, 30.0, 15.0, 0.0, 50.0, 30.0, 20.0, 0.0]
    # the paper's 1/(d + sigma), scaled by sigma = 15 m
    f2n = 15.0 / (d + 15.0)
    assert f2n[3] == 1.0 and f2n[2] == 0.5 and f2n[1] == pytest.approx(15 / 45)


def test_f2_of_a_selected_route_by_hand():
    # 9 positions, 50 m apart (400 m); an intersection at position 5 (250 m).
    cum = np.arange(9) * 50.0
    is_int = np.zeros(9, dtype=bool)
    is_int[5] = True
    pano_ids = [f"p{i}" for i in range(9)]
    score_of = {p: 0.0 for p in pano_ids}  # equal scores: f3_norm 0.5 for all
    cfg = LandmarksConfig(weights=(0.0, 1.0, 0.0), sigma_m=15.0, min_gap_m=50.0)
    rec = select_landmarks("r", list(range(9)), pano_ids, cum, is_int, score_of, cfg)
    d = {c["position"]: c["d_m"] for c in rec["candidates"]}
    # before the intersection: metres to it; beyond it only the destination (400 m) is ahead
    assert d == {1: 200.0, 2: 150.0, 3: 100.0, 4: 50.0, 5: 0.0, 6: 100.0, 7: 50.0}
    # only f2 counts: the intersection itself (1) and the two 50 m short of an end (15/65)
    assert rec["landmarks"] == [4, 5, 7]
    assert rec["f2"] == pytest.approx((15 / 65 + 1.0 + 15 / 65) / 3)
    assert rec["f2_raw"] == pytest.approx((1 / 65 + 1 / 15 + 1 / 65) / 3)
    assert rec["f3"] == 0.5
    assert rec["objective"] == pytest.approx(rec["f2"])
    assert rec["sub_routes"] == [[0, 1, 2, 3, 4], [4, 5], [5, 6, 7], [7, 8]]


def test_f3_normalise():
    assert f3_normalise([2.0, 4.0, 3.0]).tolist() == [0.0, 1.0, 0.5]
    assert f3_normalise([7.0, 7.0]).tolist() == [0.5, 0.5]


# ---------------------------------------------------------------------------
# The stage end to end


def test_cli_end_to_end(city):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    assert main(_argv(city, "--scores", str(city.scores), "--plots", "2")) == 0
    recs = _read(city.out)
    skipped = {r["route_id"]: r["reason"] for r in _read(city.out.with_name("landmarks_skipped.jsonl"))}
    assert [r["route_id"] for r in recs] == ["fx-0-0", "fx-0-1"]
    assert skipped == {"fx-0-2": "min_gap_infeasible", "fx-0-3": "too_few_views"}

    edges = pd.read_parquet(city.graph / "edges.parquet")
    length_of = {(u, v): w for u, v, w in zip(edges["u"], edges["v"], edges["length_m"])}
    is_int = pd.read_parquet(city.graph / "nodes.parquet")["is_intersection"].to_numpy()
    for rec in recs:
        nodes = rec["nodes"]
        # audit from the record and the graph only: distances, d, admissibility, optimality
        cum = np.concatenate(([0.0], np.cumsum([length_of[(u, v)] for u, v in zip(nodes, nodes[1:])])))
        assert np.allclose(cum, rec["cum_m"])
        assert rec["f1_scale"] == pytest.approx(cum[-1] / 4)
        positions = [c["position"] for c in rec["candidates"]]
        assert all(rec["pano_ids"][p] is not None for p in positions)
        assert 0 not in positions and len(nodes) - 1 not in positions
        for c in rec["candidates"]:
            ahead = [q for q in range(c["position"], len(nodes)) if is_int[nodes[q]] or q == len(nodes) - 1]
            assert c["d_m"] == pytest.approx(cum[ahead[0]] - cum[c["position"]])
            assert c["f2_norm"] == pytest.approx(15.0 / (c["d_m"] + 15.0))
            assert c["score"] == pytest.approx(_score(nodes[c["position"]]))
        assert min(c["f3_norm"] for c in rec["candidates"]) == 0.0
        assert max(c["f3_norm"] for c in rec["candidates"]) == 1.0
        best = max(objective_from_record(rec, list(t)) for t in itertools.combinations(positions, 3))
        assert rec["objective"] == pytest.approx(objective_from_record(rec, rec["landmarks"]), abs=1e-12)
        assert rec["objective"] == pytest.approx(best, abs=1e-9)
        w1, w2, w3 = rec["weights"]
        assert rec["objective"] == pytest.approx(w1 * rec["f1"] + w2 * rec["f2"] + w3 * rec["f3"])
        assert min(rec["gaps_m"]) >= rec["min_gap_m"] == 60.0
        lm = rec["landmarks"]
        assert lm == sorted(lm) and len(lm) == 3
        subs = rec["sub_routes"]
        assert [s[0] for s in subs] == [0, *lm] and [s[-1] for s in subs] == [*lm, len(nodes) - 1]
        assert all(s == list(range(s[0], s[-1] + 1)) for s in subs)
        assert rec["solver"] == "exact"
    pngs = sorted((city.out.parent / "landmark_plots").glob("*.png"))
    assert [p.stem for p in pngs] == ["fx-0-0", "fx-0-1"]
    for p in pngs:
        with Image.open(p) as im:
            assert im.size[0] > 800 and im.size[1] > 600
        (ARTIFACTS / p.name).write_bytes(p.read_bytes())


def test_greedy_solver_and_overrides(city):
    assert main(_argv(city, "--scores", str(city.scores), "--solver", "greedy", "--min-gap-m", "100",
                      "--plots", "0")) == 0
    recs = _read(city.out)
    assert {r["solver"] for r in recs} == {"greedy"}
    assert all(r["min_gap_m"] == 100.0 and min(r["gaps_m"]) >= 100.0 for r in recs)
    assert not (city.out.parent / "landmark_plots").exists()


def test_same_input_same_output(city):
    assert main(_argv(city, "--scores", str(city.scores), "--plots", "0")) == 0
    first = city.out.read_bytes()
    assert main(_argv(city, "--scores", str(city.scores), "--plots", "0")) == 0
    assert city.out.read_bytes() == first


def test_parquet_scores_and_ranker_scores(city, monkeypatch):
    df = pd.read_csv(city.scores)
    pq = city.root / "scores.parquet"
    df.to_parquet(pq, index=False)
    assert main(_argv(city, "--scores", str(pq), "--plots", "0")) == 0
    from_file = _read(city.out)

    # the current ranker: ranking.score.scores_for(panos_dir, ranker_dir)
    ranker = city.root / "ranker"
    ranker.mkdir()
    (ranker / "model.pt").write_bytes(b"stand-in")
    calls = []
    fake = types.ModuleType("ranking.score")
    fake.scores_for = lambda panos_dir, ranker_dir: calls.append((panos_dir, ranker_dir)) or df.copy()
    monkeypatch.setitem(sys.modules, "ranking.score", fake)
    assert main(_argv(city, "--ranker", str(ranker), "--plots", "0")) == 0
    assert calls == [(city.panos, ranker)]
    assert _read(city.out) == from_file


# ---------------------------------------------------------------------------
# Bad input: a clear one-line message, exit status 2, nothing written


def _fails(city, capsys, argv, *needles):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err
    for needle in needles:
        assert needle in err
    assert not city.out.exists()
    return err


def test_missing_ranker(city, capsys):
    _fails(city, capsys, _argv(city, "--ranker", str(city.root / "nope")), "No trained ranker", "make ranker",
           "--scores")


def test_routes_without_views(city, capsys):
    seqs = _read(city.panos / "sequences.jsonl")
    for s in seqs:
        s["pano_ids"] = [None] * len(s["nodes"])
    (city.panos / "sequences.jsonl").write_text("".join(json.dumps(s) + "\n" for s in seqs))
    _fails(city, capsys, _argv(city, "--scores", str(city.scores)), "None of the 4 routes", "has a view",
           "panos stage")


def test_unknown_pano_ids_in_scores(city, capsys):
    df = pd.read_csv(city.scores)
    df.loc[len(df)] = ["mapillary-123", 0.5]
    df.to_csv(city.scores, index=False)
    _fails(city, capsys, _argv(city, "--scores", str(city.scores)), "names 1 pano id(s) that are not in",
           "'mapillary-123'")


@pytest.mark.parametrize(("content", "needle"), [
    ("pano_id,value\nrender-1-h090,1\n", "lacks column(s) ['score']"),
    ("pano_id,score\nrender-1-h090,high\n", "missing or not finite"),
    ("pano_id,score\nrender-1-h090,1\nrender-1-h090,2\n", "repeat a pano_id"),
    ("pano_id,score\nrender-1-h090,1\n", "has no score for"),
])
def test_bad_scores_file(city, capsys, content, needle):
    city.scores.write_text(content)
    _fails(city, capsys, _argv(city, "--scores", str(city.scores)), needle)


def test_scores_file_of_unknown_format(city, capsys):
    bad = city.root / "scores.txt"
    bad.write_text("x")
    _fails(city, capsys, _argv(city, "--scores", str(bad)), "must end in .parquet or .csv")


def test_stale_sequences(city, capsys):
    seqs = _read(city.panos / "sequences.jsonl")
    seqs[0]["nodes"] = seqs[0]["nodes"][:-1]
    (city.panos / "sequences.jsonl").write_text("".join(json.dumps(s) + "\n" for s in seqs))
    _fails(city, capsys, _argv(city, "--scores", str(city.scores)), "'fx-0-0' has different nodes")


def test_route_off_the_graph(city, capsys):
    routes = _read(city.routes)
    routes[0]["nodes"] = [0, 2, 3]
    city.routes.write_text("".join(json.dumps(r) + "\n" for r in routes))
    seqs = _read(city.panos / "sequences.jsonl")
    seqs[0]["nodes"], seqs[0]["pano_ids"] = [0, 2, 3], [None, "render-2-h090", None]
    (city.panos / "sequences.jsonl").write_text("".join(json.dumps(s) + "\n" for s in seqs))
    _fails(city, capsys, _argv(city, "--scores", str(city.scores)), "from node 0 to 2, which is not an edge")


def test_no_route_can_hold_landmarks(city, capsys):
    _fails(city, capsys, _argv(city, "--scores", str(city.scores), "--min-gap-m", "500"), "No route of 4",
           "min_gap_infeasible 3, too_few_views 1", "lower --min-gap-m")


@pytest.mark.parametrize(("toml", "needle"), [
    ("weights = [1.0, 1.0]", "weights must be three numbers"),
    ("weights = [1.0, -1.0, 3.0]", "non-negative"),
    ("sigma_m = 0.0", "sigma_m must be positive"),
    ("solver = 'magic'", "solver must be 'exact' or 'greedy'"),
    ("min_gap = 3.0", "unknown setting 'min_gap'"),
])
def test_bad_config(city, capsys, toml, needle):
    city.region.write_text(f'[region]\nname = "fixture"\n[landmarks]\n{toml}\n')
    _fails(city, capsys, _argv(city, "--scores", str(city.scores)), needle)


def test_missing_graph(city, capsys):
    _fails(city, capsys, _argv(city, "--scores", str(city.scores), "--graph", str(city.root / "nograph")),
           "nodes.parquet' does not exist", "make graph")


def test_help_is_light():
    # the stage's CLI module (what --help imports) must not pull in numba, matplotlib or the solvers
    import subprocess

    code = ("import sys, pipeline.cli.landmarks; "
            "print(any(m in sys.modules for m in ('numba', 'matplotlib', 'pipeline._select')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    assert landmarks.N_LANDMARKS == 3


def test_greedy_stuck_is_its_own_skip_reason():
    # 400 m, candidates at 100, 150, 200 and 300 m; the best-looking view at 150 m
    # blocks both neighbours at a 100 m gap, while 100-200-300 is admissible.
    cum = np.arange(9) * 50.0
    pano_ids = [None, None, "a", "b", "c", None, "d", None, None]
    score_of = {"a": 0.0, "b": 10.0, "c": 0.0, "d": 1.0}
    is_int = np.zeros(9, dtype=bool)
    greedy = LandmarksConfig(min_gap_m=100.0, solver="greedy")
    got = select_landmarks("r", list(range(9)), pano_ids, cum, is_int, score_of, greedy)
    assert got == landmarks.Skip("r", "greedy_stuck",
                                 "greedy found no admissible third landmark; the exact solver would")
    exact = select_landmarks("r", list(range(9)), pano_ids, cum, is_int, score_of, LandmarksConfig(min_gap_m=100.0))
    assert exact["landmarks"] == [2, 4, 6] and exact["gaps_m"] == [100.0] * 4
