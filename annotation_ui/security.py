"""Worker tickets, CSRF tokens, admin authentication and the security headers.

- A *ticket* is a signed, expiring token naming a verified worker and their
  platform arrival. It travels in the worker URLs (``/w/<ticket>/...``) rather
  than in a cookie, because MTurk frames the task and browsers drop
  third-party cookies in frames. A worker id in a URL parameter is never trusted.
- A *CSRF token* is signed over (purpose, assignment or attempt id, worker), so a
  token taken from one task cannot post to another.
- Admin pages need a session login against ``ADMIN_PASSWORD`` (constant-time compare).
"""

from __future__ import annotations

import functools
import hmac
import secrets
import time
from typing import Any

from flask import abort, current_app, redirect, request, session, url_for
from flask.sessions import NullSession, SecureCookieSessionInterface
from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer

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
    """Return the token's data, or raise ``CSRFError`` unless it was made for exactly this purpose, object and worker."""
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
def admin_enabled() -> bool:
    return bool(current_app.config.get("ADMIN_PASSWORD"))


def check_admin_password(given: str | None) -> bool:
    want = current_app.config.get("ADMIN_PASSWORD") or ""
    if not want or given is None:
        return False
    return hmac.compare_digest(given.encode("utf-8"), want.encode("utf-8"))


def _login_failures() -> tuple[dict, str, float, float]:
    book = current_app.extensions.setdefault("t2n_login_failures", {})
    window = float(current_app.config["ADMIN_LOGIN_WINDOW_S"])
    now = time.monotonic()
    key = request.remote_addr or "?"
    # Drop what left the window, so the book stays small.
    for k in [k for k, times in book.items() if not times or now - times[-1] > window]:
        del book[k]
    return book, key, now, window


def admin_login_wait_s() -> int:
    """Return the seconds this client must wait before another admin sign-in (0: may try now)."""
    book, key, now, window = _login_failures()
    recent = [t for t in book.get(key, []) if now - t <= window]
    if len(recent) < int(current_app.config["ADMIN_LOGIN_MAX_FAILURES"]):
        return 0
    return max(1, int(window - (now - recent[0]) + 0.999))


def record_admin_login_failure() -> None:
    book, key, now, window = _login_failures()
    times = [t for t in book.get(key, []) if now - t <= window]
    times.append(now)
    book[key] = times[-int(current_app.config["ADMIN_LOGIN_MAX_FAILURES"]):]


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
        if not session.get("admin"):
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
        from urllib.parse import urlsplit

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
    return response
