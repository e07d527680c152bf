"""Prolific: arrival checks, completion redirect, and the API client against a fake server on 127.0.0.1."""

from __future__ import annotations

import json
import logging
import threading
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

import pytest

from annotation_ui.platforms import PlatformConfigError, PlatformError, get_platform
from annotation_ui.platforms.prolific import ProlificAPIError, ProlificClient, study_url_with_placeholders

PID = "5f1e2d3c4b5a69788796a5b4"
STUDY = "60aca280709ee40ec37d4885"
SESSION = "625d4a831bcda2d59ac5a251"
TOKEN = "sekrit-token-value-123"
SETTINGS = {"PROLIFIC_COMPLETION_CODE": "C1A2B3C4"}


# -- arrival / completion --------------------------------------------------------------
def test_arrival_from_url_parameters():
    a = get_platform("prolific", SETTINGS).arrival({"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION})
    assert (a.platform, a.worker_id, a.preview, a.external_assignment_id, a.external_task_id, a.submit_to) == (
        "prolific", PID, False, SESSION, STUDY, None)


@pytest.mark.parametrize(
    "args, message",
    [
        ({"STUDY_ID": STUDY, "SESSION_ID": SESSION},
         "This link is missing its Prolific participant id (PROLIFIC_PID). "
         "Please open the task again from the platform."),
        ({"PROLIFIC_PID": PID.upper(), "STUDY_ID": STUDY, "SESSION_ID": SESSION},
         "This link has an invalid Prolific participant id (PROLIFIC_PID). "
         "Please open the task again from the platform."),
        ({"PROLIFIC_PID": "{{%PROLIFIC_PID%}}", "STUDY_ID": STUDY, "SESSION_ID": SESSION},
         "This link has an invalid Prolific participant id (PROLIFIC_PID). "
         "Please open the task again from the platform."),
        ({"PROLIFIC_PID": PID, "STUDY_ID": STUDY[:-1], "SESSION_ID": SESSION},
         "This link has an invalid Prolific study id (STUDY_ID). Please open the task again from the platform."),
        ({"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": "<script>alert(1)</script>"},
         "This link has an invalid Prolific session id (SESSION_ID). Please open the task again from the platform."),
        ({"PROLIFIC_PID": PID, "STUDY_ID": STUDY},
         "This link is missing its Prolific session id (SESSION_ID). Please open the task again from the platform."),
    ],
)
def test_bad_arrivals(args, message):
    with pytest.raises(PlatformError) as e:
        get_platform("prolific", SETTINGS).arrival(args)
    assert str(e.value) == message


def test_study_allowlist():
    p = get_platform("prolific", {**SETTINGS, "PROLIFIC_STUDY_IDS": "a" * 24})
    with pytest.raises(PlatformError, match="not one this site runs"):
        p.arrival({"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION})


def test_completion_redirects_with_code():
    p = get_platform("prolific", SETTINGS)
    a = p.arrival({"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION})
    assert p.completion(a, local_assignment_id="as-1", answer={"x": "y"}) == {
        "kind": "redirect", "url": "https://app.prolific.com/submissions/complete?cc=C1A2B3C4"}


@pytest.mark.parametrize("code", ["", "no spaces", "x" * 40])
def test_completion_code_is_required(code):
    with pytest.raises(PlatformConfigError, match="PROLIFIC_COMPLETION_CODE"):
        get_platform("prolific", {"PROLIFIC_COMPLETION_CODE": code})


def test_placeholders():
    assert study_url_with_placeholders("https://ex.org/task?region=hel") == (
        "https://ex.org/task?region=hel&PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}")
    with pytest.raises(PlatformConfigError, match="https://"):
        study_url_with_placeholders("http://ex.org/")


# -- fake server -------------------------------------------------------------------------
class FakeProlific:
    """Scripted Prolific API: each request pops the next scripted (status, headers, body) for its route."""

    def __init__(self):
        self.requests: list[dict] = []
        self.script: dict[tuple[str, str], deque] = {}
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def _do(self):
                parts = urlsplit(self.path)
                n = int(self.headers.get("Content-Length") or 0)
                raw = self.rfile.read(n) if n else b""
                outer.requests.append({
                    "method": self.command, "path": parts.path, "query": parse_qs(parts.query),
                    "auth": self.headers.get("Authorization"), "body": json.loads(raw) if raw else None})
                queue = outer.script.get((self.command, parts.path))
                status, headers, body = queue.popleft() if queue else (404, {}, {"error": "not scripted"})
                data = json.dumps(body).encode() if body is not None else b""
                self.send_response(status)
                for k, v in headers.items():
                    self.send_header(k, v)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            do_GET = do_POST = _do

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.server.server_address[1]}/api/v1/"

    def on(self, method, path, *responses):
        self.script.setdefault((method, "/api/v1/" + path), deque()).extend(responses)

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def fake():
    f = FakeProlific()
    yield f
    f.close()


@pytest.fixture
def client(fake):
    waits = []
    c = ProlificClient(TOKEN, base_url=fake.base_url, backoff_s=0.01, sleep=waits.append)
    c.waits = waits
    yield c
    c.close()


def test_token_from_environment(monkeypatch, fake):
    monkeypatch.delenv("PROLIFIC_TOKEN", raising=False)
    with pytest.raises(PlatformConfigError, match="^No Prolific API token: set PROLIFIC_TOKEN in the environment.$"):
        ProlificClient(base_url=fake.base_url)
    monkeypatch.setenv("PROLIFIC_TOKEN", TOKEN)
    c = ProlificClient(base_url=fake.base_url)
    assert TOKEN not in repr(c)


def test_create_and_publish_study(fake, client):
    fake.on("POST", "studies/", (201, {}, {"id": STUDY, "status": "UNPUBLISHED"}))
    fake.on("POST", f"studies/{STUDY}/transition/", (200, {}, {"id": STUDY, "status": "ACTIVE"}))
    study = client.create_study(name="Describe a walk", description="Describe landmarks and directions.",
                                study_url="https://annotate.example.org/describe", completion_code="C1A2B3C4",
                                reward_cents=50, estimated_minutes=3, total_places=20)
    assert study["status"] == "UNPUBLISHED"
    assert client.publish_study(STUDY)["status"] == "ACTIVE"
    create, publish = fake.requests
    assert create["auth"] == f"Token {TOKEN}"
    body = create["body"]
    assert body["external_study_url"].endswith(
        "PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}")
    assert body["completion_codes"] == [
        {"code": "C1A2B3C4", "code_type": "COMPLETED", "actions": [{"action": "MANUALLY_REVIEW"}]}]
    assert (body["reward"], body["estimated_completion_time"], body["total_available_places"]) == (50, 3, 20)
    assert body["prolific_id_option"] == "url_parameters"
    assert publish["body"] == {"action": "PUBLISH"}


def test_create_study_checks_everything_at_once(client):
    with pytest.raises(PlatformConfigError) as e:
        client.create_study(name="n", description="d", study_url="https://x.org", completion_code="bad code",
                            reward_cents=0, estimated_minutes=0, total_places=-1)
    msg = str(e.value)
    for part in ("completion_code", "reward_cents", "estimated_minutes", "total_places"):
        assert part in msg


def test_create_study_refuses_underpaying(client):
    with pytest.raises(PlatformConfigError, match="pays 300 cents/h, below the minimum 800 cents/h"):
        client.create_study(name="n", description="d", study_url="https://x.org", completion_code="ABCD1234",
                            reward_cents=15, estimated_minutes=3, total_places=5)


def test_create_study_is_not_retried_on_5xx(fake, client):
    fake.on("POST", "studies/", (502, {}, {"error": "bad gateway"}), (201, {}, {"id": STUDY}))
    with pytest.raises(ProlificAPIError, match="not retried"):
        client.create_study(name="n", description="d", study_url="https://x.org", completion_code="ABCD1234",
                            reward_cents=50, estimated_minutes=3, total_places=5)
    assert len(fake.requests) == 1


def test_list_submissions_pages_with_429_and_5xx_retries(fake, client):
    page1 = {"results": [{"id": f"{i:024x}", "participant": PID} for i in range(2)],
             "_links": {"next": {"href": "http://evil.example/next"}}}
    page2 = {"results": [{"id": f"{i:024x}", "participant": PID} for i in range(2, 3)],
             "_links": {"next": {"href": None}}}
    fake.on("GET", "submissions/",
            (429, {"Retry-After": "2"}, {"error": "slow down"}),
            (200, {}, page1),
            (503, {}, {"error": "unavailable"}),
            (200, {}, page2))
    subs = client.list_submissions(STUDY, page_size=2)
    assert [s["id"] for s in subs] == [f"{i:024x}" for i in range(3)]
    assert client.waits[0] == 2.0  # honoured Retry-After
    assert len(client.waits) == 2
    pages = [r["query"]["page"] for r in fake.requests]
    assert pages == [["1"], ["1"], ["2"], ["2"]]
    assert all(r["query"]["study"] == [STUDY] for r in fake.requests)
    assert all(r["path"] == "/api/v1/submissions/" for r in fake.requests)  # never followed the next href


def test_retries_give_up(fake, client):
    fake.on("GET", "submissions/", *[(500, {}, {"error": "boom"})] * 10)
    with pytest.raises(ProlificAPIError, match="HTTP 500"):
        client.list_submissions(STUDY)
    assert len(fake.requests) == client.max_retries + 1


def test_approve_and_reject(fake, client):
    fake.on("POST", f"submissions/{SESSION}/transition/", (200, {}, {"status": "APPROVED"}), (500, {}, {}),
            (200, {}, {"status": "REJECTED"}))
    assert client.approve(SESSION)["status"] == "APPROVED"
    reason = ("The directions do not describe the route shown: they name streets and skip the landmarks "
              "you were asked about. ") * 1
    assert client.reject(SESSION, message=reason, rejection_category="FAILED_INSTRUCTIONS")["status"] == "REJECTED"
    assert fake.requests[0]["body"] == {"action": "APPROVE"}
    assert fake.requests[2]["body"] == {"action": "REJECT", "message": reason.strip(),
                                        "rejection_category": "FAILED_INSTRUCTIONS"}


def test_reject_needs_long_message_and_category(client):
    with pytest.raises(PlatformConfigError) as e:
        client.reject(SESSION, message="too short", rejection_category="BECAUSE")
    assert "at least 100 characters (it was 9)" in str(e.value)
    assert "'BECAUSE' is not one of" in str(e.value)


def test_verify_session(fake, client):
    fake.on("GET", f"submissions/{SESSION}/", (200, {}, {"id": SESSION, "participant": PID, "study_id": STUDY}),
            (200, {}, {"id": SESSION, "participant": "f" * 24, "study_id": STUDY}))
    a = get_platform("prolific", SETTINGS).arrival({"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION})
    assert client.verify_session(a) is True
    assert client.verify_session(a) is False


def test_bonus_paid_once_across_a_failure_and_a_rerun(fake, client, tmp_path):
    ledger = tmp_path / "bonus-ledger.json"
    bulk = "b" * 24
    fake.on("POST", "submissions/bonus-payments/", (201, {}, {"id": bulk, "study": STUDY}))
    # The first pay is refused outright (nothing paid), the retry succeeds, a third run sends nothing.
    fake.on("POST", f"bulk-bonus-payments/{bulk}/pay/", (400, {}, {"error": "insufficient balance"}), (202, {}, None))
    bonuses = {PID: 125, "a" * 24: 50}
    with pytest.raises(ProlificAPIError, match="HTTP 400"):
        client.pay_bonuses_once(STUDY, bonuses, key="batch-1", ledger=ledger)
    entry = client.pay_bonuses_once(STUDY, bonuses, key="batch-1", ledger=ledger)  # resumes: no second set-up
    assert entry["state"] == "paid"
    again = client.pay_bonuses_once(STUDY, bonuses, key="batch-1", ledger=ledger)  # rerun: nothing sent
    assert again["state"] == "paid"
    paths = [r["path"] for r in fake.requests]
    assert paths == ["/api/v1/submissions/bonus-payments/", f"/api/v1/bulk-bonus-payments/{bulk}/pay/",
                     f"/api/v1/bulk-bonus-payments/{bulk}/pay/"]
    assert fake.requests[0]["body"] == {"study_id": STUDY, "csv_bonuses": f"{PID},1.25\n{'a' * 24},0.50\n"}


def test_bonus_with_unknown_outcome_is_never_resent(fake, client, tmp_path):
    ledger = tmp_path / "ledger.json"
    bulk = "c" * 24
    fake.on("POST", "submissions/bonus-payments/", (201, {}, {"id": bulk}))
    fake.on("POST", f"bulk-bonus-payments/{bulk}/pay/", (502, {}, {"error": "gateway"}), (202, {}, None))
    with pytest.raises(ProlificAPIError, match="not retried"):
        client.pay_bonuses_once(STUDY, {PID: 100}, key="k", ledger=ledger)
    with pytest.raises(ProlificAPIError, match="outcome is unknown"):
        client.pay_bonuses_once(STUDY, {PID: 100}, key="k", ledger=ledger)
    assert len([r for r in fake.requests if r["path"].endswith("/pay/")]) == 1
    with pytest.raises(PlatformConfigError, match="different amounts"):
        client.pay_bonuses_once(STUDY, {PID: 999}, key="k", ledger=ledger)


def test_token_never_logged(fake, client, caplog):
    caplog.set_level(logging.DEBUG)
    fake.on("GET", "submissions/", (503, {}, {}), (200, {}, {"results": []}))
    client.list_submissions(STUDY)
    assert TOKEN not in caplog.text
    fake.on("GET", "submissions/", *[(500, {}, {})] * 6)
    with pytest.raises(ProlificAPIError) as e:
        client.list_submissions(STUDY)
    assert TOKEN not in str(e.value)


def test_unreachable_server(client):
    dead = ProlificClient(TOKEN, base_url="http://127.0.0.1:9/api/v1/", max_retries=1, sleep=lambda s: None,
                          timeout_s=2)
    with dead, pytest.raises(ProlificAPIError, match="Could not reach the Prolific API"):
        dead.list_submissions(STUDY)


def test_reconcile(fake, client):
    other = "f" * 24
    subs = [{"id": "1" * 24, "participant": PID, "status": "AWAITING REVIEW"},
            {"id": "2" * 24, "participant": other, "status": "APPROVED"},
            {"id": "3" * 24, "participant": PID, "status": "AWAITING REVIEW"},
            {"id": "4" * 24, "participant": PID, "status": "RETURNED"}]
    fake.on("GET", "submissions/", (200, {}, {"results": subs, "_links": {"next": {"href": None}}}))
    local = {"1" * 24: PID, "2" * 24: PID, "5" * 24: PID}
    assert client.reconcile(STUDY, local) == {"matched": ["1" * 24], "participant_mismatch": ["2" * 24],
                                              "not_on_prolific": ["5" * 24], "not_local": ["3" * 24]}


def test_pages_without_links_stop_on_a_short_page(fake, client):
    fake.on("GET", "submissions/", (200, {}, {"results": [{"id": "1" * 24}, {"id": "2" * 24}]}),
            (200, {}, {"results": [{"id": "3" * 24}]}))
    assert [s["id"] for s in client.list_submissions(STUDY, page_size=2)] == ["1" * 24, "2" * 24, "3" * 24]
