"""``python -m pipeline routes``: sample long routes on the city graph (:mod:`pipeline.routes`)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from core.errors import ConfigError
from pipeline.config import RegionConfig, RoutesConfig, load_region

#: Routes drawn on routes.png.
PLOTTED_ROUTES = 12


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--graph", type=Path, help="graph folder (default: data/<region>/graph)")
    parser.add_argument("--out", type=Path, help="routes JSONL (default: data/<region>/routes.jsonl)")
    parser.add_argument("--region", help="region config for the route settings "
                        "(default: helsinki when --graph is not given)")
    parser.add_argument("--n", type=int, help="number of routes (default from the region config)")
    parser.add_argument("--seed", type=int, help="random seed (default from the region config)")
    parser.add_argument("--min-length-m", type=float, help="shortest route in metres")
    parser.add_argument("--max-length-m", type=float, help="longest route in metres")
    parser.add_argument("--min-intersections", type=int, help="intersections a route must pass")
    parser.add_argument("--no-plot", action="store_true", help="skip routes.png")


def route_settings(args: argparse.Namespace, cfg: RegionConfig | None) -> RoutesConfig:
    """The region's [routes] settings (or the defaults) with the command line's overrides, checked."""
    settings = cfg.routes if cfg else RoutesConfig()
    over = {
        "n": args.n, "seed": args.seed, "min_length_m": args.min_length_m,
        "max_length_m": args.max_length_m, "min_intersections": args.min_intersections,
    }
    settings = replace(settings, **{k: v for k, v in over.items() if v is not None})
    if settings.n < 1:
        raise ConfigError(f"--n must be at least 1, got {settings.n!r}.")
    if not 0 <= settings.min_length_m < settings.max_length_m:
        msg = (f"Need 0 <= --min-length-m < --max-length-m, got {settings.min_length_m!r} "
               f"and {settings.max_length_m!r}.")
        raise ConfigError(msg)
    return settings


def environment_locations(graph, cfg: RegionConfig | None):
    """The node ids a route may start and end at: those the panos stage will image, or None (all).

    With ``[panos] spacing_m`` > 0 the panos stage images one location about every
    ``spacing_m`` metres of road (``pipeline.envgraph.thin_chains``); drawing the
    ends among them keeps the environment as sparse as asked whatever the route count.
    """
    from pipeline.envgraph import thin_chains

    spacing = float((cfg.section("panos") if cfg else {}).get("spacing_m", 0.0) or 0.0)
    if spacing <= 0:
        return None
    import numpy as np

    keep = thin_chains(graph.nodes.sort_values("node_id"), graph.edges, spacing)
    return np.flatnonzero(keep)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from core.io import write_jsonl
    from pipeline import routes as stage
    from pipeline.artifacts import RegionPaths
    from pipeline.graph import CityGraph, plot_graph

    cfg = load_region(args.region) if args.region or args.graph is None else None
    settings = route_settings(args, cfg)
    paths = RegionPaths(cfg.out_dir) if cfg else None
    graph_dir = args.graph or paths.graph_dir
    out = args.out or (paths.routes if paths else None)
    if out is None:
        raise ConfigError("Pass --out FILE.jsonl (or --region NAME) to say where the routes go.")
    graph = CityGraph.read(graph_dir)
    region = (cfg.name if cfg else None) or graph.stats.get("region") or Path(graph_dir).resolve().parent.name
    endpoints = environment_locations(graph, cfg)
    routes, labels, reasons = stage.sample_routes(graph, settings.n, settings=settings, region=region,
                                                  progress=not args.quiet, endpoints=endpoints)
    write_jsonl(out, routes)
    if not args.no_plot:
        plot_graph(
            graph, Path(out).with_suffix(".png"), clusters=labels, routes=routes[:PLOTTED_ROUTES],
            title=f"{region}: {len(routes):,} routes (first {min(PLOTTED_ROUTES, len(routes))} drawn), "
            f"{settings.k_clusters} K-means clusters",
        )
    lengths = np.array([r["length_m"] for r in routes])
    unrouted = reasons.get("too_long_straight_line", 0) + reasons.get("too_long_landmarks", 0)
    stage.log.info(
        "Sampled %s routes from %s nodes (median %.0f m, %.0f-%.0f m; %s pairs rejected after A*, "
        "%s too long without it%s) -> %s",
        f"{len(routes):,}", f"{len(graph.nodes):,}", np.median(lengths), lengths.min(), lengths.max(),
        f"{sum(reasons.values()) - unrouted:,}", f"{unrouted:,}",
        "" if endpoints is None else f"; ends among the {len(endpoints):,} panorama locations of [panos] spacing_m",
        out,
    )
    return 0
