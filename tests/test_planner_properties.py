"""Property tests of the planner on random fields against a brute-force reference.

Fields are small boxes on an integer grid, so shared edges (seams), corner contacts,
T-junctions, overlaps and boxes flush with the bounds are frequent (a box of zero width is
refused by the field format: it would block nothing). The reference is written
plainly: a segment is free when no piece of it, between the parameters where it crosses
a box's boundary line, has its midpoint in the interior of the union of the boxes (a
point is interior when the four points diagonally around it at a tiny offset each lie in
a closed box); nodes are the free corners in bounds plus start and goal; every pair is
tested; Dijkstra runs on a plain dictionary graph.
"""

import heapq
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from shovel.config.errors import NoPath
from shovel.planning.coarse.field import parse_field
from shovel.planning.coarse.planner import plan, polyline_length
from shovel.planning.coarse.visibility import segments_clear, visibility_graph

DELTA = 1e-6   # far below the grid's resolution (1/2) squared over the field size


def in_closed_box(p, box):
    (x0, y0), (x1, y1) = box
    return x0 <= p[0] <= x1 and y0 <= p[1] <= y1


def in_union_interior(p, boxes):
    for sx in (-DELTA, DELTA):
        for sy in (-DELTA, DELTA):
            q = (p[0] + sx, p[1] + sy)
            if not any(in_closed_box(q, b) for b in boxes):
                return False
    return True


def reference_segment_free(p, q, boxes):
    d = (q[0] - p[0], q[1] - p[1])
    ts = {0.0, 1.0}
    for (x0, y0), (x1, y1) in boxes:
        for k, c in ((0, x0), (0, x1), (1, y0), (1, y1)):
            if d[k] != 0:
                t = (c - p[k]) / d[k]
                if 0 < t < 1:
                    ts.add(t)
    ts = sorted(ts)
    for t0, t1 in zip(ts, ts[1:], strict=False):
        if t1 - t0 < 1e-9:   # two crossings at one corner, split by rounding
            continue
        t = (t0 + t1) / 2
        if in_union_interior((p[0] + t * d[0], p[1] + t * d[1]), boxes):
            return False
    return True


def reference_nodes(boxes, bounds, start, goal):
    corners = set()
    for (x0, y0), (x1, y1) in boxes:
        corners |= {(x0, y0), (x0, y1), (x1, y0), (x1, y1)}
    nodes = [tuple(start), tuple(goal)]
    for c in sorted(corners):
        inside = bounds is None or (bounds[0] <= c[0] <= bounds[2]
                                    and bounds[1] <= c[1] <= bounds[3])
        if inside and not in_union_interior(c, boxes):
            nodes.append(c)
    return nodes


def walls(bounds, reach=100.0):
    """The outside of ``bounds`` as four boxes: a bound is a wall (a box flush with it
    seals the passage along it, as a seam does)."""
    if bounds is None:
        return []
    x0, y0, x1, y1 = bounds
    lo, hi = (x0 - reach, y0 - reach), (x1 + reach, y1 + reach)
    return [(lo, (x0, hi[1])), ((x1, lo[1]), hi), (lo, (hi[0], y0)), ((lo[0], y1), hi)]


def reference_graph(boxes, bounds, start, goal):
    nodes = reference_nodes(boxes, bounds, start, goal)
    solid = list(boxes) + walls(bounds)
    edges = set()
    for i in range(len(nodes)):
        for j in range(i + 1, len(nodes)):
            if nodes[i] == nodes[j]:     # a point: free unless inside an obstacle (a point
                if not in_union_interior(nodes[i], boxes):    # on a bound is in the field)
                    edges.add((i, j))
            elif reference_segment_free(nodes[i], nodes[j], solid):
                edges.add((i, j))
    return nodes, edges


def reference_shortest(nodes, edges):
    adj = {i: [] for i in range(len(nodes))}
    for i, j in edges:
        w = math.dist(nodes[i], nodes[j])
        adj[i].append((j, w))
        adj[j].append((i, w))
    dist = {0: 0.0}
    heap = [(0.0, 0)]
    done = set()
    while heap:
        d, u = heapq.heappop(heap)
        if u in done:
            continue
        done.add(u)
        for v, w in adj[u]:
            if d + w < dist.get(v, math.inf):
                dist[v] = d + w
                heapq.heappush(heap, (d + w, v))
    return dist.get(1, math.inf)


def boxes_on(size, longest):
    """Boxes with corners on the integer grid [0, size], sides up to ``longest``."""
    return st.tuples(st.integers(0, size), st.integers(0, size), st.integers(1, longest),
                     st.integers(1, longest)).map(
        lambda b: ((b[0], b[1]), (b[0] + b[2], b[1] + b[3])))


box = boxes_on(8, 3)


@st.composite
def with_neighbours(draw, boxes_strategy):
    """Boxes plus some stacked or side-by-side neighbours sharing an edge (seams)."""
    boxes = draw(boxes_strategy)
    for _ in range(draw(st.integers(0, 3)) if boxes else 0):
        (x0, y0), (x1, y1) = draw(st.sampled_from(boxes))
        shift, w, h = draw(st.integers(-2, 2)), draw(st.integers(1, 3)), draw(st.integers(1, 3))
        if draw(st.booleans()):   # on top: a seam along y = y1
            boxes.append(((x0 + shift, y1), (x0 + shift + w, y1 + h)))
        else:                     # to the right: a seam along x = x1
            boxes.append(((x1, y0 + shift), (x1 + w, y0 + shift + h)))
    return boxes
point = st.tuples(st.integers(-2, 22), st.integers(-2, 22)).map(lambda p: (p[0] / 2, p[1] / 2))


@st.composite
def scenarios(draw):
    # a fine grid, or a coarse one crowded with boxes (seams, contacts, overlaps)
    coarse = draw(st.booleans())
    boxes = draw(with_neighbours(st.lists(boxes_on(4, 2) if coarse else box, min_size=0,
                                          max_size=5 if coarse else 4)))
    bounds = draw(st.sampled_from([None, (-1, -1, 11, 11), (0, 0, 9, 9)]))
    start, goal = draw(point), draw(point)
    if bounds is not None:
        for p in (start, goal):
            assume(bounds[0] <= p[0] <= bounds[2] and bounds[1] <= p[1] <= bounds[3])
    assume(not in_union_interior(start, boxes) and not in_union_interior(goal, boxes))
    obj = {"obstacles": [{"min": list(lo), "max": list(hi)} for lo, hi in boxes],
           "start": list(start), "goal": list(goal)}
    if bounds is not None:
        obj["bounds"] = list(bounds)
    return parse_field(obj, source="random"), boxes, bounds, start, goal


SETTINGS = settings(max_examples=120, deadline=None,
                    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])


@SETTINGS
@given(scenarios())
def test_graph_and_length_match_the_brute_force_reference(case):
    field, boxes, bounds, start, goal = case
    nodes, edges = reference_graph(boxes, bounds, start, goal)
    graph = visibility_graph(field, field.start, field.goal, prune=False)
    assert [tuple(p) for p in graph.points.tolist()] == nodes
    assert {tuple(e) for e in graph.edges.tolist()} == edges
    best = reference_shortest(nodes, edges)
    try:
        p = plan(field)
    except NoPath:
        assert best == math.inf
        return
    assert p.length == polyline_length(p.waypoints)
    assert math.isclose(p.length, best, rel_tol=1e-12, abs_tol=1e-12)
    # the route never enters an obstacle interior and stays in bounds
    for a, b in zip(p.waypoints[:-1], p.waypoints[1:], strict=False):
        assert reference_segment_free(tuple(a), tuple(b), boxes + walls(bounds)) or \
            (tuple(a) == tuple(b) and not in_union_interior(tuple(a), boxes))
    if bounds is not None:
        assert np.all(p.waypoints >= bounds[:2]) and np.all(p.waypoints <= bounds[2:])
    assert p.waypoints[0].tolist() == list(start) and p.waypoints[-1].tolist() == list(goal)


@SETTINGS
@given(scenarios())
def test_pruned_graph_gives_the_unpruned_length(case):
    field = case[0]
    lengths = []
    for kw in ({"prune": False}, {"prune": True}, {"prune": True, "eps": 1e-4},
               {"count_unpruned": False}):
        try:
            lengths.append(plan(field, **kw).length)
        except NoPath:
            lengths.append(math.inf)
    assert all(math.isclose(v, lengths[0], rel_tol=1e-12) or v == lengths[0]
               for v in lengths), lengths
    g = visibility_graph(field, field.start, field.goal)
    assert g.edges_unpruned >= len(g.edges)


@st.composite
def boxes_and_segments(draw):
    """Segments whose ends take the boxes' coordinates (or half-grid ones), so runs along
    edges and seams and passes through corners are common."""
    boxes = draw(with_neighbours(st.lists(boxes_on(5, 2), min_size=1, max_size=5)))
    xs = sorted({c for b in boxes for c in (b[0][0], b[1][0])} | {-1, 9})
    ys = sorted({c for b in boxes for c in (b[0][1], b[1][1])} | {-1, 9})
    grid_end = st.tuples(st.sampled_from(xs), st.sampled_from(ys))
    end = st.one_of(grid_end, grid_end, point)
    return boxes, draw(st.lists(st.tuples(end, end), min_size=1, max_size=30))


@settings(max_examples=80, deadline=None)
@given(boxes_and_segments())
def test_segments_clear_matches_the_reference(case):
    boxes, segments = case
    obj = {"obstacles": [{"min": list(lo), "max": list(hi)} for lo, hi in boxes]}
    field = parse_field(obj)
    p = np.array([s[0] for s in segments], float)
    q = np.array([s[1] for s in segments], float)
    got = segments_clear(p, q, field).tolist()
    assert got == [reference_segment_free(a, b, boxes) for a, b in segments]


@pytest.mark.parametrize("seed, aligned", [(1, False), (2, False), (3, True), (4, True)])
def test_angular_index_agrees_with_the_plain_segment_test(seed, aligned):
    """On fields of 60 boxes (overlapping; snapped to a grid when ``aligned``, so seams
    and contacts abound) the graph built with the angular index equals the one from
    testing every pair of nodes with ``segments_clear`` (distance-ordered, no bins)."""
    rng = np.random.default_rng(seed)
    lo = rng.uniform(0, 40, (60, 2))
    hi = lo + rng.uniform(0.5, 6, (60, 2))
    if aligned:
        lo = np.round(lo)
        hi = np.maximum(np.round(hi), lo + 1)
    obj = {"bounds": [-1, -1, 48, 48], "start": [-1, -1], "goal": [48, 48],
           "obstacles": [{"min": a, "max": b} for a, b in zip(lo.tolist(), hi.tolist(),
                                                              strict=True)]}
    field = parse_field(obj)
    graph = visibility_graph(field, field.start, field.goal, prune=False)
    i, j = np.triu_indices(graph.n_nodes, k=1)
    clear = segments_clear(graph.points[i], graph.points[j], field)
    assert {tuple(e) for e in graph.edges.tolist()} == set(zip(i[clear].tolist(),
                                                               j[clear].tolist(), strict=True))
    pruned = visibility_graph(field, field.start, field.goal)
    assert pruned.edges_unpruned == len(graph.edges) > len(pruned.edges)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(scenarios(), st.sampled_from([0.25, 0.5, 1.0]))
def test_margin_plans_around_the_grown_boxes(case, margin):
    """--margin (§6, fig. 6.1): the route is the reference's on the grown boxes, or the
    typed error when the grown boxes swallow an end or close every way."""
    from shovel.config.errors import GoalInObstacle, StartInObstacle

    field, boxes, bounds, start, goal = case
    grown = [((x0 - margin, y0 - margin), (x1 + margin, y1 + margin))
             for (x0, y0), (x1, y1) in boxes]
    try:
        p = plan(field, margin=margin)
    except StartInObstacle:
        assert in_union_interior(start, grown)
        return
    except GoalInObstacle:
        assert in_union_interior(goal, grown) and not in_union_interior(start, grown)
        return
    except NoPath:
        assert reference_shortest(*reference_graph(grown, bounds, start, goal)) == math.inf
        return
    assert not in_union_interior(start, grown) and not in_union_interior(goal, grown)
    best = reference_shortest(*reference_graph(grown, bounds, start, goal))
    assert math.isclose(p.length, best, rel_tol=1e-12, abs_tol=1e-12)
