"""Panorama and view images, served only from inside ``data/<region>/panos``.

The requested path is resolved (symlinks included) and must stay inside the
resolved panos folder; ``..``, absolute paths and links that point elsewhere
get a 404. Only image files are served.
"""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path

from flask import Blueprint, abort, current_app, request
from werkzeug.http import http_date

from pipeline.artifacts import RegionPaths

from .importer import REGION_RE

bp = Blueprint("media", __name__, url_prefix="/media")

#: Browsers keep an image this long (seconds); its ETag lets them revalidate after.
MAX_AGE_S = 86_400
IMAGE_TYPES = {".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".png": "image/png", ".webp": "image/webp"}


#: How long a resolved panos folder is reused: re-pointing ``panos`` (a symlink) shows within this time.
ROOT_TTL_S = 2.0
_roots: dict[tuple[str, str], tuple[float, str]] = {}


def _panos_root(data_dir: str | Path, region: str) -> str:
    """Return the real path of the region's panos folder (resolved at most every ``ROOT_TTL_S``)."""
    key = (str(data_dir), region)
    hit = _roots.get(key)
    now = time.monotonic()
    if hit is None or now - hit[0] > ROOT_TTL_S:
        if len(_roots) > 1000:
            _roots.clear()
        hit = _roots[key] = (now, os.path.realpath(RegionPaths.of(region, data_dir).panos_dir))
    return hit[1]


def _plain_file_below(root: str, parts: tuple[str, ...]) -> str | None:
    """Return ``root/parts`` when no part is a symlink and it names a regular file; else None.

    This is what resolving finds when nothing on the way is a link, at one ``lstat``
    per part instead of one per part of the whole absolute path.
    """
    path = root
    for k, part in enumerate(parts):
        path = os.path.join(path, part)
        try:
            mode = os.lstat(path).st_mode
        except OSError:
            return None
        if not (stat.S_ISREG(mode) if k == len(parts) - 1 else stat.S_ISDIR(mode)):
            return None
    return path


def resolve_image(data_dir: str | Path, region: str, relpath: str) -> Path | None:
    """Return the real path of an image inside the region's panos folder, or None."""
    if not REGION_RE.fullmatch(region or "") or not relpath or len(relpath) > 500 or "\x00" in relpath:
        return None
    rel = Path(relpath)
    if rel.is_absolute() or ".." in rel.parts or relpath.startswith(("/", "\\")):
        return None
    if rel.suffix.lower() in IMAGE_TYPES:
        root_s = _panos_root(data_dir, region)
        plain = _plain_file_below(root_s, rel.parts)
        if plain is not None:
            return Path(plain)
    # A link on the way (it must stay inside the folder), or nothing there: resolve it all.
    root = RegionPaths.of(region, data_dir).panos_dir.resolve()
    try:
        target = (root / rel).resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    if not target.is_relative_to(root) or not target.is_file():
        return None
    if target.suffix.lower() not in IMAGE_TYPES:
        return None
    return target


@bp.get("/<region>/<path:relpath>")
def image(region: str, relpath: str):
    target = resolve_image(current_app.config["DATA_DIR"], region, relpath)
    if target is None:
        abort(404, description="There is no such image.")
    # Serve the bytes, not an open file: a browser that navigates away mid-response
    # would otherwise leave the file handle to the garbage collector. Views are small.
    # The headers are what send_file(max_age=MAX_AGE_S, conditional=True) sets, written
    # directly (a quarter of the request's time went to building them).
    # ``target`` is fully resolved, so a link in its place now was put there since: refuse it.
    try:
        fd = os.open(target, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        abort(404, description="There is no such image.")
    with open(fd, "rb") as fh:
        st = os.fstat(fh.fileno())
        body = fh.read()
    rv = current_app.response_class(body, mimetype=IMAGE_TYPES[target.suffix.lower()])
    rv.headers["Cache-Control"] = f"public, max-age={MAX_AGE_S}"
    rv.headers["Expires"] = http_date(time.time() + MAX_AGE_S)
    rv.headers["ETag"] = f'"{st.st_mtime_ns:x}-{st.st_size:x}"'
    rv.headers["Last-Modified"] = http_date(int(st.st_mtime))
    # Answers If-None-Match / If-Modified-Since with 304 and Range with 206, as send_file does.
    return rv.make_conditional(request, accept_ranges=True, complete_length=len(body))
