"""Database lifecycle: one engine per app, one session per request, migrations.

SQLite (the embedded default) runs in WAL mode with a busy timeout so several
gunicorn workers can share it; PostgreSQL is used when ``DATABASE_URL`` says so.
The schema is created and upgraded by Alembic, under a lock so that several
processes starting at once migrate exactly once.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import threading
import time
import weakref
from pathlib import Path
from typing import Iterator

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from flask import Flask, current_app, g
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
# Engine -> its SQLite write gate (None for an in-memory database).
_GATES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_PG_LOCK_KEY = 7_342_001  # arbitrary, constant: the advisory lock for migrations


def make_engine(url: str, *, busy_timeout_ms: int = 10_000) -> Engine:
    """Create an engine; SQLite gets WAL, a busy timeout and foreign keys."""
    u = sa.engine.make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        engine = sa.create_engine(
            url, connect_args={"timeout": busy_timeout_ms / 1000, "check_same_thread": False}
        )

        @sa.event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):
            # Let SQLAlchemy, not pysqlite, issue BEGIN so transactions are real.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA wal_autocheckpoint=10000")
            cur.close()

        on_disk = u.database and u.database != ":memory:"
        gate = _WriteGate(Path(u.database).with_suffix(".write.lock")) if on_disk else None

        @sa.event.listens_for(engine, "begin")
        def _sqlite_begin(conn):
            # Readers use a deferred BEGIN and stay concurrent under WAL. A
            # transaction opened by ``begin_write`` takes the write lock up front
            # (IMMEDIATE), so it waits on the busy timeout; a deferred reader that
            # later wrote could instead fail at once with "database is locked".
            # (Straight to pysqlite: these run on every request.)
            if conn.get_execution_options().get("t2n_write"):
                conn.info["t2n_gate"] = _begin_immediate(conn.connection.driver_connection, gate)
            else:
                conn.connection.driver_connection.execute("BEGIN")

        _GATES[engine] = gate
        return engine
    # READ COMMITTED (PostgreSQL's own default, pinned here): every statement reads
    # afresh, which the conditional UPDATEs in allocation.py and begin_write rely on.
    engine = sa.create_engine(url, pool_size=5, max_overflow=10, isolation_level="READ COMMITTED")
    _ping_when_idle(engine)
    return engine


PING_IDLE_S = 5.0  # a pooled connection idle for longer is pinged before use


def _ping_when_idle(engine: Engine) -> None:
    """Check a pooled connection before use, with a round trip only when it sat idle.

    ``pool_pre_ping`` pings on every checkout: one round trip per request, a tenth
    of a ranking answer's. A connection handed back a moment ago is alive unless the
    server went away in between; one idle for ``PING_IDLE_S`` or more (the server may have
    restarted, a proxy may have dropped it) is pinged. A failed check raises
    ``DisconnectionError``, on which the pool drops the connection and tries a new
    one (SQLAlchemy's documented pessimistic-disconnect recipe).
    """

    @sa.event.listens_for(engine, "checkin")
    def _idle_from(dbapi_conn, record):
        record.info["t2n_idle_since"] = time.monotonic()

    @sa.event.listens_for(engine, "checkout")
    def _check(dbapi_conn, record, proxy):
        since = record.info.pop("t2n_idle_since", None)
        if getattr(dbapi_conn, "closed", False):
            raise sa.exc.DisconnectionError("the pooled connection is closed")
        if since is None or time.monotonic() - since < PING_IDLE_S:
            return  # new, or back from use a moment ago
        try:
            engine.dialect.do_ping(dbapi_conn)
        except engine.dialect.loaded_dbapi.Error as e:
            raise sa.exc.DisconnectionError(f"the pooled connection failed its ping: {e}") from e


def _begin_immediate(dbapi_conn, gate: _WriteGate | None) -> _WriteGate | None:
    """Take the write gate (when there is one), then SQLite's write lock; return the gate held."""
    if gate is not None:
        gate.acquire()
    try:
        dbapi_conn.execute("BEGIN IMMEDIATE")
    except BaseException:
        if gate is not None:
            gate.release()
        raise
    return gate


class _WriteGate:
    """Serialise SQLite writers of all processes with a blocking ``flock``.

    SQLite's own busy handler polls with sleeps of up to 100 ms, which under load
    costs far more than the lock is held. A blocked ``flock`` wakes the moment the
    holder lets go, so writers queue instead of sleeping. Readers never take it.
    """

    def __init__(self, path: Path):
        self.path = path
        self._thread_lock = threading.RLock()  # re-entrant: a thread never deadlocks itself
        self._fd: int | None = None
        self._pid: int | None = None
        self._depth = 0

    def acquire(self) -> None:
        self._thread_lock.acquire()
        try:
            if self._fd is None or self._pid != os.getpid():  # first use, or a forked child
                self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
                self._pid = os.getpid()
                self._depth = 0
            if self._depth == 0:
                fcntl.flock(self._fd, fcntl.LOCK_EX)
            self._depth += 1
        except BaseException:
            self._thread_lock.release()
            raise

    def release(self) -> None:
        try:
            self._depth -= 1
            if self._depth == 0:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            self._thread_lock.release()


def _release_gate(session, transaction) -> None:
    # The root transaction ended (after the real COMMIT or ROLLBACK, or on close).
    if transaction.parent is None:
        session.info.pop("t2n_writing", None)
        gate = session.info.pop("t2n_gate", None)
        if gate is not None:
            gate.release()


class _AppDatabase(dict):
    """``app.extensions["t2n_db"]``: ``engine`` and ``sessionmaker``, made (and migrated) on first use.

    Making the engine creates a SQLite file and its folder, and ``AUTO_MIGRATE``
    writes the schema; a command that fails its checks first, or ``--help``,
    must leave no database behind, so nothing is made until a key is read.
    """

    def __init__(self, config):
        super().__init__()
        self._config = config
        self._lock = threading.Lock()

    def __missing__(self, key):
        if key not in ("engine", "sessionmaker"):
            raise KeyError(key)
        with self._lock:
            if "sessionmaker" not in self:
                cfg = self._config
                engine = make_engine(cfg["DATABASE_URL"], busy_timeout_ms=cfg["SQLITE_BUSY_TIMEOUT_MS"])
                if cfg.get("AUTO_MIGRATE"):
                    upgrade(engine)
                maker = sessionmaker(engine, expire_on_commit=False)
                sa.event.listen(maker, "after_transaction_end", _release_gate)
                dict.__setitem__(self, "engine", engine)
                dict.__setitem__(self, "sessionmaker", maker)
        return dict.__getitem__(self, key)


def init_app(app: Flask, *, lazy: bool = False) -> None:
    """Attach an engine and session factory to ``app`` (made now, or on first use when ``lazy``).

    Under ``AUTO_MIGRATE`` the schema is upgraded when the engine is made. Sessions
    are closed after requests.
    """
    app.extensions["t2n_db"] = _AppDatabase(app.config)
    if not lazy:
        app.extensions["t2n_db"]["engine"]
    app.teardown_appcontext(close_session)


def engine() -> Engine:
    return current_app.extensions["t2n_db"]["engine"]


def session() -> Session:
    """Return this request's session (opened on first use)."""
    if "db_session" not in g:
        g.db_session = current_app.extensions["t2n_db"]["sessionmaker"]()
    return g.db_session


def begin_write(s: Session) -> Session:
    """End the session's current transaction and open one meant for writing.

    On SQLite this is ``BEGIN IMMEDIATE``. On PostgreSQL (READ COMMITTED: each
    statement reads afresh) a transaction that has only read goes on and writes;
    ending it would cost a COMMIT, a new pool checkout and its ping for nothing.
    Objects already loaded stay usable (``expire_on_commit=False``).
    """
    bind = s.get_bind()
    if s.in_transaction() and not (s.new or s.dirty or s.deleted or s.info.get("t2n_writing")):
        if bind.dialect.name != "sqlite":
            s.info["t2n_writing"] = True
            return s
        # SQLite: end the read (a deferred BEGIN) and take the write lock on the same
        # connection, as ``s.commit()`` and a new checkout would, at a fraction of the cost.
        dbapi_conn = s.connection().connection.driver_connection
        dbapi_conn.execute("COMMIT")
        gate = _begin_immediate(dbapi_conn, _GATES.get(bind))
        if gate is not None:
            s.info["t2n_gate"] = gate  # released by _release_gate when this transaction ends
        s.info["t2n_writing"] = True
        return s
    s.commit()
    conn = s.connection(execution_options={"t2n_write": True})
    s.info["t2n_writing"] = True
    gate = conn.info.pop("t2n_gate", None)
    if gate is not None:
        s.info["t2n_gate"] = gate  # released by _release_gate when this transaction ends
    return s


class Direct:
    """A Core statement compiled once per dialect and run straight on the DBAPI cursor.

    For the ranking loop's two statements (the task page's read and, on
    PostgreSQL, the answer's one-statement store). There, SQLAlchemy's work on
    each execution (the cache key of a large statement, the execution context and
    result object, an ORM session around it) cost the app more CPU than the
    statement costs the database. The SQL, the bind types and the result types
    stay SQLAlchemy's own; only the execution is direct.

    Each statement runs alone, in autocommit (see ``autocommit``). The engine's
    ``before_cursor_execute`` and ``after_cursor_execute`` listeners still see it.
    """

    def __init__(self, stmt):
        self.stmt = stmt
        self._plans: dict[str, tuple] = {}

    def _plan(self, dialect) -> tuple:
        plan = self._plans.get(dialect.name)
        if plan is None:
            comp = self.stmt.compile(dialect=dialect)
            binds = {name: b for b, name in comp.bind_names.items()}
            procs = {name: b.type.dialect_impl(dialect).bind_processor(dialect) for name, b in binds.items()}
            fixed = {name: b.effective_value for name, b in binds.items() if not b.required}
            order = tuple(comp.positiontup) if comp.positional else None
            cols = list(self.stmt.exported_columns)  # a SELECT's columns, or those of RETURNING
            out = tuple((c.key, c.type.dialect_impl(dialect).result_processor(dialect, None)) for c in cols)
            plan = self._plans[dialect.name] = (comp.string, procs, fixed, order, out)
        return plan

    def first(self, conn: sa.Connection, params: dict) -> dict | None:
        """Run the statement on ``conn`` (from ``autocommit``); return its first row by column key, or None."""
        sql, procs, fixed, order, out = self._plan(conn.dialect)
        values = dict(fixed)
        for name, value in params.items():
            f = procs.get(name)
            values[name] = f(value) if f is not None and value is not None else value
        args = tuple(values[n] for n in order) if order is not None else values
        dbapi_conn = conn.connection.driver_connection
        cursor = dbapi_conn.cursor()
        try:
            events = conn.dispatch.before_cursor_execute or conn.dispatch.after_cursor_execute
            if events:
                conn.dispatch.before_cursor_execute(conn, cursor, sql, args, None, False)
            cursor.execute(sql, args)
            if events:
                conn.dispatch.after_cursor_execute(conn, cursor, sql, args, None, False)
            row = cursor.fetchone()
        except conn.dialect.loaded_dbapi.Error as e:
            # As SQLAlchemy would: its own exception class (IntegrityError, ...), and a
            # connection that was lost does not go back to the pool.
            if conn.dialect.is_disconnect(e, dbapi_conn, cursor):
                conn.invalidate(e)
            raise sa.exc.DBAPIError.instance(sql, args, e, conn.dialect.loaded_dbapi.Error,
                                             dialect=conn.dialect) from e
        finally:
            with contextlib.suppress(conn.dialect.loaded_dbapi.Error):  # its connection may be gone
                cursor.close()
        if row is None:
            return None
        return {key: (f(v) if f is not None else v) for (key, f), v in zip(out, row)}


@contextlib.contextmanager
def autocommit(engine: Engine) -> Iterator[sa.Connection]:
    """A pooled connection on which each statement is its own transaction (for ``Direct``).

    PostgreSQL: the ``AUTOCOMMIT`` isolation level, reset when the connection goes
    back to the pool. SQLite: its connections already leave BEGIN to SQLAlchemy
    (see ``make_engine``), so a statement run outside one commits by itself.
    """
    with engine.connect() as conn:
        if engine.dialect.name == "postgresql":
            conn.execution_options(isolation_level="AUTOCOMMIT")  # on this connection, in place
        yield conn


def close_session(exc=None) -> None:
    s = g.pop("db_session", None)
    if s is None:
        return
    try:
        if (exc is None and s.in_transaction() and not s.info.get("t2n_writing") and not (s.new or s.dirty or s.deleted)
                and s.get_bind().dialect.name == "postgresql"):
            # A transaction that only read: COMMIT ends it as ROLLBACK would, but psycopg
            # forgets its prepared statements on every ROLLBACK (and says DEALLOCATE ALL).
            s.commit()
    except sa.exc.SQLAlchemyError:
        log.warning("Ending a read-only transaction failed; rolling it back.", exc_info=True)
    finally:
        s.close()


@contextlib.contextmanager
def _migration_lock(engine: Engine) -> Iterator[sa.Connection | None]:
    url = engine.url
    if url.get_backend_name() == "sqlite":
        db = url.database
        if not db or db == ":memory:":
            yield None
            return
        lock_path = Path(db).with_suffix(".migrate.lock")
        with open(lock_path, "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield None
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)
    else:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT pg_advisory_lock(:k)"), {"k": _PG_LOCK_KEY})
            conn.commit()
            try:
                yield None
            finally:
                conn.execute(sa.text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_LOCK_KEY})
                conn.commit()


def alembic_config(engine: Engine) -> Config:
    """The Alembic configuration for ``engine``: this package's migrations, run on that engine."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False).replace("%", "%%"))
    cfg.attributes["engine"] = engine
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Run Alembic migrations up to ``revision`` (once, even with many processes)."""
    with _migration_lock(engine):
        command.upgrade(alembic_config(engine), revision)


def current_revision(engine: Engine) -> str | None:
    """The schema revision the database is at (None for an empty database)."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()
