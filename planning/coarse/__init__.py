"""The coarse planner (report §4, §8): a shortest collision-free route through a field.

``plan(field, start, goal, margin=, radius=, turn=)`` is the whole job, in a 2D or a 3D
field; the pieces are the obstacle field (:mod:`.field`), the box geometry of both
dimensions (:mod:`.boxes`), the visibility graph (:mod:`.visibility`, §4.1, with
:mod:`.visibility3d`, §8), Dijkstra (:mod:`.search`, §4.2) and the turning limits
(:mod:`.turning`, §4.3-4.5, with :mod:`.turning3d`). What differs between the plane and
space is decided in one place, :mod:`.space` (``space_of(dim)``).
"""

from shovel.planning.coarse.field import Field, load_field, parse_field
from shovel.planning.coarse.planner import Plan, plan
from shovel.planning.coarse.search import dijkstra
from shovel.planning.coarse.space import Space, space_of
from shovel.planning.coarse.turning import (
    route_enters_obstacles,
    sample_route,
    segment_lengths,
    turn_shape,
    turning_dijkstra,
)
from shovel.planning.coarse.visibility import VisibilityGraph, segments_clear, visibility_graph

__all__ = ["Field", "Plan", "Space", "VisibilityGraph", "dijkstra", "load_field",
           "parse_field", "plan", "route_enters_obstacles", "sample_route",
           "segment_lengths", "segments_clear", "space_of", "turn_shape", "turning_dijkstra",
           "visibility_graph"]
