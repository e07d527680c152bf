"""The evaluator in chunks: the same report as one pass, episodes scored independently, repeats summed exactly."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from core import io as _io
from core.errors import InputFileError
from core.geo import LocalProjection
from navigation import _evalchunks, env, evaluate


def _uneven_grid(n: int = 8, seed: int = 3) -> env.Graph:
    """An n x n street grid, both ways, whose blocks are 9-11 m long: lengths whose sums round in floating point."""
    rng = np.random.default_rng(seed)
    rr, cc = np.divmod(np.arange(n * n), n)
    lat, lon = LocalProjection(60.0, 24.0).to_latlon(cc * 10.0, rr * 10.0)
    u, v, w = [], [], []
    for a in range(n * n):
        r, c = divmod(a, n)
        for b in ([a + 1] if c + 1 < n else []) + ([a + n] if r + 1 < n else []):
            x = float(rng.uniform(9.0, 11.0))
            u += [a, b]
            v += [b, a]
            w += [x, x]
    return env.Graph(pd.DataFrame({"node_id": range(n * n), "lat": lat, "lon": lon}),
                     pd.DataFrame({"u": u, "v": v, "length_m": w}))


def test_an_episode_scores_the_same_alone_as_in_a_batch():
    g = _uneven_grid()
    rng = np.random.default_rng(0)
    pairs = rng.integers(0, g.n, size=(300, 2))
    golds = [g.shortest_path(int(a), int(b)) for a, b in pairs if a != b]
    preds = [env.random_walk(g, gold[0], 90.0, 4.0 * g.path_length(gold), seed=i) for i, gold in enumerate(golds)]
    preds[-1] = list(golds[-1])  # the gold path itself: exactly its budget at +0%, a tie that rounding must not break
    batch = evaluate.score_trajectories(g, golds, preds)
    for extra in (0.0, 0.3, 1.0, None):
        for threshold in (25.0, 100.0):
            together = batch.at(extra=extra, threshold_m=threshold)
            for e in (0, 1, len(golds) // 2, len(golds) - 2, len(golds) - 1):
                alone = evaluate.score_trajectories(g, [golds[e]], [preds[e]]).at(extra=extra, threshold_m=threshold)
                assert {k: float(v[e]) for k, v in together.items()} == {k: float(v[0]) for k, v in alone.items()}
    last = batch.at(extra=0.0)
    assert last["success"][-1] == 1.0 and last["truncated"][-1] == 0.0 and last["spl"][-1] == 1.0


def _floats_close(a, b, path=""):
    """Assert two reports are equal, floats to 1e-12 relative (sums added in another order)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _floats_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _floats_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-12, abs=1e-12), path
    else:
        assert a == b, path


@pytest.mark.parametrize("baseline", ["oracle", "random"])
def test_a_report_in_small_chunks_equals_the_one_pass_report(rel, monkeypatch, baseline):
    g = env.Graph.read(rel.root)
    kw = {"split": "all", "baseline": baseline, "graph": g}
    if baseline == "random":
        kw["repeats"] = 3
    whole = evaluate.evaluate_release(rel, **kw)
    assert len(_evalchunks.chunks(len(whole["per_episode"]))) == 1  # the default chunk holds this release whole
    monkeypatch.setattr(_evalchunks, "CHUNK_EPISODES", 7)
    assert len(_evalchunks.chunks(len(whole["per_episode"]))) > 3
    chunked = evaluate.evaluate_release(rel, **kw)
    assert chunked["per_episode"] == whole["per_episode"]  # each episode's metrics do not depend on its chunk
    _floats_close(chunked, whole)


def test_repeats_enter_the_means_and_their_spread_as_if_scored_one_by_one(rel):
    g = env.Graph.read(rel.root)
    report = evaluate.evaluate_release(rel, split="all", baseline="random", repeats=3, seed=4, graph=g)
    recs = [r for s in ("train", "val", "test") for r in rel.records(s, 2)]
    per_repeat = []
    for j in range(3):
        walks = evaluate.random_predictions(g, recs, seed=4, extra=max(evaluate.SWEEP_EXTRA), repeat=j)
        per_repeat.append(evaluate.score_trajectories(g, [list(r.nodes) for r in recs],
                                                      [w["trajectory"] for w in walks]).at(extra=0.3))
    row = report["levels"]["2"]
    assert row["episodes"] == len(recs) and row["repeats"] == 3
    for k in ("spl", "ne_m", "steps", "success"):
        means = [float(np.mean(p[k])) for p in per_repeat]
        assert row[k] == pytest.approx(float(np.mean(np.concatenate([p[k] for p in per_repeat]))), rel=1e-12)
        assert row["sd_over_repeats"][k] == pytest.approx(float(np.std(means)), rel=1e-9, abs=1e-12)
    # Per-episode rows: every episode once, from repeat 0; the report says so.
    rows = [e for e in report["per_episode"] if e["level"] == 2]
    assert [e["id"] for e in rows] == [r.id for r in recs] and {e["repeat"] for e in report["per_episode"]} == {0}
    assert [e["metrics"]["spl"] for e in rows] == pytest.approx(per_repeat[0]["spl"].tolist(), rel=1e-12)
    assert "repeat 0 of 3" in report["definitions"]["per_episode"]


def test_the_ground_truth_is_read_as_the_release_reader_reads_it(rel):
    golds = _evalchunks.Golds.read(rel.root, ("train", "val", "test"), (1, 2, 3, 4))
    recs = [r for k in (1, 2, 3, 4) for s in ("train", "val", "test") for r in rel.records(s, k)]
    assert golds.ids == [r.id for r in recs] and golds.level.tolist() == [r.level for r in recs]
    for e in (0, len(recs) // 3, len(recs) - 1):
        gold = golds.record(e)
        assert gold.nodes.tolist() == list(recs[e].nodes) and gold.start_heading == recs[e].start_heading
    assert golds.counts() == {str(k): len([r for r in recs if r.level == k]) for k in (1, 2, 3, 4)}


def test_a_release_file_that_is_not_json_lines_is_one_clear_error(rel, tmp_path):
    import shutil

    copy = tmp_path / "rel"
    shutil.copytree(rel.root, copy)
    (copy / "levels" / "2" / "val.jsonl").write_text('{"id": "x", "level": 2, "nodes": [1, 2\n', encoding="utf-8")
    with pytest.raises(InputFileError, match=r"levels/2/val\.jsonl' is not valid JSON lines of release records"):
        evaluate.evaluate_release(copy, split="val", baseline="oracle")


def test_the_streamed_report_is_byte_identical_to_write_json(rel, tmp_path):
    report = evaluate.evaluate_release(rel, split="test", baseline="random", repeats=2, sweeps=True)
    evaluate.write_report(tmp_path / "a.json", report)
    _io.write_json(tmp_path / "b.json", report)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert json.loads((tmp_path / "a.json").read_text())["settings"]["repeats"] == 2
