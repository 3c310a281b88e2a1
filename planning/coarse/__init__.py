"""The coarse planner (report §4, §8): a shortest collision-free route through a field.

``plan(field, start, goal, margin=, radius=, turn=)`` is the whole job; the pieces are the
obstacle field (:mod:`.field`), the visibility graph (:mod:`.visibility`, §4.1, and
:mod:`.visibility3d`, §8), Dijkstra (:mod:`.search`, §4.2) and the turning limits
(:mod:`.turning`, §4.3-4.5, and :mod:`.turning3d`).
"""

from shovel.planning.coarse.field import Field, load_field, parse_field
from shovel.planning.coarse.planner import Plan, plan
from shovel.planning.coarse.search import dijkstra
from shovel.planning.coarse.turning import turn_shape, turning_dijkstra
from shovel.planning.coarse.visibility import VisibilityGraph, segments_clear, visibility_graph

__all__ = ["Field", "Plan", "VisibilityGraph", "dijkstra", "load_field", "parse_field", "plan",
           "segments_clear", "turn_shape", "turning_dijkstra", "visibility_graph"]
