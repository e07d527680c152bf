"""``python -m annotation_ui <command>``: see ``annotation_ui.cli``."""

from __future__ import annotations

import os
import sys
from types import SimpleNamespace

import click
from flask.cli import AppGroup, ScriptInfo

from . import cli, create_app, settings
from .importer import REGION_RE
from .platforms.base import PlatformConfigError

PROG = "python -m annotation_ui"


class _BadSettings(click.ClickException):
    exit_code = 2


def _make_app():
    """The app, made only once a command runs (never for ``--help`` or arguments click refuses).

    Its database is opened (and migrated) only when the command first uses it, so a
    command that fails its own checks first leaves none behind.
    """
    try:
        return create_app(lazy_db=True)
    except (settings.SettingsError, PlatformConfigError) as e:
        raise _BadSettings(str(e)) from None


def _region_arg(argv: list[str]) -> str | None:
    for i, a in enumerate(argv):
        if a == "--":
            break
        if a == "--region" and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith("--region="):
            return a.split("=", 1)[1]
    return None


def _one_line(e: click.ClickException) -> str:
    msg = " ".join(e.format_message().split())
    ctx = getattr(e, "ctx", None)
    if isinstance(e, click.UsageError) and ctx is not None:
        msg += f" (see '{ctx.command_path} --help')"
    return msg


def main(argv: list[str] | None = None) -> int:
    """Run one command; a usage or settings problem is one line on stderr and exit status 2."""
    argv = list(sys.argv[1:] if argv is None else argv) or ["--help"]
    # `import --region X` / `export --region X` with no REGION set: use X's default database.
    # (A --region that is not a region name is refused by the command's option, before any app exists.)
    region = _region_arg(argv)
    if region is not None and REGION_RE.fullmatch(region) and not os.environ.get("REGION"):
        os.environ["REGION"] = region
    group = AppGroup(help=(cli.__doc__ or "").split("\n\n", 1)[0])
    cli.register(SimpleNamespace(cli=group))  # the commands of app.cli, on a group that makes the app lazily
    try:
        rv = group.main(args=argv, prog_name=PROG, obj=ScriptInfo(create_app=_make_app), standalone_mode=False)
    except click.ClickException as e:
        click.echo(f"error: {_one_line(e)}", err=True)
        return e.exit_code
    except click.exceptions.Abort:
        click.echo("Aborted.", err=True)
        return 1
    return rv if isinstance(rv, int) else 0


if __name__ == "__main__":
    sys.exit(main())
