"""The ranker's held-out views (whole city blocks) and the pair sampler's groups and split."""

import json
from collections import defaultdict

import numpy as np
import pandas as pd
import pytest

from core.errors import ConfigError
from core.geo import haversine_m
from ranking._synthetic import make_synthetic_panos
from ranking.config import TrainConfig
from ranking.holdout import Holdout, held_out_views
from ranking.pairs import PairsConfig, sample_pairs
from ranking.simulate import CrowdConfig, simulate_judgements

BLOCK_M = 50.0


@pytest.fixture(scope="module")
def panos(tmp_path_factory):
    # 6 routes x 30 nodes, 180 front views over about 1.5 km.
    return make_synthetic_panos(tmp_path_factory.mktemp("holdout") / "zeta" / "panos",
                                n_routes=6, nodes_per_route=30, size=32, seed=11)


@pytest.fixture(scope="module")
def index(panos):
    return pd.read_parquet(panos / "index.parquet")


def _mask(index, fraction=0.3, seed=0, block_m=BLOCK_M):
    return held_out_views(index["lat"].to_numpy(), index["lon"].to_numpy(), Holdout(fraction, seed, block_m))


def _cells(index, block_m=BLOCK_M):
    """The documented grid: block_m x block_m cells, equirectangular on each view's own latitude."""
    m_per_deg = np.radians(1.0) * 6_371_008.8
    lat, lon = index["lat"].to_numpy(), index["lon"].to_numpy()
    return list(zip(np.floor(lat * m_per_deg / block_m).astype(int).tolist(),
                    np.floor(lon * m_per_deg * np.cos(np.radians(lat)) / block_m).astype(int).tolist()))


def test_whole_blocks_are_held_out_at_the_asked_share(index):
    val = _mask(index)
    sides, size = defaultdict(set), defaultdict(int)
    for cell, side in zip(_cells(index), val.tolist()):
        sides[cell].add(side)
        size[cell] += 1
    assert all(len(s) == 1 for s in sides.values())  # a block is held out whole or not at all
    assert 1 < sum(s == {True} for s in sides.values()) < len(sides) - 1
    # At least the share, and less than one block more (the block that crosses it).
    assert 0.3 * len(index) <= val.sum() < 0.3 * len(index) + max(size.values())
    assert np.array_equal(val, _mask(index))  # reproducible
    assert not np.array_equal(val, _mask(index, seed=1))  # another seed, other blocks


def test_bad_split_settings_are_one_clear_error(index):
    with pytest.raises(ConfigError, match=r"held-out share must be in \(0, 1\)"):
        Holdout(0.0)
    with pytest.raises(ConfigError, match="split_block_m must be positive"):
        Holdout(0.2, block_m=0)
    with pytest.raises(ConfigError, match=r"leave every view held out; lower \[ranker\] split_block_m"):
        _mask(index, block_m=100_000.0)
    with pytest.raises(ConfigError, match="split must be pair or view"):
        TrainConfig(split="views")
    assert Holdout.of(TrainConfig()) is None
    view = TrainConfig(split="view", val_fraction=0.25, seed=3, split_block_m=80.0)
    assert Holdout.of(view) == Holdout(0.25, 3, 80.0)


def test_grouped_pairs_are_admissible_unique_and_in_small_groups(panos, index):
    cfg = PairsConfig(n=900, seed=2, group_size=6, gold_n=0)
    recs, summary = sample_pairs([panos], cfg=cfg)
    assert len(recs) == 900 and summary["n_groups"] == len({r["group"] for r in recs})
    by = index.set_index("pano_id")
    members = defaultdict(set)
    for r in recs:
        members[r["group"]].update((r["image_a"], r["image_b"]))
        a, b = by.loc[r["image_a"]], by.loc[r["image_b"]]
        assert a.node_id != b.node_id and haversine_m(a.lat, a.lon, b.lat, b.lon) >= cfg.min_distance_m
    assert max(len(m) for m in members.values()) <= 6
    # Groups are dense: most of a group's possible pairs are tasks (some are near-duplicates).
    sizes = np.array([len(m) for m in members.values()])
    per_group = np.bincount([r["group"] for r in recs])
    assert per_group.sum() / (sizes * (sizes - 1) / 2).sum() > 0.8
    assert len({frozenset((r["image_a"], r["image_b"])) for r in recs}) == 900
    assert sample_pairs([panos], cfg=cfg)[0] == recs
    with pytest.raises(ConfigError, match="group_size must be 0"):
        PairsConfig(group_size=1)


def test_pairs_never_straddle_the_rankers_split(panos, index):
    holdout = Holdout(0.3, 0, BLOCK_M)
    val = dict(zip(index["pano_id"], _mask(index)))
    for group_size in (0, 8):
        recs, summary = sample_pairs([panos], cfg=PairsConfig(n=600, seed=0, group_size=group_size, gold_n=0),
                                     holdout=holdout)
        sides = [(val[r["image_a"]], val[r["image_b"]]) for r in recs]
        assert all(a == b for a, b in sides)
        assert sum(a for a, _ in sides) == round(0.3 * 600)
        assert summary["held_out_views"] == {"zeta": sum(val.values())}
        assert ("group" in recs[0]) == bool(group_size)


def test_the_simulated_crowd_keeps_the_group(panos):
    tasks, _ = sample_pairs([panos], cfg=PairsConfig(n=40, seed=0, group_size=5, gold_n=0))
    recs = simulate_judgements(tasks, {"zeta": panos}, CrowdConfig())
    assert [r["group"] for r in recs] == [t["group"] for t in tasks]
    plain, _ = sample_pairs([panos], cfg=PairsConfig(n=40, seed=0, gold_n=0))
    assert all("group" not in r for r in simulate_judgements(plain, {"zeta": panos}, CrowdConfig()))
    json.dumps(recs)  # plain JSON values
