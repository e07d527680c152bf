"""The per-node stages on a Dask cluster: ``--scheduler``, ``[compute] scheduler``, ``$DASK_SCHEDULER_ADDRESS``.

Without any of the three a stage runs on this machine as it always has. With
one (the flag first, then the environment variable, then the region's TOML):

- ``local:N``: a ``LocalCluster`` of N worker processes with one thread each,
  started by the stage and closed when it ends;
- ``tcp://host:8786`` (any Dask address): a running ``dask scheduler`` and the
  ``dask worker`` processes connected to it, on as many machines as you like
  (docs/CLUSTER.md);
- ``none``: this machine's pool, whatever the environment or the TOML say.

What a task is: a pure function of one chunk of nodes, views or routes and of
the inputs every task of the stage shares. The shared inputs are scattered once
to every worker (:meth:`Cluster.share`), never sent per task; a chunk is small
(node ids and coordinates, a route's nodes and scores, a few encoded views).
A task returns encoded images and records and writes no file: no filesystem is
shared with the workers. :meth:`Cluster.map_chunks` yields each chunk's result
once, as it finishes, keyed by the chunk's number, and the stage writes it with
its usual atomic, resumable writer, so its journal, resume and checksums behave
as in a local run, and its artifacts are byte for byte those of a local run
(the chunks are cut the same way every run, and each item is computed by the
same function as locally).

Faults: a worker that dies mid-task has its tasks re-run elsewhere by the
scheduler; a chunk whose result arrives twice is written once. A scheduler that
cannot be reached is one :class:`SchedulerError` line (exit status 2) naming
the address and the setting it came from; a scheduler lost mid-stage, or a
chunk whose workers keep dying, stops the stage like a kill: what was written
is kept and the same command resumes.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from core.errors import Talk2NavError

from .config import RegionConfig, check_scheduler, compute_config

log = logging.getLogger(__name__)

#: The environment variable naming the scheduler (Dask's own name for it).
ENV_VAR = "DASK_SCHEDULER_ADDRESS"
#: Loggers that narrate a cluster's life at INFO.
QUIET_LOGGERS = ("distributed", "tornado", "bokeh")
#: Dask settings for the ``local:N`` workers (remote workers take the same as ``DASK_*`` variables, docs/CLUSTER.md):
#:
#: - no statistical profiler (it samples every thread's stack every 10 ms: 7 to 11 % of a render worker's CPU);
#: - no ``MALLOC_TRIM_THRESHOLD_=65536`` in the workers' environment (the nanny's default). Setting it turns off
#:   glibc's adaptive mmap threshold, so every array over 128 KiB is mapped afresh and page-faulted in: a
#:   1024 x 512 rendered node took 4,100 page faults and 16 ms (19 %) more CPU with it than without (150 faults).
LOCAL_CLUSTER_CONFIG = {"distributed.worker.profile.enabled": False,
                        "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
#: Chunks in flight per worker thread: enough to keep every worker busy while the client writes.
WINDOW_PER_THREAD = 3


class SchedulerError(Talk2NavError, ConnectionError):
    """The Dask scheduler cannot be reached, has no workers, or was lost mid-stage."""


@dataclass(frozen=True)
class Scheduler:
    """Where a stage's tasks go: a Dask address (or ``local:N``) and the setting that named it."""

    address: str
    #: ``--scheduler``, ``$DASK_SCHEDULER_ADDRESS`` or ``<toml> [compute] scheduler``: named in every error.
    source: str
    connect_timeout_s: float = 10.0

    @property
    def local_workers(self) -> int:
        """N for ``local:N`` (a cluster the stage starts), 0 for the address of a running scheduler."""
        return int(self.address.split(":", 1)[1]) if self.address.startswith("local:") else 0


def resolve_scheduler(flag: str | None, region: RegionConfig | None = None, *,
                      environ: Mapping[str, str] | None = None) -> Scheduler | None:
    """The scheduler a stage is asked to use: ``--scheduler``, else ``$DASK_SCHEDULER_ADDRESS``, else the TOML.

    ``None`` (this machine's pool) when none names one, or when the first that
    does says ``none``. A malformed address raises one ``ConfigError`` naming
    where it came from.
    """
    environ = os.environ if environ is None else environ
    cfg = compute_config(region)
    where = f"{region._where()} [compute] scheduler" if region is not None else "[compute] scheduler"
    for value, source in ((flag, "--scheduler"), (environ.get(ENV_VAR), f"${ENV_VAR}"), (cfg.scheduler, where)):
        if value is not None and value.strip():
            if value.strip().lower() == "none":
                return None
            return Scheduler(check_scheduler(value, where=source), source, float(cfg.connect_timeout_s))
    return None


def add_scheduler_argument(parser) -> None:
    """``--scheduler ADDRESS`` on a stage's command line (the stages that can run on a Dask cluster)."""
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="a Dask scheduler (tcp://host:8786) or local:N (N worker processes here) to run the "
                             f"work on; 'none' for this machine's pool (default: ${ENV_VAR}, else the region's "
                             "[compute] scheduler, else this machine's pool; docs/CLUSTER.md)")


def _nbytes(obj: Any) -> int:
    return len(pickle.dumps(obj, protocol=5))


def _sizeof(obj: Any) -> int:
    """Dask's own estimate (exact for bytes, sampled for long lists): a result is not pickled again to count it."""
    from dask.sizeof import sizeof  # noqa: PLC0415  (dask loads only with a scheduler)

    return int(sizeof(obj))


def _first_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0].rstrip(" .:")


class Cluster:
    """A connection to a Dask scheduler, for one stage: ``with Cluster(scheduler) as cluster: ...``.

    ``local:N`` starts a ``LocalCluster`` (N processes, one thread each) and
    closes it on exit. ``Cluster.attach(client)`` wraps a client someone else
    opened (tests, benchmarks), which is left open.
    """

    def __init__(self, scheduler: Scheduler):
        self.scheduler = scheduler
        self.client = None
        self._local = None
        self._owned = True
        #: Bytes sent to and received from the workers: the shared inputs (once per worker) and the chunks
        #: as pickled, the results as ``dask.sizeof`` counts them (Dask's own framing adds a little).
        self.bytes_shared = self.bytes_sent = self.bytes_received = 0
        self.tasks = 0

    @classmethod
    def attach(cls, client) -> Cluster:
        """Use an open ``distributed.Client`` (not closed on exit)."""
        c = cls(Scheduler(str(client.scheduler.address), "an open client"))
        c.client, c._owned = client, False
        return c

    # ------------------------------------------------------------------ connecting

    def __enter__(self) -> Cluster:
        if self.client is None:
            self._connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _connect(self) -> None:
        import dask  # noqa: PLC0415  (a second of imports, only with a scheduler)
        from distributed import Client, LocalCluster  # noqa: PLC0415

        s = self.scheduler
        for name in QUIET_LOGGERS:  # Dask logs every worker's comings and goings at INFO; keep the stage's lines
            if logging.getLogger(name).getEffectiveLevel() < logging.WARNING:
                logging.getLogger(name).setLevel(logging.WARNING)
        try:
            if s.local_workers:
                with dask.config.set(LOCAL_CLUSTER_CONFIG):
                    self._local = LocalCluster(n_workers=s.local_workers, threads_per_worker=1, processes=True,
                                               dashboard_address=":0", silence_logs=logging.ERROR)
                self.client = Client(self._local, timeout=s.connect_timeout_s)
            else:
                self.client = Client(s.address, timeout=s.connect_timeout_s)
        except (OSError, TimeoutError, RuntimeError) as e:
            self.close()
            if s.local_workers:
                msg = (f"Cannot start {s.local_workers} local Dask worker processes (from {s.source}: "
                       f"{s.address!r}): {_first_line(e)}; ask for fewer, or leave {s.source} out.")
                raise SchedulerError(msg) from None
            msg = (f"Cannot reach the Dask scheduler at {s.address!r} (from {s.source}) within "
                   f"{s.connect_timeout_s:g} s ({_first_line(e)}); start it with `dask scheduler` and "
                   f"`dask worker {s.address}`, fix the address, or leave {s.source} out to run on this machine.")
            raise SchedulerError(msg) from None
        try:
            self.client.wait_for_workers(1, timeout=s.connect_timeout_s)
        except (OSError, TimeoutError) as e:
            self.close()
            msg = (f"The Dask scheduler at {s.address!r} (from {s.source}) has no worker after "
                   f"{s.connect_timeout_s:g} s ({_first_line(e)}); start one with `dask worker {s.address}`.")
            raise SchedulerError(msg) from None
        log.info("Dask scheduler %s (from %s): %s workers, %s threads; dashboard %s", s.address, s.source,
                 f"{self.n_workers:,}", f"{self.n_threads:,}", self.dashboard)

    @property
    def dashboard(self) -> str:
        """The Dask dashboard's address (its pages need ``bokeh`` installed beside the scheduler)."""
        try:
            return str(self.client.dashboard_link)
        except Exception:  # an older scheduler without a dashboard
            return "(none)"

    @property
    def n_workers(self) -> int:
        return len(self.client.scheduler_info(n_workers=-1).get("workers", {}))

    @property
    def n_threads(self) -> int:
        return int(sum(self.client.nthreads().values()))

    def close(self) -> None:
        """Close the client and the local cluster this object opened (quietly: it may be gone already)."""
        if self._owned:
            lost = self.client is not None and self.client.status not in ("running", "newly-created")
            quiet = [logging.getLogger(n) for n in ("distributed", "tornado")] if lost else []
            levels = [q.level for q in quiet]
            for q in quiet:  # a lost scheduler: its reconnect attempts would log tracebacks on the way out
                q.setLevel(logging.CRITICAL)
            try:
                for thing in (self.client, self._local):
                    if thing is not None:
                        try:
                            thing.close(timeout=5)
                        except Exception as e:  # the scheduler is gone; nothing of ours is left to close
                            log.debug("closing %r: %s", thing, e)
            finally:
                for q, level in zip(quiet, levels):
                    q.setLevel(level)
        self.client = self._local = None

    # ------------------------------------------------------------------ work

    def share(self, obj: Any):
        """Send ``obj`` once to every worker (scattered, broadcast); pass the result as a task argument."""
        fut = self.client.scatter([obj], broadcast=True, hash=False)[0]
        self.bytes_shared += _nbytes(obj) * max(1, self.n_workers)
        return fut

    def map_chunks(self, fn: Callable, chunks: Sequence, *shared, name: str,
                   window: int | None = None) -> Iterator[tuple[int, Any]]:
        """Run ``fn(*shared, chunk)`` on the workers for every chunk; yield ``(chunk number, result)`` as each ends.

        At most ``window`` chunks are in flight (default: ``WINDOW_PER_THREAD``
        per worker thread), so neither the workers nor the client hold more
        than that many results. Every chunk is yielded exactly once: a result
        that arrives again (a task re-run after its worker died) is dropped.
        An error raised by ``fn`` is raised here as it was; a chunk that cannot
        be finished raises :class:`SchedulerError`.
        """
        from distributed import as_completed  # noqa: PLC0415

        window = max(1, window or WINDOW_PER_THREAD * max(1, self.n_threads))
        run = uuid.uuid4().hex[:12]
        todo = iter(enumerate(chunks))
        pending: dict[str, tuple[int, Any]] = {}  # key -> (chunk number, future)
        done: set[int] = set()
        queue = as_completed(with_results=True, raise_errors=False)

        def submit() -> bool:
            try:
                i, chunk = next(todo)
            except StopIteration:
                return False
            fut = self.client.submit(fn, *shared, chunk, key=f"{name}-{run}-{i}", pure=False)
            pending[fut.key] = (i, fut)
            self.bytes_sent += _nbytes(chunk)
            self.tasks += 1
            queue.add(fut)
            return True

        try:
            while len(pending) < window and submit():
                pass
            for fut, result in queue:
                i = pending.pop(fut.key, (None, None))[0]
                self._check(fut, result, i, name)
                fut.release()
                if i is None or i in done:
                    log.debug("%s: chunk %s arrived again; dropped", name, i)
                    continue
                done.add(i)
                self.bytes_received += _sizeof(result)
                yield i, result
                while len(pending) < window and submit():
                    pass
        finally:
            if pending:  # the caller stopped early (an error, Ctrl-C): drop what is still queued
                try:
                    self.client.cancel([f for _, f in pending.values()])
                except Exception as e:  # a lost scheduler: nothing is queued any more
                    log.debug("cancelling %s chunks: %s", name, e)
        missing = len(chunks) - len(done)
        if missing:
            msg = (f"{missing:,} of the {len(chunks):,} {name} chunks never came back from the Dask scheduler at "
                   f"{self.scheduler.address!r}; what was written is kept: run the same command again.")
            raise SchedulerError(msg)

    def _check(self, fut, result, i: int | None, name: str) -> None:
        """Raise for a chunk that did not finish: the task's own error, dead workers, a lost scheduler."""
        from distributed.scheduler import KilledWorker  # noqa: PLC0415

        if fut.status == "finished":
            return
        resume = "what was written is kept: run the same command again to resume"
        where = f"the Dask scheduler at {self.scheduler.address!r} (from {self.scheduler.source})"
        if self.client.status != "running":
            msg = f"Lost {where} in the middle of the {name} stage; {resume}."
            raise SchedulerError(msg)
        if fut.status != "error":  # cancelled on the scheduler: say, every worker holding the shared inputs died
            msg = (f"{where[0].upper()}{where[1:]} dropped {name} chunk {i} ({_first_line(result)}); {resume}.")
            raise SchedulerError(msg)
        if isinstance(fut.exception(), KilledWorker):
            msg = (f"{name} chunk {i} killed every worker that ran it ({_first_line(fut.exception())}); give the "
                   f"workers more memory (`dask worker --memory-limit`) or run without a scheduler; {resume}.")
            raise SchedulerError(msg)
        fut.result()  # the task's own exception (a Talk2NavError the stage reports, or a bug), raised here


@contextlib.contextmanager
def connected(scheduler: Scheduler | Cluster | None) -> Iterator[Cluster | None]:
    """The open cluster for ``scheduler``: connected here and closed after, as it came when already open, or None."""
    if isinstance(scheduler, Scheduler):
        with Cluster(scheduler) as cluster:
            yield cluster
    else:
        yield scheduler


def chunked(items: Sequence, size: int) -> list[Sequence]:
    """``items`` cut into consecutive chunks of ``size`` (the last one shorter): the same chunks every run."""
    size = max(1, int(size))
    return [items[i:i + size] for i in range(0, len(items), size)]
