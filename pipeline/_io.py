"""Atomic file output: every artifact is written to a temporary file, then renamed.

A crash, a kill or a full disk therefore never leaves a half-written artifact
under its final name. The renamed file gets the mode a plain ``open()`` would
give it under the process umask (``0o666 & ~umask``), not the 0600 of the
temporary file, unless the caller asks for another ``mode`` (a secret: 0600).
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path
from typing import Iterable

import pandas as pd

from navigation._io import (  # noqa: F401  (moved to navigation; one implementation)
    atomic_path,
    current_umask,
    default_file_mode,
    read_jsonl,
    write_bytes,
    write_json,
    write_text,
)


def write_jsonl(path: str | os.PathLike, records: Iterable[dict]) -> int:
    """Write one JSON object per line atomically; return the number of lines."""
    n = 0
    with atomic_path(path) as tmp:
        opener = gzip.open if str(path).endswith(".gz") else open
        with opener(tmp, "wt", encoding="utf-8") as fh:
            for rec in records:
                fh.write(json.dumps(rec, sort_keys=True, ensure_ascii=False))
                fh.write("\n")
                n += 1
    return n


def write_parquet(path: str | os.PathLike, df: pd.DataFrame) -> None:
    """Write a DataFrame (or GeoDataFrame) to Parquet atomically."""
    with atomic_path(path) as tmp:
        df.to_parquet(tmp, index=False)


def publish_tree(root: str | os.PathLike, *, file_mode: int = 0o644, dir_mode: int = 0o755) -> None:
    """Give every folder (``root`` included) ``dir_mode`` and every file ``file_mode``, whatever the umask.

    For a tree other people, a web server or a tarball must read (a release).
    Symbolic links are left as they are.
    """
    root = Path(root)
    os.chmod(root, dir_mode)
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames:
            p = os.path.join(dirpath, name)
            if not os.path.islink(p):
                os.chmod(p, dir_mode)
        for name in filenames:
            p = os.path.join(dirpath, name)
            if not os.path.islink(p):
                os.chmod(p, file_mode)


def sha256_file(path: str | os.PathLike) -> str:
    """Return the hex SHA-256 of a file, read in 1 MiB chunks."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
