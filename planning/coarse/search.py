"""Shortest paths on the visibility graph: Dijkstra with a binary heap (report §4.2).

The report labels every node with a temporary distance (infinite at first), repeatedly
fixes the node with the smallest label and relaxes its neighbours, and stops when the
end point's label is fixed (§4.2, fig. 4.3, table 4.1). The labels here live in a heap
(``heapq``) with lazy deletion; a node's neighbours are relaxed in one vectorized step
over its row of the graph's compressed adjacency, so the Python loop runs over search
steps only.

The loop is :func:`label_setting`, written once: :func:`dijkstra` relaxes a node's
neighbours by the edge lengths, and the modified reverse Dijkstra of §4.4 in a 3D field
(:func:`~shovel.planning.coarse.turning3d.turning_dijkstra_3d`) by the lengths of the
smooth route through a feasible turn.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shovel.config.errors import NoPath
from shovel.planning.coarse.visibility import VisibilityGraph


@dataclass
class Labels:
    """The labels of a search: ``dist`` (the temporary or fixed distance of each node,
    infinite at first), ``pred`` (the node it was last relaxed from, -1 for none) and
    ``fixed`` (whether its label is final)."""

    dist: np.ndarray
    pred: np.ndarray
    fixed: np.ndarray


#: ``relax(u, du, labels) -> (neighbours, offers, accepted)``: the labels node ``u``
#: (fixed at ``du``) offers its neighbours, and an optional callback told which of the
#: offers improved a label (a boolean mask over ``neighbours``).
Relax = Callable[[int, float, Labels],
                 tuple[np.ndarray, np.ndarray, Callable[[np.ndarray], None] | None]]


def label_setting(n_nodes: int, source: int, target: int, relax: Relax) -> Labels:
    """Dijkstra's label-setting loop (§4.2, fig. 4.3; the search of §4.4 step 3-8).

    Fixes, from ``source``, the unfixed node of smallest label, lets ``relax`` offer
    labels to its neighbours and keeps every offer below the neighbour's label (unless
    that one is fixed), until ``target`` is fixed or nothing is left. Ties keep the
    earlier label. Returns the :class:`Labels`; ``fixed[target]`` says whether the target
    was reached.
    """
    labels = Labels(dist=np.full(n_nodes, np.inf), pred=np.full(n_nodes, -1, dtype=np.int64),
                    fixed=np.zeros(n_nodes, dtype=bool))
    dist, pred, fixed = labels.dist, labels.pred, labels.fixed
    dist[source] = 0.0
    heap: list[tuple[float, int]] = [(0.0, source)]
    while heap:
        du, u = heapq.heappop(heap)
        if fixed[u]:
            continue
        fixed[u] = True
        if u == target:
            break
        nbr, cand, accepted = relax(u, du, labels)
        better = cand < dist[nbr]
        better &= ~fixed[nbr]
        if better.any():
            nb, cb = nbr[better], cand[better]
            dist[nb] = cb
            pred[nb] = u
            if accepted is not None:
                accepted(better)
            for dv, v in zip(cb.tolist(), nb.tolist(), strict=True):
                heapq.heappush(heap, (dv, v))
    return labels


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

    def relax(u: int, du: float, labels: Labels) -> tuple[np.ndarray, np.ndarray, None]:
        nbr, w = adj.of(u)
        return nbr, du + w, None

    labels = label_setting(graph.n_nodes, source, target, relax)
    if not labels.fixed[target]:
        raise NoPath(f"no collision-free route joins node {source} to node {target}")
    path = [int(target)]
    while path[-1] != source:
        path.append(int(labels.pred[path[-1]]))
    path.reverse()
    return path, float(labels.dist[target])
