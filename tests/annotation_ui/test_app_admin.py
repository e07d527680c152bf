"""The requester's side: publish, progress, sampling for review, approve/reject, block, payments."""

from __future__ import annotations

import re

import sqlalchemy as sa
from app_helpers import PASSWORD, claim, count, csrf_of, make_app, qualified_worker, route_form

from annotation_ui import db
from annotation_ui.models import Assignment, Payment, Submission, Worker


def login(client) -> str:
    assert client.post("/admin/login", data={"password": PASSWORD}).status_code == 303
    return csrf_of(client.get("/admin/").get_data(as_text=True))


def do_rank(client, base, n=1):
    for _ in range(n):
        path, html = claim(client, base, "rank")
        assert client.post(path, data={"csrf_token": csrf_of(html, "rank-form"), "choice": "left"}).status_code == 303


def do_route(client, base, **texts):
    path, html = claim(client, base, "describe")
    assert client.post(path, data=route_form(html, texts)).status_code == 303
    return path.rsplit("/", 1)[1]


def test_dashboard_shows_progress(app, client):
    base = qualified_worker(app, client, "w1")
    do_rank(client, base, 2)
    login(client)
    page = client.get("/admin/").get_data(as_text=True)
    assert 'id="progress"' in page
    assert "<td>rank</td><td class=\"num\">6</td>" in page
    assert "pending review" in page


def test_publish_page_imports_and_publishes(tmp_path):
    app = make_app(tmp_path, publish=False)
    c = app.test_client()
    tok = login(c)
    page = c.get("/admin/publish").get_data(as_text=True)
    assert "pairs/tasks.jsonl: found" in page
    r = c.post("/admin/publish", data={"csrf_token": tok, "region": "testville", "kind_rank": "1",
                                       "kind_describe": "1", "workers_per_item": "3"})
    page = r.get_data(as_text=True)
    assert "rank: 18 new assignments" in page and "describe: 6 new assignments" in page
    assert count(app, Assignment) == 24
    r = c.post("/admin/publish", data={"csrf_token": tok, "region": "testville", "workers_per_item": "3"})
    assert "Please choose at least one kind of task to publish." in r.get_data(as_text=True)
    app.extensions["t2n_db"]["engine"].dispose()


def test_sampling_takes_each_workers_first_submissions_then_one_in_every_few(tmp_path):
    app = make_app(tmp_path, REVIEW_SAMPLE_FIRST=2, REVIEW_SAMPLE_EVERY=3, WORKERS_PER_ITEM=1)
    c = app.test_client()
    base = qualified_worker(app, c, "steady")
    do_rank(c, base, 6)
    with app.app_context():
        flags = list(db.session().scalars(sa.select(Submission.sampled).order_by(Submission.id)))
    # submissions 0, 1 (first two), then 3 (n % 3 == 0); 6 would be next
    assert flags == [True, True, False, True, False, False]
    app.extensions["t2n_db"]["engine"].dispose()


def test_review_approve_and_reject_with_required_feedback(app, client):
    base = qualified_worker(app, client, "rev")
    do_route(client, base)
    do_rank(client, base)
    tok = login(client)
    page = client.get("/admin/review").get_data(as_text=True)
    assert "Worker selfhosted:rev" in page
    with app.app_context():
        ids = list(db.session().scalars(sa.select(Submission.id).order_by(Submission.id)))
    r = client.post(f"/admin/submission/{ids[0]}/approve", data={"csrf_token": tok})
    assert r.status_code == 303
    r = client.post(f"/admin/submission/{ids[1]}/reject", data={"csrf_token": tok, "feedback": "bad"})
    assert r.status_code == 422
    assert "Please write feedback for the worker (10 to 2,000 characters)" in r.get_data(as_text=True)
    r = client.post(f"/admin/submission/{ids[1]}/reject",
                    data={"csrf_token": tok, "feedback": "Both images were the same; please look closely.",
                          "republish": "1"})
    assert r.status_code == 303
    with app.app_context():
        s = db.session()
        a, b = (s.get(Submission, i) for i in ids)
        assert a.review == "approved" and b.review == "rejected"
        assert b.feedback == "Both images were the same; please look closely."
        pays = list(s.scalars(sa.select(Payment)))
        assert [(p.submission_id, p.amount_cents) for p in pays] == [(a.id, 50)]
        # The rejected pair went back to the pool as a new slot.
        assert s.scalar(sa.select(sa.func.count()).select_from(Assignment).where(Assignment.item_id == b.item_id)) == 3
    # Approving twice pays once.
    client.post(f"/admin/submission/{ids[0]}/approve", data={"csrf_token": tok})
    assert count(app, Payment) == 1


def test_approve_the_rest_of_a_workers_pending_work(tmp_path):
    app = make_app(tmp_path, REVIEW_SAMPLE_FIRST=1, REVIEW_SAMPLE_EVERY=100)
    c = app.test_client()
    base = qualified_worker(app, c, "bulk")
    do_rank(c, base, 4)
    tok = login(c)
    page = c.get("/admin/review").get_data(as_text=True)
    assert "Approve this worker's other 3 pending submissions" in page
    c.post("/admin/workers/selfhosted:bulk/approve-rest", data={"csrf_token": tok})
    with app.app_context():
        states = list(db.session().scalars(sa.select(Submission.review).order_by(Submission.id)))
    assert states == ["pending", "approved", "approved", "approved"]
    app.extensions["t2n_db"]["engine"].dispose()


def test_quality_signals_are_shown(app, client):
    base = qualified_worker(app, client, "paster")
    do_route(client, base, paste_events="3", keystrokes="5", direction_1="Walk along Bulevardi and turn left")
    c2 = app.test_client()
    base2 = qualified_worker(app, c2, "copycat")
    do_route(c2, base2, paste_events="0", keystrokes="5", direction_1="Walk along Bulevardi and turn left")
    login(client)
    page = client.get("/admin/review").get_data(as_text=True)
    assert "pasted text" in page and "fewer keystrokes than characters" in page
    assert "street names: Bulevardi" in page
    assert "near-duplicate of #" in page


def test_fast_submissions_are_flagged(tmp_path):
    app = make_app(tmp_path, FAST_RANK_S=60.0)
    c = app.test_client()
    base = qualified_worker(app, c, "speedy")
    do_rank(c, base)
    login(c)
    assert "implausibly fast" in c.get("/admin/review").get_data(as_text=True)
    app.extensions["t2n_db"]["engine"].dispose()


def test_block_releases_leases_and_unblock(app, client):
    base = qualified_worker(app, client, "naughty")
    path, _ = claim(client, base, "describe")
    tok = login(client)
    r = client.post("/admin/workers/selfhosted:naughty/block", data={"csrf_token": tok, "reason": "copied text"})
    assert r.status_code == 303
    with app.app_context():
        s = db.session()
        assert s.get(Worker, "selfhosted:naughty").blocked
        assert s.get(Assignment, path.rsplit("/", 1)[1]).status == "open"
    assert "blocked: copied text" in client.get("/admin/workers").get_data(as_text=True)
    client.post("/admin/workers/selfhosted:naughty/unblock", data={"csrf_token": tok})
    with app.app_context():
        assert not db.session().get(Worker, "selfhosted:naughty").blocked


def test_ledger_reports_the_effective_hourly_rate(app, client):
    base = qualified_worker(app, client, "earner")
    do_route(client, base)
    with app.app_context():
        s = db.session()
        sub = s.scalar(sa.select(Submission))
        sub.time_s = 360.0  # six minutes for a $0.50 route: $5/h
        s.commit()
        sid = sub.id
    tok = login(client)
    client.post(f"/admin/submission/{sid}/approve", data={"csrf_token": tok})
    page = client.get("/admin/ledger").get_data(as_text=True)
    assert "$5.00/h" in page and "below target" in page
    assert "Bonus $0.50 to reach target" in page
    assert "ranking pays $7.20/h (5 s each) and route description $10.00/h (3 minutes each)" in page
    client.post("/admin/ledger/selfhosted:earner/bonus", data={"csrf_token": tok, "cents": "50"})
    page = client.get("/admin/ledger").get_data(as_text=True)
    assert "$10.00/h" in page
    client.post("/admin/ledger/selfhosted:earner/paid", data={"csrf_token": tok})
    with app.app_context():
        assert set(db.session().scalars(sa.select(Payment.status))) == {"paid"}


def test_invite_page_makes_links(client):
    tok = login(client)
    page = client.post("/admin/invite", data={"csrf_token": tok, "workers": "ann\nbea"}).get_data(as_text=True)
    assert page.count("/?token=") == 4  # two links, each as text and href
    page = client.post("/admin/invite", data={"csrf_token": tok, "workers": "bad id!"}).get_data(as_text=True)
    assert "is not valid" in page


def test_api_progress_and_health(app, client):
    assert client.get("/api/health").get_json() == {"status": "ok"}
    login(client)
    data = client.get("/api/admin/progress").get_json()
    assert data["assignments"]["rank"]["open"] == 12


def test_logout(client):
    tok = login(client)
    client.post("/admin/logout", data={"csrf_token": tok})
    assert client.get("/admin/").status_code == 302


def test_gold_pairs_from_unanimous_approved_judgements(tmp_path):
    from annotation_ui.models import Item

    app = make_app(tmp_path, WORKERS_PER_ITEM=3)
    clients = []
    for i in range(3):
        c = app.test_client()
        do_rank(c, qualified_worker(app, c, f"judge{i}"), 6)
        clients.append(c)
    with app.app_context():
        s = db.session()
        s.execute(sa.update(Submission).values(review="approved"))
        s.commit()
    c = clients[0]
    tok = login(c)
    page = c.post("/admin/gold", data={"csrf_token": tok}).get_data(as_text=True)
    # Each pair is served the same way round to everyone and all three judges chose "left": all unanimous.
    n = int(re.search(r"Added (\d+) gold pairs", page).group(1))
    assert n == 6
    with app.app_context():
        n_qual_rank = db.session().scalar(sa.select(sa.func.count()).select_from(Item).where(Item.kind == "qual_rank"))
        assert n_qual_rank == 4 + 6
    assert "Added 0 gold pairs." in app.test_cli_runner().invoke(args=["gold-from-consensus"]).output
    app.extensions["t2n_db"]["engine"].dispose()


def test_tile_url_is_allowed_by_the_csp_and_reaches_the_map(tmp_path):
    app = make_app(tmp_path, TILE_URL="https://tile.openstreetmap.org/{z}/{x}/{y}.png")
    c = app.test_client()
    csp = c.get("/").headers["Content-Security-Policy"]
    assert "img-src 'self' data: blob: https://tile.openstreetmap.org" in csp
    base = qualified_worker(app, c, "tiles")
    _, html = claim(c, base, "describe")
    assert 'data-tile-url="https://tile.openstreetmap.org/{z}/{x}/{y}.png"' in html
    app.extensions["t2n_db"]["engine"].dispose()
