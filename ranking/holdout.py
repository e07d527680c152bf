"""The held-out views of the ranker: whole city blocks, so no held-out view has a near-twin in training.

With ``[ranker] split = "view"`` the ranker is scored on pairs whose two views
both lie in held-out blocks, and trained only on pairs whose two views both lie
in the other blocks; a pair across the line is neither. A split by pair (``split =
"pair"``) holds out pairs but not views: once each view is judged in several
pairs, a held-out pair's two views have been ranked against others in training,
and the figure measures how well the training pairs were fitted rather than how
well a new view is scored. Whole blocks rather than single views, because
neighbouring views look alike (the pair sampler treats views within
``min_distance_m``, 30 m, as near-duplicates).

A block is a ``block_m`` x ``block_m`` cell of an equirectangular grid fixed on
the Earth (each view's cell depends on its own position only). The cells are
ordered by a seeded hash, and held out in that order until ``fraction`` of the
views are: the share is met whatever the block sizes, and another seed draws
other blocks. The pair sampler (``ranking.pairs``) draws its pairs within each
side with the same function, so no pair it asks the crowd for is wasted.

Numpy only, so both stages import it cheaply.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from core.errors import ConfigError
from core.geo import EARTH_RADIUS_M

__all__ = ["Holdout", "held_out_views"]

_M_PER_DEG = np.radians(1.0) * EARTH_RADIUS_M


@dataclass(frozen=True)
class Holdout:
    """Which views are held out: ``fraction`` of them, in seeded blocks of ``block_m`` metres."""

    fraction: float
    seed: int = 0
    block_m: float = 100.0

    def __post_init__(self):
        problems = []
        if not 0 < self.fraction < 1:
            problems.append(f"the held-out share must be in (0, 1), got {self.fraction!r}")
        if not self.block_m > 0:
            problems.append(f"split_block_m must be positive, got {self.block_m!r}")
        if problems:
            msg = "ranker split: " + "; ".join(problems) + "."
            raise ConfigError(msg)

    @classmethod
    def of(cls, train_cfg) -> "Holdout | None":
        """Return the held-out views a :class:`ranking.config.TrainConfig` asks for, or None (split by pair)."""
        if train_cfg.split != "view" or train_cfg.val_fraction <= 0:
            return None
        return cls(train_cfg.val_fraction, train_cfg.seed, train_cfg.split_block_m)


def _cells(lat: np.ndarray, lon: np.ndarray, block_m: float) -> np.ndarray:
    """Return each point's ``(row, column)`` grid cell, an int64 ``(N, 2)`` array."""
    y = lat * _M_PER_DEG
    x = lon * _M_PER_DEG * np.cos(np.radians(lat))
    return np.stack([np.floor(y / block_m), np.floor(x / block_m)], axis=1).astype(np.int64)


def _cell_order(cells: np.ndarray, seed: int) -> np.ndarray:
    """Return a seeded, reproducible sort key per cell (a hash, not numpy's RNG: stable across versions)."""
    keys = [hashlib.blake2b(f"{seed}:{r}:{c}".encode(), digest_size=8).digest() for r, c in cells.tolist()]
    return np.array([int.from_bytes(k, "big") for k in keys], dtype=np.uint64)


def held_out_views(lat, lon, holdout: Holdout, *, what: str = "the panos index") -> np.ndarray:
    """Return a bool mask of the held-out views among points ``lat``/``lon`` (degrees).

    Raise when one side would be empty: too few views, or blocks so large that
    one holds more than the held-out share allows.
    """
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    n = len(lat)
    if n < 2:
        msg = f"{what} has {n} view(s); a held-out split by view needs at least two."
        raise ConfigError(msg)
    cells, inverse, counts = np.unique(_cells(lat, lon, holdout.block_m), axis=0, return_inverse=True,
                                       return_counts=True)
    order = np.argsort(_cell_order(cells, holdout.seed), kind="stable")
    before = np.concatenate([[0], np.cumsum(counts[order])[:-1]])  # views held out before each cell
    take = np.zeros(len(cells), dtype=bool)
    take[order] = before < holdout.fraction * n
    mask = take[inverse.reshape(-1)]
    n_val = int(mask.sum())
    if n_val == 0 or n_val == n:
        msg = (f"{what}: {n:,} views in {len(cells):,} blocks of {holdout.block_m:g} m leave "
               f"{'no' if n_val == 0 else 'every'} view held out; lower [ranker] split_block_m "
               f"or use split = \"pair\".")
        raise ConfigError(msg)
    return mask
