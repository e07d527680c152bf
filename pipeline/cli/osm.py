"""``python -m pipeline osm``: fetch or locate the region's OpenStreetMap data (:mod:`pipeline.osm`)."""

from __future__ import annotations

import argparse

from pipeline.config import load_region


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--region", default="helsinki", help="region config name in data/regions (default: helsinki)")


def run(args: argparse.Namespace) -> int:
    from pipeline import osm

    osm.record_source(load_region(args.region))
    return 0
