"""The panorama a follower sees at a graph node, wherever it comes from.

The ``panos`` stage stores one equirectangular panorama per node it images
(``panos/index.parquet``: by default every node of the graph, ``[panos]
coverage`` and ``spacing_m``), so a follower who leaves the route still sees
the street. Every index row of a node names that node's one image in ``path``;
its centre column faces ``north_offset_deg`` (the panorama's yaw, compass
degrees), and the viewer turns it to face the walker's heading. (An index
without ``north_offset_deg`` has its images centred on ``heading_deg``.) A step's
``imagery`` says where its view came from: ``route`` (a stored panorama of a
node on one of the region's routes), ``graph`` (a stored panorama of a node off
them), ``on_demand`` or none.

A node with no stored panorama is met only on a region imaged before every
node had one (the follower walks the environment graph, ``panos/env/``,
whose nodes all have theirs: ``navigation.py``). There:

- if the region's panoramas come from the ``render`` stand-in (``panos/summary.json``),
  the node is rendered on demand with the same settings, north-centred, and cached
  under ``panos/on_demand/<node // 1000>/render-<node>-h000.jpg`` (a pure function of
  the node and the settings, so the cache can be deleted at any time); each render
  is logged to ``panos/on_demand/index.jsonl`` with ``provider = render``;
- otherwise there is no imagery, and the page says so.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq

from core.io import read_jsonl
from pipeline.artifacts import RegionPaths
from pipeline.panoramas import render as pano_render
from pipeline.panoramas.base import PanoRequest

from .reloading import Reloading

log = logging.getLogger(__name__)

ON_DEMAND_DIR = "on_demand"


@dataclass(frozen=True)
class NodeImage:
    relpath: str  # relative to data/<region>/panos
    centre_deg: float  # compass bearing of the image's centre column (the panorama's yaw)
    provider: str  # render | google | mapillary | folder
    source: str  # route | graph | on_demand


def _index_rows(path: Path) -> dict[int, list[tuple[str, float, str]]]:
    """Per node, its distinct stored panoramas: ``(path, centre, provider)``."""
    out: dict[int, list[tuple[str, float, str]]] = {}
    if not path.exists():
        return out
    centre = "north_offset_deg" if "north_offset_deg" in pq.read_schema(path).names else "heading_deg"
    df = pd.read_parquet(path, columns=["node_id", "path", centre, "provider"])
    df = df[df["path"].notna() & (df["path"] != "")].drop_duplicates(["node_id", "path"])
    for nid, rel, c, prov in zip(df["node_id"].tolist(), df["path"].tolist(), df[centre].tolist(),
                                 df["provider"].tolist()):
        out.setdefault(int(nid), []).append((str(rel), float(c) % 360.0, str(prov)))
    return out


def _angle(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


class RegionImagery:
    """Stored and on-demand panoramas of one region."""

    def __init__(self, data_dir: str | Path, region: str):
        paths = RegionPaths.of(region, data_dir)
        self.root, self.panos = paths.root, paths.panos_dir
        self.stored = _index_rows(self.panos / "index.parquet")
        self.provider, self.settings = None, {}
        summary = self.panos / "summary.json"
        if summary.exists():
            try:
                d = json.loads(summary.read_text(encoding="utf-8"))
                self.provider, self.settings = d.get("provider"), dict(d.get("settings") or {})
            except (OSError, ValueError):
                log.warning("%s cannot be read; on-demand rendering is off for %s", summary, region)
        self._renderer = None
        self._lock = threading.Lock()

    @property
    def can_render(self) -> bool:
        return self.provider == "render" and RegionPaths(self.root).nodes.exists()

    @cached_property
    def route_nodes(self) -> frozenset[int]:
        """The nodes of the region's routes (``panos/sequences.jsonl``, else ``routes.jsonl``), read when asked."""
        for path in (self.panos / "sequences.jsonl", RegionPaths(self.root).routes):
            if path.exists():
                try:
                    return frozenset(int(n) for rec in read_jsonl(path) for n in rec.get("nodes") or ())
                except (OSError, ValueError, TypeError, AttributeError):
                    log.warning("%s cannot be read; the follow steps' imagery says 'graph' for every node", path)
                    break
        return frozenset()

    def stored_image(self, node: int, heading_deg: float) -> NodeImage | None:
        """The stored panorama of ``node`` (of several, the one centred closest to ``heading_deg``), or None."""
        imgs = self.stored.get(int(node))
        if not imgs:
            return None
        rel, centre, provider = min(imgs, key=lambda im: _angle(im[1], heading_deg))
        return NodeImage(rel, centre, provider, "route" if int(node) in self.route_nodes else "graph")

    @staticmethod
    def on_demand_relpath(node: int) -> str:
        return f"{ON_DEMAND_DIR}/{int(node) // 1000:03d}/render-{int(node)}-h000.jpg"

    def cached_render(self, node: int) -> NodeImage | None:
        rel = self.on_demand_relpath(node)
        if (self.panos / rel).is_file():
            return NodeImage(rel, 0.0, "render", "on_demand")
        return None

    def image_for(self, node: int, heading_deg: float) -> NodeImage | None:
        """What the follower sees at ``node`` without rendering: stored, cached, or (renderable) planned."""
        found = self.stored_image(node, heading_deg) or self.cached_render(node)
        if found is not None:
            return found
        if self.can_render:
            return NodeImage(self.on_demand_relpath(node), 0.0, "render", "on_demand")
        return None

    def render(self, node: int, lat: float, lon: float) -> Path:
        """Render ``node`` north-centred (once; later calls read the cache); return the image file."""
        rel = self.on_demand_relpath(node)
        target = self.panos / rel
        if target.is_file():
            return target
        if not self.can_render:
            msg = f"Region {self.root.name!r} has no render provider for on-demand panoramas."
            raise FileNotFoundError(msg)
        from PIL import Image

        with self._lock:  # one render at a time per process: the scene is shared and numba is not re-entrant
            if target.is_file():
                return target
            if self._renderer is None:
                w = int(self.settings.get("width") or 1024)
                self._renderer = pano_render.RenderProvider(RegionPaths(self.root).graph_dir, width=w, height=w // 2)
            t0 = time.perf_counter()
            res = self._renderer.fetch(PanoRequest(int(node), float(lat), float(lon), 0.0))
            if res.status != "found" or res.image is None:
                msg = f"Rendering node {node} failed: {res.reason or res.status}."
                raise FileNotFoundError(msg)
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            Image.fromarray(res.image).save(tmp, format="JPEG", quality=int(self.settings.get("jpeg_quality") or 90))
            os.replace(tmp, target)
            line = json.dumps({"node_id": int(node), "path": rel, "heading_deg": 0.0, "provider": "render",
                               "license": res.license, "attribution": res.attribution,
                               "rendered_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}) + "\n"
            # One short O_APPEND write per line: lines from several processes never interleave.
            fd = os.open(self.panos / ON_DEMAND_DIR / "index.jsonl", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            try:
                os.write(fd, line.encode("utf-8"))
            finally:
                os.close(fd)
            log.info("Rendered node %s on demand in %.0f ms -> %s", node, 1000 * (time.perf_counter() - t0), rel)
        return target


_IMAGERY: Reloading[RegionImagery] = Reloading()


def region_imagery(data_dir: str | Path, region: str) -> RegionImagery:
    """Return the region's imagery (indexes read once per process, again when they change: ``reloading``)."""

    def files() -> tuple[Path, ...]:
        panos = RegionPaths.of(region, data_dir).panos_dir
        return panos / "index.parquet", panos / "sequences.jsonl", panos / "summary.json"

    return _IMAGERY.get((str(data_dir), region), files, lambda _times: RegionImagery(data_dir, region))
