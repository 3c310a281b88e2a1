"""The coarse planner in a 3D field: the shovel's swing, crowd and hoist at once.

Beyond the report (§8). :func:`plan_3d` is what :func:`~shovel.planning.coarse.planner.plan`
runs for a field of ``dim == 3``: grow the boxes by the margin (§6, fig. 6.1), check the
start and the goal (fig. 4.7), build the 3D visibility graph over corners and edge
points (:mod:`.visibility3d`), and run Dijkstra (§4.2) — or, with a turning limit, the
modified reverse Dijkstra with turning ellipsoids (:mod:`.turning3d`, §4.3-4.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from shovel.config.errors import InvalidField, NoPath
from shovel.planning.coarse.field import Field, check_endpoints
from shovel.planning.coarse.planner import (
    Plan,
    _drop_repeats,
    _fmt,
    line_segments,
    polyline_length,
    resolve_endpoints,
)
from shovel.planning.coarse.search import dijkstra
from shovel.planning.coarse.turning3d import turn_shape_3d, turning_dijkstra_3d
from shovel.planning.coarse.visibility import VisibilityGraph, _divided, _power_of_two_scale
from shovel.planning.coarse.visibility3d import Nodes3D, check_spacing, visibility_graph_3d


@dataclass
class Plan3D(Plan):
    """A :class:`~shovel.planning.coarse.planner.Plan` in a 3D field, with the edge spacing.

    Attributes (beyond those of ``Plan``)
    ----------
    edge_spacing : the longest piece ``h`` a box edge was cut into; a shortest route with
        ``k`` bends inside edges is over-estimated by at most ``k h`` (:mod:`.visibility3d`).
    edge_spacing_rule : the spacing rule in words.
    edge_nodes : nodes inside box edges (not corners).
    bends_on_edges : the route's waypoints that lie inside box edges.
    """

    edge_spacing: float = math.inf
    edge_spacing_rule: str = ""
    edge_nodes: int = 0
    bends_on_edges: int = 0

    def to_json(self) -> dict:
        out = super().to_json()
        out["dim"] = 3
        out["edge_spacing"] = float(self.edge_spacing) if math.isfinite(self.edge_spacing) \
            else None
        out["edge_spacing_rule"] = self.edge_spacing_rule
        out["edge_nodes"] = int(self.edge_nodes)
        out["bends_on_edges"] = int(self.bends_on_edges)
        return out


def plan_3d(field: Field, start: Any = None, goal: Any = None, margin: float = 0.0,
            radius: float = 0.0, turn: str = "circle", axis_limits: Any = None,
            keep_unpruned: bool = False, count_unpruned: bool = True, prune: bool = True,
            eps: float | None = None, edge_spacing: float | None = None,
            **kw: Any) -> Plan3D:
    """Plan the shortest collision-free route through a 3D field (report §4 in 3D, §8).

    Parameters
    ----------
    field : a 3D obstacle field (as loaded; the margin is applied here).
    start, goal : (3,) points; default the field's own.
    margin : grow every box by this much on each side (§6, fig. 6.1).
    radius, turn, axis_limits : the turning limit: a sphere of ``radius`` (``turn=
        "circle"``) or the ellipsoid of the three axes' stopping distances (``turn=
        "ellipse"``, ``axis_limits`` = ``(v1, a1, v2, a2, v3, a3)`` or the semi-axes
        ``(s1, s2, s3)``) — see :mod:`.turning3d`.
    keep_unpruned, count_unpruned, prune, eps : as for the 2D planner.
    edge_spacing : the spacing ``h`` of the points along the box edges (default: every
        edge in :data:`~shovel.planning.coarse.visibility3d.DEFAULT_PIECES` pieces; ``inf``:
        corners only).

    Raises
    ------
    InvalidField, OutOfBounds, StartInObstacle, GoalInObstacle, NoPath
    """
    if kw:
        raise TypeError(f"plan() got unexpected keyword argument(s) {', '.join(sorted(kw))}")
    radius = float(radius)
    if not np.isfinite(radius) or radius < 0:
        raise InvalidField(f"{field.source}: radius must be a finite number >= 0, "
                           f"got {radius}")
    shape = turn_shape_3d(radius, turn, axis_limits)     # None: straight lines only
    grown = field.grown(margin)
    grown, s, g = resolve_endpoints(grown, start, goal)
    if grown.dim != 3:
        raise InvalidField(f"{field.source}: expected a 3D field, got {grown.dim}D")
    check_endpoints(grown, s, g)
    spacing = check_spacing(edge_spacing, grown)
    # work on the field divided by a power of two near its size: exact, so every equality
    # the segment test relies on survives, and no square over- or underflows
    scale = _power_of_two_scale(grown, s, g)
    graph, nodes = visibility_graph_3d(
        _divided(grown, scale), s / scale, g / scale,
        spacing=None if spacing is None else spacing / scale, prune=prune,
        eps=None if eps is None else eps / scale, keep_unpruned=keep_unpruned,
        count_unpruned=count_unpruned)
    graph, nodes = _times(graph, nodes, scale)
    edges_pruned = graph.edges_unpruned - graph.edges.shape[0] \
        if graph.edges_unpruned >= 0 and prune else (0 if not prune else -1)
    common = dict(nodes=graph.n_nodes, edges=graph.edges_unpruned,
                  edges_pruned=edges_pruned, graph=graph, field=grown,
                  edge_spacing=nodes.spacing, edge_spacing_rule=nodes.describe(),
                  edge_nodes=int(nodes.on_edge.sum()))
    if shape is not None:
        route = turning_dijkstra_3d(graph, grown, shape)
        return Plan3D(waypoints=merge_straight(route.waypoints), length=route.length,
                      segments=route.segments, smooth_length=route.smooth_length,
                      radius=radius, turning=route,
                      bends_on_edges=_bends_on_edges(route.nodes, nodes), **common)
    try:
        path, _ = dijkstra(graph, graph.start, graph.goal)
    except NoPath:
        grown_note = f" with the obstacles grown by {grown.margin:g}" if grown.margin else ""
        raise NoPath(f"{field.source}: no collision-free route from {_fmt(s)} to "
                     f"{_fmt(g)}{grown_note} through the 3D graph ({nodes.describe()}; a "
                     f"finer --edge-spacing may find one)") from None
    waypoints = merge_straight(_drop_repeats(graph.points[path]))
    length = polyline_length(waypoints)
    return Plan3D(waypoints=waypoints, length=length, segments=line_segments(waypoints),
                  smooth_length=length, bends_on_edges=_bends_on_edges(path, nodes),
                  **common)


def _times(graph: VisibilityGraph, nodes: Nodes3D,
           scale: float) -> tuple[VisibilityGraph, Nodes3D]:
    """The graph and nodes of the divided field back in field units (exact: a power of 2)."""
    if scale == 1.0:
        return graph, nodes
    graph = replace(graph, points=graph.points * scale, lengths=graph.lengths * scale,
                    _adjacency=None)
    nodes = replace(nodes, points=nodes.points * scale, spacing=nodes.spacing * scale,
                    requested=None if nodes.requested is None else nodes.requested * scale)
    return graph, nodes


def _bends_on_edges(path: list[int], nodes: Nodes3D) -> int:
    """How many of the route's nodes lie inside box edges (where it does not go straight
    on: a route along an edge passes its points without bending)."""
    pts = nodes.points[path]
    bends = 0
    for k in range(1, len(path) - 1):
        if nodes.on_edge[path[k]] and not _straight(pts[k - 1], pts[k], pts[k + 1]):
            bends += 1
    return bends


def _straight(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> bool:
    u, v = b - a, c - b
    nu, nv = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    if nu == 0 or nv == 0:
        return True
    return bool(np.linalg.norm(np.cross(u, v)) <= 1e-12 * nu * nv and np.dot(u, v) > 0)


def merge_straight(waypoints: np.ndarray) -> np.ndarray:
    """Drop the waypoints where the route goes straight on (a route running along a box
    edge passes the points on it): the same polyline with its bends only."""
    keep = [0]
    for k in range(1, len(waypoints) - 1):
        if not _straight(waypoints[keep[-1]], waypoints[k], waypoints[k + 1]):
            keep.append(k)
    keep.append(len(waypoints) - 1)
    return waypoints[keep]
