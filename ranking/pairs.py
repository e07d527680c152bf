"""Sample "which is the better landmark?" image pairs for the crowd (``make pairs``).

Paper section 3.2.1, "Ranking model": 20,000 pairs from NYC, SFO and London,
judged by describability, memorability and recognizability. Here the count is
configurable, the pool is one or more regions' panos folders, and a pair is
always within one region (its paths are relative to that region's panos dir).

A pair is admissible when its two images are not near-duplicates:
- not the same graph node;
- not within ``min_route_gap`` positions of each other on any route
  (``sequences.jsonl``), where consecutive views look alike;
- not within ``min_distance_m`` metres (haversine) of each other.

No unordered pair repeats. Which image is ``a`` is a coin flip; ``left`` (which
image the app serves on the left) alternates a, b, a, b over the shuffled task
list, so left/right is exactly balanced (counts differ by at most one). Output is
deterministic for a seed. The file is the task table the annotation app imports
(docs/ARTIFACTS.md, ``pairs/tasks.jsonl``).

**Groups and the held-out views.** With ``group_size = k`` the pairs come in
groups of ``k`` views, every admissible pair within a group, each task tagged
with its ``group`` (``ranking.groups``; the trainer scores a group's views once
per step for all its pairs). When the region's ``[ranker]`` holds out views
(``split = "view"``), the pairs are drawn within each side of that split
(``ranking.holdout``, with the ranker's ``val_fraction``, ``seed`` and
``split_block_m``), ``val_fraction`` of them among the held-out views, so no
pair straddles it.

**Gold pairs** (the qualification test's known answers, ``gold`` = ``a``/``b``)
are appended after the ``n`` task pairs and are never served as tasks. By
default they are *OSM-contrast* pairs (``gold_source = "osm"``): one image sees
a named shop, amenity, sight or building within ``gold_near_m`` metres inside
its field of view, the other sees no POI (nor named building) within
``gold_far_m`` metres, and the first is the answer. Pairs whose images show the
contrast come first (a sign board in the rich view and none in the plain one, by
``ranking.simulate``'s sign detector: the map says where a shop is, not whether
its sign faces this street), then the rest, each tier nearest named POI first.
They are proposals from map facts: trees or vans can hide a shop in real
imagery, so review them (the admin qualification page shows them) or give your
own with ``--gold FILE`` (JSONL of ``image_a``, ``image_b``, ``gold``;
``gold_source = "requester"``), which replaces them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from pathlib import Path

import numpy as np

from core.errors import InputFileError
from core.geo import angle_diff_deg, bearing_deg, haversine_m
from core.io import read_jsonl, write_jsonl
from pipeline.artifacts import RegionPaths
from pipeline.config import REGIONS_DIR, dataclass_from_section, load_region

from ._data import check_unit, load_index, load_sequences, read_image_rgb, region_of
from ._errors import TooFewImagesError
from .config import CRITERIA, PairsConfig, TrainConfig
from .groups import EXACT_MAX, grouped_pairs, independent_pairs
from .holdout import Holdout, held_out_views
from .simulate import salience_parts

__all__ = ["CRITERIA", "EXACT_MAX_IMAGES", "PairsConfig", "config_for", "osm_gold_pairs", "pair_id_for",
           "pois_in_view", "read_gold_file", "run", "sample_pairs"]

log = logging.getLogger(__name__)

#: Up to this many images a region's admissible pairs are enumerated exactly,
#: which also makes "too few pairs" exact; above it, rejection sampling (``ranking.groups``).
EXACT_MAX_IMAGES = EXACT_MAX


def _near_route_keys(node_ids: np.ndarray, sequences: list[dict], gap: int) -> np.ndarray:
    """Return sorted int64 keys ``lo * K + hi`` of node pairs within ``gap`` positions on a route."""
    k = int(node_ids.max()) + 1 if len(node_ids) else 1
    keys = []
    for seq in sequences:
        nodes = np.asarray(seq.get("nodes", []), dtype=np.int64)
        for off in range(1, gap + 1):
            if len(nodes) > off:
                a, b = nodes[:-off], nodes[off:]
                ok = (a < k) & (b < k) & (a >= 0) & (b >= 0)
                a, b = a[ok], b[ok]
                keys.append(np.minimum(a, b) * k + np.maximum(a, b))
    return np.unique(np.concatenate(keys)) if keys else np.empty(0, dtype=np.int64)


def _admissible(i, j, node, lat, lon, near_keys, cfg: PairsConfig) -> tuple[np.ndarray, dict]:
    """Return a mask of admissible pairs (i, j) and counts of each rejection reason."""
    k = int(node.max()) + 1
    ni, nj = node[i], node[j]
    same = ni == nj
    key = np.minimum(ni, nj) * k + np.maximum(ni, nj)
    route = np.isin(key, near_keys) & ~same
    close = (haversine_m(lat[i], lon[i], lat[j], lon[j]) < cfg.min_distance_m) & ~same & ~route
    ok = ~(same | route | close)
    return ok, {"same_node": int(same.sum()), "near_on_route": int(route.sum()), "within_distance": int(close.sum())}


def _sample_region(index, sequences, n_pairs: int, cfg: PairsConfig, rng: np.random.Generator, region: str):
    """Return ``n_pairs`` admissible (i, j) row pairs of one region's index, and the admissible count."""
    n = len(index)
    node = index["node_id"].to_numpy(np.int64)
    lat = index["lat"].to_numpy(float)
    lon = index["lon"].to_numpy(float)
    near_keys = _near_route_keys(node, sequences, cfg.min_route_gap)
    if n <= EXACT_MAX_IMAGES:
        i, j = np.triu_indices(n, k=1)
        ok, why = _admissible(i, j, node, lat, lon, near_keys, cfg)
        n_ok = int(ok.sum())
        if n_ok < n_pairs:
            msg = (f"Region {region!r} has {n:,} images and only {n_ok:,} admissible pairs, fewer than the "
                   f"{n_pairs:,} asked (rejected as near-duplicates: {why['same_node']:,} same node, "
                   f"{why['near_on_route']:,} within {cfg.min_route_gap} route positions, "
                   f"{why['within_distance']:,} within {cfg.min_distance_m:g} m); lower --n or add images.")
            raise TooFewImagesError(msg)
        pick = rng.choice(n_ok, size=n_pairs, replace=False)
        return i[ok][pick], j[ok][pick], n_ok
    # Large pool: draw in vectorised batches, keep admissible unseen pairs (the same draws as before).
    i, j = independent_pairs(np.arange(n, dtype=np.int64), n_pairs,
                             lambda a, b: _admissible(a, b, node, lat, lon, near_keys, cfg)[0], rng,
                             what=f"Region {region!r}")
    return i, j, None


def _sample_split(index, sequences, n_pairs: int, cfg: PairsConfig, rng: np.random.Generator, region: str,
                  holdout: Holdout | None):
    """Return ``n_pairs`` admissible (i, j) row pairs drawn in groups and/or within each side of ``holdout``.

    Also return each pair's group (None without groups) and the number of held-out views (None without a split).
    """
    node = index["node_id"].to_numpy(np.int64)
    lat, lon = index["lat"].to_numpy(float), index["lon"].to_numpy(float)
    near_keys = _near_route_keys(node, sequences, cfg.min_route_gap)

    def ok(i, j):
        return _admissible(i, j, node, lat, lon, near_keys, cfg)[0]

    rows = np.arange(len(index), dtype=np.int64)
    if holdout is None:
        sides, n_val_views = [(f"Region {region!r}", rows, n_pairs)], None
    else:
        val = held_out_views(lat, lon, holdout, what=f"Region {region!r}")
        n_val = min(max(int(round(holdout.fraction * n_pairs)), 1), n_pairs - 1) if n_pairs > 1 else 0
        sides = [(f"Region {region!r}, held-out views", rows[val], n_val),
                 (f"Region {region!r}, training views", rows[~val], n_pairs - n_val)]
        n_val_views = int(val.sum())
    out_i, out_j, out_g = [], [], []
    for what, pool, n in sides:
        if n == 0:
            continue
        if cfg.group_size:
            i, j, g = grouped_pairs(pool, n, cfg.group_size, ok, rng, what=what,
                                    first_group=int(out_g[-1][-1]) + 1 if out_g else 0)
            out_g.append(g)
        else:
            i, j = independent_pairs(pool, n, ok, rng, what=what)
        out_i.append(i)
        out_j.append(j)
    return (np.concatenate(out_i), np.concatenate(out_j), np.concatenate(out_g) if out_g else None,
            n_val_views)


def pois_in_view(index, pois_lat, pois_lon, *, radius_m: float, fov_deg: float, chunk: int = 512) -> np.ndarray:
    """Count the POIs within ``radius_m`` of each image and inside its field of view (``heading_deg`` +- fov/2)."""
    lat = index["lat"].to_numpy(float)
    lon = index["lon"].to_numpy(float)
    heading = index["heading_deg"].to_numpy(float)
    out = np.zeros(len(lat), dtype=np.int64)
    if not len(pois_lat):
        return out
    for s in range(0, len(lat), chunk):
        la, lo, h = lat[s:s + chunk, None], lon[s:s + chunk, None], heading[s:s + chunk, None]  # (c, 1)
        near = haversine_m(la, lo, pois_lat[None, :], pois_lon[None, :]) <= radius_m  # (c, P)
        if fov_deg < 360:
            near &= np.abs(angle_diff_deg(bearing_deg(la, lo, pois_lat[None, :], pois_lon[None, :]), h)) <= fov_deg / 2
        out[s:s + chunk] = near.sum(axis=1)
    return out


def _nearest_in_view(index, pois_lat, pois_lon, *, fov_deg: float, chunk: int = 512) -> np.ndarray:
    """Metres from each image to the nearest POI inside its field of view (inf where none is)."""
    lat, lon = index["lat"].to_numpy(float), index["lon"].to_numpy(float)
    heading = index["heading_deg"].to_numpy(float)
    out = np.full(len(lat), np.inf)
    if not len(pois_lat):
        return out
    for s in range(0, len(lat), chunk):
        la, lo, h = lat[s:s + chunk, None], lon[s:s + chunk, None], heading[s:s + chunk, None]  # (c, 1)
        d = haversine_m(la, lo, pois_lat[None, :], pois_lon[None, :])  # (c, P)
        if fov_deg < 360:
            off = np.abs(angle_diff_deg(bearing_deg(la, lo, pois_lat[None, :], pois_lon[None, :]), h))  # (c, P)
            d[off > fov_deg / 2] = np.inf
        out[s:s + chunk] = d.min(axis=1)
    return out


def _read_pois(path: Path, buildings: Path | None = None):
    """Return (is named, lat, lon) arrays of the region's POIs (``graph/pois.parquet``), or None without one.

    Named buildings (``buildings``, ``graph/buildings.parquet``) count as named POIs too: the
    renderer puts their name on a board, and people give them as landmarks.
    """
    import geopandas as gpd

    if not path.is_file():
        return None
    pois = gpd.read_parquet(path)
    pts = pois.geometry.representative_point()
    named, lat, lon = pois["name"].notna().to_numpy(), pts.y.to_numpy(float), pts.x.to_numpy(float)
    if buildings is not None and buildings.is_file():
        b = gpd.read_parquet(buildings, columns=["name", "geometry"])
        b = b[b["name"].notna()]
        if len(b):
            bp = b.geometry.representative_point()
            named = np.concatenate([named, np.ones(len(b), bool)])
            lat, lon = np.concatenate([lat, bp.y.to_numpy(float)]), np.concatenate([lon, bp.x.to_numpy(float)])
    return named, lat, lon


def osm_gold_pairs(index, sequences, pois, cfg: PairsConfig, rng: np.random.Generator, *, exclude: set,
                   fov_deg: float) -> list[tuple[int, int]]:
    """Return up to ``cfg.gold_n`` (rich, plain) row pairs: rich sees a named POI near, plain sees none far."""
    named, plat, plon = pois
    rich = np.flatnonzero(pois_in_view(index, plat[named], plon[named], radius_m=cfg.gold_near_m, fov_deg=fov_deg) > 0)
    plain = np.flatnonzero(pois_in_view(index, plat, plon, radius_m=cfg.gold_far_m, fov_deg=fov_deg) == 0)
    if not len(rich) or not len(plain):
        return []
    node = index["node_id"].to_numpy(np.int64)
    near_keys = _near_route_keys(node, sequences, cfg.min_route_gap)
    i, j = np.repeat(rich, len(plain)), np.tile(plain, len(rich))
    ok, _ = _admissible(i, j, node, index["lat"].to_numpy(float), index["lon"].to_numpy(float), near_keys, cfg)
    i, j = i[ok], j[ok]
    # The clearest contrasts first: a POI 8 m away is on a sign one cannot miss, one 24 m away often
    # on a wall that faces another street. Rich views by their nearest named POI in 5 m bands, at
    # random within a band (and over the plain partners).
    near = _nearest_in_view(index, plat[named], plon[named], fov_deg=fov_deg)
    band = np.floor(near[i] / 5.0)
    order = np.lexsort((rng.random(len(i)), band)).tolist()
    # First the pairs whose images show it: a sign board in the rich view, none in the plain one
    # (the map says where a shop is, not whether its sign faces this street). Pairs on map facts
    # alone fill up only when fewer than half the gold shows its contrast: a qualification drawn
    # from a few clear pairs is fairer than one padded with pairs whose sign nobody can see. A
    # rendered pair that was looked at and shows no contrast is never gold (the renderer draws
    # every sign, so its absence is a fact); a photographed one may be (the detector is the
    # renderer's, and the requester reviews the gold on the admin page).
    looks = _BoardCheck(index)
    rendered = (index["provider"].to_numpy() == "render") if "provider" in index else np.zeros(len(index), bool)
    out, used = [], set()
    for shown in (True, False):
        if not shown and 2 * len(out) >= cfg.gold_n:
            break
        for k in order:
            a, b = int(i[k]), int(j[k])
            # Each image in at most one gold pair, and never a pair that is also a task.
            if a in used or b in used or (min(a, b), max(a, b)) in exclude:
                continue
            if shown and not (looks.board(a) and looks.blank(b)):
                continue
            if not shown and rendered[a] and rendered[b]:
                continue
            used.update((a, b))
            out.append((a, b))
            if len(out) == cfg.gold_n:
                return out
    return out


#: A gold pair's rich view shows a sign board when this share of it is in sign-like patches
#: (``ranking.simulate``'s detector: saturated, wide, small patches), its plain view when below the second.
GOLD_BOARD_MIN = 0.004
GOLD_BLANK_MAX = 0.0005


class _BoardCheck:
    """Whether an index row's image shows a sign board, measured once per image (None: no image to look at)."""

    def __init__(self, index):
        self.paths = index["image_path"].tolist() if "image_path" in index else [None] * len(index)
        self.area: dict[int, float | None] = {}

    def _area(self, row: int) -> float | None:
        if row not in self.area:
            path = self.paths[row]
            try:
                self.area[row] = salience_parts(read_image_rgb(path))[0] if path else None
            except InputFileError:
                self.area[row] = None
        return self.area[row]

    def board(self, row: int) -> bool:
        a = self._area(row)
        return a is not None and a >= GOLD_BOARD_MIN

    def blank(self, row: int) -> bool:
        a = self._area(row)
        return a is not None and a < GOLD_BLANK_MAX


def read_gold_file(path: str | Path, index_by_id: dict[str, dict]) -> list[dict]:
    """Read requester gold labels (JSONL ``image_a``, ``image_b``, ``gold`` a|b|tie); check every line, report once."""
    rows = read_jsonl(path)
    problems, out = [], []
    for k, r in enumerate(rows, 1):
        a, b, g = r.get("image_a"), r.get("image_b"), r.get("gold")
        if g not in ("a", "b", "tie"):
            problems.append(f"line {k}: gold must be 'a', 'b' or 'tie', got {g!r}")
        missing = [x for x in (a, b) if x not in index_by_id]
        if missing:
            problems.append(f"line {k}: {missing[0]!r} is not a pano_id of the panos index")
        if a == b and a is not None:
            problems.append(f"line {k}: image_a and image_b are the same image {a!r}")
        out.append(r)
    if not rows:
        problems.append("it holds no gold pairs")
    if problems:
        more = f" (and {len(problems) - 3:,} more)" if len(problems) > 3 else ""
        msg = f"Gold file {str(path)!r}: " + "; ".join(problems[:3]) + more + "; fix it or leave out --gold."
        raise InputFileError(msg)
    return out


def _allocate(n: int, sizes: list[int]) -> list[int]:
    """Split ``n`` pairs over regions in proportion to their within-region pair counts (largest remainder)."""
    w = np.array([s * (s - 1) / 2 for s in sizes], dtype=float)
    if w.sum() == 0:
        return [0] * len(sizes)
    raw = n * w / w.sum()
    alloc = np.floor(raw).astype(int)
    for r in np.argsort(-(raw - alloc), kind="stable")[: n - alloc.sum()]:
        alloc[r] += 1
    return alloc.tolist()


def pair_id_for(region: str, unit: str, a: str, b: str) -> str:
    """Return a stable id for an unordered pair: the same two images always get the same id."""
    lo, hi = sorted((a, b))
    return "pr-" + hashlib.sha1(f"{region}\x1f{unit}\x1f{lo}\x1f{hi}".encode()).hexdigest()[:16]


def _check_request(panos_dirs: list, regions: list[str] | None, cfg: PairsConfig) -> list[str]:
    """Check the pair count, unit and region names; return one region name per panos folder."""
    check_unit(cfg.unit)
    if cfg.n < 1:
        msg = f"--n must be at least 1, got {cfg.n!r}."
        raise TooFewImagesError(msg)
    regions = list(regions) if regions else [region_of(p) for p in panos_dirs]
    if len(regions) != len(panos_dirs):
        msg = f"Give one --region per --panos folder; got {len(regions)} regions for {len(panos_dirs)} folders."
        raise TooFewImagesError(msg)
    if len(set(regions)) != len(regions):
        msg = f"Region names must differ, got {regions!r}; name them with --region."
        raise TooFewImagesError(msg)
    return regions


def _check_enough_images(sizes: list[int], regions: list[str], n: int) -> None:
    """Raise when all regions together make fewer than ``n`` within-region pairs."""
    total_possible = sum(s * (s - 1) // 2 for s in sizes)
    if total_possible < n:
        per_region = ", ".join(f"{r}: {s:,}" for r, s in zip(regions, sizes))
        msg = (f"{sum(sizes):,} images in {len(sizes)} region(s) ({per_region}) "
               f"make at most {total_possible:,} pairs, fewer than the {n:,} asked; lower --n or add images.")
        raise TooFewImagesError(msg)


def _record(region: str, ix, x: int, y: int, cfg: PairsConfig, gold_answer=None, gold_source=None, *,
            group: int | None = None) -> dict:
    """Return the task record of rows ``x`` (image a) and ``y`` (image b) of ``region``'s index ``ix``."""
    ids, rel = ix["pano_id"].to_numpy(), ix["image_rel"].to_numpy()
    rec = {"pair_id": pair_id_for(region, cfg.unit, ids[x], ids[y]),
           "image_a": str(ids[x]), "image_b": str(ids[y]), "path_a": str(rel[x]), "path_b": str(rel[y]),
           "region": region, "unit": cfg.unit, "criteria": list(cfg.criteria), "left": None, "gold": gold_answer}
    if gold_source:
        rec["gold_source"] = gold_source
    if group is not None:
        rec["group"] = int(group)
    return rec


def _task_records(indexes, panos_dirs, regions, cfg: PairsConfig, rng,
                  holdout: Holdout | None = None) -> tuple[list[dict], dict, dict, dict]:
    """Return the shuffled task records, the admissible pair count per region, each region's task pairs
    and its held-out view count (regions with a split only)."""
    records, admissible, task_keys, held_out = [], {}, {}, {}
    sizes = [len(ix) for ix in indexes]
    for ix, seqs_dir, region, n_r in zip(indexes, panos_dirs, regions, _allocate(cfg.n, sizes)):
        if n_r == 0:
            continue
        if cfg.group_size or holdout is not None:
            i, j, groups, n_val = _sample_split(ix, load_sequences(seqs_dir), n_r, cfg, rng, region, holdout)
            n_ok = None
            if n_val is not None:
                held_out[region] = n_val
        else:
            i, j, n_ok = _sample_region(ix, load_sequences(seqs_dir), n_r, cfg, rng, region)
            groups = None
        admissible[region] = n_ok
        task_keys[region] = {(min(x, y), max(x, y)) for x, y in zip(i.tolist(), j.tolist())}
        swap = rng.random(len(i)) < 0.5
        ia, ib = np.where(swap, j, i), np.where(swap, i, j)
        gs = groups.tolist() if groups is not None else [None] * len(i)
        records += [_record(region, ix, x, y, cfg, group=g) for x, y, g in zip(ia.tolist(), ib.tolist(), gs)]
    order = rng.permutation(len(records))
    return [records[k] for k in order], admissible, task_keys, held_out


def _requester_gold(gold_file, indexes, regions, cfg: PairsConfig) -> list[dict]:
    """Return the gold records of a requester's gold file (``--gold``)."""
    by_id = {}
    for ix, region in zip(indexes, regions):
        by_id.update({pid: (region, ix, k) for k, pid in enumerate(ix["pano_id"].tolist())})
    gold = []
    for g in read_gold_file(gold_file, by_id):
        (region, ix, x), (_, _, y) = by_id[g["image_a"]], by_id[g["image_b"]]
        gold.append(_record(region, ix, x, y, cfg, g["gold"], "requester"))
    return gold


def _osm_gold(indexes, panos_dirs, regions, cfg: PairsConfig, rng, task_keys: dict) -> list[dict]:
    """Return the OSM-contrast gold records: ``cfg.gold_n`` split over the regions, from those with POIs."""
    gold = []
    fov = 360.0 if cfg.unit == "panorama" else None
    sizes = [len(ix) for ix in indexes]
    for ix, seqs_dir, region, n_g in zip(indexes, panos_dirs, regions, _allocate(cfg.gold_n, sizes)):
        paths = RegionPaths(Path(seqs_dir).parent)
        pois = _read_pois(paths.pois, paths.buildings) if n_g else None
        if pois is None:
            continue
        fov_r = fov if fov is not None else float(ix["view_fov_deg"].iloc[0]) if "view_fov_deg" in ix else 90.0
        pairs = osm_gold_pairs(ix, load_sequences(seqs_dir), pois, dataclasses.replace(cfg, gold_n=n_g), rng,
                               exclude=task_keys.get(region, set()), fov_deg=fov_r)
        for rich, plain in pairs:
            # The answer is whichever side the rich image lands on (a coin flip, like tasks).
            gold.append(_record(region, ix, rich, plain, cfg, "a", "osm") if rng.random() < 0.5
                        else _record(region, ix, plain, rich, cfg, "b", "osm"))
    return gold


def sample_pairs(panos_dirs: list[str | Path], *, regions: list[str] | None = None,
                 cfg: PairsConfig = PairsConfig(), gold_file: str | Path | None = None,
                 holdout: Holdout | None = None) -> tuple[list[dict], dict]:
    """Return the task records for ``cfg.n`` pairs drawn from ``panos_dirs`` plus the gold pairs, and a summary.

    With ``holdout`` (the ranker's held-out views) no pair straddles the split.
    """
    regions = _check_request(panos_dirs, regions, cfg)
    indexes = [load_index(p, unit=cfg.unit, region=r) for p, r in zip(panos_dirs, regions)]
    sizes = [len(ix) for ix in indexes]
    _check_enough_images(sizes, regions, cfg.n)
    rng = np.random.default_rng(cfg.seed)
    records, admissible, task_keys, held_out = _task_records(indexes, panos_dirs, regions, cfg, rng, holdout)
    if gold_file is not None:
        gold = _requester_gold(gold_file, indexes, regions, cfg)
    elif cfg.gold_n > 0:
        gold = _osm_gold(indexes, panos_dirs, regions, cfg, rng, task_keys)
    else:
        gold = []
    records += gold
    for k, rec in enumerate(records):
        rec["left"] = "a" if k % 2 == 0 else "b"
    summary = {"n_pairs": len(records) - len(gold), "n_gold": len(gold), "n_images": sum(sizes),
               "regions": dict(zip(regions, sizes)), "admissible_pairs": admissible}
    if cfg.group_size:
        summary["n_groups"] = len({(r["region"], r["group"]) for r in records if r.get("group") is not None})
    if held_out:
        summary["held_out_views"] = held_out
    return records, summary


def config_for(regions: list[str] | None, section: str, cls, overrides: dict):
    """Build ``cls`` from the first region's config section (if it exists), then apply CLI overrides."""
    raw, where = {}, "defaults"
    if regions and (REGIONS_DIR / f"{regions[0]}.toml").is_file():
        cfg = load_region(regions[0])
        known = {f.name for f in dataclasses.fields(cls)}
        raw = {k: v for k, v in cfg.section(section).items() if k in known}
        where = f"{cfg.path} [{section}]"
    base = dataclass_from_section(cls, raw, where=where)
    return dataclasses.replace(base, **{k: v for k, v in overrides.items() if v is not None})


def run(args) -> int:
    """Run the ``pairs`` stage for parsed arguments (``ranking.cli.pairs`` defines them); write the task table."""
    if not args.panos and not args.region:
        msg = "Give --panos DIR (a panos folder) or --region NAME."
        raise TooFewImagesError(msg)
    panos = args.panos or [str(RegionPaths.of(r).panos_dir) for r in args.region]
    regions = args.region or [region_of(p) for p in panos]
    cfg = config_for(regions, "pairs", PairsConfig, {
        "n": args.n, "seed": args.seed, "unit": args.unit,
        "min_distance_m": args.min_distance_m, "min_route_gap": args.min_route_gap, "gold_n": args.gold_n,
    })
    out = Path(args.out) if args.out else RegionPaths.of(regions[0]).pair_tasks
    # The ranker's held-out views ([ranker] split = "view"): no pair may straddle them.
    holdout = Holdout.of(config_for(regions, "ranker", TrainConfig, {}))
    records, summary = sample_pairs(panos, regions=regions, cfg=cfg, gold_file=args.gold, holdout=holdout)
    write_jsonl(out, records)
    adm = sum(v for v in summary["admissible_pairs"].values() if v is not None)
    gold = f"{summary['n_gold']:,} gold pairs ({'requester' if args.gold else 'OSM contrast'})"
    how = f"{adm:,} admissible pairs" if adm else "admissible pairs"
    if cfg.group_size:
        how += f", in {summary['n_groups']:,} groups of up to {cfg.group_size}"
    if holdout is not None:
        how += (f", {sum(summary['held_out_views'].values()):,} views held out for the ranker "
                f"({holdout.block_m:g} m blocks)")
    log.info("Sampled %s pairs and %s from %s images in %d region(s) (%s views, %s, seed %d) -> %s",
             f"{summary['n_pairs']:,}", gold, f"{summary['n_images']:,}", len(summary["regions"]), cfg.unit,
             how, cfg.seed, out)
    if not args.gold and cfg.gold_n and summary["n_gold"] < cfg.gold_n:
        log.warning("Only %d of %d OSM-contrast gold pairs found (no graph/pois.parquet, few views with and "
                    "without POIs, or few whose sign board shows); the qualification test uses what there is. "
                    "Give --gold FILE for your own.",
                    summary["n_gold"], cfg.gold_n)
    return 0
