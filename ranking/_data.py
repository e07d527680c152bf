"""Shared readers: the panos index, route sequences, image files and the uint8 image cache."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from core.errors import ConfigError, InputFileError
from core.io import read_jsonl
from pipeline.artifacts import PANO_INDEX_COLUMNS, read_pano_index

#: The unit a worker judges -> the index column holding its image path.
UNIT_COLUMNS = {"front": "view_front", "panorama": "path"}
#: Columns the ranking stages need of a panorama index (docs/ARTIFACTS.md, panos/).
INDEX_COLUMNS = PANO_INDEX_COLUMNS


def region_of(panos_dir: str | Path) -> str:
    """Return the region a panos folder belongs to: ``data/<region>/panos`` -> ``<region>``."""
    p = Path(panos_dir).resolve()
    return p.parent.name if p.name == "panos" else p.name


def check_unit(unit: str) -> str:
    """Return ``unit`` when it is a judged unit (``front`` or ``panorama``); raise naming the choices."""
    if unit not in UNIT_COLUMNS:
        msg = f"unit must be one of {sorted(UNIT_COLUMNS)}, got {unit!r}."
        raise ConfigError(msg)
    return unit


def load_index(panos_dir: str | Path, *, unit: str = "front", region: str | None = None) -> pd.DataFrame:
    """Read ``index.parquet``; add ``region``, ``image_rel`` and ``image_path`` (absolute) for ``unit``."""
    check_unit(unit)
    panos_dir = Path(panos_dir)
    path = panos_dir / "index.parquet"
    if not path.is_file():
        msg = (f"No panorama index at {str(path)!r}; build the panoramas first with "
               f"`python -m pipeline panos ... --out {str(panos_dir)}`.")
        raise InputFileError(msg)
    df = read_pano_index(panos_dir, INDEX_COLUMNS)  # unreadable or incomplete: one error naming `make panos`
    dup = df["pano_id"][df["pano_id"].duplicated()]
    if len(dup):
        msg = f"{str(path)!r} repeats pano_id values, e.g. {sorted(set(dup))[:3]!r}; pano_id must be unique per row."
        raise InputFileError(msg)
    col = UNIT_COLUMNS[unit]
    df = df.copy()
    df["region"] = region or region_of(panos_dir)
    df["image_rel"] = df[col].astype(str)
    df["image_path"] = [str(panos_dir / p) for p in df["image_rel"]]
    return df.reset_index(drop=True)


def load_sequences(panos_dir: str | Path) -> list[dict]:
    """Read ``sequences.jsonl`` (route node order), or return [] when the folder has none."""
    path = Path(panos_dir) / "sequences.jsonl"
    return read_jsonl(path) if path.is_file() else []


def check_files_exist(paths: list[str], *, what: str) -> None:
    """Raise naming a few of ``paths`` that are not files (``what`` says what they are)."""
    missing = [p for p in paths if not Path(p).is_file()]
    if missing:
        msg = (f"{len(missing):,} {what} are missing on disk, e.g. {missing[:3]!r}; "
               "rebuild the panoramas or point --panos at the right folder.")
        raise InputFileError(msg)


def read_image_rgb(path: str | Path, size: int | None = None) -> np.ndarray:
    """Return an image as ``(H, W, 3)`` uint8, resized to ``size`` x ``size`` when given."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            if size is not None:
                im.draft("RGB", (size, size))  # JPEG: decode at reduced scale, much faster
            im = im.convert("RGB")
            if size is not None and im.size != (size, size):
                im = im.resize((size, size), Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8)
    except OSError as e:
        msg = f"Cannot read image {str(path)!r} ({e}); rebuild the panoramas."
        raise InputFileError(msg) from e


def quiet() -> bool:
    """Return True when progress bars are off (``python -m pipeline -q`` sets TQDM_DISABLE).

    Read at call time: tqdm itself reads the variable only when it is first imported.
    """
    return bool(os.environ.get("TQDM_DISABLE"))


def load_image_cache(paths: list[str], size: int, *, desc: str = "loading images"):
    """Decode and resize every image once into one uint8 tensor ``(N, 3, size, size)``."""
    import torch

    check_files_exist(paths, what="images")
    out = torch.empty((len(paths), 3, size, size), dtype=torch.uint8)
    for i, p in enumerate(tqdm(paths, desc=desc, unit="img", leave=False, disable=quiet())):
        out[i] = torch.from_numpy(np.array(read_image_rgb(p, size))).permute(2, 0, 1)  # (H, W, 3) -> (3, H, W)
    return out
