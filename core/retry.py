"""HTTP retry helpers shared by every client (Overpass, Street View, Mapillary, Prolific)."""

from __future__ import annotations

import datetime as dt
import email.utils


def retry_after_s(value: str | None, *, now: dt.datetime | None = None) -> float | None:
    """Parse a ``Retry-After`` header: delay-seconds or an HTTP-date (RFC 9110 section 10.2.3).

    Returns the delay in seconds (never negative), or None when the header is
    absent or unreadable. An HTTP-date counts from ``now`` (default: the clock).
    """
    if not value:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.timezone.utc)
    return max(0.0, (when - (now or dt.datetime.now(dt.timezone.utc))).total_seconds())
