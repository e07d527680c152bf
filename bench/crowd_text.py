"""How the simulated crowd's text compares with the paper's: lengths, cross-worker duplicates, vocabulary growth.

    .venv/bin/python bench/crowd_text.py --region hel-crowd --region oak-crowd [--routes 300] [--workers 30]
        [--baseline HEAD]

For each region (its ``data/<region>/graph`` must exist):

1. **The chain's own text**, when the region has been through the crowd pass
   and curation (``data/<region>/curated/``): Table 1's three length rows,
   computed by ``pipeline._stats.release_stats`` from the curated
   instructions (the release's stats.json when there is one), and the share
   of descriptions curation flags ``duplicate``.
2. **A larger corpus**: ``--routes`` routes sampled on the region's graph by
   the routes stage (``python -m pipeline routes``, the region's constraints),
   landmarks chosen by ``pipeline.landmarks.select_landmarks`` with the
   paper's weights and a fixed random score per node for the ranker's f3
   (no panoramas are rendered for these routes), ``--per-route`` descriptions per route by workers drawn from a
   pool of ``--workers`` (``runner.simulated_records``), curated by
   ``pipeline.curate.curate_descriptions`` with the offline spell corrector.
   Its lengths, duplicate rate and vocabulary growth: ``V(n)``, the distinct
   lower-cased words (the ``_stats`` tokeniser) of the curated instructions of
   the first ``n`` routes, averaged over 5 random route orders, and Heaps' law
   ``V = K n^beta`` fitted by least squares on log-log, over routes and over
   word tokens. With ``--baseline GIT_REF`` the same routes, workers and
   slots are also written by the describer committed at that ref, side by side.

Writes ``bench/out/crowd_text.md``, ``crowd_text.json`` and ``crowd_text.png``
(vocabulary growth and the three length distributions beside the paper's means).
Every text here is the labelled simulated crowd's.
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from annotation_ui.simulated.runner import simulated_records  # noqa: E402
from core.io import read_jsonl  # noqa: E402
from pipeline import _stats  # noqa: E402
from pipeline._spell import SymSpellCorrector, protected_vocabulary, words  # noqa: E402
from pipeline.curate import CurateConfig, curate_descriptions, region_names  # noqa: E402
from pipeline.landmarks import LandmarksConfig, Skip, select_landmarks  # noqa: E402

PAPER = {"landmark": 8.0, "directional": 7.2, "navigational": 68.8}
OUT = ROOT / "bench" / "out"


def release_records(curated: list[dict]) -> list[dict]:
    """Curated descriptions as the release's route records, as far as ``_stats.release_stats`` reads them."""
    return [{"route_id": r["route_id"], "pano_ids": [], "instruction": r["instruction"],
             "segments": r["instruction"]["segments"]} for r in curated]


def duplicate_share(curated: list[dict]) -> float:
    """The share of descriptions curation flags ``duplicate`` (another worker wrote the same text)."""
    return float(np.mean([any(f["flag"] == "duplicate" for f in r["flags"]) for r in curated])) if curated else 0.0


def chain_figures(region: str) -> dict | None:
    """Table 1's lengths and the duplicate share of the region's own crowd pass, or None before curation."""
    cur = ROOT / "data" / region / "curated" / "descriptions.jsonl"
    if not cur.exists():
        return None
    curated = read_jsonl(cur)
    stats = _stats.release_stats(release_records(curated))["values"]
    release = ROOT / "data" / region / "release" / "v1" / "stats.json"
    source = "curated"
    if release.exists():
        rel = json.loads(release.read_text())
        stats = rel.get("values", stats)
        source = "release stats.json"
    return {"source": source, "descriptions": len(curated), "routes": len({r["route_id"] for r in curated}),
            "workers": len({r["worker_id"] for r in curated}), "duplicate_share": duplicate_share(curated),
            "landmark": stats["landmark_length_w"], "directional": stats["directional_length_w"],
            "navigational": stats["description_length_w"], "vocabulary": stats["vocabulary"]}


def sample_routes(region: str, n: int, seed: int, tmp: Path) -> list[dict]:
    """Routes on the region's graph by the routes stage's own command (the region's constraints)."""
    out = tmp / f"{region}-routes.jsonl"
    cmd = [sys.executable, "-m", "pipeline", "routes", "--region", region, "--graph",
           str(ROOT / "data" / region / "graph"), "--out", str(out), "--n", str(n), "--seed", str(seed), "--no-plot"]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True)
    return read_jsonl(out)


def choose_landmarks(routes: list[dict], graph_dir: Path, *, seed: int = 0) -> list[dict]:
    """Landmarks by the stage's selector, the ranker's f3 stood in for by a fixed random score per node.

    No panoramas are rendered for these routes, so there is no ranker score; a
    normal score drawn once per node (the same node scores the same on every
    route, as a ranker's would) keeps the paper's weights (1, 1, 3) meaningful.
    """
    import pandas as pd

    from core.geo import haversine_m

    nodes = pd.read_parquet(graph_dir / "nodes.parquet").sort_values("node_id")
    lat, lon, inter = (nodes["lat"].to_numpy(float), nodes["lon"].to_numpy(float),
                       nodes["is_intersection"].to_numpy(bool))
    cfg = LandmarksConfig()
    score = np.random.default_rng(seed).normal(size=len(lat))
    out = []
    for r in routes:
        ns = np.asarray(r["nodes"], dtype=int)
        cum = np.concatenate([[0.0], np.cumsum(haversine_m(lat[ns[:-1]], lon[ns[:-1]], lat[ns[1:]], lon[ns[1:]]))])
        ids = [f"n{n}" for n in ns]
        rec = select_landmarks(r["route_id"], ns.tolist(), ids, cum, inter[ns],
                               {f"n{n}": float(score[n]) for n in ns}, cfg)
        if not isinstance(rec, Skip):
            out.append({"route_id": rec["route_id"], "landmarks": rec["landmarks"], "sub_routes": rec["sub_routes"]})
    return out


def heaps(curated: list[dict], *, orders: int = 5, seed: int = 0) -> dict:
    """``V(n)`` over routes (and over tokens), averaged over random route orders; Heaps' beta fitted on log-log."""
    by_route: dict[str, list[list[str]]] = {}
    for r in curated:
        by_route.setdefault(r["route_id"], []).append([w.lower() for w in words(r["instruction"]["text"])])
    ids = sorted(by_route)
    n_max = len(ids)
    ns = sorted({int(round(x)) for x in np.geomspace(1, n_max, 25)})
    v = np.zeros((orders, len(ns)))
    tok = np.zeros((orders, len(ns)))
    for o in range(orders):
        order = ids[:]
        random.Random(f"heaps:{seed}:{o}").shuffle(order)
        seen: set[str] = set()
        n_tok, j = 0, 0
        for k, rid in enumerate(order, 1):
            for ws in by_route[rid]:
                seen.update(ws)
                n_tok += len(ws)
            if j < len(ns) and ns[j] == k:
                v[o, j], tok[o, j] = len(seen), n_tok
                j += 1
    vm, tm = v.mean(0), tok.mean(0)
    beta_n, logk_n = np.polyfit(np.log(ns), np.log(vm), 1)
    beta_t, logk_t = np.polyfit(np.log(tm), np.log(vm), 1)
    half = [i for i, n in enumerate(ns) if n >= max(2, n_max // 10)]
    beta_upper = float(np.polyfit(np.log(np.array(ns)[half]), np.log(vm[half]), 1)[0]) if len(half) >= 3 else None
    return {"n": ns, "V": vm.round(1).tolist(), "tokens": tm.round(0).tolist(), "beta_routes": float(beta_n),
            "K_routes": float(np.exp(logk_n)), "beta_tokens": float(beta_t), "K_tokens": float(np.exp(logk_t)),
            "beta_routes_upper": beta_upper}


def describer_at(ref: str, tmp: Path):
    """The simulated describer module as committed at git ``ref`` (the baseline), imported from a temp file."""
    import importlib.util

    src = subprocess.run(["git", "show", f"{ref}:annotation_ui/simulated/describer.py"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    path = tmp / f"describer_{ref.replace('/', '_')}.py"
    path.write_text(src)
    name = f"_baseline_describer_{abs(hash(ref))}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def baseline_records(records: list[dict], routes: list[dict], marks: list[dict], graph_dir: Path, old,
                     *, seed: int) -> list[dict]:
    """The same routes, workers and slots written by the baseline describer (its seed rule: seed * 1000 + slot)."""
    by_id, by_rec = {r["route_id"]: r for r in routes}, {m["route_id"]: m for m in marks}
    out, slot = [], {}
    for r in records:
        k = slot[r["route_id"]] = slot.get(r["route_id"], -1) + 1
        text = old.describe_route(by_id[r["route_id"]], by_rec[r["route_id"]], graph_dir, seed=seed * 1000 + k)
        out.append(dict(r, landmarks=text["landmarks"], directions=text["directions"]))
    return out


def text_figures(records: list[dict], graph_dir: Path, *, seed: int) -> dict:
    """Curate ``records`` offline; return their lengths, duplicate share, flags and vocabulary growth."""
    streets, names = region_names(graph_dir)
    protected = protected_vocabulary(names)
    curated = curate_descriptions(records, streets=streets, protected=protected,
                                  corrector=SymSpellCorrector(protected), config=CurateConfig(), progress=False)
    st = _stats.release_stats(release_records(curated))
    flags: dict[str, int] = {}
    for r in curated:
        for k in {f["flag"] for f in r["flags"]}:
            flags[k] = flags.get(k, 0) + 1
    return {"descriptions": len(curated), "duplicate_share": duplicate_share(curated), "flags": flags,
            "corrections": sum(len(r["corrections"]) for r in curated),
            "landmark": st["values"]["landmark_length_w"], "directional": st["values"]["directional_length_w"],
            "navigational": st["values"]["description_length_w"], "vocabulary": st["values"]["vocabulary"],
            "lengths": st["lengths"], "heaps": heaps(curated, seed=seed)}


def corpus_figures(region: str, *, n_routes: int, workers: int, per_route: int, seed: int, tmp: Path,
                   baseline: str | None = None) -> dict:
    graph_dir = ROOT / "data" / region / "graph"
    t0 = time.perf_counter()
    routes = sample_routes(region, n_routes, seed, tmp)
    marks = choose_landmarks(routes, graph_dir, seed=seed)
    t1 = time.perf_counter()
    records = simulated_records(routes, marks, graph_dir, seed=seed, workers_per_route=per_route, n_workers=workers)
    t2 = time.perf_counter()
    base = None
    if baseline:
        old = baseline_records(records, routes, marks, graph_dir, describer_at(baseline, tmp), seed=seed)
        base = {k: v for k, v in text_figures(old, graph_dir, seed=seed).items() if k != "lengths"}
        base["ref"] = baseline
        base["examples"] = [{"landmarks": r["landmarks"], "directions": r["directions"]} for r in old[:2]]
    t3 = time.perf_counter()
    out = text_figures(records, graph_dir, seed=seed)
    t4 = time.perf_counter()
    return {**out, "routes": len(marks), "workers": workers, "per_route": per_route, "baseline": base,
            "seconds": {"routes_and_landmarks": round(t1 - t0, 1), "describe": round(t2 - t1, 1),
                        "curate": round(t4 - t3, 1)},
            "examples": [{"landmarks": r["landmarks"], "directions": r["directions"]} for r in records[:3]]}


def _band(value: float, paper: float) -> str:
    return f"{value:.1f} ({100 * (value / paper - 1):+.0f} %)"


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    for region, res in results.items():
        h = res["corpus"]["heaps"]
        n, v = np.array(h["n"]), np.array(h["V"])
        ax.loglog(n, v, "o", ms=4, label=f"{region} (beta = {h['beta_routes']:.2f})")
        colour = ax.lines[-1].get_color()
        ax.loglog(n, h["K_routes"] * n ** h["beta_routes"], "-", lw=1, color=colour)
        base = res["corpus"].get("baseline")
        if base:
            hb = base["heaps"]
            ax.loglog(hb["n"], hb["V"], "x", ms=4, color=colour, alpha=0.6,
                      label=f"{region}, baseline {base['ref']} (beta = {hb['beta_routes']:.2f})")
    n = np.array([1, max(len(r["corpus"]["heaps"]["n"]) and r["corpus"]["heaps"]["n"][-1] for r in results.values())])
    v0 = min(r["corpus"]["heaps"]["V"][0] for r in results.values())
    for b in (0.4, 0.7):
        ax.loglog(n, v0 * n ** b, ":", color="grey", lw=1)
        ax.annotate(f"slope {b}", (n[-1] * 0.55, v0 * (n[-1] * 0.55) ** b), fontsize=8, color="grey",
                    va="bottom", ha="right")
    ax.set_xlabel("routes described (3 descriptions each)")
    ax.set_ylabel("vocabulary (distinct words, curated text)")
    ax.set_title("Vocabulary growth (Heaps' law)")
    ax.legend(fontsize=8)
    for ax, key, bins in ((axes[0, 1], "landmark", np.arange(0, 31)), (axes[1, 0], "directional", np.arange(0, 31)),
                          (axes[1, 1], "navigational", np.arange(0, 161, 5))):
        for region, res in results.items():
            xs = res["corpus"]["lengths"][key]
            ax.hist(xs, bins=bins, alpha=0.45, density=True, label=f"{region} (mean {np.mean(xs):.1f})")
        ax.axvline(PAPER[key], color="k", ls="--", lw=1, label=f"paper mean {PAPER[key]:g}")
        ax.axvspan(0.75 * PAPER[key], 1.25 * PAPER[key], color="k", alpha=0.06, label="paper +-25 %")
        ax.set_xlabel(f"{key} description length (words)")
        ax.set_ylabel("share")
        ax.legend(fontsize=8)
    fig.suptitle("Simulated crowd text (labelled simulated) against Talk2Nav (sec. 3.2.2, Table 1)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(results: dict, args: argparse.Namespace) -> str:
    lines = ["# Simulated crowd text against the paper", "",
             f"Command: `.venv/bin/python bench/crowd_text.py {' '.join(f'--region {r}' for r in args.region)} "
             f"--routes {args.routes} --workers {args.workers} --per-route {args.per_route} --seed {args.seed}"
             f"{f' --baseline {args.baseline}' if args.baseline else ''}`; "
             f"{platform.machine()}, Python {platform.python_version()}.", "",
             "| region | text | routes | descriptions | landmark w (paper 8) | directional w (paper 7.2) | "
             "navigational w (paper 68.8) | duplicate flags | vocabulary | Heaps beta (routes / tokens) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for region, res in results.items():
        ch = res.get("chain")
        if ch:
            lines.append(f"| {region} | crowd pass ({ch['source']}) | {ch['routes']:,} | {ch['descriptions']:,} | "
                         f"{_band(ch['landmark'], 8)} | {_band(ch['directional'], 7.2)} | "
                         f"{_band(ch['navigational'], 68.8)} | {100 * ch['duplicate_share']:.1f} % | "
                         f"{ch['vocabulary']:,} | - |")
        c = res["corpus"]
        for label, x in ((f"corpus, baseline describer ({(c['baseline'] or {}).get('ref')})", c["baseline"]),
                         (f"corpus ({c['workers']} workers)", c)):
            if not x:
                continue
            h = x["heaps"]
            lines.append(f"| {region} | {label} | {c['routes']:,} | {x['descriptions']:,} | "
                         f"{_band(x['landmark'], 8)} | {_band(x['directional'], 7.2)} | "
                         f"{_band(x['navigational'], 68.8)} | {100 * x['duplicate_share']:.1f} % | "
                         f"{x['vocabulary']:,} | {h['beta_routes']:.2f} / {h['beta_tokens']:.2f} "
                         f"(upper half {h['beta_routes_upper']:.2f}) |")
    lines += ["", "Corpus flags (descriptions carrying each): " + "; ".join(
        f"{region}: {res['corpus']['flags'] or 'none'}, {res['corpus']['corrections']:,} spelling corrections"
        for region, res in results.items()), "",
        "Heaps beta: least squares on log-log over the whole curve (routes / word tokens); upper half: over the "
        "routes from a tenth of the corpus on.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--region", action="append", required=True, help="a region with data/<region>/graph (repeat)")
    p.add_argument("--routes", type=int, default=300, help="routes in each region's corpus")
    p.add_argument("--workers", type=int, default=30, help="simulated workers in each corpus's pool")
    p.add_argument("--per-route", type=int, default=3, help="descriptions per route")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--baseline", default=None, metavar="GIT_REF",
                   help="also write the corpus with the describer committed at GIT_REF (side by side, same routes)")
    args = p.parse_args(argv)
    for r in args.region:
        if not (ROOT / "data" / r / "graph" / "nodes.parquet").exists():
            print(f"error: data/{r}/graph/nodes.parquet is missing; run `make graph REGION={r}` first.",
                  file=sys.stderr)
            return 2
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for region in args.region:
            results[region] = {"chain": chain_figures(region),
                               "corpus": corpus_figures(region, n_routes=args.routes, workers=args.workers,
                                                        per_route=args.per_route, seed=args.seed, tmp=Path(tmp),
                                                        baseline=args.baseline)}
    args.out.mkdir(parents=True, exist_ok=True)
    plot(results, args.out / "crowd_text.png")
    md = markdown(results, args)
    (args.out / "crowd_text.md").write_text(md)
    slim = {r: {"chain": v["chain"], "corpus": {k: x for k, x in v["corpus"].items() if k != "lengths"}}
            for r, v in results.items()}
    (args.out / "crowd_text.json").write_text(json.dumps(slim, indent=1, ensure_ascii=False))
    print(md)
    print(f"-> {args.out / 'crowd_text.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
