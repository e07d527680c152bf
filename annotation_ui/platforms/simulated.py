"""The simulated crowd as a crowd platform: the labelled stand-in workers of the demo and the tests.

Like Mephisto's mock provider, the stand-in crowd (``annotation_ui.simulated``)
arrives through the same interface as the real ones, so the app needs no special
case for it: an arrival's platform is ``"simulated"``, and so the worker's
``source`` is ``"simulated"`` on every row it writes. No worker id means
anything here; the platform alone says who is simulated.

A real worker cannot pass as simulated:

- the platform is off unless the app's settings say ``SIMULATED_CROWD = True``
  (off by default; the demo's pass-through run and the tests that use it turn it
  on), and only then does ``/start/simulated`` take arrivals at all;
- an arrival carries a token this platform mints itself: an itsdangerous
  signature with the app's ``SECRET_KEY`` over the worker id and an invite id,
  under a salt of its own (so no self-hosted invite link is valid here, and no
  simulated token on the self-hosted entry), which expires after
  ``TOKEN_MAX_AGE_S`` unless it carries its own age.
"""

from __future__ import annotations

from typing import Mapping
from urllib.parse import urlencode

from .base import PlatformConfigError
from .selfhosted import INVITE_SALT, TOKEN_PARAM, SelfHostedPlatform, make_invite_token

NAME = "simulated"
#: Keeps simulated tokens and self-hosted invites from being valid for each other.
SALT = "talk2nav.simulated-crowd.v1"
#: Where a simulated worker arrives (the app's ``/start/<platform>`` entry).
ARRIVAL_PATH = f"/start/{NAME}"
#: A crowd pass takes minutes; a token older than a day is stale.
TOKEN_MAX_AGE_S = 24 * 3600


def simulated_crowd_enabled(settings: Mapping) -> bool:
    """Return True when the app's settings switch the simulated crowd on (``SIMULATED_CROWD`` is ``True``)."""
    return settings.get("SIMULATED_CROWD") is True


def make_simulated_token(worker_id: str, secret: str, *, max_age_s: int = TOKEN_MAX_AGE_S) -> str:
    """Return a signed token that lets ``worker_id`` arrive on the simulated platform of the app keyed by ``secret``."""
    return make_invite_token(worker_id, secret, max_age_s=max_age_s, salt=SALT)


def simulated_arrival_path(worker_id: str, secret: str, *, max_age_s: int = TOKEN_MAX_AGE_S) -> str:
    """Return the app path a simulated worker opens to arrive: ``/start/simulated?token=<signed token>``."""
    token = make_simulated_token(worker_id, secret, max_age_s=max_age_s)
    return f"{ARRIVAL_PATH}?{urlencode({TOKEN_PARAM: token})}"


class SimulatedPlatform(SelfHostedPlatform):
    """The labelled simulated crowd: signed, expiring tokens of its own; arrivals say platform ``simulated``.

    The arrival check and the hand-off are the self-hosted ones (a signed token;
    the thanks page), under the simulated crowd's own salt and name.
    """

    name = NAME
    frame_ancestors = ("'self'",)

    def __init__(self, secret: str, *, max_age_s: int = TOKEN_MAX_AGE_S, thanks_url: str = "/thanks"):
        super().__init__(secret, max_age_s=max_age_s, thanks_url=thanks_url, salt=SALT)

    def __repr__(self) -> str:  # never show the secret
        return f"SimulatedPlatform(max_age_s={self.max_age_s!r}, thanks_url={self.thanks_url!r})"

    @classmethod
    def from_settings(cls, settings: Mapping) -> "SimulatedPlatform":
        """Build the platform from the app's settings; refuse unless ``SIMULATED_CROWD`` is ``True``."""
        if not simulated_crowd_enabled(settings):
            msg = ("The simulated crowd platform is off: it takes only the labelled stand-in workers of the offline "
                   "demo and the tests. Set SIMULATED_CROWD = True to take its arrivals (never for a real crowd).")
            raise PlatformConfigError(msg)
        if (settings.get("INVITE_SALT") or INVITE_SALT) == SALT:
            msg = (f"INVITE_SALT is {SALT!r}, the simulated crowd's own salt: self-hosted invites would pass as "
                   "simulated workers. Choose another INVITE_SALT.")
            raise PlatformConfigError(msg)
        return cls(settings.get("SECRET_KEY") or "", thanks_url=settings.get("SELFHOSTED_THANKS_URL") or "/thanks")

    def make_token(self, worker_id: str, *, max_age_s: int | None = None) -> str:
        """Return a simulated worker's token (its own maximum age, else ``TOKEN_MAX_AGE_S``)."""
        return make_simulated_token(worker_id, self._secret, max_age_s=max_age_s or TOKEN_MAX_AGE_S)
