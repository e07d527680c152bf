"""``python -m pipeline landmarks``: choose 3 landmarks per route (:mod:`pipeline.landmarks`)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from pipeline.compute import add_scheduler_argument
from pipeline.config import dataclass_from_section, load_region


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--region", default="helsinki", help="region config name or path (default: %(default)s)")
    parser.add_argument("--graph", type=Path,
                        help="graph dir with nodes.parquet and edges.parquet (default: data/<region>/graph)")
    parser.add_argument("--routes", type=Path, help="routes.jsonl (default: data/<region>/routes.jsonl)")
    parser.add_argument("--panos", type=Path,
                        help="panos dir with index.parquet and sequences.jsonl (default: data/<region>/panos)")
    parser.add_argument("--out", type=Path, help="output landmarks.jsonl (default: data/<region>/landmarks.jsonl)")
    parser.add_argument("--scores", type=Path, help="Parquet or CSV with columns pano_id, score; overrides the ranker")
    parser.add_argument("--ranker", type=Path, help="trained ranker dir (default: data/<region>/ranker)")
    parser.add_argument("--solver", choices=["exact", "greedy"], help="selection solver (default: config, else exact)")
    parser.add_argument("--min-gap-m", type=float, help="smallest admissible gap in metres (default: config)")
    parser.add_argument("--plots", type=int,
                        help="draw a PNG for the first N selected routes (default: config, else 6)")
    add_scheduler_argument(parser)


def run(args: argparse.Namespace) -> int:
    from pipeline import landmarks
    from pipeline.artifacts import RegionPaths
    from pipeline.compute import resolve_scheduler

    region = load_region(args.region)
    where = f"{region.path} [landmarks]"
    cfg = dataclass_from_section(landmarks.LandmarksConfig, region.section("landmarks"), where=where)
    over = {k: v for k, v in (("solver", args.solver), ("min_gap_m", args.min_gap_m), ("plots", args.plots))
            if v is not None}
    cfg = replace(cfg, **over).validated(where if not over else f"{where} with command-line overrides")
    paths = RegionPaths(region.out_dir)
    landmarks.choose_landmarks(cfg, landmarks.StagePaths(
        graph_dir=args.graph or paths.graph_dir,
        routes=args.routes or paths.routes,
        panos_dir=args.panos or paths.panos_dir,
        out=args.out or paths.landmarks,
        scores=args.scores,
        ranker_dir=args.ranker or paths.ranker_dir,
    ), scheduler=resolve_scheduler(args.scheduler, region))
    return 0
