"""What a plan in a 3D field reports beyond the plane's: the edge points and the bends.

Beyond the report (§8). :func:`~shovel.planning.coarse.planner.plan` plans in a 3D field
as in the plane — grow the boxes by the margin (§6, fig. 6.1), check the start and the
goal (fig. 4.7), build the visibility graph (over corners and edge points,
:mod:`.visibility3d`) and run Dijkstra (§4.2), or with a turning limit the modified
reverse Dijkstra with turning ellipsoids (:mod:`.turning3d`, §4.3-4.5) — and returns a
:class:`Plan3D`: the route with its bends only (a route running along a box edge passes
the edge points on it) and the edge spacing that bounds its error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from shovel.planning.coarse.field import Field
from shovel.planning.coarse.planner import Plan
from shovel.planning.coarse.visibility import VisibilityGraph
from shovel.planning.coarse.visibility3d import Nodes3D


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
    graph_length : the route's length through the graph's nodes, before its bends were
        slid along their edges (:mod:`.slide3d`; equal to ``length`` when not slid).
    """

    edge_spacing: float = math.inf
    edge_spacing_rule: str = ""
    edge_nodes: int = 0
    bends_on_edges: int = 0
    graph_length: float = 0.0

    def to_json(self) -> dict:
        out = super().to_json()
        out["dim"] = 3
        out["edge_spacing"] = float(self.edge_spacing) if math.isfinite(self.edge_spacing) \
            else None
        out["edge_spacing_rule"] = self.edge_spacing_rule
        out["edge_nodes"] = int(self.edge_nodes)
        out["bends_on_edges"] = int(self.bends_on_edges)
        out["graph_length"] = float(self.graph_length or self.length)
        return out

    @staticmethod
    def bends(waypoints: np.ndarray) -> np.ndarray:
        """The waypoints where the route bends (:func:`merge_straight`)."""
        return merge_straight(waypoints)

    @staticmethod
    def refine(waypoints: np.ndarray, field: Field, graph: VisibilityGraph) -> np.ndarray:
        """The bends inside box edges slid along them to the shortest route of the edge
        sequence, every leg kept free (:func:`.slide3d.slide_bends`, with the graph's own
        segment test)."""
        from shovel.planning.coarse.slide3d import slide_bends

        return slide_bends(waypoints, field, graph.segment_test)

    @staticmethod
    def no_route_hint(graph: VisibilityGraph) -> str:
        return (f" through the 3D graph ({graph.node_set.describe()}; a finer "
                f"--edge-spacing may find one)")

    @classmethod
    def found(cls, route_nodes: list[int], graph_length: float = 0.0,
              **fields: Any) -> Plan3D:
        nodes = fields["graph"].node_set
        return cls(**fields, graph_length=graph_length or fields["length"],
                   edge_spacing=nodes.spacing, edge_spacing_rule=nodes.describe(),
                   edge_nodes=int(nodes.on_edge.sum()),
                   bends_on_edges=_bends_on_edges(route_nodes, nodes))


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
    """Whether the route goes straight on at ``b`` (plain floats: three components, where
    numpy's norm and cross cost more than the arithmetic)."""
    ux, uy, uz = (b - a).tolist()
    vx, vy, vz = (c - b).tolist()
    nu, nv = math.sqrt(ux * ux + uy * uy + uz * uz), math.sqrt(vx * vx + vy * vy + vz * vz)
    if nu == 0 or nv == 0:
        return True
    cx, cy, cz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    return (math.sqrt(cx * cx + cy * cy + cz * cz) <= 1e-12 * nu * nv
            and ux * vx + uy * vy + uz * vz > 0)


def merge_straight(waypoints: np.ndarray) -> np.ndarray:
    """Drop the waypoints where the route goes straight on (a route running along a box
    edge passes the points on it): the same polyline with its bends only."""
    keep = [0]
    for k in range(1, len(waypoints) - 1):
        if not _straight(waypoints[keep[-1]], waypoints[k], waypoints[k + 1]):
            keep.append(k)
    keep.append(len(waypoints) - 1)
    return waypoints[keep]
