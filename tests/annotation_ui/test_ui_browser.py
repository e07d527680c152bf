"""Real-browser tests: Playwright drives Debian's Chromium against the app on a real socket.

Covers qualification, ranking with the keyboard, one whole route description
(stepping forward and back, typing, a validation round trip, submitting), an
admin review with approve and reject-with-feedback, an MTurk preview page, and
following directions through the street view (keys, button and picture clicks,
a wrong turn to a stored off-route panorama and off the imagery, looking around, stopping),
with the requester's view of the walk. Screenshots of each step go to tests/artifacts/ui/.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import sqlalchemy as sa
from app_helpers import (
    PASSWORD,
    PAYLOADS,
    browser_marks,
    count,
    headless_chromium,
    invite_token,
    live_server,
    make_app,
    qualify_directly,
)

SHOTS = Path(__file__).resolve().parents[1] / "artifacts" / "ui"

pytestmark = browser_marks()
sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright Python package is not installed")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ui")
    app = make_app(tmp, CROWD_PLATFORMS="selfhosted,mturk", WORKERS_PER_ITEM=2, ALLOW_UNVERIFIED_ARRIVALS="mturk")
    SHOTS.mkdir(parents=True, exist_ok=True)
    with live_server(app) as base:
        yield app, base


@pytest.fixture(scope="module")
def browser():
    with headless_chromium() as b:
        yield b


@pytest.fixture
def page(browser):
    ctx = browser.new_context(viewport={"width": 1400, "height": 1000})
    pg = ctx.new_page()
    pg.problems = []  # console errors, CSP violations, page errors, dialogs (an XSS would open one)
    # (a 422 is the app answering a form with corrections to make: expected, not a problem)
    pg.on("console", lambda m: pg.problems.append(f"console {m.type}: {m.text}")
          if m.type == "error" and "status of 422" not in m.text else None)
    pg.on("pageerror", lambda e: pg.problems.append(f"pageerror: {e}"))
    pg.on("dialog", lambda d: (pg.problems.append(f"dialog: {d.message}"), d.dismiss()))
    yield pg
    ctx.close()
    assert pg.problems == []


def shot(pg, name: str) -> None:
    pg.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def _db(app):
    from annotation_ui import db

    return db.session()


def test_qualification(live, page):
    app, base = live
    page.goto(f"{base}/?token={invite_token('qual-browser')}")
    shot(page, "01_qualification_intro")
    page.click("#start-qual")
    page.wait_for_selector("#qual-rank")
    from annotation_ui.models import Item

    with app.app_context():
        s = _db(app)
        for fs in page.query_selector_all("fieldset.qpair"):
            item_id = int(fs.query_selector("input[type=radio]").get_attribute("name").split("_")[1])
            item = s.get(Item, item_id)
            side = "left" if item.gold == item.payload["left"] else "right"
            fs.query_selector(f"input[value={side}]").check()
        s.rollback()
    shot(page, "02_qualification_pairs")
    page.click("#qual-rank-submit")
    page.wait_for_selector("#describe")
    page.wait_for_load_state("load")  # describe.js has run: keys are wired
    assert _poll(lambda: page.inner_text("#position"))
    assert page.is_disabled("#submit")
    for _ in range(40):
        if page.is_disabled("#forward"):
            break
        page.keyboard.press("ArrowRight")
    page.fill("#direction_1", "Walk straight ahead past the yellow pole and turn left at the crossing")
    page.fill("#landmark_1", "A tall green building with a flat roof")
    page.fill("#direction_2", "Go straight on for two blocks and stop at the corner")
    page.fill("#landmark_2", "A low blue house with white windows")
    shot(page, "03_qualification_route")
    assert page.is_enabled("#submit")
    page.click("#submit")
    page.wait_for_selector("#qual-result")
    shot(page, "04_qualification_passed")
    assert "You passed the qualification" in page.inner_text("#qual-result")


def test_ranking_with_the_keyboard(live, page):
    app, base = live
    page.goto(f"{base}/?token={invite_token('rank-browser')}")
    qualify_directly(app, "rank-browser")
    page.reload()
    page.click("#go-rank")
    page.wait_for_selector("#rank-task")
    page.wait_for_load_state("load")
    shot(page, "05_ranking_pair")
    for key in ("1", "ArrowRight", "0"):
        url = page.url
        page.keyboard.press(key)
        page.wait_for_url(lambda u, old=url: u != old)
        page.wait_for_selector("#rank-task")
        page.wait_for_load_state("load")  # rank.js has run: the next key counts
    from annotation_ui.models import Submission

    with app.app_context():
        s = _db(app)
        subs = list(s.scalars(sa.select(Submission).where(Submission.worker_id == "selfhosted:rank-browser")
                              .order_by(Submission.id)))
        assert [x.answer["choice"] for x in subs] == ["left", "right", "tie"]
        assert all(x.answer["client_ms"] is not None for x in subs)
        s.rollback()
    shot(page, "06_ranking_next_pair")


def _canvas_signature(page) -> list[int]:
    return page.evaluate("""() => { const c = document.getElementById('pano');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const out = []; for (let i = 0; i < d.length; i += 4 * 4099) out.push(d[i], d[i + 1], d[i + 2]);"""
                         """ return out; }""")


def _poll(fn, timeout_s: float = 5.0):
    """Return fn()'s first truthy value within timeout_s (page scripts cannot be eval'd under the CSP)."""
    import time

    end = time.time() + timeout_s
    while True:
        v = fn()
        if v or time.time() > end:
            return v
        time.sleep(0.05)


def test_route_description_step_by_step(live, page):
    app, base = live
    page.goto(f"{base}/?token={invite_token('route-browser')}")
    qualify_directly(app, "route-browser")
    page.reload()
    page.click("#go-describe")
    page.wait_for_selector("#describe")
    page.wait_for_load_state("load")
    page.wait_for_timeout(300)
    shot(page, "07_route_start")
    n = page.evaluate("JSON.parse(document.getElementById('route-data').textContent).steps.length")
    assert page.inner_text("#position") == f"Step 1 of {n} · part 1 of 4"
    assert page.is_disabled("#submit") and page.is_disabled("#back")
    assert page.get_attribute("#direction_1", "readonly") is None
    assert page.get_attribute("#direction_2", "readonly") is not None  # part 2 not reached yet
    red0 = page.get_attribute("#map .route-current", "points")
    front0 = page.get_attribute("#view-front", "src")
    assert _poll(lambda: len(set(_canvas_signature(page))) > 3)  # the 360 viewer drew the panorama
    sig0 = _canvas_signature(page)
    # Drag the 360 view: it turns.
    box = page.query_selector("#pano").bounding_box()
    page.mouse.move(box["x"] + 300, box["y"] + 150)
    page.mouse.down()
    page.mouse.move(box["x"] + 100, box["y"] + 150, steps=5)
    page.mouse.up()
    assert _poll(lambda: _canvas_signature(page) != sig0)
    for _ in range(5):
        page.click("#forward")
    assert page.inner_text("#position") == f"Step 6 of {n} · part 2 of 4"
    assert page.get_attribute("#map .route-current", "points") != red0
    assert page.get_attribute("#view-front", "src") != front0
    assert page.get_attribute("#direction_2", "readonly") is None
    assert page.get_attribute("#direction_3", "readonly") is not None
    shot(page, "08_route_part2")
    page.click("#back")
    page.click("#back")
    assert page.inner_text("#position") == f"Step 4 of {n} · part 1 of 4"
    assert page.get_attribute("#direction_2", "readonly") is None  # once reached, stays open
    page.click("#direction_1")
    page.keyboard.type("Go straight ahead and turn right at the third crossing")
    page.click("#landmark_1")
    page.keyboard.type(PAYLOADS[1] + " a tall green building")
    page.click("body", position={"x": 5, "y": 5})
    while page.is_enabled("#forward"):
        page.keyboard.press("ArrowUp")
    assert page.inner_text("#position") == f"Step {n} of {n} · part 4 of 4"
    assert page.is_enabled("#submit")
    for k in (2, 3, 4):
        page.click(f"#direction_{k}")
        page.keyboard.type(f"Turn left and walk straight for block {k}")
        page.click(f"#landmark_{k}")
        page.keyboard.type("x" if k == 2 else f"A red brick house with a clock number {k}")
    shot(page, "09_route_filled")
    page.click("#submit")
    page.wait_for_selector("#form-errors")
    shot(page, "10_route_validation_error")
    assert "Please write at least 2 words for landmark 2." in page.inner_text("#form-errors")
    assert page.input_value("#landmark_1") == PAYLOADS[1] + " a tall green building"
    assert page.input_value("#direction_3") == "Turn left and walk straight for block 3"
    assert page.is_enabled("#submit")  # progress along the route is kept too
    page.fill("#landmark_2", "")
    page.click("#landmark_2")
    page.keyboard.type("A white kiosk with a green awning")
    page.click("#submit")
    page.wait_for_selector("#saved")
    shot(page, "11_route_saved")
    page.wait_for_load_state("load")  # home.js clears the stored draft once the page has run
    assert _poll(lambda: page.evaluate(
        "Object.keys(localStorage).filter(k => k.startsWith('t2n-draft-')).length") == 0)
    from annotation_ui.models import Submission

    with app.app_context():
        s = _db(app)
        sub = s.scalar(sa.select(Submission).where(Submission.worker_id == "selfhosted:route-browser",
                                                   Submission.kind == "describe"))
        assert sub.answer["landmarks"][0] == PAYLOADS[1] + " a tall green building"
        assert sub.answer["landmarks"][1] == "A white kiosk with a green awning"
        assert sub.keystrokes and sub.keystrokes > 150 and sub.paste_events == 0
        s.rollback()


def test_admin_review_approve_and_reject(live, page):
    app, base = live
    page.goto(f"{base}/admin/")
    page.fill("#password", PASSWORD)
    page.click("#sign-in")
    page.wait_for_selector("#progress")
    shot(page, "12_admin_dashboard")
    page.goto(f"{base}/admin/review")
    shot(page, "13_admin_review")
    from annotation_ui.models import Submission

    with app.app_context():
        s = _db(app)
        sampled_pending = sa.select(Submission.id).where(Submission.sampled.is_(True), Submission.review == "pending")
        ids = list(s.scalars(sampled_pending.order_by(Submission.id)))
        s.rollback()
    assert len(ids) >= 2
    # Worker text shows as text, never as markup.
    assert PAYLOADS[1] in page.inner_text("body")
    assert page.query_selector("img[src=x]") is None
    page.click(f"#approve-{ids[0]}")
    page.wait_for_load_state()
    page.click(f"#reject-{ids[1]}")  # no feedback: the browser refuses (required)
    assert page.url.endswith("/admin/review")
    page.fill(f"#feedback-{ids[1]}", "Please describe buildings you can see, not the street names.")
    shot(page, "14_admin_reject_feedback")
    page.click(f"#reject-{ids[1]}")
    page.wait_for_load_state()
    shot(page, "15_admin_after_review")
    with app.app_context():
        s = _db(app)
        a, b = (s.get(Submission, i) for i in ids[:2])
        assert a.review == "approved" and b.review == "rejected"
        assert b.feedback == "Please describe buildings you can see, not the street names."
        s.rollback()
    page.goto(f"{base}/admin/ledger")
    shot(page, "16_admin_ledger")
    assert "Payments" in page.inner_text("h1")


def test_mturk_preview_page(live, page):
    app, base = live
    from annotation_ui.models import Assignment, Submission, Worker

    before = [count(app, m) for m in (Worker, Assignment, Submission)]
    page.goto(f"{base}/?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId=3HHHHHHHHHHHHHHHHHHHHHHHHHHHHH")
    page.wait_for_selector("#preview-banner")
    page.wait_for_load_state("load")
    page.wait_for_load_state("load")
    for _ in range(20):
        page.keyboard.press("ArrowRight")
    shot(page, "17_mturk_preview")
    assert page.is_disabled("#submit")
    assert page.is_disabled("#landmark_1")
    assert page.query_selector("input[name=csrf_token]") is None
    assert [count(app, m) for m in (Worker, Assignment, Submission)] == before
    with app.app_context():
        s = _db(app)
        leased = s.scalar(sa.select(sa.func.count()).select_from(Assignment)
                          .where(Assignment.worker_id.is_(None), Assignment.status != "open"))
        assert leased == 0
        s.rollback()




# -- following the directions -------------------------------------------------------------------
@pytest.fixture(scope="module")
def follow_live(tmp_path_factory):
    """An app on its own copy of testville, with one description to follow and off-route panoramas at (1, 1), (1, 3).

    They are stored as the panos stage stores every node's: one equirectangular
    image per node in the main index, its centre facing its yaw
    (``north_offset_deg``, here not north), a red "N" pole where it faces north
    and a blue "E" one at east, so the screenshots show which way the view faces.
    """
    import pandas as pd
    from app_helpers import REGION, describe_as, node_id, publish_follows
    from PIL import Image, ImageDraw
    tmp = tmp_path_factory.mktemp("follow-ui")
    app = make_app(tmp, own_data=True, FAST_FOLLOW_S=0.0)
    panos = tmp / "data" / REGION / "panos"
    rows = []
    for n, yaw in ((node_id(1, 1), 200.0), (node_id(1, 3), 75.0)):
        img = Image.new("RGB", (256, 128), (150, 190, 230))
        d = ImageDraw.Draw(img)
        d.rectangle([0, 64, 256, 128], fill=(110, 104, 96))
        for i in range(6):
            d.rectangle([i * 43 + 4, 30 + (i * 7) % 20, i * 43 + 36, 64], fill=(180 - i * 20, 120 + i * 15, 90))
        for bearing, colour, letter in ((0.0, (220, 30, 30), "N"), (90.0, (30, 30, 220), "E")):
            x = int(round((((bearing - yaw) / 360.0 + 0.5) % 1.0) * 256))  # the column facing that bearing
            d.rectangle([x - 2, 14, x + 2, 100], fill=colour)
            d.text((x + 4, 4), letter, fill=colour)
        rel = f"images/000/render-{n}.jpg"
        (panos / rel).parent.mkdir(parents=True, exist_ok=True)
        img.save(panos / rel, quality=90)
        rows.append({"pano_id": f"render-{n}-h000", "node_id": n, "path": rel, "heading_deg": 0.0,
                     "north_offset_deg": yaw, "provider": "render"})
    index = pd.read_parquet(panos / "index.parquet")
    pd.concat([index, pd.DataFrame(rows)], ignore_index=True).to_parquet(panos / "index.parquet", index=False)
    client = app.test_client()
    sid = describe_as(app, client, "ui-writer")
    publish_follows(app)
    SHOTS.mkdir(parents=True, exist_ok=True)
    with live_server(app) as base:
        yield app, base, sid


def _walked(page) -> str:
    return page.inner_text("#walk-position")


def _move(page, do, metres: int) -> None:
    """Do one action (a key or a click) and wait until the server's answer is on the page."""
    do()
    assert _poll(lambda: _walked(page).startswith(f"Walked {metres} m")), _walked(page)


def test_following_directions_with_clicks_and_keys(follow_live, page):
    app, base, desc_id = follow_live
    page.goto(f"{base}/?token={invite_token('follow-browser')}")
    qualify_directly(app, "follow-browser")
    page.reload()
    page.click("#go-follow")
    page.wait_for_selector("#follow")
    page.wait_for_load_state("load")
    assert _poll(lambda: len(set(_canvas_signature(page))) > 3)  # the start view is drawn
    shot(page, "18_follow_start")
    text = page.inner_text("#instruction")
    assert "Walk straight on and turn left at crossing 1" in text and "A tall yellow building" in text
    assert page.query_selector("#map") is None and page.query_selector("#route-data") is None
    assert "728 m" in page.inner_text("#budget-note") and "stops by itself" in page.inner_text("#budget-note")
    assert page.is_visible("#move-0") and "road" in page.get_attribute("#move-0", "class")
    assert "road" not in page.get_attribute("#move-2", "class")  # no road to the right at the start corner
    assert page.query_selector_all("#chevrons .chevron")  # the road ahead is marked on the ground
    _move(page, lambda: page.keyboard.press("ArrowUp"), 40)
    # A wrong turn with a click on the left button: off the route, to (1, 1), which has its stored panorama.
    sig_route = _canvas_signature(page)
    _move(page, lambda: page.click("#move-6"), 80)
    assert _poll(lambda: _canvas_signature(page) != sig_route and len(set(_canvas_signature(page))) > 3)
    assert page.is_hidden("#no-imagery")
    shot(page, "19_follow_off_route_graph")  # facing north: the red N pole ahead
    _move(page, lambda: page.keyboard.press("1"), 120)  # on to (2, 1): no panorama at all, and the page says so
    assert _poll(lambda: page.is_visible("#no-imagery"))
    shot(page, "20_follow_no_imagery")
    _move(page, lambda: page.keyboard.press("5"), 160)  # turn back
    assert page.is_hidden("#no-imagery")
    _move(page, lambda: page.keyboard.press("ArrowUp"), 200)  # (0, 1), facing south
    _move(page, lambda: page.keyboard.press("7"), 240)  # left: east again, on the route at (0, 2)
    # A click (not a drag) in the middle of the picture walks straight on.
    box = page.query_selector("#pano").bounding_box()
    _move(page, lambda: page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] * 0.7), 280)
    assert _poll(lambda: len(set(_canvas_signature(page))) > 3)
    sig0 = _canvas_signature(page)
    page.mouse.move(box["x"] + 400, box["y"] + 150)
    page.mouse.down()
    page.mouse.move(box["x"] + 150, box["y"] + 150, steps=6)
    page.mouse.up()
    assert _poll(lambda: _canvas_signature(page) != sig0)  # the drag turned the view; nothing moved
    assert _walked(page).startswith("Walked 280 m")
    shot(page, "21_follow_looking_around")
    _move(page, lambda: page.keyboard.press("ArrowUp"), 320)
    _move(page, lambda: page.keyboard.press("ArrowUp"), 360)  # (0, 5), the corner
    _move(page, lambda: page.keyboard.press("ArrowLeft"), 400)  # north
    for k in range(4):
        _move(page, lambda: page.keyboard.press("1"), 440 + 40 * k)
    _move(page, lambda: page.keyboard.press("ArrowLeft"), 600)  # west along row 5
    for k in range(3):
        _move(page, lambda: page.keyboard.press("ArrowUp"), 640 + 40 * k)
    page.keyboard.press("s")
    assert _poll(lambda: page.is_visible("#stop-confirm"))
    shot(page, "22_follow_stop_confirm")
    page.keyboard.press("Escape")
    assert page.is_hidden("#stop-confirm") and _walked(page).startswith("Walked 720 m")
    page.keyboard.press("Enter")
    assert _poll(lambda: page.is_visible("#stop-confirm"))
    page.keyboard.press("Enter")
    page.wait_for_selector("#follow-saved")
    shot(page, "23_follow_saved")
    from annotation_ui.models import FollowStep, Submission

    with app.app_context():
        s = _db(app)
        sub = s.scalar(sa.select(Submission).where(Submission.worker_id == "selfhosted:follow-browser",
                                                   Submission.kind == "follow"))
        a = sub.answer
        assert a["stopped_by"] == "worker" and a["metrics"]["success"] == 1.0 and a["metrics"]["steps"] == 18
        assert a["actions"] == [0, 6, 0, 4, 0, 6, 0, 0, 0, 6, 0, 0, 0, 0, 6, 0, 0, 0, 8]
        assert [st["imagery"] for st in a["steps"]][:5] == ["route", "graph", None, "graph", "route"]
        assert a["view_drags"] >= 1 and all(st["client_ts_ms"] for st in a["steps"])
        assert s.scalar(sa.select(sa.func.count()).select_from(FollowStep)
                        .where(FollowStep.assignment_id == sub.assignment_id)) == 19
        follow_id = sub.id
        s.rollback()
    # The requester sees the walk on the description's page, and in the Human row.
    page.goto(f"{base}/admin/")
    page.fill("#password", PASSWORD)
    page.click("#sign-in")
    page.wait_for_selector("#human-row")
    shot(page, "24_admin_human_row")
    assert "human" in page.inner_text("#human-row")
    page.goto(f"{base}/admin/submission/{desc_id}")
    page.wait_for_selector(f"#followers-{desc_id}")
    assert "selfhosted:follow-browser" in page.inner_text(f"#followers-{desc_id}")
    shot(page, "25_admin_description_followers")
    page.goto(f"{base}/admin/submission/{follow_id}")
    page.wait_for_selector(".walk-fig")
    assert "reached the goal" in page.inner_text("body")
    shot(page, "26_admin_follow_walk")
