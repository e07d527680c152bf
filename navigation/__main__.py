"""Command-line entry point: ``python -m navigation evaluate|train|predict [options]``.

The same command as ``python -m pipeline evaluate``, without the pipeline's install.
"""

from __future__ import annotations

import argparse
import logging
import sys

from .cli import evaluate, predict, train
from .errors import NavigationError

#: Libraries that log their own timings at INFO; the CLI keeps them to warnings.
NOISY_LOGGERS = ("numba", "matplotlib", "PIL", "fontTools")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m navigation",
                                     description="Score navigation predictions (or a baseline) on a Talk2Nav release; "
                                                 "train an agent on one and predict with it.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="<command>", title="commands")
    p = sub.add_parser("evaluate", aliases=["eval"], help=evaluate.__doc__.splitlines()[0],
                       description=evaluate.__doc__.splitlines()[0])
    evaluate.add_arguments(p)
    p.set_defaults(_run=evaluate.run)
    for mod, name in ((train, "train"), (predict, "predict")):
        p = sub.add_parser(name, help=mod.__doc__.splitlines()[0], description=mod.__doc__.splitlines()[0])
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not args.command:
        parser.print_help()
        return 0
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname).1s %(name)s: %(message)s" if args.verbose else "%(message)s")
    for noisy in NOISY_LOGGERS:
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        return int(args._run(args) or 0)
    except NavigationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
