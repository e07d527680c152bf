"""Benchmark: peak memory of the app's export (``python -m annotation_ui export``), streamed vs held in lists.

Usage::

    .venv/bin/python bench/export_memory.py [--follows 20000] [--steps 60] [--baseline REV]

Fills a SQLite database (the app's schema) with ``--follows`` follow walks of
``--steps`` steps each, as the paper-scale crowd pass leaves them (a trajectory,
actions, per-step timings and metrics per walk), and the same number of
descriptions and judgements. Then it exports it, in a fresh process per run and
three runs each, with this tree's ``annotation_ui/export.py`` and with the one at
``--baseline`` (default ``76fc12f``, which built every record in lists before
writing), and reports each one's peak RSS (``VmHWM``, before the export and at its end) and wall time, the
medians and their ratios. The two exports' files are compared byte for byte.
"""

from __future__ import annotations

import argparse
import datetime as dt
import filecmp
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RUN = r"""
import importlib.util, json, sys, time
def hwm_mib():  # this process's peak RSS (VmHWM; unlike ru_maxrss it does not carry the parent's across exec)
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1024
sys.path.insert(0, {root!r})
from annotation_ui.db import make_engine
from sqlalchemy.orm import Session
if {path!r}:
    spec = importlib.util.spec_from_file_location("annotation_ui._baseline_export", {path!r})
    mod = importlib.util.module_from_spec(spec); sys.modules[spec.name] = mod; spec.loader.exec_module(mod)
else:
    import annotation_ui.export as mod
eng = make_engine({url!r})
base = hwm_mib()
t0 = time.perf_counter()
with Session(eng) as s:
    counts = mod.export(s, {out!r})
print(json.dumps({{"wall_s": time.perf_counter() - t0, "peak_mib": hwm_mib(),
                  "before_mib": base, "follows": counts["follows"]}}))
"""


def fill(url: str, n: int, steps: int) -> None:
    import sqlalchemy as sa
    from sqlalchemy.orm import Session

    from annotation_ui.db import make_engine
    from annotation_ui.models import Assignment, Base, Item, Submission, Worker

    eng = make_engine(url)
    Base.metadata.create_all(eng)
    t = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    with Session(eng) as s:
        s.execute(sa.insert(Worker), [{"id": f"simulated:sim-{k:02d}", "platform": "simulated",
                                       "external_id": f"sim-{k:02d}", "source": "simulated"} for k in range(10)])
        for kind, sub_kind in (("follow", "follow"), ("describe", "describe"), ("rank", "rank")):
            off = {"follow": 0, "describe": n, "rank": 2 * n}[kind]
            items, assigns, subs = [], [], []
            for i in range(n):
                gold = list(range(i, i + steps))
                payload = ({"origin": "release", "route_id": f"r{i}", "level": 1 + i % 4, "instruction": "walk " * 60,
                            "start_node": i, "start_heading": 90.0, "gold": gold, "gold_length_m": 10.0 * steps}
                           if kind == "follow" else {"image_a": f"a{i}", "image_b": f"b{i}"} if kind == "rank" else {})
                answer = ({"trajectory": gold, "actions": ["forward"] * steps,
                           "steps": [{"node": g, "t_ms": 1000 * k, "action": "forward", "heading": 90.0}
                                     for k, g in enumerate(gold)],
                           "stopped_by": "worker", "path_length_m": 10.0 * steps, "budget_m": 13.0 * steps,
                           "metrics": {"spl": 1.0, "success": 1.0, "ne_m": 0.0, "tc": 1.0, "ndtw": 1.0}}
                          if kind == "follow" else {"winner": "a"} if kind == "rank" else
                          {"landmarks": ["the red brick building"] * 4, "directions": ["go straight " * 3] * 4})
                items.append({"id": off + i + 1, "region": "bench", "kind": kind, "key": f"{kind}-{i}",
                              "payload": payload})
                assigns.append({"id": f"{kind}{i}", "item_id": off + i + 1, "kind": kind, "slot": 0,
                                "status": "submitted", "worker_id": f"simulated:sim-{i % 10:02d}"})
                subs.append({"assignment_id": f"{kind}{i}", "item_id": off + i + 1,
                             "worker_id": f"simulated:sim-{i % 10:02d}", "kind": sub_kind, "platform": "simulated",
                             "source": "simulated", "answer": answer, "started_at": t, "submitted_at": t,
                             "time_s": 30.0, "signals": {}, "review": "pending"})
            s.execute(sa.insert(Item), items)
            s.execute(sa.insert(Assignment), assigns)
            s.execute(sa.insert(Submission), subs)
        s.commit()


def run(url: str, out: Path, module_path: str) -> dict:
    code = RUN.format(root=str(ROOT), path=module_path, url=url, out=str(out))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--follows", type=int, default=20000)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", default="76fc12f")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="export-mem-") as tmp:
        tmp = Path(tmp)
        url = f"sqlite:///{tmp / 'app.db'}"
        fill(url, args.follows, args.steps)
        old = tmp / "export_baseline.py"
        old.write_text(subprocess.run(["git", "-C", str(ROOT), "show", f"{args.baseline}:annotation_ui/export.py"],
                                      capture_output=True, text=True, check=True).stdout)
        rows: dict[str, list[dict]] = {"streamed": [], "baseline": []}
        for k in range(args.repeats):  # interleaved, so both see the same machine
            rows["streamed"].append(run(url, tmp / f"new{k}", ""))
            rows["baseline"].append(run(url, tmp / f"old{k}", str(old)))
        same = all(filecmp.cmp(tmp / "new0" / f, tmp / "old0" / f, shallow=False)
                   for f in ("judgements.jsonl", "descriptions.jsonl", "follows.jsonl", "follows_summary.json"))
        size = (tmp / "new0" / "follows.jsonl").stat().st_size / 2**20
    med = {k: {m: statistics.median(r[m] for r in v) for m in ("wall_s", "peak_mib", "before_mib")}
           for k, v in rows.items()}
    report = {"follows": args.follows, "steps": args.steps, "repeats": args.repeats, "baseline": args.baseline,
              "follows_jsonl_mib": round(size, 1), "identical_files": same, "median": med,
              "peak_ratio": med["streamed"]["peak_mib"] / med["baseline"]["peak_mib"],
              "wall_ratio": med["streamed"]["wall_s"] / med["baseline"]["wall_s"],
              "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "load_average": os.getloadavg(), "runs": rows}
    print(json.dumps(report, indent=2))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
