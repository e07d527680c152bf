"""Running a real study: gunicorn with deploy/gunicorn.conf.py, behind a real nginx with TLS.

- the trusted-proxy middleware (annotation_ui.proxy): X-Forwarded-* count only from
  TRUSTED_PROXIES; the admin cookie is Secure and HSTS is sent on HTTPS only;
- bad deployment settings stop the app (and gunicorn) with one line naming them;
- the log redaction (security.redact_url, the config's RedactingLogger);
- /api/health as the readiness check (the schema at the migrations' head);
- a restart loses nothing: gunicorn stopped with SIGTERM and started again, a
  worker's lease is still theirs and their answer is stored; a lease that ran out
  while it was down goes to the next worker (SQLite, and PostgreSQL with
  DATABASE_URL_TEST);
- deploy/nginx.conf in a real nginx (skipped without nginx or openssl): the
  admin cookie comes out Secure, HSTS is there, the app sees the client's address,
  a forged X-Forwarded-Proto sent straight to gunicorn gives nothing, no server
  software is named.
"""

from __future__ import annotations

import datetime as dt
import http.client
import importlib.util
import logging
import os
import re
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlencode

import pytest
import sqlalchemy as sa
from app_helpers import (
    DB_PARAMS,
    PASSWORD,
    REGION,
    SECRET,
    db_url_for,
    invite_token,
    make_app,
    qualify_directly,
    route_form,
    shared_region_data,
)

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
GUNICORN_CONF = DEPLOY / "gunicorn.conf.py"
APP_SPEC = "annotation_ui:create_app()"


# -- the middleware, in process -------------------------------------------------------
def _probe_app(tmp_path, **cfg):
    """The app with a /probe route that reports what it sees of the request."""
    from flask import jsonify, request

    app = make_app(tmp_path, publish=False, **cfg)

    @app.get("/probe")
    def probe():
        return jsonify(remote_addr=request.remote_addr, is_secure=request.is_secure, host=request.host,
                       url_root=request.url_root)

    return app


FORGED = {"X-Forwarded-For": "198.51.100.7", "X-Forwarded-Proto": "https", "X-Forwarded-Host": "crowd.example.org",
          "X-Forwarded-Port": "443"}


def _probe(app, peer: str, headers=None, **kw) -> dict:
    r = app.test_client().get("/probe", headers=headers or {}, environ_base={"REMOTE_ADDR": peer}, **kw)
    assert r.status_code == 200
    return r.get_json()


def test_forwarded_headers_count_only_from_a_trusted_proxy(tmp_path):
    app = _probe_app(tmp_path, TRUSTED_PROXIES="10.0.0.0/8, 127.0.0.1")
    via_proxy = _probe(app, "10.1.2.3", FORGED)
    assert via_proxy == {"remote_addr": "198.51.100.7", "is_secure": True, "host": "crowd.example.org",
                         "url_root": "https://crowd.example.org/"}
    assert _probe(app, "::ffff:10.9.9.9", FORGED)["remote_addr"] == "198.51.100.7"  # IPv4-mapped peer
    # The same headers from anyone else change nothing.
    for peer in ("192.0.2.1", "11.0.0.1", "::1"):
        seen = _probe(app, peer, FORGED)
        assert seen == {"remote_addr": peer, "is_secure": False, "host": "localhost", "url_root": "http://localhost/"}
    # A trusted proxy that forwards nothing: the request as it came.
    assert _probe(app, "127.0.0.1") == {"remote_addr": "127.0.0.1", "is_secure": False, "host": "localhost",
                                        "url_root": "http://localhost/"}


def test_no_trusted_proxies_by_default_and_forged_headers_are_ignored(tmp_path):
    app = _probe_app(tmp_path)
    assert app.config["TRUSTED_PROXIES"] == ""
    for peer in ("127.0.0.1", "10.1.2.3"):
        assert _probe(app, peer, FORGED) == {"remote_addr": peer, "is_secure": False, "host": "localhost",
                                             "url_root": "http://localhost/"}


def test_proxy_hops_take_the_values_the_proxies_added(tmp_path):
    app = _probe_app(tmp_path, TRUSTED_PROXIES="10.0.0.0/8", TRUSTED_PROXY_HOPS=2)
    # A load balancer then nginx: the client wrote the first value, the proxies the last two.
    seen = _probe(app, "10.0.0.2", {"X-Forwarded-For": "6.6.6.6, 198.51.100.7, 10.0.0.1",
                                    "X-Forwarded-Proto": "https, https"})
    assert seen["remote_addr"] == "198.51.100.7" and seen["is_secure"] is True


@pytest.mark.parametrize("cfg, needle", [
    ({"TRUSTED_PROXIES": "proxy.internal"}, "TRUSTED_PROXIES entry 'proxy.internal' is not an IP address"),
    ({"TRUSTED_PROXIES": "127.0.0.1, 10.0.0.1/8"}, "TRUSTED_PROXIES entry '10.0.0.1/8' has host bits set; "
                                                   "write the network as 10.0.0.0/8"),
    ({"TRUSTED_PROXIES": "*"}, "TRUSTED_PROXIES entry '*'"),
    ({"TRUSTED_PROXIES": 42}, "TRUSTED_PROXIES must be a comma-separated string"),
    ({"TRUSTED_PROXY_HOPS": 0}, "TRUSTED_PROXY_HOPS must be a whole number of proxies from 1 to 16, got 0"),
    ({"TRUSTED_PROXY_HOPS": "two"}, "TRUSTED_PROXY_HOPS must be a whole number"),
    ({"HSTS_MAX_AGE_S": -1}, "HSTS_MAX_AGE_S must be a whole number of seconds"),
])
def test_a_bad_proxy_or_https_setting_is_one_line_naming_it(tmp_path, cfg, needle):
    from annotation_ui.settings import SettingsError

    with pytest.raises(SettingsError) as e:
        make_app(tmp_path, publish=False, **cfg)
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("env, needle", [
    ({"TRUSTED_PROXY_HOPS": "x"}, "Environment variable TRUSTED_PROXY_HOPS must be a whole number"),
    ({"HSTS_MAX_AGE_S": "1y"}, "Environment variable HSTS_MAX_AGE_S must be a whole number"),
    ({"SESSION_COOKIE_SECURE": "ture"}, "Environment variable SESSION_COOKIE_SECURE must be 1/0, true/false"),
    ({"TRUSTED_PROXIES": "127.0.0.1,localhost"}, "TRUSTED_PROXIES entry 'localhost' is not an IP address"),
])
def test_a_bad_setting_in_the_environment_is_one_line_naming_it(tmp_path, monkeypatch, env, needle):
    from annotation_ui.settings import SettingsError

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(SettingsError) as e:
        make_app(tmp_path, publish=False)
    assert needle in str(e.value) and "\n" not in str(e.value)


def _login(client, **kw):
    r = client.post("/admin/login", data={"password": PASSWORD}, **kw)
    assert r.status_code == 303, r.get_data(as_text=True)
    return r


def _session_cookie(r) -> str:
    cookies = [v for v in r.headers.getlist("Set-Cookie") if v.startswith("session=")]
    assert len(cookies) == 1, r.headers.getlist("Set-Cookie")
    return cookies[0]


def _flags(cookie: str) -> set[str]:
    return {p.strip().split("=", 1)[0].lower() for p in cookie.split(";")[1:]}


def test_admin_cookie_is_secure_and_hsts_sent_on_https_only(tmp_path):
    app = make_app(tmp_path, publish=False, TRUSTED_PROXIES="127.0.0.1")
    proxied = {"X-Forwarded-For": "198.51.100.7", "X-Forwarded-Proto": "https"}
    r = _login(app.test_client(), headers=proxied, environ_base={"REMOTE_ADDR": "127.0.0.1"})
    assert {"secure", "httponly"} <= _flags(_session_cookie(r))
    assert r.headers["Strict-Transport-Security"] == "max-age=31536000"
    # HTTPS straight to the app (no proxy) is HTTPS too.
    r = _login(app.test_client(), base_url="https://localhost")
    assert "secure" in _flags(_session_cookie(r)) and r.headers["Strict-Transport-Security"] == "max-age=31536000"
    # Plain HTTP, or the same headers from a peer that is not a trusted proxy: neither.
    for peer, headers in (("127.0.0.1", {}), ("192.0.2.1", proxied)):
        r = _login(app.test_client(), headers=headers, environ_base={"REMOTE_ADDR": peer})
        assert "secure" not in _flags(_session_cookie(r)) and "httponly" in _flags(_session_cookie(r))
        assert "Strict-Transport-Security" not in r.headers
    # Worker pages and the health check get HSTS too, on HTTPS.
    r = app.test_client().get("/api/health", base_url="https://localhost")
    assert r.headers["Strict-Transport-Security"] == "max-age=31536000"


def test_session_cookie_secure_forces_secure_and_hsts_age_is_configurable(tmp_path):
    app = make_app(tmp_path, publish=False, SESSION_COOKIE_SECURE=True, HSTS_MAX_AGE_S=600)
    r = _login(app.test_client())
    assert "secure" in _flags(_session_cookie(r)) and "Strict-Transport-Security" not in r.headers
    assert app.test_client().get("/", base_url="https://localhost").headers["Strict-Transport-Security"] == \
        "max-age=600"
    (tmp_path / "off").mkdir()
    off = make_app(tmp_path / "off", publish=False, HSTS_MAX_AGE_S=0)
    assert "Strict-Transport-Security" not in off.test_client().get("/", base_url="https://localhost").headers


# -- log redaction -------------------------------------------------------------------------
@pytest.mark.parametrize("raw, clean", [
    ("/w/eyJ3IjoiYSJ9.Zx-_1/task/17", "/w/<redacted>/task/17"),
    ("GET /w/eyJ3.abc/next/rank?x=1 HTTP/1.1", "GET /w/<redacted>/next/rank?x=1 HTTP/1.1"),
    ("/api/w/eyJ3.abc/heartbeat/9f", "/api/w/<redacted>/heartbeat/9f"),
    ("/?token=abc.def&kind=rank", "/?token=<redacted>&kind=rank"),
    ("token=abc.def", "token=<redacted>"),
    ("https://crowd.example.org/?kind=rank&token=abc#x", "https://crowd.example.org/?kind=rank&token=<redacted>#x"),
    ("/admin/login?next=%2Fw%2FeyJ3.abc%2Ftask", "/admin/login?next=%2Fw%2F<redacted>%2Ftask"),
    ("/admin/review?csrf_token=keep", "/admin/review?csrf_token=keep"),
    ("/static/app.js", "/static/app.js"),
    ("/w/", "/w/"),
])
def test_redact_url(raw, clean):
    from annotation_ui.security import redact_url

    assert redact_url(raw) == clean


@pytest.fixture
def gunicorn_conf():
    """deploy/gunicorn.conf.py loaded here; what loading it patches in this process is put back afterwards."""
    from flask.logging import default_handler
    from gunicorn.http import wsgi

    headers, filters = wsgi.Response.default_headers, list(default_handler.filters)
    spec = importlib.util.spec_from_file_location("t2n_gunicorn_conf_under_test", GUNICORN_CONF)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    yield mod
    wsgi.Response.default_headers = headers
    default_handler.filters[:] = filters


def test_gunicorn_logger_redacts_the_error_log_too(caplog, gunicorn_conf):
    conf = gunicorn_conf
    log = logging.getLogger("t2n.test.redact")
    log.addFilter(conf.RedactFilter())
    with caplog.at_level(logging.INFO, logger="t2n.test.redact"):
        log.error("Error handling request %s", "/w/eyJ3.secret/task/1?token=invite-secret")
    assert "secret" not in caplog.text
    assert "Error handling request /w/<redacted>/task/1?token=<redacted>" in caplog.text
    assert conf.forwarded_allow_ips == "" and conf.logger_class is conf.RedactingLogger


# -- health --------------------------------------------------------------------------------
def test_health_is_ready_only_at_the_schema_head(tmp_path):
    from app_helpers import app_config

    from annotation_ui import create_app, db

    cfg = app_config(tmp_path, f"sqlite:///{tmp_path / 'fresh.db'}", AUTO_MIGRATE=False)
    app = create_app(cfg)
    r = app.test_client().get("/api/health")
    assert r.status_code == 503
    body = r.get_json()
    assert body["status"] == "error" and body["migrations"] == "behind" and body["revision"] is None
    db.upgrade(app.extensions["t2n_db"]["engine"])
    r = app.test_client().get("/api/health")
    assert r.status_code == 200 and r.get_json() == {"status": "ok"}
    from alembic import command

    command.downgrade(db.alembic_config(app.extensions["t2n_db"]["engine"]), "-1")
    body = app.test_client().get("/api/health").get_json()
    assert body["migrations"] == "behind" and body["revision"] != body["head"]


# -- real processes ---------------------------------------------------------------------------
def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


APP_ENV_KEYS = ("DATABASE_URL", "REGION", "PORT", "HOST", "SECRET_KEY", "ADMIN_PASSWORD", "CROWD_PLATFORMS",
                "TILE_URL", "DATA_DIR", "TALK2NAV_DATA", "TRUSTED_PROXIES", "TRUSTED_PROXY_HOPS", "HSTS_MAX_AGE_S",
                "SESSION_COOKIE_SECURE", "ANNOTATION_UI_INSTANCE", "PROLIFIC_TOKEN", "WEB_CONCURRENCY",
                "FORWARDED_ALLOW_IPS", "GUNICORN_CMD_ARGS")


class Gunicorn:
    """``gunicorn -c deploy/gunicorn.conf.py 'annotation_ui:create_app()'`` on a free port, as a study runs it."""

    def __init__(self, env: dict, log_path: Path, port: int | None = None):
        self.port = port or free_port()
        self.log_path = log_path
        base = {k: v for k, v in os.environ.items() if k not in APP_ENV_KEYS and not k.startswith("GUNICORN_")}
        self.env = {**base, **env, "GUNICORN_BIND": f"127.0.0.1:{self.port}", "GUNICORN_WORKERS": "2"}
        self.proc = None

    def start(self) -> "Gunicorn":
        with open(self.log_path, "a") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "gunicorn", "-c", str(GUNICORN_CONF), APP_SPEC],
                                         cwd=ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"gunicorn exited with {self.proc.returncode}:\n{self.log()}")
            try:
                status, _, _ = request(self.port, "GET", "/api/health")
                if status == 200:
                    return self
            except OSError:
                pass
            time.sleep(0.1)
        self.stop()
        pytest.fail(f"gunicorn did not answer /api/health:\n{self.log()}")

    def stop(self, sig=signal.SIGTERM) -> int | None:
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else None
        self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            return None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


class _LocalhostTLS(http.client.HTTPSConnection):
    """HTTPS to 127.0.0.1 with SNI and Host "localhost" (the name in the test's certificate and nginx's server_name)."""

    def connect(self):
        sock = socket.create_connection(("127.0.0.1", self.port), self.timeout, self.source_address)
        self.sock = self._context.wrap_socket(sock, server_hostname="localhost")


def request(port: int, method: str, path: str, *, body: dict | None = None, headers: dict | None = None,
            tls: ssl.SSLContext | None = None, source: str | None = None) -> tuple[int, http.client.HTTPMessage, str]:
    """One HTTP(S) request to 127.0.0.1:port, optionally from another loopback source address."""
    src = (source, 0) if source else None
    if tls is not None:
        conn = _LocalhostTLS("localhost", port, timeout=30, context=tls, source_address=src)
    else:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30, source_address=src)
    hdrs = dict(headers or {})
    data = None
    if body is not None:
        data = urlencode(body)
        hdrs["Content-Type"] = "application/x-www-form-urlencoded"
    try:
        conn.request(method, path, body=data, headers=hdrs)
        r = conn.getresponse()
        return r.status, r.headers, r.read().decode("utf-8", "replace")
    finally:
        conn.close()


def _own_postgres_db(tmp_path: Path) -> str:
    """DATABASE_URL_TEST's server, but a database of this module's own (``<name>_deploy``), emptied.

    The gunicorn processes hold connections for a while; another test module's reset
    of the shared test database must not meet them, nor theirs ours.
    """
    from app_helpers import reset_postgres

    url = db_url_for("postgres", tmp_path)  # skips without DATABASE_URL_TEST
    u = sa.engine.make_url(url)
    own = u.set(database=f"{u.database}_deploy")
    eng = sa.create_engine(url, isolation_level="AUTOCOMMIT")
    try:
        with eng.connect() as conn:
            if not conn.scalar(sa.text("SELECT 1 FROM pg_database WHERE datname = :n"), {"n": own.database}):
                conn.execute(sa.text(f'CREATE DATABASE "{own.database}"'))
    except sa.exc.SQLAlchemyError:
        return url  # no right to create databases: share the test database
    finally:
        eng.dispose()
    own_url = own.render_as_string(hide_password=False)
    reset_postgres(own_url)
    return own_url


def _study_app(tmp_path: Path, db_kind: str, **cfg):
    """A published testville database and the instance config.py the gunicorn processes read."""
    db_url = _own_postgres_db(tmp_path) if db_kind == "postgres" else None
    settings = {"WORKERS_PER_ITEM": 1, "FAST_DESCRIBE_S": 0.0, "FAST_RANK_S": 0.0, "QUAL_RETRY_DELAY_S": 3600, **cfg}
    app = make_app(tmp_path, db_url, **settings)
    inst = Path(app.instance_path)
    inst.mkdir(parents=True, exist_ok=True)
    (inst / "config.py").write_text("".join(f"{k} = {v!r}\n" for k, v in settings.items()))
    env = {"DATABASE_URL": app.config["DATABASE_URL"], "DATA_DIR": str(shared_region_data()), "REGION": REGION,
           "SECRET_KEY": SECRET, "ADMIN_PASSWORD": PASSWORD, "ANNOTATION_UI_INSTANCE": str(inst)}
    return app, env


def _arrive(port: int, worker_id: str, **kw) -> str:
    status, headers, text = request(port, "GET", "/?" + urlencode({"token": invite_token(worker_id)}), **kw)
    assert status == 303, text
    m = re.match(r"^(?:https?://[^/]+)?(/w/[^/]+)/", headers["Location"])
    assert m, headers["Location"]
    return m.group(1)


def _claim_describe(port: int, base: str) -> tuple[str, str]:
    status, headers, text = request(port, "GET", f"{base}/next/describe")
    assert status == 303, text
    path = re.sub(r"^https?://[^/]+", "", headers["Location"])
    status, _, html = request(port, "GET", path)
    assert status == 200, html
    return path, html


def _assignment(app, aid: str):
    from annotation_ui import db
    from annotation_ui.models import Assignment, Submission

    with app.app_context():
        s = db.session()
        a = s.get(Assignment, aid)
        subs = s.scalars(sa.select(Submission).where(Submission.assignment_id == aid)).all()
        out = (a.status, a.worker_id, [x.worker_id for x in subs])
        s.rollback()
        return out


@pytest.fixture(params=DB_PARAMS)
def db_kind(request):
    return request.param


@pytest.mark.slow
def test_a_graceful_restart_keeps_leases_and_lapsed_ones_return_to_the_pool(tmp_path, db_kind):
    from annotation_ui import db
    from annotation_ui.models import Assignment

    app, env = _study_app(tmp_path, db_kind)
    g = Gunicorn(env, tmp_path / "gunicorn.log").start()
    try:
        base_a, base_b, base_c = (_arrive(g.port, w) for w in ("alice", "bob", "carol"))
        for w in ("alice", "bob", "carol"):
            qualify_directly(app, w)
        task_a, html_a = _claim_describe(g.port, base_a)
        task_b, html_b = _claim_describe(g.port, base_b)
        aid_a, aid_b = task_a.rsplit("/", 1)[1], task_b.rsplit("/", 1)[1]
        assert aid_a != aid_b
        status, _, text = request(g.port, "GET", f"{base_c}/next/describe")
        assert status == 200 and "No tasks left" in text  # both routes are leased
        assert g.stop(signal.SIGTERM) == 0  # graceful: the master waits for its workers and exits 0
        assert "Handling signal: term" in g.log() and "Shutting down: Master" in g.log()

        # While the app is down, bob's lease runs out (alice's does not).
        with app.app_context():
            s = db.session()
            s.execute(sa.update(Assignment).where(Assignment.id == aid_b)
                      .values(lease_expires_at=dt.datetime.now(dt.timezone.utc) - dt.timedelta(minutes=1)))
            s.commit()

        g.start()  # the same port, the same database, a new set of processes
        # Alice's ticket still works, her task is still hers, and her answer is stored.
        status, _, page = request(g.port, "GET", task_a)
        assert status == 200 and 'id="describe-form"' in page
        status, headers, text = request(g.port, "POST", task_a, body=route_form(html_a))
        assert status == 303, text
        assert "done=describe" in headers["Location"]
        assert _assignment(app, aid_a) == ("submitted", "selfhosted:alice", ["selfhosted:alice"])
        # Bob's lapsed slot went back to the pool: carol gets it ...
        status, headers, text = request(g.port, "GET", f"{base_c}/next/describe")
        assert status == 303, text
        assert headers["Location"].endswith(f"/task/{aid_b}")
        # ... and bob's late answer is refused (his text is shown back to him), not stored.
        status, _, text = request(g.port, "POST", task_b, body=route_form(html_b))
        assert status == 409 and "Your time for this task ran out" in text
        assert _assignment(app, aid_b) == ("leased", "selfhosted:carol", [])

        status, headers, _ = request(g.port, "GET", "/api/health")
        assert status == 200 and "Server" not in headers  # no "Server: gunicorn"
    finally:
        g.stop()
        app.extensions["t2n_db"]["engine"].dispose()
    logged = g.log()
    # The access log has every request, but no ticket and no invite token.
    assert f'"GET {task_a.replace(base_a, "/w/<redacted>")} HTTP/1.1" 200' in logged
    assert '"GET /?token=<redacted> HTTP/1.1" 303' in logged
    for secret in (base_a[3:], base_b[3:], base_c[3:], invite_token("alice"), invite_token("bob")):
        assert secret not in logged


@pytest.mark.slow
def test_gunicorn_refuses_a_bad_setting_with_one_line(tmp_path):
    env = {"DATA_DIR": str(shared_region_data()), "REGION": REGION, "SECRET_KEY": SECRET,
           "ANNOTATION_UI_INSTANCE": str(tmp_path / "instance"), "DATABASE_URL": f"sqlite:///{tmp_path / 'x.db'}",
           "TRUSTED_PROXIES": "127.0.0.1,proxy.internal"}
    g = Gunicorn(env, tmp_path / "gunicorn.log")
    r = subprocess.run([sys.executable, "-m", "gunicorn", "-c", str(GUNICORN_CONF), APP_SPEC], cwd=ROOT, env=g.env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    errors = [line for line in (r.stdout + r.stderr).splitlines() if "error:" in line]
    assert len(errors) == 1 and "TRUSTED_PROXIES entry 'proxy.internal' is not an IP address" in errors[0]
    assert "Traceback" not in r.stdout + r.stderr
    assert not (tmp_path / "x.db").exists()  # stopped before anything was made
    g.env["GUNICORN_WORKERS"] = "many"
    r = subprocess.run([sys.executable, "-m", "gunicorn", "-c", str(GUNICORN_CONF), APP_SPEC], cwd=ROOT, env=g.env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "error: GUNICORN_WORKERS must be a whole number" in r.stderr
    assert "Traceback" not in r.stderr


# -- behind a real nginx ---------------------------------------------------------------------
def _nginx() -> str:
    exe = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if exe is None:
        pytest.skip("nginx is not installed (apt-get install nginx; .ci/run and `make system-deps` do)")
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed (it makes the test's self-signed certificate)")
    return exe


def _self_signed(tmp_path: Path) -> tuple[Path, Path]:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
                   check=True, capture_output=True, timeout=60)
    return cert, key


def render_site_config(tls_port: int, http_port: int, upstream_port: int, cert: Path, key: Path, webroot: Path) -> str:
    """deploy/nginx.conf with the test's ports, certificate and host name (each replacement must apply)."""
    text = (DEPLOY / "nginx.conf").read_text()

    def sub(pattern: str, repl: str, count_at_least: int = 1) -> None:
        nonlocal text
        text, n = re.subn(pattern, repl, text, flags=re.M)
        assert n >= count_at_least, f"deploy/nginx.conf no longer has {pattern!r}"

    sub(r"^\s*listen \[::\]:.*$\n", "")  # the test listens on IPv4 loopback only
    sub(r"listen 443 ", f"listen 127.0.0.1:{tls_port} ", 2)
    sub(r"listen 80;", f"listen 127.0.0.1:{http_port};")
    sub(r"/etc/letsencrypt/live/crowd\.example\.org/fullchain\.pem", str(cert))
    sub(r"/etc/letsencrypt/live/crowd\.example\.org/privkey\.pem", str(key))
    sub(r"crowd\.example\.org", "localhost", 2)
    sub(r"127\.0\.0\.1:8000", f"127.0.0.1:{upstream_port}")
    sub(r"/var/www/html", str(webroot))
    return text


class Nginx:
    def __init__(self, exe: str, tmp: Path, site: str):
        tmp.mkdir(parents=True, exist_ok=True)
        self.tmp = tmp
        (tmp / "site.conf").write_text(site)
        user = "user root;\n" if os.geteuid() == 0 else ""  # workers read the test's 0700 temp folders
        temp_paths = "".join(f"    {d}_temp_path {tmp / d};\n" for d in ("client_body", "proxy", "fastcgi", "uwsgi",
                                                                           "scgi"))
        (tmp / "nginx.conf").write_text(
            f"{user}worker_processes 1;\ndaemon off;\npid {tmp / 'nginx.pid'};\nerror_log {tmp / 'error.log'} notice;\n"
            f"events {{ worker_connections 64; }}\n"
            f"http {{\n    access_log {tmp / 'access.log'};\n    default_type application/octet-stream;\n"
            f"{temp_paths}    include {tmp / 'site.conf'};\n}}\n")
        check = subprocess.run([exe, "-t", "-p", str(tmp), "-e", str(tmp / "error.log"), "-c", str(tmp / "nginx.conf")],
                               capture_output=True, text=True, timeout=60)
        assert check.returncode == 0, check.stderr
        with open(tmp / "stderr.log", "w") as err:
            self.proc = subprocess.Popen([exe, "-p", str(tmp), "-e", str(tmp / "error.log"), "-c",
                                          str(tmp / "nginx.conf")],
                                         stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)

    def wait(self, port: int, tls: ssl.SSLContext) -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"nginx exited with {self.proc.returncode}: {(self.tmp / 'stderr.log').read_text()}"
                            f"{(self.tmp / 'error.log').read_text()}")
            try:
                if request(port, "GET", "/api/health", tls=tls)[0] == 200:
                    return
            except OSError:
                pass
            time.sleep(0.1)
        pytest.fail("nginx did not answer")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGQUIT)  # graceful
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()


def _access_line(g: Gunicorn, marker: str) -> str:
    """The gunicorn access-log line of the request whose URL holds ``marker`` (the log is written just after)."""
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        lines = [line for line in g.log().splitlines() if marker in line]
        if lines:
            assert len(lines) == 1, lines
            return lines[0]
        time.sleep(0.05)
    pytest.fail(f"no access-log line for {marker}:\n{g.log()}")


def _loopback_source_ok(addr: str) -> bool:
    try:
        with socket.socket() as s:
            s.bind((addr, 0))
        return True
    except OSError:
        return False


@pytest.mark.slow
def test_behind_nginx_with_tls(tmp_path):
    exe = _nginx()
    if not _loopback_source_ok("127.0.0.2"):
        pytest.skip("cannot send from 127.0.0.2 (the test's stand-in for a client that is not the proxy)")
    cert, key = _self_signed(tmp_path)
    tls = ssl.create_default_context(cafile=str(cert))
    app, env = _study_app(tmp_path, "sqlite")
    g = Gunicorn({**env, "TRUSTED_PROXIES": "127.0.0.1"}, tmp_path / "gunicorn.log").start()
    tls_port, http_port = free_port(), free_port()
    webroot = tmp_path / "webroot"
    webroot.mkdir()
    nginx = Nginx(exe, tmp_path / "nginx", render_site_config(tls_port, http_port, g.port, cert, key, webroot))
    try:
        nginx.wait(tls_port, tls)
        # A client at 127.0.0.2 signs in through nginx (which reaches gunicorn from 127.0.0.1, trusted).
        status, headers, text = request(tls_port, "POST", "/admin/login?probe=nginx-login", body={"password": PASSWORD},
                                        tls=tls, source="127.0.0.2")
        assert status == 303, text
        cookie = [v for k, v in headers.items() if k.lower() == "set-cookie" and v.startswith("session=")]
        assert len(cookie) == 1 and {"secure", "httponly"} <= _flags(cookie[0]), cookie
        assert headers["Strict-Transport-Security"] == "max-age=31536000"
        assert headers.get_all("Server") == ["nginx"]  # no version, no gunicorn, no Python
        assert _access_line(g, "probe=nginx-login").startswith("127.0.0.2 ")  # the app saw the client
        # A client's own X-Forwarded-For through nginx is not believed either.
        status, headers, _ = request(tls_port, "GET", "/api/health?probe=nginx-spoof", tls=tls, source="127.0.0.2",
                                     headers={"X-Forwarded-For": "203.0.113.9", "X-Forwarded-Proto": "http"})
        assert status == 200 and headers["Strict-Transport-Security"] == "max-age=31536000"
        assert _access_line(g, "probe=nginx-spoof").startswith("127.0.0.2 ")
        # Plain HTTP goes to HTTPS.
        status, headers, _ = request(http_port, "GET", "/admin/login?x=1", headers={"Host": "localhost"})
        assert status == 301 and headers["Location"] == "https://localhost/admin/login?x=1"

        # Straight to gunicorn from an address that is not a trusted proxy, with forged headers: nothing.
        forged = {"X-Forwarded-Proto": "https", "X-Forwarded-For": "203.0.113.9", "X-Forwarded-Host": "evil.example",
                  "X-Forwarded-Ssl": "on"}
        status, headers, text = request(g.port, "POST", "/admin/login?probe=direct-forged", body={"password": PASSWORD},
                                        headers=forged, source="127.0.0.2")
        assert status == 303, text
        cookie = [v for k, v in headers.items() if k.lower() == "set-cookie" and v.startswith("session=")]
        assert len(cookie) == 1 and "secure" not in _flags(cookie[0]), cookie
        assert "Strict-Transport-Security" not in headers and "Server" not in headers
        assert headers["Location"] in ("/admin/", "http://127.0.0.1:%d/admin/" % g.port)
        assert _access_line(g, "probe=direct-forged").startswith("127.0.0.2 ")
        # The worker side through nginx: HSTS, and the ticket never reaches a log.
        base = _arrive(tls_port, "dora", tls=tls, source="127.0.0.2")
        status, headers, _ = request(tls_port, "GET", f"{base}/?probe=worker-home", tls=tls, source="127.0.0.2")
        assert status in (200, 303) and headers["Strict-Transport-Security"] == "max-age=31536000"
        assert _access_line(g, "probe=worker-home").startswith('127.0.0.2 - - [')
        assert "/w/<redacted>/?probe=worker-home" in _access_line(g, "probe=worker-home")
    finally:
        nginx.stop()
        g.stop()
        app.extensions["t2n_db"]["engine"].dispose()
    assert base[3:] not in g.log() and invite_token("dora") not in g.log()


# -- the deployment files agree with each other and the README ------------------------------------
def test_deploy_files_and_readme_name_the_same_command():
    readme = (ROOT / "README.md").read_text()
    unit = (DEPLOY / "talk2nav-crowd.service").read_text()
    cmd = f"gunicorn -c deploy/gunicorn.conf.py '{APP_SPEC}'"
    assert cmd in readme and cmd in unit
    assert "## Running a real study" in readme
    for name in ("deploy/nginx.conf", "deploy/Caddyfile", "deploy/talk2nav-crowd.service", "TRUSTED_PROXIES",
                 "/api/health"):
        assert name in readme
    assert (DEPLOY / "Caddyfile").exists()


def test_caddyfile_adapts_when_caddy_is_installed(tmp_path):
    caddy = shutil.which("caddy")
    if caddy is None:
        pytest.skip("caddy is not installed (apt-get install caddy)")
    r = subprocess.run([caddy, "adapt", "--config", str(DEPLOY / "Caddyfile"), "--adapter", "caddyfile"],
                       capture_output=True, text=True, timeout=60, env={**os.environ, "HOME": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    assert "127.0.0.1:8000" in r.stdout
