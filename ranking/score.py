"""Score every indexed view with the trained ranker (f3 of the landmark objective).

Scores are cached in ``<ranker_dir>/score_cache.parquet`` by (image sha256,
model hash): a view whose bytes and model are unchanged is never scored twice,
so re-running after adding routes scores only the new views. The latest full
table goes to ``<ranker_dir>/scores.parquet`` (``pano_id``, ``score``).

With a Dask scheduler (``scheduler=``, pipeline/compute.py) the views to score
go to the workers in chunks of whole batches (``BATCHES_PER_TASK`` x
``batch_size`` encoded views, read here: no filesystem is shared), the model
once to each worker; every batch holds the views it holds locally, so the
scores are the local run's. This process keeps the cache and writes the tables.
"""

from __future__ import annotations

import io
import logging
import threading
import uuid
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from core.io import sha256_file, write_parquet
from pipeline.compute import Cluster, Scheduler, connected

from ._data import check_files_exist, load_image_cache, load_index, quiet, read_image_rgb
from .config import RankerConfig
from .model import SiameseRanker, load_checkpoint, pick_device

log = logging.getLogger(__name__)

CACHE_NAME = "score_cache.parquet"
#: Batches per task on a Dask cluster (128 views of ~15 KB at the default batch size: ~2 MB a task).
BATCHES_PER_TASK = 2


def _read_cache(path: Path) -> pd.DataFrame:
    """Return the score cache (``image_sha256``, ``model_hash``, ``score``); empty when missing or unreadable."""
    cols = ["image_sha256", "model_hash", "score"]
    if not path.is_file():
        return pd.DataFrame({c: pd.Series(dtype="float64" if c == "score" else "str") for c in cols})
    try:
        df = pd.read_parquet(path)
        if list(df.columns) != cols:
            raise ValueError(f"columns {list(df.columns)!r}")
        return df
    except Exception as e:  # a cache is disposable: rebuild rather than fail
        log.warning("Ignoring unreadable score cache %s (%s); rescoring.", path, e)
        return pd.DataFrame({c: pd.Series(dtype="float64" if c == "score" else "str") for c in cols})


def score_images(model, images, *, batch_size: int = 64, device=None, progress: bool | None = None):
    """Return the model's scores of a uint8 ``(N, 3, S, S)`` tensor as a float64 numpy array."""
    import torch

    device = device or next(model.parameters()).device
    progress = not quiet() if progress is None else progress
    out = []
    with torch.inference_mode():
        for chunk in tqdm(images.split(batch_size), desc="scoring", unit="batch", disable=not progress, leave=False):
            s, _ = model(chunk.to(device, non_blocking=True))
            out.append(s.double().cpu())
    return torch.cat(out).numpy() if out else torch.empty(0, dtype=torch.float64).numpy()


def scores_for(panos_dir: str | Path, ranker_dir: str | Path, *, unit: str | None = None, batch_size: int = 64,  # noqa: PLR0913  (the scorer's options)
               device: str = "auto", out: str | Path | None = None, expect=None,
               scheduler: Scheduler | Cluster | None = None) -> pd.DataFrame:
    """Return ``DataFrame[pano_id, score]`` for every view of ``unit`` indexed in ``panos_dir``.

    Writes ``<ranker_dir>/scores.parquet`` (or ``out``) and updates the score cache;
    ``attrs["n_scored"]`` says how many images this call actually ran through the model.
    ``unit`` defaults to what the ranker was trained on (the front view unless told).
    ``expect`` (a RankerConfig) refuses a checkpoint trained with another config.
    ``scheduler`` (a Dask address or an open cluster) scores on its workers.
    """
    ranker_dir = Path(ranker_dir)
    dev = pick_device(device)
    model, payload = load_checkpoint(ranker_dir / "model.pt", expect=expect, device=dev)
    unit = unit or (payload.get("train_config") or {}).get("unit", "front")
    index = load_index(panos_dir, unit=unit)
    mhash = payload["model_hash"]
    if unit == "panorama":
        shas = index["sha256"].astype(str).tolist()  # the index hashes the panorama file itself
    else:
        check_files_exist(index["image_path"].tolist(), what=f"{unit} views")
        shas = [sha256_file(p) for p in index["image_path"]]
    cache_path = ranker_dir / CACHE_NAME
    cache = _read_cache(cache_path)
    known = dict(zip(cache.loc[cache["model_hash"] == mhash, "image_sha256"],
                     cache.loc[cache["model_hash"] == mhash, "score"]))
    todo: dict[str, str] = {}
    for sha, path in zip(shas, index["image_path"]):
        if sha not in known and sha not in todo:
            todo[sha] = path
    if todo and scheduler is not None:
        check_files_exist(list(todo.values()), what="images")
        with connected(scheduler) as cluster:
            new = _score_on(cluster, payload, list(todo.values()), batch_size=batch_size, device=device)
    elif todo:
        images = load_image_cache(list(todo.values()), model.config.input_size, desc="loading views")
        new = score_images(model, images, batch_size=batch_size, device=dev)
    if todo:
        known.update(zip(todo.keys(), new.tolist()))
        fresh = pd.DataFrame({"image_sha256": list(todo.keys()), "model_hash": mhash, "score": new})
        cache = fresh if cache.empty else pd.concat([cache, fresh], ignore_index=True)
        write_parquet(cache_path, cache)
    df = pd.DataFrame({"pano_id": index["pano_id"].astype(str), "score": [float(known[s]) for s in shas]})
    write_parquet(Path(out) if out else ranker_dir / "scores.parquet", df)
    df.attrs["n_scored"] = len(todo)
    df.attrs["model_hash"] = mhash
    return df


class _Views(Sequence):
    """The views to score in chunks of whole batches, each chunk's files read when it is sent."""

    def __init__(self, paths: list[str], per_chunk: int):
        self.paths, self.per_chunk = paths, per_chunk

    def __len__(self) -> int:
        return -(-len(self.paths) // self.per_chunk)

    def __getitem__(self, i: int) -> list[bytes]:
        if not 0 <= i < len(self):
            raise IndexError(i)
        return [Path(p).read_bytes() for p in self.paths[i * self.per_chunk:(i + 1) * self.per_chunk]]


_MODELS: dict[str, tuple[object, object]] = {}
_LOCK = threading.Lock()


def _score_chunk(shared: dict, blobs: list[bytes]):
    """The task on a Dask worker: decode and resize ``blobs`` as :func:`load_image_cache` does, then score them."""
    import torch

    with _LOCK:
        key = shared["token"]
        if key not in _MODELS:  # the model, built as load_checkpoint builds it, once per worker and run
            _MODELS.clear()
            dev = pick_device(shared["device"])
            model = SiameseRanker(RankerConfig.from_dict(shared["config"]))
            model.load_state_dict(shared["state_dict"])
            _MODELS[key] = (model.to(device=dev, memory_format=torch.channels_last).eval(), dev)
        model, dev = _MODELS[key]
    size = shared["size"]
    images = torch.empty((len(blobs), 3, size, size), dtype=torch.uint8)
    for i, data in enumerate(blobs):
        images[i] = torch.from_numpy(np.array(read_image_rgb(io.BytesIO(data), size))).permute(2, 0, 1)
    return score_images(model, images, batch_size=shared["batch_size"], device=dev, progress=False)


def _score_on(cluster: Cluster, payload: dict, paths: list[str], *, batch_size: int, device: str) -> np.ndarray:
    """Score the views at ``paths`` on ``cluster`` with the checkpoint ``payload``; the float64 scores in order."""
    shared = cluster.share({"token": f"{payload['model_hash']}-{uuid.uuid4().hex}", "config": payload["config"],
                            "state_dict": payload["state_dict"], "size": int(payload["config"]["input_size"]),
                            "batch_size": batch_size, "device": device})
    chunks = _Views(paths, BATCHES_PER_TASK * batch_size)
    parts = {}
    with tqdm(total=len(paths), desc="scoring (dask)", unit="img", leave=False, disable=quiet()) as bar:
        for i, part in cluster.map_chunks(_score_chunk, chunks, shared, name="scoring"):
            parts[i] = part
            bar.update(len(part))
    return np.concatenate([parts[i] for i in range(len(chunks))])
