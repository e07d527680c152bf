"""Batch scoring of every indexed view, cached by (image sha256, model hash)."""

import shutil

import pandas as pd
import pytest
import torch

from ranking._errors import CheckpointError
from ranking._synthetic import make_synthetic_panos
from ranking.model import RankerConfig, build_model, load_checkpoint, save_checkpoint
from ranking.score import scores_for


@pytest.fixture()
def setup(tmp_path, tiny_config):
    panos = make_synthetic_panos(tmp_path / "delta" / "panos", n_routes=2, nodes_per_route=10, size=32, seed=9)
    ranker = tmp_path / "ranker"
    torch.manual_seed(0)
    save_checkpoint(ranker / "model.pt", build_model(tiny_config), data_hash="0" * 64, metrics={}, train_config={})
    return panos, ranker


def test_scores_every_view_once_then_from_cache(setup):
    panos, ranker = setup
    first = scores_for(panos, ranker, batch_size=8, device="cpu")
    index = pd.read_parquet(panos / "index.parquet")
    assert list(first.columns) == ["pano_id", "score"]
    assert first["pano_id"].tolist() == index["pano_id"].tolist()
    assert first.attrs["n_scored"] == 20 and first["score"].nunique() == 20
    written = pd.read_parquet(ranker / "scores.parquet")
    pd.testing.assert_frame_equal(written, first)
    second = scores_for(panos, ranker, batch_size=8, device="cpu")
    assert second.attrs["n_scored"] == 0
    pd.testing.assert_series_equal(second["score"], first["score"])
    # The cached scores are what the model says.
    model, _ = load_checkpoint(ranker / "model.pt")
    from ranking._data import load_image_cache, load_index

    imgs = load_image_cache(load_index(panos)["image_path"].tolist(), 32)
    assert torch.allclose(model(imgs)[0].double(), torch.tensor(first["score"].to_numpy()), atol=1e-5)


def test_changed_image_or_model_is_rescored(setup, tiny_config):
    panos, ranker = setup
    scores_for(panos, ranker, device="cpu")
    index = pd.read_parquet(panos / "index.parquet")
    # Make view 1 a copy of view 0: one new hash; two rows now share a score.
    shutil.copy(panos / index["view_front"][0], panos / index["view_front"][1])
    again = scores_for(panos, ranker, device="cpu")
    assert again.attrs["n_scored"] == 0  # view 0's bytes were already scored
    assert again["score"][0] == again["score"][1]
    torch.manual_seed(1)
    save_checkpoint(ranker / "model.pt", build_model(tiny_config), data_hash="0" * 64, metrics={}, train_config={})
    assert scores_for(panos, ranker, device="cpu").attrs["n_scored"] == 19  # 20 rows, 19 distinct images
    cache = pd.read_parquet(ranker / "score_cache.parquet")
    assert cache["model_hash"].nunique() == 2 and len(cache) == 20 + 19


def test_scoring_refuses_another_config_and_no_model(setup, tmp_path):
    panos, ranker = setup
    with pytest.raises(CheckpointError, match=r"different ranker config \(channels: checkpoint \(8, 16, 16, 16, 8\)"):
        scores_for(panos, ranker, expect=RankerConfig(input_size=32))
    with pytest.raises(CheckpointError, match="train one with `python -m pipeline ranker`"):
        scores_for(panos, tmp_path / "empty")
    assert not (tmp_path / "empty").exists()
