"""The Talk2Nav annotation app: ranking and route-description tasks for crowds.

``create_app`` is the application factory (flaskr pattern). Areas are blueprints:

- ``worker``: arrival from a crowd platform, qualification, ranking and route tasks;
- ``follow``: the follow-the-directions task (the paper's Human row), stepped on the server;
- ``admin``: publish batches, progress, review, workers, payments (password login);
- ``media``: panorama and view images from ``data/<region>/panos``;
- ``api``: JSON (health, lease heartbeat, admin progress and submissions).

``db`` owns the engine and sessions; ``importer`` turns pipeline artifacts into
items and assignments; ``allocation`` leases them; ``quality`` checks text;
``navigation`` walks the street graph and scores walks; ``imagery`` finds (or
renders) what a follower sees; ``export`` writes ``judgements.jsonl``,
``descriptions.jsonl`` and ``follows.jsonl``; ``security``
holds tickets, CSRF, admin sign-in and the headers; ``settings`` every default.
``platforms`` (self-hosted, Prolific, MTurk) and ``simulate`` (the labelled
simulated crowd) are the crowd side.
"""

from __future__ import annotations

import logging
import os
import secrets
from pathlib import Path

from flask import Flask, current_app, request, url_for

from . import db, settings

log = logging.getLogger(__name__)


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


def _secret_key_from_instance(instance: Path) -> str:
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


def static_url(filename: str) -> str:
    """``url_for('static', filename=...)``, built once per file and script root (templates call it on every page)."""
    cache = current_app.extensions.setdefault("t2n_static_urls", {})
    key = (request.script_root, filename)
    url = cache.get(key)
    if url is None:
        url = cache[key] = url_for("static", filename=filename)
    return url


def create_app(test_config: dict | None = None, *, lazy_db: bool = False) -> Flask:
    """Create the app: defaults, then ``<instance>/config.py``, then the environment, then ``test_config``.

    Bad settings raise ``settings.SettingsError`` (naming the setting) before anything
    is written. With ``lazy_db`` (the command line) the database is opened, and
    migrated under ``AUTO_MIGRATE``, when a command first uses it, not here.
    """
    instance = (test_config or {}).get("INSTANCE_PATH") or os.environ.get("ANNOTATION_UI_INSTANCE") or str(
        Path(settings.DEFAULTS["DATA_DIR"]) / "annotation_ui")
    app = Flask(__name__, instance_path=str(Path(instance).resolve()), instance_relative_config=True)
    app.config.from_mapping(settings.DEFAULTS)
    app.config.from_pyfile("config.py", silent=True)
    app.config.from_mapping(settings.env_overrides())
    if test_config is not None:
        app.config.from_mapping(test_config)
    settings.validate(app.config)  # REGION, PORT, DATABASE_URL, CROWD_PLATFORMS: before anything is created
    from . import proxy

    proxy.check_settings(app.config)  # TRUSTED_PROXIES, TRUSTED_PROXY_HOPS, HSTS_MAX_AGE_S
    if not app.config.get("SECRET_KEY"):
        app.config["SECRET_KEY"] = _secret_key_from_instance(Path(app.instance_path))
    if not app.config.get("DATABASE_URL"):
        app.config["DATABASE_URL"] = settings.default_database_url(app.config["DATA_DIR"], app.config["REGION"])
    app.config["PLATFORMS_IN_USE"] = settings.platforms_in_use(app.config)
    if app.config.get("SESSION_COOKIE_SECURE") is None:
        app.config["SESSION_COOKIE_SECURE"] = False

    from .platforms.base import enabled_platforms

    # A platform whose arrivals cannot be verified is left out here (with a warning)
    # unless ALLOW_UNVERIFIED_ARRIVALS names it.
    app.extensions["t2n_platforms"] = enabled_platforms(app.config["PLATFORMS_IN_USE"], app.config, log)
    app.config["PLATFORMS_IN_USE"] = tuple(app.extensions["t2n_platforms"])

    db.init_app(app, lazy=lazy_db)  # migrates under AUTO_MIGRATE when the engine is made

    from .inputs import BoundedIntConverter

    # Every <int:...> in a URL is range-checked (a huge id is a 404, not an OverflowError).
    app.url_map.converters["int"] = BoundedIntConverter

    from . import admin, api, follow, media, security, worker, cli

    app.register_blueprint(worker.bp)
    app.register_blueprint(follow.bp)
    app.register_blueprint(admin.bp)
    app.register_blueprint(media.bp)
    app.register_blueprint(api.bp)
    app.after_request(security.add_security_headers)
    app.session_interface = security.AdminSessions()
    app.add_template_global(static_url)
    worker.register_error_pages(app)
    cli.register(app)
    # Outermost: X-Forwarded-* count only from TRUSTED_PROXIES (request.remote_addr, is_secure).
    proxy.install(app)
    return app
