"""The difficulty levels of a release: a 4-landmark route cut into its k-landmark sub-routes (paper section 5).

From each 4-landmark route, :func:`difficulty_subroutes` cuts four 1-landmark,
three 2-landmark and two 3-landmark sub-routes, each with its own segments,
instruction and ground truth (it stops at its own end). The mixed "All" set is
the union of levels 1-4. The export writes them; a model reads them through
:mod:`navigation.release`.
"""

from __future__ import annotations

import bisect

from .env import STOP

__all__ = ["LEVELS", "difficulty_subroutes", "slice_instruction", "subroute_windows"]

#: Landmarks per route of each level; level 4 is the whole route.
LEVELS = (1, 2, 3, 4)


def subroute_windows(n_segments: int = 4) -> list[tuple[int, int]]:
    """Return every (level, first segment) window: 4 x 1, 3 x 2, 2 x 3, 1 x 4 for 4 segments."""
    return [(k, j) for k in range(1, n_segments + 1) for j in range(1, n_segments - k + 2)]


def slice_instruction(ins: dict, first: int, k: int) -> dict:
    """Cut segments ``first .. first+k-1`` out of an assembled instruction.

    Gives exactly what ``pipeline.curate.assemble_instruction`` would build from
    those segments alone (the parent joins non-empty segments with one space),
    by slicing the text and shifting offsets instead of re-tokenising.
    """
    spans = [s for s in ins["spans"] if first <= s["index"] < first + k]
    full = [s for s in spans if s["end"] > s["start"]]
    a = full[0]["start"] if full else spans[0]["start"]
    b = full[-1]["end"] if full else a
    out_spans = [{**s, "index": s["index"] - first + 1, "start": min(max(s["start"] - a, 0), b - a),
                  "end": min(max(s["end"] - a, 0), b - a)} for s in spans]
    # Tokens are in text order and never straddle a segment boundary: cut by binary search.
    starts = [x for x, _ in ins["token_spans"]]
    lo, hi = bisect.bisect_left(starts, a), bisect.bisect_left(starts, b)
    return {"text": ins["text"][a:b], "spans": out_spans, "tokens": ins["tokens"][lo:hi],
            "token_spans": [[x - a, y - a] for x, y in ins["token_spans"][lo:hi]],
            "token_classes": ins["token_classes"][lo:hi]}


def difficulty_subroutes(record: dict, *, levels=(1, 2, 3)) -> list[dict]:
    """Cut a release route record into its k-landmark sub-routes (paper section 5).

    Each sub-route covers segments ``j .. j+k-1``: it starts at landmark ``j-1``
    (the source for ``j = 1``) and ends at landmark ``j+k-1``. It keeps its own
    nodes, panoramas, coordinates, headings, landmarks, segments T(X), the
    instruction assembled from just those segments, memory images and action
    targets (stop at its own end). Ids are ``<instruction_id>/L<k>-<j>``.
    """
    segs = record["segments"]
    bounds = record["sub_routes"]  # [[start_pos, end_pos]] per segment, inclusive
    out = []
    for k, j in subroute_windows(len(segs)):
        if k not in levels:
            continue
        a = bounds[j - 1][0]
        b = bounds[j + k - 2][1]
        sl = slice(a, b + 1)
        segments = [dict(s) for s in segs[j - 1 : j + k - 1]]
        ins = slice_instruction(record["instruction"], j, k)
        actions = list(record["actions"][a:b]) + [STOP]
        out.append(
            {
                "id": f"{record['id']}/L{k}-{j}",
                "parent_id": record["id"],
                "route_id": record["route_id"],
                "split": record["split"],
                "level": k,
                "first_segment": j,
                "nodes": record["nodes"][sl],
                "pano_ids": record["pano_ids"][sl],
                "coordinates": record["coordinates"][sl],
                "headings_deg": record["headings_deg"][sl],
                "start_heading": record["headings_deg"][a],
                "end_heading": record["headings_deg"][b],
                "landmarks": [dict(lm, position=lm["position"] - a) for lm in record["landmarks"][j - 1 : j + k - 1]],
                "sub_routes": [[s - a, e - a] for s, e in bounds[j - 1 : j + k - 1]],
                "segments": segments,
                "instruction": ins,
                "memory": record["memory"][j - 1 : j + k - 1],
                "actions": actions,
                "provenance": record["provenance"],
            }
        )
    return out
