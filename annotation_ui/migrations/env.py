"""Alembic environment: migrate the engine handed over by ``annotation_ui.db.upgrade``."""

from __future__ import annotations

import os

from alembic import context

from annotation_ui.db import make_engine
from annotation_ui.models import Base
from annotation_ui.settings import DEFAULTS, default_database_url

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    url = os.environ.get("DATABASE_URL") or config.get_main_option("sqlalchemy.url")
    if url:
        return url
    return default_database_url(os.environ.get("DATA_DIR") or DEFAULTS["DATA_DIR"],
                                os.environ.get("REGION") or DEFAULTS["REGION"])


def run_migrations_offline() -> None:
    context.configure(url=_url(), target_metadata=target_metadata,
                      literal_binds=True, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = config.attributes.get("engine")
    if engine is None:
        engine = make_engine(_url())
    with engine.connect() as connection:
        context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
