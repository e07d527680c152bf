"""Objects read from a region's files once per process, and read again when those files change.

The walk graph (``navigation.region_graph``) and the imagery index
(``imagery.region_imagery``) are asked for on every follow step. Reading the
files' modification times each time was a fifth of a step's CPU (a ``stat`` per
file, a ``realpath`` per call), so the times are looked at again only when
``CHECK_EVERY_S`` has passed for that key: a pipeline stage that rewrites a
region's graph or panoramas is seen within that second.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Generic, Hashable, Sequence, TypeVar

T = TypeVar("T")

#: Seconds a key's file times are trusted before they are read again.
CHECK_EVERY_S = 1.0


def mtime(p: Path) -> float:
    """The file's modification time, 0 when it is missing or unreadable."""
    try:
        return p.stat().st_mtime
    except OSError:
        return 0.0


@dataclass
class _Entry(Generic[T]):
    times: tuple[float, ...]
    value: T
    checked: float


class Reloading(Generic[T]):
    """One object per key, built from files and built again when their modification times change."""

    def __init__(self) -> None:
        self._entries: dict[Hashable, _Entry[T]] = {}
        self._lock = threading.Lock()

    def get(self, key: Hashable, files: Callable[[], Sequence[Path]], build: Callable[[tuple[float, ...]], T]) -> T:
        """Return the object for ``key``: ``build(times)`` when the times (``mtime``) of ``files()`` changed.

        Within ``CHECK_EVERY_S`` of the last look the cached object is returned
        without reading the times (nor calling ``files``). ``build`` may raise;
        nothing is cached then.
        """
        now = time.monotonic()
        with self._lock:
            hit = self._entries.get(key)
            if hit is not None and now - hit.checked < CHECK_EVERY_S:
                return hit.value
        times = tuple(mtime(p) for p in files())
        with self._lock:
            hit = self._entries.get(key)
            if hit is None or hit.times != times:
                hit = _Entry(times, build(times), now)
                self._entries[key] = hit
            hit.checked = now
            return hit.value

    def clear(self) -> None:
        """Forget every object (the next ``get`` builds again)."""
        with self._lock:
            self._entries.clear()
