"""LLM-drafted route descriptions, verified by people (issue 20, part 2).

``python -m annotation_ui draft --region R --endpoint URL --model NAME`` asks any
OpenAI-compatible chat-completions endpoint (``_draft_client``) for a draft of
every route-description task of the region: the 4 landmark and 4 directional
boxes, from the landmark views, the route's map sketch and the paper's guidelines
(``_draft_prompt``). Each route is one request and one transaction: the draft is
stored whole (``drafts``, ``status = "drafted"``, ``source = "llm:<model>"``, the
prompt version, the ``usage`` token counts) or, when the reply is malformed JSON,
a refusal, truncated or has the wrong number of boxes, a ``failed`` row with the
reason and no boxes. A re-run skips the routes already drafted for that model and
prompt version (failed ones are tried again). A problem with the endpoint itself
(unreachable, refused key, still 429/5xx after the retries) stops the run with
nothing stored for the route at hand.

In the app, ``DRAFT_MODE = "verify"`` shows a route's draft in the boxes of its
describe task for the worker to correct; the stored answer then records the
draft's id and the edit distance from draft to submitted text (``edit_distance``:
the character-level Levenshtein distance, summed over the boxes). ``"blind"`` (the
default, for human baselines) never sends a draft to the browser. The text source
of every description follows from that (``text_source``): ``human``,
``llm-edited``, ``llm-only`` (an exported draft no person touched) or ``simulated``.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from tqdm import tqdm

from pipeline.artifacts import RegionPaths

from . import quality
from ._draft_client import ChatClient, Completion, EndpointError
from ._draft_prompt import DEFAULT_VIEWS, PROMPT_VERSION, VIEWS, BadReply, build_messages, parse_reply
from .db import begin_write
from .models import Draft, Item, Region

log = logging.getLogger(__name__)

__all__ = ["PROMPT_VERSION", "DEFAULT_VIEWS", "VIEWS", "ChatClient", "EndpointError", "DraftReport", "draft_region",
           "levenshtein", "edit_distance", "TEXT_SOURCES", "text_source", "drafting_cost"]

#: The text sources a description can have (``text_source`` in the exports and the release).
TEXT_SOURCES = ("human", "llm-edited", "llm-only", "simulated")
DRAFT_MODES = ("blind", "verify")


def source_of(model: str) -> str:
    return f"llm:{model}"


# -- edit distance ---------------------------------------------------------------------


def levenshtein(a: str, b: str) -> int:
    """The character-level Levenshtein distance (insertions, deletions, substitutions, each 1)."""
    # A common prefix and suffix cost nothing (a verified draft is mostly kept): trim them, then the DP.
    i = 0
    while i < len(a) and i < len(b) and a[i] == b[i]:
        i += 1
    a, b = a[i:], b[i:]
    j = 0
    while j < len(a) and j < len(b) and a[-1 - j] == b[-1 - j]:
        j += 1
    if j:
        a, b = a[:-j], b[:-j]
    if len(a) < len(b):
        a, b = b, a
    prev = list(range(len(b) + 1))
    for x, ca in enumerate(a, 1):
        cur = [x]
        for y, cb in enumerate(b, 1):
            cur.append(min(prev[y] + 1, cur[y - 1] + 1, prev[y - 1] + (ca != cb)))
        prev = cur
    return prev[-1]


def edit_distance(draft: Draft, answer: dict) -> int:
    """From a draft to a submitted answer: the Levenshtein distances of the boxes, summed (8 boxes for 4 parts)."""
    total = 0
    for key in ("landmarks", "directions"):
        mine = list(getattr(draft, key) or [])
        theirs = list(answer.get(key) or [])
        for k in range(max(len(mine), len(theirs))):
            total += levenshtein(quality.clean(mine[k] if k < len(mine) else ""),
                                 theirs[k] if k < len(theirs) else "")
    return total


def text_source(*, source: str | None, answer: dict | None) -> str:
    """The text source of a stored description: ``simulated``, ``llm-edited`` (a shown draft) or ``human``."""
    if source == "simulated":
        return "simulated"  # the simulated crowd's text stays labelled simulated, draft or not
    if isinstance(answer, dict) and answer.get("draft_id") is not None:
        return "llm-edited"
    return "human"


# -- the verify mode in the app ----------------------------------------------------------
def latest_draft(s: Session, item_id: int) -> Draft | None:
    """The item's newest stored draft (``drafted``), or None."""
    return s.scalar(sa.select(Draft).where(Draft.item_id == item_id, Draft.status == "drafted")
                    .order_by(Draft.id.desc()).limit(1))


def draft_of_item(s: Session, draft_id: object, item_id: int) -> Draft | None:
    """The stored draft ``draft_id`` when it is a draft of ``item_id`` (what a verify form posts back), else None."""
    if not (isinstance(draft_id, str) and draft_id.isascii() and draft_id.isdigit() and len(draft_id) < 12):
        return None
    d = s.get(Draft, int(draft_id))
    return d if d is not None and d.item_id == item_id and d.status == "drafted" else None


def form_values(d: Draft) -> dict:
    """The describe form's box values holding draft ``d`` (``landmark_k``, ``direction_k``)."""
    out: dict = {"llm_draft_id": str(d.id)}
    for k, t in enumerate(d.landmarks or [], 1):
        out[f"landmark_{k}"] = t
    for k, t in enumerate(d.directions or [], 1):
        out[f"direction_{k}"] = t
    return out


def verify_record(d: Draft, answer: dict) -> dict:
    """What a verify-mode answer records of its draft (added to the stored answer)."""
    return {"draft_id": d.id, "draft_source": d.source, "draft_prompt_version": d.prompt_version,
            "edit_distance": edit_distance(d, answer)}


def nearest_draft_distance(s: Session, item_id: int, answer: dict) -> tuple[int, int] | None:
    """(draft id, edit distance) of the item's stored draft nearest to ``answer``; None when it has none.

    For blind mode: a text that is (almost) a stored draft came from a language model.
    """
    best = None
    for d in s.scalars(sa.select(Draft).where(Draft.item_id == item_id, Draft.status == "drafted")):
        dist = edit_distance(d, answer)
        if best is None or dist < best[1]:
            best = (d.id, dist)
    return best


# -- drafting --------------------------------------------------------------------------
@dataclass
class DraftReport:
    """What one ``draft`` run did."""

    source: str
    prompt_version: str
    routes: int = 0
    drafted: int = 0
    skipped: int = 0
    failed: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    reasons: dict = field(default_factory=dict)

    def summary(self) -> str:
        why = "; ".join(f"{k} {v:,}" for k, v in sorted(self.reasons.items()))
        return (f"Drafts with {self.source} (prompt {self.prompt_version}) for {self.routes:,} routes: "
                f"{self.drafted:,} drafted, {self.skipped:,} already drafted, {self.failed:,} failed"
                + (f" ({why})" if why else "")
                + f"; {self.prompt_tokens:,} prompt and {self.completion_tokens:,} completion tokens.")


def _judge(comp: Completion, *, n: int, max_chars: int) -> tuple[tuple[list[str], list[str]] | None, str | None]:
    """(boxes, None) for a usable reply, else (None, the reason it failed)."""
    if comp.refusal:
        return None, f"refusal: {str(comp.refusal)[:300]}"
    if comp.finish_reason == "content_filter":
        return None, "refusal: the endpoint's content filter stopped the reply (finish_reason content_filter)"
    if comp.finish_reason == "length":
        return None, "truncated: the reply hit max_tokens (finish_reason length)"
    if comp.finish_reason not in (None, "stop", "eos"):
        return None, f"unexpected finish_reason {comp.finish_reason!r}"
    try:
        return parse_reply(comp.content, n=n, max_chars=max_chars), None
    except BadReply as e:
        return None, str(e)


def _reason_kind(reason: str) -> str:
    return reason.split(":", 1)[0] if ":" in reason[:30] else reason.split(" ", 1)[0]


@dataclass(frozen=True)
class DraftJob:
    """What drafting a region needs besides the session and the client."""

    region: str
    data_dir: str
    model: str
    views: tuple[str, ...] = DEFAULT_VIEWS
    route_ids: tuple[str, ...] = ()
    limit: int | None = None
    max_chars: int = 300
    max_tokens: int = 1200
    progress: bool = True


def describe_items(s: Session, region: str, route_ids: tuple[str, ...] = ()) -> list[Item]:
    q = sa.select(Item).where(Item.region == region, Item.kind == "describe").order_by(Item.id)
    if route_ids:
        q = q.where(Item.key.in_(list(route_ids)))
    return list(s.scalars(q))


def route_keys(s: Session, region: str) -> set[str]:
    """The route ids of the region's describe tasks (for the command's checks, without loading payloads)."""
    return set(s.scalars(sa.select(Item.key).where(Item.region == region, Item.kind == "describe")))


def _store(s: Session, row: Draft) -> bool:
    """Store one route's draft (or failure) in its own transaction; False when a parallel run drafted it first."""
    begin_write(s)
    s.add(row)
    try:
        s.commit()
        return True
    except IntegrityError:
        s.rollback()
        return False


def draft_region(s: Session, client: ChatClient, job: DraftJob) -> DraftReport:
    """Draft every describe task of ``job.region`` not yet drafted for this model and prompt version.

    Raises ``EndpointError`` (after storing whatever routes were done) when the
    endpoint cannot be used; nothing of the route at hand is stored then.
    """
    source = source_of(job.model)
    rep = DraftReport(source=source, prompt_version=PROMPT_VERSION)
    items = describe_items(s, job.region, job.route_ids)
    rep.routes = len(items)
    done = set(s.scalars(sa.select(Draft.item_id).where(Draft.source == source, Draft.prompt_version == PROMPT_VERSION,
                                                       Draft.status == "drafted", Draft.region == job.region)))
    reg = s.get(Region, job.region)
    patterns = quality.street_name_patterns(reg.street_names if reg else [])
    s.commit()  # end the read; the items stay loaded (a rollback would expire them)
    todo = [it for it in items if it.id not in done]
    rep.skipped = len(items) - len(todo)
    if job.limit is not None:
        todo = todo[: job.limit]
    panos = RegionPaths.of(job.region, job.data_dir).panos_dir
    bar = tqdm(todo, desc="draft", unit="route", disable=not job.progress or os.environ.get("TQDM_DISABLE") == "1")
    for item in bar:
        n = len(item.payload["sub_routes"])
        messages, info = build_messages(item.payload, panos_dir=panos, views=job.views)
        try:
            comp = client.complete(model=job.model, messages=messages, max_tokens=job.max_tokens)
        except EndpointError as e:
            bar.close()
            e.report = rep  # what was done before the endpoint gave out (stored; a re-run resumes)
            raise
        boxes, reason = _judge(comp, n=n, max_chars=job.max_chars)
        notes = dict(info)
        if boxes is not None:
            named = sorted({nm for t in boxes[0] + boxes[1] for nm in quality.street_names_in(t, patterns)})
            if named:
                notes["street_names"] = named  # against the guidelines: the verifying worker sees the draft
        row = Draft(item_id=item.id, region=job.region, route_id=item.key, source=source, model=job.model,
                    prompt_version=PROMPT_VERSION, status="drafted" if boxes is not None else "failed",
                    landmarks=boxes[0] if boxes else None, directions=boxes[1] if boxes else None, reason=reason,
                    response_id=comp.id, finish_reason=comp.finish_reason, prompt_tokens=comp.prompt_tokens,
                    completion_tokens=comp.completion_tokens, notes=notes)
        stored = _store(s, row)
        rep.prompt_tokens += comp.prompt_tokens
        rep.completion_tokens += comp.completion_tokens
        if not stored:
            rep.skipped += 1
        elif boxes is not None:
            rep.drafted += 1
        else:
            rep.failed += 1
            kind = _reason_kind(reason)
            rep.reasons[kind] = rep.reasons.get(kind, 0) + 1
            log.info("route %s: no draft (%s)", item.key, reason)
    bar.close()
    return rep


# -- the ledger --------------------------------------------------------------------------
def drafting_cost(s: Session, *, price_prompt_per_1k: float, price_completion_per_1k: float) -> list[dict]:
    """Tokens and cost (US$) of drafting, per source: every try counts, failed ones too (they were paid for)."""
    q = (sa.select(Draft.source, Draft.status, sa.func.count(), sa.func.sum(Draft.prompt_tokens),
                   sa.func.sum(Draft.completion_tokens)).group_by(Draft.source, Draft.status))
    by: dict[str, dict] = {}
    for source, status, n, pt, ct in s.execute(q):
        d = by.setdefault(source, {"source": source, "drafted": 0, "failed": 0, "prompt_tokens": 0,
                                   "completion_tokens": 0})
        d[status if status in ("drafted", "failed") else "failed"] += int(n)
        d["prompt_tokens"] += int(pt or 0)
        d["completion_tokens"] += int(ct or 0)
    rows = []
    for source in sorted(by):
        d = by[source]
        d["usd"] = (d["prompt_tokens"] / 1000 * float(price_prompt_per_1k)
                    + d["completion_tokens"] / 1000 * float(price_completion_per_1k))
        rows.append(d)
    return rows
