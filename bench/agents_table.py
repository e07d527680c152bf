"""Benchmark: the paper's Tables 3, 5 and 6 with the learned agents on a release (our rows beside the paper's).

    .venv/bin/python bench/agents_table.py --release bench/out/paper_scale_full/1/sf-paper/release/v1 \\
        --out bench/out/agents_table --train-records 2000 --test-per-level 100 --epochs 10 \\
        --agents random seq2seq talk2nav talk2nav-memory talk2nav-matching talk2nav-segments

Each agent is trained on a seeded sample of ``--train-records`` training records
(levels 1-4 mixed, the paper's "All"; ``subset`` of the agents' configs) for
``--epochs`` epochs with the small settings of ``make agent`` (bench/agents.py's
``SETTINGS``), then rolled out greedily on a seeded sample of
``--test-per-level`` test records of each level; the evaluator scores SPL,
navigation error and total steps per level (budget +30 %, threshold 100 m), the
columns of the paper's Table 3 (4 landmarks: SPL, NE, steps), Table 5 (SPL per
level) and Table 6 (the ablations: ``talk2nav-memory`` is talk2nav without memory,
``-matching`` without the matching modules, ``-segments`` without the language
segmentation). ``random`` is the evaluator's random walk on the same records, ``always-ahead`` the policy
that always goes straight on (the bar above the majority action).
Every module is trained from scratch, and the release's text is the simulated
crowd's. Writes ``table.json`` and ``table.md`` into ``--out`` (a scratch
folder; never inside the release) and one run folder per agent.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import SETTINGS  # noqa: E402  (bench/ is on the path when this script runs)

#: The paper's rows: SPL % per level (Table 5), and NE m and total steps at 4 landmarks (Table 3); Table 6's SPL.
PAPER = {
    "random": {"spl": [31.05, 16.95, 9.04, 2.88], "ne_m": 1986.23, "steps": 52.1},
    "seq2seq": {"spl": [55.63, 26.76, 18.31, 8.77], "ne_m": 887.57, "steps": 45.9},
    "talk2nav": {"spl": [74.28, 43.08, 27.96, 11.92], "ne_m": 633.85, "steps": 42.2},
    "talk2nav-memory": {"spl": [None, None, None, 6.87], "ne_m": 1374.02, "steps": 48.74},
}
ABLATION = {"talk2nav-memory": "use_memory", "talk2nav-matching": "use_matching", "talk2nav-segments": "use_segments"}


def test_records(rel, per_level: int, seed: int) -> list:
    from navigation.agents.train import sample_records

    return [r for level in (1, 2, 3, 4) for r in sample_records(rel.records("test", level), per_level, seed)]


def score(graph, records, preds) -> dict:
    from navigation.agents.train import EXTRA
    from navigation.evaluate import evaluate

    by_id = {p["instr_id"]: p["trajectory"] for p in preds}
    out = {}
    for level in (1, 2, 3, 4):
        eps = [(list(r.nodes), by_id[r.id]) for r in records if r.level == level]
        m = evaluate(graph, eps, extra=EXTRA)
        out[str(level)] = {"spl": m["spl"], "ne_m": m["ne_m"], "steps": m["steps"], "success": m["success"],
                           "episodes": m["episodes"]}
    return out


def run_agent(name: str, rel, records, args) -> dict:
    """Train ``name`` (an agent or an ablation) and score its greedy walks on ``records``; return its row."""
    from navigation.agents import train

    agent = "talk2nav" if name.startswith("talk2nav") else name
    over = {**SETTINGS[agent], "subset": str(args.train_records), "eval_every": "0", "seed": str(args.seed)}
    if name in ABLATION:
        over[ABLATION[name]] = "false"
    out = args.out / name
    t0, c0 = time.perf_counter(), time.process_time()
    m = train.train_agent(rel.root, agent, out, device=args.device, epochs=args.epochs, overrides=over,
                          progress=not args.quiet)
    t_train = time.perf_counter() - t0
    dev = train.pick_device(args.device)
    state = train.load_checkpoint(out, dev)
    cfg = train.make_config(agent, state["config"])
    module, inputs = train._agent_inputs(agent, cfg, rel, False)  # the training run's inputs, kept in this process
    vocab = train.Vocab(state["vocab"][2:])
    model = module.build(cfg, len(vocab), inputs).to(dev)
    model.load_state_dict(state["state_dict"])
    if hasattr(module, "prepare"):
        module.prepare(model, inputs, dev)
    preds = train.run_greedy(module, model, inputs, records, vocab, cfg, dev)
    return {"name": name, "levels": score(inputs.graph, records, preds), "train_records": m["train_records"],
            "epochs": args.epochs, "train_spl": m["final"]["train"]["spl"], "train_wall_s": t_train,
            "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
            "token_accuracy": m["pretraining"].get("token_accuracy")}


def run_random(rel, records, seed: int) -> dict:
    from navigation.agents.train import EXTRA
    from navigation.evaluate import random_predictions
    from navigation.graph import Graph

    graph = Graph.read(rel.root)
    preds = random_predictions(graph, records, seed=seed, extra=EXTRA, mode="relative")
    return {"name": "random", "levels": score(graph, records, preds)}


def run_ahead(rel, records) -> dict:
    """The policy that always goes straight on until the budget ends: the bar an agent that learnt only the
    majority action ("ahead") reaches, and the one a learned agent must clear to show it reads the instruction."""
    import numpy as np

    from navigation.agents.episodes import Walks
    from navigation.agents.train import EXTRA
    from navigation.env import GraphEnv
    from navigation.graph import Graph

    graph = Graph.read(rel.root)
    walks = Walks(GraphEnv(graph, mode="relative", no_road="nearest"), records, extra=EXTRA, distances={})
    while not walks.done.all():
        walks.step(np.zeros(len(walks), dtype=np.int64))
    return {"name": "always-ahead", "levels": score(graph, records, walks.predictions())}


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def markdown(rows: list[dict], meta: dict) -> str:
    head = ("| method | SPL % L1 | L2 | L3 | L4 | NE m (L4) | steps (L4) | paper SPL % L1 / L2 / L3 / L4 | "
            "paper NE m / steps (L4) |\n|---|---:|---:|---:|---:|---:|---:|---|---|")
    lines = [head]
    for r in rows:
        lv, p = r["levels"], PAPER.get(r["name"])
        paper = " / ".join("-" if x is None else f"{x:.2f}" for x in p["spl"]) if p else "-"
        lines.append(f"| {r['name']} | " + " | ".join(_pct(lv[k]["spl"]) for k in "1234") +
                     f" | {lv['4']['ne_m']:.0f} | {lv['4']['steps']:.1f} | {paper} | " +
                     (f"{p['ne_m']:.0f} / {p['steps']:.1f}" if p else "-") + " |")
    return (f"{meta['test_records']} test records ({meta['test_per_level']} per level), agents trained on "
            f"{meta['train_records']} training records for {meta['epochs']} epochs; simulated crowd text, every "
            "module trained from scratch.\n\n" + "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--release", type=Path, required=True)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out" / "agents_table")
    ap.add_argument("--agents", nargs="+", default=["random", "always-ahead", "seq2seq", "talk2nav", *ABLATION])
    ap.add_argument("--train-records", type=int, default=2000)
    ap.add_argument("--test-per-level", type=int, default=100)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.out.resolve().is_relative_to(args.release.resolve()):
        ap.error("--out must not be inside --release")
    from navigation.release import load_release

    rel = load_release(args.release)
    records = test_records(rel, args.test_per_level, args.seed)
    rows = []
    for name in args.agents:
        rows.append(run_random(rel, records, args.seed) if name == "random" else run_ahead(rel, records)
                    if name == "always-ahead" else run_agent(name, rel, records, args))
        print(json.dumps(rows[-1]), flush=True)
    meta = {"release": str(args.release), "train_records": args.train_records, "test_per_level": args.test_per_level,
            "test_records": len(records), "epochs": args.epochs, "seed": args.seed, "device": args.device,
            "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_average": os.getloadavg()}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.json").write_text(json.dumps({**meta, "rows": rows, "paper": PAPER}, indent=2) + "\n")
    (args.out / "table.md").write_text(markdown(rows, meta))
    print(markdown(rows, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
