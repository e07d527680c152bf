"""The simulated describer: facts from a small synthetic graph, no street names, determinism, the writer."""

from __future__ import annotations

import json
import re

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
from shapely.geometry import Point, Polygon

from annotation_ui.simulated import __main__ as simulate
from annotation_ui.simulated.describer import colour_word, describe_route, metres
from annotation_ui.simulated.runner import simulated_records
from annotation_ui.simulated.wording import TYPOS, WorkerStyle, worker_seed

LAT0, LON0 = 60.17, 24.94
M_LAT = 1 / 111_195.0
M_LON = 1 / (111_195.0 * np.cos(np.radians(LAT0)))


def _ll(x_m: float, y_m: float) -> tuple[float, float]:
    return LAT0 + y_m * M_LAT, LON0 + x_m * M_LON


@pytest.fixture
def graph_dir(tmp_path):
    """An L-shaped street: 40 nodes north along Testikatu (10 m apart), then 30 nodes east along Mallitie.

    Intersections every 100 m; a named café near the corner, a red building near the
    top, a POI whose name is a street name (must never be used), a tagless building.
    """
    g = tmp_path / "graph"
    g.mkdir()
    pts = [(0.0, 10.0 * i) for i in range(40)] + [(10.0 * j, 390.0) for j in range(1, 31)]
    lat, lon = zip(*(_ll(x, y) for x, y in pts))
    n = len(pts)
    inter = np.zeros(n, bool)
    inter[[10, 20, 30, 39, 49, 59]] = True
    pd.DataFrame({"node_id": np.arange(n), "lat": lat, "lon": lon, "is_intersection": inter,
                  "out_bearings": [[0.0]] * n, "degree": np.where(inter, 4, 2),
                  "osm_id": np.arange(n)}).to_parquet(g / "nodes.parquet")
    u = np.arange(n - 1)
    pd.DataFrame({"u": u, "v": u + 1, "length_m": 10.0, "bearing_deg": np.where(u < 39, 0.0, 90.0), "way_id": 1,
                  "highway": "residential",
                  "name": np.where(u < 39, "Testikatu", "Mallitie")}).to_parquet(g / "edges.parquet")

    def poly(x, y, w=12):
        return Polygon([_ll(x, y)[::-1], _ll(x + w, y)[::-1], _ll(x + w, y + w)[::-1], _ll(x, y + w)[::-1]])

    pois = gpd.GeoDataFrame({
        "osm_id": [1, 2, 3, 4], "category": ["amenity", "shop", "amenity", "amenity"],
        "kind": ["cafe", "bakery", "restaurant", "bench"],
        "name": ["Kahvila Aalto", "Mallitie Leipomo", "Ravintola Kulma", "Penkki"], "brand": [None] * 4,
        "geometry": [Point(*_ll(15, 395)[::-1]), Point(*_ll(-12, 200)[::-1]), Point(*_ll(300, 380)[::-1]),
                     Point(*_ll(5, 100)[::-1])]}, crs="EPSG:4326")
    pois.to_parquet(g / "pois.parquet")
    blds = gpd.GeoDataFrame({
        "osm_id": [10, 11], "geometry": [poly(8, 290), poly(-25, 95)], "height_m": [24.0, 10.0],
        "height_source": ["height", "default"], "levels": [None, None], "colour": ["#c03030", None],
        "name": [None, None], "building": ["yes", "yes"]}, crs="EPSG:4326")
    blds.to_parquet(g / "buildings.parquet")
    trees = gpd.GeoDataFrame({"osm_id": [], "geometry": []}, geometry="geometry", crs="EPSG:4326")
    trees.to_parquet(g / "trees.parquet")
    return g


@pytest.fixture
def route():
    nodes = list(range(70))
    headings = [0.0] * 39 + [90.0] * 31
    return {"route_id": "syn-0-00000", "nodes": nodes, "headings_deg": headings, "length_m": 690.0}


LANDMARKS = {"route_id": "syn-0-00000", "landmarks": [10, 30, 39],
             "sub_routes": [list(range(0, 11)), list(range(10, 31)), list(range(30, 40)), list(range(39, 70))]}


_UNIT_M = {"m": 1.0, "metres": 1.0, "meters": 1.0, "mtrs": 1.0, "yards": 1 / 1.094, "steps": 1 / 1.35}
_DIST_RE = re.compile(r"(\d+) ?(m|metres|meters|mtrs|yards|steps)\b")


def _metres_in(text: str) -> list[float]:
    """The walked distances a text gives, back in metres."""
    return [int(n) * _UNIT_M[u] for n, u in _DIST_RE.findall(text)]


def test_describes_turns_distances_pois_and_colours(graph_dir, route):
    """What the texts say is what the graph holds, whatever the worker's wording, over many workers."""
    seen = {"cafe": 0, "red": 0, "restaurant": 0, "distances": 0}
    for seed in range(30):
        out = describe_route(route, LANDMARKS, graph_dir, seed=seed)
        assert len(out["landmarks"]) == 4 and len(out["directions"]) == 4
        # Sub-routes 1-3 walk 100, 200 and 90 m straight north; 4 turns right at the corner, then 300 m east.
        for text, walked in zip(out["directions"], (100, 200, 90, 300)):
            for d in _metres_in(text):
                assert 0.6 * walked <= d <= 1.4 * walked, (text, walked)
                seen["distances"] += 1
        d1, d2, d3, d4 = (set(re.findall(r"\w+", t.casefold())) for t in out["directions"])
        assert "right" in d4 and "left" not in d4, out["directions"][3]
        assert not (d1 | d2 | d3) & {"left", "right"}, out["directions"]
        lm1, lm2, lm3, lm4 = out["landmarks"]
        # Only L2 (node 30) stands by the red building; only L3 (the corner, node 39) by the café.
        assert "red" not in (lm1 + lm3 + lm4).casefold()
        seen["red"] += "red" in lm2
        seen["cafe"] += "Kahvila Aalto" in lm3 or "café" in lm3
        # The destination (node 69, x = 300 m) is next to the restaurant.
        seen["restaurant"] += "Ravintola Kulma" in lm4 or "restaurant" in lm4
    assert seen["red"] >= 5 and seen["cafe"] >= 10 and seen["restaurant"] >= 10 and seen["distances"] >= 30, seen


def test_never_uses_street_names(graph_dir, route):
    for seed in range(30):
        out = describe_route(route, LANDMARKS, graph_dir, seed=seed)
        for text in out["landmarks"] + out["directions"]:
            assert "testikatu" not in text.casefold() and "mallitie" not in text.casefold(), text
            assert "Penkki" not in text  # nobody names a bench


def test_deterministic_per_seed_with_variety(graph_dir, route):
    a = describe_route(route, LANDMARKS, graph_dir, seed=7)
    assert a == describe_route(route, LANDMARKS, graph_dir, seed=7)
    variants = {json.dumps(describe_route(route, LANDMARKS, graph_dir, seed=s)) for s in range(10)}
    assert len(variants) == 10
    # Ten workers describing one route: no two write the same long text (curation's duplicate flag).
    texts = [t for s in range(10) for t in describe_route(route, LANDMARKS, graph_dir, seed=s)["landmarks"]]
    long = [" ".join(re.findall(r"\w+", t.lower())) for t in texts if len(re.findall(r"\w+", t)) >= 8]
    assert len(set(long)) >= 0.8 * len(long)


def test_worker_styles_differ_and_typos_are_fixable():
    """Each worker has habits of its own; its typos are ones the offline spell corrector undoes."""
    from pipeline._spell import SymSpellCorrector

    styles = [WorkerStyle.from_seed(worker_seed(0, f"sim-{i:03d}")) for i in range(1, 11)]
    assert len({(s.unit, s.capitalise, s.full_stop, round(s.verbosity, 3)) for s in styles}) == 10
    assert WorkerStyle.from_seed(5) == WorkerStyle.from_seed(5)
    fix = SymSpellCorrector()
    for word, typos in TYPOS.items():
        for typo in typos:
            assert fix.correct(f"go to the {typo} now")[0] == f"go to the {word} now", typo


def test_landmark_positions_without_sub_routes(graph_dir, route):
    out = describe_route(route, {"landmarks": [10, 30, 39]}, graph_dir, seed=0)
    assert out == describe_route(route, LANDMARKS, graph_dir, seed=0)
    with pytest.raises(ValueError, match="needs sub_routes or 3 landmarks"):
        describe_route(route, {"landmarks": [5]}, graph_dir, seed=0)


def test_short_texts_and_trimmed_routes(graph_dir, route):
    for seed in range(10):
        out = describe_route(route, LANDMARKS, graph_dir, seed=seed, max_chars=40)
        assert all(3 <= len(t.split()) and len(t) <= 40 for t in out["landmarks"] + out["directions"]), out
    qual = describe_route(route, {"sub_routes": [[0, 10], [10, 30]]}, graph_dir, seed=0)
    assert len(qual["landmarks"]) == 2 and len(qual["directions"]) == 2
    with pytest.raises(ValueError, match="outside its 70 nodes"):
        describe_route(route, {"sub_routes": [[0, 10], [10, 99]]}, graph_dir, seed=0)


def test_passes_the_apps_text_checks(graph_dir, route):
    from annotation_ui import quality

    pats = quality.street_name_patterns(["Testikatu", "Mallitie"])
    for seed in range(30):
        out = describe_route(route, LANDMARKS, graph_dir, seed=seed)
        fields = [(f"landmark_{k}", f"landmark {k}", t) for k, t in enumerate(out["landmarks"], 1)]
        fields += [(f"direction_{k}", f"part {k}", t) for k, t in enumerate(out["directions"], 1)]
        assert quality.check_texts(fields, max_chars=300, min_words={"landmark": 2, "direction": 2}) == {}
        assert all(quality.mentions_direction(t) for t in out["directions"])
        assert not any(quality.street_names_in(t, pats) for _, _, t in fields)
        texts = [quality.normalise(t) for _, _, t in fields]
        assert len(set(texts)) == len(texts)  # every box its own text (the qualification checks it)


def test_missing_graph(tmp_path, route):
    with pytest.raises(FileNotFoundError, match="run the graph stage first"):
        describe_route(route, LANDMARKS, tmp_path / "nope", seed=0)


@pytest.mark.parametrize("raw, word", [("#ffffff", "white"), ("#FFF", "white"), ("#c03030", "red"), ("gray", "grey"),
                                       ("light_blue", "light blue"), ("brick", None), (None, None), ("", None)])
def test_colour_words(raw, word):
    assert colour_word(raw) == word


@pytest.mark.parametrize("d, text", [(5, "a few metres"), (118, "about 120 metres"), (333, "about 350 metres")])
def test_metres(d, text):
    assert metres(d) == text


def test_records_are_labelled_simulated_and_pending(graph_dir, route):
    recs = simulated_records([route], [LANDMARKS], graph_dir, seed=1, workers_per_route=3)
    assert len(recs) == 3
    assert len({r["assignment_id"] for r in recs}) == 3
    for r in recs:
        assert r["source"] == "simulated" and r["platform"] == "simulated" and r["review"] == "pending"
        assert r["worker_id"].startswith("sim-") and r["paste_events"] == 0 and r["feedback"] is None
        assert set(r) == {"description_id", "assignment_id", "route_id", "worker_id", "platform", "source", "landmarks",
                          "directions", "started_at", "submitted_at", "time_s", "keystrokes", "paste_events", "review",
                          "feedback"}


def test_cli_writes_descriptions(tmp_path, graph_dir, route, capsys):
    region = tmp_path / "syn"
    graph_dir.rename(region / "graph") if region.exists() else (region.mkdir(), graph_dir.rename(region / "graph"))
    (region / "routes.jsonl").write_text(json.dumps(route) + "\n")
    (region / "landmarks.jsonl").write_text(json.dumps(LANDMARKS) + "\n")
    assert simulate.main(["--region", "syn", "--data-dir", str(tmp_path), "--workers-per-route", "2"]) == 0
    lines = (region / "crowd" / "descriptions.jsonl").read_text().splitlines()
    assert len(lines) == 2 and all(json.loads(x)["source"] == "simulated" for x in lines)
    assert simulate.main(["--region", "missing", "--data-dir", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


# -- the simulated crowd over HTTP, against the real app on a real socket -------------------
@pytest.fixture
def live_app(tmp_path):
    """The annotation app on testville (no gold pairs), served by werkzeug on 127.0.0.1."""
    import threading

    from app_helpers import app_config, build_region
    from werkzeug.serving import make_server

    from annotation_ui import create_app
    from annotation_ui.cli import import_and_publish

    data = tmp_path / "data"
    build_region(data, gold=False)
    app = create_app(app_config(tmp_path, DATA_DIR=str(data), TESTING=False, SIMULATED_CROWD=True))
    with app.app_context():
        import_and_publish("testville", publish=True, workers=2)
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield app, f"http://127.0.0.1:{server.server_port}", data
    server.shutdown()
    server.server_close()
    app.extensions["t2n_db"]["engine"].dispose()


def _submissions(app):
    import sqlalchemy as sa

    from annotation_ui import db
    from annotation_ui.models import Submission, Worker

    with app.app_context():
        s = db.session()
        rows = s.execute(sa.select(Submission, Worker).join(Worker, Worker.id == Submission.worker_id)).all()
        out = [(sub.kind, sub.source, w.source, w.external_id, sub.answer, sub.keystrokes, sub.paste_events, sub.review)
               for sub, w in rows]
        s.rollback()
        return out


def test_simulated_crowd_over_http(live_app):
    from app_helpers import SECRET

    from annotation_ui.simulated.runner import run_simulated_crowd

    app, base_url, data = live_app
    steps = []
    summary = run_simulated_crowd(base_url, n_workers=2, seed=3, secret=SECRET, graph_dir=data / "testville" / "graph",
                                  max_tasks={"rank": 3, "describe": 1}, think=steps.append)
    assert summary["errors"] == [], summary
    assert summary["qualified"] == 2
    assert summary["stored"] == {"rank": 6, "describe": 2}
    subs = _submissions(app)
    assert len(subs) == 8
    for kind, source, wsource, ext, answer, keys, pastes, review in subs:
        assert source == "simulated" and wsource == "simulated" and ext.startswith("sim-")
        assert review == "pending"
        if kind == "describe":
            assert len(answer["landmarks"]) == 4 and len(answer["directions"]) == 4
            text = " ".join(answer["landmarks"] + answer["directions"]).casefold()
            for street in ("testikatu", "mannerheimintie", "mallitie", "kaivokatu"):
                assert street not in text
            assert pastes == 0 and keys >= len(text.replace(" ", "")) * 0.5
        else:
            assert answer["winner"] in ("a", "b", "tie")
    # Each route was stepped through node by node, and the worker paused before each rank answer.
    assert steps.count("rank") == 6 and steps.count("step") >= 2 * 15


def test_simulated_worker_refuses_forged_and_sees_no_other_task(live_app):
    from app_helpers import SECRET

    from annotation_ui.platforms import make_invite_token
    from annotation_ui.simulated.client import CrowdHTTPError, SimWorker

    _, base_url, data = live_app
    w = SimWorker(base_url, "sim-900", seed=0, fetch_media=False)
    with pytest.raises(CrowdHTTPError, match="HTTP 403"):
        w.arrive(make_invite_token("sim-900", "not-the-secret"))
    w.arrive(make_invite_token("sim-900", SECRET))
    assert w.qualify()
    assert w.take_task("rank", double_submit=True) == "stored"
    assert (w.replays, w.replay_bad) == (1, 0)
    w.close()
    with pytest.raises(ValueError, match="plain HTTP"):
        SimWorker("https://example.org", "sim-1", seed=0)


def test_crowd_cli_over_http(live_app, monkeypatch, capsys):
    from app_helpers import SECRET

    app, base_url, data = live_app
    monkeypatch.setenv("SECRET_KEY", SECRET)
    rc = simulate.main(["--region", "testville", "--data-dir", str(data), "--base-url", base_url, "--n-workers", "1",
                        "--max-rank", "2", "--max-describe", "1"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["stored"] == {"rank": 2, "describe": 1}
    assert len(_submissions(app)) == 3


def test_load_bench_region_imports_and_anchor_stores_once(tmp_path, monkeypatch):
    """bench/load.py's generated region stays importable, and the anchor app dedupes a replayed submit."""
    import importlib
    import sqlite3
    import threading

    from _paths import ROOT

    from annotation_ui import create_app
    from annotation_ui.cli import import_and_publish

    monkeypatch.syspath_prepend(str(ROOT))
    load = importlib.import_module("bench.load")
    load.make_region(tmp_path / "data", n_pairs=30, n_routes=2, nodes_per_route=9)
    app = create_app({"DATABASE_URL": f"sqlite:///{tmp_path / 'b.db'}", "DATA_DIR": str(tmp_path / "data"),
                      "REGION": "bench", "SECRET_KEY": "x", "INSTANCE_PATH": str(tmp_path / "inst")})
    with app.app_context():
        lines = import_and_publish("bench", publish=True, workers=2)["lines"]
    app.extensions["t2n_db"]["engine"].dispose()
    assert "30 ranking pairs" in lines[0] and "2 routes" in lines[0]

    anchor = importlib.import_module("bench._anchor_app")
    db = tmp_path / "anchor.db"
    anchor.init_db(str(db))
    monkeypatch.setenv("ANCHOR_DB", str(db))
    monkeypatch.setattr(anchor, "_local", threading.local())  # a fresh connection per thread
    c = anchor.app.test_client()
    assert c.get("/task/3?worker=w").status_code == 200
    for _ in range(2):  # a double click
        r = c.post("/submit", data={"n": "3", "worker": "w", "key": "w-3", "choice": "left"})
        assert r.status_code == 303 and r.headers["Location"].endswith("/task/4")
    anchor._local.conn.close()
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT COUNT(*) FROM submissions").fetchone()[0] == 1
    conn.close()


def test_crowd_pass_through_the_app_exports_simulated_descriptions(tmp_path, monkeypatch):
    """`make demo`'s crowd pass: a real app on a local port, simulated workers over HTTP, then the export."""
    from app_helpers import REGION, build_region

    data = tmp_path / "data"
    # No gold pairs: testville's random images carry no landmark the simulated rule can see.
    build_region(data, gold=False)
    monkeypatch.setenv("TALK2NAV_DATA", str(data))
    monkeypatch.setenv("ANNOTATION_UI_INSTANCE", str(tmp_path / "instance"))
    monkeypatch.setenv("SECRET_KEY", "test-secret-for-the-crowd-pass")
    monkeypatch.setenv("DATABASE_URL", f"sqlite:///{tmp_path / 'app.db'}")
    monkeypatch.setenv("REGION", REGION)
    out = tmp_path / "crowd"
    rc = simulate.main(["--region", REGION, "--data-dir", str(data), "--through-app", "--out", str(out),
                        "--n-workers", "4"])
    assert rc == 0
    recs = [json.loads(line) for line in (out / "descriptions.jsonl").read_text().splitlines()]
    routes = [json.loads(line) for line in (data / REGION / "landmarks.jsonl").read_text().splitlines()]
    assert recs and {r["route_id"] for r in recs} <= {r["route_id"] for r in routes}
    assert all(r["source"] == "simulated" and r["worker_id"].startswith("sim-") for r in recs)
    assert all(len(r["landmarks"]) == 4 and len(r["directions"]) == 4 for r in recs)
    # One stored submission per assignment, even though the pass ran through HTTP.
    assert len({r["assignment_id"] for r in recs}) == len(recs)
    assert not list(out.glob(".*tmp*"))


# -- the bundled Helsinki extract, against the paper and the app's checks ------------------------
#: Talk2Nav section 3.2.2 ("Statistics") and Table 1: mean words per landmark, local directional
#: and navigational description.
PAPER_WORDS = {"landmark": 8.0, "directional": 7.2, "navigational": 68.8}


@pytest.fixture(scope="module")
def helsinki(tmp_path_factory):
    """The bundled Helsinki graph, 40 routes on it, and their landmarks.

    The landmarks are the stage's own selector with the paper's weights; no panoramas are
    rendered here, so the ranker's f3 is stood in for by a fixed random score per node.
    """
    import pyrosm

    from core.geo import haversine_m
    from pipeline.config import RoutesConfig, load_region
    from pipeline.graph import CityGraph, graph_from_osm, write_graph
    from pipeline.landmarks import LandmarksConfig, Skip, select_landmarks
    from pipeline.osm import load_osm
    from pipeline.routes import sample_routes

    g = tmp_path_factory.mktemp("helsinki-crowd") / "graph"
    ext = load_osm(pyrosm.get_data("helsinki_pbf", update=False))
    write_graph(graph_from_osm(ext, load_region("helsinki").network, progress=False), ext, g, region="helsinki")
    routes, _, _ = sample_routes(CityGraph.read(g), 40, settings=RoutesConfig(seed=3, max_length_m=1600.0),
                                 region="helsinki", progress=False)
    nodes = pd.read_parquet(g / "nodes.parquet").sort_values("node_id")
    lat, lon, inter = nodes["lat"].to_numpy(), nodes["lon"].to_numpy(), nodes["is_intersection"].to_numpy()
    score = np.random.default_rng(0).normal(size=len(nodes))
    marks = []
    for r in routes:
        ns = np.asarray(r["nodes"])
        cum = np.concatenate([[0.0], np.cumsum(haversine_m(lat[ns[:-1]], lon[ns[:-1]], lat[ns[1:]], lon[ns[1:]]))])
        ids = [f"n{n}" for n in ns]
        rec = select_landmarks(r["route_id"], ns.tolist(), ids, cum, inter[ns], {f"n{n}": score[n] for n in ns},
                               LandmarksConfig())
        if not isinstance(rec, Skip):
            marks.append({"route_id": r["route_id"], "landmarks": rec["landmarks"], "sub_routes": rec["sub_routes"]})
    assert len(marks) >= 30
    return g, routes, marks


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_helsinki_text_reads_like_the_papers(helsinki, seed):
    """Lengths within the paper's +-25 %, few cross-worker duplicates, no guideline flags, as curation sees them."""
    from pipeline._spell import SymSpellCorrector, protected_vocabulary
    from pipeline._stats import release_stats
    from pipeline.curate import CurateConfig, curate_descriptions, region_names

    g, routes, marks = helsinki
    records = simulated_records(routes, marks, g, seed=seed, workers_per_route=3, n_workers=10)
    streets, names = region_names(g)
    protected = protected_vocabulary(names)
    curated = curate_descriptions(records, streets=streets, protected=protected,
                                  corrector=SymSpellCorrector(protected), config=CurateConfig(), progress=False)
    lengths = release_stats([{"route_id": r["route_id"], "pano_ids": [], "instruction": r["instruction"],
                              "segments": r["instruction"]["segments"]} for r in curated])["lengths"]
    for kind, paper in PAPER_WORDS.items():
        assert 0.75 * paper <= np.mean(lengths[kind]) <= 1.25 * paper, (kind, np.mean(lengths[kind]))
    flagged = {k: sum(any(f["flag"] == k for f in r["flags"]) for r in curated)
               for k in ("duplicate", "street_name", "empty", "short", "non_english")}
    assert flagged["duplicate"] < 0.1 * len(curated), flagged
    assert flagged["street_name"] == flagged["empty"] == flagged["short"] == 0, flagged
    assert flagged["non_english"] <= 0.05 * len(curated), flagged
    assert all(r["source"] == "simulated" and r["platform"] == "simulated" for r in curated)


def test_helsinki_qualification_route_passes_the_reference_rules(helsinki):
    """Every simulated worker's qualification description passes the app's rules (the gold pairs aside)."""
    from annotation_ui import quality
    from annotation_ui.importer import street_names_from_edges
    from annotation_ui.qualification import qualification_reasons

    g, routes, marks = helsinki
    patterns = quality.street_name_patterns(street_names_from_edges(pd.read_parquet(g / "edges.parquet")))
    by_id = {r["route_id"]: r for r in routes}
    for rec in sorted(marks, key=lambda m: by_id[m["route_id"]]["length_m"])[:3]:  # the app's: the shortest
        route = by_id[rec["route_id"]]
        end = rec["sub_routes"][1][-1]
        qual = {"route_id": route["route_id"] + ":qual", "nodes": route["nodes"][: end + 1],
                "headings_deg": route["headings_deg"][: end + 1]}
        for seed in range(3):
            for i in range(1, 11):
                answer = describe_route(qual, {"sub_routes": rec["sub_routes"][:2]}, g,
                                        seed=worker_seed(seed, f"sim-{i:03d}"))
                assert qualification_reasons(answer, patterns, min_words=3) == [], answer
