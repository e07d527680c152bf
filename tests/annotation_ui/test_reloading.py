"""The app's per-process cache of objects read from a region's files (annotation_ui.reloading)."""

from __future__ import annotations

import os

import pytest

from annotation_ui import reloading
from annotation_ui.reloading import Reloading


@pytest.fixture()
def clock(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(reloading.time, "monotonic", lambda: now[0])
    return now


def _touch(path, t: float) -> None:
    path.write_text(str(t))
    os.utime(path, (t, t))


def test_an_object_is_built_once_and_again_only_after_its_files_change(tmp_path, clock):
    f = tmp_path / "index.parquet"
    _touch(f, 1_700_000_000)
    cache, built = Reloading(), []

    def build(times):
        built.append(times)
        return f.read_text()

    first = cache.get("k", lambda: (f,), build)
    assert cache.get("k", lambda: (f,), build) is first and len(built) == 1
    _touch(f, 1_700_000_100)
    # Within CHECK_EVERY_S the files are not looked at: the old object is served.
    assert cache.get("k", lambda: (f,), build) is first and len(built) == 1
    clock[0] += reloading.CHECK_EVERY_S + 0.01
    again = cache.get("k", lambda: (f,), build)
    assert again == "1700000100" and built[-1] == (1_700_000_100.0,) and len(built) == 2
    clock[0] += reloading.CHECK_EVERY_S + 0.01  # looked at again, unchanged: not built again
    assert cache.get("k", lambda: (f,), build) is again and len(built) == 2


def test_a_missing_file_has_time_zero_and_a_failed_build_caches_nothing(tmp_path, clock):
    f = tmp_path / "nodes.parquet"
    cache, calls = Reloading(), []

    def build(times):
        calls.append(times)
        if not times[0]:
            raise FileNotFoundError(f)
        return "graph"

    for _ in range(2):
        with pytest.raises(FileNotFoundError):
            cache.get("k", lambda: (f,), build)
    assert calls == [(0.0,), (0.0,)]  # nothing cached: each call looks again
    _touch(f, 1_700_000_000)
    assert cache.get("k", lambda: (f,), build) == "graph"
    cache.clear()
    assert cache.get("k", lambda: (f,), build) == "graph" and len(calls) == 4
