"""The qualification: gold ranking pairs, then one route description checked against the reference rules.

A worker takes tasks only once qualified, when the region has qualification
items at all (``qual_rank`` gold pairs, a ``qual_route``). An attempt
(``QualificationAttempt``) goes ``ranking`` -> ``route`` -> ``passed`` or
``failed``; each step is a conditional UPDATE on the status, so a replayed post
changes nothing. After a failure the worker may try again after
``QUAL_RETRY_DELAY_S``, at most ``QUAL_MAX_ATTEMPTS`` times. The views are under
the ticket blueprint (``tickets.bp``): ``/w/<ticket>/qualify/...``.
"""

from __future__ import annotations

import datetime as dt
import random

import sqlalchemy as sa
from flask import abort, current_app, g, redirect, render_template, request, url_for

from . import db, forms, quality, security, tickets
from .forms import FormState
from .importer import new_id
from .models import Item, QualificationAttempt, Worker, utcnow


# -- where a worker stands -------------------------------------------------------------
def qual_items(s) -> tuple[list[Item], Item | None]:
    """The gold pairs and the route of the qualification (none of either when the region has none)."""
    gold = list(s.scalars(sa.select(Item).where(Item.kind == "qual_rank").order_by(Item.id)))
    route = s.scalar(sa.select(Item).where(Item.kind == "qual_route").order_by(Item.id).limit(1))
    return gold, route


def needs_qualification(s) -> bool:
    """Does this region ask workers to qualify first (has it any qualification items)?"""
    gold, route = qual_items(s)
    return bool(gold or route)


def retry_at(s, worker) -> tuple[dt.datetime | None, int, QualificationAttempt | None]:
    """Return when the worker may try the qualification again, failures so far, and the last attempt."""
    attempts = list(s.scalars(sa.select(QualificationAttempt).where(QualificationAttempt.worker_id == worker.id)
                              .order_by(QualificationAttempt.started_at.desc())))
    failed = [a for a in attempts if a.status == "failed"]
    last = attempts[0] if attempts else None
    if not failed:
        return None, 0, last
    at = failed[0].finished_at + dt.timedelta(seconds=int(current_app.config["QUAL_RETRY_DELAY_S"]))
    return at, len(failed), last


def fmt_wait(until: dt.datetime, now: dt.datetime) -> str:
    """``until`` as the worker reads it: ``14:05 UTC (in 12 minutes)``."""
    mins = max(1, int((until - now).total_seconds() // 60 + 1))
    return f"{until:%H:%M} UTC (in {mins:,} minute{'s' if mins != 1 else ''})"


def home_status(s, worker, now: dt.datetime) -> dict:
    """The home page's qualification part: is it needed, the failures so far, and when a retry opens."""
    retry, failures, last = retry_at(s, worker)
    return {"needs_qual": needs_qualification(s) and worker.qualified_at is None, "retry": retry,
            "failures": failures, "last_attempt": last,
            "retry_text": fmt_wait(retry, now) if retry and retry > now else None,
            "max_attempts": int(current_app.config["QUAL_MAX_ATTEMPTS"])}


# -- the attempt -------------------------------------------------------------------------
@tickets.bp.post("/qualify")
def qualify_start():
    tickets.not_blocked()
    s = db.session()
    w = g.worker
    tickets.check_token(request.form.get("csrf_token"), "qual-start", w.id)
    if w.qualified_at is not None:
        return redirect(url_for("worker.home"), 303)
    now = utcnow()
    retry, failures, last = retry_at(s, w)
    if failures >= int(current_app.config["QUAL_MAX_ATTEMPTS"]):
        abort(403, description=f"You have used all {failures:,} qualification attempts, so this task is closed "
                               "to you. Thank you for trying.")
    if retry is not None and retry > now:
        abort(403, description=f"You can try the qualification again at {fmt_wait(retry, now)}.")
    if last is not None and last.status in ("ranking", "route"):
        return redirect(url_for("worker.qualify", qid=last.id), 303)
    gold, route = qual_items(s)
    rng = random.Random(f"{w.id}:{failures}")
    k = min(len(gold), int(current_app.config["QUAL_GOLD_PAIRS"]))
    pairs = [i.id for i in rng.sample(gold, k)] if k else []
    att = QualificationAttempt(id=new_id("q"), worker_id=w.id, started_at=now,
                               status="ranking" if pairs else "route",
                               rank_answers={"pairs": pairs, "answers": {}},
                               route_answers={"item_id": route.id if route else None})
    db.begin_write(s)
    s.add(att)
    s.commit()
    return redirect(url_for("worker.qualify", qid=att.id), 303)


def _own_attempt(qid: str) -> QualificationAttempt:
    att = db.session().get(QualificationAttempt, qid) if isinstance(qid, str) and len(qid) <= 32 else None
    if att is None or att.worker_id != g.worker.id:
        abort(404, description="There is no such qualification attempt for you.")
    return att


#: The page of each stage of an attempt: the ranking pairs, the route description, the result.
_STAGE_PAGE = {"ranking": "worker.qualify", "route": "worker.qualify_route",
               "passed": "worker.qualify_result", "failed": "worker.qualify_result"}


def _attempt_at(qid: str, stage: str):
    """The worker's attempt ``qid``, and a redirect to its stage's page when that stage is not ``stage`` (else None)."""
    tickets.not_blocked()
    att = _own_attempt(qid)
    if att.status != stage:
        return att, redirect(url_for(_STAGE_PAGE[att.status], qid=att.id), 303)
    return att, None


@tickets.bp.route("/qualify/<qid>", methods=["GET", "POST"])
def qualify(qid: str):
    att, elsewhere = _attempt_at(qid, "ranking")
    if elsewhere:
        return elsewhere
    s = db.session()
    items = [s.get(Item, i) for i in att.rank_answers["pairs"]]
    csrf = security.csrf_token("qual", att.id, g.worker.id)
    if request.method == "GET":
        return render_template("worker/qual_rank.html", att=att, items=items, csrf=csrf, choices={}, errors={})
    tickets.check_token(request.form.get("csrf_token"), "qual", att.id)
    choices, errors = {}, {}
    for n, item in enumerate(items, 1):
        c = request.form.get(f"choice_{item.id}")
        if c not in forms.CHOICES:
            errors[item.id] = f"Please choose an answer for pair {n}."
        else:
            choices[item.id] = c
    if errors:
        return render_template("worker/qual_rank.html", att=att, items=items, csrf=csrf, choices=choices,
                               errors=errors), 422
    correct = 0
    answers = {}
    for item in items:
        won = forms.winner(choices[item.id], forms.served_left(item))
        answers[str(item.id)] = won
        correct += int(won == item.gold)
    db.begin_write(s)
    s.execute(sa.update(QualificationAttempt).where(QualificationAttempt.id == att.id,
                                                    QualificationAttempt.status == "ranking")
              .values(status="route", gold_correct=correct, gold_total=len(items),
                      rank_answers={"pairs": att.rank_answers["pairs"], "answers": answers})
              .execution_options(synchronize_session=False))
    s.commit()
    return redirect(url_for("worker.qualify_route", qid=att.id), 303)


@tickets.bp.route("/qualify/<qid>/route", methods=["GET", "POST"])
def qualify_route(qid: str):
    att, elsewhere = _attempt_at(qid, "route")
    if elsewhere:
        return elsewhere
    s = db.session()
    item_id = (att.route_answers or {}).get("item_id")
    item = s.get(Item, item_id) if item_id else None
    csrf = security.csrf_token("qual", att.id, g.worker.id)
    action = url_for("worker.qualify_route", qid=att.id)
    if item is None:
        return finish_qualification(att, None, [])
    if request.method == "GET":
        return forms.render_describe(item, "qual", FormState(action=action, csrf=csrf), draft_key=f"t2n-draft-{att.id}")
    tickets.check_token(request.form.get("csrf_token"), "qual", att.id)
    values, errors, answer = forms.read_describe(item)
    if errors:
        return forms.render_describe(item, "qual", FormState(action=action, csrf=csrf, values=values, errors=errors),
                               status=422, draft_key=f"t2n-draft-{att.id}")
    answer["keystrokes"], answer["paste_events"] = forms.typing_counts()
    return finish_qualification(att, item, answer)


def qualification_reasons(answer: dict, patterns, *, min_words: int) -> list[str]:
    """Check a qualification route description against the reference rules; return what failed.

    The texts are checked as ``quality.clean`` leaves them (NFC, as stored), and
    street names are looked for in any Unicode form (``quality.street_names_in``).
    """
    reasons = []
    answer = {"landmarks": [quality.clean(t) for t in answer.get("landmarks") or []],
              "directions": [quality.clean(t) for t in answer.get("directions") or []]}
    for k, text in enumerate(answer.get("landmarks") or [], 1):
        if len(quality.words(text)) < min_words:
            reasons.append(f"Landmark {k} is too short: please use at least {min_words} words.")
    for k, text in enumerate(answer.get("directions") or [], 1):
        if len(quality.words(text)) < min_words:
            reasons.append(f"The directions for part {k} are too short: please use at least {min_words} words.")
        if not quality.mentions_direction(text):
            reasons.append(f"The directions for part {k} do not say which way to go (for example left, right, "
                           "straight on or turn).")
    for label, texts in (("Landmark", answer.get("landmarks") or []), ("Directions", answer.get("directions") or [])):
        for k, text in enumerate(texts, 1):
            names = quality.street_names_in(text, patterns)
            if names:
                reasons.append(f"{label} {k} uses a street name ({', '.join(names)}); please describe what you can "
                               "see instead.")
    texts = [quality.normalise(t) for t in (answer.get("landmarks") or []) + (answer.get("directions") or [])]
    if len(set(texts)) < len(texts):
        reasons.append("Some boxes hold the same text; each box needs its own description.")
    return reasons


def finish_qualification(att: QualificationAttempt, item: Item | None, answer):
    """Judge the attempt (gold pairs and the route description), store the verdict once, and show it."""
    s = db.session()
    cfg = current_app.config
    reasons = []
    if item is not None:
        patterns = forms.street_patterns(item.region)
        reasons += qualification_reasons(answer, patterns, min_words=int(cfg["QUAL_MIN_WORDS"]))
    if att.gold_total:
        need = int(-(-float(cfg["QUAL_GOLD_MIN_CORRECT"]) * att.gold_total // 1))
        if (att.gold_correct or 0) < need:
            reasons.insert(0, f"In the comparison part, {att.gold_correct:,} of {att.gold_total:,} answers matched "
                              f"the reference answers; {need:,} are needed.")
    passed = not reasons
    now = utcnow()
    db.begin_write(s)
    res = s.execute(sa.update(QualificationAttempt).where(QualificationAttempt.id == att.id,
                                                          QualificationAttempt.status == "route")
                    .values(status="passed" if passed else "failed", finished_at=now, reasons=reasons,
                            route_answers={"item_id": item.id if item else None, "answer": answer or None})
                    .execution_options(synchronize_session=False))
    if res.rowcount == 1 and passed:
        s.execute(sa.update(Worker).where(Worker.id == g.worker.id, Worker.qualified_at.is_(None))
                  .values(qualified_at=now).execution_options(synchronize_session=False))
    s.commit()
    return redirect(url_for("worker.qualify_result", qid=att.id, draft=att.id), 303)


@tickets.bp.get("/qualify/<qid>/result")
def qualify_result(qid: str):
    s = db.session()
    att = _own_attempt(qid)
    retry, failures, _ = retry_at(s, g.worker)
    now = utcnow()
    return render_template("worker/qual_result.html", att=att,
                           retry_text=fmt_wait(retry, now) if retry and retry > now else None,
                           attempts_left=max(0, int(current_app.config["QUAL_MAX_ATTEMPTS"]) - failures),
                           clear_draft=request.args.get("draft"))
