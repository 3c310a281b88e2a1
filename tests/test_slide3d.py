"""Exact 3D routes (issue 18 part 5): the bends slid along their box edges to the shortest
route of the graph route's edge sequence (planning/coarse/slide3d.py, docs/field3d.md)."""

import math
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from shovel.planning.coarse.field import load_field, parse_field
from shovel.planning.coarse.planner import plan, polyline_length
from shovel.planning.coarse.slide3d import bend_edges, shortest_along_edges, slide_bends
from shovel.planning.coarse.visibility import segments_clear

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from planner3d import random_field_3d  # noqa: E402


def field(obstacles, start, goal, bounds):
    return parse_field({"obstacles": [{"min": lo, "max": hi} for lo, hi in obstacles],
                        "start": start, "goal": goal, "bounds": bounds}, source="test")


#: A tall pillar between start and goal at different heights: the route wraps round two
#: vertical edges of the face y = 0.5, and unfolding that face gives the exact length.
PILLAR = field([([-0.5, -0.5, 0], [0.5, 0.5, 6])], [-3, 0, 0.5], [3, 0.2, 4.5],
               [-5, -5, -1, 5, 5, 7])
PILLAR_LENGTH = math.hypot(math.hypot(2.5, 0.5) + 1 + math.hypot(2.5, 0.3), 4)


def free(p) -> bool:
    w = p.waypoints
    return bool(np.all(segments_clear(w[:-1], w[1:], p.field)))


def sequence_optimum(w0, f):
    """The shortest route along the edge sequence of ``w0``, by scipy's bounded L-BFGS-B."""
    a, b, ok = bend_edges(w0, f)
    ok[0] = ok[-1] = False
    idx = np.nonzero(ok)[0]
    if not idx.size:
        return polyline_length(w0), 0, True

    def length(t):
        w = w0.copy()
        w[idx] = a[idx] + t[:, None] * (b[idx] - a[idx])
        return polyline_length(w)

    r = minimize(length, np.full(idx.size, 0.5), bounds=[(0, 1)] * idx.size,
                 method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12})
    w = w0.copy()
    w[idx] = a[idx] + r.x[:, None] * (b[idx] - a[idx])
    return r.fun, idx.size, bool(np.all(segments_clear(w[:-1], w[1:], f)))


def test_tall_pillar_default_plan_is_within_0_1_percent_of_the_unfolded_length():
    graph = plan(PILLAR, slide=False)
    p = plan(PILLAR)
    assert graph.length > PILLAR_LENGTH * 1.02          # the graph's bends alone: > 2 % off
    assert PILLAR_LENGTH - 1e-9 <= p.length <= PILLAR_LENGTH * (1 + 1e-3)
    assert abs(p.length - PILLAR_LENGTH) < 1e-6          # in practice: converged
    assert p.graph_length == graph.length and p.to_json()["graph_length"] == graph.length
    assert free(p) and len(p.waypoints) == 4
    # the bends stay on the pillar's vertical edges, where the angles of the unfolding say
    w = p.waypoints
    assert w[1][:2].tolist() == [-0.5, 0.5] and w[2][:2].tolist() == [0.5, 0.5]
    d1 = math.hypot(2.5, 0.5)
    total = d1 + 1 + math.hypot(2.5, 0.3)
    assert abs(w[1][2] - (0.5 + 4 * d1 / total)) < 1e-6


def test_random_fields_match_scipy_on_the_same_edge_sequence():
    checked = checked_free = 0
    for seed in (10, 11, 12):
        f = random_field_3d(10, seed=seed)
        graph = plan(f, slide=False, count_unpruned=False)
        p = plan(f, count_unpruned=False)
        best, k, optimum_is_free = sequence_optimum(graph.waypoints, graph.field)
        assert p.length <= graph.length + 1e-12 and free(p)
        if k:
            checked += 1
            assert best - 1e-9 <= p.length <= best * (1 + 1e-3)
            if optimum_is_free:
                checked_free += 1
                assert p.length - best < 1e-7 * best
    assert checked >= 2
    assert checked_free >= 1
    # the shipped truck field: its edge sequence's optimum runs into a box (scipy does not
    # know the boxes); the slide keeps the blocked leg's bends and moves the third only
    f = load_field("truck-3d")
    graph = plan(f, slide=False, count_unpruned=False)
    best, k, optimum_is_free = sequence_optimum(graph.waypoints, graph.field)
    p = plan(f, count_unpruned=False)
    assert k == 3 and not optimum_is_free
    assert best < p.length < graph.length and free(p)
    assert p.waypoints[1:3].tolist() == graph.waypoints[1:3].tolist()


def test_a_slid_leg_that_would_enter_a_box_is_not_taken():
    # the pillar route at the graph's bends, and a small box that its slid first leg
    # would cut through (the graph's leg passes under it)
    f = field([([-0.5, -0.5, 0], [0.5, 0.5, 6]), ([-1.85, 0.15, 1.25], [-1.65, 0.35, 1.45])],
              [-3, 0, 0.5], [3, 0.2, 4.5], [-5, -5, -1, 5, 5, 7])
    w0 = np.array([[-3.0, 0.0, 0.5], [-0.5, 0.5, 1.5], [0.5, 0.5, 3.0], [3.0, 0.2, 4.5]])
    assert segments_clear(w0[:-1], w0[1:], f).all()
    unconstrained = slide_bends(w0, PILLAR)
    assert abs(polyline_length(unconstrained) - PILLAR_LENGTH) < 1e-9
    assert not segments_clear(unconstrained[:-1], unconstrained[1:], f).all()
    w = slide_bends(w0, f)
    assert segments_clear(w[:-1], w[1:], f).all()
    assert PILLAR_LENGTH < polyline_length(w) < polyline_length(w0)
    assert w[1][:2].tolist() == [-0.5, 0.5] and w[2][:2].tolist() == [0.5, 0.5]


def test_sweeps_converge_on_a_long_chain_and_hold_what_is_not_free():
    # a zig-zag over parallel edges: the exact answer is the straight line's unfolding
    n = 12
    a = np.array([[i + 1.0, 0.0, 0.0] for i in range(n)])
    b = a + [0.0, 0.0, 10.0]
    w = np.concatenate([[[0.0, 1.0, 0.0]], a + [0, 0, 5.0], [[n + 1.0, 1.0, 10.0]]])
    ea = np.concatenate([w[:1], a, w[-1:]])
    eb = np.concatenate([w[:1], b, w[-1:]])
    mask = np.ones(n + 2, dtype=bool)
    mask[[0, -1]] = False
    # legs in the plane y: 1 -> 0 -> 0 ... -> 1: unfolded length
    out = shortest_along_edges(w, ea, eb, mask)
    flat = 2 * math.sqrt(2) + (n - 1)
    assert abs(polyline_length(out) - math.hypot(flat, 10.0)) < 1e-8
    held = mask.copy()
    held[3] = False
    out = shortest_along_edges(w, ea, eb, held)
    assert out[3].tolist() == w[3].tolist()
    assert slide_bends(w[:2], PILLAR).tolist() == w[:2].tolist()   # nothing to slide
