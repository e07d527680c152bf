"""Crowd platforms behind one interface: self-hosted invites (default), Prolific, MTurk, and the simulated crowd.

    from annotation_ui.platforms import get_platform
    platform = get_platform(app.config["PLATFORM"], app.config)
    arrival = platform.arrival(request.args)          # raises PlatformError
    ...store the answer...
    handoff = platform.completion(arrival, local_assignment_id=..., answer={...})

``base`` is the interface; ``selfhosted``, ``prolific``, ``mturk`` and ``simulated``
(the labelled stand-in crowd, on only with ``SIMULATED_CROWD``) are the platforms;
``registry`` names them all and builds them by name.
"""

from .base import Arrival, CrowdPlatform, PlatformConfigError, PlatformError
from .registry import PLATFORM_NAMES, PLATFORMS, enabled_platforms, get_platform
from .selfhosted import invite_url, make_invite_token, read_invite_token
from .simulated import make_simulated_token, simulated_arrival_path

__all__ = [
    "PLATFORMS",
    "PLATFORM_NAMES",
    "Arrival",
    "CrowdPlatform",
    "PlatformConfigError",
    "PlatformError",
    "enabled_platforms",
    "get_platform",
    "invite_url",
    "make_invite_token",
    "make_simulated_token",
    "read_invite_token",
    "simulated_arrival_path",
]
