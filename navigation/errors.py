"""The exception classes the navigation side raises (the shared ones of :mod:`core.errors`).

``NavigationError`` is :class:`core.errors.Talk2NavError`, the base of every
error a user can fix, so ``except NavigationError`` catches a bad release, a bad
trajectory file and a bad setting alike.
"""

from core.errors import ConfigError, InputFileError
from core.errors import Talk2NavError as NavigationError

__all__ = ["ConfigError", "InputFileError", "NavigationError"]
