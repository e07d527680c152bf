"""The crowd-platform factory: the one module that names every concrete platform.

``base`` defines the interface and imports no platform; each platform module
imports ``base``; this module imports them all and builds them by name from the
app's settings. The app builds its platforms once, at start-up
(``enabled_platforms``), from ``settings.platforms_in_use``.
"""

from __future__ import annotations

from typing import Mapping

from .base import CrowdPlatform, PlatformConfigError
from .mturk import MTurkPlatform
from .prolific import ProlificPlatform
from .selfhosted import SelfHostedPlatform
from .simulated import SimulatedPlatform

#: The crowds an operator names in ``CROWD_PLATFORMS`` (and ``ALLOW_UNVERIFIED_ARRIVALS``).
PLATFORM_NAMES = ("selfhosted", "prolific", "mturk")
#: Every platform by name: the crowds above, and the labelled simulated crowd, which
#: ``SIMULATED_CROWD`` alone switches on (see :mod:`.simulated`).
PLATFORMS: dict[str, type[CrowdPlatform]] = {
    "selfhosted": SelfHostedPlatform,
    "prolific": ProlificPlatform,
    "mturk": MTurkPlatform,
    SimulatedPlatform.name: SimulatedPlatform,
}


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
    - simulated: ``SIMULATED_CROWD`` (required, ``True``), ``SECRET_KEY`` (required),
      ``SELFHOSTED_THANKS_URL``.
    """
    cls = PLATFORMS.get((name or "").strip().lower())
    if cls is None:
        msg = f"Unknown crowd platform {name!r}; choose one of {', '.join(PLATFORM_NAMES)}."
        raise PlatformConfigError(msg)
    return cls.from_settings(settings)


def enabled_platforms(names, settings: Mapping, log) -> dict[str, CrowdPlatform]:
    """Build the platforms named in ``names``; leave out (with a warning) those whose arrivals cannot be verified.

    ``ALLOW_UNVERIFIED_ARRIVALS`` (comma-separated platform names) keeps such a
    platform on; the start-up log then names the risk. The simulated crowd, when
    ``names`` holds it, is named in the log too: its workers are no people.
    """
    allow = settings.get("ALLOW_UNVERIFIED_ARRIVALS") or ()
    if isinstance(allow, str):
        allow = [a.strip().lower() for a in allow.split(",") if a.strip()]
    bad = [a for a in allow if a not in PLATFORM_NAMES]
    if bad:
        msg = f"ALLOW_UNVERIFIED_ARRIVALS names unknown platforms {bad!r}; choose from {list(PLATFORM_NAMES)!r}."
        raise PlatformConfigError(msg)
    out: dict[str, CrowdPlatform] = {}
    for name in names:
        p = get_platform(name, settings)
        if name == SimulatedPlatform.name:
            log.warning("The simulated crowd is ON (SIMULATED_CROWD): arrivals at /start/simulated with a token this "
                        "app's SECRET_KEY signed are stored as source = simulated, the labelled stand-in workers. "
                        "Leave it off for a real crowd.")
        if p.verifies_arrivals:
            out[name] = p
        elif name in allow:
            log.warning("%s arrivals are NOT verified (ALLOW_UNVERIFIED_ARRIVALS=%s): %s Leases stay bound to the "
                        "arrival's own session, and `python -m annotation_ui reconcile --platform %s` flags answers "
                        "the platform does not know. %s", name, ",".join(allow), p.unverified_risk, name, p.verify_hint)
            out[name] = p
        else:
            log.warning("%s is OFF although CROWD_PLATFORMS names it: its arrivals cannot be verified, and %s %s "
                        "Or set ALLOW_UNVERIFIED_ARRIVALS=%s to take that risk.", name, p.unverified_risk[0].lower()
                        + p.unverified_risk[1:], p.verify_hint, name)
    return out
