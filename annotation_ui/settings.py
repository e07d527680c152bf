"""Settings of the annotation app: every default in one place.

``create_app`` layers them: these defaults, then ``<instance>/config.py``, then
the environment (``DATABASE_URL``, ``REGION``, ``PORT``, ``SECRET_KEY``,
``ADMIN_PASSWORD``, ...), then the test override. Importing this module has no
side effects. Secrets come only from the environment or the instance folder.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.config import DATA_DIR as _PIPELINE_DATA_DIR

DEFAULTS: dict[str, object] = {
    # Where the pipeline's artifacts live (data/<region>/...).
    "DATA_DIR": str(_PIPELINE_DATA_DIR),
    "REGION": "helsinki",
    # None: SQLite at data/<region>/crowd/annotations.db (WAL, busy timeout).
    "DATABASE_URL": None,
    "SQLITE_BUSY_TIMEOUT_MS": 10_000,
    "AUTO_MIGRATE": True,
    "HOST": "127.0.0.1",
    "PORT": 5000,
    # Crowd platforms in use, comma separated: selfhosted, prolific, mturk.
    "CROWD_PLATFORMS": "selfhosted",
    # Optional online basemap, e.g. "https://tile.openstreetmap.org/{z}/{x}/{y}.png".
    # Unset, the map draws only the region's own road graph (works offline).
    "TILE_URL": None,
    "TILE_ATTRIBUTION": "© OpenStreetMap contributors",
    # Leases: abandoned work returns to the pool after this many seconds.
    "LEASE_RANK_S": 300,
    "LEASE_DESCRIBE_S": 1800,
    "WORKERS_PER_ITEM": 3,
    # The home page's "N available" may be this many seconds old (counting the pool
    # reads every open slot); a worker's own answers and new batches show at once.
    "AVAILABLE_COUNT_MAX_AGE_S": 5.0,
    # Worker tickets (signed, carried in worker URLs so framed pages work
    # without third-party cookies).
    "TICKET_MAX_AGE_S": 3 * 24 * 3600,
    # Pay (paper section 3.2: $0.01 per ranking of ~5 s, $0.50 per route of ~3 min).
    "REWARD_RANK_CENTS": 1,
    "REWARD_DESCRIBE_CENTS": 50,
    "TARGET_HOURLY_USD": 10.0,
    # Following an instruction: about 2 minutes of clicking through the street view
    # (the paper does not state its pay for the Human row; this keeps $10/h at 1.5 minutes).
    "REWARD_FOLLOW_CENTS": 25,
    # Quality signals.
    "FAST_RANK_S": 1.5,
    "FAST_DESCRIBE_S": 45.0,
    "FAST_FOLLOW_S": 20.0,
    # A follow whose median time between steps is below this was not looked at.
    "FAST_FOLLOW_STEP_S": 0.3,
    "NEAR_DUPLICATE_JACCARD": 0.8,
    # Review sampling per worker: the first N submissions, then one in EVERY.
    "REVIEW_SAMPLE_FIRST": 3,
    "REVIEW_SAMPLE_EVERY": 5,
    # Text rules.
    "TEXT_MAX_CHARS": 300,
    "LANDMARK_MIN_WORDS": 2,
    "DIRECTION_MIN_WORDS": 2,
    # The follow task (paper section 5, the "Human" row of Table 3). The walk stops
    # by itself once its length reaches BUDGET x the ground-truth route length (the
    # paper's trajectory budget: 130%); success is stopping within SUCCESS_M of the
    # goal (straight line, 100 m in the paper). MAX_STEPS_FACTOR bounds steps that
    # cover no ground (a dead end) at that many times the route's steps, plus 20.
    "FOLLOW_BUDGET": 1.3,
    "FOLLOW_SUCCESS_M": 100.0,
    "FOLLOW_MAX_STEPS_FACTOR": 3.0,
    "FOLLOWERS_PER_ITEM": 2,
    # Descriptions in these review states are turned into follow items.
    "FOLLOW_FROM_REVIEW": ("pending", "approved"),
    # A description is flagged for review once at least MIN followers followed it and
    # more than half of them did not reach the goal.
    "FOLLOW_FLAG_MIN_FOLLOWERS": 2,
    # Off-route nodes without a stored panorama: render one on demand (cached under
    # panos/on_demand/) when the region's panoramas come from the ``render`` stand-in.
    "FOLLOW_RENDER_ON_DEMAND": True,
    # Qualification.
    "QUAL_GOLD_PAIRS": 4,
    "QUAL_GOLD_MIN_CORRECT": 0.75,
    "QUAL_ROUTE_SUBROUTES": 2,
    "QUAL_MIN_WORDS": 3,
    "QUAL_RETRY_DELAY_S": 3600,
    "QUAL_MAX_ATTEMPTS": 3,
    # Worker ids with this prefix are the labelled simulated crowd (source = simulated).
    "SIMULATED_WORKER_PREFIX": "sim-",
    # Admin: ADMIN_PASSWORD comes from the environment; unset, admin login is disabled.
    "ADMIN_PASSWORD": None,
    # Failed admin sign-ins allowed per client address in a sliding window; beyond
    # them the login answers 429 until the window has passed. Counted per app
    # process (gunicorn workers each count), so the real bound is N workers x this.
    "ADMIN_LOGIN_MAX_FAILURES": 5,
    "ADMIN_LOGIN_WINDOW_S": 300,
    "SESSION_COOKIE_HTTPONLY": True,
    "SESSION_COOKIE_SAMESITE": "Lax",
    "MAX_CONTENT_LENGTH": 256 * 1024,
}

#: Environment variables read on top of the instance config, with their parsers.
ENV_VARS: dict[str, type] = {
    "DATABASE_URL": str,
    "REGION": str,
    "PORT": int,
    "HOST": str,
    "SECRET_KEY": str,
    "ADMIN_PASSWORD": str,
    "CROWD_PLATFORMS": str,
    "TILE_URL": str,
    "DATA_DIR": str,
    "PROLIFIC_COMPLETION_CODE": str,
    "PROLIFIC_VERIFY_ARRIVAL": str,
    "MTURK_PRODUCTION": str,
    "SESSION_COOKIE_SECURE": bool,
}


def env_overrides(environ: dict[str, str] | None = None) -> dict[str, object]:
    """Return the settings named in ``ENV_VARS`` that the environment sets."""
    environ = os.environ if environ is None else environ
    out: dict[str, object] = {}
    for key, kind in ENV_VARS.items():
        if key == "DATA_DIR":
            raw = environ.get("TALK2NAV_DATA") or environ.get("DATA_DIR")
        else:
            raw = environ.get(key)
        if raw is None or raw == "":
            continue
        if kind is int:
            try:
                out[key] = int(raw)
            except ValueError as e:
                msg = f"Environment variable {key} must be an integer, got {raw!r}."
                raise ValueError(msg) from e
        elif kind is bool:
            out[key] = raw.strip().lower() in {"1", "true", "yes", "on"}
        else:
            out[key] = raw
    return out


def default_database_url(data_dir: str | Path, region: str) -> str:
    """Return the embedded SQLite URL ``data/<region>/crowd/annotations.db``."""
    path = Path(data_dir) / region / "crowd" / "annotations.db"
    return f"sqlite:///{path}"


def platforms_in_use(config) -> tuple[str, ...]:
    """Return the crowd platforms the config enables, in a stable order."""
    raw = config.get("CROWD_PLATFORMS") or "selfhosted"
    if isinstance(raw, str):
        names = [p.strip().lower() for p in raw.split(",") if p.strip()]
    else:
        names = [str(p).strip().lower() for p in raw]
    known = ("selfhosted", "prolific", "mturk")
    bad = [n for n in names if n not in known]
    if bad:
        msg = f"CROWD_PLATFORMS names unknown platforms {bad!r}; choose from {list(known)!r}."
        raise ValueError(msg)
    return tuple(n for n in known if n in names)
