"""A small synthetic panos folder for tests and benchmarks (not for any release).

It mimics the renderer's output contract (docs/ARTIFACTS.md, ``panos/``): per
route node a 2:1 panorama and four square views, an ``index.parquet`` and a
``sequences.jsonl``. The views are street-like: sky, road, façade blocks in
muted or vivid colours with windows, and a random number of saturated "sign"
rectangles with text, so the simulated crowd has something to prefer.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.artifacts import PANO_VIEWS as VIEWS

# Saturated sign colours, as the renderer draws named POI signs (HSV S ~ 1).
_SIGN_COLOURS = [(220, 30, 30), (30, 160, 40), (20, 60, 220), (240, 200, 0), (230, 90, 0), (190, 20, 170)]


def _draw_view(rng: np.random.Generator, size: int, *, vivid: float, n_signs: int):
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (size, size), (150, 180, 215))  # sky
    d = ImageDraw.Draw(img)
    horizon = int(size * rng.uniform(0.62, 0.72))
    d.rectangle([0, horizon, size, size], fill=(95, 95, 100))  # road
    x = 0
    while x < size:
        w = int(rng.integers(size // 6, size // 2))
        top = int(rng.integers(size // 12, size // 3))
        grey = rng.integers(110, 170)
        # Facade colour: a blend between grey and a random colour, by the view's vividness.
        hue = rng.integers(0, 256, 3)
        mix = vivid * rng.uniform(0.4, 1.0)
        col = tuple(int((1 - mix) * grey + mix * h) for h in hue)
        d.rectangle([x, top, x + w, horizon], fill=col)
        for wy in range(top + 4, horizon - 6, max(6, size // 12)):
            for wx in range(x + 3, x + w - 5, max(6, size // 10)):
                d.rectangle([wx, wy, wx + max(2, size // 40), wy + max(2, size // 32)], fill=(60, 70, 85))
        x += w
    for _ in range(n_signs):
        sw = int(rng.integers(size // 6, size // 3))
        # A board, wider than tall (as the renderer draws them and the simulated eye expects).
        sh = int(rng.integers(size // 14, max(size // 14 + 1, min(size // 7, int(sw / 1.6)))))
        sx = int(rng.integers(0, size - sw))
        sy = int(rng.integers(size // 4, max(size // 4 + 1, horizon - sh)))
        colour = _SIGN_COLOURS[int(rng.integers(len(_SIGN_COLOURS)))]
        d.rectangle([sx, sy, sx + sw, sy + sh], fill=colour)
        d.text((sx + 2, sy + 1), "CAFE"[: max(1, sw // 7)], fill=(255, 255, 255))
    return img


def make_synthetic_panos(out_dir: str | Path, *, n_routes: int = 4, nodes_per_route: int = 20,
                         size: int = 64, seed: int = 0, spacing_m: float = 10.0,
                         image_format: str = "png") -> Path:
    """Write a synthetic panos folder under ``out_dir`` and return it."""
    from PIL import Image

    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    lat0, lon0 = 60.17, 24.94
    m_per_deg_lat = 111_195.0
    m_per_deg_lon = m_per_deg_lat * np.cos(np.radians(lat0))
    rows, sequences = [], []
    node = 0
    for r in range(n_routes):
        nodes, pano_ids = [], []
        for k in range(nodes_per_route):
            # Routes run east, 300 m apart north-south.
            lat = lat0 + (r * 300.0) / m_per_deg_lat
            lon = lon0 + (k * spacing_m) / m_per_deg_lon
            heading = 90.0
            pano_id = f"render-{node}-h{int(heading):03d}"
            views = {}
            for v in VIEWS:
                img = _draw_view(rng, size, vivid=float(rng.uniform(0, 1)) ** 2,
                                 n_signs=int(rng.choice([0, 0, 1, 2, 3])))
                rel = f"images/{pano_id}_{v}.{image_format}"
                img.save(out / rel)
                views[v] = img
            pano = Image.new("RGB", (4 * size, size))
            for i, v in enumerate(("rear", "left", "front", "right")):
                pano.paste(views[v], (i * size, 0))
            pano = pano.resize((2 * size, size))
            rel_pano = f"images/{pano_id}.{image_format}"
            pano.save(out / rel_pano)
            rows.append({
                "pano_id": pano_id, "source_pano_id": pano_id, "node_id": node,
                "lat": lat, "lon": lon, "pano_lat": lat, "pano_lon": lon,
                "heading_deg": heading, "north_offset_deg": 0.0, "capture_date": None,
                "attribution": "synthetic test fixture", "license": "CC0-1.0", "provider": "render",
                "path": rel_pano, **{f"view_{v}": f"images/{pano_id}_{v}.{image_format}" for v in VIEWS},
                "sha256": hashlib.sha256((out / rel_pano).read_bytes()).hexdigest(),
            })
            nodes.append(node)
            pano_ids.append(pano_id)
            node += 1
        sequences.append({"route_id": f"synthetic-{seed}-{r}", "nodes": nodes, "pano_ids": pano_ids})
    pd.DataFrame(rows).to_parquet(out / "index.parquet", index=False)
    with open(out / "sequences.jsonl", "w", encoding="utf-8") as fh:
        for s in sequences:
            fh.write(json.dumps(s) + "\n")
    return out
