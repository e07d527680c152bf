"""Reconcile stored answers with what the crowd platform says happened.

A worker's identity on a task page comes from URL parameters, which anyone can
type. The platform's own records are the check: after a study or a HIT, compare
every stored submission with the platform's submissions.

- ``matched``: the platform has the session/assignment, with the same worker.
- a *mismatch* (``participant_mismatch`` on Prolific, ``worker_mismatch`` on
  MTurk): the platform names another worker, so the local worker id was forged;
- ``not_on_prolific`` / ``not_on_mturk``: the platform has no such submission
  (forged, returned, or the worker never finished on the platform);
- ``not_local``: the platform has a finished submission with no stored answer
  (a lost answer, or a worker who never reached our completion step).

Submissions in the first two problem groups are flagged (``signals["platform"]``
names the outcome), so they join the admin review queue; nothing is approved or
rejected automatically. ``python -m annotation_ui reconcile`` runs it.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol

import sqlalchemy as sa
from sqlalchemy.orm import Session

from .models import Assignment, Submission, Worker

log = logging.getLogger(__name__)

#: Outcome groups that mean a stored submission does not hold up, per platform.
PROBLEMS = {"prolific": ("participant_mismatch", "not_on_prolific"), "mturk": ("worker_mismatch", "not_on_mturk")}


class Reconciler(Protocol):
    def reconcile(self, task_id: Any, local: dict[str, str]) -> dict[str, list[str]]: ...


def local_answers(s: Session, platform: str, task_ids: list[str] | None = None) -> dict[str, tuple[int, str]]:
    """Return stored answers of ``platform``: external assignment id -> (submission id, platform worker id)."""
    q = (sa.select(Assignment.external_assignment_id, Submission.id, Worker.external_id)
         .join(Submission, Submission.assignment_id == Assignment.id)
         .join(Worker, Worker.id == Submission.worker_id)
         .where(Submission.platform == platform, Assignment.external_assignment_id.is_not(None)))
    if task_ids:
        q = q.where(Assignment.external_task_id.in_(task_ids))
    return {ext: (sid, wid) for ext, sid, wid in s.execute(q)}


def task_ids_of(s: Session, platform: str) -> list[str]:
    """Return every study (Prolific) or HIT (MTurk) id that stored answers of ``platform`` came from."""
    q = (sa.select(Assignment.external_task_id).distinct()
         .join(Submission, Submission.assignment_id == Assignment.id)
         .where(Submission.platform == platform, Assignment.external_task_id.is_not(None)))
    return sorted(s.scalars(q))


def reconcile(s: Session, platform: str, client: Reconciler, task_ids: list[str]) -> dict[str, list[str]]:
    """Compare stored answers of ``task_ids`` with the platform's; flag those that do not hold up.

    ``client`` is a :class:`~annotation_ui.platforms.prolific.ProlificClient` (one study id per
    call) or an :class:`~annotation_ui.platforms.mturk.MTurkRequester` (all HIT ids at once).
    Returns the outcome groups, summed over the tasks. The caller commits.
    """
    if platform not in PROBLEMS:
        msg = f"Reconciling needs platform 'prolific' or 'mturk', got {platform!r}."
        raise ValueError(msg)
    if not task_ids:
        msg = f"No {platform} study or HIT ids to reconcile: no stored answer came from {platform}."
        raise ValueError(msg)
    local = local_answers(s, platform, task_ids)
    if platform == "prolific":
        out: dict[str, list[str]] = {}
        for study in task_ids:
            mine = {ext: wid for ext, (sid, wid) in local_answers(s, platform, [study]).items()}
            for k, v in client.reconcile(study, mine).items():
                out.setdefault(k, []).extend(v)
    else:
        out = client.reconcile(task_ids, {ext: wid for ext, (sid, wid) in local.items()})
    flagged = 0
    for outcome in PROBLEMS[platform]:
        for ext in out.get(outcome, []):
            sub = s.get(Submission, local[ext][0])
            sig = dict(sub.signals or {})
            sig["platform"], sig["flagged"] = outcome, True
            sub.signals = sig  # a new dict, so the JSON column is written
            flagged += 1
    log.info("Reconciled %s stored %s answers with %s task(s): %s matched, %s flagged, "
             "%s on %s without a stored answer",
             f"{len(local):,}", platform, f"{len(task_ids):,}", f"{len(out.get('matched', [])):,}", f"{flagged:,}",
             f"{len(out.get('not_local', [])):,}", platform)
    return out
