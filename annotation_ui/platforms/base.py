"""The crowd-platform interface: how a worker arrives, and where they go when done.

The app calls ``get_platform(name, settings).arrival(request.args)`` on every task
page and ``completion(...)`` only after the answer is stored locally. Everything a
platform puts in the URL is untrusted: each provider checks it and raises
``PlatformError`` (a message for people) when it does not hold up.
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Mapping

PLATFORM_NAMES = ("selfhosted", "prolific", "mturk")


@dataclass(frozen=True)
class Arrival:
    """A checked arrival on a task page."""

    platform: str  # "selfhosted" | "prolific" | "mturk"
    worker_id: str | None  # verified worker id; None in preview
    preview: bool  # MTurk preview: show the task, write nothing
    external_assignment_id: str | None  # MTurk assignmentId / Prolific SESSION_ID
    external_task_id: str | None  # MTurk hitId / Prolific STUDY_ID
    submit_to: str | None  # MTurk turkSubmitTo, already checked against the allowlist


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
        an API returns ``"verified"``, or ``"unverified"`` when its API could not be
        asked, and raises ``PlatformError`` when the platform says the arrival is not real.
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


def get_platform(name: str, settings: Mapping) -> CrowdPlatform:
    """Return the platform called ``name`` configured from ``settings`` (e.g. ``app.config``).

    Settings read (all optional unless said):
    - selfhosted: ``SECRET_KEY`` (required), ``INVITE_SALT``, ``INVITE_MAX_AGE_S``,
      ``SELFHOSTED_THANKS_URL`` (default ``/thanks``).
    - prolific: ``PROLIFIC_COMPLETION_CODE`` (required), ``PROLIFIC_STUDY_IDS``
      (allowed study ids; empty = any), ``PROLIFIC_VERIFY_ARRIVAL`` (``auto``: ask
      the API on arrival when ``PROLIFIC_TOKEN`` is set; ``check``; ``require``;
      ``off``), ``PROLIFIC_API_BASE`` (default the public API).
    - mturk: ``MTURK_SUBMIT_HOSTS`` (subset of the two MTurk hosts; default both).
    """
    key = (name or "").strip().lower()
    if key == "selfhosted":
        from .selfhosted import SelfHostedPlatform

        return SelfHostedPlatform.from_settings(settings)
    if key == "prolific":
        from .prolific import ProlificPlatform

        return ProlificPlatform.from_settings(settings)
    if key == "mturk":
        from .mturk import MTurkPlatform

        return MTurkPlatform.from_settings(settings)
    msg = f"Unknown crowd platform {name!r}; choose one of {', '.join(PLATFORM_NAMES)}."
    raise PlatformConfigError(msg)
