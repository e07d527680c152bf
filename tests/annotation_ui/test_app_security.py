"""Security: CSP, escaping of worker text, CSRF bound to the assignment, ownership,
replays, admin authentication, image paths, secrets, input checks."""

from __future__ import annotations

import json
import os
import re

import pytest
import sqlalchemy as sa
from app_helpers import (
    PASSWORD,
    PAYLOADS,
    REGION,
    SECRET,
    claim,
    count,
    csrf_of,
    make_app,
    qualified_worker,
    route_form,
)

from annotation_ui import db
from annotation_ui.models import Submission


def admin_login(client):
    r = client.post("/admin/login", data={"password": PASSWORD})
    assert r.status_code == 303


def admin_token(client) -> str:
    return csrf_of(client.get("/admin/").get_data(as_text=True))


# -- headers --------------------------------------------------------------------------
def _csp(resp) -> dict[str, str]:
    out = {}
    for part in resp.headers["Content-Security-Policy"].split(";"):
        name, _, value = part.strip().partition(" ")
        out[name] = value
    return out


def test_csp_forbids_inline_script_and_foreign_frames(client):
    r = client.get("/")
    csp = _csp(r)
    assert csp["script-src"] == "'self'"
    assert "'unsafe-inline'" not in r.headers["Content-Security-Policy"]
    assert csp["frame-ancestors"] == "'self'"
    assert csp["object-src"] == "'none'" and csp["base-uri"] == "'none'"
    assert r.headers["X-Content-Type-Options"] == "nosniff"
    assert r.headers["Referrer-Policy"] == "no-referrer"


@pytest.mark.parametrize(("settings", "frame_ancestors", "form_action"), [
    ({"CROWD_PLATFORMS": "selfhosted,mturk"},
     "'self' https://www.mturk.com https://worker.mturk.com https://workersandbox.mturk.com",
     "'self' https://www.mturk.com https://workersandbox.mturk.com"),
    ({"CROWD_PLATFORMS": "mturk", "MTURK_SUBMIT_HOSTS": "https://workersandbox.mturk.com"},
     "'self' https://workersandbox.mturk.com", "'self' https://workersandbox.mturk.com"),
    ({"CROWD_PLATFORMS": "selfhosted,prolific", "PROLIFIC_COMPLETION_CODE": "C1A2B3C4"},
     "'self'", "'self' https://app.prolific.com"),
])
def test_csp_comes_from_the_platforms_in_use(tmp_path, settings, frame_ancestors, form_action):
    app = make_app(tmp_path, publish=False, ALLOW_UNVERIFIED_ARRIVALS="prolific,mturk", **settings)
    csp = _csp(app.test_client().get("/"))
    assert csp["frame-ancestors"] == frame_ancestors
    assert csp["form-action"] == form_action
    app.extensions["t2n_db"]["engine"].dispose()


def test_no_inline_script_or_style_attribute_in_any_page(app, client):
    base = qualified_worker(app, client, "csp")
    pages = [client.get("/").get_data(as_text=True), client.get(base + "/").get_data(as_text=True),
             claim(client, base, "describe")[1], claim(client, base, "rank")[1]]
    admin_login(client)
    for p in ("/admin/", "/admin/review", "/admin/workers", "/admin/ledger", "/admin/publish", "/admin/invite"):
        pages.append(client.get(p).get_data(as_text=True))
    for html in pages:
        for m in re.finditer(r"<script([^>]*)>(.*?)</script>", html, re.S):
            attrs, body = m.groups()
            assert "src=" in attrs or 'type="application/json"' in attrs, attrs
            if "src=" in attrs:
                assert not body.strip()
        assert not re.search(r"\son[a-z]+\s*=", html), "inline event handler"
        assert not re.search(r"\sstyle\s*=", html), "inline style attribute"


def test_front_end_code_never_uses_inner_html():
    from pathlib import Path

    import annotation_ui

    js = Path(annotation_ui.__file__).parent / "static" / "js"
    for f in js.glob("*.js"):
        text = f.read_text()
        assert "innerHTML" not in text and "outerHTML" not in text and "insertAdjacentHTML" not in text, f.name
        assert "document.write" not in text and "eval(" not in text, f.name


# -- escaping of worker text ------------------------------------------------------------
@pytest.mark.parametrize("payload", PAYLOADS)
def test_worker_text_is_escaped_on_validation_review_and_json(app, client, payload):
    base = qualified_worker(app, client, "mallory")
    path, html = claim(client, base, "describe")
    # 1. the validation page (landmark 2 left empty so the form comes back)
    r = client.post(path, data=route_form(html, {"landmark_1": payload + " tall tower", "landmark_2": ""}))
    page = r.get_data(as_text=True)
    assert r.status_code == 422
    assert payload not in page or payload == "javascript:alert(1)"
    assert "&lt;" in page or payload == "javascript:alert(1)"
    # 2. stored, then shown on the review pages
    form = route_form(html, {"landmark_1": payload + " tall tower", "direction_1": payload + " go left"})
    assert client.post(path, data=form).status_code == 303
    admin_login(client)
    with app.app_context():
        sid = db.session().scalar(sa.select(Submission.id))
    for url in ("/admin/review", f"/admin/submission/{sid}"):
        page = client.get(url).get_data(as_text=True)
        assert "tall tower" in page
        if payload.startswith("<") or payload.startswith('"'):
            assert payload not in page
        # never as a link or attribute
        assert 'href="javascript:' not in page and "onerror=alert" not in page.replace("onerror=alert(1)&gt;", "")
    # 3. rejected with the payload as feedback: still escaped
    client.post(f"/admin/submission/{sid}/reject", data={"csrf_token": admin_token(client),
                                                          "feedback": payload + " please describe buildings"})
    page = client.get(f"/admin/submission/{sid}").get_data(as_text=True)
    assert "please describe buildings" in page
    if payload[0] in '<"':
        assert payload not in page
    # 4. JSON: no raw angle brackets or quotes that could break out
    body = client.get("/api/admin/submissions").get_data(as_text=True)
    assert "<" not in body and ">" not in body
    assert json.loads(body)["submissions"][0]["answer"]["landmarks"][0] == payload + " tall tower"


def test_route_json_in_the_page_cannot_close_its_script_tag(app, client):
    from annotation_ui.models import Item

    with app.app_context():
        s = db.session()
        item = s.scalar(sa.select(Item).where(Item.kind == "describe"))
        p = dict(item.payload)
        p["route_id"] = "</script><script>alert(1)</script>"
        item.payload = p
        s.commit()
    base = qualified_worker(app, client, "json")
    for _ in range(2):
        path, html = claim(client, base, "describe")
        assert "</script><script>alert(1)" not in html
        client.post(path + "/return", data={"csrf_token": csrf_of(client.get(base + "/").get_data(as_text=True)[
            client.get(base + "/").get_data(as_text=True).index("/return"):])})


# -- CSRF, ownership, replays ------------------------------------------------------------
def test_csrf_token_is_bound_to_its_assignment(app, client):
    base = qualified_worker(app, client, "bob")
    p1, h1 = claim(client, base, "rank")
    p2, h2 = claim(client, base, "describe")
    tok_rank = csrf_of(h1, "rank-form")
    r = client.post(p2, data=route_form(h2, {"csrf_token": tok_rank}))
    assert r.status_code == 400
    assert "This form has expired or belongs to another task." in r.get_data(as_text=True)
    assert client.post(p1, data={"choice": "left"}).status_code == 400  # no token at all
    assert count(app, Submission) == 0


def test_a_worker_cannot_act_on_another_workers_assignment(app, client):
    base_a = qualified_worker(app, client, "alice")
    path, html = claim(client, base_a, "rank")
    aid = path.rsplit("/", 1)[1]
    c2 = app.test_client()
    base_b = qualified_worker(app, c2, "eve")
    assert c2.get(f"{base_b}/task/{aid}").status_code == 404
    # Even with alice's token, eve's ticket does not match it.
    r = c2.post(f"{base_b}/task/{aid}", data={"csrf_token": csrf_of(html, "rank-form"), "choice": "left"})
    assert r.status_code in (400, 404)
    assert c2.post(f"{base_b}/task/{aid}/return", data={"csrf_token": "x"}).status_code == 404
    # A worker id in the URL is never believed.
    assert c2.get(f"{base_b}/task/{aid}", query_string={"workerId": "alice"}).status_code == 404
    assert count(app, Submission) == 0


def test_replays_and_double_clicks_leave_one_submission(app, client):
    base = qualified_worker(app, client, "double")
    path, html = claim(client, base, "rank")
    form = {"csrf_token": csrf_of(html, "rank-form"), "choice": "left"}
    codes = [client.post(path, data=form).status_code for _ in range(5)]
    assert codes == [303] * 5
    assert count(app, Submission) == 1


# -- admin ------------------------------------------------------------------------------
ADMIN_GET = ["/admin/", "/admin/review", "/admin/workers", "/admin/ledger", "/admin/publish", "/admin/invite",
             "/admin/submission/1"]
ADMIN_POST = ["/admin/logout", "/admin/publish", "/admin/submission/1/approve", "/admin/submission/1/reject",
              "/admin/workers/x/block", "/admin/workers/x/unblock", "/admin/workers/x/approve-rest",
              "/admin/ledger/x/bonus", "/admin/ledger/x/paid", "/admin/export", "/admin/invite"]


@pytest.mark.parametrize("url", ADMIN_GET)
def test_admin_pages_need_a_login(client, url):
    r = client.get(url)
    assert r.status_code == 302 and "/admin/login" in r.headers["Location"]


@pytest.mark.parametrize("url", ADMIN_POST)
def test_admin_actions_need_a_login(client, url):
    r = client.post(url, data={"feedback": "x" * 20})
    assert r.status_code == 302 and "/admin/login" in r.headers["Location"]


@pytest.mark.parametrize("url", ["/api/admin/progress", "/api/admin/submissions"])
def test_admin_json_needs_a_login(client, url):
    assert client.get(url).status_code == 401


def test_admin_login_rejects_a_wrong_password(client):
    r = client.post("/admin/login", data={"password": PASSWORD + "x"})
    assert r.status_code == 401 and "That password is not right." in r.get_data(as_text=True)
    assert client.get("/admin/").status_code == 302


def test_admin_login_is_off_without_a_password(tmp_path):
    app = make_app(tmp_path, publish=False, ADMIN_PASSWORD=None)
    r = app.test_client().post("/admin/login", data={"password": ""})
    assert "Admin sign-in is off: set ADMIN_PASSWORD" in r.get_data(as_text=True)
    app.extensions["t2n_db"]["engine"].dispose()


def test_admin_posts_need_the_admin_csrf_token(client):
    admin_login(client)
    r = client.post("/admin/export", data={})
    assert r.status_code == 400


def test_admin_login_does_not_redirect_off_site(client):
    r = client.post("/admin/login?next=//evil.example.com/x", data={"password": PASSWORD})
    assert r.headers["Location"] == "/admin/"



def test_worker_pages_keep_no_session_and_the_admin_keeps_its_own(app, client):
    """Only /admin keeps state in the session cookie; a worker's page neither reads nor sets one."""
    from flask import session

    from annotation_ui.security import AdminSessions

    base = qualified_worker(app, client, "cookieless")
    path, _ = claim(client, base, "rank")
    page = client.get(path)
    assert page.status_code == 200
    assert "Set-Cookie" not in page.headers and "Cookie" not in page.headers.get("Vary", "")
    assert isinstance(app.session_interface, AdminSessions)
    with app.test_request_context(path):
        app.preprocess_request()
        with pytest.raises(RuntimeError, match="only /admin pages keep state"):
            session["x"] = 1
    admin_login(client)  # the admin's cookie: the real session, on admin pages and the admin API alike
    assert client.get("/admin/").status_code == 200
    assert client.get("/api/admin/progress").status_code == 200
    worker_page = client.get(path)  # the same browser: the cookie comes along, nothing breaks
    assert worker_page.status_code == 200


def test_static_urls_are_built_once_and_follow_the_script_root(app):
    from flask import url_for

    from annotation_ui import static_url

    with app.test_request_context("/"):
        assert static_url("css/app.css") == url_for("static", filename="css/app.css") == "/static/css/app.css"
    with app.test_request_context("/", base_url="http://localhost/annotate"):  # mounted under a prefix
        assert static_url("css/app.css") == url_for("static", filename="css/app.css") == "/annotate/static/css/app.css"

# -- images -----------------------------------------------------------------------------
@pytest.fixture
def own_app(tmp_path):
    app = make_app(tmp_path, own_data=True)
    yield app
    app.extensions["t2n_db"]["engine"].dispose()


@pytest.mark.parametrize("path", [
    "../graph/nodes.parquet", "..%2Fgraph%2Fnodes.parquet", "pano/../../routes.jsonl", "%2E%2E/landmarks.jsonl",
    "/etc/passwd", "%2Fetc%2Fpasswd", "//etc/passwd", "pano/%00.jpg", "pano/missing.jpg",
    "../../../../../../etc/passwd", "..\\..\\etc\\passwd",
])
def test_image_routes_cannot_escape_the_panos_folder(own_app, path):
    # (werkzeug first folds "//" into "/" with a redirect; follow it)
    r = own_app.test_client().get(f"/media/{REGION}/{path}", follow_redirects=True)
    assert r.status_code == 404


def test_image_route_refuses_symlinks_out_and_other_regions(own_app, tmp_path):
    data = tmp_path / "data"
    secret = tmp_path / "secret.jpg"
    secret.write_bytes(b"\xff\xd8 not for you")
    os.symlink(secret, data / REGION / "panos" / "pano" / "link.jpg")
    os.symlink(data / REGION / "graph", data / REGION / "panos" / "graphlink")
    c = own_app.test_client()
    assert c.get(f"/media/{REGION}/pano/link.jpg").status_code == 404
    assert c.get(f"/media/{REGION}/graphlink/nodes.parquet").status_code == 404
    assert c.get("/media/..%2F/x.jpg", follow_redirects=True).status_code == 404
    assert c.get("/media/Bad.Region/pano/x.jpg").status_code == 404
    ok = next((data / REGION / "panos" / "pano").glob("render-*.jpg")).name
    with c.get(f"/media/{REGION}/pano/{ok}") as r:
        assert r.status_code == 200 and r.mimetype == "image/jpeg"
        assert r.headers["Cache-Control"].startswith("public") or "max-age" in r.headers["Cache-Control"]


def test_only_images_are_served(own_app, tmp_path):
    (tmp_path / "data" / REGION / "panos" / "notes.txt").write_text("hello")
    assert own_app.test_client().get(f"/media/{REGION}/notes.txt").status_code == 404


# -- secrets ----------------------------------------------------------------------------
def test_no_secret_reaches_a_page(app, client):
    base = qualified_worker(app, client, "peek")
    pages = [client.get(base + "/").get_data(as_text=True), claim(client, base, "describe")[1],
             client.get("/api/health").get_data(as_text=True)]
    admin_login(client)
    for p in ("/admin/", "/admin/review", "/admin/workers", "/admin/ledger", "/admin/publish", "/admin/invite",
              "/api/admin/progress"):
        pages.append(client.get(p).get_data(as_text=True))
    for html in pages:
        assert SECRET not in html and PASSWORD not in html
        assert "DATABASE_URL" not in html


# -- input checks -----------------------------------------------------------------------
@pytest.mark.parametrize("field, text, message", [
    ("landmark_1", "", "Please describe landmark 1."),
    ("direction_2", "   ", "Please describe the directions for part 2."),
    ("landmark_3", "x" * 301, "Landmark 3 is too long (301 characters; at most 300)."),
    ("landmark_1", "bell\x07 tower here",
     "Landmark 1 contains characters that are not allowed (U+0007). Please use plain text."),
    ("direction_1", "go\u202eleft now", "The directions for part 1 contains characters that are not allowed (U+202E)."),
    ("landmark_2", "Tower", "Please write at least 2 words for landmark 2."),
])
def test_input_checks_have_clear_messages(app, client, field, text, message):
    base = qualified_worker(app, client, "typo")
    path, html = claim(client, base, "describe")
    r = client.post(path, data=route_form(html, {field: text}))
    assert r.status_code == 422
    assert message in r.get_data(as_text=True)


def test_oversized_posts_are_refused(app, client):
    base = qualified_worker(app, client, "huge")
    path, html = claim(client, base, "describe")
    r = client.post(path, data=route_form(html, {"landmark_1": "x" * 300_000}))
    assert r.status_code == 413
    assert "too large" in r.get_data(as_text=True)
