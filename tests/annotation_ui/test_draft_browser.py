"""The verify-mode describe task in a real browser (Playwright and Debian's Chromium, the app on a real socket).

The route's LLM draft arrives in the 8 boxes; the worker walks the route, edits
one box and submits; the stored answer carries the draft's id and the right edit
distance. Screenshots go to tests/artifacts/ui/ beside the other browser tests'.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import sqlalchemy as sa
from app_helpers import (
    browser_marks,
    headless_chromium,
    invite_token,
    live_server,
    make_app,
    qualify_directly,
    textbook_levenshtein,
)

SHOTS = Path(__file__).resolve().parents[1] / "artifacts" / "ui"

pytestmark = browser_marks()
sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright Python package is not installed")

LANDMARKS = [f"A green kiosk with a striped awning at corner {k}" for k in range(1, 5)]
DIRECTIONS = [f"Walk straight on and turn right after block {k}" for k in range(1, 5)]


@pytest.fixture(scope="module")
def verify_live(tmp_path_factory):
    from annotation_ui import db
    from annotation_ui.draft import PROMPT_VERSION
    from annotation_ui.models import Draft, Item

    tmp = tmp_path_factory.mktemp("ui-verify")
    app = make_app(tmp, DRAFT_MODE="verify", WORKERS_PER_ITEM=1)
    with app.app_context():
        s = db.session()
        for item in s.scalars(sa.select(Item).where(Item.kind == "describe")):
            s.add(Draft(item_id=item.id, region=item.region, route_id=item.key, source="llm:fake-vlm",
                        model="fake-vlm", prompt_version=PROMPT_VERSION, status="drafted", landmarks=LANDMARKS,
                        directions=DIRECTIONS, prompt_tokens=2000, completion_tokens=150, notes={}))
        s.commit()
    SHOTS.mkdir(parents=True, exist_ok=True)
    with live_server(app) as base:
        yield app, base


@pytest.fixture(scope="module")
def browser():
    with headless_chromium() as b:
        yield b


def test_verify_mode_task_prefilled_edited_and_measured(verify_live, browser):
    app, base = verify_live
    ctx = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = ctx.new_page()
    problems = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"pageerror: {e}"))
    try:
        page.goto(f"{base}/?token={invite_token('verify-browser')}")
        qualify_directly(app, "verify-browser")
        page.reload()
        page.click("#go-describe")
        page.wait_for_selector("#describe")
        page.wait_for_load_state("load")
        # The draft is in all 8 boxes, with the notice that it is one.
        for k in range(1, 5):
            assert page.input_value(f"#landmark_{k}") == LANDMARKS[k - 1]
            assert page.input_value(f"#direction_{k}") == DIRECTIONS[k - 1]
        assert "written by a language model" in page.inner_text("#llm-draft-notice")
        page.wait_for_timeout(300)
        page.screenshot(path=str(SHOTS / "draft_01_verify_prefilled.png"), full_page=True)
        while page.is_enabled("#forward"):
            page.click("#forward")
        # The worker corrects one box: the awning of landmark 2 is blue, not striped.
        page.click("#landmark_2")
        page.keyboard.press("End")
        for _ in range(len("striped awning at corner 2")):
            page.keyboard.press("Backspace")
        page.keyboard.type("blue awning and a bench at corner 2")
        edited = page.input_value("#landmark_2")
        assert edited == "A green kiosk with a blue awning and a bench at corner 2"
        page.screenshot(path=str(SHOTS / "draft_02_verify_edited.png"), full_page=True)
        page.click("#submit")
        page.wait_for_selector("#saved")
        page.screenshot(path=str(SHOTS / "draft_03_verify_saved.png"), full_page=True)
    finally:
        ctx.close()
    assert problems == []
    from annotation_ui import db
    from annotation_ui.models import Draft, Submission

    with app.app_context():
        s = db.session()
        sub = s.scalar(sa.select(Submission).where(Submission.worker_id == "selfhosted:verify-browser",
                                                   Submission.kind == "describe"))
        d = s.get(Draft, sub.answer["draft_id"])
        assert d.item_id == sub.item_id and sub.answer["draft_source"] == "llm:fake-vlm"
        assert sub.answer["landmarks"][1] == edited
        assert sub.answer["landmarks"][0] == LANDMARKS[0] and sub.answer["directions"] == DIRECTIONS
        assert sub.answer["edit_distance"] == textbook_levenshtein(LANDMARKS[1], edited) > 0
        assert sub.signals["llm_unedited"] is False and sub.keystrokes >= len("blue awning and a bench at corner 2")
        s.rollback()
