"""The crowd-platform interface: how a worker arrives, and where they go when done.

The app calls ``get_platform(name, settings).arrival(request.args)`` on every task
page and ``completion(...)`` only after the answer is stored locally. Everything a
platform puts in the URL is untrusted: each provider checks it and raises
``PlatformError`` (a message for people) when it does not hold up.

This module names no concrete platform: the factory that does (``get_platform``,
``enabled_platforms``) lives in :mod:`.registry`, which imports them all.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Mapping


@dataclass(frozen=True)
class Arrival:
    """A checked arrival on a task page."""

    platform: str  # "selfhosted" | "prolific" | "mturk" | "simulated"
    worker_id: str | None  # verified worker id; None in preview
    preview: bool  # MTurk preview: show the task, write nothing
    external_assignment_id: str | None  # MTurk assignmentId / Prolific SESSION_ID
    external_task_id: str | None  # MTurk hitId / Prolific STUDY_ID
    submit_to: str | None  # MTurk turkSubmitTo, already checked against the allowlist
    invite_id: str | None = None  # self-hosted: the invite the token was issued as (revocable)


class PlatformError(ValueError):
    """A bad or spoofed arrival, or a completion that cannot be made; the message is for people."""


class PlatformConfigError(ValueError):
    """A platform is unknown or its settings are missing or invalid (for the operator)."""


class CrowdPlatform(ABC):
    """One crowd platform: checks arrivals and builds the completion hand-off."""

    name: str
    #: Origins allowed to frame our pages (CSP ``frame-ancestors``).
    frame_ancestors: tuple[str, ...]
    #: Origins the completion hand-off posts or redirects to (CSP ``form-action``).
    form_targets: tuple[str, ...] = ()

    @property
    def verifies_arrivals(self) -> bool:
        """Can this platform tell a real arrival from one somebody typed?

        Self-hosted invites are signed, so yes. Prolific and MTurk put plain ids in
        the URL: only asking their API (``check_arrival``) tells. A platform that
        cannot is off unless the operator opts in (``ALLOW_UNVERIFIED_ARRIVALS``).
        """
        return True

    #: What an unverified arrival lets anyone do, for the start-up warning.
    unverified_risk: str = ""
    #: How to make arrivals verifiable, for the start-up warning.
    verify_hint: str = ""

    @classmethod
    def from_settings(cls, settings: Mapping) -> "CrowdPlatform":
        """Build the platform from the app's settings; raise ``PlatformConfigError`` when they are wrong."""
        raise NotImplementedError

    @abstractmethod
    def arrival(self, args: Mapping[str, str]) -> Arrival:
        """Check the URL parameters of an arrival; raise ``PlatformError`` when they fail."""

    @abstractmethod
    def completion(self, arrival: Arrival, *, local_assignment_id: str, answer: Mapping[str, str]) -> dict:
        """Return where the worker goes once the answer is stored locally.

        ``{"kind": "redirect", "url": ...}`` or
        ``{"kind": "post", "url": ..., "fields": {...}}`` (an auto-submitted form).
        """

    def check_arrival(self, arrival: Arrival) -> str:
        """Confirm an arrival with the platform itself, where it can; return how it went.

        ``"unchecked"`` here (the URL parameters are all there is). A platform with
        an API returns ``"verified"`` (or ``"hit-verified"``: MTurk, whose API knows an
        assignment only once it is submitted), or ``"unverified"`` when its API could
        not be asked and the operator allows that, and raises ``PlatformError`` when
        the platform says the arrival is not real or could not be asked.
        """
        return "unchecked"

    def csp_frame_ancestors(self) -> str:
        """Return the ``frame-ancestors`` directive value for this platform."""
        return " ".join(self.frame_ancestors)


def check_text_param(args: Mapping[str, str], key: str, pattern: re.Pattern, what: str) -> str:
    """Return ``args[key]`` when it is present and matches ``pattern``; else raise PlatformError."""
    value = args.get(key)
    if value is None or value == "":
        msg = f"This link is missing its {what} ({key}). Please open the task again from the platform."
        raise PlatformError(msg)
    if not isinstance(value, str) or not pattern.fullmatch(value):
        msg = f"This link has an invalid {what} ({key}). Please open the task again from the platform."
        raise PlatformError(msg)
    return value
