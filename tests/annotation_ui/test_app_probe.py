"""What an outside probe of `make serve` found (issue 14, findings 1-4, 7 and 8), each held shut.

1. spoofed Prolific and MTurk arrivals; 2. bearer links in the log, invites that
never expired and could not be revoked; 3. the admin export overwriting the
ranker's input; 4. an admin cookie that outlived sign-out; 7. a login lockout
that locked the admin out; 8. a blocked worker who could still hand in.
"""

from __future__ import annotations

import datetime as dt
import logging
import re
import threading

import pytest
import requests
import sqlalchemy as sa
from app_helpers import (
    DB_PARAMS,
    PASSWORD,
    REGION,
    arrive,
    claim,
    count,
    csrf_of,
    db_url_for,
    make_app,
    qualify_directly,
    route_form,
)
from botocore.stub import Stubber

from annotation_ui import db, security
from annotation_ui.models import Assignment, Submission, Worker

PID, STUDY, SESSION = "5f" + "a" * 22, "6b" + "c" * 22, "7d" + "e" * 22
FORGED_SESSION = "7d" + "0" * 22
MTURK = {"assignmentId": "3AAAAAAAAAAAAAAAAAAAAAAAAAAAAA", "hitId": "3HHHHHHHHHHHHHHHHHHHHHHHHHHHHH",
         "workerId": "A1WORKER0000", "turkSubmitTo": "https://workersandbox.mturk.com"}


def _ticket_base(r) -> str:
    assert r.status_code == 303, r.get_data(as_text=True)
    return re.match(r"^(/w/[^/]+)/", r.headers["Location"]).group(1)


def _dispose(app):
    app.extensions["t2n_db"]["engine"].dispose()


# -- 1. arrivals that cannot be verified ------------------------------------------------
@pytest.fixture
def no_platform_credentials(monkeypatch):
    for k in ("PROLIFIC_TOKEN", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_PROFILE"):
        monkeypatch.delenv(k, raising=False)


@pytest.mark.parametrize("platform, args", [
    ("prolific", {"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION}),
    ("mturk", MTURK),
])
def test_a_platform_whose_arrivals_cannot_be_verified_is_off_unless_opted_in(tmp_path, caplog, no_platform_credentials,
                                                                            platform, args):
    caplog.set_level(logging.WARNING, logger="annotation_ui")
    (tmp_path / "off").mkdir()
    (tmp_path / "on").mkdir()
    app = make_app(tmp_path / "off", CROWD_PLATFORMS=f"selfhosted,{platform}", PROLIFIC_COMPLETION_CODE="C0DE1234")
    assert app.config["PLATFORMS_IN_USE"] == ("selfhosted",)
    assert f"{platform} is OFF although CROWD_PLATFORMS names it" in caplog.text
    assert "works (and is paid) in their name" in caplog.text or "works in their name" in caplog.text
    r = app.test_client().get("/", query_string=args)
    assert r.status_code == 403 and count(app, Worker) == 0
    _dispose(app)

    caplog.clear()
    app = make_app(tmp_path / "on", CROWD_PLATFORMS=f"selfhosted,{platform}", PROLIFIC_COMPLETION_CODE="C0DE1234",
                   ALLOW_UNVERIFIED_ARRIVALS=platform)
    assert platform in app.config["PLATFORMS_IN_USE"]
    assert f"{platform} arrivals are NOT verified" in caplog.text and "in their name" in caplog.text
    assert app.test_client().get("/", query_string=args).status_code == 303
    _dispose(app)


def test_allow_unverified_arrivals_must_name_known_platforms(tmp_path):
    with pytest.raises(ValueError, match="ALLOW_UNVERIFIED_ARRIVALS names unknown platforms"):
        make_app(tmp_path, publish=False, ALLOW_UNVERIFIED_ARRIVALS="prolifc")


@pytest.fixture
def unverified_app(tmp_path, no_platform_credentials):
    app = make_app(tmp_path, CROWD_PLATFORMS="selfhosted,prolific,mturk", PROLIFIC_COMPLETION_CODE="C0DE1234",
                   ALLOW_UNVERIFIED_ARRIVALS="prolific,mturk")
    yield app
    _dispose(app)


def test_a_forged_prolific_arrival_never_reaches_the_participants_work(unverified_app):
    app = unverified_app
    real = app.test_client()
    base = _ticket_base(real.get("/", query_string={"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION}))
    qualify_directly(app, PID, platform="prolific")
    path, _ = claim(real, base, "describe")
    aid = path.rsplit("/", 1)[1]
    home = real.get(base + "/").get_data(as_text=True)
    assert f"/task/{aid}" in home  # the participant sees their task in progress

    # Somebody types the participant's id with a session of their own.
    forger = app.test_client()
    fbase = _ticket_base(forger.get("/", query_string={"PROLIFIC_PID": PID, "STUDY_ID": STUDY,
                                                       "SESSION_ID": FORGED_SESSION}))
    fhome = forger.get(fbase + "/").get_data(as_text=True)
    assert aid not in fhome
    assert forger.get(f"{fbase}/task/{aid}").status_code == 404
    assert forger.post(f"{fbase}/task/{aid}/return", data={"csrf_token": "x"}).status_code == 404
    # Claiming gives the forger a task of their own, never the participant's lease.
    fpath, _ = claim(forger, fbase, "describe")
    assert fpath.rsplit("/", 1)[1] != aid
    with app.app_context():
        a = db.session().get(Assignment, aid)
        assert (a.status, a.worker_id, a.external_assignment_id) == ("leased", f"prolific:{PID}", SESSION)
    # And somebody else cannot come in with the participant's own session.
    other = "5f" + "9" * 22
    r = app.test_client().get("/", query_string={"PROLIFIC_PID": other, "STUDY_ID": STUDY, "SESSION_ID": SESSION})
    assert r.status_code == 403 and "belongs to another worker" in r.get_data(as_text=True)
    # The participant goes on undisturbed.
    assert real.get(path).status_code == 200


def _stubbed_mturk(app):
    import boto3

    from annotation_ui.platforms.mturk import SANDBOX_ENDPOINT, MTurkRequester

    client = boto3.client("mturk", region_name="us-east-1", endpoint_url=SANDBOX_ENDPOINT,
                          aws_access_key_id="AKIDEXAMPLE", aws_secret_access_key="secret")
    stub = Stubber(client)
    platform = app.extensions["t2n_platforms"]["mturk"]
    platform._requester = MTurkRequester(client=client)
    return stub


@pytest.fixture
def verifying_mturk_app(tmp_path, monkeypatch):
    monkeypatch.delenv("AWS_ACCESS_KEY_ID", raising=False)
    app = make_app(tmp_path, CROWD_PLATFORMS="selfhosted,mturk", MTURK_VERIFY_ARRIVAL="on")
    yield app
    _dispose(app)


def _hit(hit_id=MTURK["hitId"]):
    return {"HIT": {"HITId": hit_id, "HITTypeId": "3TYPE00000000", "HITStatus": "Assignable", "MaxAssignments": 3}}


def test_an_mturk_arrival_must_be_for_a_hit_of_this_requester(verifying_mturk_app):
    app = verifying_mturk_app
    assert app.config["PLATFORMS_IN_USE"] == ("selfhosted", "mturk")
    stub = _stubbed_mturk(app)
    # A HIT MTurk does not know for this requester: turned away, nothing written.
    stub.add_client_error("get_hit", service_error_code="RequestError", http_status_code=400,
                          expected_params={"HITId": MTURK["hitId"]})
    # A live HIT whose assignment is not submitted yet (GetAssignment knows only submitted ones): let in.
    stub.add_response("get_hit", _hit(), {"HITId": MTURK["hitId"]})
    stub.add_client_error("get_assignment", service_error_code="RequestError", http_status_code=400,
                          expected_params={"AssignmentId": MTURK["assignmentId"]})
    with stub:
        r = app.test_client().get("/", query_string=MTURK)
        assert r.status_code == 403 and "not one this site published" in r.get_data(as_text=True)
        assert count(app, Worker) == 0
        r = app.test_client().get("/", query_string=MTURK)
        assert r.status_code == 303
        # Remembered: a reload asks MTurk nothing more.
        assert app.test_client().get("/", query_string=MTURK).status_code == 303
        stub.assert_no_pending_responses()


def test_an_mturk_assignment_of_another_worker_is_turned_away(verifying_mturk_app):
    app = verifying_mturk_app
    stub = _stubbed_mturk(app)
    stub.add_response("get_hit", _hit(), {"HITId": MTURK["hitId"]})
    stub.add_response("get_assignment",
                      {"Assignment": {"AssignmentId": MTURK["assignmentId"], "WorkerId": "A9REALWORKER",
                                      "HITId": MTURK["hitId"], "AssignmentStatus": "Submitted"}},
                      {"AssignmentId": MTURK["assignmentId"]})
    with stub:
        r = app.test_client().get("/", query_string=MTURK)
    assert r.status_code == 403 and "another worker" in r.get_data(as_text=True)
    assert count(app, Worker) == 0


def test_when_mturk_cannot_be_asked_the_arrival_waits(verifying_mturk_app, caplog):
    app = verifying_mturk_app
    stub = _stubbed_mturk(app)
    stub.add_client_error("get_hit", service_error_code="ServiceFault", http_status_code=500)
    with stub:
        r = app.test_client().get("/", query_string=MTURK)
    assert r.status_code == 403 and "wait a minute" in r.get_data(as_text=True)
    assert "Could not confirm MTurk HIT" in caplog.text and count(app, Worker) == 0


# -- 2. bearer links in the log; invites that expire and can be revoked ------------------
def test_the_request_log_redacts_tickets_and_invite_tokens_and_names_no_server(app, caplog):
    from werkzeug.serving import make_server

    from annotation_ui.cli import _NoServerHeader
    from annotation_ui.security import redact_url_filter

    token = re.search(r"token=([^&]+)", _invite(app, "logged")).group(1)
    server = make_server("127.0.0.1", 0, app, threaded=True, request_handler=_NoServerHeader)  # as `serve` runs it
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    logger = logging.getLogger("werkzeug")
    logger.addFilter(redact_url_filter)  # what `serve` installs
    caplog.set_level(logging.INFO, logger="werkzeug")
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_port}"
        r = requests.get(f"{url}/?token={token}", allow_redirects=False, timeout=10)
        ticket_path = r.headers["Location"]
        home = requests.get(url + ticket_path, timeout=10)
        assert home.status_code == 200
        assert "Server" not in r.headers and "Server" not in home.headers  # no Werkzeug/Python versions
    finally:
        server.shutdown()
        thread.join(timeout=10)
        logger.removeFilter(redact_url_filter)
    ticket = ticket_path.split("/")[2]
    lines = [r.getMessage() for r in caplog.records if r.name == "werkzeug"]
    assert len(lines) >= 2, lines
    assert token not in caplog.text and ticket not in caplog.text
    assert any("token=<redacted>" in ln for ln in lines) and any("/w/<redacted>/" in ln for ln in lines)


def _invite(app, worker: str, *extra: str) -> str:
    r = app.test_cli_runner().invoke(args=["invite", worker, "--base-url", "http://localhost", *extra])
    assert r.exit_code == 0, r.output
    return r.stdout.strip()


def _open(app, link: str):
    return app.test_client().get(link.replace("http://localhost", ""))


def test_invites_expire_by_default(app, monkeypatch):
    import itsdangerous.timed

    from annotation_ui.models import Invite

    link = _invite(app, "late")
    with app.app_context():
        inv = db.session().scalar(sa.select(Invite))
        assert (inv.expires_at - inv.created_at) == dt.timedelta(seconds=app.config["INVITE_MAX_AGE_S"]) \
            == dt.timedelta(days=14)
    short = _invite(app, "brief", "--days", "1")  # a link made for a shorter time carries its own age
    assert _open(app, link).status_code == 303 and _open(app, short).status_code == 303
    now = itsdangerous.timed.TimestampSigner.get_timestamp
    later = [0]
    monkeypatch.setattr(itsdangerous.timed.TimestampSigner, "get_timestamp", lambda self: now(self) + later[0])
    later[0] = 2 * 86400
    assert _open(app, link).status_code == 303
    r = _open(app, short)
    assert r.status_code == 403 and "This invitation link has expired" in r.get_data(as_text=True)
    later[0] = 15 * 86400
    r = _open(app, link)
    assert r.status_code == 403 and "This invitation link has expired" in r.get_data(as_text=True)


@pytest.mark.parametrize("bad", [0, -5, "soon"])
def test_invites_cannot_be_made_to_last_forever(tmp_path, bad):
    with pytest.raises(ValueError, match="INVITE_MAX_AGE_S must be a positive number of seconds"):
        make_app(tmp_path, publish=False, INVITE_MAX_AGE_S=bad)


def test_one_invite_is_revoked_with_the_tickets_made_from_it(tmp_path):
    app = make_app(tmp_path, INVITE_REVOCATION_CHECK_S=0.0)
    link, spare = _invite(app, "leaky"), _invite(app, "leaky")
    r = _open(app, link)
    base = _ticket_base(r)
    c = app.test_client()
    assert c.get(base + "/").status_code == 200
    out = app.test_cli_runner().invoke(args=["revoke-invite", link])
    assert out.exit_code == 0 and "Revoked 1 invite." in out.output
    r = _open(app, link)
    assert r.status_code == 403 and "This invitation was withdrawn" in r.get_data(as_text=True)
    r = c.get(base + "/")  # the ticket made from it earlier
    assert r.status_code == 403 and "withdrawn" in r.get_data(as_text=True)
    # The worker is not blocked: their other invite still works.
    assert _open(app, spare).status_code == 303
    with app.app_context():
        assert not db.session().get(Worker, "selfhosted:leaky").blocked
    bad = app.test_cli_runner().invoke(args=["revoke-invite", "not-a-link"])
    assert bad.exit_code == 2 and "nothing was revoked" in bad.output
    _dispose(app)


def test_the_admin_revokes_an_invite_from_the_invite_page(tmp_path):
    from annotation_ui.models import Invite

    app = make_app(tmp_path, INVITE_REVOCATION_CHECK_S=0.0)
    c = app.test_client()
    assert c.post("/admin/login", data={"password": PASSWORD}).status_code == 303
    page = c.get("/admin/invite").get_data(as_text=True)
    for bad in ("0", "366", "\u00b2", "1e3"):
        r = c.post("/admin/invite", data={"csrf_token": csrf_of(page), "workers": "dora", "days": bad})
        assert r.status_code == 400
        assert "Valid for (days) must be a whole number from 1 to 365" in r.get_data(as_text=True)
    r = c.post("/admin/invite", data={"csrf_token": csrf_of(page), "workers": "dora", "days": "3"})
    html = r.get_data(as_text=True)
    link = re.search(r'<a href="(http://localhost/\?token=[^"]+)"', html).group(1)
    assert _open(app, link).status_code == 303
    with app.app_context():
        inv = db.session().scalar(sa.select(Invite).where(Invite.worker_id == "dora"))
        assert inv.expires_at - inv.created_at == dt.timedelta(days=3)
    r = c.post(f"/admin/invite/{inv.id}/revoke", data={"csrf_token": csrf_of(html)})
    assert r.status_code == 303 and "was+revoked" in r.headers["Location"]
    assert _open(app, link).status_code == 403
    assert "revoked" in c.get("/admin/invite").get_data(as_text=True)
    _dispose(app)


def test_rotating_the_secret_revokes_every_invite(tmp_path, monkeypatch):
    monkeypatch.delenv("SECRET_KEY", raising=False)
    app = make_app(tmp_path, SECRET_KEY="")  # the key comes from the instance folder
    key_file = tmp_path / "instance" / "secret_key"
    before = key_file.read_text()
    links = [_invite(app, w) for w in ("ann", "ben")]
    assert all(_open(app, ln).status_code == 303 for ln in links)
    r = app.test_cli_runner().invoke(args=["rotate-secret", "--yes"])
    assert r.exit_code == 0 and "restart the app" in r.output
    assert key_file.read_text() != before and (key_file.stat().st_mode & 0o777) == 0o600
    _dispose(app)
    again = make_app(tmp_path, SECRET_KEY="", publish=False)
    assert all(_open(again, ln).status_code == 403 for ln in links)
    _dispose(again)


# -- 3. the admin export ---------------------------------------------------------------
def test_the_admin_export_never_touches_the_pipeline_files(tmp_path):
    app = make_app(tmp_path, own_data=True)
    crowd = tmp_path / "data" / REGION / "crowd"
    crowd.mkdir(parents=True, exist_ok=True)
    ranker_input = crowd / "judgements.jsonl"
    ranker_input.write_text('{"pair_id": "p1", "winner": "a", "source": "simulated"}\n')
    c = app.test_client()
    assert c.post("/admin/login", data={"password": PASSWORD}).status_code == 303
    token = csrf_of(c.get("/admin/").get_data(as_text=True))
    r = c.post("/admin/export", data={"csrf_token": token})
    assert r.status_code == 409 and "nothing was exported" in r.get_data(as_text=True)
    assert not (crowd / "exports").exists()
    # One description, then export: a new dated folder, the pipeline's file as it was.
    w = app.test_client()
    base = arrive(w, "exporter")
    qualify_directly(app, "exporter")
    path, html = claim(w, base, "describe")
    assert w.post(path, data=route_form(html)).status_code == 303
    r = c.post("/admin/export", data={"csrf_token": token})
    assert r.status_code == 200, r.get_data(as_text=True)
    (folder,) = (crowd / "exports").iterdir()
    assert re.fullmatch(r"\d{8}T\d{6}Z", folder.name)
    assert len((folder / "descriptions.jsonl").read_text().splitlines()) == 1
    assert (folder / "judgements.jsonl").read_text() == ""
    assert ranker_input.read_text() == '{"pair_id": "p1", "winner": "a", "source": "simulated"}\n'
    # A second export gets a folder of its own.
    assert c.post("/admin/export", data={"csrf_token": token}).status_code == 200
    assert len(list((crowd / "exports").iterdir())) == 2
    # The CLI, into the pipeline's own folder: the empty kind keeps its file.
    out = app.test_cli_runner().invoke(args=["export", "--out", str(crowd)])
    assert out.exit_code == 0, out.output
    assert "left as they were" in out.output and "judgements.jsonl" in out.output
    assert ranker_input.read_text().startswith('{"pair_id": "p1"')
    assert len((crowd / "descriptions.jsonl").read_text().splitlines()) == 1
    _dispose(app)


def test_an_empty_cli_export_writes_nothing(app, tmp_path):
    out = tmp_path / "nothing"
    r = app.test_cli_runner().invoke(args=["export", "--out", str(out)])
    assert r.exit_code == 2 and "nothing was exported" in r.output
    assert not out.exists()


# -- 4. admin sessions -----------------------------------------------------------------
def _signed_in(app):
    c = app.test_client()
    assert c.post("/admin/login", data={"password": PASSWORD}).status_code == 303
    assert c.get("/admin/").status_code == 200
    return c


def _copy(app, c):
    other = app.test_client()
    other.set_cookie("session", c.get_cookie("session").value)
    return other


@pytest.mark.parametrize("kind", DB_PARAMS)
def test_sign_out_ends_every_copy_of_the_admin_cookie(tmp_path, kind):
    app = make_app(tmp_path, db_url_for(kind, tmp_path))
    c = _signed_in(app)
    w = app.test_client()
    arrive(w, "victim")
    token = csrf_of(c.get("/admin/workers").get_data(as_text=True))
    copy = _copy(app, c)
    assert copy.get("/admin/").status_code == 200  # a copy works while the session lives
    assert c.post("/admin/logout", data={"csrf_token": token}).status_code == 303
    assert copy.get("/admin/").status_code == 302
    r = copy.post("/admin/workers/selfhosted:victim/block", data={"csrf_token": token, "reason": "x"})
    assert r.status_code == 302 and "/admin/login" in r.headers["Location"]
    with app.app_context():
        assert not db.session().get(Worker, "selfhosted:victim").blocked
    assert copy.get("/api/admin/progress").status_code == 401
    _dispose(app)


def test_a_new_admin_password_ends_the_old_sessions(tmp_path):
    app = make_app(tmp_path, publish=False)
    c = _signed_in(app)
    cookie = c.get_cookie("session").value
    # The same database, restarted with a new password.
    new = make_app(tmp_path, publish=False, ADMIN_PASSWORD="a brand new password")
    old = new.test_client()
    old.set_cookie("session", cookie)
    assert old.get("/admin/").status_code == 302
    assert new.test_client().post("/admin/login", data={"password": PASSWORD}).status_code == 401
    assert new.test_client().post("/admin/login", data={"password": "a brand new password"}).status_code == 303
    _dispose(app)
    _dispose(new)


def test_an_idle_admin_session_ends(app, monkeypatch):
    import time

    c = _signed_in(app)
    t0 = time.time()
    monkeypatch.setattr(security.time, "time", lambda: t0 + 25 * 60)
    assert c.get("/admin/").status_code == 200  # used: the idle clock starts again
    monkeypatch.setattr(security.time, "time", lambda: t0 + 50 * 60)
    assert c.get("/admin/").status_code == 200
    monkeypatch.setattr(security.time, "time", lambda: t0 + 50 * 60 + app.config["ADMIN_IDLE_TIMEOUT_S"] + 1)
    assert c.get("/admin/").status_code == 302


# -- 7. the sign-in throttle -------------------------------------------------------------
class _Clock:
    def __init__(self, monkeypatch):
        self.t = dt.datetime(2026, 12, 17, 12, 0, tzinfo=dt.timezone.utc)
        monkeypatch.setattr(security, "_now", lambda: self.t)

    def wait(self, s: float) -> None:
        self.t += dt.timedelta(seconds=s)


def _login(app, password, addr="10.0.0.1"):
    return app.test_client().post("/admin/login", data={"password": password}, environ_base={"REMOTE_ADDR": addr})


@pytest.mark.parametrize("kind", DB_PARAMS)
def test_wrong_passwords_grow_a_wait_that_every_process_shares(tmp_path, monkeypatch, kind):
    from annotation_ui.models import LoginThrottle

    clock = _Clock(monkeypatch)
    url = db_url_for(kind, tmp_path)
    one = make_app(tmp_path, url, publish=False)
    two = make_app(tmp_path, url, publish=False)  # a second gunicorn worker on the same database
    free = one.config["ADMIN_LOGIN_FREE_FAILURES_PER_ADDRESS"]
    for k in range(free):
        assert _login(one if k % 2 else two, "guess").status_code == 401
    assert _login(one, "guess").status_code == 401  # past the free ones: the wait starts at 1 s
    r = _login(two, PASSWORD)
    assert r.status_code == 429 and r.headers["Retry-After"] == "1"
    assert "Please wait 1 s" in r.get_data(as_text=True)
    clock.wait(1)
    assert _login(two, "guess").status_code == 401
    assert _login(one, PASSWORD).headers["Retry-After"] == "2"  # doubled
    clock.wait(2)
    assert _login(one, PASSWORD).status_code == 303  # the right one, once the wait is over
    with one.app_context():
        assert db.session().scalars(sa.select(LoginThrottle)).all() == []  # and it forgets
    _dispose(one)
    _dispose(two)


def test_an_attacker_on_one_address_cannot_keep_the_admin_out_from_another(app, monkeypatch):
    clock = _Clock(monkeypatch)
    cap = app.config["ADMIN_LOGIN_MAX_DELAY_PER_ACCOUNT_S"]
    guesses = 0
    while guesses < 60:  # the attacker guesses as fast as the throttle lets them
        r = _login(app, f"guess-{guesses}", addr="203.0.113.7")
        if r.status_code == 429:
            clock.wait(int(r.headers["Retry-After"]))
            continue
        assert r.status_code == 401
        guesses += 1
    attacker_wait = int(_login(app, PASSWORD, addr="203.0.113.7").headers["Retry-After"])
    assert attacker_wait > 10 * cap  # the attacker's own address waits long
    r = _login(app, PASSWORD, addr="198.51.100.2")
    if r.status_code == 429:  # the admin, elsewhere, waits at most the account's cap
        assert int(r.headers["Retry-After"]) <= cap
        clock.wait(int(r.headers["Retry-After"]))
        r = _login(app, PASSWORD, addr="198.51.100.2")
    assert r.status_code == 303


# -- 8. a blocked worker ---------------------------------------------------------------
def test_a_blocked_worker_cannot_finish_with_a_token_from_before(app):
    w = app.test_client()
    base = arrive(w, "blocked-later")
    qualify_directly(app, "blocked-later")
    path, html = claim(w, base, "rank")
    assert w.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "left"}).status_code == 303
    home = w.get(base + "/").get_data(as_text=True)
    finish = csrf_of(home[home.index("/finish"):])
    admin = _signed_in(app)
    token = csrf_of(admin.get("/admin/workers").get_data(as_text=True))
    assert admin.post("/admin/workers/selfhosted:blocked-later/block",
                      data={"csrf_token": token, "reason": "copied answers"}).status_code == 303
    r = w.post(base + "/finish", data={"csrf_token": finish})
    assert r.status_code == 403 and "can no longer take tasks" in r.get_data(as_text=True)
    assert "Location" not in r.headers
    assert count(app, Submission) == 1
