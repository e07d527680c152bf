"""Exception classes shared by every package.

Each subclasses the nearest built-in so callers can catch broadly. Every CLI
turns any :class:`Talk2NavError` into one line on stderr and exit status 2.
"""


class Talk2NavError(Exception):
    """Base class for errors a user can fix (bad input, bad settings, missing data)."""


class ConfigError(Talk2NavError, ValueError):
    """A setting (config field or command-line option) is missing or invalid."""


class InputFileError(Talk2NavError, ValueError):
    """An input file is missing, empty, corrupt or in an unknown format."""


class EmptyRegionError(Talk2NavError, ValueError):
    """The data holds nothing usable (no roads, no buildings, no imagery)."""


class GraphTooSmallError(Talk2NavError, ValueError):
    """The graph cannot hold what was asked of it (route length, route count)."""


class OverpassError(Talk2NavError, RuntimeError):
    """The Overpass server refused or failed the query in a way retries cannot fix."""


class ProviderError(Talk2NavError, RuntimeError):
    """A panorama provider failed in a way retries cannot fix (bad key, no access)."""
