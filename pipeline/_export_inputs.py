"""The export's inputs: read and check a region's files, choose what to release, split it, pseudonymise workers.

Everything here happens before the release's temporary folder exists, so a
missing input or nothing to release fails without writing anything.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from core.errors import ConfigError, EmptyRegionError, InputFileError
from core.geo import LocalProjection
from core.io import read_jsonl, sha256_file, write_text

from . import splits
from ._export_env import on_environment
from .artifacts import RegionPaths, read_edges, read_jsonl_artifact, read_nodes, read_pano_index, read_routes
from .envgraph import EnvGraph

#: Each input of the export, and the stage that writes it.
NEEDED = {
    "nodes": "graph",
    "edges": "graph",
    "routes": "routes",
    "pano_index": "panos",
    "sequences": "panos",
    "env_nodes": "panos",
    "env_edges": "panos",
    "landmarks": "landmarks",
    "curated_descriptions": "curate",
}


@dataclass
class Inputs:
    """Everything the export reads from a region's folder, as read."""

    nodes: pd.DataFrame
    edges: pd.DataFrame
    pois_path: Path | None
    routes: dict[str, dict]
    sequences: dict[str, dict]
    landmarks: dict[str, dict]
    descriptions: list[dict]
    panos: pd.DataFrame
    #: Relative path -> file, of every input read (what the manifest lists).
    files: dict[str, Path]
    #: Relative path -> SHA-256 of each of ``files``.
    hashes: dict[str, str]
    graph_dir: Path
    #: The follow task's Human row (``crowd/follows_summary.json``), when the crowd export has one.
    follows: dict | None = None
    #: Routes with no path on the environment graph (route id -> why), left out of the release.
    env_dropped: dict = field(default_factory=dict)


@dataclass
class Selection:
    """The descriptions to release, each route's split, and what was left out (reason -> count)."""

    chosen: list[dict]
    left_out: Counter
    assign: dict[str, str] = field(default_factory=dict)
    #: The split's settings, for the manifest.
    info: dict = field(default_factory=dict)


def read_inputs(region_dir: Path) -> Inputs:
    """Read and check every input of the export; a missing one names the stage to run."""
    paths = RegionPaths(region_dir)
    need = {getattr(paths, name).relative_to(paths.root).as_posix(): stage for name, stage in NEEDED.items()}
    missing = [f"{rel!r} (run `python -m pipeline {stage}`)" for rel, stage in need.items()
               if not (paths.root / rel).exists()]
    if missing:
        msg = f"The export of {str(region_dir)!r} lacks " + ", ".join(missing) + "."
        raise InputFileError(msg)
    files = {rel: paths.root / rel for rel in need}
    follows = read_follow_summary(paths.follows_summary)
    if follows is not None:
        files[paths.follows_summary.relative_to(paths.root).as_posix()] = paths.follows_summary
    inputs = Inputs(
        nodes=read_nodes(paths.graph_dir),
        edges=read_edges(paths.graph_dir),
        pois_path=paths.pois if paths.pois.exists() else None,
        routes={r["route_id"]: r for r in read_routes(paths.routes)},
        sequences={r["route_id"]: r for r in read_jsonl_artifact(paths.sequences, hint="run `make panos` first")},
        landmarks={r["route_id"]: r for r in read_jsonl_artifact(paths.landmarks, hint="run `make landmarks` first")},
        descriptions=read_jsonl(paths.curated_descriptions),
        panos=read_pano_index(paths.panos_dir,
                              columns=("pano_id", "node_id", "provider", "heading_deg", "north_offset_deg")),
        files=files,
        # Hashed as read, so the manifest describes exactly what this export used.
        hashes={rel: sha256_file(p) for rel, p in sorted(files.items())},
        graph_dir=paths.graph_dir,
        follows=follows,
    )
    env = EnvGraph.read(paths.env_dir, n_graph=len(inputs.nodes))
    if len(env.env_of) != len(inputs.nodes):
        msg = (f"{str(paths.env_dir)!r} names city graph nodes that {str(paths.nodes)!r} does not have; the graph "
               "was rebuilt after the panoramas: run `make panos` again.")
        raise InputFileError(msg)
    return on_environment(inputs, env)


def read_follow_summary(path: Path) -> dict | None:
    """Read the follow task's Human row (``crowd/follows_summary.json``); None when there is none."""
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        msg = (f"{str(path)!r} is not readable JSON ({e}); export the crowd data again "
               "(`python -m annotation_ui export`).")
        raise InputFileError(msg) from e
    if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
        msg = f"{str(path)!r} has no 'rows' list (see docs/ARTIFACTS.md); export the crowd data again."
        raise InputFileError(msg)
    return data


def select_descriptions(inputs: Inputs, *, allow_unreviewed: bool) -> tuple[list[dict], Counter]:
    """Return the releasable descriptions (sorted) and a count of the others by reason."""
    left_out: Counter = Counter()
    keep = []
    for d in inputs.descriptions:
        review = d.get("review", "pending")
        rid = d["route_id"]
        if review == "rejected":
            left_out["rejected in review"] += 1
        elif review != "approved" and not allow_unreviewed:
            left_out[f"not reviewed ({review}; use --allow-unreviewed)"] += 1
        elif rid in inputs.env_dropped:
            left_out["route has no path on the environment graph (an imagery gap)"] += 1
        elif rid not in inputs.routes:
            left_out["route not in routes.jsonl"] += 1
        elif rid not in inputs.landmarks:
            left_out["route has no landmarks (landmarks_skipped)"] += 1
        elif rid not in inputs.sequences:
            left_out["route has no panorama sequence"] += 1
        else:
            keep.append(d)
    keep.sort(key=lambda d: (d["route_id"], str(d["description_id"])))
    return keep, left_out


def select(inputs: Inputs, region_dir: Path, *, allow_unreviewed: bool, cfg) -> Selection:
    """Choose the descriptions to release and split them by route (``cfg``: the ``ExportConfig``).

    Nothing left to release is one :class:`EmptyRegionError` that counts every reason.
    """
    chosen, left_out = select_descriptions(inputs, allow_unreviewed=allow_unreviewed)
    if not chosen:
        why = ", ".join(f"{k}: {v:,}" for k, v in sorted(left_out.items())) or "no descriptions"
        msg = (f"Nothing to release from {str(region_dir)!r}: all {len(inputs.descriptions):,} descriptions were "
               f"left out ({why}).")
        raise EmptyRegionError(msg)
    sel = Selection(chosen=chosen, left_out=left_out)
    assign_splits(sel, inputs, cfg)
    return sel


def node_coordinates(inputs: Inputs) -> np.ndarray:
    """``(n, 2)`` latitude and longitude of every graph node, by node id."""
    return inputs.nodes.sort_values("node_id")[["lat", "lon"]].to_numpy(dtype=float)


def assign_splits(sel: Selection, inputs: Inputs, cfg) -> None:
    """Fill ``sel.assign`` and ``sel.info``: by route, so all descriptions of a route share one split."""
    route_ids = sorted({d["route_id"] for d in sel.chosen})
    if cfg.split == "random":
        sel.assign = splits.split_routes(route_ids, seed=cfg.seed, fractions=cfg.fractions)
        sel.info = {"mode": "random", "seed": cfg.seed, "fractions": list(cfg.fractions)}
    elif cfg.split == "unseen":
        coords = node_coordinates(inputs)
        proj = LocalProjection(float(coords[:, 0].mean()), float(coords[:, 1].mean()))
        xy = np.column_stack(proj.to_xy(coords[:, 0], coords[:, 1]))
        us = splits.unseen_split([inputs.routes[r] for r in route_ids], xy, seed=cfg.seed, by=cfg.unseen_by,
                                 k=cfg.unseen_k, cell_m=cfg.unseen_cell_m, fractions=cfg.fractions)
        sel.assign = us.assign
        per_route = Counter(d["route_id"] for d in sel.chosen)  # one pass, not one per excluded route
        for rid in us.excluded:
            sel.left_out["unseen split: route shares nodes with a held-out area's route"] += per_route[rid]
        sel.chosen = [d for d in sel.chosen if d["route_id"] in sel.assign]
        sel.info = {"mode": "unseen", "by": us.by, "areas": us.n_areas, "held_out": us.held_out, "seed": cfg.seed,
                    "excluded_routes": len(us.excluded), "notes": us.notes}
    else:
        msg = f"[export] split must be 'random' or 'unseen', got {cfg.split!r}."
        raise ConfigError(msg)


# --------------------------------------------------------------------------- pseudonyms


def pseudonymise(worker_id: str, key: bytes) -> str:
    """Return a stable pseudonym for a worker: ``w-`` + 16 hex of HMAC-SHA256(key, id)."""
    return "w-" + hmac.new(key, str(worker_id).encode("utf-8"), hashlib.sha256).hexdigest()[:16]


def pseudonym_key(region_dir: Path) -> tuple[bytes, str]:
    """Return the HMAC key for worker pseudonyms and where it came from.

    ``$TALK2NAV_PSEUDONYM_KEY`` wins; otherwise a random key is made once in
    ``data/<region>/secrets/pseudonym.key`` (mode 0600, never released) and
    reused, so re-exports give the same pseudonyms.
    """
    env = os.environ.get("TALK2NAV_PSEUDONYM_KEY")
    if env:
        return env.encode("utf-8"), "environment (TALK2NAV_PSEUDONYM_KEY)"
    p = Path(region_dir) / "secrets" / "pseudonym.key"
    if not p.exists():
        write_text(p, secrets.token_hex(32) + "\n", mode=0o600)  # never readable by others, not even briefly
        os.chmod(p, 0o600)
    return p.read_text(encoding="utf-8").strip().encode("utf-8"), "key file data/<region>/secrets/pseudonym.key"
