"""JSON endpoints: health, the task page's lease heartbeat, and admin read-outs.

JSON that carries worker text is written with ``<``, ``>``, ``&`` and ``'``
escaped as ``\\u`` sequences, so it is inert even if a browser were made to
read it as HTML.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic.script import ScriptDirectory
from flask import Blueprint, Response, abort, current_app, request
from jinja2.utils import htmlsafe_json_dumps

from . import allocation, db, security
from .models import Assignment, Submission, Worker

bp = Blueprint("api", __name__, url_prefix="/api")


def json_response(obj, status: int = 200) -> Response:
    """``obj`` as JSON, with ``<``, ``>``, ``&`` and ``'`` escaped (see the module's docstring)."""
    return Response(htmlsafe_json_dumps(obj), status=status, mimetype="application/json")


_SCHEMA_HEAD: list[str] = []


def _schema_head() -> str:
    """The newest migration of this code (read from migrations/ once per process)."""
    if not _SCHEMA_HEAD:
        _SCHEMA_HEAD.append(ScriptDirectory(str(db.MIGRATIONS_DIR)).get_current_head())
    return _SCHEMA_HEAD[0]


@bp.get("/health")
def health():
    """Liveness and readiness, for the proxy, systemd's start-up check and uptime monitors.

    200 ``{"status": "ok"}`` only when the database answers and its schema is this
    code's newest migration; otherwise 503 with ``status: error`` and either
    ``database: unreachable`` or ``migrations: behind`` (run ``python -m annotation_ui
    db upgrade``) with the two revisions.
    """
    s = db.session()
    try:
        s.execute(sa.text("SELECT 1"))
    except sa.exc.SQLAlchemyError:
        s.rollback()
        return json_response({"status": "error", "database": "unreachable"}, 503)
    try:
        rev = s.execute(sa.text("SELECT version_num FROM alembic_version")).scalar()
    except sa.exc.SQLAlchemyError:  # no schema at all
        s.rollback()
        rev = None
    head = _schema_head()
    if rev != head:
        return json_response({"status": "error", "database": "ok", "migrations": "behind",
                              "revision": rev, "head": head}, 503)
    return json_response({"status": "ok"})


@bp.post("/w/<ticket>/heartbeat/<aid>")
def heartbeat(ticket: str, aid: str):
    """Extend the lease of a task the worker has open (sent every minute by the page)."""
    data = security.read_ticket(ticket)
    if data is None:
        abort(403, description="This link has expired.")
    s = db.session()
    a = s.get(Assignment, aid) if len(aid) <= 32 else None
    if a is None or a.worker_id != data["w"] or (a.external_assignment_id or None) != (data.get("ea") or None):
        abort(404, description="No such task.")  # another worker's, or taken under another platform session
    try:
        security.check_csrf(request.headers.get("X-CSRF-Token"), "task", a.id, data["w"])
    except security.CSRFError:
        abort(400, description="Bad token.")
    ok = allocation.extend(s, a.id, data["w"], lease_s=allocation.lease_seconds(current_app.config, a.kind))
    return json_response({"lease": "extended" if ok else "gone"}, 200 if ok else 409)


@bp.get("/admin/progress")
@security.admin_required
def progress():
    s = db.session()
    reviews = dict(s.execute(sa.select(Submission.review, sa.func.count()).group_by(Submission.review)).all())
    return json_response({"assignments": allocation.pool_counts(s), "reviews": reviews,
                          "workers": s.scalar(sa.select(sa.func.count()).select_from(Worker))})


@bp.get("/admin/submissions")
@security.admin_required
def submissions():
    s = db.session()
    state = request.args.get("review")
    q = sa.select(Submission).order_by(Submission.id.desc()).limit(500)
    if state in ("pending", "approved", "rejected"):
        q = q.where(Submission.review == state)
    out = [{"id": x.id, "assignment_id": x.assignment_id, "worker_id": x.worker_id, "kind": x.kind,
            "answer": x.answer, "review": x.review, "feedback": x.feedback, "time_s": x.time_s,
            "signals": x.signals} for x in s.scalars(q)]
    return json_response({"submissions": out})
