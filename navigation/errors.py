"""Exception classes for the navigation side (reading a release, moving, scoring).

Each subclasses the nearest built-in so callers can catch broadly. ``pipeline._errors``
re-exports these very classes (``PipelineError`` is :class:`NavigationError`), so an
``except InputFileError`` in the pipeline catches what the release reader raises,
and the CLIs turn any of them into one line on stderr and exit status 2.
"""


class NavigationError(Exception):
    """Base class for errors a user can fix (bad input, bad settings)."""


class ConfigError(NavigationError, ValueError):
    """A setting (config field or command-line option) is missing or invalid."""


class InputFileError(NavigationError, ValueError):
    """An input file is missing, empty, corrupt or in an unknown format."""
