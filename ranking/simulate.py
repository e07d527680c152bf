"""The simulated crowd: answer preference pairs by a visible rule (offline demo and tests only).

Real preferences come from people through the annotation app. This stand-in
lets ``make demo`` and the tests run end to end offline. Every judgement it
writes says ``source = "simulated"`` and a worker id ``sim-01``, ``sim-02``, ...
It makes no claim about human preference; it proves the training loop learns.

The rule, computed from the pixels of the image actually served (the task's
``path_a`` / ``path_b``), in HSV with every channel in [0, 1]:

    sign_area  = fraction of the image in sign-like patches: connected pixels
                 with S >= 0.5 and V >= 0.4 that form a patch at least
                 1.5 times as wide as it is tall and no more than 5% of the
                 image (the renderer draws named POI signs as saturated boards
                 with white lettering; a façade or a tree crown in a saturated
                 colour is a large or tall patch and does not count)
    contrast   = standard deviation of S over the image
                 (façade colour contrast: grey streets score low)
    salience   = SIGN_WEIGHT * sign_area + CONTRAST_WEIGHT * contrast

A simulated worker prefers the image of higher salience, except that:
- when ``|salience_a - salience_b| < tie_margin``, it answers "tie" with
  probability ``tie_rate``;
- otherwise, with probability ``noise``, it answers the other image (a flip).

A task's ``group`` (``[pairs] group_size``) is copied into its judgements, so
the trainer can score a group's views once per step.

Time on task is log-normal with a median of 5 s (the paper's pace for one
comparison), clipped to [1, 30] s. Timestamps start at a fixed date so the
output is deterministic for a seed.
"""

from __future__ import annotations

import datetime as dt
import logging
from pathlib import Path

import numpy as np
from scipy import ndimage
from tqdm import tqdm

from core.errors import ConfigError, InputFileError
from core.io import read_jsonl, write_jsonl

from ._data import check_files_exist, quiet, read_image_rgb, region_of
from .config import CrowdConfig

__all__ = ["CrowdConfig", "EPOCH", "run", "salience", "salience_of_files", "salience_parts", "simulate_judgements"]

log = logging.getLogger(__name__)

SIGN_WEIGHT = 10.0
CONTRAST_WEIGHT = 1.0
# A small, far board's lettering blends into it (S of a purple board ~0.5), so the
# eye takes S >= 0.5; brick façades reach that too and are told apart by shape.
SIGN_MIN_S = 0.5
SIGN_MIN_V = 0.4
SIGN_MIN_ASPECT = 1.5  # a board is this many times wider than tall, at least
SIGN_MAX_AREA = 0.05  # a patch larger than this share of the image is a wall, not a sign
SIGN_MIN_PIXELS = 3
#: Simulated timestamps count from here (fixed, so the output is reproducible).
EPOCH = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def salience_parts(rgb: np.ndarray) -> tuple[float, float]:
    """Return ``(sign_area, contrast)`` of an ``(H, W, 3)`` uint8 image (see the module docstring)."""
    from PIL import Image

    hsv = np.asarray(Image.fromarray(rgb).convert("HSV"), dtype=np.float32) / 255.0  # (H, W, 3)
    s, v = hsv[..., 1], hsv[..., 2]
    return _sign_area((s >= SIGN_MIN_S) & (v >= SIGN_MIN_V)), float(s.std())


def _sign_area(mask: np.ndarray) -> float:
    """Return the share of the image in sign-like patches of ``mask`` (wide, not large)."""
    if not mask.any():
        return 0.0
    labels, n = ndimage.label(mask)  # 4-connected patches
    area = np.bincount(labels.ravel(), minlength=n + 1)
    boxes = ndimage.find_objects(labels)
    height = np.array([0] + [b[0].stop - b[0].start for b in boxes])
    width = np.array([0] + [b[1].stop - b[1].start for b in boxes])
    sign = (width >= SIGN_MIN_ASPECT * height) & (area <= SIGN_MAX_AREA * mask.size) & (area >= SIGN_MIN_PIXELS)
    sign[0] = False  # the background
    return float(area[sign].sum() / mask.size)


def salience(rgb: np.ndarray) -> float:
    """Return the simulated crowd's landmark salience of an image."""
    sign_area, contrast = salience_parts(rgb)
    return SIGN_WEIGHT * sign_area + CONTRAST_WEIGHT * contrast


def salience_of_files(paths: list[str]) -> dict[str, float]:
    """Return ``{path: salience}`` of each distinct image file in ``paths``."""
    uniq = sorted(set(paths))
    check_files_exist(uniq, what="served images")
    bar = tqdm(uniq, desc="salience", unit="img", leave=False, disable=quiet())
    return {p: salience(read_image_rgb(p)) for p in bar}


def _check_tasks(tasks: list[dict], panos_dirs: dict[str, Path]) -> None:
    """Raise naming (up to five) tasks that lack a field or whose region has no panos folder."""
    problems = []
    for k, t in enumerate(tasks):
        miss = [f for f in ("pair_id", "image_a", "image_b", "path_a", "path_b") if f not in t]
        if miss:
            problems.append(f"task {k + 1} lacks {miss!r}")
        elif t.get("region") not in panos_dirs:
            if len(panos_dirs) == 1:
                continue
            problems.append(f"task {k + 1} is from region {t.get('region')!r}, no --panos given for it")
        if len(problems) >= 5:
            break
    if problems:
        msg = "The tasks file is not a pairs task table: " + "; ".join(problems) + "."
        raise InputFileError(msg)


def _answer(sa: float, sb: float, cfg: CrowdConfig, rng: np.random.Generator) -> str:
    """Return one simulated worker's answer to images of salience ``sa`` and ``sb``: a, b or tie."""
    if abs(sa - sb) < cfg.tie_margin and rng.random() < cfg.tie_rate:
        return "tie"
    winner = "a" if sa >= sb else "b"
    if rng.random() < cfg.noise:
        winner = "b" if winner == "a" else "a"
    return winner


def _timestamp(seconds: float) -> str:
    """Return the ISO 8601 UTC time ``seconds`` after :data:`EPOCH`, to the millisecond, with a ``Z``."""
    return (EPOCH + dt.timedelta(seconds=seconds)).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def simulate_judgements(tasks: list[dict], panos_dirs: dict[str, Path], cfg: CrowdConfig) -> list[dict]:
    """Answer every task ``cfg.per_pair`` times; ``panos_dirs`` maps a task's region to its panos folder.

    Gold pairs (``gold`` set) are qualification questions, never tasks, so they are skipped.
    """
    tasks = [t for t in tasks if not t.get("gold")]
    _check_tasks(tasks, panos_dirs)
    only = next(iter(panos_dirs.values())) if len(panos_dirs) == 1 else None

    def where(t, side):
        base = panos_dirs.get(t.get("region"), only)
        return str(Path(base) / t[f"path_{side}"])

    sal = salience_of_files([where(t, s) for t in tasks for s in "ab"])
    rng = np.random.default_rng(cfg.seed)
    workers = [f"sim-{w + 1:02d}" for w in range(cfg.workers)]
    clock = {w: 0.0 for w in workers}
    out = []
    for t in tasks:
        sa, sb = sal[where(t, "a")], sal[where(t, "b")]
        for w in rng.choice(len(workers), size=cfg.per_pair, replace=False).tolist():
            wid = workers[w]
            winner = _answer(sa, sb, cfg, rng)
            time_s = float(np.clip(cfg.median_time_s * np.exp(0.35 * rng.standard_normal()), 1.0, 30.0))
            clock[wid] += time_s
            out.append({
                "pair_id": t["pair_id"], "image_a": t["image_a"], "image_b": t["image_b"],
                "winner": winner, "worker_id": wid, "assignment_id": f"{wid}-{t['pair_id']}",
                "time_s": round(time_s, 3), "served_left": t.get("left") or "a",
                "created_at": _timestamp(clock[wid]),
                "review": "approved", "source": "simulated",
                "region": t.get("region"), "unit": t.get("unit", "front"),
                **({"group": t["group"]} if t.get("group") is not None else {}),
            })
    return out


def run(args) -> int:
    """Run the ``simulate-rank`` stage for parsed arguments (``ranking.cli.simulate`` defines them)."""
    out = Path(args.out)
    if out.is_file() and not args.force:
        human = sum(r.get("source") != "simulated" for r in read_jsonl(out))
        if human:
            msg = (f"{str(out)!r} holds {human:,} human judgements; the simulated crowd will not overwrite "
                   "them. Write elsewhere with --out, or pass --force.")
            raise InputFileError(msg)
    tasks = read_jsonl(args.tasks)
    if not tasks:
        msg = f"{args.tasks!r} holds no tasks; sample them with `python -m pipeline pairs`."
        raise InputFileError(msg)
    regions = args.region or [region_of(p) for p in args.panos]
    if len(regions) != len(args.panos):
        msg = f"Give one --region per --panos folder; got {len(regions)} for {len(args.panos)}."
        raise ConfigError(msg)
    cfg = CrowdConfig(noise=args.noise, tie_rate=args.tie_rate, workers=args.workers,
                      per_pair=args.per_pair, seed=args.seed)
    dirs = {r: Path(p) for r, p in zip(regions, args.panos)}
    recs = simulate_judgements(tasks, dirs, cfg)
    write_jsonl(args.out, recs)
    n_tie = sum(r["winner"] == "tie" for r in recs)
    log.info("Simulated %s judgements of %s pairs by %d workers (noise %.2f, %s ties; source = simulated) -> %s",
             f"{len(recs):,}", f"{len(tasks):,}", cfg.workers, cfg.noise, f"{n_tie:,}", args.out)
    return 0
