"""Compiled (numba) minimum spanning tree + tree path lengths for signature._shape_function.

    tree_paths(graph, src, dst) -> (tree_weights [E], lengths [P])

The same result as scipy's `minimum_spanning_tree(graph)` followed by
`shortest_path(tree, method="D", directed=False)[src, dst]`, bit for bit, without scipy's
per-call validation and sparse conversions (~1.5 ms per call against a few microseconds):

- Edges are the nonzero, finite entries of the dense `graph`, in row-major order (what
  scipy's dense -> CSR conversion gives); Kruskal visits them in a stable sort by weight (scipy
  >= 1.11 sorts with kind="stable"), so ties are broken by row-major position exactly as there.
  Which union-find is used does not change the edges chosen.
- `tree_weights` are the chosen edges' weights in row-major order: the CSR `data` of scipy's
  tree, so `np.sum(tree_weights)` is `tree.sum()` (same array, same pairwise summation).
- On a tree the path between two points is unique and Dijkstra's distance is the sum of its
  edge weights accumulated from the source outwards; the walk from each source here adds them
  in that order. Points in another component get inf (as scipy).

Selection follows _kernels.enabled() (MOCAP_RETRIEVAL_KERNELS); the scipy path stays the
numpy path. Cached like _kernels (its cache locator covers every module of this folder).
"""

from __future__ import annotations

import numpy as np

from . import _kernels

__all__ = ["tree_paths"]

if _kernels.available():
    _jit = _kernels._jit

    @_jit
    def _tree_paths_nb(graph, src, dst, tree_w, lengths):  # pragma: no cover - compiled
        n = graph.shape[0]
        m = 0
        for i in range(n):  # row-major edge list, as scipy's CSR of the dense graph
            for j in range(n):
                w = graph[i, j]
                if w != 0.0 and np.isfinite(w):
                    m += 1
        eu = np.empty(m, np.int64)
        ev = np.empty(m, np.int64)
        ew = np.empty(m, np.float64)
        k = 0
        for i in range(n):
            for j in range(n):
                w = graph[i, j]
                if w != 0.0 and np.isfinite(w):
                    eu[k] = i
                    ev[k] = j
                    ew[k] = w
                    k += 1
        order = np.argsort(ew, kind="mergesort")  # stable: equal weights keep row-major order
        parent = np.arange(n)
        keep = np.zeros(m, np.bool_)
        chosen = 0
        for t in range(m):
            if chosen == n - 1:
                break
            e = order[t]
            a = eu[e]
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            b = ev[e]
            while parent[b] != b:
                parent[b] = parent[parent[b]]
                b = parent[b]
            if a != b:
                parent[b] = a
                keep[e] = True
                chosen += 1
        # The tree as adjacency lists (both directions), and its weights in row-major order.
        deg = np.zeros(n + 1, np.int64)
        c = 0
        for e in range(m):
            if keep[e]:
                tree_w[c] = ew[e]
                c += 1
                deg[eu[e] + 1] += 1
                deg[ev[e] + 1] += 1
        for i in range(n):
            deg[i + 1] += deg[i]
        nbr = np.empty(2 * c, np.int64)
        nw = np.empty(2 * c, np.float64)
        fill = deg[:n].copy()
        for e in range(m):
            if keep[e]:
                u, v = eu[e], ev[e]
                nbr[fill[u]] = v
                nw[fill[u]] = ew[e]
                fill[u] += 1
                nbr[fill[v]] = u
                nw[fill[v]] = ew[e]
                fill[v] += 1
        # Distances from each source that some pair starts at, accumulated outwards.
        dist = np.empty(n, np.float64)
        seen = np.empty(n, np.bool_)
        stack = np.empty(n, np.int64)
        last_src = -1
        for p in range(src.shape[0]):
            s = src[p]
            if s != last_src:
                dist[:] = np.inf
                seen[:] = False
                dist[s] = 0.0
                seen[s] = True
                top = 0
                stack[top] = s
                top += 1
                while top > 0:
                    top -= 1
                    u = stack[top]
                    for q in range(deg[u], deg[u + 1]):
                        v = nbr[q]
                        if not seen[v]:
                            seen[v] = True
                            dist[v] = dist[u] + nw[q]
                            stack[top] = v
                            top += 1
                last_src = s
            lengths[p] = dist[dst[p]]
        return c


def tree_paths(graph: np.ndarray, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(weights of the minimum spanning tree's edges in row-major order, tree path length from
    src[k] to dst[k] for every k) of the dense float64 graph (see the module docstring).

    Args:
        graph: float64 [N, N]; nonzero finite entries are the (undirected) edges.
        src: int [P] path start points.
        dst: int [P] path end points.
    """
    n = graph.shape[0]
    tree_w = np.empty(max(n - 1, 0))
    lengths = np.empty(len(src))
    c = _tree_paths_nb(np.ascontiguousarray(graph, dtype=np.float64), np.ascontiguousarray(src, dtype=np.int64),
                       np.ascontiguousarray(dst, dtype=np.int64), tree_w, lengths)
    return tree_w[:c], lengths
