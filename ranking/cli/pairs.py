"""``python -m pipeline pairs``: sample "which is the better landmark?" image pairs (``ranking.pairs``)."""

from __future__ import annotations

from ranking.config import PairsConfig


def add_arguments(parser) -> None:
    """Add the ``pairs`` stage's options to ``parser``; flags left out take the region config's ``[pairs]``."""
    parser.add_argument("--panos", action="append", metavar="DIR",
                        help="a region's panos folder (repeat for several regions; default data/<region>/panos)")
    parser.add_argument("--region", action="append", metavar="NAME",
                        help="region name per --panos (default: the folder above panos/); "
                             "its config's [pairs] sets defaults")
    parser.add_argument("--out", metavar="FILE", help="task table to write (default data/<region>/pairs/tasks.jsonl)")
    parser.add_argument("--n", type=int, help=f"number of pairs (default {PairsConfig.n}, or the config's)")
    parser.add_argument("--seed", type=int, help="random seed (default 0, or the config's)")
    parser.add_argument("--unit", choices=["front", "panorama"], help="what a worker judges (default front view)")
    parser.add_argument("--min-distance-m", type=float, help="near-duplicate distance (default 30 m)")
    parser.add_argument("--min-route-gap", type=int, help="near-duplicate route positions (default 3)")
    parser.add_argument("--gold", metavar="FILE",
                        help="requester gold labels (JSONL: image_a, image_b, gold a|b|tie) "
                             "instead of OSM-contrast gold")
    parser.add_argument("--gold-n", type=int,
                        help=f"OSM-contrast gold pairs to propose (default {PairsConfig.gold_n}; 0: none)")


def run(args) -> int:
    """Sample the pairs and write the task table (:func:`ranking.pairs.run`)."""
    from ranking import pairs

    return pairs.run(args)
