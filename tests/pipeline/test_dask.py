"""The per-node stages on a real Dask cluster (pipeline/compute.py): the same bytes as the local run, faults, errors.

One ``LocalCluster`` (2 worker processes, 1 thread each) serves the module; the
region is the bundled Helsinki graph with two routes, rendered small; the
export's memory images are drawn for the session's synthetic release.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from core.errors import ConfigError
from pipeline import compute, landmarks
from pipeline.__main__ import main
from pipeline.config import RoutesConfig, load_region
from pipeline.panoramas import stage
from pipeline.panoramas.base import PanosConfig
from pipeline.routes import sample_routes

distributed = pytest.importorskip("distributed")

#: Small panoramas: the work per node is real (render, cut, encode), the test is quick.
CFG = PanosConfig(width=128, height=64, view_size=32, spacing_m=25.0, coverage="corridor", workers=1)
#: What a run leaves that is not an artifact: the journal (its lines come in completion order) and the lock.
NOT_ARTIFACTS = {"journal.jsonl", ".lock"}


def _warm() -> None:
    """What a worker's first task would import anyway (the renderer, geopandas, torch)."""
    import importlib

    for name in ("pipeline.panoramas._cluster", "pipeline.panoramas.render", "geopandas", "ranking.score"):
        importlib.import_module(name)


@pytest.fixture(scope="module")
def cluster():
    """A real cluster of two worker processes, one thread each, for the whole module, set up as ``local:2`` is.

    The test that kills a worker runs last of those that use it, so that no other waits for its replacement.
    """
    import dask

    with dask.config.set(compute.LOCAL_CLUSTER_CONFIG), distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
            silence_logs=40) as local, distributed.Client(local) as client:
        workers = list(client.scheduler_info()["workers"])
        warming = [client.submit(_warm, workers=[w], pure=False) for w in workers]  # while the region is built here
        yield compute.Cluster.attach(client)
        del warming


@pytest.fixture(scope="module")
def region(tmp_path_factory, helsinki_graph_dir, helsinki_graph):
    """Two routes on the real Helsinki graph and their panoramas from the local run (the reference)."""
    root = tmp_path_factory.mktemp("dask")
    routes, _, _ = sample_routes(helsinki_graph, 2, settings=RoutesConfig(n=2, seed=3, min_length_m=400.0),
                                 progress=False)
    routes_path = root / "routes.jsonl"
    routes_path.write_text("".join(json.dumps(r) + "\n" for r in routes))
    local = root / "panos-local"
    summary = stage.attach_panoramas(CFG, graph_dir=helsinki_graph_dir, routes_path=routes_path, out_dir=local)
    assert summary["found"] == summary["nodes"] > 40
    return root, helsinki_graph_dir, routes_path, local


def _files(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in NOT_ARTIFACTS}


def _journal(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "journal.jsonl").read_text().splitlines()]


def _assert_same_run(got: Path, want: Path, min_files: int = 200) -> None:
    """Byte-identical artifacts, and the same journal records (in any order), each once."""
    a, b = _files(got), _files(want)
    assert sorted(a) == sorted(b) and len(a) > min_files
    assert [k for k in a if a[k] != b[k]] == []
    ja, jb = _journal(got), _journal(want)
    key = [json.dumps(r, sort_keys=True) for r in ja]
    assert len(key) == len(set(key))  # nothing journalled twice
    assert sorted(key) == sorted(json.dumps(r, sort_keys=True) for r in jb)


def test_panos_on_the_cluster_are_byte_for_byte_the_local_run(cluster, region):
    root, graph_dir, routes_path, local = region
    out = root / "panos-dask"
    sent = cluster.bytes_sent
    summary = stage.attach_panoramas(CFG, graph_dir=graph_dir, routes_path=routes_path, out_dir=out,
                                     scheduler=cluster)
    assert summary["written"] == len(pd.read_parquet(out / "index.parquet")) > 40
    _assert_same_run(out, local)
    # Each task carries its nodes, not the scene: a few hundred bytes of coordinates a node.
    assert 0 < (cluster.bytes_sent - sent) / summary["nodes"] < 2_000


def _run_in_thread(done: dict, **kw) -> threading.Thread:
    """Start the panos stage in a thread; ``done`` gets its summary or its error."""
    def run():
        try:
            done["summary"] = stage.attach_panoramas(CFG, **kw)
        except BaseException as e:  # handed to the test's thread
            done["error"] = e

    thread = threading.Thread(target=run)
    thread.start()
    return thread


def _wait_for_journal(out: Path, thread: threading.Thread, lines: int) -> None:
    journal = out / "journal.jsonl"
    deadline = time.monotonic() + 120
    while thread.is_alive() and time.monotonic() < deadline:
        if journal.exists() and journal.read_text().count("\n") >= lines:
            return
        time.sleep(0.005)


@pytest.fixture(scope="module")
def ranker_dir(region):
    """An untrained ranker (seeded): scoring needs a model, not a good one."""
    import torch

    from ranking.config import RankerConfig
    from ranking.model import build_model, save_checkpoint

    torch.manual_seed(0)
    out = region[0] / "ranker"
    save_checkpoint(out / "model.pt", build_model(RankerConfig(input_size=32)), data_hash="test", metrics={},
                    train_config={"unit": "front"})
    return out


def test_scoring_and_landmarks_on_the_cluster_are_the_local_ones(region, cluster, ranker_dir, monkeypatch):
    import ranking.score

    root, graph_dir, routes_path, panos = region
    monkeypatch.setattr(landmarks, "ROUTES_PER_TASK", 1)  # a chunk per route
    monkeypatch.setattr(ranking.score, "BATCHES_PER_TASK", 1)  # a chunk per batch of 64 views
    cfg = landmarks.LandmarksConfig(min_gap_m=40.0, plots=0)
    outs = {}
    for name, sched in (("local", None), ("dask", cluster)):
        d = root / f"landmarks-{name}"
        d.mkdir()
        shutil.copy(ranker_dir / "model.pt", d / "model.pt")
        paths = landmarks.StagePaths(graph_dir=graph_dir, routes=routes_path, panos_dir=panos,
                                     out=d / "landmarks.jsonl", ranker_dir=d)
        assert len(landmarks.choose_landmarks(cfg, paths, scheduler=sched)) == 2  # both routes: each chose 3
        outs[name] = d
    assert len(pd.read_parquet(outs["dask"] / "scores.parquet")) > 64  # scored in more than one chunk
    for name in ("scores.parquet", "score_cache.parquet", "landmarks.jsonl", "landmarks_skipped.jsonl"):
        assert (outs["dask"] / name).read_bytes() == (outs["local"] / name).read_bytes(), name


def test_a_fetching_provider_on_the_cluster_gives_the_local_files(region, cluster, tmp_path):
    """``folder`` (the network providers' path: threads in a task, the provider built on each worker)."""
    import numpy as np
    from PIL import Image

    root, graph_dir, routes_path, _ = region
    nodes = pd.read_parquet(graph_dir / "nodes.parquet").set_index("node_id")
    folder = tmp_path / "mine"
    folder.mkdir()
    rng = np.random.default_rng(5)
    rows = ["file,lat,lon,heading"]
    for i, r in enumerate(json.loads(line) for line in routes_path.read_text().splitlines()):
        for k, n in enumerate(r["nodes"][::9]):
            name = f"p{i}-{k}.jpg"
            Image.fromarray(rng.integers(0, 255, (64, 128, 3), dtype=np.uint8)).save(folder / name, quality=90)
            rows.append(f"{name},{nodes.loc[n, 'lat']},{nodes.loc[n, 'lon']},{(37 * k) % 360}")
    (folder / "index.csv").write_text("\n".join(rows) + "\n")
    cfg = CFG.replace(provider="folder", folder=str(folder), radius_m=30.0, min_found_share=0.0, workers=4)
    for name, sched in (("local", None), ("dask", cluster)):
        summary = stage.attach_panoramas(cfg, graph_dir=graph_dir, routes_path=routes_path, out_dir=tmp_path / name,
                                         scheduler=sched)
        assert 0 < summary["found"] < summary["nodes"] and summary["missing"] > 0
    _assert_same_run(tmp_path / "dask", tmp_path / "local", min_files=20)


def test_the_export_s_memory_images_on_the_cluster_give_the_local_release(synthetic_export, cluster, tmp_path,
                                                                           monkeypatch):
    """The session's synthetic release (tests/conftest.py, exported locally) again, its memory images on the cluster."""
    from pipeline import _export_records, export

    local, summary, region = synthetic_export
    monkeypatch.setattr(_export_records, "MEMORY_CHUNK_ROUTES", 3)  # several chunks: several tasks
    tasks, received = cluster.tasks, cluster.bytes_received
    out = tmp_path / "v1"
    got = export.export_release(region, out, region="synth", version="v1", progress=False, scheduler=cluster)
    assert got["memory_images"] == summary["memory_images"] > 0
    assert cluster.tasks - tasks == -(-got["routes"] // 3) > 1  # every route's images were drawn by the workers
    memory = [p for p in out.rglob("*.png") if "memory" in p.relative_to(out).parts]
    assert len(memory) == got["memory_images"]
    assert cluster.bytes_received - received >= sum(p.stat().st_size for p in memory)  # their bytes came back
    # The release is the local one: every file, and every line of checksums.sha256 but the manifest's (created_at).
    a, b = ((d / "checksums.sha256").read_text().splitlines() for d in (out, local))
    assert len(a) == len(b) > len(memory)
    assert [x.split("  ", 1)[1] for x, y in zip(a, b) if x != y] == ["manifest.json"]
    assert [x.split("  ", 1)[1] for x in a] == [y.split("  ", 1)[1] for y in b]
    m1, m2 = (json.loads((d / "manifest.json").read_text()) for d in (out, local))
    assert {k for k in m1 if m1[k] != m2[k]} == {"created_at"}
    fa, fb = _files(out), _files(local)
    assert fa.keys() == fb.keys()
    assert [k for k in fa if fa[k] != fb[k]] == ["checksums.sha256", "manifest.json"]


def test_an_unreachable_scheduler_stops_the_export_with_one_line_and_no_release(synthetic_export, tmp_path, capsys,
                                                                                 monkeypatch):
    from pipeline import config
    from pipeline.synthetic import write_region_config

    region = synthetic_export.region
    monkeypatch.setattr(config, "DATA_DIR", region.parent)
    toml = write_region_config(tmp_path, region.name, "\n[compute]\nconnect_timeout_s = 1\n")
    out = tmp_path / "release"
    assert main(["-q", "export", "--region", str(toml), "--out", str(out), "--scheduler", "tcp://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: Cannot reach the Dask scheduler at 'tcp://127.0.0.1:9' (from --scheduler)")
    assert "\n" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == [toml.name]  # no release, no temporary folder left


def test_a_scheduler_lost_mid_stage_leaves_a_run_the_same_command_resumes(region, cluster, tmp_path):
    root, graph_dir, routes_path, local = region
    out = tmp_path / "panos"
    done: dict = {}
    # A cluster of its own (in-process: quick to start) whose scheduler goes away mid-stage.
    gone = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0",
                                    silence_logs=40)
    try:
        sched = compute.Scheduler(gone.scheduler_address, "--scheduler")
        thread = _run_in_thread(done, graph_dir=graph_dir, routes_path=routes_path, out_dir=out, scheduler=sched)
        _wait_for_journal(out, thread, 1)
        assert thread.is_alive(), "the stage ended before the scheduler went"
    finally:
        gone.close(timeout=10)
    thread.join(120)
    err = done.get("error")
    assert isinstance(err, compute.SchedulerError) and "run the same command again" in str(err), err
    assert "\n" not in str(err) and not (out / "summary.json").exists()
    kept = len([r for r in _journal(out) if r["kind"] == "pano"])
    assert kept >= 1 and len(pd.read_parquet(out / "index.parquet")) == kept  # the index holds what was kept
    # The same command (here on another cluster) finishes it: only the rest is made.
    summary = stage.attach_panoramas(CFG, graph_dir=graph_dir, routes_path=routes_path, out_dir=out,
                                     scheduler=cluster)
    assert summary["reused"] == kept and summary["written"] == summary["images"] - kept > 0
    got, want = _files(out), _files(local)
    assert got.pop("summary.json") and want.pop("summary.json") and got == want  # the summary counts the resume
    counts = ("nodes", "found", "missing", "failed", "images", "panoramas", "environment", "settings", "fingerprint")
    got, want = (json.loads((d / "summary.json").read_text()) for d in (out, local))
    assert {k: got[k] for k in counts} == {k: want[k] for k in counts}


def test_a_worker_killed_mid_stage_loses_nothing_and_writes_nothing_twice(region, cluster):
    root, graph_dir, routes_path, local = region
    out = root / "panos-killed"
    client = cluster.client
    done: dict = {}
    thread = _run_in_thread(done, graph_dir=graph_dir, routes_path=routes_path, out_dir=out, scheduler=cluster)
    _wait_for_journal(out, thread, 1)
    busy = {addr: keys for addr, keys in client.processing().items() if keys}
    pids = client.run(os.getpid)
    assert thread.is_alive() and busy, "the stage ended before the kill"
    victim = pids[sorted(busy)[0]]
    os.kill(victim, signal.SIGKILL)  # a worker with chunks in hand dies
    thread.join(180)
    assert not thread.is_alive() and "error" not in done, done.get("error")
    # Every chunk made once more elsewhere: the same artifacts as the local run, each image journalled once.
    _assert_same_run(out, local)
    panos = [r["pano_id"] for r in _journal(out) if r["kind"] == "pano"]
    assert len(panos) == len(set(panos)) == len(pd.read_parquet(out / "index.parquet"))
    assert done["summary"]["written"] == len(panos)
    assert victim not in client.run(os.getpid).values()


# --------------------------------------------------------------------------- settings and errors


def test_the_scheduler_comes_from_the_flag_then_the_environment_then_the_toml(tmp_path):
    toml = tmp_path / "r.toml"
    toml.write_text('[region]\nname = "r"\n\n[compute]\nscheduler = "tcp://toml-host:8786"\nconnect_timeout_s = 3\n')
    region = load_region(toml)
    env = {compute.ENV_VAR: "env-host:9000"}
    flag = compute.resolve_scheduler("local:3", region, environ=env)
    assert (flag.address, flag.source, flag.local_workers) == ("local:3", "--scheduler", 3)
    assert flag.connect_timeout_s == 3
    got = compute.resolve_scheduler(None, region, environ=env)
    assert (got.address, got.source) == ("tcp://env-host:9000", "$DASK_SCHEDULER_ADDRESS")
    got = compute.resolve_scheduler(None, region, environ={})
    assert (got.address, got.source, got.local_workers) == ("tcp://toml-host:8786", f"{toml} [compute] scheduler", 0)
    assert compute.resolve_scheduler("none", region, environ=env) is None  # this machine's pool, whatever the rest
    assert compute.resolve_scheduler(None, None, environ={}) is None  # nothing named: the local pool, as before


@pytest.mark.parametrize(("flag", "env", "toml", "needle"), [
    ("local:0", None, "", "--scheduler must be a Dask scheduler address"),
    (None, "http://host:8786", "", "$DASK_SCHEDULER_ADDRESS must be"),
    (None, None, 'scheduler = "tcp://host:port"', "[compute] scheduler must be"),
    (None, None, "connect_timeout_s = 0", "connect_timeout_s must be more than 0"),
    (None, None, "workers = 3", "unknown setting 'workers'"),
])
def test_a_bad_scheduler_setting_names_where_it_came_from(tmp_path, flag, env, toml, needle):
    p = tmp_path / "r.toml"
    p.write_text(f'[region]\nname = "r"\n\n[compute]\n{toml}\n')
    with pytest.raises(ConfigError) as e:
        compute.resolve_scheduler(flag, load_region(p), environ={compute.ENV_VAR: env} if env else {})
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_an_unreachable_scheduler_is_one_line_and_exit_status_2(region, tmp_path, capsys, monkeypatch):
    root, graph_dir, routes_path, _ = region
    toml = tmp_path / "r.toml"
    toml.write_text('[region]\nname = "r"\n\n[compute]\nconnect_timeout_s = 1\n')
    out = tmp_path / "panos"
    argv = ["-q", "panos", "--region", str(toml), "--graph", str(graph_dir), "--routes", str(routes_path),
            "--out", str(out), "--width", "64"]
    address = "tcp://127.0.0.1:9"  # the discard port: nothing listens there
    assert main([*argv, "--scheduler", address]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: Cannot reach the Dask scheduler at 'tcp://127.0.0.1:9' (from --scheduler)")
    assert "\n" not in err and "dask scheduler" in err
    assert sorted(p.name for p in out.iterdir()) == [".lock"]  # nothing written
    monkeypatch.setenv(compute.ENV_VAR, address)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "(from $DASK_SCHEDULER_ADDRESS)" in err and "\n" not in err


def test_local_n_starts_n_worker_processes_and_closes_them(caplog):
    caplog.set_level("INFO", logger="pipeline.compute")
    with compute.Cluster(compute.Scheduler("local:1", "--scheduler")) as cluster:
        pids = cluster.client.run(os.getpid)
        assert cluster.n_workers == cluster.n_threads == 1 and os.getpid() not in pids.values()
        local = cluster._local
    assert cluster.client is None and local.status.name == "closed"
    line = next(r.getMessage() for r in caplog.records if r.name == "pipeline.compute")
    assert line.startswith("Dask scheduler local:1 (from --scheduler): 1 workers, 1 threads; dashboard http")
