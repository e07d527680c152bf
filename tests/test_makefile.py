"""The Makefile's up-to-date logic: variable stamps and derived code prerequisites.

Runs only ``make -q`` / ``make -n`` (and the stamp rules, which write one small
file) in a temporary copy of the project whose region holds empty stand-ins for
every output, with timestamps in pipeline order; no stage ever runs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import _deps

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")

REGION = "tiny"
# Every stage's output, in the order the stages make them (each newer than the last).
OUTPUTS = [
    "osm/source.json", "graph/stats.json", "routes.jsonl", "panos/summary.json", "pairs/tasks.jsonl",
    "crowd/judgements.jsonl", "ranker/model.pt", "landmarks.jsonl", "crowd/descriptions.jsonl",
    "crowd/follows.jsonl", "curated/descriptions.jsonl", "release/v1/checksums.sha256", "eval/random.json",
]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A copy of the Makefile and the project's packages with a complete, up-to-date fake region."""
    tmp_path = tmp_path_factory.mktemp("project")
    t0 = time.time() - 10_000
    shutil.copy2(ROOT / "Makefile", tmp_path / "Makefile")
    shutil.copy2(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    for pkg in sorted(_deps.local_packages()):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (tmp_path / "data" / "regions").mkdir(parents=True)
    shutil.copy2(ROOT / "data" / "regions" / "helsinki.toml", tmp_path / "data" / "regions" / f"{REGION}.toml")
    venv = tmp_path / ".venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").symlink_to(sys.executable)  # runs pipeline/_deps.py; no stage runs
    for f in tmp_path.rglob("*"):
        if f.is_file() and not f.is_symlink():
            os.utime(f, (t0, t0))
    data = tmp_path / "data" / REGION
    for i, rel in enumerate([*OUTPUTS, "../../.venv/.installed"]):
        f = (data / rel).resolve()
        f.parent.mkdir(parents=True, exist_ok=True)
        f.touch()
        os.utime(f, (t0 + 100 + i, t0 + 100 + i))
    make(tmp_path, "-q", "help")  # writes data/.make/deps.mk once
    assert (tmp_path / "data" / ".make" / "deps.mk").is_file()
    return tmp_path


@pytest.fixture
def proj(template, tmp_path) -> Path:
    """A fresh copy of ``template`` (timestamps kept) for a test to change."""
    return Path(shutil.copytree(template, tmp_path / "p", symlinks=True))


def make(proj: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items()
                if k not in {"PROVIDER", "CROWD", "ALLOW_UNREVIEWED", "RELEASE_URL", "VERSION", "MAKEFLAGS", "MFLAGS",
                          "MAKELEVEL"}}  # under `make test` the suite runs inside make: MAKELEVEL says make[1]
    full_env.update(env or {}, LC_ALL="C")
    return subprocess.run(["make", "--no-print-directory", f"REGION={REGION}", *args], check=False, cwd=proj,
                          capture_output=True, text=True, env=full_env, timeout=120)


def up_to_date(proj: Path, target: str, *args: str) -> bool:
    r = make(proj, "-q", target, *args)
    assert r.returncode in (0, 1), r.stderr
    return r.returncode == 0


def touch(path: Path) -> None:
    now = time.time()
    os.utime(path, (now, now))


def test_a_finished_region_is_up_to_date_and_no_stamp_is_written(proj):
    assert up_to_date(proj, "evaluate")
    assert up_to_date(proj, "follows")
    assert make(proj, "evaluate").stdout.strip() == "make: Nothing to be done for 'evaluate'."
    assert not (proj / "data" / REGION / ".make").exists()


def test_changing_provider_reruns_panos_and_downstream_and_sticks(proj):
    r = make(proj, "-n", "pairs", "PROVIDER=google")
    assert "pipeline panos --region tiny --provider google" in r.stdout
    assert "pipeline pairs" in r.stdout
    assert "pipeline routes" not in r.stdout
    assert up_to_date(proj, "routes", "PROVIDER=google")
    # Record it (the stamp rule only), as `make panos PROVIDER=google` would first.
    stamp = proj / "data" / REGION / ".make" / "PROVIDER"
    assert make(proj, str(stamp.relative_to(proj)), "PROVIDER=google").returncode == 0
    assert stamp.read_text() == "google\n"
    mtime = stamp.stat().st_mtime_ns
    # Unset means "as last time": the panos rerun still uses google, the stamp is kept.
    r = make(proj, "-n", "panos")
    assert "--provider google" in r.stdout
    assert "PROVIDER.tmp" not in r.stdout
    assert make(proj, str(stamp.relative_to(proj)), "PROVIDER=google").returncode == 0
    assert stamp.stat().st_mtime_ns == mtime
    # Empty goes back to the config's provider.
    r = make(proj, "-n", "panos", "PROVIDER=")
    assert "PROVIDER.tmp" in r.stdout
    (panos,) = [line for line in r.stdout.splitlines() if "pipeline panos" in line]
    assert "--provider" not in panos


def test_crowd_reruns_judgements_and_descriptions(proj):
    r = make(proj, "-n", "judgements", "descriptions", "CROWD=app")
    assert r.stdout.count("annotation_ui export --region tiny") == 2
    assert "simulate-rank" not in r.stdout
    assert up_to_date(proj, "landmarks", "CROWD=simulated")  # the default: nothing changes
    assert not up_to_date(proj, "ranker", "CROWD=app")
    r = make(proj, "-n", "judgements", "CROWD=bogus")
    assert r.returncode == 2 and "CROWD must be simulated or app" in r.stderr


def test_export_and_evaluate_variables(proj):
    assert up_to_date(proj, "export", "ALLOW_UNREVIEWED=0")
    r = make(proj, "-n", "evaluate", "ALLOW_UNREVIEWED=1")
    assert "pipeline export --region tiny --version v1 --allow-unreviewed" in r.stdout
    assert "pipeline evaluate" in r.stdout
    r = make(proj, "-n", "export", "RELEASE_URL=https://example.org/ds")
    assert "--url https://example.org/ds" in r.stdout
    # eval/ is not versioned, so another VERSION reruns the evaluation even where that release is up to date.
    (proj / "data" / REGION / "release" / "v2").mkdir()
    shutil.copy2(proj / "data" / REGION / "release" / "v1" / "checksums.sha256",
                 proj / "data" / REGION / "release" / "v2" / "checksums.sha256")
    assert up_to_date(proj, "export", "VERSION=v2")
    assert not up_to_date(proj, "evaluate", "VERSION=v2")


def test_code_edits_rerun_exactly_the_stages_that_run_that_code(proj):
    touch(proj / "pipeline" / "export.py")
    assert up_to_date(proj, "curate")
    assert not up_to_date(proj, "export")
    touch(proj / "core" / "io.py")  # the shared I/O module (pipeline/_io.py before core/), which both run
    assert not up_to_date(proj, "graph")
    assert not up_to_date(proj, "routes")


def test_the_stage_dependency_lists_are_complete_and_specific():
    routes = _deps.closure("pipeline.routes")
    assert {"pipeline/routes.py", "pipeline/graph.py", "core/io.py", "pipeline/config.py",
            "pipeline/__init__.py"} <= set(routes)
    panos = _deps.closure("pipeline.panoramas.stage")
    assert "pipeline/panoramas/render.py" in panos  # a provider imported inside a function
    assert not {"pipeline/export.py", "pipeline/curate.py"} & set(panos)
    export = _deps.closure("pipeline.export")
    app = _deps.closure("annotation_ui.__main__")
    assert "annotation_ui/migrations/versions/0001_initial_schema.py" in app  # the "migrations" folder db.py names
    if (ROOT / "navigation" / "__init__.py").is_file():
        assert any(p.startswith("navigation/") for p in export)
        assert any(p.startswith("navigation/") for p in _deps.closure("navigation.evaluate"))
    assert all((ROOT / p).is_file() for p in routes + panos + export + app)


def test_a_stage_cli_module_brings_its_implementation():
    # The Makefile names each stage's CLI module; its run() imports the implementation inside the function.
    stages = {"osm": "pipeline/osm.py", "graph": "pipeline/graph.py", "routes": "pipeline/routes.py",
              "panos": "pipeline/panoramas/stage.py", "landmarks": "pipeline/landmarks.py",
              "curate": "pipeline/curate.py"}
    for stage, impl in stages.items():
        files = _deps.closure(f"pipeline.cli.{stage}")
        assert {impl, f"pipeline/cli/{stage}.py", "pipeline/cli/__init__.py"} <= set(files)
    assert "pipeline/panoramas/render.py" in _deps.closure("pipeline.cli.panos")
