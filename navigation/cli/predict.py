"""Predict trajectories with a trained agent: the R2R predictions that ``python -m navigation evaluate`` scores.

The options of ``python -m navigation predict``; :mod:`navigation.agents.train`
(torch) loads only when the command runs.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from navigation.options import SPLIT_CHOICES

log = logging.getLogger("navigation.predict")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="the --out folder of `python -m navigation "
                                                                        "train`")
    parser.add_argument("--release", type=Path, required=True, help="release folder (data/<region>/release/<version>)")
    parser.add_argument("--split", default="test", choices=SPLIT_CHOICES, help="split to predict (default test)")
    parser.add_argument("--out", type=Path, required=True, help="predictions JSON (R2R: instr_id, trajectory)")
    parser.add_argument("--device", default="auto", help="auto (a GPU when torch sees one), cpu or cuda")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from navigation.errors import InputFileError

    if not (args.release / "manifest.json").is_file():
        msg = f"--release {str(args.release)!r} is not a release folder (no manifest.json); run `make export` first."
        raise InputFileError(msg)
    if args.out.is_dir():
        msg = f"--out {str(args.out)!r} is a folder; pass a file name such as preds.json."
        raise InputFileError(msg)
    from navigation.agents import train

    res = train.predict(args.checkpoint, args.release, args.split, args.out, device=args.device,
                        progress=not args.quiet)
    log.info("Predicted %s episodes of the %s split with %s in %.1f s; wrote %s (score it with "
             "`python -m navigation evaluate --release %s --split %s --predictions %s`)", f"{res['episodes']:,}",
             args.split, res["agent"], res["seconds"], args.out, args.release, args.split, args.out)
    return 0
