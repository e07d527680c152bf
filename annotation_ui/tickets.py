"""The worker's ticket: the ``/w/<ticket>/...`` blueprint that owns it, and what its views share.

Every worker URL is ``/w/<ticket>/...``; the ticket is signed by the app after
the crowd platform vouched for the worker (``security.py``). ``bp`` takes the
ticket out of the URL (``g.ticket``) and puts it back into every URL built for
its views, checks it, and loads the worker before each request (``g.ticket_data``,
``g.worker``). Its views are the worker's home and the ranking and description
tasks (``worker.py``) and the qualification (``qualification.py``); the follow
task (``follow.py``) is a child blueprint, ``/w/<ticket>/follow/...``. A worker
sees and posts only assignments leased to them; anything else is a 404.
"""

from __future__ import annotations

from collections.abc import Callable

from flask import Blueprint, abort, current_app, g, redirect, render_template, request
from flask.typing import ResponseReturnValue

from . import allocation, db, invites, security
from .allocation import PlatformSession, WorkerRecord
from .platforms import Arrival, PlatformError

bp = Blueprint("worker", __name__, url_prefix="/w/<ticket>")

#: ``fn(ticket data)``: the worker, read with what the view needs; a response that skips the view; or None.
WorkerLoader = Callable[[dict], "WorkerRecord | ResponseReturnValue | None"]
_loaders: dict[str, WorkerLoader] = {}


def load_worker_with(endpoint: str) -> Callable[[WorkerLoader], WorkerLoader]:
    """Register how requests to ``endpoint`` read their worker (a decorator).

    The function runs once the ticket is checked, before the worker is read. It
    returns the worker (a ``WorkerRecord``, read in the same round trip as what
    the view needs next), a response (the answer is in: the view is skipped), or
    None (the worker is read the plain way).
    """

    def register(fn: WorkerLoader) -> WorkerLoader:
        _loaders[endpoint] = fn
        return fn

    return register


# -- the ticket in the URL ----------------------------------------------------------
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
    loader = _loaders.get(request.endpoint or "")
    got = loader(data) if loader is not None else None
    if got is not None and not isinstance(got, WorkerRecord):
        return got  # the view is skipped
    worker = got if got is not None else allocation.read_worker(db.session(), data["w"])
    if worker is None:
        abort(403, description="This link is not valid. Please open the task again from your invitation.")
    g.ticket_data = data
    g.worker = worker
    return None


# -- for the views under it -----------------------------------------------------------
def not_blocked() -> None:
    """Refuse (403) a worker who was blocked."""
    if g.worker.blocked:
        abort(403, description="Your account can no longer take tasks here. If you think this is a mistake, "
                               "please contact the requester.")


def check_token(token: str | None, purpose: str, bound: str) -> None:
    """Refuse (400) a form whose CSRF token is not this worker's for ``purpose`` and ``bound``."""
    try:
        security.check_csrf(token, purpose, bound, g.worker.id)
    except security.CSRFError:
        abort(400, description="This form has expired or belongs to another task. Please reload the page; "
                               "what you typed is kept in this browser.")


def platform_session() -> PlatformSession:
    """The crowd platform's session this ticket came from (what a lease taken now is bound to)."""
    t = g.ticket_data
    return PlatformSession(external_assignment_id=t.get("ea"), external_task_id=t.get("et"))


def bound_to_this_arrival(a) -> bool:
    """Was this lease taken under the platform session this ticket came from?

    A lease taken during one Prolific session (or MTurk assignment) is reachable
    only from that session: an arrival that names the same worker with another
    session (a forged ``PROLIFIC_PID`` or ``workerId``) never reaches it.
    """
    return (getattr(a, "external_assignment_id", None) or None) == (g.ticket_data.get("ea") or None)


def platforms() -> dict:
    """The crowd platforms in use, by name (``create_app`` sets them up)."""
    return current_app.extensions["t2n_platforms"]


def _arrival() -> Arrival:
    t = g.ticket_data
    return Arrival(platform=t["p"], worker_id=g.worker.external_id, preview=False,
                   external_assignment_id=t.get("ea"), external_task_id=t.get("et"), submit_to=t.get("st"))


def handoff(local_assignment_id: str):
    """Send the worker back to their platform with the work done (MTurk's form post, Prolific's link)."""
    not_blocked()
    platform = platforms().get(g.ticket_data["p"])
    if platform is None:
        abort(403, description="This site no longer takes workers from that platform. Please contact the requester.")
    try:
        out = platform.completion(_arrival(), local_assignment_id=local_assignment_id, answer={"stored": "1"})
    except PlatformError as e:
        abort(409, description=str(e))
    if out["kind"] == "redirect":
        return redirect(out["url"], 303)
    return render_template("worker/handoff.html", url=out["url"], fields=out["fields"])
