"""The simulated crowd from the command line: ``python -m annotation_ui.simulated --region NAME [...]``.

- ``--out data/NAME/crowd/`` (the default) writes ``descriptions.jsonl`` straight
  from the simulated describer, in the docs/ARTIFACTS.md format (review ``pending``);
- ``--base-url http://127.0.0.1:5000`` acts as simulated workers over HTTP against
  the app running there, which must take the simulated crowd (``SIMULATED_CROWD=1``);
- ``--through-app`` starts the app in-process with the simulated crowd on, lets the
  workers describe and follow every route through it, then exports (``make demo``).

This module only reads the options (``--help`` loads no pandas and no app); the
runs are in :mod:`.runner`.
"""

from __future__ import annotations

import argparse
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the simulated crowd's options to ``p``."""
    p.add_argument("--region", required=True, help="region name (reads data/<region>/)")
    p.add_argument("--out", default=None, help="output folder (default data/<region>/crowd/)")
    p.add_argument("--data-dir", default=None, help="data folder (default: the pipeline's data/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers-per-route", type=int, default=3)
    p.add_argument("--n-workers", type=int, default=10, help="size of the simulated worker pool")
    p.add_argument("--base-url", default=None,
                   help="act as simulated workers over HTTP against the app running here (e.g. "
                        "http://127.0.0.1:5000, started with SIMULATED_CROWD=1) instead of writing "
                        "descriptions.jsonl; the app's SECRET_KEY signs their tokens")
    p.add_argument("--max-rank", type=int, default=None, help="with --base-url: ranking tasks per worker (default all)")
    p.add_argument("--max-describe", type=int, default=None, help="with --base-url: routes per worker (default all)")
    p.add_argument("--through-app", action="store_true",
                   help="start the app in-process on a free local port, import and publish the region, let the "
                        "simulated workers describe every route through it over HTTP, then follow the stored "
                        "descriptions (--followers), then export the app's descriptions.jsonl, follows.jsonl and "
                        "follows_summary.json to --out (what `make demo` runs)")
    p.add_argument("--followers", type=int, default=1,
                   help="with --through-app: simulated followers per followed description (0: no follow pass)")
    p.add_argument("--follows-per-route", type=int, default=1,
                   help="with --through-app: descriptions of each route that are followed (0: all)")
    p.add_argument("--follow-share", type=float, default=None,
                   help="with --through-app: the share (0-1] of routes whose descriptions are followed, a fixed "
                        "sample by route id (default: the region TOML's [crowd] follow_share, else 1: every route)")
    p.add_argument("--server-processes", type=int, default=None,
                   help="with --through-app: app server processes (default: one per core, at most 4, on "
                        "PostgreSQL; one on SQLite)")


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the simulated crowd; return the exit code.

    2: bad input; 1: the pass achieved nothing (no description stored, or no walk when followers were
    asked for), or, over HTTP (``--base-url``), a worker hit an error. Every error is printed, one line each.
    """
    p = argparse.ArgumentParser(prog="python -m annotation_ui.simulated", description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    from . import runner  # noqa: PLC0415  (the light CLI loads the runs, numpy and the app only once it runs)

    return runner.run(args)


if __name__ == "__main__":
    sys.exit(main())
