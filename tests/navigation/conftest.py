"""Fixtures of the model side's tests: the session's synthetic release, opened with the release reader."""

from __future__ import annotations

import pytest

from navigation.release import load_release


@pytest.fixture(scope="session")
def rel(synthetic_release):
    """The session's synthetic release (tests/conftest.py), opened."""
    return load_release(synthetic_release)
