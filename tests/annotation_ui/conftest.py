"""Fixtures of the annotation app tests: an app on a tiny region (``app_helpers``), its clients.

The region, the app's configuration and the helpers that drive it (arrive,
claim, describe, ...) are in :mod:`app_helpers`; these fixtures are what most
tests start from.
"""

from __future__ import annotations

import pytest
from app_helpers import make_app


@pytest.fixture
def app(tmp_path):
    """The app on the "testville" region, its pools published, a SQLite database under tmp_path."""
    app = make_app(tmp_path)
    yield app
    app.extensions["t2n_db"]["engine"].dispose()


@pytest.fixture
def client(app):
    return app.test_client()


@pytest.fixture
def runner(app):
    return app.test_cli_runner()


@pytest.fixture
def crowd_app(tmp_path):
    """The app open to all three platforms, Prolific and MTurk arrivals taken unverified (no credentials here)."""
    app = make_app(tmp_path, CROWD_PLATFORMS="selfhosted,prolific,mturk", PROLIFIC_COMPLETION_CODE="C0DE1234",
                   ALLOW_UNVERIFIED_ARRIVALS="prolific,mturk")
    yield app
    app.extensions["t2n_db"]["engine"].dispose()
