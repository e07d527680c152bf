"""The worker's side: arrival, qualification, ranking and route-description tasks.

Every worker URL is ``/w/<ticket>/...``; the ticket is signed by the app after
the crowd platform vouched for the worker (``security.py``). A worker sees and
posts only assignments leased to them; anything else is a 404.
"""

from __future__ import annotations

import datetime as dt
import random
from types import SimpleNamespace
from typing import Any

import sqlalchemy as sa
from flask import (Blueprint, abort, current_app, g, redirect, render_template, request, url_for)
from sqlalchemy.exc import IntegrityError

from . import allocation, db, invites, quality, security
from .models import Assignment, Item, QualificationAttempt, Region, Submission, Worker, utcnow
from .platforms import Arrival, PlatformError

bp = Blueprint("worker", __name__)

KIND_LABELS = {"rank": "ranking", "describe": "route description"}
_PREVIEW_ID = "ASSIGNMENT_ID_NOT_AVAILABLE"


# -- helpers ------------------------------------------------------------------------
def _platforms() -> dict:
    return current_app.extensions["t2n_platforms"]


def _lease_s(kind: str) -> int:
    cfg = current_app.config
    return int(cfg["LEASE_RANK_S"] if kind in ("rank", "qual_rank") else cfg["LEASE_DESCRIBE_S"])


def _int(value: Any, default: int | None = None, *, lo: int = 0, hi: int = 10**9) -> int | None:
    try:
        v = int(str(value))
    except (TypeError, ValueError):
        return default
    return max(lo, min(hi, v))


def _street_patterns(region: str):
    cache = current_app.extensions.setdefault("t2n_street_patterns", {})
    if region not in cache:
        reg = db.session().get(Region, region)
        cache[region] = quality.street_name_patterns(reg.street_names if reg else [])
    return cache[region]


def _arrival() -> Arrival:
    t = g.ticket_data
    return Arrival(platform=t["p"], worker_id=g.worker.external_id, preview=False,
                   external_assignment_id=t.get("ea"), external_task_id=t.get("et"), submit_to=t.get("st"))


def _qual_items(s) -> tuple[list[Item], Item | None]:
    gold = list(s.scalars(sa.select(Item).where(Item.kind == "qual_rank").order_by(Item.id)))
    route = s.scalar(sa.select(Item).where(Item.kind == "qual_route").order_by(Item.id).limit(1))
    return gold, route


def _needs_qualification(s) -> bool:
    gold, route = _qual_items(s)
    return bool(gold or route)


def _retry_at(s, worker: Worker) -> tuple[dt.datetime | None, int, QualificationAttempt | None]:
    """Return when the worker may try the qualification again, failures so far, and the last attempt."""
    attempts = list(s.scalars(sa.select(QualificationAttempt).where(QualificationAttempt.worker_id == worker.id)
                              .order_by(QualificationAttempt.started_at.desc())))
    failed = [a for a in attempts if a.status == "failed"]
    last = attempts[0] if attempts else None
    if not failed:
        return None, 0, last
    at = failed[0].finished_at + dt.timedelta(seconds=int(current_app.config["QUAL_RETRY_DELAY_S"]))
    return at, len(failed), last


def _fmt_wait(until: dt.datetime, now: dt.datetime) -> str:
    mins = max(1, int((until - now).total_seconds() // 60 + 1))
    return f"{until:%H:%M} UTC (in {mins:,} minute{'s' if mins != 1 else ''})"


# -- ticket in the URL --------------------------------------------------------------
@bp.url_value_preprocessor
def _pull_ticket(endpoint, values):
    if values and "ticket" in values:
        g.ticket = values.pop("ticket")


@bp.url_defaults
def _push_ticket(endpoint, values):
    if "ticket" in values or not getattr(g, "ticket", None):
        return
    if current_app.url_map.is_endpoint_expecting(endpoint, "ticket"):
        values["ticket"] = g.ticket


class WorkerRow(SimpleNamespace):
    """A worker as read for one request (plain values; changes go through UPDATE statements)."""


_WORKER_BY_ID = sa.select(Worker.__table__).where(Worker.__table__.c.id == sa.bindparam("wid"))


@bp.before_request
def _load_worker():
    if not getattr(g, "ticket", None):
        return None
    data = security.read_ticket(g.ticket)
    if data is None:
        abort(403, description="This link has expired or is not valid. Please open the task again from your "
                               "invitation or from the crowd platform.")
    if data.get("i") and invites.is_revoked(data["i"]):
        abort(403, description="This invitation was withdrawn. Please ask the organisers for a new link.")
    task_page = request.endpoint == "worker.task"
    aid = (request.view_args or {}).get("aid") if task_page else None
    if not (isinstance(aid, str) and len(aid) <= 32):
        aid = None
    if aid is not None and request.method == "POST" and data.get("p") != "mturk":
        stored = _rank_answer_at_once(data, aid)
        if stored is not None:
            return stored  # the view is skipped: the answer is in and the next pair leased
    if aid is not None:
        # The task page and its post: the worker and the task in one round trip, in
        # autocommit (a write still gets a transaction of its own from ``db.begin_write``).
        with db.autocommit(db.engine()) as conn:
            row = _WORKER_AND_TASK_DIRECT.first(conn, {"wid": data["w"], "aid": aid})
        if row is not None:
            g.t2n_task = (aid, _task_from_row(row))
            row = {c.name: row[c.name] for c in Worker.__table__.c}
    else:
        row = db.session().connection().execute(_WORKER_BY_ID, {"wid": data["w"]}).mappings().first()
    worker = WorkerRow(**row) if row is not None else None
    if worker is None:
        abort(403, description="This link is not valid. Please open the task again from your invitation.")
    g.ticket_data = data
    g.worker = worker
    return None


_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)
_US = dt.timedelta(microseconds=1)


def _rank_token(a) -> str:
    """The ranking page's CSRF token; it also carries, signed, what storing the answer needs of the task.

    That is which image was served on the left (``l``) and when the task was first
    served (``s``, microseconds since the epoch), so ``_rank_answer_at_once`` can
    store the answer without reading the task first.
    """
    started = a.served_at or a.leased_at
    carried = {"l": _served_left(a), "s": (started - _EPOCH) // _US} if started is not None else {}
    return security.csrf_token("task", a.id, g.worker.id, **carried)


def _rank_answer_at_once(ticket: dict, aid: str):
    """Store a ranking answer and lease the next pair with no read first; None to take the full path.

    The ranking loop's post, on PostgreSQL one round trip: the page's signed token
    (``_rank_token``) carries what the answer needs of the task, and the statement
    itself checks what the read would have: that this is the worker's live lease of
    a ranking task, and that the worker is not blocked. Anything else (a bad
    choice, a token without those values, a lease that is gone, a replay) returns
    None with nothing written, and the full path reads, checks and explains.
    """
    choice = request.form.get("choice")
    if choice not in ("left", "right", "tie"):
        return None
    try:
        tok = security.check_csrf(request.form.get("csrf_token"), "task", aid, ticket["w"])
    except security.CSRFError:
        return None
    left, started_us = tok.get("l"), tok.get("s")
    if left not in ("a", "b") or not isinstance(started_us, int):
        return None
    cfg = current_app.config
    now = utcnow()
    started = _EPOCH + started_us * _US
    time_s = max(0.0, (now - started).total_seconds())
    answer = _rank_answer(choice, left)
    signals = quality.signals_for("rank", time_s=time_s, keystrokes=None, paste_events=None, answer=answer,
                                  patterns=(), fast_s=float(cfg["FAST_RANK_S"]))
    lease = TaskRow(id=aid, kind="rank", served_at=started, leased_at=started)
    res, next_id = allocation.submit_and_claim(
        db.session(), lease, WorkerRow(id=ticket["w"]), answer=answer, time_s=time_s, keystrokes=None,
        paste_events=None, signals=signals, sampling=allocation.Sampling.from_config(cfg), now=now,
        lease_s=_lease_s("rank"), external_assignment_id=ticket.get("ea"), external_task_id=ticket.get("et"))
    return _to_next_pair(next_id) if res.status == "stored" else None


def _to_next_pair(next_id: str | None):
    if next_id is not None:
        return redirect(url_for("worker.task", aid=next_id), 303)
    return redirect(url_for("worker.next_task", kind="rank"), 303)  # says that nothing is left


def _not_blocked():
    if g.worker.blocked:
        abort(403, description="Your account can no longer take tasks here. If you think this is a mistake, "
                               "please contact the requester.")


# -- arrival ------------------------------------------------------------------------
def _detect_platform(args) -> str | None:
    if "token" in args:
        return "selfhosted"
    if "PROLIFIC_PID" in args or "STUDY_ID" in args:
        return "prolific"
    if "assignmentId" in args or "hitId" in args:
        return "mturk"
    return None


@bp.get("/")
def index():
    name = _detect_platform(request.args)
    if name is None:
        return render_template("worker/landing.html")
    return _arrive(name)


@bp.get("/start/<name>")
def start(name: str):
    return _arrive(name)


def _arrive(name: str):
    platform = _platforms().get(name)
    if platform is None:
        abort(403, description="This site does not take workers from that platform. "
                               "Please open the task from the link you were given.")
    try:
        arrival = platform.arrival(request.args)
        if not arrival.preview:
            platform.check_arrival(arrival)  # Prolific: is this session really this participant's?
    except PlatformError as e:
        abort(403, description=str(e))
    kind = request.args.get("kind") if request.args.get("kind") in ("rank", "describe", "follow") else None
    if arrival.preview:
        return _preview(kind)
    if invites.is_revoked(arrival.invite_id):
        abort(403, description="This invitation was withdrawn. Please ask the organisers for a new link.")
    s = db.session()
    key = f"{arrival.platform}:{arrival.worker_id}"
    if arrival.external_assignment_id is not None and _taken_by_another(s, arrival, key):
        abort(403, description="This task session belongs to another worker. Please open the task again from "
                               "the crowd platform.")
    worker = s.get(Worker, key)
    prefix = current_app.config["SIMULATED_WORKER_PREFIX"]
    if worker is None:
        db.begin_write(s)
        source = "simulated" if (arrival.platform == "selfhosted" and prefix and arrival.worker_id.startswith(prefix)) else "human"
        s.add(Worker(id=key, platform=arrival.platform, external_id=arrival.worker_id, source=source,
                     last_seen_at=utcnow()))
        try:
            s.commit()
        except IntegrityError:
            s.rollback()  # a parallel first arrival made it
    fields = {"w": key, "p": arrival.platform, "ea": arrival.external_assignment_id,
              "et": arrival.external_task_id, "st": arrival.submit_to}
    if arrival.invite_id:
        fields["i"] = arrival.invite_id
    ticket = security.make_ticket(fields)
    if arrival.platform == "mturk" and kind:
        return redirect(url_for("worker.next_task", ticket=ticket, kind=kind), 303)
    return redirect(url_for("worker.home", ticket=ticket), 303)


def _taken_by_another(s, arrival: Arrival, key: str) -> bool:
    """Has another worker of this platform taken tasks under this platform session (MTurk assignment, Prolific session)?

    A platform session is one worker's: an arrival naming someone else with it is forged.
    """
    other = s.scalar(sa.select(Assignment.worker_id).where(
        Assignment.external_assignment_id == arrival.external_assignment_id, Assignment.worker_id != key,
        Assignment.worker_id.like(f"{arrival.platform}:%")).limit(1))
    s.rollback()
    return other is not None


def bound_to_this_arrival(a) -> bool:
    """Was this lease taken under the platform session this ticket came from?

    A lease taken during one Prolific session (or MTurk assignment) is reachable
    only from that session: an arrival that names the same worker with another
    session (a forged ``PROLIFIC_PID`` or ``workerId``) never reaches it.
    """
    return (getattr(a, "external_assignment_id", None) or None) == (g.ticket_data.get("ea") or None)


def _preview(kind: str | None):
    """MTurk preview: show a sample task; nothing is written, nothing can be submitted."""
    if kind == "follow":
        from .follow import preview_page

        return preview_page()
    s = db.session()
    kinds = [kind] if kind else ["describe", "rank"]
    for k in kinds:
        item = s.scalar(sa.select(Item).where(Item.kind == k).order_by(Item.id).limit(1))
        if item is not None:
            if k == "rank":
                return render_template("worker/rank.html", item=item, p=item.payload, mode="preview",
                                       form_action=None, csrf=None, error=None)
            return _render_describe(item, mode="preview", form_action=None, csrf=None)
    return render_template("worker/message.html", title="Preview",
                           message="There are no tasks to preview yet. Please check back later."), 200


@bp.get("/thanks")
def thanks():
    return render_template("worker/thanks.html")


# -- home ---------------------------------------------------------------------------
@bp.get("/w/<ticket>/")
def home():
    s = db.session()
    w = g.worker
    now = utcnow()
    ctx: dict[str, Any] = {"worker": w, "done": request.args.get("done"), "clear_draft": request.args.get("draft")}
    if w.blocked:
        return render_template("worker/home.html", blocked=True, **ctx)
    needs_qual = _needs_qualification(s) and w.qualified_at is None
    retry, failures, last = _retry_at(s, w)
    ctx.update(needs_qual=needs_qual, retry=retry, failures=failures, last_attempt=last,
               retry_text=_fmt_wait(retry, now) if retry and retry > now else None,
               max_attempts=int(current_app.config["QUAL_MAX_ATTEMPTS"]))
    if not needs_qual:
        cfg = current_app.config
        age = float(cfg["AVAILABLE_COUNT_MAX_AGE_S"])
        ctx["offers"] = [
            {"kind": "rank", "title": "Compare landmark pairs",
             "n": allocation.items_remaining(s, w.id, "rank", now, max_age_s=age),
             "pay": cfg["REWARD_RANK_CENTS"], "time": "about 5 seconds each",
             "held": allocation.active_lease(s, w.id, "rank", external_assignment_id=g.ticket_data.get("ea"))},
            {"kind": "describe", "title": "Describe a route",
             "n": allocation.items_remaining(s, w.id, "describe", now, max_age_s=age),
             "pay": cfg["REWARD_DESCRIBE_CENTS"], "time": "about 3 minutes each",
             "held": allocation.active_lease(s, w.id, "describe",
                                             external_assignment_id=g.ticket_data.get("ea"))},
        ]
        from .follow import home_offer

        ctx["follow_offer"] = home_offer(s, w, now)
        ctx["n_done"] = s.scalar(sa.select(sa.func.count()).select_from(Submission).where(Submission.worker_id == w.id))
        ctx["finish_csrf"] = security.csrf_token("finish", w.id, w.id)
        ctx["return_csrf"] = {o["held"].id: security.csrf_token("task", o["held"].id, w.id)
                              for o in ctx["offers"] if o["held"] is not None}
    else:
        ctx["start_csrf"] = security.csrf_token("qual-start", w.id, w.id)
    s.rollback()
    return render_template("worker/home.html", blocked=False, **ctx)


@bp.post("/w/<ticket>/finish")
def finish():
    _not_blocked()  # a finish token fetched before the block must not still hand in
    s = db.session()
    w = g.worker
    _check(request.form.get("csrf_token"), "finish", w.id)
    last = s.scalar(sa.select(Submission).where(Submission.worker_id == w.id).order_by(Submission.id.desc()).limit(1))
    if last is None:
        return render_template("worker/message.html", title="Nothing to hand in yet",
                               message="Please complete at least one task before finishing."), 409
    return _handoff(last.assignment_id)


def _handoff(local_assignment_id: str):
    _not_blocked()
    platform = _platforms().get(g.ticket_data["p"])
    if platform is None:
        abort(403, description="This site no longer takes workers from that platform. Please contact the requester.")
    try:
        out = platform.completion(_arrival(), local_assignment_id=local_assignment_id, answer={"stored": "1"})
    except PlatformError as e:
        abort(409, description=str(e))
    if out["kind"] == "redirect":
        return redirect(out["url"], 303)
    return render_template("worker/handoff.html", url=out["url"], fields=out["fields"])


def _check(token: str | None, purpose: str, bound: str):
    try:
        security.check_csrf(token, purpose, bound, g.worker.id)
    except security.CSRFError:
        abort(400, description="This form has expired or belongs to another task. Please reload the page; "
                               "what you typed is kept in this browser.")


# -- real tasks ---------------------------------------------------------------------
@bp.get("/w/<ticket>/next/<kind>")
def next_task(kind: str):
    if kind == "follow":
        return redirect(url_for("follow.next_follow"), 303)
    if kind not in ("rank", "describe"):
        abort(404)
    _not_blocked()
    s = db.session()
    w = g.worker
    if w.qualified_at is None and _needs_qualification(s):
        return redirect(url_for("worker.home"), 303)
    t = g.ticket_data
    a = allocation.claim(s, w.id, kind, lease_s=_lease_s(kind), external_assignment_id=t.get("ea"),
                         external_task_id=t.get("et"))
    if a is None:
        return render_template("worker/message.html", title="No tasks left",
                               message=f"There are no more {KIND_LABELS[kind]} tasks for you right now. Thank you!",
                               home=True), 200
    return redirect(url_for("worker.task", aid=a.id), 303)


def _own_assignment(aid: str) -> Assignment:
    s = db.session()
    a = s.get(Assignment, aid) if isinstance(aid, str) and len(aid) <= 32 else None
    if a is None or a.worker_id != g.worker.id or a.kind not in ("rank", "describe") or not bound_to_this_arrival(a):
        abort(404, description="There is no such task for you. It may have been given to another worker.")
    return a


class TaskRow(SimpleNamespace):
    """An assignment with its item, as read for one task request (plain values)."""


_A, _I = Assignment.__table__, Item.__table__
_TASK_COLUMNS = [c.label(f"t_{c.name}") for c in (_A.c.id, _A.c.item_id, _A.c.kind, _A.c.status, _A.c.worker_id,
                                                   _A.c.leased_at, _A.c.served_at, _A.c.external_assignment_id)]
_TASK_COLUMNS += [c.label(f"t_item_{c.name}") for c in (_I.c.region, _I.c.kind, _I.c.key, _I.c.payload, _I.c.gold)]
_TASK_BY_ID = sa.select(*_TASK_COLUMNS).join_from(_A, _I, _I.c.id == _A.c.item_id).where(_A.c.id == sa.bindparam("aid"))
_WORKER_AND_TASK = (sa.select(Worker.__table__, *_TASK_COLUMNS)
                    .select_from(Worker.__table__.outerjoin(_A.join(_I, _I.c.id == _A.c.item_id),
                                                            _A.c.id == sa.bindparam("aid")))
                    .where(Worker.__table__.c.id == sa.bindparam("wid")))
_WORKER_AND_TASK_DIRECT = db.Direct(_WORKER_AND_TASK)


def _task_from_row(r) -> TaskRow | None:
    if r["t_id"] is None:
        return None
    item = SimpleNamespace(id=r["t_item_id"], region=r["t_item_region"], kind=r["t_item_kind"], key=r["t_item_key"],
                           payload=r["t_item_payload"], gold=r["t_item_gold"])
    return TaskRow(id=r["t_id"], item_id=r["t_item_id"], kind=r["t_kind"], status=r["t_status"],
                   worker_id=r["t_worker_id"], leased_at=r["t_leased_at"], served_at=r["t_served_at"], item=item,
                   external_assignment_id=r["t_external_assignment_id"])


def _task_row(aid: str) -> TaskRow | None:
    """Read an assignment and its item in one statement (the task page and its post need both)."""
    if not isinstance(aid, str) or len(aid) > 32:
        return None
    pre = g.pop("t2n_task", None)  # read with the worker, in _load_worker
    if pre is not None and pre[0] == aid:
        return pre[1]
    r = db.session().connection().execute(_TASK_BY_ID, {"aid": aid}).mappings().first()
    return _task_from_row(r) if r is not None else None


@bp.route("/w/<ticket>/task/<aid>", methods=["GET", "POST"])
def task(aid: str):
    _not_blocked()
    s = db.session()
    a = _task_row(aid)
    if request.method == "POST":
        lost = _lost_post(aid, a)
        if lost is not None:
            return lost
    if a is None or a.worker_id != g.worker.id or a.kind not in ("rank", "describe") or not bound_to_this_arrival(a):
        abort(404, description="There is no such task for you. It may have been given to another worker.")
    if a.status == "submitted":
        return redirect(url_for("worker.home", done=a.kind, draft=a.id), 303)
    if request.method == "GET":
        allocation.mark_served(s, a)
        return _render_task(a)
    _check(request.form.get("csrf_token"), "task", a.id)
    if a.kind == "rank":
        return _submit_rank(a)
    return _submit_describe(a)


def _lost_post(aid: str, a=None):
    """A post for a task that ran out and went to someone else: show the worker their text (409).

    Only a worker holding a valid CSRF token for this very assignment gets here;
    anyone else gets the plain 404 of ``_own_assignment``. ``a`` is the assignment
    when the caller has read it already.
    """
    if a is None:
        a = db.session().get(Assignment, aid) if isinstance(aid, str) and len(aid) <= 32 else None
    if a is None or a.worker_id == g.worker.id:
        return None
    try:
        security.check_csrf(request.form.get("csrf_token"), "task", aid, g.worker.id)
    except security.CSRFError:
        return None
    msg = ("Your time for this task ran out and it was given to another worker, so this answer could not be "
           "saved. Your text is still below; copy it if you want to keep it.")
    if a.kind == "rank":
        return render_template("worker/message.html", title="Time ran out", message=msg, home=True), 409
    values, _, _ = _read_describe(a.item)
    return _render_describe(a.item, mode="lost", form_action=None, csrf=None, values=values, error=msg, status=409)


def _render_task(a: Assignment, *, values=None, errors=None, error=None, status=200):
    action = url_for("worker.task", aid=a.id)
    if a.kind == "rank":
        csrf = _rank_token(a)
        return render_template("worker/rank.html", item=a.item, p=a.item.payload, mode="task", form_action=action,
                               csrf=csrf, error=error, assignment=a), status
    return _render_describe(a.item, mode="task", form_action=action, csrf=security.csrf_token("task", a.id, g.worker.id),
                            values=values, errors=errors, error=error, assignment=a, status=status)


def _render_describe(item: Item, *, mode: str, form_action, csrf, values=None, errors=None, error=None,
                     assignment=None, status=200, draft_key=None):
    p = item.payload
    n = len(p["sub_routes"])
    values = values or {}
    cfg = current_app.config
    route = {"route_id": p.get("route_id"), "steps": p["steps"], "sub_routes": p["sub_routes"], "landmarks": p["landmarks"],
             "basemap": p.get("basemap") or [], "region": p.get("region") or item.region}
    heartbeat = None
    if assignment is not None:
        heartbeat = url_for("api.heartbeat", ticket=g.ticket, aid=assignment.id)
    return render_template(
        "worker/describe.html", item=item, p=p, n=n, route=route, mode=mode, form_action=form_action, csrf=csrf,
        values=values, errors=errors or {}, error=error, assignment=assignment, heartbeat=heartbeat,
        draft_key=draft_key or (f"t2n-draft-{assignment.id}" if assignment is not None else None),
        visited_max=_int(values.get("visited_max"), 0, hi=len(p["steps"]) - 1) or 0,
        media_base=url_for("media.image", region=route["region"], relpath="x")[:-1],
        tile_url=cfg.get("TILE_URL") or "", tile_attribution=cfg.get("TILE_ATTRIBUTION") or "",
        max_chars=int(cfg["TEXT_MAX_CHARS"])), status


def _served_left(a: Assignment) -> str:
    left = a.item.payload.get("left")
    return left if left in ("a", "b") else "a"


def _winner(choice: str, served_left: str) -> str:
    """Map the worker's on-screen choice (left / right / tie) to the pair's a / b / tie."""
    return {"left": served_left, "right": "b" if served_left == "a" else "a", "tie": "tie"}[choice]


def _submit_rank(a: Assignment):
    choice = request.form.get("choice")
    if choice not in ("left", "right", "tie"):
        return _render_task(a, error="Please choose the left image, the right image, or 'equally good'.", status=422)
    return _store(a, _rank_answer(choice, _served_left(a)), keystrokes=None, paste_events=None)


def _rank_answer(choice: str, served_left: str) -> dict:
    return {"winner": _winner(choice, served_left), "choice": choice, "served_left": served_left,
            "client_ms": _int(request.form.get("client_ms"), None, hi=86_400_000)}


def _describe_fields(n: int) -> list[tuple[str, str, str]]:
    out = []
    for k in range(1, n + 1):
        out.append((f"direction_{k}", f"the directions for part {k}", quality.clean(request.form.get(f"direction_{k}"))))
        out.append((f"landmark_{k}", f"landmark {k}", quality.clean(request.form.get(f"landmark_{k}"))))
    return out


def _read_describe(item: Item) -> tuple[dict, dict, dict]:
    """Return (values to re-show, errors, answer) for a posted description form."""
    cfg = current_app.config
    n = len(item.payload["sub_routes"])
    last = len(item.payload["steps"]) - 1
    fields = _describe_fields(n)
    # What is checked (quality.clean: NFC, no tabs or CRs, trimmed) is what is stored.
    checked = {name: text for name, _, text in fields}
    values: dict[str, Any] = dict(checked)
    visited = _int(request.form.get("visited_max"), 0, hi=last)
    values["visited_max"] = visited
    # The counts so far travel back with a form that comes back for corrections.
    values["keystrokes"] = _int(request.form.get("keystrokes"), 0, hi=10**7)
    values["paste_events"] = _int(request.form.get("paste_events"), 0, hi=10**6)
    # Raw values are re-shown (even when too long), so nothing typed is lost; they are never stored.
    for k in range(1, n + 1):
        for f in ("direction", "landmark"):
            values[f"{f}_{k}"] = (request.form.get(f"{f}_{k}") or "")[:20_000].strip()
    errors = quality.check_texts(fields, max_chars=int(cfg["TEXT_MAX_CHARS"]),
                                 min_words={"landmark": int(cfg["LANDMARK_MIN_WORDS"]),
                                            "direction": int(cfg["DIRECTION_MIN_WORDS"])},
                                 max_marks=int(cfg.get("TEXT_MAX_MARKS_PER_CHAR", quality.MAX_MARKS_PER_CHAR)))
    if visited < last:
        errors["route"] = "Please move along the whole route, to the destination, before submitting."
    answer = {"landmarks": [checked[f"landmark_{k}"] for k in range(1, n + 1)],
              "directions": [checked[f"direction_{k}"] for k in range(1, n + 1)],
              "visited_max": visited, "client_ms": _int(request.form.get("client_ms"), None, hi=86_400_000)}
    return values, errors, answer


def _submit_describe(a: Assignment):
    values, errors, answer = _read_describe(a.item)
    if errors:
        return _render_task(a, values=values, errors=errors, status=422)
    ks = _int(request.form.get("keystrokes"), None, hi=10**7)
    pe = _int(request.form.get("paste_events"), None, hi=10**6)
    return _store(a, answer, keystrokes=ks, paste_events=pe, values=values)


def _store(a: Assignment, answer: dict, *, keystrokes, paste_events, values=None):
    s = db.session()
    cfg = current_app.config
    w = g.worker
    now = utcnow()
    start = a.served_at or a.leased_at or now
    time_s = max(0.0, (now - start).total_seconds())
    fast = float(cfg["FAST_RANK_S"] if a.kind == "rank" else cfg["FAST_DESCRIBE_S"])
    signals = quality.signals_for(a.kind, time_s=time_s, keystrokes=keystrokes, paste_events=paste_events,
                                  answer=answer, patterns=_street_patterns(a.item.region), fast_s=fast)
    sampling = allocation.Sampling.from_config(cfg)
    next_id = None
    if a.kind == "rank" and g.ticket_data.get("p") != "mturk":
        # The loop goes on to the next pair at once: take it in the answer's transaction
        # and send the browser straight to its (stable, reloadable) task URL.
        t = g.ticket_data
        res, next_id = allocation.submit_and_claim(
            s, a, w, answer=answer, time_s=time_s, keystrokes=keystrokes, paste_events=paste_events, signals=signals,
            sampling=sampling, now=now, lease_s=_lease_s(a.kind), external_assignment_id=t.get("ea"),
            external_task_id=t.get("et"))
    else:
        res = allocation.submit(s, a, w, answer=answer, time_s=time_s, keystrokes=keystrokes,
                                paste_events=paste_events, signals=signals, sampling=sampling, now=now)
    if res.status == "lost":
        msg = ("Your time for this task ran out and it was given to another worker, so this answer could not be "
               "saved. Your text is still below; copy it if you want to keep it.")
        if a.kind == "rank":
            return render_template("worker/message.html", title="Time ran out", message=msg, home=True), 409
        return _render_describe(a.item, mode="lost", form_action=None, csrf=None, values=values, error=msg,
                                status=409)
    if g.ticket_data.get("p") == "mturk":
        return _handoff(a.id)
    if a.kind == "rank":
        return _to_next_pair(next_id)
    return redirect(url_for("worker.home", done="describe", draft=a.id), 303)


@bp.post("/w/<ticket>/task/<aid>/return")
def give_back(aid: str):
    a = _own_assignment(aid)
    _check(request.form.get("csrf_token"), "task", a.id)
    allocation.give_back(db.session(), a.id, g.worker.id)
    return redirect(url_for("worker.home", draft=a.id), 303)


# -- qualification ------------------------------------------------------------------
@bp.post("/w/<ticket>/qualify")
def qualify_start():
    _not_blocked()
    s = db.session()
    w = g.worker
    _check(request.form.get("csrf_token"), "qual-start", w.id)
    if w.qualified_at is not None:
        return redirect(url_for("worker.home"), 303)
    now = utcnow()
    retry, failures, last = _retry_at(s, w)
    if failures >= int(current_app.config["QUAL_MAX_ATTEMPTS"]):
        abort(403, description=f"You have used all {failures:,} qualification attempts, so this task is closed "
                               "to you. Thank you for trying.")
    if retry is not None and retry > now:
        abort(403, description=f"You can try the qualification again at {_fmt_wait(retry, now)}.")
    if last is not None and last.status in ("ranking", "route"):
        return redirect(url_for("worker.qualify", qid=last.id), 303)
    gold, route = _qual_items(s)
    rng = random.Random(f"{w.id}:{failures}")
    k = min(len(gold), int(current_app.config["QUAL_GOLD_PAIRS"]))
    pairs = [i.id for i in rng.sample(gold, k)] if k else []
    from .importer import new_id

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


@bp.route("/w/<ticket>/qualify/<qid>", methods=["GET", "POST"])
def qualify(qid: str):
    _not_blocked()
    s = db.session()
    att = _own_attempt(qid)
    if att.status in ("passed", "failed"):
        return redirect(url_for("worker.qualify_result", qid=att.id), 303)
    if att.status == "route":
        return redirect(url_for("worker.qualify_route", qid=att.id), 303)
    items = [s.get(Item, i) for i in att.rank_answers["pairs"]]
    csrf = security.csrf_token("qual", att.id, g.worker.id)
    if request.method == "GET":
        return render_template("worker/qual_rank.html", att=att, items=items, csrf=csrf, choices={}, errors={})
    _check(request.form.get("csrf_token"), "qual", att.id)
    choices, errors = {}, {}
    for n, item in enumerate(items, 1):
        c = request.form.get(f"choice_{item.id}")
        if c not in ("left", "right", "tie"):
            errors[item.id] = f"Please choose an answer for pair {n}."
        else:
            choices[item.id] = c
    if errors:
        return render_template("worker/qual_rank.html", att=att, items=items, csrf=csrf, choices=choices,
                               errors=errors), 422
    correct = 0
    answers = {}
    for item in items:
        left = item.payload.get("left") if item.payload.get("left") in ("a", "b") else "a"
        winner = _winner(choices[item.id], left)
        answers[str(item.id)] = winner
        correct += int(winner == item.gold)
    db.begin_write(s)
    res = s.execute(sa.update(QualificationAttempt).where(QualificationAttempt.id == att.id,
                                                          QualificationAttempt.status == "ranking")
                    .values(status="route", gold_correct=correct, gold_total=len(items),
                            rank_answers={"pairs": att.rank_answers["pairs"], "answers": answers})
                    .execution_options(synchronize_session=False))
    s.commit()
    del res
    return redirect(url_for("worker.qualify_route", qid=att.id), 303)


@bp.route("/w/<ticket>/qualify/<qid>/route", methods=["GET", "POST"])
def qualify_route(qid: str):
    _not_blocked()
    s = db.session()
    att = _own_attempt(qid)
    if att.status in ("passed", "failed"):
        return redirect(url_for("worker.qualify_result", qid=att.id), 303)
    if att.status == "ranking":
        return redirect(url_for("worker.qualify", qid=att.id), 303)
    item_id = (att.route_answers or {}).get("item_id")
    item = s.get(Item, item_id) if item_id else None
    csrf = security.csrf_token("qual", att.id, g.worker.id)
    action = url_for("worker.qualify_route", qid=att.id)
    if item is None:
        return _finish_qualification(att, None, [])
    if request.method == "GET":
        return _render_describe(item, mode="qual", form_action=action, csrf=csrf, draft_key=f"t2n-draft-{att.id}")
    _check(request.form.get("csrf_token"), "qual", att.id)
    values, errors, answer = _read_describe(item)
    if errors:
        return _render_describe(item, mode="qual", form_action=action, csrf=csrf, values=values, errors=errors,
                                status=422, draft_key=f"t2n-draft-{att.id}")
    answer["keystrokes"] = _int(request.form.get("keystrokes"), None, hi=10**7)
    answer["paste_events"] = _int(request.form.get("paste_events"), None, hi=10**6)
    return _finish_qualification(att, item, answer)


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


def _finish_qualification(att: QualificationAttempt, item: Item | None, answer):
    s = db.session()
    cfg = current_app.config
    reasons = []
    if item is not None:
        reasons += qualification_reasons(answer, _street_patterns(item.region), min_words=int(cfg["QUAL_MIN_WORDS"]))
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


@bp.get("/w/<ticket>/qualify/<qid>/result")
def qualify_result(qid: str):
    s = db.session()
    att = _own_attempt(qid)
    retry, failures, _ = _retry_at(s, g.worker)
    now = utcnow()
    return render_template("worker/qual_result.html", att=att,
                           retry_text=_fmt_wait(retry, now) if retry and retry > now else None,
                           attempts_left=max(0, int(current_app.config["QUAL_MAX_ATTEMPTS"]) - failures),
                           clear_draft=request.args.get("draft"))


# -- errors -------------------------------------------------------------------------
def register_error_pages(app):
    titles = {400: "Please try again", 401: "Please sign in", 403: "Not available", 404: "Not found",
              405: "Not allowed", 409: "Could not save", 413: "Too much text", 422: "Please check your answer",
              500: "Something went wrong"}

    def handler(e):
        code = getattr(e, "code", 500) or 500
        if request.path.startswith("/api/"):
            from .api import json_response

            return json_response({"error": getattr(e, "description", "error"), "status": code}, code)
        desc = getattr(e, "description", None) if code != 500 else None
        if code == 413:
            desc = "What you sent is too large. Please shorten your text."
        return render_template("worker/message.html", title=titles.get(code, "Error"), message=desc or
                               "Please go back and try again.", status=code), code

    for code in titles:
        app.register_error_handler(code, handler)
