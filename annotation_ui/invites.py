"""Self-hosted invites: issue (recorded), list, revoke, and the revocation check on every worker request.

An invite link's token carries its invite id, signed (``platforms.selfhosted``).
Issuing one through the app (``python -m annotation_ui invite``, the admin's
Invite page) records it in the ``invites`` table with its expiry. Revoking sets
``revoked_at``; a token whose id is revoked no longer gets a worker in, and the
tickets already made from it stop working too, within ``INVITE_REVOCATION_CHECK_S``
in every app process (each keeps the revoked ids for that long). A revocation
of an id the table does not know (a link made elsewhere with the app's secret)
is recorded all the same. A new ``SECRET_KEY`` revokes every invite at once.
"""

from __future__ import annotations

import datetime as dt
import threading
import time

import sqlalchemy as sa
from flask import current_app
from sqlalchemy.orm import Session

from . import db
from .models import Invite, utcnow
from .platforms.selfhosted import check_worker_id, invite_url, new_invite_id

_LOCK = threading.Lock()


def issue(s: Session, base_url: str, worker_id: str, *, max_age_s: int | None = None,
          note: str | None = None) -> tuple[str, str]:
    """Record a new invite for ``worker_id`` and return ``(invite id, link)``. The caller commits."""
    check_worker_id(worker_id)
    cfg = current_app.config
    age = int(max_age_s or cfg["INVITE_MAX_AGE_S"])
    iid = new_invite_id()
    link = invite_url(base_url, worker_id, cfg["SECRET_KEY"], max_age_s=age, invite_id=iid)
    now = utcnow()
    s.add(Invite(id=iid, worker_id=worker_id, created_at=now, expires_at=now + dt.timedelta(seconds=age),
                 note=(note or None)))
    return iid, link


def revoke(s: Session, *, invite_id: str | None = None, worker_id: str | None = None) -> int:
    """Revoke one invite by id, or every recorded invite of a worker; return how many. Commits."""
    now = utcnow()
    db.begin_write(s)
    if invite_id is not None:
        row = s.get(Invite, invite_id)
        if row is None:  # a link made with the secret but not recorded: remember it as revoked
            s.add(Invite(id=invite_id, worker_id=worker_id or "?", created_at=now, revoked_at=now,
                         note="revoked without a record of its issue"))
            n = 1
        else:
            n = 0 if row.revoked_at is not None else 1
            row.revoked_at = row.revoked_at or now
    else:
        n = s.execute(sa.update(Invite).where(Invite.worker_id == worker_id, Invite.revoked_at.is_(None))
                      .values(revoked_at=now).execution_options(synchronize_session=False)).rowcount
    s.commit()
    current_app.extensions.pop("t2n_revoked_invites", None)
    return n


def recent(s: Session, limit: int = 200) -> list[Invite]:
    return list(s.scalars(sa.select(Invite).order_by(Invite.created_at.desc()).limit(limit)))


def is_revoked(invite_id: str | None) -> bool:
    """Is this invite revoked? The revoked ids are read at most every ``INVITE_REVOCATION_CHECK_S`` per process."""
    if not invite_id:
        return False
    ext = current_app.extensions
    max_age = float(current_app.config["INVITE_REVOCATION_CHECK_S"])
    now = time.monotonic()
    held = ext.get("t2n_revoked_invites")
    if held is None or now - held[0] > max_age:
        with _LOCK:
            held = ext.get("t2n_revoked_invites")
            if held is None or now - held[0] > max_age:
                with db.engine().connect() as conn:
                    ids = frozenset(conn.execute(sa.select(Invite.id).where(Invite.revoked_at.is_not(None))).scalars())
                held = ext["t2n_revoked_invites"] = (now, ids)
    return invite_id in held[1]
