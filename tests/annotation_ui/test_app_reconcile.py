"""Stored answers checked against the platform's own records: Prolific (fake server) and MTurk (Stubber)."""

from __future__ import annotations

import re

from app_helpers import claim, csrf_of, qualify_directly
from botocore.stub import Stubber
from test_platforms_prolific import FakeProlific

from annotation_ui import db
from annotation_ui import reconcile as rec
from annotation_ui.models import Submission
from annotation_ui.platforms.mturk import MTurkRequester
from annotation_ui.platforms.prolific import ProlificClient

STUDY = "6b" + "c" * 22
PIDS = ["5f" + c * 22 for c in "abc"]
SESSIONS = ["7d" + c * 22 for c in "def"]


def _rank_once(app, args: dict, worker: str, platform: str) -> None:
    c = app.test_client()
    r = c.get("/", query_string=args)
    assert r.status_code == 303
    base = re.match(r"^(/w/[^/]+)/", r.headers["Location"]).group(1)
    qualify_directly(app, worker, platform=platform)
    path, html = claim(c, base, "rank")
    assert c.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "left"}).status_code in (200, 303)


def _signals(app) -> dict[str, dict]:
    with app.app_context():
        s = db.session()
        return {sub.worker_id: dict(sub.signals) for sub in s.query(Submission)}


def test_prolific_reconcile_flags_forged_and_unknown_sessions(crowd_app, monkeypatch):
    for pid, sess in zip(PIDS, SESSIONS):
        _rank_once(crowd_app, {"PROLIFIC_PID": pid, "STUDY_ID": STUDY, "SESSION_ID": sess}, pid, "prolific")
    fake = FakeProlific()
    lost = "8e" + "0" * 22
    # Prolific: session 0 is PIDS[0]'s (fine); session 1 belongs to someone else (PIDS[1] is forged);
    # session 2 is unknown; one finished submission has no stored answer.
    fake.on("GET", "submissions/", (200, {}, {"results": [
        {"id": SESSIONS[0], "participant": PIDS[0], "status": "AWAITING REVIEW"},
        {"id": SESSIONS[1], "participant": "9f" + "9" * 22, "status": "AWAITING REVIEW"},
        {"id": lost, "participant": "9a" + "1" * 22, "status": "APPROVED"}], "_links": {"next": {"href": None}}}))
    monkeypatch.setenv("PROLIFIC_TOKEN", "t0ken-for-tests")
    monkeypatch.setattr("annotation_ui.platforms.prolific.ProlificClient",
                        lambda: ProlificClient(base_url=fake.base_url, backoff_s=0.01, sleep=lambda s: None))
    try:
        r = crowd_app.test_cli_runner().invoke(args=["reconcile", "--platform", "prolific"])
    finally:
        fake.close()
    assert r.exit_code == 0, r.output
    assert r.output.splitlines() == ["matched: 1", f"participant_mismatch: 1  {SESSIONS[1]}",
                                     f"not_on_prolific: 1  {SESSIONS[2]}", f"not_local: 1  {lost}"]
    assert fake.requests[0]["query"]["study"] == [STUDY]
    sig = _signals(crowd_app)
    assert "platform" not in sig[f"prolific:{PIDS[0]}"]
    assert sig[f"prolific:{PIDS[1]}"]["platform"] == "participant_mismatch" and sig[f"prolific:{PIDS[1]}"]["flagged"]
    assert sig[f"prolific:{PIDS[2]}"]["platform"] == "not_on_prolific" and sig[f"prolific:{PIDS[2]}"]["flagged"]


def test_mturk_reconcile_with_paged_assignments(crowd_app):
    hit = "3HHHHHHHHHHHHHHHHHHHHHHHHHHHHH"
    workers = ["A1WORKER0000", "A2WORKER0000"]
    aids = ["3AAAAAAAAAAAAAAAAAAAAAAAAAAAA" + c for c in "12"]
    for w, a in zip(workers, aids):
        _rank_once(crowd_app, {"assignmentId": a, "hitId": hit, "workerId": w,
                               "turkSubmitTo": "https://workersandbox.mturk.com", "kind": "rank"}, w, "mturk")
    import boto3

    client = boto3.client("mturk", region_name="us-east-1", endpoint_url="https://mturk-requester-sandbox.us-east-1.amazonaws.com",
                          aws_access_key_id="x", aws_secret_access_key="y")
    stub = Stubber(client)
    page = {"HITId": hit, "MaxResults": 100, "AssignmentStatuses": ["Submitted", "Approved", "Rejected"]}
    stub.add_response("list_assignments_for_hit", {"Assignments": [
        {"AssignmentId": aids[0], "WorkerId": workers[0], "HITId": hit, "AssignmentStatus": "Submitted"}],
        "NextToken": "p2"}, page)
    stub.add_response("list_assignments_for_hit", {"Assignments": [
        {"AssignmentId": aids[1], "WorkerId": "A9SOMEONEELSE", "HITId": hit, "AssignmentStatus": "Submitted"}]},
        {**page, "NextToken": "p2"})
    with stub, crowd_app.app_context():
        s = db.session()
        out = rec.reconcile(s, "mturk", MTurkRequester(client=client), rec.task_ids_of(s, "mturk"))
        s.commit()
        stub.assert_no_pending_responses()
    assert out == {"matched": [aids[0]], "worker_mismatch": [aids[1]], "not_on_mturk": [], "not_local": []}
    assert _signals(crowd_app)[f"mturk:{workers[1]}"]["platform"] == "worker_mismatch"


def test_reconcile_without_platform_answers_is_a_clear_error(crowd_app, monkeypatch):
    monkeypatch.setenv("PROLIFIC_TOKEN", "t0ken-for-tests")
    r = crowd_app.test_cli_runner().invoke(args=["reconcile", "--platform", "prolific"])
    assert r.exit_code == 2
    assert r.output.strip() == "error: No prolific study or HIT ids to reconcile: no stored answer came from prolific."


def test_review_page_shows_the_platform_flag(crowd_app):
    _rank_once(crowd_app, {"PROLIFIC_PID": PIDS[0], "STUDY_ID": STUDY, "SESSION_ID": SESSIONS[0]}, PIDS[0], "prolific")

    class Says:
        def reconcile(self, study, local):
            return {"matched": [], "participant_mismatch": sorted(local), "not_on_prolific": [], "not_local": []}

    with crowd_app.app_context():
        s = db.session()
        rec.reconcile(s, "prolific", Says(), [STUDY])
        s.commit()
        sid = s.query(Submission).one().id
    from app_helpers import PASSWORD

    c = crowd_app.test_client()
    assert c.post("/admin/login", data={"password": PASSWORD}).status_code == 303
    page = c.get(f"/admin/submission/{sid}").get_data(as_text=True)
    assert "the platform names another worker for this session (forged id?)" in page
