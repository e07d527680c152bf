"""The follow task: a worker reads an instruction and walks it through the street view.

This is the paper's "Human" row (section 5, Table 3: SPL 61.1, navigation error
124.5 m): a person sees the instruction and the start view, moves with the same
nine actions as the models (``navigation.py``: eight moves at ``i * 45`` degrees
relative to their heading, and stop) and stops where they think the route ends.
The walk is scored with the models' metrics when it is stored, and it validates
the description: descriptions whose followers mostly fail are flagged for review.

Every move is checked on the server: the page says which action, the server
computes the next node from the graph, logs the step (``FollowStep``: action,
from/to node, headings, length, client and server time) and answers with what
the worker now sees. The page never learns the route, the map or the node ids:
the view is served by step number, already turned to face the walker's heading,
from the node's panorama (``imagery.py``). Where the panos stage wrote the
environment graph the walk is on it, as the models' is: every node has its
panorama and one move goes to the next one (``navigation.py``). The walk stops
by itself when its length reaches ``FOLLOW_BUDGET`` times the route's (the paper's 130%).

URLs are ``/w/<ticket>/follow/...``: ``bp`` is a child of the ticket blueprint
(``tickets.bp``), with the same ticket, worker, qualification, CSRF (bound to
the assignment) and platforms. MTurk's preview shows the start view from
``preview_bp`` (``/follow/preview/...``), with no ticket.
"""

from __future__ import annotations

import datetime as dt
import functools
import io
import math
from dataclasses import dataclass

import numpy as np
import sqlalchemy as sa
from flask import Blueprint, Response, abort, current_app, g, redirect, render_template, request, url_for
from jinja2.utils import htmlsafe_json_dumps
from sqlalchemy.exc import IntegrityError

from . import allocation, db, importer, qualification, quality, security, tickets
from .imagery import region_imagery
from .inputs import clamp_int
from .models import Assignment, FollowStep, Item, Submission, Worker, utcnow
from .navigation import ACTION_NAMES, STOP, GraphMissingError, human_row, region_graph, sector_of

bp = Blueprint("follow", __name__, url_prefix="/follow")
# Under the ticket blueprint: /w/<ticket>/follow/..., its ticket checked and its worker loaded per request.
tickets.bp.register_blueprint(bp)
preview_bp = Blueprint("follow_preview", __name__)

VIEW_W, VIEW_H = 640, 320  # the page's canvas
_LOST = ("Your time for this task ran out and it was given to another worker, so this walk could not be saved. "
         "Thank you for your work; please take another task.")


# -- the walk so far ---------------------------------------------------------------------
@dataclass
class Walk:
    """Where a worker stands after the steps of the current lease."""

    node: int
    heading: float
    walked_m: float
    steps: list[FollowStep]
    budget_m: float
    max_steps: int
    gold: list[int]
    start_heading: float
    # The number of moves when ``steps`` was not loaded (a step's running state, ``_step_walk``).
    moves_n: int | None = None

    @property
    def n(self) -> int:
        return len(self.steps) if self.moves_n is None else self.moves_n

    def position(self, k: int) -> tuple[int, float]:
        """Node and heading after ``k`` steps (0 = the start)."""
        if k == 0:
            return self.gold[0], self.start_heading
        st = self.steps[k - 1]
        return st.to_node, st.heading_after


def _payload(a: Assignment) -> dict:
    return a.item.payload


def _walk(a: Assignment, steps: list[FollowStep]) -> Walk:
    moves = [st for st in steps if st.action != STOP]
    last = (moves[-1].to_node, moves[-1].heading_after) if moves else None
    return _walk_of(_payload(a), moves, last, sum(st.length_m for st in moves))


def _walk_of(p: dict, moves: list[FollowStep], last: tuple[int, float] | None, walked_m: float, *,
             moves_n: int | None = None) -> Walk:
    """The walk of item payload ``p`` after ``moves`` (or ``moves_n`` of them), ``last`` the last (node, heading)."""
    cfg = current_app.config
    gold = [int(x) for x in p["gold"]]
    node, heading = last if last is not None else (gold[0], float(p["start_heading"]))
    return Walk(node=node, heading=heading, walked_m=walked_m, steps=moves,
                budget_m=round(float(cfg["FOLLOW_BUDGET"]) * float(p["gold_length_m"]), 1),
                max_steps=int(math.ceil(float(cfg["FOLLOW_MAX_STEPS_FACTOR"]) * (len(gold) - 1))) + 20, gold=gold,
                start_heading=float(p["start_heading"]), moves_n=moves_n)


def _steps(s, a: Assignment) -> list[FollowStep]:
    return list(s.scalars(sa.select(FollowStep).where(FollowStep.assignment_id == a.id,
                                                      FollowStep.lease_no == a.lease_count).order_by(FollowStep.n)))


def _graph(region: str):
    try:
        return region_graph(current_app.config["DATA_DIR"], region)
    except GraphMissingError as e:
        abort(503, description=f"This task cannot be shown right now: {e}")


def _state(region: str, walk: Walk, *, view_url: str | None) -> dict:
    """What the page needs after ``walk.n`` steps: the view, the roads, the budget. No node ids, no route."""
    graph = _graph(region)
    img = region_imagery(current_app.config["DATA_DIR"], region).image_for(walk.node, walk.heading)
    roads = sorted(round((b - walk.heading) % 360.0, 1) for _, b in graph.roads(walk.node))
    return {
        "step_no": walk.n, "walked_m": round(walk.walked_m, 1), "budget_m": walk.budget_m,
        "steps_left": max(0, walk.max_steps - walk.n), "image": view_url if img is not None else None,
        "roads": roads, "road_sectors": sorted({sector_of(r) for r in roads}),
        "moves": [{"action": m["action"], "rel_deg": m["rel_deg"]} for m in graph.moves(walk.node, walk.heading)],
        "done": False,
    }


def _json(obj, status: int = 200) -> Response:
    return Response(htmlsafe_json_dumps(obj), status=status, mimetype="application/json")


def _wants_json() -> bool:
    return "application/json" in (request.headers.get("Accept") or "")


def _own(aid: str) -> Assignment:
    a = db.session().get(Assignment, aid) if isinstance(aid, str) and len(aid) <= 32 else None
    if a is None or a.worker_id != g.worker.id or a.kind != "follow" or not tickets.bound_to_this_arrival(a):
        abort(404, description="There is no such task for you. It may have been given to another worker.")
    return a


def _knows_route(a: Assignment, describe_item: int | None) -> bool:
    """Did this worker write this description, or hold or do the route's describe task? Then they may not follow it."""
    if g.worker.id == _payload(a).get("describer"):
        return True
    return describe_item is not None and importer.holds_or_did(db.session(), describe_item, g.worker.id)


# -- pages -------------------------------------------------------------------------------
@bp.get("/next")
def next_follow():
    tickets.not_blocked()
    s = db.session()
    w = g.worker
    if w.qualified_at is None and qualification.needs_qualification(s):
        return redirect(url_for("worker.home"), 303)
    for _ in range(20):
        a = allocation.claim(s, w.id, "follow", lease_s=allocation.lease_seconds(current_app.config, "follow"),
                             platform=tickets.platform_session())
        if a is None:
            break
        describe_item = importer.describe_item_id(s, a.item.region, _payload(a)["route_id"])
        if not _knows_route(a, describe_item):
            if describe_item is not None:  # following shows the route: never describe it afterwards
                db.begin_write(s)
                importer.exclude_worker(s, describe_item, w.id, kind="describe")
                s.commit()
            return redirect(url_for("worker.follow.task", aid=a.id), 303)
        # A description of a route this worker described after the item was made: keep them off it.
        allocation.give_back(s, a.id, w.id)
        db.begin_write(s)
        importer.exclude_worker(s, a.item_id, w.id)
        s.commit()
    return render_template("worker/message.html", title="No tasks left",
                           message="There are no more directions to follow for you right now. Thank you!",
                           home=True), 200


@bp.get("/<aid>")
def task(aid: str):
    tickets.not_blocked()
    s = db.session()
    a = _own(aid)
    if a.status == "submitted":
        return redirect(url_for("worker.follow.done", aid=a.id), 303)
    allocation.mark_served(s, a)  # time on task starts (each step reads it back from the row)
    walk = _walk(a, _steps(s, a))
    state = _state(a.item.region, walk, view_url=url_for("worker.follow.view", aid=a.id, n=walk.n))
    s.rollback()
    return _render(a.item, walk, state, mode="task", assignment=a,
                   csrf=security.csrf_token("task", a.id, g.worker.id))


def _render(item: Item, walk: Walk, state: dict, *, mode: str, assignment=None, csrf=None, status=200):
    p = item.payload
    cfg = current_app.config
    return render_template(
        "follow/follow.html", mode=mode, parts=p.get("parts") or [], instruction=p.get("instruction") or "",
        state=state, csrf=csrf, assignment=assignment, budget_m=walk.budget_m,
        budget_pct=round(100 * float(cfg["FOLLOW_BUDGET"])), success_m=float(cfg["FOLLOW_SUCCESS_M"]),
        step_url=url_for("worker.follow.step", aid=assignment.id) if assignment is not None else None,
        heartbeat=url_for("api.heartbeat", ticket=g.ticket, aid=assignment.id) if assignment is not None else None,
        view_w=VIEW_W, view_h=VIEW_H), status


def preview_page():
    """MTurk preview: the first instruction and its start view; nothing is written, nothing can be sent."""
    s = db.session()
    item = s.scalar(sa.select(Item).where(Item.kind == "follow").order_by(Item.id).limit(1))
    if item is None:
        return render_template("worker/message.html", title="Preview",
                               message="There are no tasks to preview yet. Please check back later."), 200
    p = item.payload
    walk = Walk(node=int(p["gold"][0]), heading=float(p["start_heading"]), walked_m=0.0, steps=[],
                budget_m=round(float(current_app.config["FOLLOW_BUDGET"]) * float(p["gold_length_m"]), 1),
                max_steps=0, gold=[int(x) for x in p["gold"]], start_heading=float(p["start_heading"]))
    state = _state(item.region, walk, view_url=url_for("follow_preview.start_view", item_id=item.id))
    return _render(item, walk, state, mode="preview")


@preview_bp.get("/follow/preview/<int:item_id>.jpg")
def start_view(item_id: int):
    """The start view of a follow item for MTurk's preview (no login): served only while MTurk is in use."""
    if "mturk" not in current_app.extensions["t2n_platforms"]:
        abort(404, description="There is no such image.")
    item = db.session().get(Item, item_id)
    if item is None or item.kind != "follow":
        abort(404, description="There is no such image.")
    p = item.payload
    return _view_response(item.region, int(p["gold"][0]), float(p["start_heading"]))


@bp.get("/<aid>/view/<int:n>.jpg")
def view(aid: str, n: int):
    """The view after ``n`` steps of this walk (only steps already taken), turned to face the heading."""
    s = db.session()
    a = _own(aid)
    walk = _walk(a, _steps(s, a))
    s.rollback()
    if n > walk.n:
        abort(404, description="There is no such image.")
    node, heading = walk.position(n)
    return _view_response(a.item.region, node, heading)


def _view_response(region: str, node: int, heading: float) -> Response:
    data = view_jpeg(region, node, heading)
    if data is None:
        abort(404, description="There is no street view here.")
    return Response(data, mimetype="image/jpeg")


def view_jpeg(region: str, node: int, heading: float) -> bytes | None:
    """Return the node's panorama as JPEG, rolled so that its centre column faces ``heading``.

    A yaw is a horizontal roll of an equirectangular image: column ``c`` looks at
    ``centre + ((c + 0.5) / W - 0.5) * 360``, ``centre`` the panorama's yaw
    (``north_offset_deg``), so shifting by ``(heading - centre) / 360 * W``
    columns re-centres it. Serving it turned means the page never needs (or sees)
    which store an image came from.
    """
    from PIL import Image

    cfg = current_app.config
    imagery = region_imagery(cfg["DATA_DIR"], region)
    img = imagery.stored_image(node, heading) or imagery.cached_render(node)
    if img is not None:
        path, centre = imagery.panos / img.relpath, img.centre_deg
    elif imagery.can_render and cfg["FOLLOW_RENDER_ON_DEMAND"]:
        graph = _graph(region)
        try:
            path, centre = imagery.render(node, graph.lat[node], graph.lon[node]), 0.0
        except FileNotFoundError:
            return None
    else:
        return None
    try:
        with Image.open(path) as im:
            arr = np.asarray(im.convert("RGB"))
    except OSError:
        return None
    width = arr.shape[1]
    shift = int(round(((heading - centre) % 360.0) / 360.0 * width)) % width
    out = io.BytesIO()
    Image.fromarray(np.roll(arr, -shift, axis=1)).save(out, format="JPEG", quality=85)
    return out.getvalue()


# -- stepping ----------------------------------------------------------------------------
def _step_error(message: str, status: int):
    if _wants_json():
        return _json({"error": message, "status": status}, status)
    return render_template("worker/message.html", title="Could not move", message=message, home=True), status


@bp.post("/<aid>/step")
def step(aid: str):
    """Apply one action (0..7 move, 8 stop) for the walker; answer with the new state (JSON) or a redirect.

    A move costs two round trips: the read (``_load_for_step``: the worker, the
    lease, its item and the walk so far as a running state) and the write
    (``_store_step``); the lease's every step is read only when the walk ends.
    """
    tickets.not_blocked()
    t = _step_task(aid)
    if t is None or t.kind != "follow":
        return _step_error("There is no such task for you.", 404)
    try:
        security.check_csrf(request.form.get("csrf_token"), "task", t.id, g.worker.id)
    except security.CSRFError:
        if t.worker_id != g.worker.id:
            return _step_error("There is no such task for you.", 404)
        return _step_error("This page has expired or belongs to another task. Please reload it.", 400)
    if t.worker_id != g.worker.id:
        return _step_error(_LOST, 409)  # a valid token: this was theirs, and the lease went to someone else
    if t.status == "submitted":
        return _done_response(t)
    action = clamp_int(request.form.get("action"), None, lo=-1, hi=99)
    if action is None or not 0 <= action <= STOP:
        return _step_error("Please choose a direction to walk in, or stop.", 422)
    step_no = clamp_int(request.form.get("step_no"), -1, lo=-1, hi=10**6)
    client_ts = clamp_int(request.form.get("client_ts_ms"), None, hi=10**14)
    walk = t.walk
    if step_no != walk.n:
        # A replay, a double click or a second tab: apply nothing, show where the walker really is.
        return _state_response(t, walk, stale=True)
    if action == STOP:
        return _finish_walk(t, "worker", client_ts=client_ts)
    move = _graph(t.region).step(walk.node, walk.heading, action)
    if walk.walked_m + move.length_m > walk.budget_m + 1e-6:
        # As in navigation.env: a move past the budget is not made; the walk ends where it is.
        return _finish_walk(t, "budget", client_ts=client_ts, refused=action)
    now = utcnow()
    start = t.served_at or t.leased_at or now
    row = {"assignment_id": t.id, "lease_no": t.lease_count, "worker_id": g.worker.id, "n": walk.n, "action": action,
           "from_node": walk.node, "to_node": move.node, "heading_before": walk.heading,
           "heading_after": move.heading_deg, "length_m": move.length_m, "server_at": now,
           "t_s": round(max(0.0, (now - start).total_seconds()), 3), "client_ts_ms": client_ts}
    try:
        held = _store_step(row, expires=now + _lease())
    except IntegrityError:
        db.session().rollback()  # the same step number arrived twice at once: the other one counts
        _, again = _read_step(g.worker.id, t.id)
        return _state_response(t, (again or t).walk, stale=True)
    if not held:
        return _after_lost(t, walk)
    walk = _walk_of(t.payload, [], (move.node, move.heading_deg), walk.walked_m + move.length_m, moves_n=walk.n + 1)
    if walk.n >= walk.max_steps:
        return _finish_walk(t, "step_limit", client_ts=client_ts)
    return _state_response(t, walk)


# -- a step's read and write, one round trip each ----------------------------------------
_A, _I, _FS, _W = Assignment.__table__, Item.__table__, FollowStep.__table__, Worker.__table__
_STEP_COLUMNS = ("assignment_id", "lease_no", "worker_id", "n", "action", "from_node", "to_node", "heading_before",
                 "heading_after", "length_m", "server_at", "t_s", "client_ts_ms")


@dataclass(frozen=True)
class StepTask:
    """A follow assignment as a step reads it: the lease, its item, and its walk so far (``walk``, no steps loaded)."""

    id: str
    item_id: int
    kind: str
    status: str
    worker_id: str | None
    lease_count: int
    served_at: dt.datetime | None
    leased_at: dt.datetime | None
    region: str
    payload: dict
    walk: Walk


@functools.lru_cache(maxsize=None)
def _step_read() -> db.Direct:
    """The worker and (by id) an assignment, its item and its lease's walk so far, in one statement.

    The walk comes as a running state: how many moves, their metres, and the last
    one's node and heading (through the UNIQUE (assignment, lease, n) index), not
    every step again. A worker row with NULL task columns: no such assignment.
    """
    moves = sa.and_(_FS.c.assignment_id == _A.c.id, _FS.c.lease_no == _A.c.lease_count, _FS.c.action != STOP)
    last = sa.select(_FS.c.to_node).where(moves).order_by(_FS.c.n.desc()).limit(1)
    task = [c.label(f"t_{c.name}") for c in (_A.c.id, _A.c.item_id, _A.c.kind, _A.c.status, _A.c.worker_id,
                                             _A.c.lease_count, _A.c.served_at, _A.c.leased_at)]
    task += [_I.c.region.label("t_region"), _I.c.payload.label("t_payload"),
             sa.select(sa.func.count()).select_from(_FS).where(moves).scalar_subquery().label("t_moves"),
             # Floats as the driver reads them (float() below): a Float's result processor needs the column's type.
             sa.type_coerce(sa.select(sa.func.sum(_FS.c.length_m)).where(moves).scalar_subquery(),
                            sa.types.NullType()).label("t_walked_m"),
             last.scalar_subquery().label("t_node"),
             sa.type_coerce(last.with_only_columns(_FS.c.heading_after).scalar_subquery(),
                            sa.types.NullType()).label("t_heading")]
    return db.Direct(sa.select(_W, *task)
                     .select_from(_W.outerjoin(_A.join(_I, _I.c.id == _A.c.item_id), _A.c.id == sa.bindparam("aid")))
                     .where(_W.c.id == sa.bindparam("wid")))


def _read_step(worker_id: str, aid: str) -> tuple[allocation.WorkerRecord | None, StepTask | None]:
    """Read the worker and the step's task in one round trip (autocommit); (None, None) when there is no worker."""
    with db.autocommit(db.engine()) as conn:
        r = _step_read().first(conn, {"wid": worker_id, "aid": aid})
    if r is None:
        return None, None
    worker = allocation.WorkerRecord(**{c.name: r[c.name] for c in _W.c})
    if r["t_id"] is None:
        return worker, None
    p = r["t_payload"]
    last = (int(r["t_node"]), float(r["t_heading"])) if r["t_moves"] else None
    walk = _walk_of(p, [], last, float(r["t_walked_m"] or 0.0), moves_n=int(r["t_moves"]))
    return worker, StepTask(id=r["t_id"], item_id=r["t_item_id"], kind=r["t_kind"], status=r["t_status"],
                            worker_id=r["t_worker_id"], lease_count=r["t_lease_count"], served_at=r["t_served_at"],
                            leased_at=r["t_leased_at"], region=r["t_region"], payload=p, walk=walk)


@tickets.load_worker_with("worker.follow.step")
def _load_for_step(ticket: dict):
    """A step: the worker and its task in one round trip; the task is kept for the view (``g.t2n_step``)."""
    aid = (request.view_args or {}).get("aid")
    if not (isinstance(aid, str) and len(aid) <= 32):
        return None
    worker, t = _read_step(ticket["w"], aid)
    if worker is not None:
        g.t2n_step = (aid, t)
    return worker


def _step_task(aid: str) -> StepTask | None:
    """The step's task (read with the worker when the ticket was checked, else now); None when there is none."""
    if not isinstance(aid, str) or len(aid) > 32:
        return None
    pre = g.pop("t2n_step", None)
    if pre is not None and pre[0] == aid:
        return pre[1]
    return _read_step(g.worker.id, aid)[1]


@functools.lru_cache(maxsize=None)
def _step_write_pg() -> db.Direct:
    """PostgreSQL: extend the lease and insert the step in one statement (data-modifying CTEs).

    ``held`` extends the lease only while it is this worker's; the step is inserted
    only if it did. Run in autocommit it is its own transaction: no BEGIN and COMMIT
    round trips. A step number stored already fails it whole (``IntegrityError``).
    """
    held = (sa.update(_A).where(_A.c.id == sa.bindparam("p_assignment_id"),
                                _A.c.worker_id == sa.bindparam("p_worker_id"), _A.c.status == "leased")
            .values(lease_expires_at=sa.bindparam("p_expires", type_=_A.c.lease_expires_at.type))
            .returning(_A.c.id).cte("held"))
    row = sa.select(*[sa.bindparam(f"p_{c}", type_=_FS.c[c].type) for c in _STEP_COLUMNS]).select_from(held)
    ins = sa.insert(_FS).from_select(list(_STEP_COLUMNS), row).returning(_FS.c.id).cte("ins")
    return db.Direct(sa.select(sa.select(held.c.id).scalar_subquery().label("held"),
                               sa.select(ins.c.id).scalar_subquery().label("step_id")))


def _store_step(row: dict, *, expires: dt.datetime) -> bool:
    """Store a step with its lease's extension, only while the lease is the worker's; False when it is not.

    The two land together. PostgreSQL: one statement (``_step_write_pg``); SQLite: a
    write transaction (``db.begin_write``) with the UPDATE and the INSERT.
    """
    s = db.session()
    bind = s.get_bind()
    if bind.dialect.name == "postgresql" and not s.in_transaction():
        with db.autocommit(bind) as conn:
            got = _step_write_pg().first(conn, {**{f"p_{k}": v for k, v in row.items()}, "p_expires": expires})
        return got is not None and got["held"] is not None
    db.begin_write(s)
    held = s.execute(sa.update(Assignment).where(Assignment.id == row["assignment_id"],
                                                 Assignment.worker_id == row["worker_id"],
                                                 Assignment.status == "leased")
                     .values(lease_expires_at=expires)
                     .execution_options(synchronize_session=False))
    if held.rowcount != 1:
        s.rollback()
        return False
    s.add(FollowStep(**row))
    s.commit()
    return True


def _finish_walk(t: StepTask, stopped_by: str, **kw):
    """End the walk: the assignment and every step of its lease read as ``_finish`` needs them (once a walk)."""
    s = db.session()
    a = s.get(Assignment, t.id)
    if a is None:
        return _step_error("There is no such task for you.", 404)
    return _finish(a, _walk(a, _steps(s, a)), stopped_by, **kw)


def _lease() -> dt.timedelta:
    return dt.timedelta(seconds=int(current_app.config["LEASE_DESCRIBE_S"]))


def _after_lost(a: StepTask, walk: Walk):
    s = db.session()
    cur = s.get(Assignment, a.id, populate_existing=True)
    if cur is not None and cur.status == "submitted" and cur.worker_id == g.worker.id:
        return _done_response(cur)
    return _step_error(_LOST, 409)


def _state_response(a: StepTask, walk: Walk, *, stale: bool = False):
    if not _wants_json():
        return redirect(url_for("worker.follow.task", aid=a.id), 303)
    state = _state(a.region, walk, view_url=url_for("worker.follow.view", aid=a.id, n=walk.n))
    state["stale"] = stale
    db.session().rollback()
    return _json(state)


def _done_response(a: Assignment, stopped_by: str | None = None):
    if stopped_by is None:
        sub = db.session().scalar(sa.select(Submission).where(Submission.assignment_id == a.id))
        stopped_by = (sub.answer or {}).get("stopped_by") if sub is not None else None
    url = url_for("worker.follow.done", aid=a.id, why=stopped_by)
    if not _wants_json():
        return redirect(url, 303)
    msg = {"budget": "You have walked as far as this task allows, so the walk stopped here. It is saved.",
           "step_limit": "You have taken as many steps as this task allows, so the walk stopped here. It is saved."
           }.get(stopped_by or "", "Your walk is saved.")
    return _json({"done": True, "redirect": url, "stopped_by": stopped_by, "message": msg})


@bp.get("/<aid>/done")
def done(aid: str):
    a = _own(aid)
    if a.status != "submitted":
        return redirect(url_for("worker.follow.task", aid=a.id), 303)
    if g.ticket_data.get("p") == "mturk":
        return tickets.handoff(a.id)
    why = request.args.get("why") if request.args.get("why") in ("budget", "step_limit") else None
    return redirect(url_for("worker.home", done="follow", why=why), 303)


@bp.post("/<aid>/return")
def give_back(aid: str):
    a = _own(aid)
    tickets.check_token(request.form.get("csrf_token"), "task", a.id)
    allocation.give_back(db.session(), a.id, g.worker.id)
    return redirect(url_for("worker.home"), 303)


# -- finishing ---------------------------------------------------------------------------
def _finish(a: Assignment, walk: Walk, stopped_by: str, *, client_ts: int | None, refused: int | None = None):
    """Store the walk once (with its metrics and signals); update the description's followers."""
    s = db.session()
    cfg = current_app.config
    now = utcnow()
    start = a.served_at or a.leased_at or now
    t_stop = round(max(0.0, (now - start).total_seconds()), 3)
    if stopped_by == "worker":
        stop_row = FollowStep(assignment_id=a.id, lease_no=a.lease_count, worker_id=g.worker.id, n=walk.n,
                              action=STOP, from_node=walk.node, to_node=walk.node, heading_before=walk.heading,
                              heading_after=walk.heading, length_m=0.0, server_at=now, t_s=t_stop,
                              client_ts_ms=client_ts)
        db.begin_write(s)
        s.add(stop_row)
        try:
            s.commit()
        except IntegrityError:
            s.rollback()  # a second stop raced this one: whichever stores the answer, it is the same walk
    graph = _graph(a.item.region)
    imagery = region_imagery(cfg["DATA_DIR"], a.item.region)
    trajectory = [walk.gold[0]]
    for st in walk.steps:
        if st.to_node != trajectory[-1]:
            trajectory.append(st.to_node)
    metrics = {k: (round(v, 4) if isinstance(v, float) else v)
               for k, v in graph.score(walk.gold, trajectory, threshold_m=float(cfg["FOLLOW_SUCCESS_M"]),
                                       extra=float(cfg["FOLLOW_BUDGET"]) - 1.0).items()}

    def seen(node: int, heading: float) -> str | None:
        img = imagery.image_for(node, heading)
        return img.source if img is not None else None

    steps = [{"n": st.n, "action": st.action, "action_name": ACTION_NAMES[st.action], "from_node": st.from_node,
              "to_node": st.to_node, "heading_before": round(st.heading_before, 3),
              "heading_after": round(st.heading_after, 3), "length_m": round(st.length_m, 3), "t_s": st.t_s,
              "server_at": st.server_at.isoformat().replace("+00:00", "Z"),
              "client_ts_ms": st.client_ts_ms, "imagery": seen(st.to_node, st.heading_after)} for st in walk.steps]
    if stopped_by == "worker":
        steps.append({"n": walk.n, "action": STOP, "action_name": "stop", "from_node": walk.node, "to_node": walk.node,
                      "heading_before": round(walk.heading, 3), "heading_after": round(walk.heading, 3),
                      "length_m": 0.0, "t_s": t_stop, "server_at": now.isoformat().replace("+00:00", "Z"),
                      "client_ts_ms": client_ts, "imagery": seen(walk.node, walk.heading)})
    p = _payload(a)
    answer = {
        "stopped_by": stopped_by, "trajectory": trajectory, "actions": [st["action"] for st in steps],
        "steps": steps, "path_length_m": round(walk.walked_m, 3), "budget_m": walk.budget_m,
        "gold_length_m": float(p["gold_length_m"]), "start_imagery": seen(walk.gold[0], float(p["start_heading"])),
        "lease_no": a.lease_count, "metrics": metrics,
        # The move that would have gone past the budget (not made), when that ended the walk.
        "refused_action": refused, "refused_t_s": t_stop if refused is not None else None,
        "view_drags": clamp_int(request.form.get("view_drags"), None, hi=10**6),
    }
    time_s = max(0.0, (now - start).total_seconds())
    t = [st.t_s for st in walk.steps] + ([t_stop] if stopped_by == "worker" else [])
    # Earlier leases of this item by this worker that have steps: explored, given back, walked again.
    restarts = len(s.execute(sa.select(FollowStep.assignment_id, FollowStep.lease_no).distinct()
                             .join(Assignment, Assignment.id == FollowStep.assignment_id)
                             .where(Assignment.item_id == a.item_id, FollowStep.worker_id == g.worker.id,
                                    sa.or_(FollowStep.assignment_id != a.id,
                                           FollowStep.lease_no != a.lease_count))).all())
    signals = quality.follow_signals(time_s=time_s, step_gaps_s=[b - x for x, b in zip(t, t[1:])],
                                     fast_s=float(cfg["FAST_FOLLOW_S"]), fast_step_s=float(cfg["FAST_FOLLOW_STEP_S"]),
                                     restarts=restarts, view_drags=answer["view_drags"])
    signals["success"] = bool(metrics.get("success"))
    res = allocation.submit(s, a, g.worker, answer=answer, time_s=time_s, keystrokes=None, paste_events=None,
                            signals=signals, sampling=allocation.Sampling.from_config(cfg), now=now)
    if res.status == "lost":
        return _step_error(_LOST, 409)
    if res.status == "stored":
        update_followers(s, a.item_id)
    return _done_response(a, stopped_by if res.status == "stored" else None)


def update_followers(s, item_id: int) -> dict | None:
    """Recount the followers of a follow item's description; flag the description when most of them failed.

    Every walk made from the description counts (its full route and, from a
    release, its sub-routes), except rejected ones. The description's row is
    locked (``FOR UPDATE`` on PostgreSQL, the write lock on SQLite) while they are
    counted, so two walks stored at once both count. Returns the verdict, or None
    for items without a stored description (a release instruction made elsewhere).
    """
    item = s.get(Item, item_id)
    sid = (item.payload or {}).get("description_submission_id") if item is not None else None
    if not sid:
        return None
    db.begin_write(s)
    desc = s.execute(sa.select(Submission.id, Submission.signals, Submission.sampled)
                     .where(Submission.id == sid).with_for_update()).first()
    if desc is None:
        s.rollback()
        return None
    walks = [f for f in followers_of(s, s.get(Submission, sid)) if f["sub"].review != "rejected"]
    verdict = quality.followers_verdict([bool(f["m"].get("success")) for f in walks],
                                        min_followers=int(current_app.config["FOLLOW_FLAG_MIN_FOLLOWERS"]))
    sig = dict(desc.signals or {})
    sig["followers"] = verdict
    sig["followers_failed"] = verdict["failed"]
    if verdict["failed"]:
        sig["flagged"] = True
    s.execute(sa.update(Submission).where(Submission.id == desc.id)
              .values(signals=sig, sampled=bool(desc.sampled or verdict["failed"]))
              .execution_options(synchronize_session=False))
    s.commit()
    return verdict


def recount_all_followers(s, *, region: str | None = None) -> tuple[int, int]:
    """Recount the followers of every follow item's description; return (descriptions, flagged as failed)."""
    q = sa.select(Item.id).where(Item.kind == "follow").order_by(Item.id)
    if region:
        q = q.where(Item.region == region)
    n = failed = 0
    for item_id in list(s.scalars(q)):
        verdict = update_followers(s, item_id)
        if verdict is not None:
            n += 1
            failed += int(bool(verdict["failed"]))
    return n, failed


# -- for the other pages -----------------------------------------------------------------
def home_offer(s, w, now) -> dict | None:
    """The follow task's card on the worker's home page (None while no follow task was ever published)."""
    if s.scalar(sa.select(Assignment.id).where(Assignment.kind == "follow", Assignment.batch_id.is_not(None))
                .limit(1)) is None:
        return None
    held = allocation.active_lease(s, w.id, "follow", external_assignment_id=g.ticket_data.get("ea"))
    return {"n": allocation.items_remaining(s, w.id, "follow", now), "held": held,
            "pay": current_app.config["REWARD_FOLLOW_CENTS"],
            "return_csrf": security.csrf_token("task", held.id, w.id) if held is not None else None}


def followers_of(s, description: Submission) -> list[dict]:
    """The walks made from a stored description (for its review page), oldest first."""
    key = f"desc-{description.assignment_id}"
    rows = s.execute(sa.select(Submission, Item).join(Item, Item.id == Submission.item_id)
                     .where(Submission.kind == "follow", Item.kind == "follow", Item.region == description.item.region,
                            sa.or_(Item.key == key, Item.key.like(f"rel-%-{key}"),
                                   Item.key.like(f"rel-%-{key}/%")))
                     .order_by(Submission.id)).all()
    return [{"sub": sub, "item": item, "m": (sub.answer or {}).get("metrics") or {}} for sub, item in rows]


def walk_figure(s, sub: Submission) -> dict | None:
    """The ground truth and the walk in SVG coordinates (for the reviewer only; workers never see a map)."""
    item = sub.item
    try:
        graph = region_graph(current_app.config["DATA_DIR"], item.region)
    except GraphMissingError:
        return None
    gold = [int(x) for x in item.payload.get("gold") or []]
    walk = [int(x) for x in (sub.answer or {}).get("trajectory") or []]
    nodes = [n for n in gold + walk if graph.has_node(n)]
    if not nodes:
        return None
    lat = [graph.lat[n] for n in nodes]
    lon = [graph.lon[n] for n in nodes]
    k = math.cos(math.radians(sum(lat) / len(lat)))
    x0, x1, y0, y1 = min(lon) * k, max(lon) * k, min(lat), max(lat)
    size, pad = 300.0, 12.0
    scale = (size - 2 * pad) / max(x1 - x0, y1 - y0, 1e-9)

    def pts(seq):
        return " ".join(f"{pad + (graph.lon[n] * k - x0) * scale:.1f},{pad + (y1 - graph.lat[n]) * scale:.1f}"
                        for n in seq if graph.has_node(n))

    return {"size": size, "gold": pts(gold), "walk": pts(walk), "start": pts(gold[:1]).split(","),
            "goal": pts(gold[-1:]).split(","), "stop": pts(walk[-1:]).split(",") if walk else None}


def dashboard_follow(s) -> dict:
    """The dashboard's follow figures: the Human row (rejected walks left out) and the flagged descriptions."""
    # Only the JSON members it needs: a walk's answer carries its whole trajectory and
    # every step, which the database need not send for each of thousands of walks.
    rows = s.execute(sa.select(Submission.source, Submission.answer["metrics"], Item.payload["level"])
                     .join(Item, Item.id == Submission.item_id)
                     .where(Submission.kind == "follow", Submission.review != "rejected")).all()
    results = [{"source": src, "level": level, "metrics": metrics} for src, metrics, level in rows]
    failed = sum(1 for f in s.scalars(sa.select(Submission.signals["followers_failed"])
                                      .where(Submission.kind == "describe")) if f)
    return {"human_row": human_row(results), "followers_failed": failed,
            "budget_pct": round(100 * float(current_app.config["FOLLOW_BUDGET"])),
            "success_m": float(current_app.config["FOLLOW_SUCCESS_M"])}
