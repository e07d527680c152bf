"""The worker's side over HTTP: arrival, qualification, ranking, route description, platforms."""

from __future__ import annotations

import datetime as dt
import re

import pytest
import sqlalchemy as sa
from app_helpers import SECRET, arrive, claim, count, csrf_of, make_app, qualified_worker, qualify_directly, route_form

from annotation_ui import db
from annotation_ui.models import Assignment, Item, QualificationAttempt, Submission, Worker, utcnow


def test_landing_page_without_an_invitation(client):
    r = client.get("/")
    assert r.status_code == 200
    assert b"open the invitation link" in r.data


@pytest.mark.parametrize("query, message", [
    ({"token": "forged.token.value"}, "This invitation link is not valid. Please use the exact link you were sent."),
    ({"workerId": "alice"}, "This link names a worker without an invitation token."),
    ({"worker_id": "alice"}, "This link names a worker without an invitation token."),
])
def test_a_bad_or_spoofed_arrival_is_refused_with_a_clear_message(client, query, message):
    r = client.get("/start/selfhosted", query_string=query)
    assert r.status_code == 403
    assert message in r.get_data(as_text=True)


def test_a_forged_ticket_gets_nothing(client):
    base = arrive(client, "alice")
    forged = base[:-3] + ("AAA" if not base.endswith("AAA") else "BBB")
    r = client.get(forged + "/")
    assert r.status_code == 403
    assert "expired or is not valid" in r.get_data(as_text=True)


def test_platform_not_in_use_is_refused(client):
    r = client.get("/", query_string={"PROLIFIC_PID": "a" * 24, "STUDY_ID": "b" * 24, "SESSION_ID": "c" * 24})
    assert r.status_code == 403
    assert "does not take workers from that platform" in r.get_data(as_text=True)


def test_unqualified_workers_see_the_qualification_and_cannot_take_tasks(client):
    base = arrive(client, "newbie")
    page = client.get(base + "/").get_data(as_text=True)
    assert "Start the qualification" in page and "Do not use street names." in page
    r = client.get(base + "/next/rank")
    assert r.status_code == 303 and r.headers["Location"].endswith("/")


def _qual_rank_answers(app, html: str, *, correct: bool) -> dict:
    """Answer the gold pairs on the page right (or wrong)."""
    from annotation_ui.models import Item

    form = {"csrf_token": csrf_of(html)}
    with app.app_context():
        s = db.session()
        for item_id in re.findall(r'name="choice_(\d+)"', html):
            item = s.get(Item, int(item_id))
            left = item.payload["left"]
            side = "left" if item.gold == left else "right"
            if not correct:
                side = "right" if side == "left" else "left"
            form[f"choice_{item_id}"] = side
    return form


def _do_qualification(app, client, base, *, gold_ok=True, texts=None):
    r = client.post(base + "/qualify", data={"csrf_token": csrf_of(client.get(base + "/").get_data(as_text=True))})
    assert r.status_code == 303
    qpath = r.headers["Location"]
    html = client.get(qpath).get_data(as_text=True)
    assert html.count('class="qpair"') == 4
    r = client.post(qpath, data=_qual_rank_answers(app, html, correct=gold_ok))
    assert r.status_code == 303 and r.headers["Location"].endswith("/route")
    html = client.get(r.headers["Location"]).get_data(as_text=True)
    assert html.count('class="part locked"') == 2  # the short route: two parts
    r = client.post(r.headers["Location"], data=route_form(html, texts, n=2))
    assert r.status_code == 303 and "/result" in r.headers["Location"]
    return client.get(r.headers["Location"]).get_data(as_text=True)


def test_qualification_pass_opens_the_tasks(app, client):
    base = arrive(client, "good")
    result = _do_qualification(app, client, base)
    assert "You passed the qualification" in result
    home = client.get(base + "/").get_data(as_text=True)
    assert "Compare landmark pairs" in home and "Describe a route" in home


@pytest.mark.parametrize("gold_ok, texts, reason", [
    (False, None, "In the comparison part, 0 of 4 answers matched the reference answers; 3 are needed."),
    (True, {"direction_1": "Walk along Mannerheimintie until the bank"},
     "Directions 1 uses a street name (Mannerheimintie); please describe what you can see instead."),
    (True, {"direction_2": "Then the big blue door"},
     "The directions for part 2 do not say which way to go (for example left, right, straight on or turn)."),
    (True, {"landmark_1": "Red house"}, "Landmark 1 is too short: please use at least 3 words."),
])
def test_qualification_failures_are_recorded_with_reasons_and_a_retry_delay(app, client, gold_ok, texts, reason):
    base = arrive(client, "tryer")
    result = _do_qualification(app, client, base, gold_ok=gold_ok, texts=texts)
    assert "Not passed this time" in result
    assert reason in result.replace("&#39;", "'")
    assert "You can try again at" in result
    with app.app_context():
        s = db.session()
        att = s.scalar(sa.select(QualificationAttempt))
        assert att.status == "failed" and reason in att.reasons
        assert s.get(Worker, "selfhosted:tryer").qualified_at is None
    home = client.get(base + "/").get_data(as_text=True)
    assert 'id="retry"' in home and "start-qual" not in home
    with app.test_request_context():
        from annotation_ui import security

        token = security.csrf_token("qual-start", "selfhosted:tryer", "selfhosted:tryer")
    r = client.post(base + "/qualify", data={"csrf_token": token})
    assert r.status_code == 403
    assert "You can try the qualification again at" in r.get_data(as_text=True)


def test_qualification_retry_after_the_delay(tmp_path):
    app = make_app(tmp_path, QUAL_RETRY_DELAY_S=0)
    client = app.test_client()
    base = arrive(client, "again")
    assert "Not passed this time" in _do_qualification(app, client, base, gold_ok=False)
    assert "You passed the qualification" in _do_qualification(app, client, base)
    with app.app_context():
        s = db.session()
        assert s.get(Worker, "selfhosted:again").qualified_at is not None
        attempts = s.scalars(sa.select(QualificationAttempt).order_by(QualificationAttempt.started_at))
        assert [a.status for a in attempts] == ["failed", "passed"]
    app.extensions["t2n_db"]["engine"].dispose()


def test_qualification_attempts_are_limited(tmp_path):
    app = make_app(tmp_path, QUAL_RETRY_DELAY_S=0, QUAL_MAX_ATTEMPTS=1)
    client = app.test_client()
    base = arrive(client, "once")
    _do_qualification(app, client, base, gold_ok=False)
    assert "You have used all 1 attempts" in client.get(base + "/").get_data(as_text=True)
    app.extensions["t2n_db"]["engine"].dispose()


def test_ranking_records_the_served_order_the_choice_and_the_time(app, client):
    base = qualified_worker(app, client, "ranker")
    path, html = claim(client, base, "rank")
    assert "describability" in html and "memorability" in html and "recognizability" in html
    assert 'id="choose-left"' in html and "<kbd>1</kbd>" in html
    r = client.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "left", "client_ms": "4200"})
    # The answer's transaction also leased the next pair: the browser goes straight to it.
    assert r.status_code == 303 and "/task/" in r.headers["Location"] and r.headers["Location"] != path
    with app.app_context():
        sub = db.session().scalar(sa.select(Submission))
        assert sub.answer["choice"] == "left"
        assert sub.answer["winner"] == sub.answer["served_left"] == sub.item.payload["left"]
        assert sub.answer["client_ms"] == 4200 and sub.time_s >= 0
        nxt = db.session().get(Assignment, r.headers["Location"].rsplit("/", 1)[-1])
        assert (nxt.status, nxt.worker_id, nxt.kind) == ("leased", "selfhosted:ranker", "rank")
        assert nxt.item_id != sub.item_id and nxt.served_at is not None


def test_ranking_answers_walk_the_pool_until_nothing_is_left(app, client):
    base = qualified_worker(app, client, "walker")
    path, html = claim(client, base, "rank")
    seen, replays = [], 0
    while "/task/" in path:
        aid = path.rsplit("/", 1)[-1]
        assert aid not in seen
        seen.append(aid)
        form = {"csrf_token": csrf_of(html, "rank-form"), "choice": "right"}
        r = client.post(path, data=form)
        assert r.status_code == 303
        again = client.post(path, data=form)  # a double click stores nothing more
        assert again.status_code == 303 and "/task/" not in again.headers["Location"]
        replays += 1
        path = r.headers["Location"]
        page = client.get(path)
        assert page.status_code == 200
        html = page.get_data(as_text=True)
    assert path.endswith("/next/rank") and "There are no more ranking tasks for you right now." in html
    with app.app_context():
        s = db.session()
        items = s.scalars(sa.select(Submission.item_id).where(Submission.worker_id == "selfhosted:walker")).all()
        n_items = s.scalar(sa.select(sa.func.count()).select_from(Item).where(Item.kind == "rank"))
        assert len(items) == len(set(items)) == len(seen) == n_items == replays
        assert s.get(Worker, "selfhosted:walker").n_submissions == n_items
        held = s.scalar(sa.select(sa.func.count()).select_from(Assignment)
                        .where(Assignment.worker_id == "selfhosted:walker", Assignment.status == "leased"))
        assert held == 0


def test_a_ranking_answer_resumes_a_lease_held_in_another_tab(app, client):
    base = qualified_worker(app, client, "twotabs")
    path, html = claim(client, base, "rank")
    with app.app_context():
        s = db.session()
        # A second tab holds another pair: the answer sends the worker there, not to a third.
        first = s.get(Assignment, path.rsplit("/", 1)[-1])
        free = s.scalar(sa.select(Assignment).where(Assignment.kind == "rank", Assignment.status == "open",
                                                    Assignment.item_id != first.item_id).limit(1))
        now = utcnow()
        free.status, free.worker_id, free.leased_at, free.served_at = "leased", "selfhosted:twotabs", now, now
        free.lease_expires_at = now + dt.timedelta(seconds=30)
        other = free.id
        s.commit()
    r = client.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "tie"})
    assert r.status_code == 303 and r.headers["Location"].endswith(f"/task/{other}")
    with app.app_context():
        held = db.session().get(Assignment, other)
        assert held.lease_expires_at > now + dt.timedelta(seconds=60)  # and its lease was extended


def test_ranking_without_a_choice_is_refused_politely(app, client):
    base = qualified_worker(app, client, "nochoice")
    path, html = claim(client, base, "rank")
    r = client.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "maybe"})
    assert r.status_code == 422
    assert "Please choose the left image, the right image, or &#39;equally good&#39;." in r.get_data(as_text=True)
    assert count(app, Submission) == 0


def test_route_page_has_the_papers_interface(app, client):
    base = qualified_worker(app, client, "describer")
    path, html = claim(client, base, "describe")
    for needle in ('id="map"', 'id="pano"', 'id="view-left"', 'id="view-front"', 'id="view-right"', 'id="view-rear"',
                   "Move forward", "Move backward", 'id="route-data"', "Do not use street names.",
                   "stationary, visible things", 'id="submit" disabled'):
        assert needle in html, needle
    assert html.count('name="landmark_') == 4 and html.count('name="direction_') == 4


def test_route_validation_keeps_every_word_typed(app, client):
    base = qualified_worker(app, client, "keeper")
    path, html = claim(client, base, "describe")
    long = "word " * 80
    form = route_form(html, {"landmark_2": "", "direction_3": long, "landmark_4": "ok\u200bthen fine",
                             "direction_1": "My own careful words here"})
    r = client.post(path, data=form)
    page = r.get_data(as_text=True)
    assert r.status_code == 422
    assert "Please describe landmark 2." in page
    assert "The directions for part 3 is too long (399 characters; at most 300)." in page
    assert "Landmark 4 contains characters that are not allowed (U+200B). Please use plain text." in page
    assert "My own careful words here" in page and long.strip() in page
    assert count(app, Submission) == 0


def test_route_submit_needs_the_whole_route(app, client):
    base = qualified_worker(app, client, "skipper")
    path, html = claim(client, base, "describe")
    r = client.post(path, data=route_form(html, {"visited_max": "3"}))
    assert r.status_code == 422
    assert "Please move along the whole route, to the destination, before submitting." in r.get_data(as_text=True)


def test_route_submit_stores_texts_counts_and_signals(app, client):
    base = qualified_worker(app, client, "writer")
    path, html = claim(client, base, "describe")
    r = client.post(path, data=route_form(html, {"direction_2": "Turn right onto Kaivokatu and go on",
                                                 "paste_events": "2", "keystrokes": "10"}))
    assert r.status_code == 303 and "done=describe" in r.headers["Location"]
    with app.app_context():
        sub = db.session().scalar(sa.select(Submission))
        assert sub.keystrokes == 10 and sub.paste_events == 2
        assert sub.signals["street_names"] == ["Kaivokatu"] and sub.signals["pasted"]
        assert sub.signals["flagged"] and sub.sampled
        assert len(sub.answer["landmarks"]) == 4


def test_give_back_returns_the_task_to_the_pool(app, client):
    base = qualified_worker(app, client, "quitter")
    path, html = claim(client, base, "describe")
    aid = path.rsplit("/", 1)[1]
    home = client.get(base + "/").get_data(as_text=True)
    assert "Continue the task in progress" in home
    r = client.post(path + "/return", data={"csrf_token": csrf_of(home[home.index(aid + "/return"):])})
    assert r.status_code == 303
    with app.app_context():
        a = db.session().get(Assignment, aid)
        assert a.status == "open" and a.worker_id is None
    assert client.get(path).status_code == 404


def test_lost_lease_keeps_the_text_and_stores_nothing(app, client):
    base = qualified_worker(app, client, "slowpoke")
    path, html = claim(client, base, "describe")
    aid = path.rsplit("/", 1)[1]
    with app.app_context():
        s = db.session()
        other = Worker(id="selfhosted:thief", platform="selfhosted", external_id="thief")
        s.add(other)
        s.commit()
        s.execute(sa.update(Assignment).where(Assignment.id == aid).values(worker_id=other.id))
        s.commit()
    r = client.post(path, data=route_form(html, {"landmark_1": "My precious landmark text"}))
    page = r.get_data(as_text=True)
    assert r.status_code == 409
    assert "Your time for this task ran out and it was given to another worker" in page
    assert "My precious landmark text" in page
    assert count(app, Submission) == 0
    # Another worker's post to the same task, without this task's token, gets a plain 404.
    c2 = app.test_client()
    base2 = qualified_worker(app, c2, "nosy")
    assert c2.post(f"{base2}/task/{aid}", data=route_form(html)).status_code == 404


def test_heartbeat_extends_the_lease(app, client):
    base = qualified_worker(app, client, "beater")
    path, html = claim(client, base, "describe")
    hb = re.search(r'data-heartbeat="([^"]+)"', html).group(1)
    token = re.search(r'data-csrf="([^"]+)"', html).group(1)
    assert client.post(hb, headers={"X-CSRF-Token": token}).get_json() == {"lease": "extended"}
    assert client.post(hb, headers={"X-CSRF-Token": "bad"}).status_code == 400


def test_blocked_worker_gets_no_tasks(app, client):
    base = qualified_worker(app, client, "banned")
    with app.app_context():
        s = db.session()
        s.get(Worker, "selfhosted:banned").blocked = True
        s.commit()
    assert "can no longer take tasks" in client.get(base + "/").get_data(as_text=True)
    assert client.get(base + "/next/rank").status_code == 403


def test_finish_redirects_to_the_thank_you_page(app, client):
    base = qualified_worker(app, client, "finisher")
    path, html = claim(client, base, "rank")
    client.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "tie"})
    home = client.get(base + "/").get_data(as_text=True)
    r = client.post(base + "/finish", data={"csrf_token": csrf_of(home[home.index("/finish"):])})
    assert r.status_code == 303 and r.headers["Location"] == "/thanks"
    assert b"Thank you" in client.get("/thanks").data


def test_no_tasks_left_message(app, client):
    base = qualified_worker(app, client, "greedy")
    with app.app_context():
        s = db.session()
        s.execute(sa.update(Assignment).values(status="submitted"))
        s.commit()
    r = client.get(base + "/next/describe")
    assert r.status_code == 200
    assert "There are no more route description tasks for you right now." in r.get_data(as_text=True)


# -- Prolific and MTurk ---------------------------------------------------------------
PID, STUDY, SESSION = "5f" + "a" * 22, "6b" + "c" * 22, "7d" + "e" * 22


def test_prolific_arrival_and_completion_redirect(crowd_app):
    c = crowd_app.test_client()
    r = c.get("/", query_string={"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION})
    assert r.status_code == 303
    base = re.match(r"^(/w/[^/]+)/", r.headers["Location"]).group(1)
    qualify_directly(crowd_app, PID, platform="prolific")
    path, html = claim(c, base, "rank")
    c.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "left"})
    home = c.get(base + "/").get_data(as_text=True)
    r = c.post(base + "/finish", data={"csrf_token": csrf_of(home[home.index("/finish"):])})
    assert r.status_code == 303
    assert r.headers["Location"] == "https://app.prolific.com/submissions/complete?cc=C0DE1234"
    with crowd_app.app_context():
        a = db.session().get(Assignment, path.rsplit("/", 1)[1])
        assert a.external_assignment_id == SESSION and a.external_task_id == STUDY


MTURK = {"assignmentId": "3AAAAAAAAAAAAAAAAAAAAAAAAAAAAA", "hitId": "3HHHHHHHHHHHHHHHHHHHHHHHHHHHHH",
         "workerId": "A1WORKER0000", "turkSubmitTo": "https://workersandbox.mturk.com"}


def test_mturk_preview_shows_the_task_and_writes_nothing(crowd_app):
    c = crowd_app.test_client()
    before = [count(crowd_app, m) for m in (Worker, Assignment, Submission)]
    r = c.get("/", query_string={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": MTURK["hitId"]})
    html = r.get_data(as_text=True)
    assert r.status_code == 200
    assert 'id="preview-banner"' in html and 'id="route-data"' in html
    assert 'id="submit" disabled' in html and "csrf_token" not in html
    r = c.get("/", query_string={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": MTURK["hitId"],
                                 "kind": "rank"})
    assert 'id="choose-left" disabled' in r.get_data(as_text=True)
    with crowd_app.app_context():
        s = db.session()
        assert s.scalar(sa.select(sa.func.count()).select_from(Assignment).where(Assignment.status != "open")) == 0
    assert [count(crowd_app, m) for m in (Worker, Assignment, Submission)] == before


def test_mturk_submit_is_stored_then_handed_to_turk_submit_to(crowd_app):
    c = crowd_app.test_client()
    r = c.get("/", query_string={**MTURK, "kind": "rank"})
    assert r.status_code == 303 and "/next/rank" in r.headers["Location"]
    qualify_directly(crowd_app, MTURK["workerId"], platform="mturk")
    path = c.get(r.headers["Location"]).headers["Location"]
    html = c.get(path).get_data(as_text=True)
    r = c.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "right"})
    page = r.get_data(as_text=True)
    assert r.status_code == 200
    assert 'action="https://workersandbox.mturk.com/mturk/externalSubmit"' in page
    assert f'name="assignmentId" value="{MTURK["assignmentId"]}"' in page
    assert count(crowd_app, Submission) == 1  # stored before the hand-off


def test_mturk_submit_to_outside_the_allowlist_is_refused(crowd_app):
    c = crowd_app.test_client()
    r = c.get("/", query_string={**MTURK, "turkSubmitTo": "https://evil.example.com"})
    assert r.status_code == 403
    assert count(crowd_app, Worker) == 0


def test_cli_invite_prints_working_links(app, runner):
    r = runner.invoke(args=["invite", "carol", "--base-url", "http://localhost:5000"])
    assert r.exit_code == 0
    link = r.stdout.strip()
    assert link.startswith("http://localhost:5000/?token=")
    assert "valid for 14 days" in r.stderr
    c = app.test_client()
    assert c.get(link.replace("http://localhost:5000", "")).status_code == 303
    assert SECRET not in r.output


def test_cli_import_reports_what_it_loaded(runner):
    r = runner.invoke(args=["import", "--region", "testville", "--workers", "2"])
    assert r.exit_code == 0, r.output
    assert "6 ranking pairs, 4 gold pairs, 2 routes, 1 qualification route(s), 12 street names" in r.output
    r = runner.invoke(args=["import", "--region", "nowhere"])
    assert r.exit_code == 2 and "run the pipeline" in r.output


def test_token_expiry_is_honoured(app, client):
    import time

    from annotation_ui.platforms import make_invite_token

    tok = make_invite_token("brief", SECRET, max_age_s=1)
    time.sleep(2.1)
    r = client.get("/", query_string={"token": tok})
    assert r.status_code == 403 and "expired" in r.get_data(as_text=True)



# -- Prolific: the arrival confirmed with the API (fake server on a real socket) -------------
@pytest.fixture
def fake_prolific():
    from test_platforms_prolific import FakeProlific

    fake = FakeProlific()
    yield fake
    fake.close()


def _verifying_app(tmp_path, fake, monkeypatch, mode="auto"):
    monkeypatch.setenv("PROLIFIC_TOKEN", "t0ken-for-tests")
    return make_app(tmp_path, CROWD_PLATFORMS="selfhosted,prolific", PROLIFIC_COMPLETION_CODE="C0DE1234",
                    PROLIFIC_API_BASE=fake.base_url, PROLIFIC_VERIFY_ARRIVAL=mode)


def _workers(app) -> list[str]:
    with app.app_context():
        return list(db.session().scalars(sa.select(Worker.id).order_by(Worker.id)))


def test_prolific_arrival_is_confirmed_with_the_api_once(tmp_path, fake_prolific, monkeypatch):
    fake_prolific.on("GET", f"submissions/{SESSION}/",
                     (200, {}, {"id": SESSION, "participant": PID, "study_id": STUDY, "status": "ACTIVE"}))
    app = _verifying_app(tmp_path, fake_prolific, monkeypatch)
    c = app.test_client()
    args = {"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION}
    assert c.get("/", query_string=args).status_code == 303
    assert c.get("/", query_string=args).status_code == 303  # a reload: remembered, no second API call
    assert [(r["method"], r["path"], r["auth"]) for r in fake_prolific.requests] == [
        ("GET", f"/api/v1/submissions/{SESSION}/", "Token t0ken-for-tests")]
    assert _workers(app) == [f"prolific:{PID}"]


def test_a_forged_prolific_pid_is_turned_away_and_nothing_is_written(tmp_path, fake_prolific, monkeypatch):
    someone = "5f" + "b" * 22
    fake_prolific.on("GET", f"submissions/{SESSION}/",
                     (200, {}, {"id": SESSION, "participant": someone, "study_id": STUDY, "status": "ACTIVE"}))
    fake_prolific.on("GET", "submissions/" + "7d" + "0" * 22 + "/", (404, {}, {"error": "Not found"}))
    app = _verifying_app(tmp_path, fake_prolific, monkeypatch)
    c = app.test_client()
    r = c.get("/", query_string={"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION})
    assert r.status_code == 403 and "Prolific does not know this session" in r.get_data(as_text=True)
    r = c.get("/", query_string={"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": "7d" + "0" * 22})
    assert r.status_code == 403
    assert _workers(app) == []


@pytest.mark.parametrize("mode, expected", [("check", 303), ("require", 403)])
def test_when_prolific_cannot_be_asked_check_lets_in_and_require_turns_away(tmp_path, fake_prolific, monkeypatch,
                                                                            caplog, mode, expected):
    fake_prolific.on("GET", f"submissions/{SESSION}/", *[(503, {}, {"error": "down"})] * 4)
    app = _verifying_app(tmp_path, fake_prolific, monkeypatch, mode)
    r = app.test_client().get("/", query_string={"PROLIFIC_PID": PID, "STUDY_ID": STUDY, "SESSION_ID": SESSION})
    assert r.status_code == expected
    assert len(fake_prolific.requests) == 2  # one retry, then the arrival goes on (or stops)
    assert "Could not confirm Prolific session" in caplog.text
    assert "t0ken-for-tests" not in caplog.text and "t0ken-for-tests" not in r.get_data(as_text=True)
    assert _workers(app) == ([f"prolific:{PID}"] if expected == 303 else [])


def test_prolific_verification_needs_a_token(tmp_path, monkeypatch):
    monkeypatch.delenv("PROLIFIC_TOKEN", raising=False)
    with pytest.raises(Exception, match="PROLIFIC_TOKEN"):
        make_app(tmp_path, CROWD_PLATFORMS="prolific", PROLIFIC_COMPLETION_CODE="C0DE1234",
                 PROLIFIC_VERIFY_ARRIVAL="require")
