"""The task forms the worker's pages share: the route description (shown and read) and the ranking choice.

The description form serves the describe task (``worker.py``) and the
qualification's route part (``qualification.py``); the on-screen ranking choice
(left, right, tie) is mapped to the pair's a / b for both the ranking task and
the gold pairs. What the worker typed is checked as ``quality.clean`` leaves it,
which is what is stored, and re-shown raw (never stored) so nothing is lost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from flask import current_app, g, render_template, request, url_for

from . import db, quality
from .inputs import clamp_int
from .models import Region

#: The ranking page's three answers.
CHOICES = ("left", "right", "tie")


@dataclass(frozen=True)
class FormState:
    """What a form page shows besides its item: where it posts, its token, what was typed, what is wrong."""

    action: str | None = None
    csrf: str | None = None
    values: dict | None = None
    errors: dict | None = None
    error: str | None = None


def street_patterns(region: str):
    """The region's street-name patterns (``quality.street_name_patterns``), built once per process."""
    cache = current_app.extensions.setdefault("t2n_street_patterns", {})
    if region not in cache:
        reg = db.session().get(Region, region)
        cache[region] = quality.street_name_patterns(reg.street_names if reg else [])
    return cache[region]


# -- ranking ------------------------------------------------------------------------
def served_left(item) -> str:
    """Which image of the pair (``a`` or ``b``) the page shows on the left."""
    left = item.payload.get("left")
    return left if left in ("a", "b") else "a"


def winner(choice: str, served_left: str) -> str:
    """Map the worker's on-screen choice (left / right / tie) to the pair's a / b / tie."""
    return {"left": served_left, "right": "b" if served_left == "a" else "a", "tie": "tie"}[choice]


def rank_answer(choice: str, served_left: str) -> dict:
    """The stored answer of a ranking post."""
    return {"winner": winner(choice, served_left), "choice": choice, "served_left": served_left,
            "client_ms": clamp_int(request.form.get("client_ms"), None, hi=86_400_000)}


# -- the route description ------------------------------------------------------------
def _describe_fields(n: int) -> list[tuple[str, str, str]]:
    out = []
    for k in range(1, n + 1):
        direction = quality.clean(request.form.get(f"direction_{k}"))
        out.append((f"direction_{k}", f"the directions for part {k}", direction))
        out.append((f"landmark_{k}", f"landmark {k}", quality.clean(request.form.get(f"landmark_{k}"))))
    return out


def read_describe(item) -> tuple[dict, dict, dict]:
    """Return (values to re-show, errors, answer) for a posted description form."""
    cfg = current_app.config
    n = len(item.payload["sub_routes"])
    last = len(item.payload["steps"]) - 1
    fields = _describe_fields(n)
    # What is checked (quality.clean: NFC, no tabs or CRs, trimmed) is what is stored.
    checked = {name: text for name, _, text in fields}
    values: dict[str, Any] = dict(checked)
    visited = clamp_int(request.form.get("visited_max"), 0, hi=last)
    values["visited_max"] = visited
    # The counts so far travel back with a form that comes back for corrections.
    values["keystrokes"] = clamp_int(request.form.get("keystrokes"), 0, hi=10**7)
    values["paste_events"] = clamp_int(request.form.get("paste_events"), 0, hi=10**6)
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
              "visited_max": visited, "client_ms": clamp_int(request.form.get("client_ms"), None, hi=86_400_000)}
    return values, errors, answer


def typing_counts() -> tuple[int | None, int | None]:
    """The posted keystroke and paste counts (None when the page sent none)."""
    return (clamp_int(request.form.get("keystrokes"), None, hi=10**7),
            clamp_int(request.form.get("paste_events"), None, hi=10**6))


def render_describe(item, mode: str, form: FormState = FormState(), *, assignment=None, status: int = 200,
                    draft_key: str | None = None):
    """Render the route-description page of ``item`` (``mode``: task, qual, preview or lost)."""
    p = item.payload
    n = len(p["sub_routes"])
    values = form.values or {}
    cfg = current_app.config
    route = {"route_id": p.get("route_id"), "steps": p["steps"], "sub_routes": p["sub_routes"],
             "landmarks": p["landmarks"], "basemap": p.get("basemap") or [], "region": p.get("region") or item.region}
    heartbeat = None
    if assignment is not None:
        heartbeat = url_for("api.heartbeat", ticket=g.ticket, aid=assignment.id)
    return render_template(
        "worker/describe.html", item=item, p=p, n=n, route=route, mode=mode, form_action=form.action, csrf=form.csrf,
        values=values, errors=form.errors or {}, error=form.error, assignment=assignment, heartbeat=heartbeat,
        draft_key=draft_key or (f"t2n-draft-{assignment.id}" if assignment is not None else None),
        visited_max=clamp_int(values.get("visited_max"), 0, hi=len(p["steps"]) - 1) or 0,
        media_base=url_for("media.image", region=route["region"], relpath="x")[:-1],
        tile_url=cfg.get("TILE_URL") or "", tile_attribution=cfg.get("TILE_ATTRIBUTION") or "",
        max_chars=int(cfg["TEXT_MAX_CHARS"])), status
