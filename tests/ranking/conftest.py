"""Fixtures of the ranker's tests: the tiny CNN they train and score with (32 px, a few channels)."""

from __future__ import annotations

import pytest

from ranking.model import RankerConfig

#: Small enough to train a few epochs in seconds on two CPU cores.
TINY = RankerConfig(input_size=32, channels=(8, 16, 16, 16, 8))


@pytest.fixture
def tiny_config() -> RankerConfig:
    """The tiny ranker configuration (a frozen dataclass, so sharing it is safe)."""
    return TINY
