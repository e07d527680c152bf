"""The model side: typed records and the PyTorch dataset (the environment and metrics: test_env, test_evaluate)."""

from __future__ import annotations

import pytest
import torch

from core.errors import InputFileError
from navigation import env
from navigation.release import NavigationDataset, RouteRecord, Segment, collate_routes, load_release
from pipeline import export


@pytest.fixture(scope="module")
def rel(synthetic_export):
    """The session's synthetic release (tests/conftest.py), opened, and its region."""
    return load_release(synthetic_export.out), synthetic_export.region


def test_records_are_typed_and_levels_add_up(rel):
    r, _ = rel
    train = r.records("train")
    assert train and all(isinstance(x, RouteRecord) for x in train)
    assert isinstance(train[0].segments[0], Segment) and len(train[0].segments) == 4
    n = len(train)
    assert [len(r.records("train", k)) for k in (1, 2, 3)] == [4 * n, 3 * n, 2 * n]
    assert len(r.records("train", "all")) == 10 * n
    assert train[0].extra["worker_id"].startswith("w-")
    sub = r.records("train", 2)[0]
    assert sub.parent_id == train[0].id and sub.level == 2 and len(sub.segments) == 2


@pytest.mark.parametrize(("split", "level", "message"),
                         [("dev", 4, "split must be one of"), ("train", 5, "level must be one of")])
def test_bad_split_or_level(rel, split, level, message):
    with pytest.raises(ValueError, match=message):
        rel[0].records(split, level)


def test_not_a_release_folder(tmp_path):
    with pytest.raises(InputFileError, match="is not a release folder"):
        load_release(tmp_path)


def test_dataset_items_for_full_routes(rel):
    r, _ = rel
    ds = NavigationDataset(r, "train", load_images=True)
    item = ds[0]
    T = len(item["nodes"])
    assert item["views"].shape == (T, 3, 8, 16) and item["views"].dtype == torch.float32
    assert item["memory"].shape == (4, 3, 200, 200) and item["memory_scale"].tolist() == [5.0] * 4
    assert item["actions"].shape == (T,) and item["actions"][-1] == env.STOP
    assert item["segment_of_step"][0] == 0 and item["segment_of_step"][-1] == 3
    assert len(item["segments"]) == 4 and item["text"].startswith(item["segments"][0][1])
    paths = NavigationDataset(r, "train", load_images=False, view="panorama")[0]["views"]
    assert all(p is not None and p.is_file() for p in paths)


def test_dataset_items_for_sub_routes_and_collate(rel):
    r, _ = rel
    ds = NavigationDataset(r, "train", level=2)
    a, b = ds[0], ds[1]
    assert a["memory"].shape == (2, 3, 200, 200) and len(a["segments"]) == 2
    batch = collate_routes([a, b])
    T = max(len(a["actions"]), len(b["actions"]))
    assert batch["actions"].shape == (2, T)
    short = 0 if len(a["actions"]) < len(b["actions"]) else 1
    if len(a["actions"]) != len(b["actions"]):
        assert batch["actions"][short, -1] == -100


def test_per_step_memory_needs_a_release_exported_with_steps(rel, tmp_path):
    r, region = rel
    with pytest.raises(ValueError, match="has no per-step memory images; export it with --memory-steps"):
        NavigationDataset(r, "train", memory_steps=True)
    out = tmp_path / "steps"
    export.export_release(region, out, region="synth", config=export.ExportConfig(memory_steps=True), progress=False)
    ds = NavigationDataset(load_release(out), "train", level=2, memory_steps=True)
    item = ds[0]
    T = len(item["nodes"])
    assert item["memory_steps"].shape == (T, 3, 200, 200)
    # At the end of each segment the per-step memory is that segment's end image.
    ends = [b for _, b in ds.items[0].sub_routes]
    for j, b in enumerate(ends):
        assert torch.equal(item["memory_steps"][b], item["memory"][j])
    # The first node's memory is just the start square and the disk on it: no red path.
    first = (item["memory_steps"][0] * 255).round().to(torch.uint8)
    red = (first[0] == 255) & (first[1] == 0) & (first[2] == 0)
    assert not red.any()
