"""Preference-task sampling: admissibility, balance, determinism, the task format, bad input."""

import json
from collections import Counter

import numpy as np
import pandas as pd
import pytest

from core.geo import haversine_m
from pipeline.__main__ import main
from ranking._errors import TooFewImagesError
from ranking._synthetic import make_synthetic_panos
from ranking.pairs import CRITERIA, PairsConfig, sample_pairs

TASK_FIELDS = {"pair_id", "image_a", "image_b", "path_a", "path_b", "region", "unit", "criteria", "left", "gold"}


@pytest.fixture(scope="module")
def panos(tmp_path_factory):
    return make_synthetic_panos(tmp_path_factory.mktemp("pairs") / "alpha" / "panos",
                                n_routes=4, nodes_per_route=15, size=32, seed=3)


@pytest.fixture(scope="module")
def panos_b(tmp_path_factory):
    return make_synthetic_panos(tmp_path_factory.mktemp("pairs_b") / "beta" / "panos",
                                n_routes=2, nodes_per_route=15, size=32, seed=4)


def _positions(panos):
    pos = {}
    for line in (panos / "sequences.jsonl").read_text().splitlines():
        seq = json.loads(line)
        for k, node in enumerate(seq["nodes"]):
            pos.setdefault(node, []).append((seq["route_id"], k))
    return pos


def test_pairs_are_admissible_unique_and_balanced(panos):
    cfg = PairsConfig(n=301, seed=1)
    recs, summary = sample_pairs([panos], cfg=cfg)
    assert len(recs) == 301 and summary["n_images"] == 60
    assert all(set(r) == TASK_FIELDS for r in recs)
    index = pd.read_parquet(panos / "index.parquet").set_index("pano_id")
    pos = _positions(panos)
    unordered = set()
    for r in recs:
        a, b = index.loc[r["image_a"]], index.loc[r["image_b"]]
        assert a.node_id != b.node_id
        assert haversine_m(a.lat, a.lon, b.lat, b.lon) >= cfg.min_distance_m
        for ra, ka in pos[a.node_id]:
            for rb, kb in pos[b.node_id]:
                assert ra != rb or abs(ka - kb) > cfg.min_route_gap
        assert r["path_a"] == a.view_front and r["path_b"] == b.view_front
        assert (panos / r["path_a"]).is_file()
        assert r["criteria"] == list(CRITERIA) and r["unit"] == "front" and r["region"] == "alpha"
        assert r["gold"] is None
        unordered.add(frozenset((r["image_a"], r["image_b"])))
    assert len(unordered) == len(recs)
    assert len({r["pair_id"] for r in recs}) == len(recs)
    left = Counter(r["left"] for r in recs)
    assert abs(left["a"] - left["b"]) <= 1 and set(left) == {"a", "b"}
    # Image a is a coin flip, not always the lower row.
    assert 0.3 < np.mean([r["image_a"] < r["image_b"] for r in recs]) < 0.7


def test_same_seed_same_tasks_other_seed_other_tasks(panos):
    a, _ = sample_pairs([panos], cfg=PairsConfig(n=50, seed=7))
    b, _ = sample_pairs([panos], cfg=PairsConfig(n=50, seed=7))
    c, _ = sample_pairs([panos], cfg=PairsConfig(n=50, seed=8))
    assert a == b and a != c


def test_panorama_unit_serves_the_panorama(panos):
    recs, _ = sample_pairs([panos], cfg=PairsConfig(n=10, unit="panorama"))
    index = pd.read_parquet(panos / "index.parquet").set_index("pano_id")
    assert all(r["unit"] == "panorama" and r["path_a"] == index.loc[r["image_a"], "path"] for r in recs)


def test_several_regions_split_by_their_pair_counts(panos, panos_b):
    recs, summary = sample_pairs([panos, panos_b], cfg=PairsConfig(n=100))
    by = Counter(r["region"] for r in recs)
    # 60 and 30 images: 1,770 and 435 within-region pairs -> 80 and 20 of 100.
    assert by == {"alpha": 80, "beta": 20}
    assert summary["regions"] == {"alpha": 60, "beta": 30}


@pytest.mark.parametrize("n, message", [
    (5000, "60 images in 1 region(s) (alpha: 60) make at most 1,770 pairs, fewer than the 5,000 asked"),
    (1700, "Region 'alpha' has 60 images and only 1,"),
    (0, "--n must be at least 1, got 0."),
])
def test_too_few_images_is_a_clear_error(panos, n, message):
    with pytest.raises(TooFewImagesError, match=None) as e:
        sample_pairs([panos], cfg=PairsConfig(n=n))
    assert message in str(e.value)


def test_cli_writes_tasks_and_bad_input_exits_2(panos, tmp_path, capsys):
    out = tmp_path / "pairs" / "tasks.jsonl"
    assert main(["-q", "pairs", "--panos", str(panos), "--out", str(out), "--n", "20", "--seed", "2"]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 20 and json.loads(lines[0])["region"] == "alpha"
    bad = tmp_path / "bad.jsonl"
    assert main(["-q", "pairs", "--panos", str(tmp_path / "nowhere"), "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: No panorama index at") and err.count("\n") == 1
    assert not bad.exists()


# -- gold pairs ----------------------------------------------------------------------------
def _ahead(lat, lon, heading_deg, d_m):
    h = np.radians(heading_deg)
    return lat + d_m * np.cos(h) / 111_320.0, lon + d_m * np.sin(h) / (111_320.0 * np.cos(np.radians(lat)))


@pytest.fixture(scope="module")
def panos_with_pois(tmp_path_factory):
    """Synthetic panos plus a graph/pois.parquet: named shops 10 m ahead of six views, one nameless POI."""
    import geopandas as gpd
    from shapely.geometry import Point

    panos = make_synthetic_panos(tmp_path_factory.mktemp("gold") / "gamma" / "panos",
                                 n_routes=4, nodes_per_route=15, size=32, seed=5)
    index = pd.read_parquet(panos / "index.parquet")
    shops = index.iloc[[2, 12, 22, 32, 42, 52]]
    pts = [Point(*_ahead(r.lat, r.lon, r.heading_deg, 10.0)[::-1]) for r in shops.itertuples()]
    names = [f"Shop {k}" for k in range(len(pts))]
    # A nameless POI behind view 7 (outside its front view) must not make it "rich".
    r7 = index.iloc[7]
    pts.append(Point(*_ahead(r7.lat, r7.lon, r7.heading_deg + 180.0, 10.0)[::-1]))
    names.append(None)
    (panos.parent / "graph").mkdir()
    gpd.GeoDataFrame({"osm_id": range(len(pts)), "category": "shop", "kind": "bakery", "name": names,
                      "brand": None}, geometry=pts, crs="EPSG:4326").to_parquet(panos.parent / "graph" / "pois.parquet")
    return panos, set(shops["pano_id"])


def test_osm_gold_pairs_contrast_a_named_shop_with_nothing(panos_with_pois):
    panos, rich_ids = panos_with_pois
    recs, summary = sample_pairs([panos], cfg=PairsConfig(n=100, seed=2, gold_n=4))
    tasks, gold = recs[:100], recs[100:]
    assert summary["n_pairs"] == 100 and summary["n_gold"] == len(gold) == 4
    assert all(r["gold"] is None and "gold_source" not in r for r in tasks)
    import geopandas as gpd

    from core.geo import angle_diff_deg, bearing_deg

    index = pd.read_parquet(panos / "index.parquet").set_index("pano_id")
    pois = gpd.read_parquet(panos.parent / "graph" / "pois.parquet")

    def in_view(pid, radius_m, named_only):
        v = index.loc[pid]
        for p, name in zip(pois.geometry, pois["name"]):
            if named_only and name is None:
                continue
            if (haversine_m(v.lat, v.lon, p.y, p.x) <= radius_m
                    and abs(angle_diff_deg(bearing_deg(v.lat, v.lon, p.y, p.x), v.heading_deg)) <= 45.0):
                return True
        return False

    seen = set()
    for r in gold:
        answer, other = (r["image_a"], r["image_b"]) if r["gold"] == "a" else (r["image_b"], r["image_a"])
        assert r["gold_source"] == "osm"
        assert in_view(answer, 25.0, True) and not in_view(other, 60.0, False)
        assert not {answer, other} & seen
        seen |= {answer, other}
    assert rich_ids & seen
    assert {frozenset((r["image_a"], r["image_b"])) for r in gold}.isdisjoint(
        {frozenset((r["image_a"], r["image_b"])) for r in tasks})
    # The answer lands on either side.
    assert {r["gold"] for r in sample_pairs([panos], cfg=PairsConfig(n=100, seed=3, gold_n=6))[0][100:]} == {"a", "b"}


def test_requester_gold_file_replaces_osm_gold_and_is_checked(panos_with_pois, tmp_path):
    from core.errors import InputFileError

    panos, _ = panos_with_pois
    ids = pd.read_parquet(panos / "index.parquet")["pano_id"].tolist()
    good = tmp_path / "gold.jsonl"
    good.write_text(json.dumps({"image_a": ids[0], "image_b": ids[30], "gold": "b"}) + "\n")
    recs, summary = sample_pairs([panos], cfg=PairsConfig(n=10), gold_file=good)
    assert summary["n_gold"] == 1
    assert {k: recs[-1][k] for k in ("image_a", "image_b", "gold", "gold_source")} == {
        "image_a": ids[0], "image_b": ids[30], "gold": "b", "gold_source": "requester"}
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"image_a": ids[0], "image_b": "nope", "gold": "c"}) + "\n")
    with pytest.raises(InputFileError) as e:
        sample_pairs([panos], cfg=PairsConfig(n=10), gold_file=bad)
    assert str(e.value) == (f"Gold file {str(bad)!r}: line 1: gold must be 'a', 'b' or 'tie', got 'c'; "
                            "line 1: 'nope' is not a pano_id of the panos index; fix it or leave out --gold.")


def test_simulated_crowd_never_answers_gold_pairs(panos_with_pois):
    from ranking.simulate import CrowdConfig, simulate_judgements

    panos, _ = panos_with_pois
    recs, _ = sample_pairs([panos], cfg=PairsConfig(n=20, gold_n=3))
    judged = simulate_judgements(recs, {"gamma": panos}, CrowdConfig(per_pair=1))
    gold_ids = {r["pair_id"] for r in recs if r["gold"]}
    assert gold_ids and not gold_ids & {j["pair_id"] for j in judged} and len(judged) == 20
