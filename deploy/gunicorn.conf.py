"""gunicorn settings for running a study behind nginx or Caddy (README: "Running a real study").

    gunicorn -c deploy/gunicorn.conf.py 'annotation_ui:create_app()'

The app's own settings come from the environment as always (DATABASE_URL,
SECRET_KEY, ADMIN_PASSWORD, TRUSTED_PROXIES, ...). These can be set here from the
environment too:

- ``GUNICORN_BIND``: where to listen (default ``127.0.0.1:8000``: only the proxy on
  this machine reaches it);
- ``GUNICORN_WORKERS``: worker processes (default 2 x CPUs + 1, at most 9);
- ``GUNICORN_ACCESS_LOG`` / ``GUNICORN_ERROR_LOG``: files, or ``-`` (the default:
  stdout / stderr, which systemd's journal keeps).

What it does beyond gunicorn's defaults:

- Before any worker starts, the master builds the app once: a bad setting stops
  gunicorn with one line naming it (``error: TRUSTED_PROXIES entry ...``), and the
  schema is migrated once, not by every worker at the same moment.
- SIGTERM (``systemctl stop``/``restart``) is graceful: workers finish the requests
  they are in for up to ``graceful_timeout`` seconds. Leases live in the database,
  so a worker's task survives a restart (or lapses back to the pool if it ran out
  meanwhile).
- Logs never hold bearer secrets: worker tickets and invite tokens in URLs are
  written ``/w/<redacted>/...`` and ``token=<redacted>`` (``RedactingLogger``, using
  ``annotation_ui.security.redact_url``), in the access log and the error log alike.
- No ``Server: gunicorn`` response header.
- gunicorn itself believes no ``X-Forwarded-*`` header (``forwarded_allow_ips``
  is empty): the app decides, from ``TRUSTED_PROXIES`` (``annotation_ui.proxy``),
  so there is one list of trusted proxies, not two that can disagree.
"""

from __future__ import annotations

import logging
import os
import sys

import sqlalchemy as sa
from flask.logging import default_handler
from gunicorn.glogging import Logger
from gunicorn.http import wsgi

from annotation_ui import create_app
from annotation_ui.platforms.base import PlatformConfigError
from annotation_ui.security import redact_url
from annotation_ui.settings import SettingsError


def _env_int(name: str, default: int, lo: int, hi: int) -> int:
    raw = os.environ.get(name, "").strip()
    if not raw:
        return default
    if not raw.isdigit() or not lo <= int(raw) <= hi:
        print(f"error: {name} must be a whole number from {lo} to {hi}, got {raw!r}.", file=sys.stderr)
        raise SystemExit(2)
    return int(raw)


# -- where and how many ---------------------------------------------------------------
bind = [os.environ.get("GUNICORN_BIND") or "127.0.0.1:8000"]
workers = _env_int("GUNICORN_WORKERS", min(9, 2 * (os.cpu_count() or 1) + 1), 1, 64)
# Sync workers: the proxy buffers slow clients, so a worker is busy only while the
# app works on a request.
worker_class = "sync"
proc_name = "talk2nav-crowd"
# The workers' heartbeat files in memory, not on a disk that may stall.
worker_tmp_dir = "/dev/shm" if os.path.isdir("/dev/shm") else None
# No control socket ($HOME/.gunicorn/gunicorn.ctl): systemd signals the master instead.
control_socket_disable = True

# -- time limits ----------------------------------------------------------------------
timeout = 60            # a worker stuck this long in one request is killed and replaced
graceful_timeout = 30   # after SIGTERM/SIGHUP, requests in flight get this long to finish
keepalive = 5           # seconds an idle connection from the proxy stays open

# -- the proxy in front ------------------------------------------------------------------
forwarded_allow_ips = ""     # see the module docstring: the app's TRUSTED_PROXIES decides
proxy_allow_ips = ""         # no PROXY protocol
limit_request_line = 8190    # long worker URLs (the ticket) and Prolific's parameters fit

# -- logs -----------------------------------------------------------------------------
accesslog = os.environ.get("GUNICORN_ACCESS_LOG") or "-"
errorlog = os.environ.get("GUNICORN_ERROR_LOG") or "-"
loglevel = "info"
# Combined log format plus the time taken; %(h)s is the real client behind a trusted proxy.
access_log_format = '%(h)s %(l)s %(u)s %(t)s "%(r)s" %(s)s %(b)s "%(f)s" "%(a)s" %(M)sms'


class RedactFilter(logging.Filter):
    """Rewrite a log record's message with ``redact_url`` (tickets and invite tokens out)."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # a broken record: leave it to the handler
            return True
        clean = redact_url(msg)
        if clean != msg:
            record.msg, record.args = clean, None
        return True


class RedactingLogger(Logger):
    """gunicorn's logger with worker tickets and invite tokens taken out of every URL it writes."""

    def setup(self, cfg):
        super().setup(cfg)
        for log in (self.error_log, self.access_log):
            if not any(isinstance(f, RedactFilter) for f in log.filters):
                log.addFilter(RedactFilter())

    def atoms(self, resp, req, environ, request_time):
        # Every value that may hold a URL: %(r)s, %(U)s, %(q)s, %(f)s, {header}i, {var}e.
        return {k: redact_url(v) if isinstance(v, str) else v
                for k, v in super().atoms(resp, req, environ, request_time).items()}


logger_class = RedactingLogger


def _redact_flask_log() -> None:
    """Flask logs an unhandled error as "Exception on <path> [GET]": redact that path too."""
    if not any(isinstance(f, RedactFilter) for f in default_handler.filters):
        default_handler.addFilter(RedactFilter())


_redact_flask_log()


# -- no Server header -------------------------------------------------------------------
def _drop_server_header() -> None:
    if getattr(wsgi.Response.default_headers, "t2n_no_server", False):
        return
    original = wsgi.Response.default_headers

    def default_headers(self):
        return [h for h in original(self) if not h.lower().startswith("server:")]

    default_headers.t2n_no_server = True
    wsgi.Response.default_headers = default_headers


_drop_server_header()


# -- hooks --------------------------------------------------------------------------------
def on_starting(server):
    """Build the app once in the master: bad settings stop here in one line; the schema is migrated once."""
    try:
        app = create_app()
        app.extensions["t2n_db"]["engine"].dispose()  # the workers open their own connections
    except (SettingsError, PlatformConfigError) as e:
        server.log.error("error: %s", e)
        raise SystemExit(2) from None
    except sa.exc.SQLAlchemyError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        server.log.error("error: the database in DATABASE_URL cannot be used: %s", first)
        raise SystemExit(2) from None
