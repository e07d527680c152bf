"""``python -m pipeline panos``: a 360 panorama at every environment node, and 4 views per route heading.

The implementation is :mod:`pipeline.panoramas.stage`; settings come from the
defaults, then the region's ``[panos]`` section, then ``$PROVIDER``, then the
command line. ``--scheduler`` (or ``$DASK_SCHEDULER_ADDRESS``, or the region's
``[compute] scheduler``) runs the nodes on a Dask cluster (docs/CLUSTER.md).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from core.errors import ConfigError
from pipeline.compute import add_scheduler_argument
from pipeline.config import dataclass_from_section, load_region
from pipeline.panoramas.base import PROVIDERS, PanosConfig, validate_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--region",
                        help="region name or path to its TOML: defaults for [panos] and for the paths below")
    parser.add_argument("--graph", type=Path, help="graph folder with nodes.parquet (default data/<region>/graph)")
    parser.add_argument("--routes", type=Path, help="routes.jsonl (default data/<region>/routes.jsonl)")
    parser.add_argument("--out", type=Path, help="output folder (default data/<region>/panos)")
    parser.add_argument(
        "--provider",
        choices=PROVIDERS,
        help="where panoramas come from (default: $PROVIDER, else the region's [panos] provider, else render)",
    )
    parser.add_argument("--workers", type=int,
                        help="parallel workers (default: CPU count for render, 16 for network providers)")
    parser.add_argument("--limit-routes", type=int, metavar="N", help="only the first N routes (a quick look)")
    parser.add_argument("--width", type=int, help="panorama width in pixels (2:1; default 1024)")
    parser.add_argument("--height", type=int, help="panorama height in pixels (default width / 2)")
    parser.add_argument("--view-fov", type=float,
                        help="horizontal field of view of the four views in degrees (default 90)")
    parser.add_argument("--view-size", type=int, help="side of the square views in pixels (default 256)")
    parser.add_argument("--radius-m", type=float, help="snap radius: no imagery within it means 'missing' (default 50)")
    parser.add_argument("--coverage", choices=("graph", "corridor"),
                        help="which nodes get a panorama: every graph node (default) or those near the routes")
    parser.add_argument("--corridor-m", type=float,
                        help="for --coverage corridor: metres along the graph from a route (default 0: route nodes)")
    parser.add_argument("--spacing-m", type=float,
                        help="one panorama about every this many metres of road (default 0: every graph node; "
                             "25 gives the paper's ~40 views per route)")
    parser.add_argument("--min-found-share", type=float,
                        help="stop when fewer than this share of the nodes have imagery (default 0.5)")
    parser.add_argument("--folder", help="for --provider folder: the directory of equirectangular images")
    parser.add_argument("--folder-csv",
                        help="for --provider folder: the CSV file,lat,lon,heading[,date] (default <folder>/index.csv)")
    parser.add_argument("--refetch-missing", action="store_true",
                        help="ask again for nodes an earlier run found no imagery for")
    add_scheduler_argument(parser)



def resolve_settings(args: argparse.Namespace) -> tuple[PanosConfig, Path, Path, Path]:
    """Merge defaults, the region's [panos] section, $PROVIDER and the command line.

    Returns the settings and the graph folder, the routes file and the output folder.
    """
    from pipeline.artifacts import RegionPaths

    cfg = PanosConfig()
    where = "panos settings"
    region = None
    if getattr(args, "region", None):
        region = load_region(args.region)
        where = f"{region.path} [panos]"
        cfg = dataclass_from_section(PanosConfig, region.section("panos"), where=where)
    env_provider = os.environ.get("PROVIDER", "").strip()
    provider = args.provider or env_provider or cfg.provider
    width, height = args.width, args.height
    if width and not height:
        height = width // 2
    elif height and not width:
        width = height * 2
    cfg = cfg.replace(
        provider=provider,
        workers=args.workers,
        width=width,
        height=height,
        view_fov_deg=args.view_fov,
        view_size=args.view_size,
        radius_m=args.radius_m,
        coverage=args.coverage,
        corridor_m=args.corridor_m,
        spacing_m=args.spacing_m,
        min_found_share=args.min_found_share,
        folder=args.folder,
        folder_csv=args.folder_csv,
    )
    if args.provider is None and env_provider and env_provider not in PROVIDERS:
        msg = f"$PROVIDER is {env_provider!r}; pick one of {', '.join(PROVIDERS)}."
        raise ConfigError(msg)
    validate_config(cfg, where=where)
    paths = RegionPaths(region.out_dir) if region is not None else None

    def pick(value: Path | None, default: str, flag: str) -> Path:
        if value is not None:
            return Path(value)
        if paths is None:
            msg = f"Give {flag} (or --region NAME for the default data/<region>/ paths)."
            raise ConfigError(msg)
        return getattr(paths, default)

    return (cfg, pick(args.graph, "graph_dir", "--graph DIR"), pick(args.routes, "routes", "--routes FILE"),
            pick(args.out, "panos_dir", "--out DIR"))


def run(args: argparse.Namespace) -> int:
    from pipeline.compute import resolve_scheduler
    from pipeline.panoramas import stage

    cfg, graph_dir, routes_path, out_dir = resolve_settings(args)
    scheduler = resolve_scheduler(args.scheduler, load_region(args.region) if args.region else None)
    stage.attach_panoramas(cfg, graph_dir=graph_dir, routes_path=routes_path, out_dir=out_dir,
                           limit_routes=args.limit_routes, refetch_missing=bool(args.refetch_missing),
                           scheduler=scheduler)
    return 0
