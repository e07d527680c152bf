"""``python -m pipeline simulate-rank``: answer preference pairs with the simulated crowd (``ranking.simulate``)."""

from __future__ import annotations

from ranking.config import CrowdConfig


def add_arguments(parser) -> None:
    """Add the ``simulate-rank`` stage's options to ``parser``."""
    parser.add_argument("--tasks", required=True, metavar="FILE", help="pairs task table (pairs/tasks.jsonl)")
    parser.add_argument("--panos", action="append", required=True, metavar="DIR",
                        help="panos folder the task paths are relative to (repeat for several regions)")
    parser.add_argument("--region", action="append", metavar="NAME", help="region name per --panos")
    parser.add_argument("--out", required=True, metavar="FILE", help="judgements to write (crowd/judgements.jsonl)")
    parser.add_argument("--noise", type=float, default=CrowdConfig.noise,
                        help="probability of a flipped answer (default 0.1)")
    parser.add_argument("--tie-rate", type=float, default=CrowdConfig.tie_rate,
                        help="tie probability for near-equal pairs")
    parser.add_argument("--workers", type=int, default=CrowdConfig.workers,
                        help="number of simulated workers (default 5)")
    parser.add_argument("--per-pair", type=int, default=CrowdConfig.per_pair, help="judgements per pair (default 1)")
    parser.add_argument("--seed", type=int, default=CrowdConfig.seed, help="random seed (default 0)")
    parser.add_argument("--force", action="store_true", help="overwrite --out even if it holds human judgements")


def run(args) -> int:
    """Simulate the judgements and write them (:func:`ranking.simulate.run`)."""
    from ranking import simulate

    return simulate.run(args)
