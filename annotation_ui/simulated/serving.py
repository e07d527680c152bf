"""Serve an app on a local socket for a crowd pass: from a thread of this process, or from forked processes.

A crowd pass drives the app over HTTP from simulated workers in this process. One
process serving them shares one interpreter lock with the workers, so on a
machine with several cores most of them idle while a follow walk's steps queue
up. ``local_server(app, processes=N)`` forks N server processes after the app is
made (they share the app's code, config and any test's patches, as a pre-forking
server's workers do), each a threaded server on one listening socket that the
kernel hands connections from; ``processes=1`` serves from a thread here.

The app's database engine is disposed of before the fork and in each child, so no
connection is shared across processes (SQLAlchemy's rule for forked pools).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import threading
import time
from typing import Iterator

from werkzeug.serving import make_server

log = logging.getLogger(__name__)

#: Seconds a forked server is given to exit after SIGTERM before it is killed.
STOP_TIMEOUT_S = 10.0


def server_processes(app, asked: int | None = None) -> int:
    """How many server processes a crowd pass on ``app`` uses: ``asked``, else one per core on PostgreSQL.

    SQLite takes one writer at a time whatever serves it, and a fork costs more
    than it saves on the demo's few hundred requests, so it keeps one.
    """
    if asked is not None:
        if asked < 1:
            msg = f"--server-processes must be 1 or more, got {asked!r}."
            raise ValueError(msg)
        return asked
    if app.extensions["t2n_db"]["engine"].dialect.name != "postgresql":
        return 1
    return max(1, min(4, os.cpu_count() or 1))


@contextlib.contextmanager
def local_server(app, *, processes: int = 1) -> Iterator[str]:
    """Serve ``app`` on 127.0.0.1 (a free port) while the block runs; yield its base URL."""
    if processes <= 1 or not hasattr(os, "fork"):
        server = make_server("127.0.0.1", 0, app, threaded=True)
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            yield f"http://127.0.0.1:{server.server_port}"
        finally:
            server.shutdown()
            thread.join(timeout=STOP_TIMEOUT_S)
            server.server_close()
        return
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    sock.listen(256)
    port = sock.getsockname()[1]
    engine = app.extensions["t2n_db"]["engine"]
    engine.dispose()  # no pooled connection crosses the fork
    pids = []
    try:
        for _ in range(processes):
            pid = os.fork()
            if pid == 0:  # pragma: no cover  (the child: it serves until SIGTERM and never returns)
                _serve_child(app, sock, port)
            pids.append(pid)
        log.info("Serving the app on http://127.0.0.1:%s from %s processes", port, processes)
        yield f"http://127.0.0.1:{port}"
    finally:
        sock.close()
        _stop(pids)


def _serve_child(app, sock: socket.socket, port: int) -> None:  # pragma: no cover  (runs in a forked child)
    code = 0
    try:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the parent, which stops the children
        app.extensions["t2n_db"]["engine"].dispose(close=False)  # the parent's connections stay the parent's
        server = make_server("127.0.0.1", port, app, threaded=True, fd=sock.fileno())
        server.serve_forever()
    except BaseException:  # noqa: BLE001  (a child must never return into the parent's code)
        log.exception("A forked app server stopped")
        code = 1
    finally:
        os._exit(code)


def _stop(pids: list[int]) -> None:
    """SIGTERM the forked servers, wait for them, and SIGKILL any that outlive ``STOP_TIMEOUT_S``."""
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for pid in pids:
        with contextlib.suppress(ChildProcessError):
            while os.waitpid(pid, os.WNOHANG) == (0, 0):
                if time.monotonic() >= deadline:
                    os.kill(pid, signal.SIGKILL)
                    os.waitpid(pid, 0)
                    break
                time.sleep(0.02)
