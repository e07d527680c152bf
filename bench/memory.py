"""Benchmark: memory-image rendering rate, PIL renderer vs a matplotlib baseline, on one core.

Usage::

    .venv/bin/python bench/memory.py [--n 2000] [--nodes 30]

Paths are random walks of ``--nodes`` nodes with 10 m steps (a sub-route of
the paper's size: about 40 panoramas per route over 4 sub-routes, so ~10-30
nodes each). Reported: images per second for rendering to an array, and for
rendering plus PNG encoding (what the export does), for both renderers. The
matplotlib baseline draws the same picture (red line, blue square, blue disk,
same scale rule) on a 2 x 2 inch figure at 100 dpi.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def _paths(n: int, nodes: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        ang = np.cumsum(rng.choice([0.0, 0.0, 0.0, np.pi / 2, -np.pi / 2], size=nodes))
        steps = np.column_stack([np.cos(ang), np.sin(ang)]) * 10.0
        out.append(np.vstack([[0.0, 0.0], np.cumsum(steps[:-1], axis=0)]))
    return out


def _matplotlib_renderer():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from navigation.memory import MemoryStyle, path_extent_m, scale_for_extent

    style = MemoryStyle()
    fig = plt.figure(figsize=(2, 2), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))

    def render(xy, encode: bool):
        ax.clear()
        ax.set_axis_off()
        s = scale_for_extent(path_extent_m(xy), style)
        half = style.size / 2 * s
        rel = xy - xy[0]
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.plot(rel[:, 0], rel[:, 1], color="red", linewidth=1.5)
        ax.plot([0], [0], marker="s", color="blue", markersize=5)
        ax.plot([rel[-1, 0]], [rel[-1, 1]], marker="o", color="blue", markersize=5)
        if encode:
            buf = io.BytesIO()
            fig.savefig(buf, format="png")
            return buf.getvalue()
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())

    return render, lambda: plt.close(fig)


def _rate(fn, paths) -> float:
    t = time.perf_counter()
    for p in paths:
        fn(p)
    return len(paths) / (time.perf_counter() - t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--nodes", type=int, default=30)
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    from navigation import memory

    paths = _paths(args.n, args.nodes)
    memory.render_memory(paths[0])  # warm-up imports
    pil_render = _rate(lambda p: memory.render_memory(p), paths)
    pil_png = _rate(lambda p: memory.render_memory(p).png_bytes(), paths)
    mpl, close = _matplotlib_renderer()
    few = paths[: max(50, args.n // 20)]
    mpl(few[0], False)
    mpl_render = _rate(lambda p: mpl(p, False), few)
    mpl_png = _rate(lambda p: mpl(p, True), few)
    close()
    out = {
        "machine": f"{os.cpu_count()} cores visible, pinned to 1",
        "nodes_per_path": args.nodes,
        "pil_images_per_s": round(pil_render),
        "pil_with_png_images_per_s": round(pil_png),
        "matplotlib_images_per_s": round(mpl_render, 1),
        "matplotlib_with_png_images_per_s": round(mpl_png, 1),
        "speedup_render": round(pil_render / mpl_render, 1),
        "goal_500_per_s_met": pil_render >= 500,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
