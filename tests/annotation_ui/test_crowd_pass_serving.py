"""The crowd pass's local server: forked server processes, and the follow sample (``--follow-share``)."""

from __future__ import annotations

import json
import os

import pytest

from annotation_ui.importer import in_follow_share
from annotation_ui.simulated import __main__ as simulate
from annotation_ui.simulated import runner


def _setup(tmp_path, monkeypatch, name: str):
    from app_helpers import REGION, build_region

    data = tmp_path / "data"
    if not (data / REGION).exists():
        build_region(data, gold=False)
    for k, v in {"TALK2NAV_DATA": str(data), "ANNOTATION_UI_INSTANCE": str(tmp_path / "instance"),
                 "SECRET_KEY": "test-secret-for-the-crowd-pass", "DATABASE_URL": f"sqlite:///{tmp_path / name}.db",
                 "REGION": REGION}.items():
        monkeypatch.setenv(k, v)
    return data, REGION


def _pass(tmp_path, monkeypatch, name: str, *extra: str) -> tuple[int, object]:
    data, region = _setup(tmp_path, monkeypatch, name)
    out = tmp_path / name
    rc = simulate.main(["--region", region, "--data-dir", str(data), "--through-app", "--out", str(out),
                        "--n-workers", "4", *extra])
    return rc, out


def _read(out) -> tuple[list, list]:
    descs = [json.loads(line) for line in (out / "descriptions.jsonl").read_text().splitlines()]
    follows = [json.loads(line) for line in (out / "follows.jsonl").read_text().splitlines()]
    return descs, follows


def test_a_pass_served_by_two_forked_processes_stores_what_one_process_stores(tmp_path, monkeypatch):
    """Both server processes answer requests, and the texts and walks are those of a single-process pass."""
    served = tmp_path / "served-by.txt"
    make = runner.create_app

    def create_app(*a, **k):
        app = make(*a, **k)

        @app.after_request
        def _who(resp):
            with open(served, "a") as f:  # one short append per request: whole lines from each process
                f.write(f"{os.getpid()}\n")
            return resp

        return app

    monkeypatch.setattr(runner, "create_app", create_app)
    rc1, one = _pass(tmp_path, monkeypatch, "one", "--server-processes", "1")
    assert rc1 == 0
    assert set(served.read_text().split()) == {str(os.getpid())}  # served from a thread of this process
    served.unlink()
    rc2, two = _pass(tmp_path, monkeypatch, "two", "--server-processes", "2")
    assert rc2 == 0
    pids = served.read_text().split()
    assert len(set(pids)) == 2 and str(os.getpid()) not in pids  # two forked children, none of it here

    (d1, f1), (d2, f2) = _read(one), _read(two)
    assert d1 and f1, "the pass stored descriptions and walks"

    def texts(ds):
        return sorted((d["route_id"], d["worker_id"], tuple(d["landmarks"]), tuple(d["directions"])) for d in ds)

    def walks(fs):
        return sorted((f["route_id"], f["worker_id"], tuple(f["trajectory"])) for f in fs)

    assert texts(d1) == texts(d2)
    assert walks(f1) == walks(f2)
    assert not list(two.glob(".*tmp*"))


def test_the_follow_share_is_a_fixed_sample_by_route_that_grows_with_the_share():
    ids = [f"sf-paper-0-{i:05d}" for i in range(4000)]
    for share in (0.1, 0.25, 0.5):
        got = [r for r in ids if in_follow_share(r, share)]
        assert abs(len(got) / len(ids) - share) < 0.04, (share, len(got))
        # A route in the sample at one share stays in it at every larger one.
        assert set(got) <= {r for r in ids if in_follow_share(r, min(1.0, share * 2))}
    assert all(in_follow_share(r, 1.0) for r in ids[:50])


def _u(route_id: str) -> float:
    """The smallest share whose sample holds ``route_id`` (to 1e-9), found through ``in_follow_share`` itself."""
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-9:
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if in_follow_share(route_id, mid) else (mid, hi)
    return hi


def test_a_pass_with_a_follow_share_walks_only_the_sampled_routes(tmp_path, monkeypatch):
    from app_helpers import REGION

    routes = [f"{REGION}-0-0", f"{REGION}-0-1"]
    lo, hi = sorted(_u(r) for r in routes)
    share = (lo + hi) / 2  # exactly one of the two routes is in the sample
    keep = next(r for r in routes if _u(r) < share)
    rc, out = _pass(tmp_path, monkeypatch, "share", "--follow-share", f"{share:.6f}")
    assert rc == 0
    descs, follows = _read(out)
    assert {d["route_id"] for d in descs} == set(routes)  # every route is still described
    assert follows and {f["route_id"] for f in follows} == {keep}


@pytest.mark.parametrize("where", ["flag", "toml"])
def test_a_follow_share_out_of_range_is_refused_with_one_line(tmp_path, monkeypatch, capsys, where):
    data, region = _setup(tmp_path, monkeypatch, "bad")
    args = ["--region", region, "--data-dir", str(data), "--through-app", "--out", str(tmp_path / "bad")]
    if where == "flag":
        args += ["--follow-share", "1.5"]
    else:
        (data / "regions").mkdir(exist_ok=True)
        (data / "regions" / f"{region}.toml").write_text(f'[region]\nname = "{region}"\n\n[crowd]\nfollow_share = 0\n')
    assert simulate.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert ("[crowd] follow_share" if where == "toml" else "--follow-share") in err[0]
    assert not (tmp_path / "bad" / "descriptions.jsonl").exists()


def test_a_follow_share_that_samples_no_route_says_so(tmp_path, monkeypatch, capsys):
    from app_helpers import REGION

    share = min(_u(f"{REGION}-0-0"), _u(f"{REGION}-0-1")) / 2  # below both routes: nothing is sampled
    rc, out = _pass(tmp_path, monkeypatch, "none", "--follow-share", f"{share:.8f}")
    assert rc == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("error: the simulated followers walked no description") and "follow_share" in last
    descs = [json.loads(line) for line in (out / "descriptions.jsonl").read_text().splitlines()]
    assert {d["route_id"] for d in descs} == {f"{REGION}-0-0", f"{REGION}-0-1"}  # exported all the same
