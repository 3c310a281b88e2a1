"""Shortest paths on the visibility graph: Dijkstra with a binary heap (report §4.2).

The report labels every node with a temporary distance (infinite at first), repeatedly
fixes the node with the smallest label and relaxes its neighbours, and stops when the
end point's label is fixed (§4.2, fig. 4.3, table 4.1). The labels here live in a heap
(``heapq``) with lazy deletion; a node's neighbours are relaxed in one vectorized step
over its row of the graph's compressed adjacency, so the Python loop runs over search
steps only.
"""

from __future__ import annotations

import heapq

import numpy as np

from shovel.config.errors import NoPath
from shovel.planning.coarse.visibility import VisibilityGraph


def dijkstra(graph: VisibilityGraph, source: int, target: int) -> tuple[list[int], float]:
    """Shortest path from ``source`` to ``target`` (§4.2).

    Parameters
    ----------
    graph : the visibility graph (pruned or not).
    source, target : node indices.

    Returns
    -------
    path : node indices from ``source`` to ``target``.
    length : the sum of the edge lengths along ``path``.

    Raises
    ------
    NoPath
        If ``target`` cannot be reached from ``source``.
    """
    adj = graph.neighbours()
    n = graph.n_nodes
    dist = np.full(n, np.inf)
    pred = np.full(n, -1, dtype=np.int64)
    fixed = np.zeros(n, dtype=bool)
    dist[source] = 0.0
    heap: list[tuple[float, int]] = [(0.0, source)]
    while heap:
        du, u = heapq.heappop(heap)
        if fixed[u]:
            continue
        fixed[u] = True
        if u == target:
            break
        nbr, w = adj.of(u)
        cand = du + w
        better = cand < dist[nbr]
        better &= ~fixed[nbr]
        if better.any():
            nb, cb = nbr[better], cand[better]
            dist[nb] = cb
            pred[nb] = u
            for dv, v in zip(cb.tolist(), nb.tolist(), strict=True):
                heapq.heappush(heap, (dv, v))
    if not fixed[target]:
        raise NoPath(f"no collision-free route joins node {source} to node {target}")
    path = [int(target)]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    path.reverse()
    return path, float(dist[target])
