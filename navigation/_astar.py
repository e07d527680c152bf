"""The A* kernel of ``pipeline.routes.Router`` and ``navigation.env.Graph.shortest_path``, compiled with numba.

Kept in its own module so that numba is imported only when routes are planned,
and so numba can cache the compiled kernel on disk (``cache=True``).
"""

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def astar(indptr, indices, weights, lat_r, lon_r, coslat, src, dst, g, parent, stamp, closed, tag):
    # A binary heap of (f, node) in two parallel arrays; lazy deletion of stale entries.
    # `stamp`/`closed` hold the query tag so the O(N) arrays are never cleared.
    n_heap_cap = indices.shape[0] + 16
    hf = np.empty(n_heap_cap, dtype=np.float64)
    hn = np.empty(n_heap_cap, dtype=np.int64)
    size = 0
    lat_t = lat_r[dst]
    lon_t = lon_r[dst]
    cos_t = coslat[dst]
    g[src] = 0.0
    parent[src] = -1
    stamp[src] = tag
    hf[0] = 0.0
    hn[0] = src
    size = 1
    while size > 0:
        node = hn[0]
        size -= 1
        if size > 0:
            # sift down the last element from the root
            lf = hf[size]
            ln = hn[size]
            i = 0
            while True:
                c = 2 * i + 1
                if c >= size:
                    break
                if c + 1 < size and hf[c + 1] < hf[c]:
                    c += 1
                if hf[c] < lf:
                    hf[i] = hf[c]
                    hn[i] = hn[c]
                    i = c
                else:
                    break
            hf[i] = lf
            hn[i] = ln
        if closed[node] == tag:
            continue
        closed[node] = tag
        if node == dst:
            return g[dst]
        gn = g[node]
        for k in range(indptr[node], indptr[node + 1]):
            nb = indices[k]
            if closed[nb] == tag:
                continue
            ng = gn + weights[k]
            if stamp[nb] != tag or ng < g[nb]:
                stamp[nb] = tag
                g[nb] = ng
                parent[nb] = node
                # haversine heuristic to the target (metres)
                dlat = lat_t - lat_r[nb]
                dlon = lon_t - lon_r[nb]
                a = np.sin(dlat * 0.5) ** 2 + coslat[nb] * cos_t * np.sin(dlon * 0.5) ** 2
                if a > 1.0:
                    a = 1.0
                h = 2.0 * 6371008.8 * np.arcsin(np.sqrt(a))
                # sift up
                i = size
                size += 1
                fv = ng + h * 0.999999  # a hair below the true distance: rounding never overestimates
                while i > 0:
                    p = (i - 1) // 2
                    if hf[p] > fv:
                        hf[i] = hf[p]
                        hn[i] = hn[p]
                        i = p
                    else:
                        break
                hf[i] = fv
                hn[i] = nb
    return -1.0
