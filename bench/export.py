"""Benchmark: export a release of 10,000 generated routes of the paper's size.

Usage::

    .venv/bin/python bench/export.py [--routes 10000] [--seed 0] [--keep]

The input is generated (:func:`pipeline.synthetic.synthesize_region`) in the
formats of docs/ARTIFACTS.md: a grid city of about the paper's 43,630 nodes,
routes of about 40 panoramas each (paper Table 1: 40.0 views per path), 3
landmarks and 4 sub-routes per route, and one simulated description per route
with the paper's mean lengths (about 8 words per landmark and 7 per direction).
No images are written, so the timing excludes image copying, as the issue asks;
memory images *are* rendered and written (they are part of the export).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--routes", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a fresh one under bench/out/)")
    ap.add_argument("--keep", action="store_true", help="keep the generated input and the release")
    args = ap.parse_args(argv)
    os.environ.setdefault("TQDM_DISABLE", "1")
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from pipeline import export
    from pipeline.synthetic import curate_offline, synthesize_region

    if args.out is None:
        base = Path(__file__).resolve().parent / "out"
        base.mkdir(parents=True, exist_ok=True)
        args.out = Path(tempfile.mkdtemp(prefix="export-", dir=base))
    region_dir = args.out / "data" / "bench"
    t0 = time.perf_counter()
    summary = synthesize_region(region_dir, n_routes=args.routes, seed=args.seed, grid=(209, 209),
                                route_nodes=(36, 44), write_images=False)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    curate_offline(region_dir)
    t_cur = time.perf_counter() - t0
    t0 = time.perf_counter()
    c0 = time.process_time()
    children0 = _children_cpu()
    result = export.export_release(region_dir, region_dir / "release" / "bench", region="bench", version="bench",
                                   copy_images=False, progress=False)
    t_exp = time.perf_counter() - t0
    cpu_exp = time.process_time() - c0  # this process only; memory-image workers are extra
    out = {"machine": f"{os.cpu_count()} cores", **summary, "generate_s": round(t_gen, 2), "curate_s": round(t_cur, 2),
           "export_s": round(t_exp, 2), "export_main_process_cpu_s": round(cpu_exp, 2),
           "release_records": result["records"],
           "sub_routes": sum(v for k, v in result["levels"].items() if k != "4"),
           "memory_images": result["memory_images"],
           "export_phases_s": result.get("timings_s"), "export_phases_main_cpu_s": result.get("cpu_s"),
           "export_cpu_s_incl_workers": round(cpu_exp + _children_cpu() - children0, 2),
           "load_average": os.getloadavg()}
    print(json.dumps(out, indent=2))
    if not args.keep:
        shutil.rmtree(args.out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
