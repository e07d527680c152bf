"""Export judgements, descriptions and follows as JSON lines for the later pipeline stages.

Formats: docs/ARTIFACTS.md (``crowd/judgements.jsonl``, ``crowd/descriptions.jsonl``,
``crowd/follows.jsonl`` and the Human row, ``crowd/follows_summary.json``).
Every file is written atomically (temporary name, then rename). Qualification
answers are not exported; rejected work is, with its review state, so the
curation stage can decide (the Human row leaves rejected walks out).
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import shutil
import tempfile
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from core.io import write_json, write_jsonl

from .draft import text_source
from .models import Assignment, Draft, Item, Submission, Worker
from .navigation import human_row

log = logging.getLogger(__name__)

#: Rows fetched from the database at a time: the export streams them into its files and never holds them all.
YIELD_PER = 500


def _iso(t) -> str | None:
    return t.isoformat().replace("+00:00", "Z") if t is not None else None


def judgement_records(s: Session, region: str | None = None):
    q = (sa.select(Submission, Item, Worker).join(Item, Item.id == Submission.item_id)
         .join(Worker, Worker.id == Submission.worker_id).where(Submission.kind == "rank").order_by(Submission.id))
    if region:
        q = q.where(Item.region == region)
    for sub, item, w in s.execute(q.execution_options(yield_per=YIELD_PER)):
        p = item.payload
        yield {"pair_id": item.key, "image_a": p.get("image_a"), "image_b": p.get("image_b"),
               "winner": sub.answer.get("winner"), "worker_id": w.external_id, "platform": w.platform,
               "assignment_id": sub.assignment_id, "time_s": round(float(sub.time_s), 3),
               "served_left": sub.answer.get("served_left"), "created_at": _iso(sub.submitted_at),
               "review": sub.review, "source": sub.source, "region": item.region}


def description_records(s: Session, region: str | None = None):
    q = (sa.select(Submission, Item, Worker, Assignment).join(Item, Item.id == Submission.item_id)
         .join(Worker, Worker.id == Submission.worker_id).join(Assignment, Assignment.id == Submission.assignment_id)
         .where(Submission.kind == "describe").order_by(Submission.id))
    if region:
        q = q.where(Item.region == region)
    for sub, item, w, a in s.execute(q.execution_options(yield_per=YIELD_PER)):
        yield {"description_id": f"desc-{sub.assignment_id}", "assignment_id": sub.assignment_id,
               "route_id": item.key, "worker_id": w.external_id,
               "platform": "simulated" if sub.source == "simulated" else w.platform, "source": sub.source,
               "landmarks": list(sub.answer.get("landmarks") or []),
               "directions": list(sub.answer.get("directions") or []),
               "started_at": _iso(sub.started_at), "submitted_at": _iso(sub.submitted_at),
               "time_s": round(float(sub.time_s), 3), "keystrokes": sub.keystrokes, "paste_events": sub.paste_events,
               "review": sub.review, "feedback": sub.feedback, "region": item.region,
               "external_assignment_id": a.external_assignment_id,
               # Whose text it is (annotation_ui.draft): human, llm-edited (a verified draft), simulated.
               "text_source": text_source(source=sub.source, answer=sub.answer),
               "draft_id": sub.answer.get("draft_id"), "draft_source": sub.answer.get("draft_source"),
               "edit_distance": sub.answer.get("edit_distance")}


def draft_records(s: Session, region: str | None = None):
    """The stored LLM drafts as descriptions no person wrote or checked (``text_source = "llm-only"``)."""
    q = sa.select(Draft).where(Draft.status == "drafted").order_by(Draft.id)
    if region:
        q = q.where(Draft.region == region)
    for d in s.scalars(q.execution_options(yield_per=YIELD_PER)):
        yield {"description_id": f"draft-{d.id}", "assignment_id": None, "route_id": d.route_id,
               "worker_id": d.source, "platform": "llm", "source": "llm", "landmarks": list(d.landmarks or []),
               "directions": list(d.directions or []), "started_at": None, "submitted_at": _iso(d.created_at),
               "time_s": None, "keystrokes": None, "paste_events": None, "review": "pending", "feedback": None,
               "region": d.region, "external_assignment_id": None, "text_source": "llm-only", "draft_id": d.id,
               "draft_source": d.source, "draft_prompt_version": d.prompt_version, "edit_distance": None}


def follow_records(s: Session, region: str | None = None):
    """One record per stored walk: who, which instruction, every step with its timings, the metrics."""
    q = (sa.select(Submission, Item, Worker, Assignment).join(Item, Item.id == Submission.item_id)
         .join(Worker, Worker.id == Submission.worker_id).join(Assignment, Assignment.id == Submission.assignment_id)
         .where(Submission.kind == "follow").order_by(Submission.id))
    if region:
        q = q.where(Item.region == region)
    for sub, item, w, a in s.execute(q.execution_options(yield_per=YIELD_PER)):
        p, ans = item.payload, sub.answer or {}
        yield {"follow_id": f"follow-{sub.assignment_id}", "assignment_id": sub.assignment_id,
               "worker_id": w.external_id, "platform": "simulated" if sub.source == "simulated" else w.platform,
               "source": sub.source, "instruction_origin": p.get("origin"), "description_id": p.get("description_id"),
               "release_id": p.get("release_id"), "route_id": p.get("route_id"), "level": p.get("level"),
               "instruction": p.get("instruction"), "start_node": p.get("start_node"),
               "start_heading": p.get("start_heading"), "goal_node": (p.get("gold") or [None])[-1],
               "gold": list(p.get("gold") or []), "gold_length_m": p.get("gold_length_m"),
               "budget_m": ans.get("budget_m"), "trajectory": list(ans.get("trajectory") or []),
               "actions": list(ans.get("actions") or []), "steps": list(ans.get("steps") or []),
               "stopped_by": ans.get("stopped_by"), "path_length_m": ans.get("path_length_m"),
               "metrics": dict(ans.get("metrics") or {}), "started_at": _iso(sub.started_at),
               "submitted_at": _iso(sub.submitted_at), "time_s": round(float(sub.time_s), 3),
               "signals": {k: v for k, v in (sub.signals or {}).items() if k != "platform"},
               "review": sub.review, "feedback": sub.feedback, "region": item.region,
               "external_assignment_id": a.external_assignment_id}


def follows_summary(records) -> dict:
    """The Human row (paper Table 3) of exported walks: per source and level, rejected walks left out."""
    records = list(records)
    kept = [r for r in records if r["review"] != "rejected"]
    return {"rows": human_row(kept), "walks": len(records), "rejected_left_out": len(records) - len(kept),
            "paper_human_row": {"spl": 0.611, "ne_m": 124.5, "steps": 35.5},
            "note": "SPL, success (SR), TC, nDTW, SDTW and SED are fractions; ne_m and spd_m metres (straight-line "
                    "and along the graph). Rows with source 'simulated' come from the labelled stand-in follower, "
                    "never from people."}


class NothingToExport(ValueError):
    """The database holds nothing to export; the message says so, and nothing was written."""


FILES = {"judgements": "judgements.jsonl", "descriptions": "descriptions.jsonl", "follows": "follows.jsonl"}
_KINDS = {"judgements": "rank", "descriptions": "describe", "follows": "follow"}


def _counts(s: Session, region: str | None, include_drafts: bool) -> dict[str, int]:
    """Count each kind's records; raise ``NothingToExport`` when there are none at all."""
    counts = {}
    for kind, sub_kind in _KINDS.items():
        q = sa.select(sa.func.count()).select_from(Submission).join(Item, Item.id == Submission.item_id) \
            .where(Submission.kind == sub_kind)
        counts[kind] = s.scalar(q.where(Item.region == region) if region else q)
    if include_drafts:
        q = sa.select(sa.func.count()).select_from(Draft).where(Draft.status == "drafted")
        counts["descriptions"] += s.scalar(q.where(Draft.region == region) if region else q)
    if not any(counts.values()):
        s.rollback()
        where = f" of region {region!r}" if region else ""
        msg = (f"The database holds no judgements, descriptions or follows{where} yet, so nothing was exported "
               "and no file was written.")
        raise NothingToExport(msg)
    return counts


def _stream(s: Session, kind: str, region: str | None, include_drafts: bool):
    """Yield ``kind``'s records in order (the drafts after the descriptions, with ``include_drafts``)."""
    yield from {"judgements": judgement_records, "descriptions": description_records,
                "follows": follow_records}[kind](s, region)
    if kind == "descriptions" and include_drafts:
        yield from draft_records(s, region)


def _holds_data(path: Path) -> bool:
    return path.exists() and path.stat().st_size > 0


def _write(out: Path, s: Session, region: str | None, include_drafts: bool, *, write_empty: bool) -> dict[str, int]:
    """Stream each kind's file; an empty kind is written only where no file with data is (or ``write_empty``)."""
    counts: dict = {**_counts(s, region, include_drafts), "skipped": []}
    walks: list[dict] = []  # what the Human row averages of each walk, not its steps

    def noted(recs):
        for r in recs:
            walks.append({"source": r["source"], "level": r["level"], "metrics": r["metrics"], "review": r["review"]})
            yield r

    try:
        for kind, name in FILES.items():
            if counts[kind] or write_empty or not _holds_data(out / name):
                recs = _stream(s, kind, region, include_drafts)
                counts[kind] = write_jsonl(out / name, noted(recs) if kind == "follows" else recs)
            else:
                counts["skipped"].append(name)
    finally:
        s.rollback()
    if "follows.jsonl" not in counts["skipped"]:
        write_json(out / "follows_summary.json", follows_summary(walks))
    return counts


def export(s: Session, out_dir: str | Path, *, region: str | None = None, write_empty: bool = False,
           include_drafts: bool = False) -> dict[str, int]:
    """Write ``judgements.jsonl``, ``descriptions.jsonl``, ``follows.jsonl`` and ``follows_summary.json``.

    Each file is written atomically, and the counts are returned. A kind the database holds none of never
    replaces a file that holds data (say the simulated crowd's judgements, the
    ranker's input): that file is kept and named in ``counts["skipped"]``
    (``write_empty=True`` writes it empty all the same). When there is nothing at
    all, ``NothingToExport`` is raised before anything is created. With
    ``include_drafts`` the stored LLM drafts join the descriptions, as ``llm-only`` ones.
    """
    out = Path(out_dir)
    _counts(s, region, include_drafts)  # nothing at all: raise before the folder is made
    out.mkdir(parents=True, exist_ok=True)
    counts = _write(out, s, region, include_drafts, write_empty=write_empty)
    log.info("Exported %s judgements, %s descriptions and %s follows to %s", f"{counts['judgements']:,}",
             f"{counts['descriptions']:,}", f"{counts['follows']:,}", out)
    return counts


def export_to_new_folder(s: Session, root: str | Path, *, region: str | None = None) -> tuple[Path, dict[str, int]]:
    """Export into a new folder ``root/<UTC time>`` (made whole, then renamed into place); return it and the counts."""
    _counts(s, region, False)  # nothing at all: raise before the folder is made
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = dt.datetime.now(dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    tmp = Path(tempfile.mkdtemp(prefix=f".{stamp}-", dir=root))
    try:
        counts = _write(tmp, s, region, False, write_empty=True)
        for n in range(1000):
            final = root / (stamp if n == 0 else f"{stamp}-{n}")
            try:
                os.rename(tmp, final)  # fails when final exists (a non-empty directory)
            except OSError:
                if not final.exists():
                    raise
                continue
            break
        else:
            msg = f"Could not find a free export folder name under {root}."
            raise RuntimeError(msg)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("Exported %s judgements, %s descriptions and %s follows to %s", f"{counts['judgements']:,}",
             f"{counts['descriptions']:,}", f"{counts['follows']:,}", final)
    return final, counts
