"""Hand out assignments on leases, take them back, and store submissions exactly once.

Every state change is one conditional UPDATE whose WHERE clause states what
must still be true (the slot is open, or its lease ran out; the lease is still
this worker's). Two workers racing for one slot, a worker returning a task while
it is reassigned, or a double-clicked submit therefore resolve in the database:
one UPDATE matches a row, the other matches none. The UNIQUE constraint on
``submissions.assignment_id`` backs this up.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .db import Direct, autocommit, begin_write
from .models import Assignment, Batch, Item, Submission, Worker, utcnow


@dataclass(frozen=True)
class SubmitResult:
    """What became of a submitted answer."""

    status: str  # stored | duplicate | lost
    submission_id: int | None = None


@dataclass(frozen=True)
class PlatformSession:
    """The crowd platform's session a lease is taken under (MTurk assignment and HIT, Prolific session and study).

    Both are None for self-hosted workers. A lease taken under one session is
    offered back only under that session (see ``active_lease``).
    """

    external_assignment_id: str | None = None
    external_task_id: str | None = None


@dataclass(frozen=True)
class StoredAnswer:
    """An answer as it is stored, with what the app measured about it (time on task, typing, quality signals)."""

    answer: dict
    time_s: float
    signals: dict
    keystrokes: int | None = None
    paste_events: int | None = None


@dataclass(frozen=True)
class Lease:
    """What storing an answer needs of a lease: its id, its kind, and when time on task started."""

    id: str
    kind: str
    served_at: dt.datetime | None
    leased_at: dt.datetime | None = None


def lease_seconds(cfg: Mapping[str, Any], kind: str) -> int:
    """Return how long a lease of ``kind`` lasts (seconds).

    ``LEASE_RANK_S`` for ranking (and gold pairs), ``LEASE_DESCRIBE_S`` for the rest.
    """
    return int(cfg["LEASE_RANK_S"] if kind in ("rank", "qual_rank") else cfg["LEASE_DESCRIBE_S"])


# The statuses as SQL literals, not bound parameters: only then may the planner use the
# partial indexes ix_assignments_open and ix_assignments_lapsing (migration 0005).
_OPEN, _LEASED = sa.literal_column("'open'"), sa.literal_column("'leased'")


# LIMIT 1 and OFFSET 0 as literals too. As bound parameters a generic plan does not know
# the LIMIT is 1: it costs the claim as if it read a tenth of the pool, so PostgreSQL
# keeps choosing custom plans and plans the answer's statement anew on every execution.
_ONE, _ZERO = sa.literal_column("1", sa.Integer), sa.literal_column("0", sa.Integer)


def _available(now, a=Assignment):
    """Open slots of ``a`` (the table or an alias of it), or leases that ran out by ``now``."""
    return sa.or_(a.status == _OPEN, sa.and_(a.status == _LEASED, a.lease_expires_at < now))


_ANY = object()


def active_lease(s: Session, worker_id: str, kind: str, now: dt.datetime | None = None, *,
                 external_assignment_id=_ANY) -> Assignment | None:
    """Return the lease of ``kind`` the worker still holds, if any (so a reload resumes it).

    A lease that ran out but was not handed to anyone else is still the worker's.
    With ``external_assignment_id``, only a lease taken under that platform session
    (Prolific session, MTurk assignment; None for self-hosted) counts.
    """
    q = sa.select(Assignment.id).where(
        Assignment.worker_id == worker_id, Assignment.kind == kind, Assignment.status == "leased")
    if external_assignment_id is not _ANY:
        q = q.where(Assignment.external_assignment_id.is_not_distinct_from(external_assignment_id))
    aid = s.scalar(q.order_by(Assignment.leased_at).limit(1))
    return s.get(Assignment, aid) if aid is not None else None


_CLAIM_TRIES = 4


def claim(s: Session, worker_id: str, kind: str, *, lease_s: int, batch_id: int | None = None,
          platform: PlatformSession = PlatformSession(), now: dt.datetime | None = None) -> Assignment | None:
    """Lease the next available assignment of ``kind`` to ``worker_id``; None when the pool is empty.

    One statement picks and takes a slot: ``UPDATE ... WHERE id = (SELECT ... LIMIT 1)``,
    with ``FOR UPDATE SKIP LOCKED`` on PostgreSQL so parallel claimers pass each
    other's rows, and under SQLite's write lock (``begin_write``) so they queue.
    Open slots go first, in hand-out order; then slots whose lease ran out.
    Items the worker already holds or did are never offered. ``platform`` is the
    crowd platform's session the lease is taken under. Commits.
    """
    now = now or utcnow()
    # A lease held under another platform session is not offered back (see active_lease).
    held = active_lease(s, worker_id, kind, now, external_assignment_id=platform.external_assignment_id)
    if held is not None and extend(s, held.id, worker_id, lease_s=lease_s, now=now):
        return s.get(Assignment, held.id, populate_existing=True)
    params = {"p_worker": worker_id, "p_kind": kind, "p_now": now, "p_batch": batch_id,
              "p_expires": now + dt.timedelta(seconds=lease_s), "p_ext_a": platform.external_assignment_id,
              "p_ext_t": platform.external_task_id}
    for _ in range(_CLAIM_TRIES):
        for open_slots in (True, False):
            try:
                begin_write(s)
                aid = s.execute(_claim_statement(open_slots, batch_id is not None), params).scalar()
                s.commit()
            except IntegrityError:
                # The same worker won another slot of this item in a parallel request.
                s.rollback()
                continue
            if aid is not None:
                return s.get(Assignment, aid, populate_existing=True)
        # Nothing matched: either the pool is empty, or (PostgreSQL, no SKIP LOCKED
        # match) a parallel claim took the row between pick and update. Check once.
        if not _any_available(s, worker_id, kind, now, batch_id):
            return None
    return None


@functools.lru_cache(maxsize=None)
def _claim_statement(open_slots: bool, with_batch: bool):
    """Build the claim UPDATE once (bound parameters ``p_*``); building SQL costs more than running it."""
    a2, mine = sa.orm.aliased(Assignment), sa.orm.aliased(Assignment)
    now = sa.bindparam("p_now", type_=Assignment.__table__.c.leased_at.type)
    # NOT EXISTS, one probe of UNIQUE (item_id, worker_id) per candidate slot; NOT IN
    # (the worker's items) would list them all on every claim, ever slower for a busy worker.
    # OFFSET 0 keeps PostgreSQL from turning the probe into an anti-join, which it plans
    # (from statistics taken when no slot had a worker) as reading all the worker's rows.
    done_before = (sa.select(mine.id).where(mine.item_id == a2.item_id, mine.worker_id == sa.bindparam("p_worker"))
                   .offset(_ZERO).exists())
    q = (sa.select(a2.id).join(Batch, Batch.id == a2.batch_id)
         .where(a2.kind == sa.bindparam("p_kind"), Batch.active.is_(True), ~done_before))
    if with_batch:
        q = q.where(a2.batch_id == sa.bindparam("p_batch"))
    if open_slots:
        q = q.where(a2.status == _OPEN).order_by(a2.slot, a2.item_id)
    else:
        q = q.where(a2.status == _LEASED, a2.lease_expires_at < now).order_by(a2.lease_expires_at)
    pick = q.limit(_ONE).with_for_update(of=a2, skip_locked=True).scalar_subquery()
    return (sa.update(Assignment)
            .where(Assignment.id == pick, _available(now))
            # The task page follows the claim's redirect at once: time on task starts now.
            .values(status="leased", worker_id=sa.bindparam("p_worker"), leased_at=now, served_at=now,
                    lease_expires_at=sa.bindparam("p_expires", type_=Assignment.__table__.c.leased_at.type),
                    lease_count=Assignment.lease_count + 1,
                    external_assignment_id=sa.bindparam("p_ext_a"), external_task_id=sa.bindparam("p_ext_t"))
            .returning(Assignment.id)
            .execution_options(synchronize_session=False))


def _any_available(s: Session, worker_id: str, kind: str, now: dt.datetime, batch_id: int | None) -> bool:
    mine = sa.select(Assignment.item_id).where(Assignment.worker_id == worker_id).scalar_subquery()
    q = (sa.select(Assignment.id).join(Batch, Batch.id == Assignment.batch_id)
         .where(Assignment.kind == kind, _available(now), Batch.active.is_(True), Assignment.item_id.not_in(mine)))
    if batch_id is not None:
        q = q.where(Assignment.batch_id == batch_id)
    found = s.scalar(q.limit(1)) is not None
    s.rollback()
    return found


def mark_served(s: Session, assignment, now: dt.datetime | None = None) -> dt.datetime | None:
    """Record when the task page was first shown (the start of time on task); return that time.

    ``assignment`` is an ``Assignment`` or a ``TaskRecord`` (``id``, ``served_at``);
    it is not changed: the caller keeps the time returned.
    """
    if assignment.served_at is not None:
        return assignment.served_at
    now = now or utcnow()
    begin_write(s)
    s.execute(sa.update(Assignment).where(Assignment.id == assignment.id, Assignment.served_at.is_(None))
              .values(served_at=now).execution_options(synchronize_session=False))
    s.commit()
    return s.scalar(sa.select(Assignment.served_at).where(Assignment.id == assignment.id))


def extend(s: Session, assignment_id: str, worker_id: str, *, lease_s: int, now: dt.datetime | None = None) -> bool:
    """Extend a lease the worker still holds (the page's heartbeat); False when it is gone."""
    now = now or utcnow()
    begin_write(s)
    res = s.execute(sa.update(Assignment).where(
        Assignment.id == assignment_id, Assignment.worker_id == worker_id, Assignment.status == "leased")
        .values(lease_expires_at=now + dt.timedelta(seconds=lease_s)).execution_options(synchronize_session=False))
    s.commit()
    return res.rowcount == 1


def give_back(s: Session, assignment_id: str, worker_id: str) -> bool:
    """Return a leased assignment to the pool; False when it was not this worker's to return."""
    begin_write(s)
    res = s.execute(sa.update(Assignment).where(
        Assignment.id == assignment_id, Assignment.worker_id == worker_id, Assignment.status == "leased")
        .values(status="open", worker_id=None, lease_expires_at=None, leased_at=None, served_at=None,
                external_assignment_id=None, external_task_id=None)
        .execution_options(synchronize_session=False))
    s.commit()
    return res.rowcount == 1


def release_worker(s: Session, worker_id: str) -> int:
    """Return every lease a (blocked) worker holds to the pool."""
    begin_write(s)
    res = s.execute(sa.update(Assignment).where(Assignment.worker_id == worker_id, Assignment.status == "leased")
                    .values(status="open", worker_id=None, lease_expires_at=None, leased_at=None, served_at=None)
                    .execution_options(synchronize_session=False))
    s.commit()
    return res.rowcount


def _dt_param(name: str):
    return sa.bindparam(name, type_=Assignment.__table__.c.leased_at.type)


@dataclass(frozen=True)
class Sampling:
    """Which stored answers go to review: each worker's first ``first``, then one in ``every``, and all flagged.

    The rule is applied in the statement that stores the answer, to the worker's
    count of submissions as it is then (so two answers of one worker at once
    cannot both take the same place in the count). ``every = 0``: none but the
    first and the flagged.
    """

    first: int = 0
    every: int = 0

    @classmethod
    def from_config(cls, cfg) -> Sampling:
        return cls(first=int(cfg["REVIEW_SAMPLE_FIRST"]), every=max(1, int(cfg["REVIEW_SAMPLE_EVERY"])))


# The ranking loop's statements, built once (Core, on the table: no ORM work per row).
_A, _S, _W = Assignment.__table__, Submission.__table__, Worker.__table__
# A blocked worker stores nothing, even with a lease still in hand.
_NOT_BLOCKED = sa.select(_W.c.id).where(_W.c.id == sa.bindparam("p_worker"), _W.c.blocked.is_(False)).exists()
_SUBMIT_UPDATE = (sa.update(_A).where(_A.c.id == sa.bindparam("p_aid"), _A.c.worker_id == sa.bindparam("p_worker"),
                                      _A.c.kind == sa.bindparam("p_kind"), _A.c.status == "leased", _NOT_BLOCKED)
                  .values(status="submitted", submitted_at=_dt_param("p_now")))
_SUBMIT_UPDATE_ITEM = _SUBMIT_UPDATE.returning(_A.c.item_id)
_SUBMISSION_COLS = ["assignment_id", "item_id", "worker_id", "kind", "platform", "source", "answer", "started_at",
                    "submitted_at", "time_s", "keystrokes", "paste_events", "signals", "sampled", "review"]


def _submission_row(item_id) -> sa.Select:
    """The submission's row, as a SELECT from the worker's row (its platform, source and count)."""
    n = _W.c.n_submissions
    every = sa.bindparam("p_every", type_=sa.Integer)
    sampled = sa.or_(n < sa.bindparam("p_first", type_=sa.Integer),
                     sa.case((every > 0, n % every == 0), else_=sa.false()),
                     sa.bindparam("p_flagged", type_=sa.Boolean))

    def p(name, col):
        return sa.bindparam(name, type_=_S.c[col].type)

    return sa.select(p("p_aid", "assignment_id"), item_id, p("p_worker", "worker_id"), p("p_kind", "kind"),
                     _W.c.platform, _W.c.source, p("p_answer", "answer"), p("p_started", "started_at"),
                     p("p_now", "submitted_at"), p("p_time_s", "time_s"), p("p_keystrokes", "keystrokes"),
                     p("p_paste_events", "paste_events"), p("p_signals", "signals"), sampled,
                     sa.literal("pending", _S.c.review.type)).where(_W.c.id == sa.bindparam("p_worker"))


_SUBMIT_INSERT = (sa.insert(_S).from_select(_SUBMISSION_COLS, _submission_row(sa.bindparam("p_item", type_=sa.Integer)))
                  .returning(_S.c.id))
_COUNT_SUBMISSION = (sa.update(_W).where(_W.c.id == sa.bindparam("p_worker"))
                     .values(n_submissions=_W.c.n_submissions + 1))
_HELD = (sa.select(_A.c.id).where(_A.c.worker_id == sa.bindparam("p_worker"), _A.c.kind == sa.bindparam("p_kind"),
                                  _A.c.status == "leased").order_by(_A.c.leased_at).limit(_ONE))
_EXTEND_HELD = (sa.update(_A).where(_A.c.id == sa.bindparam("p_held"), _A.c.worker_id == sa.bindparam("p_worker"),
                                    _A.c.status == "leased")
                .values(lease_expires_at=_dt_param("p_expires")))


def _submit_params(assignment, worker_id: str, *, answer: dict, time_s: float,  # noqa: PLR0913  (the stored fields, by name)
                   keystrokes: int | None, paste_events: int | None, signals: dict, sampling: Sampling,
                   now: dt.datetime) -> dict:
    """Bind an answer to the statements; ``assignment`` needs ``id``, ``kind`` and ``served_at`` or ``leased_at``."""
    return {"p_aid": assignment.id, "p_worker": worker_id, "p_kind": assignment.kind, "p_answer": answer,
            "p_started": assignment.served_at or assignment.leased_at, "p_now": now, "p_time_s": float(time_s),
            "p_keystrokes": keystrokes, "p_paste_events": paste_events, "p_signals": signals,
            "p_flagged": bool(signals.get("flagged")), "p_first": sampling.first, "p_every": sampling.every}


def _store_answer(conn: sa.Connection, p: dict) -> int | None:
    """Mark the lease submitted and insert the answer; None when the lease is no longer the worker's."""
    item_id = conn.execute(_SUBMIT_UPDATE_ITEM, p).scalar()
    if item_id is None:
        return None
    sid = conn.execute(_SUBMIT_INSERT, {**p, "p_item": item_id}).scalar_one()
    conn.execute(_COUNT_SUBMISSION, p)
    return sid


def submit(s: Session, assignment, worker, *, answer: dict, time_s: float,  # noqa: PLR0913  (keyword-only stored fields)
           keystrokes: int | None, paste_events: int | None, signals: dict, sampling: Sampling = Sampling(),
           now: dt.datetime | None = None) -> SubmitResult:
    """Store the answer exactly once; a replay returns ``duplicate``, a lost lease ``lost``.

    ``assignment`` is the lease (``id``, ``kind``, ``served_at`` or ``leased_at``),
    ``worker`` its holder (``id``). Whether the answer goes to review follows
    ``sampling`` and ``signals["flagged"]``.
    """
    p = _submit_params(assignment, worker.id, answer=answer, time_s=time_s, keystrokes=keystrokes,
                       paste_events=paste_events, signals=signals, sampling=sampling, now=now or utcnow())
    return _submit(s, p)


def _submit(s: Session, p: dict) -> SubmitResult:
    """``submit`` with its parameters bound (``_submit_params``)."""
    begin_write(s)
    try:
        sid = _store_answer(s.connection(), p)
        if sid is None:
            s.rollback()
            return _after_miss(s, p["p_aid"], p["p_worker"])
        s.commit()
        return SubmitResult("stored", sid)
    except IntegrityError:
        s.rollback()
        return _after_miss(s, p["p_aid"], p["p_worker"])


def submit_and_claim(s: Session, assignment, worker_id: str, answer: StoredAnswer, *, lease_s: int,
                     sampling: Sampling = Sampling(), platform: PlatformSession = PlatformSession(),
                     now: dt.datetime | None = None) -> tuple[SubmitResult, str | None]:
    """Store the answer and lease the worker's next assignment of the same kind, in one write transaction.

    This is ``submit`` followed by ``claim`` (same rules: a lease the worker still
    holds comes back first, then open slots, then lapsed leases), committed once,
    so the ranking loop costs one write per answer. ``assignment`` is as for
    ``submit`` (a ``Lease`` will do). Returns the submit's result and the next assignment's id
    (None when the answer was not stored or nothing is left).
    """
    now = now or utcnow()
    p = _submit_params(assignment, worker_id, answer=answer.answer, time_s=answer.time_s, keystrokes=answer.keystrokes,
                       paste_events=answer.paste_events, signals=answer.signals, sampling=sampling, now=now)
    p.update(p_batch=None, p_expires=now + dt.timedelta(seconds=lease_s), p_ext_a=platform.external_assignment_id,
             p_ext_t=platform.external_task_id)
    write = _write_pg if s.get_bind().dialect.name == "postgresql" else _write_in_transaction
    try:
        sid, nxt = write(s, p)
    except IntegrityError:
        # A parallel request of this worker won a slot of the same item (or stored this
        # answer): nothing was written. Take the two steps apart; each resolves its race.
        s.rollback()
        stored = _submit(s, p)
        if stored.status != "stored":
            return stored, None
        sid, nxt = stored.submission_id, None
    if sid is None:
        return _after_miss(s, assignment.id, worker_id), None
    if nxt is None:
        # Nothing matched here; ``claim`` re-checks from the start (lapsed leases too; on
        # PostgreSQL, SKIP LOCKED may have passed the last rows while a parallel claim held them).
        a = claim(s, worker_id, assignment.kind, lease_s=lease_s, platform=platform, now=now)
        nxt = a.id if a is not None else None
    return SubmitResult("stored", sid), nxt


def _write_in_transaction(s: Session, p: dict) -> tuple[int | None, str | None]:
    """``submit_and_claim``'s writes as statements in one write transaction (SQLite's way).

    Returns (submission id, next assignment id); (None, None) when the lease was no
    longer the worker's, with nothing written.
    """
    begin_write(s)
    conn = s.connection()
    sid = _store_answer(conn, p)
    if sid is None:
        s.rollback()
        return None, None
    nxt = conn.execute(_HELD, p).scalar()
    if nxt is not None and conn.execute(_EXTEND_HELD, {**p, "p_held": nxt}).rowcount != 1:
        nxt = None  # given back meanwhile
    if nxt is None:
        nxt = (conn.execute(_claim_statement(True, False), p).scalar()
               or conn.execute(_claim_statement(False, False), p).scalar())
    s.commit()
    return sid, nxt


def _write_pg(s: Session, p: dict) -> tuple[int | None, str | None]:
    """PostgreSQL: ``submit_and_claim``'s writes as one statement, so one round trip.

    Run in autocommit (``db.autocommit``, straight on the driver: ``db.Direct``),
    the statement is its own transaction: no BEGIN and COMMIT round trips. Its parts see one
    snapshot, so the lease just submitted still reads as held; the held-lease
    step leaves it out by id. A conflict on a UNIQUE constraint fails the whole
    statement (``IntegrityError``, nothing written). Only open slots are taken here.
    """
    if s.in_transaction():  # the caller has read in a transaction of its own: go on in it
        sid, nxt = s.connection().execute(_pg_submit_and_claim_statement(), p).one()
        s.commit()
        return sid, nxt
    with autocommit(s.get_bind()) as conn:
        row = _pg_submit_and_claim_direct().first(conn, p)
    return row["sid"], row["next_id"]


@functools.lru_cache(maxsize=None)
def _pg_submit_and_claim_direct() -> Direct:
    return Direct(_pg_submit_and_claim_statement())


@functools.lru_cache(maxsize=None)
def _pg_submit_and_claim_statement():
    """Build the one-statement submit and claim (data-modifying CTEs; PostgreSQL only) once.

    ``sub`` marks the lease submitted; ``ins`` inserts the answer only if it did;
    ``counted`` counts it for the worker; ``held`` extends another lease of this kind
    the worker holds; ``claimed`` takes the next open slot when nothing is held.
    The result is one row: the submission id (NULL when the lease was no longer
    the worker's) and the next assignment (NULL when none was taken).
    """
    sub = _SUBMIT_UPDATE.returning(_A.c.id, _A.c.item_id).cte("sub")
    # One row of ``sub`` beside the worker's row (``_submission_row`` picks it by id).
    row = _submission_row(sub.c.item_id).select_from(sub.join(_W, sa.true()))
    ins = sa.insert(_S).from_select(_SUBMISSION_COLS, row).returning(_S.c.id).cte("ins")
    stored = sa.select(ins.c.id).exists()
    counted = (sa.update(_W).where(_W.c.id == sa.bindparam("p_worker"), stored)
               .values(n_submissions=_W.c.n_submissions + 1).cte("counted"))
    other = sa.orm.aliased(Assignment)
    # Newest first, through ix_assignments_worker_status: the worker's live leases are its
    # newest entries there; the older ones are dead versions of leases since submitted.
    held_id = (sa.select(other.id).where(other.worker_id == sa.bindparam("p_worker"),
                                         other.kind == sa.bindparam("p_kind"),
                                         other.status == "leased", other.id != sa.bindparam("p_aid"))
               .order_by(other.leased_at.desc()).limit(_ONE).scalar_subquery())
    held = (sa.update(_A).where(_A.c.id == held_id, _A.c.worker_id == sa.bindparam("p_worker"),
                                _A.c.status == "leased", stored)
            .values(lease_expires_at=_dt_param("p_expires")).returning(_A.c.id).cte("held"))
    claimed = (_claim_statement(True, False).where(stored, ~sa.select(held.c.id).exists())
               .cte("claimed"))
    return sa.select(sa.select(ins.c.id).scalar_subquery().label("sid"),
                     sa.func.coalesce(sa.select(held.c.id).scalar_subquery(),
                                      sa.select(claimed.c.id).scalar_subquery()).label("next_id")).add_cte(counted)


def _after_miss(s: Session, assignment_id: str, worker_id: str) -> SubmitResult:
    sub = s.scalar(sa.select(Submission).where(Submission.assignment_id == assignment_id))
    if sub is not None and sub.worker_id == worker_id:
        return SubmitResult("duplicate", sub.id)
    return SubmitResult("lost")


def pool_counts(s: Session, now: dt.datetime | None = None) -> dict[str, dict[str, int]]:
    """Return assignment counts per kind: open, leased, expired (lease ran out), submitted."""
    now = now or utcnow()
    status = sa.case((sa.and_(Assignment.status == "leased", Assignment.lease_expires_at < now), "expired"),
                     else_=Assignment.status)
    out: dict[str, dict[str, int]] = {}
    for kind, st, n in s.execute(sa.select(Assignment.kind, status, sa.func.count()).group_by(Assignment.kind, status)):
        out.setdefault(kind, {"open": 0, "leased": 0, "expired": 0, "submitted": 0})[st] = n
    return out


def items_remaining(s: Session, worker_id: str, kind: str, now: dt.datetime | None = None, *,
                    max_age_s: float = 0.0) -> int:
    """Return how many items of ``kind`` the worker could still be given.

    That is the items with an available slot, less those the worker already holds
    or did. The first count reads every open slot of the kind (tens of milliseconds
    for a large pool), so with ``max_age_s`` it may be reused for that long within
    this process, unless a batch was published or switched on or off meanwhile. The
    worker's own part is always counted afresh, so their own answers show at once.
    """
    p = {"p_kind": kind, "p_worker": worker_id, "p_now": now or utcnow()}
    stmts = _remaining_statements()
    if max_age_s <= 0:
        return s.scalar(stmts["exact"], p) or 0
    version = tuple(s.execute(stmts["batches"]).one())
    cache = _available_counts.setdefault(s.get_bind(), {})
    hit = cache.get(kind)
    t = time.monotonic()
    if hit is not None and hit[0] == version and t - hit[1] <= max_age_s:
        total = hit[2]
    else:
        total = s.scalar(stmts["available"], p) or 0
        cache[kind] = (version, t, total)
    return max(0, total - (s.scalar(stmts["own"], p) or 0))


@functools.lru_cache(maxsize=None)
def _remaining_statements() -> dict:
    """Build the counts of ``items_remaining`` once (bound parameters ``p_*``)."""
    now = _dt_param("p_now")
    available = (sa.select(sa.func.count(sa.distinct(Assignment.item_id))).join(Batch, Batch.id == Assignment.batch_id)
                 .where(Assignment.kind == sa.bindparam("p_kind"), _available(now), Batch.active.is_(True)))
    mine = sa.select(Assignment.item_id).where(Assignment.worker_id == sa.bindparam("p_worker")).scalar_subquery()
    # Walk from the worker's own rows (an index on worker_id), not from the pool.
    own = sa.select(Assignment.item_id).where(Assignment.worker_id == sa.bindparam("p_worker")).distinct().subquery()
    slot = sa.orm.aliased(Assignment)
    open_slot = (sa.select(slot.id).join(Batch, Batch.id == slot.batch_id)
                 .where(slot.item_id == own.c.item_id, slot.kind == sa.bindparam("p_kind"), Batch.active.is_(True),
                        _available(now, slot)))
    batches = sa.select(sa.func.count(), sa.func.max(Batch.id), sa.func.count(sa.case((Batch.active.is_(True), 1))))
    return {"exact": available.where(Assignment.item_id.not_in(mine)), "available": available,
            "own": sa.select(sa.func.count()).select_from(own).where(open_slot.exists()), "batches": batches}


# Engine -> {kind: (batches version, monotonic time, items with an available slot)}.
_available_counts: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


# -- the worker and the task, as one request reads them ------------------------------
@dataclass(frozen=True)
class WorkerRecord:
    """A worker as read for one request: the ``workers`` row's values.

    Read by a Core select, not as an ORM ``Worker``: the worker is read on every
    worker request, and on the ranking page together with the task in one round
    trip straight on the driver (``db.Direct``, ``read_worker_and_task``). There an
    ORM load (identity map, instance state, the session's work per row) cost more
    request CPU than the statement costs the database (bench/RESULTS.md, "Cost of
    one ranking pair"). Frozen: changes go through UPDATE statements, never
    through the record.
    """

    id: str
    platform: str
    external_id: str
    source: str
    blocked: bool
    blocked_reason: str | None
    qualified_at: dt.datetime | None
    n_submissions: int
    created_at: dt.datetime
    last_seen_at: dt.datetime | None


@dataclass(frozen=True)
class TaskItem:
    """The item of a task, as the task page and its post need it."""

    id: int
    region: str
    kind: str
    key: str
    payload: dict
    gold: str | None


@dataclass(frozen=True)
class TaskRecord:
    """An assignment with its item, as read for one task request (a Core select; see ``WorkerRecord``)."""

    id: str
    item_id: int
    kind: str
    status: str
    worker_id: str | None
    leased_at: dt.datetime | None
    served_at: dt.datetime | None
    external_assignment_id: str | None
    item: TaskItem

    def served(self, at: dt.datetime | None) -> TaskRecord:
        """This task, first served at ``at`` (what ``mark_served`` returned)."""
        return dataclasses.replace(self, served_at=at)


_I = Item.__table__
_WORKER_BY_ID = sa.select(_W).where(_W.c.id == sa.bindparam("wid"))
_TASK_COLUMNS = [c.label(f"t_{c.name}") for c in (_A.c.id, _A.c.item_id, _A.c.kind, _A.c.status, _A.c.worker_id,
                                                   _A.c.leased_at, _A.c.served_at, _A.c.external_assignment_id)]
_TASK_COLUMNS += [c.label(f"t_item_{c.name}") for c in (_I.c.region, _I.c.kind, _I.c.key, _I.c.payload, _I.c.gold)]
_TASK_BY_ID = sa.select(*_TASK_COLUMNS).join_from(_A, _I, _I.c.id == _A.c.item_id).where(_A.c.id == sa.bindparam("aid"))
_WORKER_AND_TASK = Direct(sa.select(_W, *_TASK_COLUMNS)
                          .select_from(_W.outerjoin(_A.join(_I, _I.c.id == _A.c.item_id),
                                                    _A.c.id == sa.bindparam("aid")))
                          .where(_W.c.id == sa.bindparam("wid")))


def _worker_from_row(r) -> WorkerRecord:
    return WorkerRecord(**{c.name: r[c.name] for c in _W.c})


def _task_from_row(r) -> TaskRecord | None:
    if r["t_id"] is None:
        return None
    item = TaskItem(id=r["t_item_id"], region=r["t_item_region"], kind=r["t_item_kind"], key=r["t_item_key"],
                    payload=r["t_item_payload"], gold=r["t_item_gold"])
    return TaskRecord(id=r["t_id"], item_id=r["t_item_id"], kind=r["t_kind"], status=r["t_status"],
                      worker_id=r["t_worker_id"], leased_at=r["t_leased_at"], served_at=r["t_served_at"],
                      external_assignment_id=r["t_external_assignment_id"], item=item)


def read_worker(s: Session, worker_id: str) -> WorkerRecord | None:
    """Read a worker's row (in the session's transaction); None when there is none."""
    r = s.connection().execute(_WORKER_BY_ID, {"wid": worker_id}).mappings().first()
    return _worker_from_row(r) if r is not None else None


def read_worker_and_task(engine: sa.Engine, worker_id: str,
                         assignment_id: str) -> tuple[WorkerRecord | None, TaskRecord | None]:
    """Read a worker and an assignment with its item in one round trip (the task page and its post).

    Runs in autocommit, straight on the driver (``db.Direct``); a write still gets
    a transaction of its own from ``db.begin_write``. The task is None when there
    is no such assignment; both are None when there is no such worker.
    """
    with autocommit(engine) as conn:
        r = _WORKER_AND_TASK.first(conn, {"wid": worker_id, "aid": assignment_id})
    if r is None:
        return None, None
    return _worker_from_row(r), _task_from_row(r)


def read_task(s: Session, assignment_id: str) -> TaskRecord | None:
    """Read an assignment and its item in one statement; None when there is no such assignment."""
    r = s.connection().execute(_TASK_BY_ID, {"aid": assignment_id}).mappings().first()
    return _task_from_row(r) if r is not None else None
