"""Curation: cleanup, spelling (offline for real, LanguageTool against a local fake server), flags, report."""

from __future__ import annotations

import json
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs

import pytest

from core import io as _io
from pipeline import config, curate
from pipeline._spell import SymSpellCorrector, apply_edits, clean_text, make_corrector, protected_vocabulary
from pipeline.synthetic import synthesize_region, write_region_config

PROTECTED = protected_vocabulary(["Mannerheimintie", "Starbucks", "Kiasma", "Fazer Café"])


@pytest.fixture(scope="module")
def offline():
    return SymSpellCorrector(PROTECTED)


@pytest.mark.parametrize(
    ("raw", "clean", "kinds"),
    [
        ("turn\u200b left", "turn left", ["zero-width"]),
        ("a red\ufffd house", "a red house", ["replacement"]),
        ("go\x07 straight\n\tthen  stop ", "go straight then stop", ["control"]),
        ("caf\u0065\u0301", "caf\u00e9", []),  # NFC composes e + combining acute
        ("\ufeffbig\u00a0tree", "big tree", ["zero-width"]),
        ("soft\u00adhyphen", "softhyphen", ["zero-width"]),
        (None, "", []),
    ],
)
def test_clean_text_removes_junk_and_normalises(raw, clean, kinds):
    text, removed = clean_text(raw)
    assert text == clean
    assert sorted({r["kind"] for r in removed}) == sorted(set(kinds))


def test_offline_corrector_fixes_typos_and_records_each(offline):
    text, edits = offline.correct("Trun rigth at teh buliding")
    assert text == "Turn right at the building"
    assert [(e["before"], e["after"]) for e in edits] == [
        ("Trun", "Turn"), ("rigth", "right"), ("teh", "the"), ("buliding", "building")]
    assert all(e["source"] == "offline-symspell" and e["rule"].startswith("SYMSPELL_EDIT_DISTANCE_") for e in edits)
    # Offsets point into the text given, and replaying them reproduces the output.
    assert apply_edits("Trun rigth at teh buliding", edits) == text
    assert "Trun rigth at teh buliding"[edits[1]["start"]:edits[1]["end"]] == "rigth"


@pytest.mark.parametrize(
    "sentence",
    ["Kiasma is on your left", "walk past the starbucks", "pass kiasma and Fazer Café", "the Mannerheimintie crossing"],
)
def test_protected_names_are_never_corrected(offline, sentence):
    text, edits = offline.correct(sentence)
    assert text == sentence and edits == []


def test_unprotected_name_would_be_corrected(offline):
    # Without protection, symspell turns "kiasma" into "miasma": the vocabulary is what saves it.
    text, _ = SymSpellCorrector(frozenset()).correct("pass kiasma")
    assert text == "pass miasma"
    assert offline.correct("pass kiasma")[0] == "pass kiasma"


def test_assemble_instruction_in_route_order_with_spans_and_token_classes():
    lms = ["a red church", "Starbucks on the left", "a tall tower", "the big park"]
    drs = ["go straight", "turn left.", "", "walk ahead"]
    ins = curate.assemble_instruction(lms, drs)
    assert ins["text"] == ("go straight a red church turn left. Starbucks on the left a tall tower "
                           "walk ahead the big park")
    spans = ins["spans"]
    assert [(s["kind"], s["index"]) for s in spans[:4]] == [
        ("direction", 1), ("landmark", 1), ("direction", 2), ("landmark", 2)]
    for s, seg in zip(spans, [drs[0], lms[0], drs[1], lms[1], drs[2], lms[2], drs[3], lms[3]]):
        assert ins["text"][s["start"]:s["end"]] == seg
    assert spans[4]["start"] == spans[4]["end"]  # the empty direction 3
    for tok, (a, b), cls in zip(ins["tokens"], ins["token_spans"], ins["token_classes"]):
        assert ins["text"][a:b] == tok
        inside = [s for s in spans if s["start"] <= a and b <= s["end"] and s["start"] < s["end"]]
        assert cls == (0 if inside[0]["kind"] == "landmark" else 1)
    assert ins["tokens"][:5] == ["go", "straight", "a", "red", "church"]
    assert ins["token_classes"][:5] == [1, 1, 0, 0, 0]
    assert "." in ins["tokens"]
    assert ins["segments"][1] == {"landmark": "Starbucks on the left", "direction": "turn left."}


def _desc(i, worker, landmarks, directions, **kw):
    return {"description_id": f"d{i}", "assignment_id": f"a{i}", "route_id": f"r{i % 3}", "worker_id": worker,
            "platform": "simulated", "source": "simulated", "landmarks": landmarks, "directions": directions,
            "started_at": "2026-01-01T10:00:00Z", "submitted_at": "2026-01-01T10:03:00Z", "time_s": 180.0,
            "keystrokes": 300, "paste_events": 0, "review": "approved", "feedback": None, **kw}


GOOD_L = ["a red brick church with a tower", "a white hotel with flags outside", "a small green kiosk on the corner",
          "a tall glass office building ahead"]
GOOD_D = ["go straight for two blocks", "turn left at the traffic light", "continue ahead past the park",
          "turn right and walk to the end"]


@pytest.fixture(scope="module")
def curated(offline):
    recs = [
        _desc(0, "w1", GOOD_L, GOOD_D),
        _desc(1, "w2", GOOD_L, GOOD_D),  # the same description from another worker
        _desc(2, "w1", GOOD_L, GOOD_D),  # and from the same worker again: not a cross-worker duplicate of d0
        _desc(3, "w3", ["", "ok", "the blue tram stop on Mannerheimintie", "a bakery with a yellow sign"],
              ["walk down mannerheimintie until the end", "trun rigth at teh crossing", "go on", "stop at the door"]),
        _desc(4, "w4", ["eine rote Kirche mit einem Turm", "ein weißes Hotel mit Fahnen", "ein kleiner grüner Kiosk",
                        "ein hohes Bürogebäude aus Glas"],
              ["gehen Sie geradeaus zwei Blöcke", "biegen Sie an der Ampel links ab", "weiter am Park vorbei",
               "biegen Sie rechts ab bis zum Ende"]),
        _desc(5, "w5", ["a cafe\u200b with red\ufffd chairs", "Kiasma on your left", "a Starbucks sign", "a fountain"],
              ["go straight for about 100 meters", "walk past kiasma", "turn left", "the park is ahead"]),
    ]
    out = curate.curate_descriptions(recs, streets=["Mannerheimintie", "Bulevardi"], protected=PROTECTED,
                                     corrector=offline, progress=False)
    return {r["description_id"]: r for r in out}


def _flags(rec, flag):
    return [(f["field"], f["index"]) for f in rec["flags"] if f["flag"] == flag]


def test_flags_street_names_empty_short_and_keeps_everything(curated):
    d3 = curated["d3"]
    assert _flags(d3, "empty") == [("landmarks", 0)]
    assert set(_flags(d3, "short")) == {("landmarks", 1), ("directions", 2)}
    assert set(_flags(d3, "street_name")) == {("landmarks", 2), ("directions", 0)}
    assert d3["raw"]["directions"][1] == "trun rigth at teh crossing"
    assert d3["directions"][1] == "turn right at the crossing"
    assert [(c["field"], c["index"], c["before"], c["after"]) for c in d3["corrections"]] == [
        ("directions", 1, "trun", "turn"), ("directions", 1, "rigth", "right"), ("directions", 1, "teh", "the")]
    assert d3["corrector"] == "offline-symspell"
    assert len(curated) == 6  # flagged, never dropped


def test_non_english_is_flagged(curated):
    assert _flags(curated["d4"], "non_english") == [(None, None)]
    assert "german" in [f for f in curated["d4"]["flags"] if f["flag"] == "non_english"][0]["detail"]
    for k in ("d0", "d3", "d5"):
        assert _flags(curated[k], "non_english") == []


def test_duplicates_across_workers_only(curated):
    assert (None, None) in _flags(curated["d0"], "duplicate")
    assert (None, None) in _flags(curated["d1"], "duplicate")
    assert (None, None) in _flags(curated["d2"], "duplicate")  # d2 (w1) repeats d1 of w2
    assert _flags(curated["d5"], "duplicate") == []
    detail = [f["detail"] for f in curated["d1"]["flags"] if f["flag"] == "duplicate" and f["field"] is None][0]
    assert detail == "same description as d0, d2"


def test_cleanup_is_recorded_and_names_survive(curated):
    d5 = curated["d5"]
    assert d5["landmarks"][0] == "a cafe with red chairs"
    assert d5["raw"]["landmarks"][0] == "a cafe\u200b with red\ufffd chairs"
    assert {r["kind"] for c in d5["cleanup"] for r in c["removed"]} == {"zero-width", "replacement"}
    assert d5["landmarks"][1] == "Kiasma on your left" and d5["directions"][1] == "walk past kiasma"
    assert d5["corrections"] == []
    assert d5["instruction"]["text"].startswith("go straight for about 100 meters a cafe with red chairs")


def test_report_counts_per_flag_and_per_worker(curated):
    rep = curate.curation_report(list(curated.values()), corrector_reason="offline symspellpy (requested)")
    assert rep["descriptions"] == 6 and rep["workers"] == 5
    assert rep["flags"] == {"street_name": 1, "empty": 1, "short": 2, "non_english": 1, "duplicate": 3}
    assert rep["flagged_fields"]["street_name"] == 2
    assert rep["per_worker"]["w1"]["descriptions"] == 2
    assert rep["per_worker"]["w1"]["flags"]["duplicate"] == 2
    assert rep["per_worker"]["w3"]["corrections"] == 3
    md = curate.report_markdown(rep)
    assert "| street_name | 1 | 2 |" in md and "| w3 | 1 | 3 |" in md


# ---------------------------------------------------------------- LanguageTool against a fake server


class _FakeLanguageTool(BaseHTTPRequestHandler):
    """Implements the two LanguageTool v2 endpoints the client uses, in its JSON format."""

    calls: list[str] = []

    def log_message(self, *args):  # keep pytest output quiet
        pass

    def _json(self, obj):
        body = json.dumps(obj).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self):
        if self.path.startswith("/v2/languages"):
            self._json([{"name": "English (US)", "code": "en", "longCode": "en-US"}])
        else:
            self.send_error(404)

    def do_POST(self):
        if not self.path.startswith("/v2/check"):
            self.send_error(404)
            return
        n = int(self.headers["Content-Length"])
        form = parse_qs(self.rfile.read(n).decode())
        text = form["text"][0]
        type(self).calls.append(form["language"][0])
        matches = []
        for wrong, right, issue, rule in [("strat", "start", "misspelling", "MORFOLOGIK_RULE_EN_US"),
                                          ("Kiasma", "Miasma", "misspelling", "MORFOLOGIK_RULE_EN_US"),
                                          ("a apple", "an apple", "grammar", "EN_A_VS_AN")]:
            pos = text.find(wrong)
            if pos >= 0:
                matches.append({
                    "message": "Possible spelling mistake found.", "shortMessage": "Spelling mistake",
                    "replacements": [{"value": right}, {"value": "other"}], "offset": pos, "length": len(wrong),
                    "context": {"text": text, "offset": pos, "length": len(wrong)}, "sentence": text,
                    "rule": {"id": rule, "description": "rule", "issueType": issue,
                             "category": {"id": "TYPOS" if issue == "misspelling" else "GRAMMAR", "name": "x"}},
                })
        self._json({"software": {"name": "LanguageTool"}, "language": {"code": "en-US"}, "matches": matches})


@pytest.fixture
def languagetool_url():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _FakeLanguageTool)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/"
    server.shutdown()
    server.server_close()
    thread.join()


def test_languagetool_used_when_reachable(languagetool_url, monkeypatch):
    monkeypatch.setenv("LANGUAGETOOL_URL", languagetool_url)
    corrector, reason = make_corrector(PROTECTED)
    try:
        assert corrector.name == "languagetool" and languagetool_url in reason
        text, edits = corrector.correct("strat at Kiasma near a apple tree")
    finally:
        corrector.close()
    # The misspelling is fixed; the protected name and the grammar rule are left alone.
    assert text == "start at Kiasma near a apple tree"
    assert edits == [{"start": 0, "end": 5, "before": "strat", "after": "start", "rule": "MORFOLOGIK_RULE_EN_US",
                      "source": "languagetool"}]
    assert _FakeLanguageTool.calls[-1] == "en-US"


def test_unreachable_languagetool_falls_back_to_offline(monkeypatch, caplog):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("LANGUAGETOOL_URL", f"http://127.0.0.1:{port}/")
    corrector, reason = make_corrector(PROTECTED)
    assert corrector.name == "offline-symspell" and "unreachable" in reason
    assert "using the offline corrector" in caplog.text


def test_offline_mode_is_offline_even_with_a_url(languagetool_url, monkeypatch):
    monkeypatch.setenv("LANGUAGETOOL_URL", languagetool_url)
    corrector, reason = make_corrector(PROTECTED, mode="offline")
    assert corrector.name == "offline-symspell" and reason == "offline symspellpy (requested)"


# ---------------------------------------------------------------- the stage


@pytest.fixture
def region(tmp_path, monkeypatch):
    monkeypatch.setattr(config, "DATA_DIR", tmp_path)
    monkeypatch.setattr(config, "REGIONS_DIR", tmp_path / "regions")
    monkeypatch.delenv("LANGUAGETOOL_URL", raising=False)
    write_region_config(tmp_path / "regions", "synth", "[curate]\ncorrector = \"offline\"\n")
    synthesize_region(tmp_path / "synth", n_routes=6, grid=(12, 12), route_nodes=(12, 16), write_images=False)
    return tmp_path / "synth"


def test_stage_writes_curated_descriptions_and_reports(region, capsys, caplog):
    from pipeline.__main__ import main

    caplog.set_level("INFO")
    p = region / "crowd" / "descriptions.jsonl"
    recs = _io.read_jsonl(p)
    recs[1]["directions"] = recs[1]["directions"][:3]  # an unanswered box is kept and flagged
    _io.write_jsonl(p, recs)
    assert main(["-q", "curate", "--region", "synth"]) == 0
    recs = _io.read_jsonl(region / "curated" / "descriptions.jsonl")
    assert len(recs) == 6 and all(r["corrector"] == "offline-symspell" for r in recs)
    assert all(r["instruction"]["text"] and len(r["instruction"]["segments"]) == 4 for r in recs)
    assert recs[1]["directions"][3] == ""
    assert {"flag": "empty", "field": "directions", "index": 3, "detail": None} in recs[1]["flags"]
    rep = json.loads((region / "curated" / "report.json").read_text())
    assert rep["descriptions"] == 6 and set(rep["flags"]) == set(curate.FLAGS)
    assert (region / "curated" / "report.md").read_text().startswith("# Curation report")
    assert "Curated 6 descriptions" in caplog.text


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("missing", "descriptions.jsonl' does not exist"),
        ("bad", "record 1 ('d-0-0-0') landmarks must be a list of at most 4 strings, got ['a', 'b', 'c', 'd', 'e']"),
    ],
)
def test_stage_rejects_bad_input_with_one_line(region, capsys, change, message):
    from pipeline.__main__ import main

    p = region / "crowd" / "descriptions.jsonl"
    recs = _io.read_jsonl(p)
    if change == "missing":
        p.unlink()
    else:
        recs[0]["landmarks"] = ["a", "b", "c", "d", "e"]
        _io.write_jsonl(p, recs)
    assert main(["-q", "curate", "--region", "synth"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_text = st.text(alphabet=st.sampled_from(list("ab .,'-")), max_size=12).map(lambda s: " ".join(s.split()))


@settings(max_examples=200, deadline=None)
@given(st.lists(_text, min_size=4, max_size=4), st.lists(_text, min_size=4, max_size=4))
def test_assembled_spans_and_tokens_always_point_at_their_segment(lms, drs):
    ins = curate.assemble_instruction(lms, drs)
    order = [s for pair in zip(drs, lms) for s in pair]
    assert ins["text"] == " ".join(s for s in order if s)
    for sp, seg in zip(ins["spans"], order):
        assert ins["text"][sp["start"]:sp["end"]] == seg
    for tok, (a, b), cls in zip(ins["tokens"], ins["token_spans"], ins["token_classes"]):
        sp = next(s for s in ins["spans"] if s["start"] <= a and b <= s["end"] and s["end"] > s["start"])
        assert ins["text"][a:b] == tok and cls == (0 if sp["kind"] == "landmark" else 1)


def test_duplicate_detail_lists_a_few_ids_and_counts_the_rest(offline):
    recs = [_desc(i, f"w{i}", GOOD_L, GOOD_D) for i in range(9)]
    out = curate.curate_descriptions(recs, streets=[], protected=PROTECTED, corrector=offline, progress=False)
    detail = [f["detail"] for f in out[0]["flags"] if f["flag"] == "duplicate" and f["field"] is None][0]
    assert detail == "same description as d1, d2, d3, d4, d5 and 3 more"
