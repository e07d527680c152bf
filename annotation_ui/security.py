"""Worker tickets, CSRF tokens, admin authentication and the security headers.

- A *ticket* is a signed, expiring token naming a verified worker and their
  platform arrival. It travels in the worker URLs (``/w/<ticket>/...``) rather
  than in a cookie, because MTurk frames the task and browsers drop
  third-party cookies in frames. A worker id in a URL parameter is never trusted.
- A *CSRF token* is signed over (purpose, assignment or attempt id, worker), so a
  token taken from one task cannot post to another.
- Admin pages need a session login against ``ADMIN_PASSWORD`` (constant-time compare).
  The cookie names the account's session generation, kept in the database:
  sign-out or a new password ends every copy; an idle session ends by itself.
  Wrong passwords are throttled per account and per client address, in the
  database (so every gunicorn worker counts them), with a wait that doubles.
"""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
import hmac
import logging
import math
import os
import re
import secrets
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import sqlalchemy as sa
from flask import abort, current_app, g, has_request_context, redirect, request, session, url_for
from flask.sessions import NullSession, SecureCookieSessionInterface
from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer
from sqlalchemy.exc import IntegrityError

from . import db
from .models import AdminAccount, LoginThrottle

TICKET_SALT = "talk2nav.ticket.v1"
CSRF_SALT = "talk2nav.csrf.v1"
CSRF_MAX_AGE_S = 24 * 3600


class CSRFError(Exception):
    pass


def _ser(salt: str) -> URLSafeTimedSerializer:
    return URLSafeTimedSerializer(current_app.config["SECRET_KEY"], salt=salt)


def make_ticket(data: dict[str, Any]) -> str:
    return _ser(TICKET_SALT).dumps(data)


def read_ticket(ticket: str) -> dict[str, Any] | None:
    """Return the ticket's data, or None when it is forged or expired.

    Verified tickets are remembered (bounded) for the rest of their lifetime, so
    a worker's every request does not pay for the signature check again.
    """
    if not ticket or len(ticket) > 2048:
        return None
    max_age = current_app.config["TICKET_MAX_AGE_S"]
    cache = current_app.extensions.setdefault("t2n_tickets", {})
    hit = cache.get(ticket)
    now = time.time()
    if hit is not None and now - hit[1] <= max_age:
        return hit[0]
    try:
        data, ts = _ser(TICKET_SALT).loads(ticket, max_age=max_age, return_timestamp=True)
    except (BadSignature, SignatureExpired):
        return None
    if not (isinstance(data, dict) and isinstance(data.get("w"), str)):
        return None
    if len(cache) > 20_000:
        cache.clear()
    cache[ticket] = (data, ts.timestamp())
    return data


def csrf_token(purpose: str, bound_to: str, worker: str, **carried: Any) -> str:
    """Sign a token for this purpose, object and worker; ``carried`` values travel signed inside it."""
    return _ser(CSRF_SALT).dumps({**carried, "p": purpose, "b": bound_to, "w": worker})


def check_csrf(token: str | None, purpose: str, bound_to: str, worker: str) -> dict[str, Any]:
    """Return the token's data; raise ``CSRFError`` unless it was made for exactly this purpose, object and worker."""
    if not token or len(token) > 1024:
        raise CSRFError("missing")
    try:
        data = _ser(CSRF_SALT).loads(token, max_age=CSRF_MAX_AGE_S)
    except (BadSignature, SignatureExpired) as e:
        raise CSRFError("bad") from e
    want = {"p": purpose, "b": bound_to, "w": worker}
    if not isinstance(data, dict) or any(not hmac.compare_digest(str(data.get(k, "")), v) for k, v in want.items()):
        raise CSRFError("mismatch")
    return data


# -- admin --------------------------------------------------------------------------
#: The one admin account (the password is ADMIN_PASSWORD); rows are keyed by name so
#: more accounts can come without a migration.
ADMIN_ACCOUNT = "admin"


def admin_enabled() -> bool:
    return bool(current_app.config.get("ADMIN_PASSWORD"))


def check_admin_password(given: str | None) -> bool:
    want = current_app.config.get("ADMIN_PASSWORD") or ""
    if not want or given is None:
        return False
    return hmac.compare_digest(given.encode("utf-8"), want.encode("utf-8"))


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _password_fingerprint() -> str:
    key = str(current_app.config["SECRET_KEY"]).encode("utf-8")
    pw = str(current_app.config.get("ADMIN_PASSWORD") or "").encode("utf-8")
    return hmac.new(key, b"talk2nav.admin-password.v1\n" + pw, hashlib.sha256).hexdigest()[:64]


def admin_generation(s) -> int:
    """Return the admin account's session generation, moving it on when the password changed.

    Every admin session cookie names the generation it was issued under; one of an
    older generation is void. The row lives in the database, so every app process
    (every gunicorn worker) sees a sign-out or a new password at once.
    """
    fp = _password_fingerprint()
    for _ in range(3):
        row = s.get(AdminAccount, ADMIN_ACCOUNT, populate_existing=True)
        if row is not None and row.password_fingerprint == fp:
            return int(row.generation)
        db.begin_write(s)
        try:
            if row is None:
                s.add(AdminAccount(name=ADMIN_ACCOUNT, generation=1, password_fingerprint=fp, changed_at=_now()))
            else:  # ADMIN_PASSWORD changed: every session of the old password ends
                s.execute(sa.update(AdminAccount).where(AdminAccount.name == ADMIN_ACCOUNT,
                                                        AdminAccount.password_fingerprint == row.password_fingerprint)
                          .values(generation=AdminAccount.generation + 1, password_fingerprint=fp, changed_at=_now())
                          .execution_options(synchronize_session=False))
            s.commit()
        except IntegrityError:
            s.rollback()  # another process made the row first; read it again
    msg = "The admin_accounts row keeps changing under this process; is another app rotating ADMIN_PASSWORD?"
    raise RuntimeError(msg)


def end_admin_sessions(s) -> None:
    """Sign out every copy of every admin session cookie (moves the generation on)."""
    admin_generation(s)  # make sure the row exists
    db.begin_write(s)
    s.execute(sa.update(AdminAccount).where(AdminAccount.name == ADMIN_ACCOUNT)
              .values(generation=AdminAccount.generation + 1, changed_at=_now())
              .execution_options(synchronize_session=False))
    s.commit()


def start_admin_session(s) -> None:
    session.clear()
    session["admin"] = admin_generation(s)
    session["seen"] = int(time.time())
    session.permanent = False


def admin_signed_in() -> bool:
    """Return True when this request carries a live admin session (checked once per request).

    Live: signed by this app, of the account's current generation (not signed out,
    password unchanged since) and used within ``ADMIN_IDLE_TIMEOUT_S``.
    """
    if "t2n_admin" in g:
        return g.t2n_admin
    ok = False
    gen, seen = session.get("admin"), session.get("seen")
    if isinstance(gen, int) and not isinstance(gen, bool) and isinstance(seen, int):
        now = int(time.time())
        idle = int(current_app.config["ADMIN_IDLE_TIMEOUT_S"])
        if 0 <= now - seen <= idle and gen == admin_generation(db.session()):
            ok = True
            if now - seen >= 30:  # slide the idle window (re-issues the cookie at most every 30 s)
                session["seen"] = now
    if not ok and session.get("admin") is not None:
        session.clear()
    g.t2n_admin = ok
    return ok


# -- admin sign-in throttle -------------------------------------------------------------
def _throttle_policy(kind: str) -> tuple[int, int]:
    cfg = current_app.config
    if kind == "account":
        return int(cfg["ADMIN_LOGIN_FREE_FAILURES_PER_ACCOUNT"]), int(cfg["ADMIN_LOGIN_MAX_DELAY_PER_ACCOUNT_S"])
    return int(cfg["ADMIN_LOGIN_FREE_FAILURES_PER_ADDRESS"]), int(cfg["ADMIN_LOGIN_MAX_DELAY_PER_ADDRESS_S"])


def login_delay_s(kind: str, failures: int) -> int:
    """Seconds to wait after the ``failures``-th failure: none for the free ones, then 1, 2, 4, ... up to the cap."""
    free, cap = _throttle_policy(kind)
    if failures <= free:
        return 0
    return int(min(cap, 2 ** min(30, failures - free - 1)))


def _throttle_keys() -> list[tuple[str, str]]:
    # request.remote_addr is the real client behind a trusted proxy (annotation_ui.proxy).
    return [("account", f"account:{ADMIN_ACCOUNT}"), ("addr", f"addr:{(request.remote_addr or '?')[:120]}")]


def admin_login_wait_s(s) -> int:
    """Return the seconds this client must wait before the next admin sign-in is checked (0: now)."""
    keys = [k for _, k in _throttle_keys()]
    rows = s.execute(sa.select(LoginThrottle.next_allowed_at).where(LoginThrottle.key.in_(keys))).scalars().all()
    s.rollback()
    now = _now()
    waits = [(t - now).total_seconds() for t in rows]
    return max([0] + [int(math.ceil(w)) for w in waits if w > 0])


def record_admin_login_failure(s) -> None:
    """Count a wrong password for the account and for the client address; the waits grow with each."""
    now = _now()
    forget = now - dt.timedelta(seconds=int(current_app.config["ADMIN_LOGIN_FORGET_S"]))
    db.begin_write(s)
    for kind, key in _throttle_keys():
        row = s.get(LoginThrottle, key, populate_existing=True, with_for_update=True)
        n = 1 if row is None or row.last_failure_at < forget else row.failures + 1
        nxt = now + dt.timedelta(seconds=login_delay_s(kind, n))
        if row is None:
            s.add(LoginThrottle(key=key, failures=n, last_failure_at=now, next_allowed_at=nxt))
        else:
            row.failures, row.last_failure_at, row.next_allowed_at = n, now, nxt
    try:
        s.commit()
    except IntegrityError:
        s.rollback()  # a parallel failure made the row; that one counted


def clear_admin_login_failures(s) -> None:
    """A right password: forget this address's failures and the account's."""
    db.begin_write(s)
    s.execute(sa.delete(LoginThrottle).where(LoginThrottle.key.in_([k for _, k in _throttle_keys()])))
    s.commit()


def admin_csrf() -> str:
    if "admin_nonce" not in session:
        session["admin_nonce"] = secrets.token_urlsafe(16)
    return csrf_token("admin", session["admin_nonce"], "admin")


def check_admin_csrf() -> None:
    nonce = session.get("admin_nonce")
    if not nonce:
        raise CSRFError("missing")
    check_csrf(request.form.get("csrf_token") or request.headers.get("X-CSRF-Token"), "admin", nonce, "admin")


def admin_required(view):
    @functools.wraps(view)
    def wrapped(*args, **kwargs):
        if not admin_signed_in():
            if request.path.startswith("/api/"):
                abort(401)
            return redirect(url_for("admin.login", next=request.path))
        if request.method == "POST":
            try:
                check_admin_csrf()
            except CSRFError:
                abort(400, description="This form has expired. Please go back, reload the page and try again.")
        return view(*args, **kwargs)

    return wrapped


# -- sessions -----------------------------------------------------------------------
class _NoSession(NullSession):
    """The read-only empty session of a request that keeps no state (see ``AdminSessions``)."""

    def _fail(self, *args, **kwargs):
        msg = ("This request has no session: only /admin pages keep state in the session cookie "
               "(annotation_ui.security.AdminSessions). Worker state travels in the signed ticket.")
        raise RuntimeError(msg)

    __setitem__ = __delitem__ = clear = pop = popitem = update = setdefault = _fail


class AdminSessions(SecureCookieSessionInterface):
    """Flask's signed-cookie session, opened only where it can hold anything.

    Only the admin side keeps state in the session: the sign-in and its CSRF
    nonce. A request outside ``/admin`` that brings no session cookie (every
    crowd worker's request) gets an empty, read-only session instead of a
    freshly built signed one. An admin's browser sends the cookie, so the admin
    API and pages read the real session as before.
    """

    null_session_class = _NoSession

    def open_session(self, app, request):
        if not request.path.startswith("/admin") and self.get_cookie_name(app) not in request.cookies:
            return None  # Flask then uses null_session_class
        return super().open_session(app, request)

    def get_cookie_secure(self, app) -> bool:
        """``Secure`` on every HTTPS request (X-Forwarded-Proto behind a trusted proxy), or always by setting.

        The setting is ``SESSION_COOKIE_SECURE``.
        """
        return bool(app.config.get("SESSION_COOKIE_SECURE")) or (has_request_context() and request.is_secure)


# -- headers ------------------------------------------------------------------------
def content_security_policy(config, platforms=()) -> str:
    """Return the CSP: no inline script, only our own origin, framed only by the platforms in use.

    ``platforms`` are the configured :class:`~annotation_ui.platforms.base.CrowdPlatform`
    objects; each names the origins that may frame us and those its hand-off goes to.
    """
    ancestors = ["'self'"]
    form_action = ["'self'"]
    for p in platforms:
        ancestors += [o for o in p.frame_ancestors if o not in ancestors]
        form_action += [o for o in p.form_targets if o not in form_action]
    img = ["'self'", "data:", "blob:"]
    tile = config.get("TILE_URL")
    if tile:
        parts = urlsplit(tile.replace("{s}", "a"))
        if parts.scheme in ("https", "http") and parts.netloc:
            host = parts.netloc.replace("a.", "*.", 1) if "{s}" in tile else parts.netloc
            img.append(f"{parts.scheme}://{host}")
    return "; ".join([
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src " + " ".join(img),
        "connect-src 'self'",
        "font-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action " + " ".join(form_action),
        "frame-ancestors " + " ".join(ancestors),
    ])


def add_security_headers(response):
    cfg = current_app.config
    if "t2n_csp" not in current_app.extensions:
        platforms = current_app.extensions.get("t2n_platforms", {}).values()
        current_app.extensions["t2n_csp"] = content_security_policy(cfg, platforms)
    response.headers["Content-Security-Policy"] = current_app.extensions["t2n_csp"]
    response.headers["X-Content-Type-Options"] = "nosniff"
    # Worker URLs carry tickets: never leak them in a Referer.
    response.headers["Referrer-Policy"] = "no-referrer"
    response.headers["Cross-Origin-Opener-Policy"] = "same-origin"
    if not request.path.startswith(("/static/", "/media/")):
        response.headers["Cache-Control"] = "no-store"
    if request.is_secure:  # HTTPS, directly or as a trusted proxy says (annotation_ui.proxy)
        hsts = current_app.extensions.get("t2n_hsts")
        if hsts is None:
            age = int(cfg.get("HSTS_MAX_AGE_S") or 0)
            hsts = current_app.extensions["t2n_hsts"] = f"max-age={age}" if age > 0 else ""
        if hsts:
            response.headers["Strict-Transport-Security"] = hsts
    return response


# -- logs ---------------------------------------------------------------------------
# Bearer secrets that travel in URLs: the worker ticket (/w/<ticket>/..., also under
# /api/w/<ticket>/..., or percent-encoded in a parameter) and the self-hosted
# invite token (?token=<token>).
_TICKET_IN_PATH = re.compile(r"(/w/|%2[Ff]w%2[Ff])[^/?#&%\s\"']+")
_TOKEN_IN_QUERY = re.compile(r"((?:^|[?&;])token=)[^&#\s\"']+")


def redact_url(path_or_url: str) -> str:
    """Return ``path_or_url`` with worker tickets and invite tokens replaced by ``<redacted>``.

    For logs: takes a path, a full URL, a query string or a whole request line
    (``GET /w/<ticket>/next/rank?x=1 HTTP/1.1``) and keeps everything else as it is::

        /w/eyJ3Ijo.../task/17  ->  /w/<redacted>/task/17
        /?token=abc&x=1       ->  /?token=<redacted>&x=1
    """
    if not isinstance(path_or_url, str):
        return path_or_url
    if "w/" in path_or_url or "w%2" in path_or_url:
        path_or_url = _TICKET_IN_PATH.sub(r"\1<redacted>", path_or_url)
    if "token=" in path_or_url:
        path_or_url = _TOKEN_IN_QUERY.sub(r"\1<redacted>", path_or_url)
    return path_or_url


class _RedactURLFilter(logging.Filter):
    """A logging filter that passes every record, with bearer secrets in its message and arguments redacted.

    ``serve`` puts it on werkzeug's request logger (``"GET /w/<ticket>/ HTTP/1.1" 200``).
    """

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact_url(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(redact_url(a) if isinstance(a, str) else a for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: redact_url(v) if isinstance(v, str) else v for k, v in record.args.items()}
        return True


redact_url_filter = _RedactURLFilter()


# -- the secret key -----------------------------------------------------------------
def write_secret_key(instance: str | Path) -> Path:
    """Write a new random secret key to ``<instance>/secret_key`` (mode 600, atomically); return its path."""
    instance = Path(instance)
    instance.mkdir(parents=True, exist_ok=True)
    path = instance / "secret_key"
    tmp = instance / f".secret_key.{os.getpid()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_urlsafe(48))
    os.replace(tmp, path)
    return path


def secret_key_from_instance(instance: Path) -> str:
    """Read the instance's secret key file, creating it (mode 600) the first time."""
    path = instance / "secret_key"
    instance.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        pass
    else:
        with os.fdopen(fd, "w") as fh:
            fh.write(secrets.token_urlsafe(48))
    key = path.read_text().strip()
    if not key:
        msg = f"{str(path)!r} is empty; delete it so a new secret key is made, or set SECRET_KEY."
        raise RuntimeError(msg)
    return key
