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

A real region, side by side with a baseline commit::

    .venv/bin/python bench/export.py --region TOML --data DIR [--baseline HEAD] [--rounds 1]

runs ``python -m pipeline -v export --region TOML --version v1 --allow-unreviewed``
(``TALK2NAV_DATA=DIR``, the stage as ``bench/paper_scale.py`` runs it) from the
baseline's packages (``git archive``) and from this tree, each into a fresh
release folder, and reports each run's wall time, CPU time (pool workers
included), peak RSS and per-step wall times, and whether the two releases are
byte-identical (SHA-256 of every file; the manifest's ``created_at`` and its line
in ``checksums.sha256`` aside). This tree's release is left in place. Written to
``bench/out/export_region.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _children_cpu() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


# --------------------------------------------------------------------------- a real region, side by side


def tree_digests(root: Path) -> dict[str, str]:
    """Relative path -> SHA-256 of every file under ``root``."""
    import hashlib

    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = Path(dirpath) / f
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def compare_releases(a: Path, b: Path) -> dict:
    """Whether two releases are byte-identical but for the manifest's time stamp."""
    da, db = tree_digests(a), tree_digests(b)
    skip = {"manifest.json", "checksums.sha256"}
    differ = sorted(k for k in set(da) | set(db) if k not in skip and da.get(k) != db.get(k))
    ca, cb = ([ln for ln in (d / "checksums.sha256").read_text().splitlines() if not ln.endswith("  manifest.json")]
              for d in (a, b))
    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (a, b))
    return {"files": len(da), "bytes": sum((a / k).stat().st_size for k in da), "differing_files": differ[:10],
            "n_differing_files": len(differ), "checksums_equal_but_manifest_line": ca == cb,
            "manifest_differs_in": sorted(k for k in set(ma) | set(mb) if ma.get(k) != mb.get(k))}


def _steps(log: Path) -> dict:
    import ast

    for line in log.read_text(encoding="utf-8", errors="replace").splitlines():
        if "Export steps (s): " in line:
            return ast.literal_eval(line.split("Export steps (s): ", 1)[1].split("; made: ", 1)[0])
    return {}


def region_mode(args) -> int:
    import platform
    import tomllib

    from _baseline_tree import ROOT, baseline_tree, commit_of, run_measured

    region = args.region.resolve()
    data = args.data.resolve()
    name = tomllib.loads(region.read_text(encoding="utf-8"))["region"]["name"]
    target = data / name / "release" / args.version
    work = Path(tempfile.mkdtemp(prefix="export-region-", dir=ROOT / "bench" / "out"))
    trees = {"baseline": baseline_tree(args.baseline, work / "baseline"), "this tree": ROOT}
    env = {**os.environ, "TALK2NAV_DATA": str(data), "TQDM_DISABLE": "1"}
    env.pop("PYTHONPATH", None)
    warm = ("import numpy as np; from navigation import _navkernels as K; z = np.zeros(1, np.int64); "
            "K.find_edges(np.zeros(2, np.int64), z, z, z)")  # numba's cache, once per tree, untimed
    for tree in trees.values():
        run_measured([sys.executable, "-c", warm], cwd=tree, env=env)
    if target.exists():  # every run writes a fresh release (no old one to delete first), as a first build does
        os.replace(target, work / "release-before")
    runs: dict = {}
    for r in range(args.rounds):
        for side in (list(trees) if r % 2 == 0 else list(trees)[::-1]):
            log = work / f"{side.replace(' ', '-')}-{r}.log"
            argv = [sys.executable, "-m", "pipeline", "-v", "export", "--region", str(region), "--version",
                    args.version, "--allow-unreviewed"]
            m = run_measured(argv, cwd=trees[side], env=env, log=log)
            m["steps_wall_s"] = _steps(log)
            runs.setdefault(side, []).append(m)
            shown = {k: v for k, v in m.items() if k != "steps_wall_s"}
            print(f"{side:>9} round {r}: {json.dumps(shown)}", flush=True)
            if m["rc"] != 0:
                print(log.read_text()[-2000:])
                return 1
            os.replace(target, work / f"{side.replace(' ', '-')}-{r}")
    summary = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
               "load_average": [round(x, 1) for x in os.getloadavg()], "region": str(region),
               "baseline": f"{args.baseline} ({commit_of(args.baseline)})", "runs": runs,
               "compare": compare_releases(work / "baseline-0", work / "this-tree-0")}
    med = {s: {k: statistics.median(x[k] for x in runs[s]) for k in ("wall_s", "cpu_s", "peak_rss_mib")}
           for s in trees}
    summary["medians"] = med
    summary["ratio_this_over_baseline"] = {k: round(med["this tree"][k] / med["baseline"][k], 3)
                                           for k in med["baseline"]}
    print(json.dumps({k: summary[k] for k in ("compare", "medians", "ratio_this_over_baseline")}, indent=2))
    os.replace(work / f"this-tree-{args.rounds - 1}", target)  # leave this tree's release in place
    dest = ROOT / "bench" / "out" / "export_region.json"
    dest.write_text(json.dumps(summary, indent=2) + "\n")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--region", type=Path, default=None,
                    help="export this region with this tree and --baseline side by side (see the module docstring)")
    ap.add_argument("--data", type=Path, default=Path("data"), help="the data folder of --region (TALK2NAV_DATA)")
    ap.add_argument("--baseline", default="HEAD", help="git revision of the baseline (with --region)")
    ap.add_argument("--version", default="v1", help="release version (with --region)")
    ap.add_argument("--rounds", type=int, default=1, help="runs per side, order alternating (with --region)")
    ap.add_argument("--routes", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a fresh one under bench/out/)")
    ap.add_argument("--keep", action="store_true", help="keep the generated input and the release")
    args = ap.parse_args(argv)
    if args.region is not None:
        return region_mode(args)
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
