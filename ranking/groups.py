"""Draw preference pairs within a pool of views, in groups or one by one (``ranking.pairs`` calls these).

**Groups** (``[pairs] group_size = k``): each round shuffles the pool and cuts it
into groups of ``k`` views; every admissible pair within a group that was not
drawn before becomes a task, tagged with its group. Rounds repeat until ``n``
pairs are drawn (the last group may be cut short). A view is then judged against
``k - 1`` others per round, and the trainer scores each view of a group once per
step for all of its pairs, where independent pairs cost two forward passes per
pair: for the same CNN time it learns from ``(k - 1) / 2`` times as many
judgements per image scored. Which two images are compared stays random (the
groups are a fresh random partition each round), as in the paper's pairwise
set-up.

**One by one**: ``n`` distinct admissible pairs drawn uniformly, exactly when the
pool is small enough to enumerate its pairs.

``admissible(i, j)`` is the caller's near-duplicate test (``ranking.pairs``): a
bool mask over row arrays ``i < j``. Everything is seeded by the caller's
generator, so the tasks are reproducible.
"""

from __future__ import annotations

import math

import numpy as np

from ._errors import TooFewImagesError

__all__ = ["grouped_pairs", "independent_pairs"]

#: Up to this many views a pool's admissible pairs are enumerated exactly (as ``ranking.pairs`` does).
EXACT_MAX = 3000


def independent_pairs(pool: np.ndarray, n_pairs: int, admissible, rng: np.random.Generator, *,
                      what: str) -> tuple[np.ndarray, np.ndarray]:
    """Return ``n_pairs`` distinct admissible (i, j) row pairs of ``pool``, uniformly drawn; raise when too few."""
    pool = np.asarray(pool, dtype=np.int64)
    if len(pool) <= EXACT_MAX:
        a, b = np.triu_indices(len(pool), k=1)
        i, j = pool[a], pool[b]
        ok = admissible(np.minimum(i, j), np.maximum(i, j))
        n_ok = int(ok.sum())
        if n_ok < n_pairs:
            msg = (f"{what}: {len(pool):,} views make only {n_ok:,} admissible pairs, fewer than the "
                   f"{n_pairs:,} asked; lower [pairs] n or add views.")
            raise TooFewImagesError(msg)
        pick = rng.choice(n_ok, size=n_pairs, replace=False)
        return i[ok][pick], j[ok][pick]
    seen: set[int] = set()
    out_i, out_j = [], []
    tries, max_tries = 0, 50 * n_pairs + 10_000
    while len(out_i) < n_pairs and tries < max_tries:
        m = 2 * (n_pairs - len(out_i)) + 64
        x, y = rng.choice(pool, m), rng.choice(pool, m)
        tries += m
        lo, hi = np.minimum(x, y), np.maximum(x, y)
        keep = lo != hi
        lo, hi = lo[keep], hi[keep]
        ok = admissible(lo, hi)
        for p, q in zip(lo[ok].tolist(), hi[ok].tolist()):
            key = p * (1 << 32) + q
            if key not in seen and len(out_i) < n_pairs:
                seen.add(key)
                out_i.append(p)
                out_j.append(q)
    if len(out_i) < n_pairs:
        msg = (f"{what}: found only {len(out_i):,} admissible pairs among {len(pool):,} views after "
               f"{tries:,} draws, fewer than the {n_pairs:,} asked; lower [pairs] n or add views.")
        raise TooFewImagesError(msg)
    return np.asarray(out_i, dtype=np.int64), np.asarray(out_j, dtype=np.int64)


def grouped_pairs(pool: np.ndarray, n_pairs: int, group_size: int, admissible, rng: np.random.Generator, *,
                  what: str, first_group: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``n_pairs`` distinct admissible (i, j) row pairs of ``pool`` drawn in groups, and each pair's group.

    Groups are numbered from ``first_group``. Raise when the rounds stop finding new pairs.
    """
    pool = np.asarray(pool, dtype=np.int64)
    m = len(pool)
    if m < 2:
        msg = f"{what}: {m} view(s) make no pair; lower [pairs] n or add views."
        raise TooFewImagesError(msg)
    k = min(group_size, m)
    per_round = (m // k) * k * (k - 1) // 2 + (m % k) * (m % k - 1) // 2
    max_rounds = 10 + 3 * math.ceil(n_pairs / max(per_round, 1))
    seen: set[int] = set()
    out_i, out_j, out_g = [], [], []
    group, rounds = first_group, 0
    a, b = np.triu_indices(k, k=1)
    while len(out_i) < n_pairs and rounds < max_rounds:
        perm = rng.permutation(pool)
        for s in range(0, m - 1, k):
            members = perm[s:s + k]
            if len(members) == k:
                x, y = members[a], members[b]
            else:  # the round's last, smaller group
                c, d = np.triu_indices(len(members), k=1)
                x, y = members[c], members[d]
            lo, hi = np.minimum(x, y), np.maximum(x, y)
            ok = admissible(lo, hi)
            for p, q in zip(lo[ok].tolist(), hi[ok].tolist()):
                key = p * (1 << 32) + q
                if key not in seen:
                    seen.add(key)
                    out_i.append(p)
                    out_j.append(q)
                    out_g.append(group)
            group += 1
            if len(out_i) >= n_pairs:
                break
        rounds += 1
    if len(out_i) < n_pairs:
        msg = (f"{what}: found only {len(out_i):,} admissible pairs in groups of {k} among {m:,} views after "
               f"{rounds:,} rounds, fewer than the {n_pairs:,} asked; lower [pairs] n or add views.")
        raise TooFewImagesError(msg)
    cut = slice(0, n_pairs)
    return (np.asarray(out_i[cut], dtype=np.int64), np.asarray(out_j[cut], dtype=np.int64),
            np.asarray(out_g[cut], dtype=np.int64))
