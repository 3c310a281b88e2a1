"""The coarse planner: obstacle field, start and goal in, the shortest route out (§4.1-4.2, §4.6).

``plan()`` grows the obstacles by the margin (§6, fig. 6.1), checks the start and the
goal (fig. 4.7), builds the pruned visibility graph (§4.1) and runs Dijkstra (§4.2) — or,
with a turning limit, the modified reverse Dijkstra (§4.3-4.5). The route is the polyline
of the visited corners; its reported length is that polyline's length. Every failure is a
typed :class:`~shovel.config.errors.PlanningError` with one of the contract's codes.

One planner for both dimensions: a 3D field (beyond the report, §8) takes the same steps
with the space's pieces (:mod:`.space`), and its result is a
:class:`~shovel.planning.coarse.planner3d.Plan3D`.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import Any

import numpy as np

from shovel.config.errors import InvalidField, NoPath
from shovel.planning.coarse.field import Field, check_endpoints, check_radius
from shovel.planning.coarse.search import dijkstra
from shovel.planning.coarse.space import space_of
from shovel.planning.coarse.turning import turn_shape
from shovel.planning.coarse.visibility import Progress, VisibilityGraph, visibility_graph


@dataclass
class Plan:
    """A planned route (the coarse reference of §4.6).

    Attributes
    ----------
    waypoints : (K, dim) start, the corners visited, goal.
    length : length of the waypoint polyline (field units).
    nodes : nodes of the visibility graph (corners kept, start and goal).
    edges : edges of the visibility graph before pruning (fig. 4.1a); -1 if not counted.
    edges_pruned : edges removed by pruning (fig. 4.1b keeps ``edges - edges_pruned``).
    graph : the graph searched.
    field : the field as planned (grown by the margin).
    segments : the route as docs/reference.md segments (``line`` only without a turning radius).
    smooth_length : length along ``segments`` (equal to ``length`` for radius 0).
    """

    waypoints: np.ndarray
    length: float
    nodes: int
    edges: int
    edges_pruned: int
    graph: VisibilityGraph
    field: Field
    segments: list[dict] = dc_field(default_factory=list)
    smooth_length: float = 0.0
    radius: float = 0.0
    turning: Any = None     # the TurningRoute (shape, statistics) with turning limits

    def to_json(self) -> dict:
        """The ``shovel plan --json`` success object (docs/reference.md)."""
        return {"ok": True, "length": float(self.length),
                "waypoints": self.waypoints.tolist(),
                "nodes": int(self.nodes), "edges": int(self.edges),
                "edges_pruned": int(self.edges_pruned),
                "margin": float(self.field.margin), "radius": float(self.radius),
                "smooth_length": float(self.smooth_length),
                "segments": self.segments,
                **({"turn": self.turning.shape.to_json()} if self.turning else {})}

    # what a plan in space does differently (planner3d.Plan3D overrides these)

    @staticmethod
    def bends(waypoints: np.ndarray) -> np.ndarray:
        """The route's waypoints as reported (in the plane every corner visited is one)."""
        return waypoints

    @staticmethod
    def refine(waypoints: np.ndarray, field: Field, graph: VisibilityGraph) -> np.ndarray:
        """The graph route's bends improved off the graph (in the plane, where routes bend
        only at corners, they are already exact)."""
        return waypoints

    @staticmethod
    def no_route_hint(graph: VisibilityGraph) -> str:
        """What to add to the message when the graph joins no route."""
        return ""

    @classmethod
    def found(cls, route_nodes: list[int], graph_length: float = 0.0,
              **fields: Any) -> Plan:
        """The plan of a route through ``route_nodes`` of ``fields["graph"]``
        (``graph_length``: the route's length through the graph's nodes, before
        :meth:`refine`)."""
        return cls(**fields)


def polyline_length(points: np.ndarray) -> float:
    """Sum of the segment lengths of a polyline (K, d).

    Computed on the differences divided by a power of two near their largest magnitude
    (exact), so that tiny or huge coordinates neither underflow nor overflow."""
    d = np.diff(np.asarray(points, dtype=float), axis=0)
    m = float(np.max(np.abs(d))) if d.size else 0.0
    if m == 0.0:
        return 0.0
    scale = float(np.ldexp(1.0, int(np.frexp(m)[1])))
    return float(np.sum(np.linalg.norm(d / scale, axis=1)) * scale)


def line_segments(waypoints: np.ndarray) -> list[dict]:
    """The route as ``line`` segments (docs/reference.md)."""
    return [{"type": "line", "from": a.tolist(), "to": b.tolist()}
            for a, b in zip(waypoints[:-1], waypoints[1:], strict=True)]


def resolve_endpoints(field: Field, start: Any = None,
                      goal: Any = None) -> tuple[Field, np.ndarray, np.ndarray]:
    """The field with the requested start and goal (defaults: the field's own), validated
    as numbers; raises :class:`InvalidField` when neither gives one."""
    f = field.with_endpoints(start, goal)
    for what, p in (("start", f.start), ("goal", f.goal)):
        if p is None:
            raise InvalidField(f"{f.source}: the field has no {what}; give one "
                               f"(--{what} X Y)")
    return f, f.start, f.goal


def plan(field: Field, start: Any = None, goal: Any = None, margin: float = 0.0,
         radius: float = 0.0, turn: str = "circle", axis_limits: Any = None,
         keep_unpruned: bool = False, count_unpruned: bool = True,
         prune: bool = True, eps: float | None = None, edge_spacing: float | None = None,
         slide: bool = True, progress: Progress | None = None, **kw: Any) -> Plan:
    """Plan the shortest collision-free route from ``start`` to ``goal`` (§4.1-4.2).

    Parameters
    ----------
    field : the obstacle field (as loaded; the margin is applied here), 2D or 3D.
    start, goal : (dim,) points; default the field's own.
    margin : grow every obstacle by this much on each side (§6, fig. 6.1).
    radius, turn, axis_limits : the turning limits of §4.3-4.5: a turning circle of
        ``radius`` (0: none), or ``turn="ellipse"`` with ``axis_limits`` = (vx, ax, vy, ay)
        (in 3D six numbers, or the semi-axes; see
        :func:`~shovel.planning.coarse.turning.turn_shape`); then the route is the one the
        modified reverse Dijkstra finds (:func:`~shovel.planning.coarse.turning.turning_dijkstra`,
        in 3D :func:`~shovel.planning.coarse.turning3d.turning_dijkstra_3d`).
    keep_unpruned : keep the graph before pruning in ``plan.graph.unpruned`` (plots).
    count_unpruned : count the graph before pruning exactly (``Plan.edges``); False
        skips the pairs pruning removes anyway (faster; ``edges`` is then -1).
    prune, eps : see :func:`~shovel.planning.coarse.visibility.visibility_graph`.
    edge_spacing : 3D fields: the spacing ``h`` of the points along the box edges
        (default: every edge in
        :data:`~shovel.planning.coarse.visibility3d.DEFAULT_PIECES` pieces; ``inf``:
        corners only). Unused in the plane, where routes bend only at corners.
    slide : 3D fields without a turning limit: slide the route's bends along their box
        edges to the shortest route of its edge sequence
        (:mod:`~shovel.planning.coarse.slide3d`); False keeps the graph's bends.
    progress : called ``progress(phase, fraction)`` as the plan goes: the visibility
        graph's fraction of node pairs done, then the search (and the turning search) at 0 and 1
        (for long plans, shown by the CLI).

    Raises
    ------
    InvalidField, OutOfBounds, StartInObstacle, GoalInObstacle, NoPath
    """
    if kw:
        raise TypeError(f"plan() got unexpected keyword argument(s) {', '.join(sorted(kw))}")
    space = space_of(field.dim)
    if isinstance(radius, (int, float, np.floating)) and not isinstance(radius, bool):
        radius = float(radius)
    radius = check_radius(radius, f"{field.source}: radius", field)
    shape = turn_shape(radius, turn, axis_limits, dim=field.dim)   # None: straight lines
    grown = field.grown(margin)
    grown, s, g = resolve_endpoints(grown, start, goal)
    check_endpoints(grown, s, g)
    graph = visibility_graph(grown, s, g, prune=prune, eps=eps, keep_unpruned=keep_unpruned,
                             count_unpruned=count_unpruned, spacing=edge_spacing,
                             progress=progress)
    say = progress if progress is not None else (lambda phase, fraction: None)
    result = space.plan_class
    say("search", 0.0)
    try:
        path, _ = dijkstra(graph, graph.start, graph.goal)
    except NoPath:
        grown_note = f" with the obstacles grown by {grown.margin:g}" if grown.margin else ""
        raise NoPath(f"{field.source}: no collision-free route from {_fmt(s)} to "
                     f"{_fmt(g)}{grown_note}{result.no_route_hint(graph)}") from None
    say("search", 1.0)
    if not prune:
        edges_pruned = 0
    elif graph.edges_unpruned < 0:      # not counted (count_unpruned=False)
        edges_pruned = -1
    else:
        edges_pruned = graph.edges_unpruned - len(graph.edges)
    common = dict(nodes=graph.n_nodes, edges=graph.edges_unpruned, edges_pruned=edges_pruned,
                  graph=graph, field=grown)
    if shape is not None:   # turning limits: the modified reverse Dijkstra (§4.3-4.5)
        say("turning search", 0.0)
        route = space.turning_dijkstra(graph, grown, shape)
        say("turning search", 1.0)
        return result.found(route.nodes, waypoints=result.bends(route.waypoints),
                            length=route.length, segments=route.segments,
                            smooth_length=route.smooth_length, radius=radius,
                            turning=route, **common)
    waypoints = result.bends(_drop_repeats(graph.points[path]))
    graph_length = polyline_length(waypoints)
    if slide:
        waypoints = result.bends(result.refine(waypoints, grown, graph))
    length = polyline_length(waypoints)
    return result.found(path, waypoints=waypoints, length=length, graph_length=graph_length,
                        segments=line_segments(waypoints), smooth_length=length, **common)


def _drop_repeats(points: np.ndarray) -> np.ndarray:
    """Remove consecutive repeated points (a start or goal on a corner); at least 2 remain."""
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.any(points[1:] != points[:-1], axis=1)
    out = points[keep]
    return out if len(out) >= 2 else np.stack([points[0], points[-1]])


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:g}" for v in p) + ")"
