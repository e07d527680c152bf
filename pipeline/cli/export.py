"""``python -m pipeline export``: write the versioned dataset release (:mod:`pipeline.export`).

``--scheduler`` (or ``$DASK_SCHEDULER_ADDRESS``, or the region's ``[compute]
scheduler``) renders the memory images on a Dask cluster (docs/CLUSTER.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
from pathlib import Path

from core.errors import ConfigError
from pipeline.compute import add_scheduler_argument
from pipeline.config import check_url, dataclass_from_section, load_region, release_config

#: What a release version may be (it names a folder).
VERSION_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--region", required=True, help="region config name (data/regions/<name>.toml) or path")
    parser.add_argument("--version", default=None, help="release version (default: [export] version, else v1)")
    parser.add_argument("--allow-unreviewed", action="store_true",
                        help="also release pending (unreviewed) annotations; recorded in the manifest and datasheet")
    parser.add_argument("--out", type=Path, default=None,
                        help="release folder (default data/<region>/release/<version>)")
    parser.add_argument("--split", choices=["random", "unseen"], default=None,
                        help="random 70/10/20 by route, or unseen: whole areas held out (default: [export] split)")
    parser.add_argument("--memory-steps", action="store_true", help="also write one memory image per step")
    parser.add_argument("--no-images", action="store_true", help="do not copy panorama images")
    parser.add_argument("--url", default=None,
                        help="the release's web page, an absolute http(s) URL, for croissant.json and the dataset card "
                             "(default: [release] url)")
    add_scheduler_argument(parser)


def run(args: argparse.Namespace) -> int:
    """Export the region's release with its ``[export]`` settings and the command line's overrides; log a summary."""
    from pipeline import export
    from pipeline.compute import resolve_scheduler

    region = load_region(args.region)
    url = check_url(args.url, where="--url") if args.url is not None else (release_config(region).url or None)
    cfg = dataclass_from_section(export.ExportConfig, region.section("export"), where=f"{region._where()} [export]")
    overrides = {}
    if args.split:
        overrides["split"] = args.split
    if args.memory_steps:
        overrides["memory_steps"] = True
    if overrides:
        cfg = dataclasses.replace(cfg, **overrides)
    version = args.version or cfg.version
    if not VERSION_RE.fullmatch(version):
        msg = f"--version must be letters, digits, '.', '_' or '-', got {version!r}."
        raise ConfigError(msg)
    out = args.out or region.out_dir / "release" / version
    res = export.export_release(region.out_dir, out, region=region.name, version=version,
                                allow_unreviewed=args.allow_unreviewed, config=cfg,
                                copy_images=False if args.no_images else None, url=url,
                                scheduler=resolve_scheduler(args.scheduler, region))
    left = sum(res["left_out"].values())
    why = "; ".join(f"{k}: {v:,}" for k, v in sorted(res["left_out"].items()))
    export.log.info(
        "Released %s descriptions of %s routes (train %s, val %s, test %s; %s sub-routes; %s memory images; "
        "%s of %s panoramas included) -> %s; left out %s%s",
        f"{res['records']:,}", f"{res['routes']:,}", f"{res['splits']['train']:,}", f"{res['splits']['val']:,}",
        f"{res['splits']['test']:,}", f"{sum(v for k, v in res['levels'].items() if k != '4'):,}",
        f"{res['memory_images']:,}", f"{res['panoramas']['included']:,}", f"{res['panoramas']['panoramas']:,}", out,
        f"{left:,}", f" ({why})" if why else "",
    )
    return 0
