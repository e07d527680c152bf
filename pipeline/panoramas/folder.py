"""The user's own panoramas: a folder of equirectangular images plus a CSV.

The CSV (default ``<folder>/index.csv``) has a header and the columns
``file, lat, lon, heading[, date]``: ``file`` relative to the folder, WGS84
degrees, ``heading`` the compass bearing (0 = north, clockwise) the image's
centre column faces, and an optional capture date. Each node snaps to the
nearest image within ``radius_m`` (a k-d tree on local metres). Every bad row is
reported at once with its row number before any work starts; an image that is
not 2:1 is rejected for the nodes that snap to it, with the reason recorded.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from core.errors import InputFileError
from core.geo import LocalProjection, haversine_m

from .base import PanoRequest, PanoResult, PanosConfig

REQUIRED = ("file", "lat", "lon", "heading")


class FolderProvider:
    name = "folder"
    cpu_bound = False

    def __init__(self, settings: PanosConfig):
        self.cfg = settings
        self.folder = Path(settings.folder).expanduser()
        if not self.folder.is_dir():
            msg = f"The panorama folder {str(self.folder)!r} does not exist or is not a directory."
            raise InputFileError(msg)
        self.csv_path = Path(settings.folder_csv).expanduser() if settings.folder_csv else self.folder / "index.csv"
        self.rows = read_folder_csv(self.csv_path, self.folder)
        lat = np.array([r["lat"] for r in self.rows])
        lon = np.array([r["lon"] for r in self.rows])
        self.proj = LocalProjection(float(lat.mean()), float(lon.mean()))
        x, y = self.proj.to_xy(lat, lon)
        self.tree = cKDTree(np.column_stack([x, y]))

    def fetch(self, request: PanoRequest) -> PanoResult:
        x, y = self.proj.to_xy(request.lat, request.lon)
        # Search a little wider on the plane, then decide on the haversine distance.
        _, idx = self.tree.query([float(x), float(y)], k=1, distance_upper_bound=self.cfg.radius_m * 1.01)
        if idx >= len(self.rows):
            return PanoResult.missing(f"no image in {str(self.csv_path)!r} within {self.cfg.radius_m:g} m")
        row = self.rows[int(idx)]
        d = float(haversine_m(request.lat, request.lon, row["lat"], row["lon"]))
        if d > self.cfg.radius_m:
            return PanoResult.missing(
                f"no image in {str(self.csv_path)!r} within {self.cfg.radius_m:g} m (nearest {d:.0f} m)")
        path = self.folder / row["file"]
        from PIL import Image

        try:
            with Image.open(path) as im:
                w, h = im.size
        except (OSError, SyntaxError) as e:
            return PanoResult.failed(f"{str(path)!r} (CSV row {row['row']}) is not a readable image ({e})")
        if w != 2 * h:
            return PanoResult.failed(
                f"{str(path)!r} (CSV row {row['row']}) is {w} x {h}, not a 2:1 equirectangular panorama"
            )
        try:
            data = path.read_bytes()
        except OSError as e:
            return PanoResult.failed(f"{str(path)!r} cannot be read ({e.strerror})")
        return PanoResult(
            status="found",
            image=data,
            source_pano_id=row["file"],
            pano_lat=row["lat"],
            pano_lon=row["lon"],
            north_offset_deg=row["heading"] % 360.0,
            capture_date=row["date"],
            attribution=self.cfg.folder_attribution,
            license=self.cfg.folder_license,
        )


def read_folder_csv(csv_path: Path, folder: Path) -> list[dict]:
    """Read and validate the folder CSV; raise one ``InputFileError`` listing every bad row."""
    if not csv_path.is_file():
        msg = (f"The folder provider needs {str(csv_path)!r} with columns file,lat,lon,heading[,date]; "
               "it does not exist.")
        raise InputFileError(msg)
    with open(csv_path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.DictReader(fh)
        header = [c.strip().lower() for c in (reader.fieldnames or [])]
        missing = [c for c in REQUIRED if c not in header]
        if missing:
            msg = (
                f"{str(csv_path)!r} row 1: the header must name the columns file,lat,lon,heading[,date]; "
                f"missing {', '.join(missing)} (got {', '.join(header) or 'nothing'})."
            )
            raise InputFileError(msg)
        reader.fieldnames = header
        rows, problems = [], []
        for n, raw in enumerate(reader, start=2):  # row 1 is the header
            if all((v or "").strip() == "" for k, v in raw.items() if k is not None):
                continue
            row, bad = _parse_row(raw, folder)
            if bad:
                problems.append(f"row {n}: " + ", ".join(bad))
            else:
                row["row"] = n
                rows.append(row)
    if problems:
        shown = problems[:20] + ([f"and {len(problems) - 20} more bad rows"] if len(problems) > 20 else [])
        msg = f"{str(csv_path)!r} has bad rows: " + "; ".join(shown) + "."
        raise InputFileError(msg)
    if not rows:
        msg = f"{str(csv_path)!r} lists no images; add rows file,lat,lon,heading[,date]."
        raise InputFileError(msg)
    return rows


def _parse_row(raw: dict, folder: Path) -> tuple[dict, list[str]]:
    bad = []
    out: dict = {}
    if None in raw:
        bad.append(f"{len(raw[None])} extra column(s)")
    file = (raw.get("file") or "").strip()
    if not file:
        bad.append("file is empty")
    elif not (folder / file).is_file():
        bad.append(f"file {file!r} does not exist in {str(folder)!r}")
    out["file"] = file
    for col, lo, hi in (("lat", -90.0, 90.0), ("lon", -180.0, 180.0), ("heading", -360.0, 360.0)):
        text = (raw.get(col) or "").strip()
        try:
            v = float(text)
        except ValueError:
            bad.append(f"{col} {text!r} is not a number")
            continue
        if not math.isfinite(v) or not lo <= v <= hi:
            bad.append(f"{col} {text!r} is outside [{lo:g}, {hi:g}]")
            continue
        out[col] = v
    date = (raw.get("date") or "").strip()
    out["date"] = date or None
    return out, bad
