"""The coarse planner (report §4.1-4.2, §4.6): exact lengths on hand-computed fields,
the report's scenarios, seams and corner contacts, pruning, and the typed failures."""

import math

import numpy as np
import pytest

from shovel.config.errors import (
    GoalInObstacle,
    InvalidField,
    NoPath,
    OutOfBounds,
    StartInObstacle,
)
from shovel.planning.coarse.boxes import direction_blocked
from shovel.planning.coarse.field import load_field, parse_field
from shovel.planning.coarse.planner import plan, polyline_length
from shovel.planning.coarse.search import dijkstra
from shovel.planning.coarse.visibility import (
    VisibilityGraph,
    find_seams,
    segments_clear,
    visibility_graph,
)


def field(obstacles, start=None, goal=None, bounds=None):
    obj = {"obstacles": [{"min": lo, "max": hi} for lo, hi in obstacles]}
    if start is not None:
        obj["start"] = start
    if goal is not None:
        obj["goal"] = goal
    if bounds is not None:
        obj["bounds"] = bounds
    return parse_field(obj, source="test")


# --- exact lengths on small hand-computed fields -------------------------------------

def test_empty_field_is_a_straight_line():
    p = plan(field([], [0, 0], [3, 4]))
    assert p.length == 5.0
    assert p.waypoints.tolist() == [[0, 0], [3, 4]]
    assert (p.nodes, p.edges, p.edges_pruned) == (2, 1, 0)


def test_one_block_goes_below_it_fig_4_6():
    p = plan(load_field("one-block"))
    assert p.waypoints.tolist() == [[1, 24], [3, 14], [5, 14], [7, 24]]
    assert p.length == pytest.approx(2 * math.sqrt(4 + 100) + 2, rel=1e-15)
    # 4 box sides + start and goal each see the two near corners; diagonals are blocked
    assert (p.nodes, p.edges) == (6, 8)


def test_margin_grows_the_block_fig_6_1():
    p = plan(load_field("one-block"), margin=1.0)
    assert p.waypoints.tolist() == [[1, 24], [2, 13], [6, 13], [7, 24]]
    assert p.length == pytest.approx(2 * math.sqrt(1 + 121) + 4, rel=1e-15)
    assert p.field.margin == 1.0


def test_route_runs_along_an_edge_and_passes_a_corner():
    # the goal is level with the block's top edge: the route runs along it
    p = plan(field([([1, 0], [3, 2])], [0, 2], [4, 2]))
    assert p.length == 4.0
    # diagonal through the block's corner exactly
    p = plan(field([([1, 1], [2, 2])], [0, 0], [1, 1]))
    assert p.length == pytest.approx(math.sqrt(2))
    p = plan(field([([1, 0], [2, 1]), ([0, 1], [1, 2])], [0, 0], [2, 2]))
    assert p.length == pytest.approx(math.sqrt(8))  # through a corner contact


def test_seam_between_two_boxes_is_blocked():
    # two boxes stacked with a shared edge on y = 1: the route may not run along it
    f = field([([0, 0], [2, 1]), ([0, 1], [2, 2])], [-1, 1], [3, 1])
    p = plan(f)
    assert p.length == pytest.approx(2 + 2 * math.sqrt(2))
    seg_p = np.array([[-1.0, 1.0], [0.0, 0.0], [0.0, 1.0], [-1.0, 2.0]])
    seg_q = np.array([[3.0, 1.0], [2.0, 0.0], [-1.0, 1.0], [3.0, 2.0]])
    assert segments_clear(seg_p, seg_q, f).tolist() == [False, True, True, True]


def test_partial_seam_only_where_the_boxes_overlap():
    f = field([([0, 0], [2, 1]), ([1, 1], [3, 2])])
    seams = find_seams(f.mins, f.maxs)
    assert seams.line[1].tolist() == [1.0]
    assert (seams.lo[1].tolist(), seams.hi[1].tolist()) == ([1.0], [2.0])
    p = np.array([[0.0, 1.0], [0.0, 1.0], [2.0, 1.0], [2.0, 1.0]])
    q = np.array([[1.0, 1.0], [1.5, 1.0], [3.0, 1.0], [1.999, 1.0]])
    assert segments_clear(p, q, f).tolist() == [True, False, True, False]


def test_vertical_seam_and_corner_contact_pinch():
    f = field([([0, 0], [1, 2]), ([1, 0], [2, 2])])
    assert segments_clear(np.array([[1.0, -1.0]]), np.array([[1.0, 3.0]]), f).tolist() \
        == [False]
    # corner to corner: the pinch point is free, the diagonal through it too, and so is
    # running along the two boxes' edges (one side is free all along); the other
    # diagonal enters both boxes
    f = field([([0, 0], [1, 1]), ([1, 1], [2, 2])])
    p = np.array([[0.0, 2.0], [0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    q = np.array([[2.0, 0.0], [2.0, 1.0], [1.0, 2.0], [2.0, 2.0]])
    assert segments_clear(p, q, f).tolist() == [True, True, True, False]


def test_corners_inside_other_boxes_are_not_nodes():
    # overlapping boxes: (1, 1) and (2, 2) lie inside the other box
    f = field([([0, 0], [2, 2]), ([1, 1], [3, 3])], [-1, -1], [4, 4])
    g = visibility_graph(f, f.start, f.goal)
    corners = {tuple(c) for c in g.points[2:].tolist()}
    assert corners == {(0.0, 0.0), (2.0, 0.0), (0.0, 2.0), (3.0, 1.0), (1.0, 3.0),
                       (3.0, 3.0)}
    # a T-junction corner on another box's edge is a node; one inside a seam is not
    f = field([([0, 0], [2, 1]), ([0, 1], [2, 2]), ([2, 0.5], [3, 1.5])], [-1, -1], [4, 4])
    g = visibility_graph(f, f.start, f.goal)
    corners = {tuple(c) for c in g.points[2:].tolist()}
    assert (2.0, 0.5) in corners and (2.0, 1.0) not in corners


def test_bounds_drop_corners_and_confine_the_route():
    # the block touches the lower bound: the only way is over the top
    f = field([([3, 0], [5, 40])], [1, 24], [7, 24], bounds=[0, 0, 8, 48])
    p = plan(f)
    assert p.waypoints.tolist() == [[1, 24], [3, 40], [5, 40], [7, 24]]
    assert np.all(p.waypoints >= 0) and np.all(p.waypoints <= [8, 48])


def test_start_on_a_corner_and_start_equal_goal():
    p = plan(field([([1, 1], [2, 2])], [1, 1], [3, 3]))
    assert p.length == pytest.approx(1 + math.sqrt(5))
    assert p.waypoints[0].tolist() == [1, 1] and p.waypoints[-1].tolist() == [3, 3]
    p = plan(field([([1, 1], [2, 2])], [0, 0], [0, 0]))
    assert p.length == 0.0 and p.waypoints.tolist() == [[0, 0], [0, 0]]


# --- the report's scenarios (config/fields) --------------------------------------------

def mpc_steps(waypoints, vmax=(2.5, 20.0), dt=0.03):
    """Steps to follow the route at the axes' maximum velocities (independent axes)."""
    d = np.abs(np.diff(waypoints, axis=0))
    return float(np.sum(np.max(d / np.asarray(vmax), axis=1)) / dt)


def test_narrow_passage_takes_the_slot_figs_4_4_4_8():
    p = plan(load_field("narrow-passage"))
    assert p.waypoints.tolist() == [[1, 16], [5, 24], [5, 36], [2, 44]]
    assert p.length == pytest.approx(math.sqrt(80) + 12 + math.sqrt(73), rel=1e-15)
    # the way around the barrier's end is longer
    around = np.array([[1, 16], [8, 24], [8, 36], [2, 44]], float)
    assert polyline_length(around) > p.length + 2


def test_start_in_block_fig_4_7():
    with pytest.raises(StartInObstacle, match=r"start-in-block.*start \(4, 24\).*obstacle 0"):
        plan(load_field("start-in-block"))


def test_constrained_and_unconstrained_figs_6_2_6_3():
    con = plan(load_field("constrained"))
    unc = plan(load_field("unconstrained"))
    assert 70 <= mpc_steps(con.waypoints) <= 100     # report: 73 steps
    assert 150 <= mpc_steps(unc.waypoints) <= 190    # report: 169-170 steps
    assert unc.length > 1.5 * con.length
    # narrow passages and close corners vs wide ones and corners far apart
    gap_con = np.min(np.linalg.norm(np.diff(con.waypoints[1:-1], axis=0), axis=1))
    gap_unc = np.min(np.linalg.norm(np.diff(unc.waypoints[1:-1], axis=0), axis=1))
    assert gap_unc > 2 * gap_con


def test_every_shipped_field_has_bounds_and_plans():
    from shovel.config import FIELDS_DIR

    names = sorted(p.stem for p in FIELDS_DIR.glob("*.json"))
    assert {"one-block", "start-in-block", "narrow-passage", "constrained",
            "unconstrained"} <= set(names)
    for name in names:
        f = load_field(name)
        assert f.bounds is not None, name
        if name != "start-in-block":
            p = plan(f)
            assert p.length == pytest.approx(polyline_length(p.waypoints))


# --- pruning (§4.1, fig. 4.2) ----------------------------------------------------------

def test_pruning_drops_edges_into_a_corner_fig_4_2():
    # A = (0, 0) sees B = (2, 1), the lower-left corner of the box; going on past B
    # enters the box, so A-B is never on a shortest path (unless A is the start)
    f = field([([2, 1], [4, 3]), ([-5, -5], [-4, -4])], [-5, 5], [10, 10])
    g0 = visibility_graph(f, f.start, f.goal, prune=False)
    g1 = visibility_graph(f, f.start, f.goal)
    assert g1.edges_unpruned == len(g0.edges) and len(g1.edges) < len(g0.edges)
    pts = {tuple(p): i for i, p in enumerate(g1.points.tolist())}
    a, b = pts[(-4.0, -4.0)], pts[(2.0, 1.0)]
    edges0 = {tuple(e) for e in g0.edges.tolist()}
    edges1 = {tuple(e) for e in g1.edges.tolist()}
    assert (min(a, b), max(a, b)) in edges0 - edges1
    for prune, eps in ((False, None), (True, None), (True, 1e-6)):
        assert plan(f, prune=prune, eps=eps).length == pytest.approx(plan(f).length)


def test_pruning_keeps_edges_at_the_start_and_goal():
    # the start lies on a box's top edge; the edge from the corner (-2, 6) to the start
    # would go on into that box, but the start end is exempt
    f = field([([2, 2], [4, 4]), ([-3, 5], [-2, 6])], [3, 4], [10, 10])
    g = visibility_graph(f, f.start, f.goal)
    corner = [tuple(p) for p in g.points.tolist()].index((-2.0, 6.0))
    assert (0, corner) in {tuple(e) for e in g.edges.tolist()}
    # while a corner looking straight into another corner is pruned
    f = field([([2, 2], [4, 4]), ([-1, -1], [0, 0])], [0, 5], [5, 0])
    g = visibility_graph(f, f.start, f.goal)
    pts = [tuple(p) for p in g.points.tolist()]
    assert (pts.index((0.0, 0.0)), pts.index((2.0, 2.0))) not in \
        {tuple(e) for e in g.edges.tolist()}


def test_direction_table_of_a_box_corner():
    f = field([([0, 0], [1, 1])])
    t = direction_blocked(np.array([[1.0, 1.0]]), f.mins, f.maxs)[0]
    # at the top-right corner only directions with dx < 0 and dy < 0 enter the box
    assert [i for i in range(9) if t[i]] == [0]


# --- Dijkstra (§4.2) -------------------------------------------------------------------

def test_dijkstra_on_a_hand_graph():
    # A-B 2, A-C 5, B-C 2, B-D 7, C-D 3: the shortest A..D is A-B-C-D = 7
    pts = np.zeros((4, 2))
    edges = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]])
    g = VisibilityGraph(pts, edges, np.array([2.0, 5.0, 2.0, 7.0, 3.0]), 0, 3, 5)
    assert dijkstra(g, 0, 3) == ([0, 1, 2, 3], 7.0)
    g2 = VisibilityGraph(pts, edges[:1], np.array([2.0]), 0, 3, 1)
    with pytest.raises(NoPath):
        dijkstra(g2, 0, 3)


# --- failures, one per code ------------------------------------------------------------

def test_typed_failures():
    ring = [([0, 0], [5, 1]), ([0, 4], [5, 5]), ([0, 1], [1, 4]), ([4, 1], [5, 4])]
    with pytest.raises(NoPath, match="no collision-free route"):
        plan(field(ring, [2.5, 2.5], [8, 8]))
    with pytest.raises(GoalInObstacle, match="goal"):
        plan(field(ring, [8, 8], [0.5, 2]))
    with pytest.raises(OutOfBounds, match="start"):
        plan(field([], [0, 0], [1, 1], bounds=[0, 0, 2, 2]), start=[3, 1])
    with pytest.raises(InvalidField, match="no start"):
        plan(field([], None, [1, 1]))
    with pytest.raises(InvalidField, match="not finite"):
        plan(field([], [0, 0], [1, 1]), goal=[float("nan"), 1])
    with pytest.raises(InvalidField, match="2 numbers"):  # a 3D point in a 2D field
        plan(field([], [0, 0], [1, 1]), goal=[1, 1, 1])
    with pytest.raises(InvalidField, match="margin"):
        plan(field([], [0, 0], [1, 1]), margin=-1)


def test_margin_can_close_a_passage_and_swallow_the_start():
    f = load_field("narrow-passage")
    # the slot is 0.5 wide: a margin of 0.25 closes it (the grown boxes share a seam)
    p = plan(f, margin=0.25)
    assert p.waypoints[1].tolist() == [8.25, 23.75]
    # just under 4 the corridor is a sliver along the bound; at 4 the grown barrier is
    # flush with the bound, which is a wall: the passage is sealed as by a seam (issue 14)
    assert np.allclose(plan(f, margin=3.99).waypoints[1], [11.99, 20.01])
    with pytest.raises(NoPath, match="grown by 4"):
        plan(f, margin=4)
    with pytest.raises(NoPath, match="grown by 5"):
        plan(f, margin=5)   # the corridor closes against the bound too
    with pytest.raises(StartInObstacle, match="grown by margin 9"):
        plan(f, margin=9)


def test_pruning_an_extension_that_runs_along_a_seam():
    # A and B share the edge y = 1 for x in [0, 2]; C's corner (4, 1) sees (2, 1), the end
    # of the seam; going on past (2, 1) runs along the seam, so the edge is pruned
    f = field([([0, 0], [2, 1]), ([0, 1], [2, 2]), ([4, 1], [5, 2])], [3, -3], [3, 5])
    g0 = visibility_graph(f, f.start, f.goal, prune=False)
    g1 = visibility_graph(f, f.start, f.goal)
    pts = [tuple(p) for p in g1.points.tolist()]
    e = tuple(sorted((pts.index((4.0, 1.0)), pts.index((2.0, 1.0)))))
    assert e in {tuple(x) for x in g0.edges.tolist()}
    assert e not in {tuple(x) for x in g1.edges.tolist()}
    t = direction_blocked(np.array([[2.0, 1.0]]), f.mins, f.maxs)[0]
    assert [i for i in range(9) if t[i]] == [0, 1, 2]   # every direction with dx < 0


def test_silhouette_is_the_angular_interval_of_the_box():
    from shovel.planning.coarse.visibility import _silhouette, pseudo_angle

    rng = np.random.default_rng(1)
    lo = np.round(rng.uniform(-6, 6, (4000, 2)))    # integers: many level/touching cases
    hi = lo + np.round(rng.uniform(0, 4, (4000, 2)))
    outside = ~np.all((lo <= 0) & (hi >= 0), axis=1)
    lo, hi = lo[outside], hi[outside]
    a1, a2 = _silhouette(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1])
    assert np.all(a2 >= a1) and np.all(a2 - a1 < 2)

    def wrapped(points):
        ang = pseudo_angle(points)
        return np.where(ang < a1[:, None] - 1e-12, ang + 4, ang)

    inside = lo[:, None] + rng.uniform(0, 1, (len(lo), 40, 2)) * (hi - lo)[:, None]
    ang = wrapped(inside)
    assert np.all(ang >= a1[:, None] - 1e-12) and np.all(ang <= a2[:, None] + 1e-12)
    corners = np.stack([lo, hi, np.stack([lo[:, 0], hi[:, 1]], 1),
                        np.stack([hi[:, 0], lo[:, 1]], 1)], axis=1)
    ang = wrapped(corners)
    assert np.allclose(ang.min(axis=1), a1) and np.allclose(ang.max(axis=1), a2)
