"""``python -m pipeline curate``: clean and spell-check descriptions, flag guideline breaches.

The implementation is :mod:`pipeline.curate`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.config import dataclass_from_section, load_region


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--region", required=True, help="region config name (data/regions/<name>.toml) or path")
    parser.add_argument("--descriptions", type=Path, default=None,
                        help="descriptions JSONL (default data/<region>/crowd/descriptions.jsonl)")
    parser.add_argument("--graph", type=Path, default=None,
                        help="graph folder for the protected names (default data/<region>/graph)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default data/<region>/curated)")
    parser.add_argument("--corrector", choices=["auto", "languagetool", "offline"], default=None,
                        help="spelling corrector (default: [curate] corrector, else auto: LanguageTool when "
                             "LANGUAGETOOL_URL or a local server is available, else offline symspellpy)")


def run(args: argparse.Namespace) -> int:
    from pipeline import curate
    from pipeline.artifacts import RegionPaths

    region = load_region(args.region)
    cfg = dataclass_from_section(curate.CurateConfig, region.section("curate"), where=f"{region._where()} [curate]")
    paths = RegionPaths(region.out_dir)
    curate.curate_stage(cfg, descriptions=args.descriptions or paths.descriptions,
                        graph_dir=args.graph or paths.graph_dir, out_dir=args.out or paths.curated_dir,
                        corrector_mode=args.corrector)
    return 0
