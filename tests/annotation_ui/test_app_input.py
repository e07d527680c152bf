"""Input the app is handed: text is stored as it was checked, numbers are range-checked, the CLI refuses cleanly.

Issue 14, findings 5 (checked text is stored text), 6 (no 500 on bad numbers;
the MTurk preview image only with MTurk) and 9 (command-line input: one line,
exit 2, nothing created).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import unicodedata
from pathlib import Path

import pytest
import sqlalchemy as sa
from app_helpers import (
    PASSWORD,
    PAYLOADS,
    REGION,
    app_config,
    claim,
    csrf_of,
    describe_as,
    make_app,
    publish_follows,
    qualified_worker,
    route_form,
    shared_region_data,
)

from annotation_ui import db, qualification, quality
from annotation_ui.models import Batch, Payment, Region, Submission, Worker

ROOT = Path(__file__).resolve().parents[2]
NFD_STREET = unicodedata.normalize("NFC", "Töölönkatu")  # the region's name (composed); workers write it decomposed


def login(client) -> str:
    assert client.post("/admin/login", data={"password": PASSWORD}).status_code == 303
    return csrf_of(client.get("/admin/").get_data(as_text=True))


def _stored_answer(app) -> dict:
    with app.app_context():
        s = db.session()
        sub = s.scalar(sa.select(Submission).order_by(Submission.id.desc()).limit(1))
        s.rollback()
        return {"answer": sub.answer, "signals": sub.signals}


def _add_street(app, name: str) -> None:
    with app.app_context():
        s = db.session()
        reg = s.get(Region, REGION)
        reg.street_names = list(reg.street_names) + [name]
        s.commit()
    app.extensions.pop("t2n_street_patterns", None)


# -- finding 5: the checked text is the stored text -----------------------------------------
def test_tabs_and_carriage_returns_are_not_stored(app, client):
    base = qualified_worker(app, client, "tabby")
    path, html = claim(client, base, "describe")
    raw = "A tall\tyellow building\r\nwith a clock\r"
    r = client.post(path, data=route_form(html, {"landmark_1": raw, "direction_1": "\tWalk straight on\t"}))
    assert r.status_code == 303, r.get_data(as_text=True)
    answer = _stored_answer(app)["answer"]
    assert answer["landmarks"][0] == "A tall yellow building\nwith a clock"
    assert answer["directions"][0] == "Walk straight on"
    assert not any(ch in t for t in answer["landmarks"] + answer["directions"] for ch in "\t\r")


def test_the_length_limit_counts_the_stored_nfc_text(app, client):
    base = qualified_worker(app, client, "accents")
    path, html = claim(client, base, "describe")
    word = "e\u0301" * 149  # 298 code points as sent, 149 once composed (é)
    raw = f"{word} {word}"
    assert len(raw) == 597 and len(unicodedata.normalize("NFC", raw)) == 299
    assert client.post(path, data=route_form(html, {"landmark_1": raw})).status_code == 303
    stored = _stored_answer(app)["answer"]["landmarks"][0]
    assert stored == unicodedata.normalize("NFC", raw) and len(stored) <= 300


def test_letters_nfc_cannot_compose_count_as_they_are_stored(app, client):
    base = qualified_worker(app, client, "xacute")
    path, html = claim(client, base, "describe")
    raw = "x\u0301" * 100 + " " + "x\u0301" * 51  # x has no precomposed acute: 303 code points in NFC too
    r = client.post(path, data=route_form(html, {"landmark_1": raw}))
    assert r.status_code == 422
    assert "Landmark 1 is too long (303 characters; at most 300)." in r.get_data(as_text=True)


def test_piles_of_combining_marks_are_refused_and_the_text_is_shown_again(app, client):
    base = qualified_worker(app, client, "zalgo")
    path, html = claim(client, base, "describe")
    raw = "a" + "\u0301\u0302\u0303\u0304\u0306" * 4 + " tall tower"
    r = client.post(path, data=route_form(html, {"landmark_2": raw}))
    page = r.get_data(as_text=True)
    assert r.status_code == 422
    assert "Landmark 2 has more than 4 accents on one letter." in page
    assert raw in page  # what the worker typed comes back
    # Vietnamese (two marks on a letter, even after NFC) is fine.
    assert quality.check_texts([("landmark_1", "landmark 1", quality.clean("Nhà thờ Đức Bà ở đây"))], max_chars=300,
                               min_words={"landmark": 2}) == {}


def test_what_was_typed_is_shown_again_as_typed_on_an_error(app, client):
    base = qualified_worker(app, client, "retype")
    path, html = claim(client, base, "describe")
    raw = "  A red\tdoor  "
    r = client.post(path, data=route_form(html, {"landmark_1": raw, "landmark_2": ""}))
    assert r.status_code == 422
    assert raw.strip() in r.get_data(as_text=True)


@pytest.mark.parametrize("written", [unicodedata.normalize("NFD", NFD_STREET), "Ｔöölönkatu",
                                     unicodedata.normalize("NFD", NFD_STREET).upper()])
def test_street_names_in_any_unicode_form_are_flagged_and_stored_composed(app, client, written):
    _add_street(app, unicodedata.normalize("NFC", NFD_STREET))
    base = qualified_worker(app, client, "nfd")
    path, html = claim(client, base, "describe")
    direction = f"Walk along {written} and turn left"
    assert client.post(path, data=route_form(html, {"direction_1": direction})).status_code == 303
    got = _stored_answer(app)
    assert got["signals"]["street_names"] == [NFD_STREET]
    assert got["answer"]["directions"][0] == unicodedata.normalize("NFC", direction)


def test_the_qualification_finds_street_names_written_decomposed():
    pats = quality.street_name_patterns([unicodedata.normalize("NFC", NFD_STREET)])
    answer = {"landmarks": ["A tall yellow building with a clock", "The green kiosk by the park"],
              "directions": [unicodedata.normalize("NFD", f"Go straight along {NFD_STREET} now"),
                             "Turn left at the second crossing here"]}
    reasons = qualification.qualification_reasons(answer, pats, min_words=3)
    assert f"Directions 1 uses a street name ({NFD_STREET}); please describe what you can see instead." in reasons


def test_printable_payloads_are_stored_byte_for_byte(app, client):
    base = qualified_worker(app, client, "bytes")
    path, html = claim(client, base, "describe")
    texts = {f"landmark_{k}": p + " tall tower" for k, p in enumerate(PAYLOADS, 1)}
    texts["direction_1"] = unicodedata.normalize("NFC", "Ünïcödé straight ahead, café on the left")
    assert client.post(path, data=route_form(html, texts)).status_code == 303
    answer = _stored_answer(app)["answer"]
    assert answer["landmarks"] == [p + " tall tower" for p in PAYLOADS]
    assert answer["directions"][0] == texts["direction_1"]


@pytest.mark.parametrize("feedback", ["Please describe\x07 the buildings", "Please describe the \u202ebuildings",
                                      "Please describe the buildings\x00"])
def test_reject_feedback_is_checked_like_worker_text(app, client, feedback):
    base = qualified_worker(app, client, "fb")
    path, html = claim(client, base, "describe")
    assert client.post(path, data=route_form(html)).status_code == 303
    tok = login(client)
    with app.app_context():
        sid = db.session().scalar(sa.select(Submission.id))
    r = client.post(f"/admin/submission/{sid}/reject", data={"csrf_token": tok, "feedback": feedback})
    assert r.status_code == 422
    assert "characters that are not allowed" in r.get_data(as_text=True)
    with app.app_context():
        assert db.session().get(Submission, sid).review == "pending"
    ok = client.post(f"/admin/submission/{sid}/reject",
                     data={"csrf_token": tok, "feedback": "  Please describe\tthe buildings  "})
    assert ok.status_code == 303
    with app.app_context():
        assert db.session().get(Submission, sid).feedback == "Please describe the buildings"


def test_block_reason_and_bonus_note_are_checked(app, client):
    qualified_worker(app, client, "noted")
    tok = login(client)
    r = client.post("/admin/workers/selfhosted:noted/block", data={"csrf_token": tok, "reason": "copied\x1b[31m text"})
    assert r.status_code == 400 and "not allowed (U+001B)" in r.get_data(as_text=True)
    r = client.post("/admin/workers/selfhosted:noted/block", data={"csrf_token": tok, "reason": "x" * 501})
    assert r.status_code == 400 and "0 to 500 characters" in r.get_data(as_text=True)
    r = client.post("/admin/ledger/selfhosted:noted/bonus",
                    data={"csrf_token": tok, "cents": "50", "note": "top\x07up"})
    assert r.status_code == 400
    with app.app_context():
        s = db.session()
        assert not s.get(Worker, "selfhosted:noted").blocked
        assert s.scalar(sa.select(sa.func.count()).select_from(Payment)) == 0
        s.rollback()
    r = client.post("/admin/workers/selfhosted:noted/block", data={"csrf_token": tok, "reason": " copied\ttext "})
    assert r.status_code == 303
    with app.app_context():
        assert db.session().get(Worker, "selfhosted:noted").blocked_reason == "copied text"


# -- finding 6: ids and numbers from requests ------------------------------------------------
HUGE = "999999999999999999999"


@pytest.mark.parametrize("url", [f"/admin/submission/{HUGE}", "/admin/submission/2147483648",
                                 f"/follow/preview/{HUGE}.jpg", f"/w/x/follow/a1/view/{HUGE}.jpg"])
def test_huge_ids_in_urls_are_404(client, url):
    login(client)
    assert client.get(url).status_code == 404


@pytest.mark.parametrize("action", ["approve", "reject"])
def test_huge_ids_in_admin_posts_are_404(client, action):
    tok = login(client)
    r = client.post(f"/admin/submission/{HUGE}/{action}", data={"csrf_token": tok, "feedback": "x" * 20})
    assert r.status_code == 404


def test_the_int_converter_still_matches_ordinary_ids(app):
    adapter = app.url_map.bind("localhost")
    assert adapter.match("/admin/submission/2147483647") == ("admin.submission", {"sid": 2147483647})


def test_the_follow_preview_image_is_served_only_with_mturk(tmp_path):
    fapp = make_app(tmp_path)
    describe_as(fapp, fapp.test_client(), "writer")
    publish_follows(fapp)
    with fapp.app_context():
        from annotation_ui.models import Item

        item_id = db.session().scalar(sa.select(Item.id).where(Item.kind == "follow"))
    assert fapp.test_client().get(f"/follow/preview/{item_id}.jpg").status_code == 404  # selfhosted only
    fapp.extensions["t2n_db"]["engine"].dispose()
    mapp = make_app(tmp_path, publish=False, CROWD_PLATFORMS="selfhosted,mturk")
    if "mturk" in mapp.extensions["t2n_platforms"]:
        assert mapp.test_client().get(f"/follow/preview/{item_id}.jpg").status_code == 200
    mapp.extensions["t2n_db"]["engine"].dispose()


@pytest.mark.parametrize("cents", ["abc", "1e3", "", "0", "10001", "-5", "5_0", "٥٠", "9" * 40])
def test_bad_bonus_amounts_are_400_with_a_message(app, client, cents):
    qualified_worker(app, client, "earner")
    tok = login(client)
    r = client.post("/admin/ledger/selfhosted:earner/bonus", data={"csrf_token": tok, "cents": cents})
    assert r.status_code == 400
    assert "A bonus (in cents) must be a whole number from 1 to 10,000" in r.get_data(as_text=True)
    with app.app_context():
        assert db.session().scalar(sa.select(sa.func.count()).select_from(Payment)) == 0


@pytest.mark.parametrize("votes", ["abc", "1e3", "0", "-1", "1001"])
def test_bad_gold_vote_counts_are_400_with_a_message(client, votes):
    tok = login(client)
    r = client.post("/admin/gold", data={"csrf_token": tok, "min_votes": votes})
    assert r.status_code == 400
    assert "Votes needed must be a whole number from 1 to 1,000" in r.get_data(as_text=True)


@pytest.mark.parametrize("workers", ["abc", "0", "101", "2.5", "1e2"])
def test_bad_workers_per_item_are_400_and_publish_nothing(tmp_path, workers):
    app = make_app(tmp_path, publish=False)
    c = app.test_client()
    tok = login(c)
    r = c.post("/admin/publish", data={"csrf_token": tok, "region": REGION, "kind_rank": "1",
                                       "workers_per_item": workers})
    assert r.status_code == 400
    assert "Workers per item must be a whole number from 1 to 100" in r.get_data(as_text=True)
    with app.app_context():
        assert db.session().scalar(sa.select(sa.func.count()).select_from(Batch)) == 0
    ok = c.post("/admin/publish", data={"csrf_token": tok, "region": REGION, "kind_rank": "1",
                                        "workers_per_item": ""})  # blank: the default
    assert ok.status_code == 200 and "new assignments in batch" in ok.get_data(as_text=True)
    app.extensions["t2n_db"]["engine"].dispose()


# -- finding 9: the command line ---------------------------------------------------------------
def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def _env(tmp_path: Path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("REGION", "DATABASE_URL", "PORT", "CROWD_PLATFORMS", "SECRET_KEY", "FLASK_APP")}
    data = tmp_path / "data"
    env.update({"DATA_DIR": str(data), "TALK2NAV_DATA": str(data), "ANNOTATION_UI_INSTANCE": str(tmp_path / "inst"),
                "SECRET_KEY": "cli-secret"})
    env.update(extra)
    return {k: v for k, v in env.items() if v is not None}


def _run(args, env):
    return subprocess.run([sys.executable, "-m", "annotation_ui", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)


def _refused(tmp_path: Path, args, env, *, says: str):
    before = _files(tmp_path)
    r = _run(args, env)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert says in lines[0], lines[0]
    assert _files(tmp_path) == before  # no database, no folder, no secret
    return lines[0]


def _region_copy(tmp_path: Path, name: str = REGION) -> Path:
    dest = tmp_path / "data" / name
    shutil.copytree(shared_region_data() / REGION, dest, ignore=shutil.ignore_patterns("*.db", "crowd"))
    return dest


@pytest.mark.parametrize("line, says", [
    ("[1, 2, 3]", "tasks.jsonl' line 2 is not a JSON object"),
    ('{"path_a": "a.jpg", "path_b": "b.jpg"}', "tasks.jsonl' line 2 has no pair_id"),
    ('{"pair_id": "p9", "path_a": "a.jpg"}', "tasks.jsonl' line 2 (pair 'p9') has no path_b"),
    ('"just text"', "tasks.jsonl' line 2 is not a JSON object"),
    ("{not json", "tasks.jsonl' line 2 is not valid JSON"),
])
def test_import_of_a_bad_tasks_line_is_one_line_and_writes_nothing(tmp_path, line, says):
    pairs = tmp_path / "data" / "bad" / "pairs"
    pairs.mkdir(parents=True)
    good = {"pair_id": "p1", "path_a": "views/a.jpg", "path_b": "views/b.jpg"}
    (pairs / "tasks.jsonl").write_text(json.dumps(good) + "\n" + line + "\n")
    _refused(tmp_path, ["import", "--region", "bad"], _env(tmp_path), says=says)


@pytest.mark.parametrize("record, says", [
    ({"route_id": "r1", "sub_routes": [[0, 1]]},
     "landmarks.jsonl' line 3 (route 'r1'): nodes must be a list of node ids"),
    ({"route_id": "r1", "nodes": [99999], "sub_routes": [[0]], "landmarks": []}, "nodes must be a list of node ids"),
    ({"route_id": "r1", "nodes": [0, 1], "sub_routes": [[0, 5]], "landmarks": []}, "sub_routes must be lists"),
    ([1, 2, 3], "landmarks.jsonl' line 3 is not a JSON object"),
])
def test_import_of_a_bad_route_line_is_one_line_and_writes_nothing(tmp_path, record, says):
    root = _region_copy(tmp_path)
    lines = (root / "landmarks.jsonl").read_text().splitlines()
    (root / "landmarks.jsonl").write_text("\n".join(lines + [json.dumps(record)]) + "\n")
    _refused(tmp_path, ["import", "--region", REGION], _env(tmp_path), says=says)


@pytest.mark.parametrize("args", [["import", "--region", "../x"], ["import", "--region=../x"],
                                  ["export", "--out", "out", "--region", "../x"],
                                  ["publish", "--kind", "rank", "--region", "Bad Name"]])
def test_a_region_that_is_not_a_folder_name_is_refused(tmp_path, args):
    (tmp_path / "data").mkdir()
    _refused(tmp_path, args, _env(tmp_path), says="is not a region name")


def test_import_of_a_region_without_files_makes_no_database(tmp_path):
    (tmp_path / "data").mkdir()
    _refused(tmp_path, ["import", "--region", "nosuch"], _env(tmp_path), says="Region 'nosuch' has neither")


@pytest.mark.parametrize("args", [["import", "--workers", "0"], ["publish", "--kind", "rank", "--workers", "0"],
                                  ["import", "--workers", "101"], ["import", "--workers", "abc"],
                                  ["gold-from-consensus", "--min-votes", "0"], ["serve", "--port", "0"]])
def test_zero_or_bad_counts_are_refused_not_replaced_by_the_default(tmp_path, args):
    _region_copy(tmp_path)
    _refused(tmp_path, args, _env(tmp_path, REGION=REGION), says="Invalid value for")


@pytest.mark.parametrize("setting, says", [
    ({"PORT": "abc"}, "Environment variable PORT must be a whole number, got 'abc'"),
    ({"PORT": "70000"}, "PORT must be a port number from 1 to 65535"),
    ({"DATABASE_URL": "not a url"}, "DATABASE_URL is not a database URL"),
    ({"DATABASE_URL": "nosuchdb://user:hunter2@host/db"}, "DATABASE_URL names an unknown database kind 'nosuchdb'"),
    ({"CROWD_PLATFORMS": "evil"}, "CROWD_PLATFORMS names unknown platforms ['evil']"),
    ({"REGION": "../x"}, "REGION '../x' is not a valid region name"),
])
def test_bad_settings_are_one_line(tmp_path, setting, says):
    _region_copy(tmp_path)
    line = _refused(tmp_path, ["import", "--region", REGION], _env(tmp_path, **setting), says=says)
    assert "hunter2" not in line


def test_commands_that_need_a_database_do_not_make_an_empty_one(tmp_path):
    (tmp_path / "data").mkdir()
    env = _env(tmp_path)
    for args in (["export", "--out", str(tmp_path / "data" / "out"), "--region", "nosuch"], ["db", "current"],
                 ["publish", "--kind", "rank", "--region", "typo"], ["recount-followers"]):
        _refused(tmp_path, args, env, says="there is no database at")


@pytest.mark.parametrize("args", [["--help"], [], ["import", "--help"], ["serve", "--help"]])
def test_help_opens_no_database_and_writes_nothing(tmp_path, args):
    (tmp_path / "data").mkdir()
    env = _env(tmp_path, SECRET_KEY=None)  # not even a secret key file
    before = _files(tmp_path)
    r = _run(args, env)
    assert r.returncode == 0, r.stderr
    assert "Usage: python -m annotation_ui" in r.stdout
    assert _files(tmp_path) == before


def test_create_app_opens_the_database_lazily_only_when_asked(tmp_path):
    from annotation_ui import create_app

    cfg = app_config(tmp_path, f"sqlite:///{tmp_path / 'lazy.db'}")
    lazy = create_app(cfg, lazy_db=True)
    assert not (tmp_path / "lazy.db").exists()
    with lazy.app_context():
        assert db.current_revision(db.engine()) is not None  # made and migrated on first use
    lazy.extensions["t2n_db"]["engine"].dispose()
    eager = create_app(app_config(tmp_path, f"sqlite:///{tmp_path / 'eager.db'}"))
    assert (tmp_path / "eager.db").exists()
    eager.extensions["t2n_db"]["engine"].dispose()


def test_create_app_refuses_a_bad_region_before_making_anything(tmp_path):
    from annotation_ui import create_app, settings

    cfg = app_config(tmp_path, f"sqlite:///{tmp_path / 'x.db'}", REGION="../x")
    before = _files(tmp_path)
    with pytest.raises(settings.SettingsError, match="REGION '../x' is not a valid region name"):
        create_app(cfg)
    assert _files(tmp_path) == before
