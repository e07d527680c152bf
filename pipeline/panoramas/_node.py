"""One node's work in the panos stage, wherever it runs: fetch, check, cut the views, encode.

:func:`make_node` is a function of the provider, the settings and the node: the
local pool's workers call it and write its files in place
(``stage.process_job``); a Dask worker calls it and returns its files to the
client, which writes them (``_cluster``). Both write with ``stage.place_image``,
so a cluster run's files are byte for byte a local run's.
"""

from __future__ import annotations

import errno
import hashlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from core.errors import Talk2NavError
from core.geo import haversine_m

from ..artifacts import PANO_VIEWS
from ._http import BadImageError, scrub, verify_image_bytes
from ._kernels import cut_views
from .base import OutputWriteError, PanoRequest, PanoResult, PanosConfig
from .environment import NodeJob, image_rel, pano_id_for

DISK_FULL = {errno.ENOSPC, errno.EDQUOT} if hasattr(errno, "EDQUOT") else {errno.ENOSPC}


@dataclass
class NodeContext:
    """What a node's work needs: the provider, the settings, the output folder (for messages) and the fingerprint."""

    provider: Any
    cfg: PanosConfig
    out_dir: Path
    fp: str


def make_node(ctx: NodeContext, job: NodeJob) -> dict:
    """Fetch one node, encode its panorama and four views per heading; return its journal records and files.

    The outcome holds ``node_id``, ``status``, ``reason``, ``records`` (the
    journal lines, each file's size and the panorama's sha256 filled in from
    the encoded bytes) and ``files``: ``(path relative to the panos folder,
    bytes)`` to place, the panorama first. Nothing is written here.
    """
    cfg = ctx.cfg
    req = PanoRequest(job.node_id, job.lat, job.lon, float(job.headings[0]))
    try:
        result = ctx.provider.fetch(req)
    except Talk2NavError:
        raise
    except OSError as e:
        if e.errno in DISK_FULL:
            raise write_error(e, ctx.out_dir / "cache") from None
        result = PanoResult.failed(reason_of(e))
    except Exception as e:  # a provider bug fails this node, not a 400,000-node run
        result = PanoResult.failed(reason_of(e))
    if result.status == "found":
        try:
            equi = prepare_image(result.image, cfg.width, cfg.height)
        except ValueError as e:
            result = PanoResult.failed(str(e))
    if result.status != "found":
        status = result.status if result.status in ("missing", "failed") else "failed"
        reason = result.reason or ("no imagery" if status == "missing" else "the provider gave no reason")
        rec = {"kind": "node", "fp": ctx.fp, "node_id": job.node_id, "status": status, "reason": scrubbed(reason)}
        return {"node_id": job.node_id, "status": status, "reason": rec["reason"], "records": [rec], "files": []}

    records = []
    pano_lat = job.lat if result.pano_lat is None else float(result.pano_lat)
    pano_lon = job.lon if result.pano_lon is None else float(result.pano_lon)
    dist = float(haversine_m(job.lat, job.lon, pano_lat, pano_lon))
    yaw = float(result.north_offset_deg) % 360.0
    rel = image_rel(cfg.provider, job.node_id, cfg.image_format)
    data = encode_image(equi, cfg)  # the node's one panorama, as the provider gave it
    files = [(rel, data)]
    sha, size = hashlib.sha256(data).hexdigest(), len(data)
    for h in job.headings:
        pid = pano_id_for(cfg.provider, job.node_id, h)
        views = cut_views(equi, yaw, float(h), fov_deg=cfg.view_fov_deg, size=cfg.view_size)
        shard = rel.rsplit("/", 1)[0]
        rel_views = {v: f"{shard}/{pid}.{v}.{cfg.image_format}" for v in PANO_VIEWS}
        sizes = {"path": size}
        for v in PANO_VIEWS:
            data = encode_image(views[v], cfg)
            files.append((rel_views[v], data))
            sizes[f"view_{v}"] = len(data)
        records.append(
            {
                "kind": "pano",
                "fp": ctx.fp,
                "pano_id": pid,
                "source_pano_id": scrubbed(result.source_pano_id or f"{cfg.provider}-{job.node_id}"),
                "node_id": job.node_id,
                "lat": job.lat,
                "lon": job.lon,
                "pano_lat": pano_lat,
                "pano_lon": pano_lon,
                "distance_m": round(dist, 2),
                "heading_deg": float(h),
                "north_offset_deg": yaw,
                "capture_date": result.capture_date,
                "attribution": scrubbed(result.attribution or ""),
                "license": result.license or "",
                "provider": cfg.provider,
                "path": rel,
                **{f"view_{v}": rel_views[v] for v in PANO_VIEWS},
                "sha256": sha,
                "width": int(equi.shape[1]),
                "height": int(equi.shape[0]),
                "view_fov_deg": float(cfg.view_fov_deg),
                "view_size": int(cfg.view_size),
                # Journal only: a file whose size differs on resume (cut short by a power cut) is made again.
                "sizes": sizes,
            }
        )
    records.append({"kind": "node", "fp": ctx.fp, "node_id": job.node_id, "status": "found", "reason": ""})
    return {"node_id": job.node_id, "status": "found", "reason": "", "records": records, "files": files}


def prepare_image(image, width: int, height: int) -> np.ndarray:
    """Decode (if bytes) and check a provider image; return H x W x 3 uint8 at the configured size.

    Raises ``ValueError`` with a sentence for anything that is not a 2:1 image.
    """
    from PIL import Image

    if image is None:
        raise ValueError("the provider reported an image but returned none")
    if isinstance(image, (bytes, bytearray, memoryview)):
        try:
            verify_image_bytes(bytes(image))
        except BadImageError as e:
            raise ValueError(f"the provider's image is not whole: {e}") from None
        with Image.open(io.BytesIO(bytes(image))) as im:
            arr = np.asarray(im.convert("RGB"))
    else:
        arr = np.asarray(image)
        if arr.ndim == 2:
            arr = np.repeat(arr[:, :, None], 3, axis=2)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise ValueError(f"the provider's image has shape {arr.shape!r}, not H x W x 3")
        arr = arr[:, :, :3]
        if arr.dtype != np.uint8:
            arr = np.clip(arr, 0, 255).astype(np.uint8)
    h, w = arr.shape[:2]
    if w != 2 * h:
        raise ValueError(f"the image is {w} x {h}, not a 2:1 equirectangular panorama")
    if (w, h) != (width, height):
        arr = np.asarray(Image.fromarray(arr).resize((width, height), Image.Resampling.LANCZOS))
    return np.ascontiguousarray(arr)


def encode_image(arr: np.ndarray, cfg: PanosConfig) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    im = Image.fromarray(np.ascontiguousarray(arr))
    if cfg.image_format == "png":
        im.save(buf, format="PNG", optimize=False, compress_level=6)
    else:
        im.save(buf, format="JPEG", quality=cfg.jpeg_quality, optimize=False)
    return buf.getvalue()


def write_error(e: OSError, path: Path) -> OutputWriteError:
    if e.errno in DISK_FULL:
        msg = (
            f"No space left on the device while writing {str(path)!r}; free some space and run the same command "
            "again: finished images are kept and only the rest is fetched."
        )
    else:
        msg = f"Cannot write {str(path)!r} ({e.strerror or e}); check the output folder's permissions and space."
    err = OutputWriteError(msg)
    err.errno = e.errno
    return err


def reason_of(e: BaseException) -> str:
    return scrubbed(f"{type(e).__name__}: {e}")


def scrubbed(text):
    if text is None:
        return None
    return scrub(text)
