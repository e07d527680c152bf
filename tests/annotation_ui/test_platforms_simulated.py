"""The simulated crowd's platform: off unless SIMULATED_CROWD, its own signed tokens, source from the platform."""

from __future__ import annotations

import ast
import time

import pytest
from _paths import ROOT

from annotation_ui.platforms import (
    PLATFORMS,
    PlatformConfigError,
    PlatformError,
    get_platform,
    make_invite_token,
    make_simulated_token,
    simulated_arrival_path,
)
from annotation_ui.platforms.simulated import ARRIVAL_PATH, SALT, SimulatedPlatform
from annotation_ui.settings import SettingsError, platforms_in_use, validate

SECRET = "test-secret-key-for-the-simulated-crowd"
ON = {"SECRET_KEY": SECRET, "SIMULATED_CROWD": True}


@pytest.mark.parametrize("settings", [{"SECRET_KEY": SECRET}, {"SECRET_KEY": SECRET, "SIMULATED_CROWD": False},
                                      {"SECRET_KEY": SECRET, "SIMULATED_CROWD": "true"}])
def test_off_unless_the_settings_switch_it_on(settings):
    with pytest.raises(PlatformConfigError, match="^The simulated crowd platform is off: .*SIMULATED_CROWD = True"):
        get_platform("simulated", settings)


def test_arrivals_say_simulated():
    p = get_platform("simulated", ON)
    assert isinstance(p, SimulatedPlatform) and PLATFORMS["simulated"] is SimulatedPlatform
    a = p.arrival({"token": make_simulated_token("sim-001", SECRET)})
    assert (a.platform, a.worker_id, a.preview) == ("simulated", "sim-001", False) and a.invite_id
    assert p.arrival({"token": p.make_token("worker-7")}).worker_id == "worker-7"
    assert p.completion(a, local_assignment_id="x", answer={}) == {"kind": "redirect", "url": "/thanks"}
    assert SECRET not in repr(p)


def test_tokens_are_its_own_and_signed_with_the_app_secret():
    sim, selfhosted = get_platform("simulated", ON), get_platform("selfhosted", ON)
    invite = make_invite_token("sim-001", SECRET)  # a self-hosted invite: never a simulated worker
    with pytest.raises(PlatformError, match="not valid"):
        sim.arrival({"token": invite})
    with pytest.raises(PlatformError, match="not valid"):
        selfhosted.arrival({"token": make_simulated_token("sim-001", SECRET)})
    with pytest.raises(PlatformError, match="not valid"):
        sim.arrival({"token": make_simulated_token("sim-001", "another-secret")})
    with pytest.raises(PlatformError, match="needs your invitation link"):
        sim.arrival({})


def test_tokens_expire(monkeypatch):
    token = make_simulated_token("sim-001", SECRET, max_age_s=10)
    p = get_platform("simulated", ON)
    assert p.arrival({"token": token}).worker_id == "sim-001"
    now = time.time()
    monkeypatch.setattr(time, "time", lambda: now + 60)
    with pytest.raises(PlatformError, match="expired"):
        p.arrival({"token": token})


def test_refuses_the_invite_salt_as_its_own():
    with pytest.raises(PlatformConfigError, match="INVITE_SALT is 'talk2nav.simulated-crowd.v1'"):
        get_platform("simulated", {**ON, "INVITE_SALT": SALT})


def test_settings_put_it_in_use_only_with_simulated_crowd():
    assert platforms_in_use({}) == ("selfhosted",)
    assert platforms_in_use({"SIMULATED_CROWD": True}) == ("selfhosted", "simulated")
    assert platforms_in_use({"CROWD_PLATFORMS": "selfhosted,simulated", "SIMULATED_CROWD": True}) == (
        "selfhosted", "simulated")
    with pytest.raises(SettingsError, match="^CROWD_PLATFORMS names 'simulated', the labelled simulated crowd; only "
                                            "SIMULATED_CROWD = True switches it on"):
        platforms_in_use({"CROWD_PLATFORMS": "selfhosted,simulated"})
    with pytest.raises(SettingsError, match="^SIMULATED_CROWD must be True or False, got 'yes'"):
        validate({"REGION": "testville", "PORT": 5000, "SIMULATED_CROWD": "yes"})


def test_base_names_no_concrete_platform():
    """The factory lives in registry.py: base.py imports no platform module (no cycle, not even in a function)."""
    tree = ast.parse((ROOT / "annotation_ui" / "platforms" / "base.py").read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level}
    assert not imported & {"selfhosted", "prolific", "mturk", "simulated", "registry", None}


# -- in the app -------------------------------------------------------------------------------
def _arrive(client, path: str):
    r = client.get(path)
    return r.status_code, r.headers.get("Location", "")


def _worker(app, key: str):
    from annotation_ui import db
    from annotation_ui.models import Worker

    with app.app_context():
        w = db.session().get(Worker, key)
        return None if w is None else (w.platform, w.source)


def test_the_app_takes_the_simulated_crowd_only_when_switched_on(tmp_path):
    from app_helpers import SECRET as APP_SECRET
    from app_helpers import make_app

    (tmp_path / "off").mkdir()
    (tmp_path / "on").mkdir()
    off = make_app(tmp_path / "off", publish=False)
    try:
        c = off.test_client()
        status, _ = _arrive(c, simulated_arrival_path("sim-001", APP_SECRET))
        assert status == 403 and _worker(off, "simulated:sim-001") is None
        # A self-hosted invite is a person, whatever the id says: no id prefix makes a worker simulated.
        status, _ = _arrive(c, "/?token=" + make_invite_token("sim-002", APP_SECRET))
        assert status == 303 and _worker(off, "selfhosted:sim-002") == ("selfhosted", "human")
    finally:
        off.extensions["t2n_db"]["engine"].dispose()

    on = make_app(tmp_path / "on", publish=False, SIMULATED_CROWD=True)
    try:
        c = on.test_client()
        status, loc = _arrive(c, simulated_arrival_path("sim-001", APP_SECRET))
        assert status == 303 and loc.startswith("/w/")
        assert _worker(on, "simulated:sim-001") == ("simulated", "simulated")
        status, _ = _arrive(c, f"{ARRIVAL_PATH}?token=" + make_invite_token("sim-003", APP_SECRET))
        assert status == 403 and _worker(on, "simulated:sim-003") is None
        status, _ = _arrive(c, "/?token=" + make_simulated_token("sim-004", APP_SECRET))
        assert status == 403 and _worker(on, "selfhosted:sim-004") is None
    finally:
        on.extensions["t2n_db"]["engine"].dispose()


# -- a crowd pass says what went wrong ----------------------------------------------------------
def _crowd_pass(tmp_path, monkeypatch, *, gold: bool, n_workers: int = 4):
    from app_helpers import REGION, build_region

    from annotation_ui.simulated import __main__ as simulate

    data = tmp_path / "data"
    build_region(data, gold=gold)
    for k, v in {"TALK2NAV_DATA": str(data), "ANNOTATION_UI_INSTANCE": str(tmp_path / "instance"),
                 "SECRET_KEY": "test-secret-for-the-crowd-pass", "DATABASE_URL": f"sqlite:///{tmp_path / 'app.db'}",
                 "REGION": REGION}.items():
        monkeypatch.setenv(k, v)
    return simulate.main(["--region", REGION, "--data-dir", str(data), "--through-app", "--out",
                          str(tmp_path / "crowd"), "--n-workers", str(n_workers)])


def test_a_pass_in_which_nobody_qualifies_says_why_and_fails(tmp_path, monkeypatch, capsys):
    """Workers who cannot tell the gold pairs apart: each one's reasons, one line each, then exit 1."""
    from annotation_ui.simulated.client import SimWorker

    monkeypatch.setattr(SimWorker, "_choose_pair", lambda self, page, item_id, values: "tie")
    assert _crowd_pass(tmp_path, monkeypatch, gold=True) == 1
    err = capsys.readouterr().err.splitlines()
    refused = [line for line in err if " did not qualify: " in line]
    assert len(refused) == 4 and all("In the comparison part, 0 of " in line for line in refused), err
    assert err[-1].startswith("error: the simulated crowd stored no route description (0 of 4 workers qualified")
    assert not (tmp_path / "crowd" / "descriptions.jsonl").exists()


def test_a_pass_prints_every_error_and_goes_on(tmp_path, monkeypatch, capsys):
    """One worker whose answers fail: its error is printed and counted, the others' work is exported."""
    from annotation_ui.simulated.client import CrowdHTTPError, SimWorker

    real = SimWorker._describe_fields

    def flaky(self, html_text, fields):
        if self.worker_id == "sim-002":
            msg = f"Simulated worker {self.worker_id}: the route page went away"
            raise CrowdHTTPError(msg)
        return real(self, html_text, fields)

    monkeypatch.setattr(SimWorker, "_describe_fields", flaky)
    assert _crowd_pass(tmp_path, monkeypatch, gold=False, n_workers=5) == 0
    captured = capsys.readouterr()
    errors = [line for line in captured.err.splitlines() if line.startswith("simulated crowd error: ")]
    # sim-002 fails in the describe pass, in the mop-up, and when it follows (its qualification route too).
    assert errors and all("sim-002: the route page went away" in e for e in errors), captured.err
    assert (tmp_path / "crowd" / "descriptions.jsonl").read_text().strip()


def test_a_second_pass_on_a_finished_database_exports_what_it_holds(tmp_path, monkeypatch, capsys):
    """`make demo` again after a config change: every describe slot is done, so nothing new, and that is no error."""
    assert _crowd_pass(tmp_path, monkeypatch, gold=False, n_workers=5) == 0
    first = (tmp_path / "crowd" / "descriptions.jsonl").read_text()
    (tmp_path / "crowd" / "descriptions.jsonl").unlink()
    assert _crowd_pass(tmp_path, monkeypatch, gold=False, n_workers=5) == 0
    assert "error:" not in capsys.readouterr().err
    again = (tmp_path / "crowd" / "descriptions.jsonl").read_text()
    assert again.strip() and len(again.splitlines()) == len(first.splitlines())
