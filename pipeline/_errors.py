"""Exception classes for the pipeline.

Each subclasses the nearest built-in so callers can catch broadly. The CLI turns
any ``PipelineError`` into one line on stderr and exit status 2.
"""

# The base class and the two errors the navigation side raises live in navigation.errors
# (navigation imports nothing from pipeline); these are the same class objects, so every
# ``except PipelineError`` / ``except InputFileError`` matches what navigation raises.
from navigation.errors import ConfigError, InputFileError  # noqa: F401
from navigation.errors import NavigationError as PipelineError


class EmptyRegionError(PipelineError, ValueError):
    """The data holds nothing usable (no roads, no buildings, no imagery)."""


class GraphTooSmallError(PipelineError, ValueError):
    """The graph cannot hold what was asked of it (route length, route count)."""


class OverpassError(PipelineError, RuntimeError):
    """The Overpass server refused or failed the query in a way retries cannot fix."""


class ProviderError(PipelineError, RuntimeError):
    """A panorama provider failed in a way retries cannot fix (bad key, no access)."""
