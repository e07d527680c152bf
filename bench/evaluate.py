"""Benchmark: scoring 10,000 navigation episodes, ours vs the plain-Python scorer, side by side.

    .venv/bin/python bench/evaluate.py [--episodes 10000] [--baseline-episodes 300] [--repeats 3] [--seed 0]

Input, generated in memory: a grid city of the paper's size (209 x 209 =
43,681 nodes, 20 m spacing, both directions: 173,888 edges) and episodes of
the paper's difficulty mix (levels 1-4 in the release's proportions 4:3:2:1,
10 A* moves per landmark, so 40 for a full route, Table 1). Predictions are
the random walk with the paper's +30% budget (``navigation.env.random_walks``),
the harder case for the scorer since walks wander.

* **ours**: ``navigation.evaluate.Scores`` (one early-stopped Dijkstra per
  distinct goal, numba DTW and Levenshtein over every prefix), then the metrics
  at +30% / 100 m, then the figure's 20 sweep points.
* **plain Python**: the scorer this replaced, re-created here: per episode,
  a full scipy Dijkstra to the goal, DTW and Levenshtein as Python loops.
  It runs on the first ``--baseline-episodes`` episodes (all 10,000 would
  take minutes); its per-episode time is scaled to the full set.

Both score the same episodes and must agree (max |difference| printed; the
few stops exactly 100 m from the goal are left out of it: the old scorer
failed some of them on rounding, ours counts them as within).
Timings are medians over ``--repeats`` interleaved runs, after one warm-up
call (numba's compile or cache load is reported separately). The table goes
to stdout and ``bench/out/evaluate.json``.

A real release, side by side with a baseline commit (the stage as
``bench/paper_scale.py`` runs it: ``--split all``, the oracle, then the random
walk with 20 repeats)::

    .venv/bin/python bench/evaluate.py --release DIR [--baseline HEAD] [--walk-repeats 20] [--rounds 1]

runs ``python -m navigation evaluate`` from this tree and from the baseline's
packages (``git archive``), each after an untimed warm-up (numba's cache),
and reports each run's wall time, CPU time and peak RSS, its output size, and
how the two reports differ (the ``levels`` and ``sweeps`` floats, the
per-episode rows of repeat 0, the printed table). Written to
``bench/out/evaluate_release.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from core.geo import LocalProjection  # noqa: E402
from navigation import env, evaluate  # noqa: E402


def grid_city(n: int = 209, spacing_m: float = 20.0) -> env.Graph:
    """Return an n x n street grid, every street both ways."""
    rr, cc = np.divmod(np.arange(n * n), n)
    lat, lon = LocalProjection(60.1699, 24.9384).to_latlon(cc * spacing_m, rr * spacing_m)
    a = np.arange(n * n)
    east = a[(a % n) < n - 1]
    north = a[a < n * (n - 1)]
    u = np.concatenate([east, east + 1, north, north + n])
    v = np.concatenate([east + 1, east, north + n, north])
    nodes = pd.DataFrame({"node_id": a, "lat": lat, "lon": lon})
    return env.Graph(nodes, pd.DataFrame({"u": u, "v": v, "length_m": np.full(u.size, spacing_m)}))


def episodes(g: env.Graph, n_ep: int, n_side: int, seed: int):
    """Return gold A* routes of 10 moves per landmark and their random-walk predictions."""
    rng = np.random.default_rng(seed)
    levels = rng.choice([1, 2, 3, 4], size=n_ep, p=[0.4, 0.3, 0.2, 0.1])
    golds = []
    for k in levels:
        moves = 10 * int(k)
        while True:
            r, c = rng.integers(0, n_side, 2)
            dr = int(rng.integers(-moves, moves + 1))
            dc = (moves - abs(dr)) * int(rng.choice([-1, 1]))
            if 0 <= r + dr < n_side and 0 <= c + dc < n_side:
                break
        golds.append(g.shortest_path(int(r * n_side + c), int((r + dr) * n_side + c + dc)))
    budgets = [g.path_length(x) * 1.3 for x in golds]
    keys = [env.random_walk_key(seed, f"ep{i}") for i in range(n_ep)]
    preds = env.random_walks(g, [x[0] for x in golds], rng.uniform(0, 360, n_ep), budgets, keys)
    return levels, golds, preds


# --------------------------------------------------------------------------- the plain-Python scorer


def _dtw(cost: np.ndarray) -> float:
    R, Q = cost.shape
    acc = np.full((R + 1, Q + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, R + 1):
        row = cost[i - 1]
        for j in range(1, Q + 1):
            acc[i, j] = row[j - 1] + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    return float(acc[R, Q])


def _lev(a, b) -> int:
    prev = list(range(len(b) + 1))
    for i, x in enumerate(a, 1):
        cur = [i]
        for j, y in enumerate(b, 1):
            cur.append(min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (x != y)))
        prev = cur
    return prev[-1]


class PlainScorer:
    """The scorer ``navigation.evaluate`` had before: scipy per episode, Python loops."""

    def __init__(self, g: env.Graph):
        import scipy.sparse as sp

        src = np.repeat(np.arange(g.n), np.diff(g.indptr))
        self.g = g
        self.adj = sp.csr_matrix((g.weights, (src, g.indices)), shape=(g.n, g.n))
        self.length = {(int(a), int(b)): float(w) for a, b, w in zip(src, g.indices, g.weights)}
        self.neighbours = {i: g.neighbours(i) for i in range(g.n)}

    def score(self, gold, pred, threshold_m=100.0) -> dict:
        from scipy.sparse.csgraph import dijkstra

        g = self.g
        goal, stop = gold[-1], pred[-1]
        to_goal = dijkstra(self.adj.T, indices=goal)
        ne = float(g.dist_m(stop, goal))
        shortest = float(to_goal[gold[0]])
        p = sum(self.length[(a, b)] for a, b in zip(pred, pred[1:]) if a != b)
        s = float(ne <= threshold_m)
        cost = g.dist_m(np.asarray(gold)[:, None], np.asarray(pred)[None, :])
        ndtw = float(np.exp(-_dtw(cost) / (len(gold) * threshold_m)))
        tc = float(stop == goal or stop in self.neighbours[goal])
        sed = (1.0 - _lev(gold, pred) / max(len(gold), len(pred))) if tc else 0.0
        return {"ne_m": ne, "success": s, "spl": s * shortest / max(p, shortest), "ndtw": ndtw, "tc": tc,
                "spd_m": float(to_goal[stop]), "sed": sed, "steps": len(pred) - 1}


def ours(g, golds, preds, levels) -> tuple[dict, dict]:
    t0 = time.perf_counter()
    sc = evaluate.Scores(g, golds, preds)
    t1 = time.perf_counter()
    per = sc.at(extra=None)
    means = {k: evaluate.mean_metrics(per, levels == k)["spl"] for k in (1, 2, 3, 4)}
    t2 = time.perf_counter()
    for x in evaluate.SWEEP_EXTRA:
        sc.at(extra=x)
    for t in evaluate.SWEEP_THRESHOLD_M:
        sc.at(threshold_m=t)
    t3 = time.perf_counter()
    return per, {"score_s": t1 - t0, "metrics_s": t2 - t1, "sweeps_s": t3 - t2, "total_s": t3 - t0, "spl": means}


def validate(g, golds, preds) -> float:
    """Time the CLI's checks of 10,000 R2R entries (ids, start nodes, every move an edge)."""
    from types import SimpleNamespace

    records = {f"ep{i}": SimpleNamespace(id=f"ep{i}", nodes=x, start_heading=0.0, level=1) for i, x in enumerate(golds)}
    entries = [{"instr_id": f"ep{i}", "trajectory": p} for i, p in enumerate(preds)]
    t = time.perf_counter()
    evaluate.validate_predictions(entries, records, g, source="bench")
    return time.perf_counter() - t


# --------------------------------------------------------------------------- a real release, side by side


def _float_diffs(a, b, path: str, out: list) -> None:
    """Collect (relative difference, path) of every float that differs; other values must be equal."""
    if isinstance(a, dict):
        for k in a:
            _float_diffs(a[k], b.get(k) if isinstance(b, dict) else None, f"{path}.{k}", out)
    elif isinstance(a, list):
        for i, (x, y) in enumerate(zip(a, b if isinstance(b, list) else [])):
            _float_diffs(x, y, f"{path}[{i}]", out)
    elif isinstance(a, float) and isinstance(b, float):
        if a != b:
            out.append((abs(a - b) / max(abs(a), abs(b)), path))
    elif a != b:
        out.append((float("inf"), path))


def compare_reports(old: dict, new: dict) -> dict:
    """How two evaluation reports differ: levels, sweeps and the per-episode rows of repeat 0."""
    out = {}
    for key in ("levels", "sweeps"):
        d: list = []
        _float_diffs(old.get(key), new.get(key), key, d)
        out[key] = {"differing_values": len(d), "max_rel_difference": max((x for x, _ in d), default=0.0),
                    "largest": sorted(d, reverse=True)[:3]}
    rows_old = [r for r in old["per_episode"] if r.get("repeat", 0) == 0]
    rows_new = new["per_episode"]
    d = []
    _float_diffs(rows_old, rows_new, "per_episode", d)
    out["per_episode_repeat0"] = {"rows_old": len(old["per_episode"]), "rows_old_repeat0": len(rows_old),
                                  "rows_new": len(rows_new), "differing_values": len(d),
                                  "non_float_differences": sum(1 for x, _ in d if x == float("inf")),
                                  "max_rel_difference": max((x for x, _ in d if x != float("inf")), default=0.0)}
    rest = {k for k in set(old) | set(new) if k not in ("levels", "sweeps", "per_episode", "definitions")}
    out["other_keys_equal"] = all(old.get(k) == new.get(k) for k in rest)
    return out


def release_mode(args) -> int:
    import shutil
    import tempfile

    from _baseline_tree import ROOT, baseline_tree, commit_of, run_measured

    rel = args.release.resolve()
    work = Path(tempfile.mkdtemp(prefix="evaluate-release-", dir=ROOT / "bench" / "out"))
    trees = {"baseline": baseline_tree(args.baseline, work / "baseline"), "this tree": ROOT}
    env_ = {**os.environ, "TQDM_DISABLE": "1"}
    env_.pop("PYTHONPATH", None)
    runs = {"oracle": ["--baseline", "oracle"], "random": ["--baseline", "random", "--repeats", str(args.walk_repeats)]}
    for tree in trees.values():  # numba compiles (or loads its cache) once per tree, untimed
        for extra in runs.values():
            run_measured([sys.executable, "-m", "navigation", "evaluate", "--release", str(rel), "--split", "test",
                          "--level", "4", *extra[:2]], cwd=tree, env=env_)
    results: dict = {}
    for r in range(args.rounds):
        order = list(trees) if r % 2 == 0 else list(trees)[::-1]
        for name, extra in runs.items():
            for side in order:
                out = work / f"{side.replace(' ', '-')}-{name}-{r}.json"
                argv = [sys.executable, "-m", "navigation", "evaluate", "--release", str(rel), "--split", "all",
                        *extra, "--out", str(out)]
                m = run_measured(argv, cwd=trees[side], env=env_, log=out.with_suffix(".log"))
                m["json_mb"] = round(out.stat().st_size / 1e6, 1) if out.exists() else None
                results.setdefault(name, {}).setdefault(side, []).append(m)
                print(f"{name:>6} {side:>9} round {r}: {m}", flush=True)
    summary = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
               "load_average": [round(x, 1) for x in os.getloadavg()], "release": str(rel),
               "baseline": f"{args.baseline} ({commit_of(args.baseline)})", "runs": results, "compare": {}}
    for name in runs:
        a, b = (work / f"{s}-{name}-0.json" for s in ("baseline", "this-tree"))
        old, new = json.loads(a.read_text()), json.loads(b.read_text())
        summary["compare"][name] = compare_reports(old, new)
        tables = [p.with_suffix(".log").read_text().splitlines()[1:-1] for p in (a, b)]
        summary["compare"][name]["printed_table_identical"] = tables[0] == tables[1]
        med = {s: {k: statistics.median(x[k] for x in results[name][s]) for k in ("wall_s", "cpu_s", "peak_rss_mib")}
               for s in trees}
        summary["compare"][name]["ratio_this_over_baseline"] = {k: round(med["this tree"][k] / med["baseline"][k], 3)
                                                                for k in med["baseline"]}
    print(json.dumps(summary["compare"], indent=2, default=str))
    dest = ROOT / "bench" / "out" / "evaluate_release.json"
    dest.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--release", type=Path, default=None,
                    help="score this release with this tree and --baseline side by side (see the module docstring)")
    ap.add_argument("--baseline", default="HEAD", help="git revision of the baseline (with --release)")
    ap.add_argument("--walk-repeats", type=int, default=20, help="random-walk repeats (with --release)")
    ap.add_argument("--rounds", type=int, default=1, help="runs per side, order alternating (with --release)")
    ap.add_argument("--keep", action="store_true", help="keep the baseline tree and the reports (with --release)")
    ap.add_argument("--episodes", type=int, default=10_000)
    ap.add_argument("--baseline-episodes", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--side", type=int, default=209)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.release is not None:
        return release_mode(args)

    t = time.perf_counter()
    import navigation._navkernels  # noqa: F401

    g = grid_city(args.side)
    levels, golds, preds = episodes(g, 8, args.side, args.seed)
    evaluate.Scores(g, golds, preds).at()  # compile or load the numba cache
    warm_s = time.perf_counter() - t
    t = time.perf_counter()
    levels, golds, preds = episodes(g, args.episodes, args.side, args.seed)
    gen_s = time.perf_counter() - t
    plain = PlainScorer(g)
    nb = min(args.baseline_episodes, args.episodes)
    runs_ours, runs_plain = [], []
    for _ in range(args.repeats):
        per, info = ours(g, golds, preds, levels)
        info["validate_s"] = validate(g, golds, preds)
        runs_ours.append(info)
        t = time.perf_counter()
        ref = [plain.score(golds[i], preds[i]) for i in range(nb)]
        runs_plain.append((time.perf_counter() - t) / nb)
    # The old scorer has no rounding tolerance at the threshold: a stop exactly 100 m away (5 grid edges) can
    # come out 100.0000000003 m and fail there; ours counts it (1 micrometre tolerance). Compare the rest.
    edge = [i for i in range(nb) if abs(ref[i]["ne_m"] - 100.0) < 1e-6]
    same = [i for i in range(nb) if i not in set(edge)]
    diff = {k: float(max(abs(per[k][i] - ref[i][k]) for i in same)) for k in ref[0]}
    ours_s = statistics.median(r["total_s"] for r in runs_ours)
    plain_per_ep = statistics.median(runs_plain)
    out = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "load_average": [round(x, 1) for x in os.getloadavg()],
        "graph": {"nodes": g.n, "edges": int(g.indices.size)}, "episodes": args.episodes,
        "mean_moves_gold": float(np.mean([len(x) - 1 for x in golds])),
        "mean_moves_pred": float(np.mean([len(x) - 1 for x in preds])),
        "numba_warmup_s": round(warm_s, 2), "generate_s": round(gen_s, 2),
        "ours_median_s": round(ours_s, 3),
        "ours_phases_median_s": {k: round(statistics.median(r[k] for r in runs_ours), 3)
                                 for k in ("score_s", "metrics_s", "sweeps_s", "validate_s")},
        "ours_ms_per_episode": round(1000 * ours_s / args.episodes, 4),
        "plain_ms_per_episode": round(1000 * plain_per_ep, 3), "plain_episodes_timed": nb,
        "plain_for_all_s_extrapolated": round(plain_per_ep * args.episodes, 1),
        "speedup": round(plain_per_ep * args.episodes / ours_s, 1),
        "max_abs_difference": diff, "episodes_exactly_at_the_threshold": len(edge),
        "random_walk_spl_by_level": runs_ours[0]["spl"],
    }
    print(json.dumps(out, indent=2))
    dest = Path(__file__).resolve().parent / "out" / "evaluate.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
