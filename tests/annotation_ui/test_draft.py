"""LLM drafts (``python -m annotation_ui draft``) against a local OpenAI-compatible server on a real socket.

The fake (``test_draft_fake``) serves the documented chat-completions shape, with 429
(+ Retry-After), 5xx, malformed JSON, refusals, truncation and wrong box counts
injected; the tests assert what is stored (whole drafts, failures with reasons)
and what is not (nothing half-drafted, never the API key), that a re-run resumes,
that bad input is one line and exit 2, and the verify and blind modes of the
describe task, the text source of the exports, and the ledger's drafting cost.
"""

from __future__ import annotations

import json
import re

import pytest
import sqlalchemy as sa
from app_helpers import (
    DB_PARAMS,
    PASSWORD,
    REGION,
    claim,
    db_url_for,
    make_app,
    qualified_worker,
    route_form,
    textbook_levenshtein,
)
from test_draft_fake import GOOD_DIRECTION, GOOD_LANDMARK, FakeLLM

from annotation_ui import db
from annotation_ui import draft as dr
from annotation_ui import export as export_mod
from annotation_ui.models import Draft, Item, Submission

KEY = "sk-test-do-not-store-0123456789"


@pytest.fixture
def apps(tmp_path):
    """``make(**settings)``: an app of its own on testville (its engine disposed afterwards)."""
    made = []

    def make(db_url=None, **extra):
        made.append(make_app(tmp_path, db_url, **extra))
        return made[-1]

    yield make
    for a in made:
        a.extensions["t2n_db"]["engine"].dispose()


@pytest.fixture
def fake():
    f = FakeLLM()
    yield f
    f.close()


def _drafts(app) -> list[Draft]:
    with app.app_context():
        s = db.session()
        rows = list(s.scalars(sa.select(Draft).order_by(Draft.id)))
        s.commit()  # the rows stay loaded (expire_on_commit is off); a rollback would expire them
        return rows


def _run(app, fake, *, sleeps=None, retries=3, **job):
    client = dr.ChatClient(fake.base, api_key=KEY, retries=retries, backoff_s=0.5,
                           sleep=(sleeps.append if sleeps is not None else (lambda s: None)))
    with app.app_context():
        try:
            return dr.draft_region(db.session(), client, dr.DraftJob(region=REGION, data_dir=app.config["DATA_DIR"],
                                                                     model="fake-vlm", progress=False, **job))
        finally:
            client.close()


def _routes(app) -> list[str]:
    with app.app_context():
        s = db.session()
        keys = list(s.scalars(sa.select(Item.key).where(Item.kind == "describe").order_by(Item.id)))
        s.rollback()
    return keys


@pytest.mark.parametrize("kind", DB_PARAMS)
def test_drafts_every_route_through_429_and_5xx_and_stores_them_whole(tmp_path, apps, fake, kind):
    app = apps(db_url_for(kind, tmp_path))
    sleeps: list[float] = []
    fake.script.extend([("status", 429, {"Retry-After": "7"}), ("status", 503), "ok", "ok"])
    rep = _run(app, fake, sleeps=sleeps)
    assert (rep.routes, rep.drafted, rep.failed, rep.skipped) == (2, 2, 0, 0)
    assert sleeps == [7.0, 1.0]  # Retry-After as asked; then the backoff (0.5 s x 2 on the second try)
    assert len(fake.requests) == 4
    rows = _drafts(app)
    assert [r.status for r in rows] == ["drafted", "drafted"]
    assert [r.route_id for r in rows] == _routes(app)
    for i, r in enumerate(rows, 1):
        assert r.source == "llm:fake-vlm" and r.model == "fake-vlm" and r.prompt_version == dr.PROMPT_VERSION
        assert r.landmarks == [GOOD_LANDMARK.format(k=k) for k in range(1, 5)]
        assert r.directions == [GOOD_DIRECTION.format(k=k) for k in range(1, 5)]
        assert (r.prompt_tokens, r.completion_tokens) == (1000 + i, 100 + i)  # the fake's usage
        assert r.response_id == f"chatcmpl-{i}" and r.finish_reason == "stop" and r.reason is None
        assert r.notes["views"] == 12 and r.notes["map_sketch"]  # 4 landmarks x front, left, right
    assert rep.prompt_tokens == 2003 and rep.completion_tokens == 203
    req = fake.requests[-1]
    assert req["path"] == "/v1/chat/completions"
    assert req["headers"]["Authorization"] == f"Bearer {KEY}"
    body = req["body"]
    assert body["model"] == "fake-vlm" and body["response_format"] == {"type": "json_object"}
    system, user = body["messages"]
    assert "street names" in system["content"] and "stationary" in system["content"]
    images = [p["image_url"]["url"] for p in user["content"] if p["type"] == "image_url"]
    assert len(images) == 13 and images[0].startswith("data:image/png;base64,")  # the map sketch, then the views
    assert all(u.startswith("data:image/jpeg;base64,") for u in images[1:])
    assert "This route has 4 parts" in user["content"][0]["text"]
    # The key is sent, never stored.
    assert all(KEY not in json.dumps([r.landmarks, r.directions, r.reason, r.notes, r.response_id]) for r in rows)


def test_bad_replies_are_failures_with_reasons_and_a_rerun_resumes(app, fake):
    first, second = _routes(app)
    fake.script.extend([("content", '{"landmarks": ["a red house"'), ("refusal", "I can't help with that.")])
    rep = _run(app, fake)
    assert (rep.drafted, rep.failed) == (0, 2) and rep.reasons == {"malformed JSON": 1, "refusal": 1}
    rows = _drafts(app)
    assert [(r.route_id, r.status) for r in rows] == [(first, "failed"), (second, "failed")]
    assert rows[0].reason.startswith("malformed JSON") and rows[1].reason == "refusal: I can't help with that."
    assert all(r.landmarks is None and r.directions is None for r in rows)  # nothing half-drafted
    assert rows[0].prompt_tokens == 1001  # a failed try still cost its tokens

    fake.script.extend(["wrong_count", "ok"])
    rep = _run(app, fake)
    assert (rep.drafted, rep.failed, rep.skipped) == (1, 1, 0)
    rows = _drafts(app)[2:]
    assert (rows[0].route_id, rows[0].status, rows[0].reason) == (first, "failed", "wrong box count: 3 landmarks "
                                                                                   "for 4 parts")
    assert (rows[1].route_id, rows[1].status) == (second, "drafted")

    n = len(fake.requests)
    fake.script.extend([("finish", "length")])
    rep = _run(app, fake)
    assert len(fake.requests) == n + 1 and (rep.drafted, rep.failed, rep.skipped) == (0, 1, 1)  # only the first
    assert _drafts(app)[-1].reason.startswith("truncated")
    fake.script.extend([("finish", "content_filter")])
    _run(app, fake)
    assert _drafts(app)[-1].reason.startswith("refusal: the endpoint's content filter")
    fake.script.extend([("content", '```json\n{"landmarks": [], "directions": [], "note": 1}\n```')])
    _run(app, fake)
    assert "not exactly" in _drafts(app)[-1].reason
    rep = _run(app, fake)  # the fake answers well now
    assert rep.drafted == 1 and _drafts(app)[-1].route_id == first
    n = len(fake.requests)
    rep = _run(app, fake)
    assert len(fake.requests) == n and (rep.drafted, rep.skipped) == (0, 2)  # all drafted: nothing is asked
    drafted = [r for r in _drafts(app) if r.status == "drafted"]
    assert sorted(r.route_id for r in drafted) == sorted([first, second])


def test_an_endpoint_that_keeps_failing_stops_the_run_and_stores_nothing(app, fake):
    fake.script.extend([("status", 503)] * 3)
    with pytest.raises(dr.EndpointError, match="still answered 503 after 2 retries") as e:
        _run(app, fake, retries=2)
    assert e.value.report.drafted == 0 and _drafts(app) == []
    fake.script.extend([("status", 401)])
    with pytest.raises(dr.EndpointError, match="refused the request") as e:
        _run(app, fake)
    assert e.value.status == 401 and KEY not in str(e.value) and _drafts(app) == []
    # Half a run: the first route drafted, then the endpoint gives out; the first stays, the second is not stored.
    fake.script.extend(["ok", ("status", 500), ("status", 500), ("status", 500)])
    with pytest.raises(dr.EndpointError) as e:
        _run(app, fake, retries=2)
    assert e.value.report.drafted == 1 and [r.status for r in _drafts(app)] == ["drafted"]


def test_retry_after_takes_seconds_or_a_date_and_is_capped():
    import datetime as dt

    from annotation_ui._draft_client import MAX_RETRY_AFTER_S, completions_url, retry_after_s

    now = dt.datetime(2026, 12, 18, 1, 0, 0, tzinfo=dt.timezone.utc)
    assert retry_after_s("3", now=now) == 3.0 and retry_after_s(None) is None and retry_after_s("soon") is None
    assert retry_after_s("Fri, 18 Dec 2026 01:00:30 GMT", now=now) == 30.0
    assert retry_after_s("100000", now=now) == MAX_RETRY_AFTER_S
    assert completions_url("http://h:1/v1/") == "http://h:1/v1/chat/completions"
    assert completions_url("https://h/v1/chat/completions") == "https://h/v1/chat/completions"
    with pytest.raises(ValueError, match="not an http"):
        completions_url("127.0.0.1:8000/v1")


def test_levenshtein_matches_the_textbook_dp():
    import random

    rng = random.Random(7)
    for _ in range(300):
        a = "".join(rng.choice("abcé ") for _ in range(rng.randint(0, 25)))
        b = "".join(rng.choice("abcé ") for _ in range(rng.randint(0, 25)))
        assert dr.levenshtein(a, b) == textbook_levenshtein(a, b)
    assert dr.levenshtein("kitten", "sitting") == 3


# -- the command line ----------------------------------------------------------------------
def _main(monkeypatch, tmp_path, app, args, **env):
    from annotation_ui.__main__ import main

    for k, v in {"DATA_DIR": app.config["DATA_DIR"], "SECRET_KEY": "cli-secret", "TQDM_DISABLE": "1",
                 "ANNOTATION_UI_INSTANCE": str(tmp_path / "instance"), "DATABASE_URL": app.config["DATABASE_URL"],
                 "REGION": REGION, **env}.items():
        if v is None:
            monkeypatch.delenv(k, raising=False)
        else:
            monkeypatch.setenv(k, v)
    try:
        return main(args)
    except SystemExit as e:  # a command's own check (cli._fail) exits with its status
        return e.code


def test_the_draft_command_drafts_and_refuses_bad_input_in_one_line(app, fake, tmp_path, monkeypatch, capsys):
    good = ["draft", "--region", REGION, "--endpoint", fake.base, "--model", "fake-vlm"]
    cases = [
        (["draft", "--region", REGION, "--model", "m"], {}, "Missing option '--endpoint'"),
        (good + ["--api-key-env", "T2N_NO_SUCH_KEY"], {"T2N_NO_SUCH_KEY": None}, "'T2N_NO_SUCH_KEY', which is not set"),
        (["draft", "--region", "nowhere", "--endpoint", fake.base, "--model", "m"], {},
         "no route-description tasks of region 'nowhere'"),
        (["draft", "--region", REGION, "--endpoint", "ftp://x/v1", "--model", "m"], {}, "is not an http(s) URL"),
        (good + ["--views", "up"], {}, "--views 'up' must name views"),
        (good + ["--route", "no-such-route"], {}, "has no task for: no-such-route"),
    ]
    for args, env, msg in cases:
        assert _main(monkeypatch, tmp_path, app, args, **env) == 2, args
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert fake.requests == [] and _drafts(app) == []
    # A region with no database at all (no DATABASE_URL: data/<region>/crowd/annotations.db).
    assert _main(monkeypatch, tmp_path, app, ["draft", "--region", "nowhere", "--endpoint", fake.base, "--model",
                                              "m"], DATABASE_URL=None, REGION=None) == 2
    assert "there is no database at" in capsys.readouterr().err

    fake.script.extend([("status", 429, {"Retry-After": "0"}), "ok", ("content", "not json")])
    assert _main(monkeypatch, tmp_path, app, good + ["--api-key-env", "T2N_KEY"], T2N_KEY=KEY) == 0
    out, err = capsys.readouterr()
    assert ("Drafts with llm:fake-vlm (prompt t2n-draft-v1) for 2 routes: 1 drafted, 0 already drafted, 1 failed "
            "(malformed JSON 1); 2,003 prompt and 203 completion tokens.") in out
    assert KEY not in out + err
    assert {r["headers"]["Authorization"] for r in fake.requests} == {f"Bearer {KEY}"}
    assert _main(monkeypatch, tmp_path, app, good) == 0  # resumes: only the failed route is asked again
    assert "1 drafted, 1 already drafted, 0 failed" in capsys.readouterr().out
    assert "Authorization" not in fake.requests[-1]["headers"]  # no --api-key-env: no key sent
    fake.script.extend([("status", 401)])
    assert _main(monkeypatch, tmp_path, app, good + ["--model", "other"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "refused the request (401)" in err


# -- verify and blind mode in the app --------------------------------------------------------
def _add_drafts(app) -> dict[str, int]:
    """One stored draft per describe item (as ``draft`` stores them); return {route id: draft id}."""
    out = {}
    with app.app_context():
        s = db.session()
        for item in s.scalars(sa.select(Item).where(Item.kind == "describe").order_by(Item.id)):
            d = Draft(item_id=item.id, region=item.region, route_id=item.key, source="llm:fake-vlm", model="fake-vlm",
                      prompt_version=dr.PROMPT_VERSION, status="drafted",
                      landmarks=[f"A green kiosk with a striped awning at corner {k}" for k in range(1, 5)],
                      directions=[f"Walk straight on and turn right after block {k}" for k in range(1, 5)],
                      prompt_tokens=2000, completion_tokens=150, notes={})
            s.add(d)
            s.flush()
            out[item.key] = d.id
        s.commit()
    return out


def _route_id(html: str) -> str:
    return json.loads(re.search(r'id="route-data">(.*?)</script>', html, re.S).group(1))["route_id"]


def _draft_form(html: str, **texts) -> dict:
    """The form as a verify page sends it: the boxes as served (the draft), then ``texts`` on top."""
    form = route_form(html)
    for k in range(1, 5):
        for f in ("landmark", "direction"):
            m = re.search(rf'<textarea id="{f}_{k}"[^>]*>(.*?)</textarea>', html, re.S)
            form[f"{f}_{k}"] = m.group(1)
    m = re.search(r'name="llm_draft_id" id="llm-draft-id" value="(\d+)"', html)
    if m:
        form["llm_draft_id"] = m.group(1)
    form.update(texts)
    return form


def _sub(app, path: str) -> Submission:
    with app.app_context():
        s = db.session()
        sub = s.scalar(sa.select(Submission).where(Submission.assignment_id == path.rsplit("/", 1)[-1]))
        s.commit()
        return sub


def test_blind_mode_never_sends_a_draft_and_flags_one_pasted_in(app):
    ids = _add_drafts(app)
    client = app.test_client()
    base = qualified_worker(app, client, "blind-1")
    path, html = claim(client, base, "describe")
    for leak in ("green kiosk", "striped awning", "llm_draft_id", "llm-draft", "fake-vlm"):
        assert leak not in html
    for url in (f"{base}/", path):  # nor in anything else the worker's pages fetch
        assert "green kiosk" not in client.get(url).get_data(as_text=True)
    # The worker pastes the draft's text (got elsewhere) as if written: stored as theirs, but flagged.
    with app.app_context():
        d = db.session().get(Draft, ids[_route_id(html)])
        texts = {f"landmark_{k}": t for k, t in enumerate(d.landmarks, 1)}
        texts.update({f"direction_{k}": t for k, t in enumerate(d.directions, 1)})
    r = client.post(path, data=route_form(html, {**texts, "llm_draft_id": str(d.id)}))
    assert r.status_code == 303
    sub = _sub(app, path)
    assert "draft_id" not in sub.answer  # blind: a posted draft id is not believed
    assert sub.signals["llm_copied"] is True and sub.signals["edit_distance"] == 0 and sub.signals["flagged"]
    assert dr.text_source(source=sub.source, answer=sub.answer) == "human"


def test_verify_mode_fills_the_boxes_and_records_the_edit_distance(tmp_path, apps):
    app = apps(DRAFT_MODE="verify", DRAFT_UNEDITED_MAX_EDITS=3, DRAFT_PRICE_PROMPT_PER_1K=0.005,
                   DRAFT_PRICE_COMPLETION_PER_1K=0.015)
    ids = _add_drafts(app)
    client = app.test_client()
    base = qualified_worker(app, client, "verify-1")
    path, html = claim(client, base, "describe")
    rid = _route_id(html)
    assert "A green kiosk with a striped awning at corner 3" in html and 'id="llm-draft-notice"' in html
    assert f'name="llm_draft_id" id="llm-draft-id" value="{ids[rid]}"' in html
    edited = "A green kiosk with a blue awning at corner 2"
    old = "A green kiosk with a striped awning at corner 2"
    # A validation round trip keeps the draft's id.
    r = client.post(path, data=_draft_form(html, landmark_2=edited, landmark_3="x"))
    assert r.status_code == 422 and f'value="{ids[rid]}"' in r.get_data(as_text=True)
    r = client.post(path, data=_draft_form(html, landmark_2=edited))
    assert r.status_code == 303, r.get_data(as_text=True)
    sub = _sub(app, path)
    assert sub.answer["draft_id"] == ids[rid] and sub.answer["draft_source"] == "llm:fake-vlm"
    assert sub.answer["edit_distance"] == textbook_levenshtein(old, edited) == 6  # "striped" -> "blue"
    assert sub.answer["landmarks"][1] == edited
    assert sub.signals["llm_unedited"] is False and sub.signals["few_keystrokes"] is False
    # The second route: submitted as drafted, flagged as an unedited draft.
    path2, html2 = claim(client, base, "describe")
    assert client.post(path2, data=_draft_form(html2)).status_code == 303
    sub2 = _sub(app, path2)
    assert sub2.answer["edit_distance"] == 0 and sub2.signals["llm_unedited"] is True and sub2.signals["flagged"]
    # The exports say whose text it is; the drafts can go along as llm-only descriptions.
    with app.app_context():
        s = db.session()
        recs = {r["assignment_id"]: r for r in export_mod.description_records(s, REGION)}
        assert recs[path.rsplit("/", 1)[-1]]["text_source"] == "llm-edited"
        assert recs[path.rsplit("/", 1)[-1]]["edit_distance"] == sub.answer["edit_distance"]
        counts = export_mod.export(s, tmp_path / "out", region=REGION, include_drafts=True)
    lines = [json.loads(x) for x in (tmp_path / "out" / "descriptions.jsonl").read_text().splitlines()]
    assert counts["descriptions"] == 4 and sorted(r["text_source"] for r in lines) == [
        "llm-edited", "llm-edited", "llm-only", "llm-only"]
    # The ledger: 2 drafts x (2,000 x $0.005 + 150 x $0.015) / 1,000 = $0.0245, beside the crowd pay.
    admin = app.test_client()
    assert admin.post("/admin/login", data={"password": PASSWORD}).status_code == 303
    page = admin.get("/admin/ledger").get_data(as_text=True)
    assert re.search(r"<td>llm:fake-vlm</td><td class=\"num\">2</td><td class=\"num\">0</td>"
                     r"<td class=\"num\">4,000</td><td class=\"num\">300</td><td class=\"num\">\$0.0245</td>", page)
    assert "Drafting: $0.02" in page
    # The reviewer sees the draft, the edits and the unedited one flagged.
    page = admin.get(f"/admin/submission/{sub.id}").get_data(as_text=True)
    assert f"edited LLM draft #{ids[rid]} (llm:fake-vlm): 6 characters changed" in page
    assert "LLM draft submitted (nearly) unedited" in admin.get(f"/admin/submission/{sub2.id}").get_data(as_text=True)


def test_draft_mode_is_checked(tmp_path):
    from app_helpers import app_config

    from annotation_ui import create_app, settings

    with pytest.raises(settings.SettingsError, match="DRAFT_MODE must be 'blind'"):
        create_app(app_config(tmp_path, DRAFT_MODE="show"))
    with pytest.raises(settings.SettingsError, match="DRAFT_PRICE_PROMPT_PER_1K must be a number"):
        create_app(app_config(tmp_path, DRAFT_PRICE_PROMPT_PER_1K=-1))
