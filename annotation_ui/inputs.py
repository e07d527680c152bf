"""Numbers from requests: a bounded ``<int:...>`` URL converter, a parser for form numbers, and a clamp.

Every id and number a request carries is range-checked before it reaches the
database or arithmetic: an id in a URL that no row can have is a 404 (the
converter declines to match), and a form number that is not a whole number in
its range is a 400 that says which field and what it may be.
"""

from __future__ import annotations

import builtins
import re

from flask import request
from werkzeug.exceptions import BadRequest
from werkzeug.routing import IntegerConverter, ValidationError

#: The largest id a URL may name: the ``id`` columns are INTEGER, 32-bit signed on PostgreSQL.
MAX_URL_INT = 2**31 - 1
_DIGITS = re.compile(r"[0-9]{1,18}")


class BoundedIntConverter(IntegerConverter):
    """``<int:...>`` that matches only ``0 .. MAX_URL_INT`` (or the rule's own ``max``), ASCII digits only.

    Registered as the app's ``int`` converter, so every ``<int:...>`` route gets it:
    ``/admin/submission/999999999999999999999`` is a plain 404, never an
    ``OverflowError`` from the database driver.
    """

    def __init__(self, map, fixed_digits: int = 0, min: int | None = None, max: int | None = None,
                 signed: bool = False) -> None:
        super().__init__(map, fixed_digits=fixed_digits, min=0 if min is None else min,
                         max=MAX_URL_INT if max is None else builtins.min(max, MAX_URL_INT), signed=signed)

    def to_python(self, value: str):
        if len(value.lstrip("-")) > 10:  # no 32-bit value has more digits (and int() of a long string is slow)
            raise ValidationError()
        return super().to_python(value)


class BadNumber(BadRequest):
    """A form number that is missing, not a whole number, or out of its range (a 400 with a message)."""

    def __init__(self, message: str):
        super().__init__(description=message)
        self.message = message

    def __str__(self) -> str:
        return self.message


def parse_int(raw, *, label: str, lo: int, hi: int, default: int | None = None) -> int:
    """Return ``raw`` as a whole number in ``lo .. hi``; ``default`` when blank (if given); else ``BadNumber``.

    Only plain ASCII digits count (no ``1e3``, ``0x10``, ``5_0`` or other scripts' digits).
    """
    text = "" if raw is None else str(raw).strip()
    if not text and default is not None:
        return default
    neg = text.startswith("-")
    digits = text[1:] if neg else text
    if _DIGITS.fullmatch(digits):
        value = -int(digits) if neg else int(digits)
        if lo <= value <= hi:
            return value
    shown = text if len(text) <= 24 else text[:24] + "..."
    raise BadNumber(f"{label} must be a whole number from {lo:,} to {hi:,} (got {shown!r}).")


def form_int(name: str, *, label: str, lo: int, hi: int, default: int | None = None) -> int:
    """``parse_int`` of the posted form field ``name`` (a 400 naming ``label`` when it is not right)."""
    return parse_int(request.form.get(name), label=label, lo=lo, hi=hi, default=default)


def clamp_int(value, default: int | None = None, *, lo: int = 0, hi: int = 10**9) -> int | None:
    """Return ``value`` as a whole number clamped to ``lo .. hi``; ``default`` when it is not one.

    For the counts a task page sends along (keystrokes, paste events, client time,
    how far along the route): a wrong one is not the worker's fault, so it is
    never refused, only bounded.
    """
    try:
        v = int(str(value))
    except (TypeError, ValueError):
        return default
    return max(lo, min(hi, v))
