"""MTurk ExternalQuestion: arrival, preview, submit allowlist, and boto3 publishing under Stubber."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import boto3
import pytest
from botocore.stub import ANY, Stubber

from annotation_ui.platforms import PlatformConfigError, PlatformError, get_platform
from annotation_ui.platforms.mturk import (
    EXTERNAL_QUESTION_NS,
    SANDBOX_ENDPOINT,
    MTurkRequester,
    bonus_token,
    external_question_xml,
)

HIT = "3X4MXAO0BGNV0URE0S7DUQPKTE9RWH"
ASG = "3AMYWKA6YBLUMCAVTGNFMQ2KUGN6OX"
WORKER = "A1B2C3D4E5F6G7"


def _args(**kw):
    base = {"assignmentId": ASG, "hitId": HIT, "workerId": WORKER, "turkSubmitTo": "https://workersandbox.mturk.com"}
    base.update(kw)
    return {k: v for k, v in base.items() if v is not None}


# -- arrival ---------------------------------------------------------------------------
def test_arrival():
    a = get_platform("mturk", {}).arrival(_args())
    assert (a.platform, a.worker_id, a.preview, a.external_assignment_id, a.external_task_id, a.submit_to) == (
        "mturk", WORKER, False, ASG, HIT, "https://workersandbox.mturk.com")


def test_preview_identifies_nobody():
    a = get_platform("mturk", {}).arrival({"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": HIT})
    assert a.preview is True and a.worker_id is None and a.external_assignment_id is None and a.submit_to is None
    # A workerId smuggled into a preview is ignored.
    a = get_platform("mturk", {}).arrival(_args(assignmentId="ASSIGNMENT_ID_NOT_AVAILABLE"))
    assert a.preview is True and a.worker_id is None


def test_preview_cannot_complete():
    p = get_platform("mturk", {})
    a = p.arrival({"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": HIT})
    with pytest.raises(PlatformError,
                       match="^This is a preview. Please accept the HIT on Mechanical Turk before submitting.$"):
        p.completion(a, local_assignment_id="x", answer={})


BAD_HOST = "This task was opened from an address that is not Mechanical Turk. Please open it from MTurk."


@pytest.mark.parametrize(
    "submit_to",
    [None, "", "http://www.mturk.com", "https://evil.example", "https://www.mturk.com.evil.example",
     "https://evil.example/?x=https://www.mturk.com", "https://www.mturk.com@evil.example",
     "https://www.mturk.com/mturk/externalSubmit", "javascript:alert(1)", "https://www.mturk.com:8443"],
)
def test_submit_to_allowlist(submit_to):
    with pytest.raises(PlatformError) as e:
        get_platform("mturk", {}).arrival(_args(turkSubmitTo=submit_to))
    assert str(e.value) == BAD_HOST


@pytest.mark.parametrize("host", ["https://www.mturk.com", "https://www.mturk.com/", "https://WORKERSANDBOX.mturk.com"])
def test_submit_to_canonical(host):
    a = get_platform("mturk", {}).arrival(_args(turkSubmitTo=host))
    assert a.submit_to in ("https://www.mturk.com", "https://workersandbox.mturk.com")


@pytest.mark.parametrize(
    "args, message",
    [
        (_args(workerId=None),
         "This link is missing its worker id (workerId). Please open the task again from the platform."),
        (_args(workerId="a1' OR 1=1"),
         "This link has an invalid worker id (workerId). Please open the task again from the platform."),
        (_args(assignmentId=None),
         "This link is missing its assignment id (assignmentId). Please open the task again from the platform."),
        (_args(hitId="<b>"), "This link has an invalid HIT id (hitId). Please open the task again from the platform."),
    ],
)
def test_bad_ids(args, message):
    with pytest.raises(PlatformError) as e:
        get_platform("mturk", {}).arrival(args)
    assert str(e.value) == message


def test_sandbox_only_setting():
    p = get_platform("mturk", {"MTURK_SUBMIT_HOSTS": "https://workersandbox.mturk.com"})
    assert p.frame_ancestors == ("https://workersandbox.mturk.com",)
    assert p.form_targets == ("https://workersandbox.mturk.com",)
    with pytest.raises(PlatformError):
        p.arrival(_args(turkSubmitTo="https://www.mturk.com"))
    with pytest.raises(PlatformConfigError, match="MTURK_SUBMIT_HOSTS"):
        get_platform("mturk", {"MTURK_SUBMIT_HOSTS": "https://evil.example"})


def test_completion_posts_to_external_submit():
    p = get_platform("mturk", {})
    assert p.frame_ancestors == ("https://www.mturk.com", "https://worker.mturk.com", "https://workersandbox.mturk.com")
    a = p.arrival(_args())
    out = p.completion(a, local_assignment_id="local-9", answer={"description_id": "d1"})
    assert out == {"kind": "post", "url": "https://workersandbox.mturk.com/mturk/externalSubmit",
                   "fields": {"description_id": "d1", "local_assignment_id": "local-9", "assignmentId": ASG}}
    with pytest.raises(PlatformError, match="cannot be sent"):
        p.completion(a, local_assignment_id="l", answer={"assignmentId": "OTHER"})


# -- publishing ------------------------------------------------------------------------
def test_external_question_xml():
    xml = external_question_xml("https://annotate.example.org/task?region=hel&kind=describe", frame_height=800)
    root = ET.fromstring(xml.encode())
    assert root.tag == f"{{{EXTERNAL_QUESTION_NS}}}ExternalQuestion"
    assert root.find(f"{{{EXTERNAL_QUESTION_NS}}}ExternalURL").text == "https://annotate.example.org/task?region=hel&kind=describe"
    assert root.find(f"{{{EXTERNAL_QUESTION_NS}}}FrameHeight").text == "800"
    with pytest.raises(PlatformConfigError, match="https://"):
        external_question_xml("http://annotate.example.org/")


@pytest.fixture
def requester():
    client = boto3.client("mturk", region_name="us-east-1", endpoint_url=SANDBOX_ENDPOINT,
                          aws_access_key_id="AKIDTEST", aws_secret_access_key="test")
    stub = Stubber(client)
    stub.activate()
    yield MTurkRequester(client), stub
    stub.deactivate()


def test_sandbox_is_the_default(monkeypatch):
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "AKIDTEST")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    r = MTurkRequester()
    assert r.client.meta.endpoint_url == SANDBOX_ENDPOINT and r.worker_host == "https://workersandbox.mturk.com"
    prod = MTurkRequester(production=True)
    assert prod.client.meta.endpoint_url == "https://mturk-requester.us-east-1.amazonaws.com"
    with pytest.raises(PlatformConfigError, match="pass production=True"):
        MTurkRequester(prod.client)


def test_hit_type_and_hit(requester):
    r, stub = requester
    stub.add_response("create_hit_type", {"HITTypeId": "HT1"}, {
        "Title": "Describe a walk", "Description": "Landmarks and directions", "Reward": "0.50",
        "AssignmentDurationInSeconds": 1800, "AutoApprovalDelayInSeconds": 259200, "Keywords": "navigation"})
    stub.add_response("create_hit_with_hit_type", {"HIT": {"HITId": HIT, "HITTypeId": "HT1"}}, {
        "HITTypeId": "HT1", "MaxAssignments": 3, "LifetimeInSeconds": 86400, "Question": ANY,
        "RequesterAnnotation": "helsinki-0-1", "UniqueRequestToken": ANY})
    assert r.create_hit_type(title="Describe a walk", description="Landmarks and directions", reward_usd="0.5",
                             duration_s=1800, keywords="navigation") == "HT1"
    hit = r.create_hit("HT1", "https://annotate.example.org/mturk", max_assignments=3, lifetime_s=86400,
                       annotation="helsinki-0-1", unique_key="helsinki-0-1")
    assert hit["HITId"] == HIT
    stub.assert_no_pending_responses()


def test_reward_must_be_cents(requester):
    r, stub = requester
    with pytest.raises(PlatformConfigError, match="whole cents"):
        r.create_hit_type(title="t", description="d", reward_usd="0.005", duration_s=60)
    stub.assert_no_pending_responses()


def test_qualification_type(requester):
    r, stub = requester
    stub.add_response("create_qualification_type", {"QualificationType": {"QualificationTypeId": "QT1"}}, {
        "Name": "Talk2Nav qualified", "Description": "Passed the test", "QualificationTypeStatus": "Active",
        "RetryDelayInSeconds": 86400})
    qt = r.create_qualification_type(name="Talk2Nav qualified", description="Passed the test", retry_delay_s=86400)
    assert qt == "QT1"
    stub.assert_no_pending_responses()


def test_paged_assignment_sync(requester):
    r, stub = requester
    statuses = ["Submitted", "Approved", "Rejected"]
    a = [{"AssignmentId": f"ASG{i:027d}", "WorkerId": WORKER, "HITId": HIT, "AssignmentStatus": "Submitted"}
         for i in range(5)]
    stub.add_response("list_assignments_for_hit", {"Assignments": a[:2], "NextToken": "t1", "NumResults": 2},
                      {"HITId": HIT, "MaxResults": 2, "AssignmentStatuses": statuses})
    stub.add_response("list_assignments_for_hit", {"Assignments": a[2:4], "NextToken": "t2", "NumResults": 2},
                      {"HITId": HIT, "MaxResults": 2, "AssignmentStatuses": statuses, "NextToken": "t1"})
    stub.add_response("list_assignments_for_hit", {"Assignments": a[4:], "NumResults": 1},
                      {"HITId": HIT, "MaxResults": 2, "AssignmentStatuses": statuses, "NextToken": "t2"})
    got = r.sync_assignments([HIT], page_size=2)
    assert [x["AssignmentId"] for x in got] == [x["AssignmentId"] for x in a]
    stub.assert_no_pending_responses()


def test_approve_and_reject_with_feedback(requester):
    r, stub = requester
    stub.add_response("approve_assignment", {}, {"AssignmentId": ASG})
    stub.add_response("reject_assignment", {}, {"AssignmentId": ASG, "RequesterFeedback": "Street names were used."})
    r.approve(ASG)
    r.reject(ASG, feedback="  Street names were used. ")
    with pytest.raises(PlatformConfigError, match="needs written feedback"):
        r.reject(ASG, feedback="  ")
    with pytest.raises(PlatformConfigError, match="at most 1,024 characters"):
        r.reject(ASG, feedback="x" * 1025)
    stub.assert_no_pending_responses()


def test_bonus_token_is_deterministic():
    t = bonus_token(ASG, "Careful descriptions")
    assert t == bonus_token(ASG, "Careful descriptions") and len(t) <= 64
    assert t != bonus_token(ASG, "Another reason") and t != bonus_token("X" * 30, "Careful descriptions")


def test_bonus_retried_after_failure_mid_run_sends_same_token(requester):
    r, stub = requester
    bonuses = [
        {"worker_id": WORKER, "assignment_id": f"ASG{i:027d}", "amount_usd": "0.25", "reason": "Careful descriptions"}
        for i in range(3)
    ]
    expect = [{"WorkerId": WORKER, "BonusAmount": "0.25", "AssignmentId": b["assignment_id"],
               "Reason": "Careful descriptions",
               "UniqueRequestToken": bonus_token(b["assignment_id"], "Careful descriptions")}
              for b in bonuses]
    # First run: bonus 0 ok, bonus 1 fails mid-run (throttled, then the run stops), bonus 2 never tried.
    stub.add_response("send_bonus", {}, expect[0])
    stub.add_client_error("send_bonus", "ServiceUnavailable", "Please retry", http_status_code=503,
                          expected_params=expect[1])
    stub.add_client_error("send_bonus", "ServiceUnavailable", "Please retry", http_status_code=503,
                          expected_params=expect[1])
    first = r.send_bonuses(bonuses[:2], retries=1)
    assert first == {bonuses[0]["assignment_id"]: "sent", bonuses[1]["assignment_id"]: "failed: ServiceUnavailable"}
    # Rerun of the whole batch: 0 is recognised by MTurk as already processed, 1 and 2 are paid, same tokens.
    stub.add_client_error("send_bonus", "RequestError",
                          "The UniqueRequestToken you provided has already been used (request 1234).",
                          http_status_code=400, expected_params=expect[0])
    stub.add_response("send_bonus", {}, expect[1])
    stub.add_response("send_bonus", {}, expect[2])
    second = r.send_bonuses(bonuses)
    assert second == {bonuses[0]["assignment_id"]: "already-sent", bonuses[1]["assignment_id"]: "sent",
                      bonuses[2]["assignment_id"]: "sent"}
    stub.assert_no_pending_responses()


def test_bonus_needs_reason(requester):
    r, stub = requester
    with pytest.raises(PlatformConfigError, match="reason"):
        r.send_bonus(worker_id=WORKER, assignment_id=ASG, amount_usd="1.00", reason=" ")
    stub.assert_no_pending_responses()


def test_bonus_not_retried_when_refused(requester):
    r, stub = requester
    b = {"worker_id": WORKER, "assignment_id": ASG, "amount_usd": "0.25", "reason": "Careful descriptions"}
    stub.add_client_error("send_bonus", "RequestError", "Insufficient funds", http_status_code=400)
    assert r.send_bonuses([b], retries=3) == {ASG: "failed: RequestError"}
    stub.assert_no_pending_responses()


def test_reconcile_finds_forged_and_lost_assignments(requester):
    r, stub = requester
    remote = [{"AssignmentId": "A" * 30, "WorkerId": WORKER, "HITId": HIT},
              {"AssignmentId": "B" * 30, "WorkerId": "AOTHERWORKER1", "HITId": HIT},
              {"AssignmentId": "C" * 30, "WorkerId": WORKER, "HITId": HIT}]
    stub.add_response("list_assignments_for_hit", {"Assignments": remote, "NumResults": 3},
                      {"HITId": HIT, "MaxResults": 100, "AssignmentStatuses": ["Submitted", "Approved", "Rejected"]})
    local = {"A" * 30: WORKER, "B" * 30: WORKER, "D" * 30: WORKER}
    assert r.reconcile([HIT], local) == {"matched": ["A" * 30], "worker_mismatch": ["B" * 30],
                                         "not_on_mturk": ["D" * 30], "not_local": ["C" * 30]}
    stub.assert_no_pending_responses()
