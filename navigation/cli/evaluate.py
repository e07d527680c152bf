"""Score navigation predictions (or a baseline) on a Talk2Nav release: SPL, NE, steps, SR, TC, SPD, SED, nDTW, SDTW.

The options of ``python -m navigation evaluate`` and ``python -m pipeline
evaluate``; :mod:`navigation.evaluate` (numba kernels) loads only when the
command runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from navigation.options import DEFAULT_EXTRA, DEFAULT_THRESHOLD_M, LEVEL_KEYS, MODES, NO_ROAD, SPLIT_CHOICES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--release", type=Path, required=True, help="release folder (data/<region>/release/<version>)")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--predictions", type=Path, help='R2R-style JSON list (or JSONL) of {"instr_id", "trajectory"}')
    src.add_argument("--baseline", choices=["random", "oracle"], help="score a baseline instead of a file")
    parser.add_argument("--split", default="test", choices=SPLIT_CHOICES, help="split to score (default test)")
    parser.add_argument("--level", default=None, choices=LEVEL_KEYS,
                        help="difficulty level (landmarks); default: each of 1-4 and All")
    parser.add_argument("--extra", type=float, default=DEFAULT_EXTRA,
                        help="extra trajectory length allowed over the ground truth (default 0.3 = 30%%)")
    parser.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD_M,
                        help="destination threshold for success, metres (default 100)")
    parser.add_argument("--mode", default="relative", choices=MODES,
                        help="action directions for 'actions' and the random walk (default relative)")
    parser.add_argument("--no-road", default="nearest", choices=NO_ROAD,
                        help="when no road lies in an action's sector: take the nearest road, or stay")
    parser.add_argument("--seed", type=int, default=0, help="random baseline seed (default 0)")
    parser.add_argument("--repeats", type=int, default=1, help="random baseline: walks per episode, averaged")
    parser.add_argument("--only-submitted", action="store_true",
                        help="score only the episodes the predictions give (default: a missing one is a failure)")
    parser.add_argument("--out", type=Path, default=None,
                        help="write the metrics as JSON here (with per-episode results)")
    parser.add_argument("--plots", type=Path, default=None,
                        help="folder for the figure (default: beside --out as <out>.png)")


def run(args: argparse.Namespace) -> int:
    from navigation import evaluate

    return evaluate.run(args)
