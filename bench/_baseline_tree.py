"""Side-by-side helpers of the stage benchmarks: a baseline commit's packages, and one measured subprocess.

:func:`baseline_tree` writes a git revision's packages into a folder with
``git archive`` (read-only on the repository: no worktree, index or branch
changes), so a stage can run from it as ``python -m <package>`` with that
folder as the working directory. :func:`run_measured` runs a command and
returns its wall time, CPU time and peak RSS, children included (``wait4``).
"""

from __future__ import annotations

import io
import os
import subprocess
import tarfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: The packages a stage may import.
PACKAGES = ("core", "navigation", "pipeline", "ranking", "annotation_ui")


def baseline_tree(rev: str, dest: Path) -> Path:
    """Write the packages of git revision ``rev`` into ``dest`` (made if needed); return ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, *PACKAGES], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def commit_of(rev: str) -> str:
    """The short hash of ``rev``."""
    return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], check=True, capture_output=True,
                          text=True).stdout.strip()


def run_measured(argv: list[str], *, cwd: Path, env: dict | None = None, log: Path | None = None) -> dict:
    """Run ``argv`` in ``cwd``; return ``rc``, ``wall_s``, ``cpu_s`` and ``peak_rss_mib``.

    CPU is user + system, waited-for children included; peak RSS is the largest of the process and those
    children (``ru_maxrss``), not their sum.
    Output goes to ``log`` (or is discarded).
    """
    out = open(log, "w", encoding="utf-8") if log else subprocess.DEVNULL
    try:
        t = time.perf_counter()
        proc = subprocess.Popen(argv, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
        proc.returncode = os.waitstatus_to_exitcode(status)
    finally:
        if log:
            out.close()
    return {"rc": proc.returncode, "wall_s": round(wall, 2), "cpu_s": round(ru.ru_utime + ru.ru_stime, 2),
            "peak_rss_mib": round(ru.ru_maxrss / 1024)}
