"""Session fixtures every package's tests share: the synthetic region and its release, the artefacts folder.

Each package's own fixtures are in ``tests/<package>/conftest.py``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import pytest
from _paths import ARTIFACTS

# Progress bars would interleave with pytest's output.
os.environ.setdefault("TQDM_DISABLE", "1")


@pytest.fixture()
def artifacts_dir() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture(autouse=True)
def _reset_cli_logger_levels():
    """`python -m pipeline` run in-process quiets third-party loggers; undo it per test."""
    import logging

    from pipeline.__main__ import NOISY_LOGGERS

    yield
    for name in NOISY_LOGGERS:
        logging.getLogger(name).setLevel(logging.NOTSET)


# ----------------------------------------------------------------- the synthetic region and its release


class SyntheticRelease(NamedTuple):
    """A release exported from the session's synthetic region: its folder, the export's summary, the region."""

    out: Path
    summary: dict
    region: Path


@pytest.fixture(scope="session")
def synthetic_region(tmp_path_factory) -> Path:
    """A small curated synthetic region (:mod:`pipeline.synthetic`: 10 routes, images), built once per session.

    Every test that asks for it shares it: copy it (``shutil.copytree``) before changing it.
    """
    from pipeline.synthetic import synthesize_curated_region

    return synthesize_curated_region(tmp_path_factory.mktemp("synthetic") / "synth")


@pytest.fixture(scope="session")
def synthetic_export(synthetic_region) -> SyntheticRelease:
    """The release ``v1`` of :func:`synthetic_region` (``<region>/release/v1``), exported once per session."""
    from pipeline import export

    out = synthetic_region / "release" / "v1"
    summary = export.export_release(synthetic_region, out, region="synth", version="v1", progress=False)
    return SyntheticRelease(out, summary, synthetic_region)


@pytest.fixture(scope="session")
def synthetic_release(synthetic_export) -> Path:
    """The folder of :func:`synthetic_export`'s release; do not change it."""
    return synthetic_export.out
