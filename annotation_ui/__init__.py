"""The Talk2Nav annotation app: ranking and route-description tasks for crowds.

``create_app`` is the application factory (flaskr pattern). Areas are blueprints:

- ``worker``: arrival from a crowd platform (the ``arrival`` blueprint), the worker's
  home, ranking and route tasks, under ``tickets`` (the ``/w/<ticket>/...``
  blueprint, which checks the ticket and loads the worker);
- ``qualification``: the gold-pair and route test, under the same blueprint;
- ``follow``: the follow-the-directions task (the paper's Human row), stepped on the
  server; a child of the ticket blueprint;
- ``admin``: publish batches, progress, review, workers, payments (password login);
- ``media``: panorama and view images from ``data/<region>/panos``;
- ``api``: JSON (health, lease heartbeat, admin progress and submissions).

``errors`` renders the error pages, ``forms`` the task forms the pages share.
``db`` owns the engine and sessions; ``importer`` turns pipeline artifacts into
items and assignments; ``allocation`` leases them; ``quality`` checks text;
``navigation`` walks the street graph and scores walks; ``imagery`` finds (or
renders) what a follower sees; ``export`` writes ``judgements.jsonl``,
``descriptions.jsonl`` and ``follows.jsonl``; ``security``
holds tickets, CSRF, admin sign-in, the headers and the secret key; ``settings`` every default.
``platforms`` (self-hosted, Prolific, MTurk, simulated) and ``simulated`` (the
labelled simulated crowd, which arrives on the ``simulated`` platform) are the crowd side.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from flask import Flask, current_app, request, url_for

from . import admin, api, cli, db, errors, follow, media, proxy, security, settings, tickets, worker
from .inputs import BoundedIntConverter
from .platforms.registry import enabled_platforms

log = logging.getLogger(__name__)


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
    proxy.check_settings(app.config)  # TRUSTED_PROXIES, TRUSTED_PROXY_HOPS, HSTS_MAX_AGE_S
    if not app.config.get("SECRET_KEY"):
        app.config["SECRET_KEY"] = security.secret_key_from_instance(Path(app.instance_path))
    if not app.config.get("DATABASE_URL"):
        app.config["DATABASE_URL"] = settings.default_database_url(app.config["DATA_DIR"], app.config["REGION"])
    app.config["PLATFORMS_IN_USE"] = settings.platforms_in_use(app.config)
    if app.config.get("SESSION_COOKIE_SECURE") is None:
        app.config["SESSION_COOKIE_SECURE"] = False

    # A platform whose arrivals cannot be verified is left out here (with a warning)
    # unless ALLOW_UNVERIFIED_ARRIVALS names it.
    app.extensions["t2n_platforms"] = enabled_platforms(app.config["PLATFORMS_IN_USE"], app.config, log)
    app.config["PLATFORMS_IN_USE"] = tuple(app.extensions["t2n_platforms"])

    db.init_app(app, lazy=lazy_db)  # migrates under AUTO_MIGRATE when the engine is made

    # Every <int:...> in a URL is range-checked (a huge id is a 404, not an OverflowError).
    app.url_map.converters["int"] = BoundedIntConverter

    # /w/<ticket>/...: the worker's home and tasks (worker), the qualification (which
    # worker imports) and the follow task, a child blueprint, all on tickets.bp.
    app.register_blueprint(worker.arrival_bp)
    app.register_blueprint(tickets.bp)
    app.register_blueprint(follow.preview_bp)
    app.register_blueprint(admin.bp)
    app.register_blueprint(media.bp)
    app.register_blueprint(api.bp)
    app.after_request(security.add_security_headers)
    app.session_interface = security.AdminSessions()
    app.add_template_global(static_url)
    errors.register_error_pages(app)
    cli.register(app)
    # Outermost: X-Forwarded-* count only from TRUSTED_PROXIES (request.remote_addr, is_secure).
    proxy.install(app)
    return app
