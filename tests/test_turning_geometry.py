"""Turning geometry (§4.3.1, §4.5): exact arc-versus-rectangle, the three circles, ellipses."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from shovel.config.errors import InvalidConfig
from shovel.planning.coarse.turning import (
    QUADRANTS,
    arc_lengths,
    arcs_enter_boxes,
    arcs_leave_bounds,
    convex_corners,
    half_turns,
    sample_route,
    segment_lengths,
    stopping_semi_axes,
    turn_shape,
)

UNIT_BOX = (np.array([[0.0, 0.0]]), np.array([[1.0, 1.0]]))


def enters(center, radius, a0, sweep, sense, box=UNIT_BOX, tol=1e-12):
    return bool(arcs_enter_boxes(np.array([center], float), radius, a0, sweep, sense,
                                 *box, tol=tol)[0])


# --- exact arc versus rectangle -----------------------------------------------------------

def test_arc_through_two_opposite_corners_enters_although_it_crosses_no_edge():
    # unit circle about (1, 0) passes through (0, 0) and (1, 1); the arc between them
    # (angles pi -> pi/2, clockwise) runs through the square's interior, crossing no edge
    # at an interior point of the edge: endpoint and edge-crossing tests would miss it.
    assert enters((1.0, 0.0), 1.0, math.pi, math.pi / 2, -1)
    # the complementary arc (pi -> pi/2 the long way, counter-clockwise) stays outside
    assert not enters((1.0, 0.0), 1.0, math.pi, 1.5 * math.pi, +1)


def test_tangent_to_an_edge_or_touching_a_corner_does_not_enter():
    assert not enters((0.5, 2.0), 1.0, 0.0, 2 * math.pi, +1)          # tangent to y = 1
    r = math.sqrt(2) / 2                                               # through (1, 1) only
    assert not enters((1.5, 1.5), r, 0.0, 2 * math.pi, +1)
    assert enters((1.5, 1.5), r * 1.0001, 0.0, 2 * math.pi, +1)


def test_arc_endpoint_on_the_boundary_or_just_inside():
    # circle about (0.5, 1.8), radius 1: clockwise from its top it meets x = 1 at angle
    # -pi/3, the point (1, 1.8 - sin(pi/3)) on the box's right edge.
    c, top = (0.5, 1.8), math.pi / 2
    to_edge = top + math.pi / 3
    assert not enters(c, 1.0, top, to_edge, -1)            # ends on the edge: outside
    assert enters(c, 1.0, top, to_edge + 1e-6, -1)          # 1e-6 rad further: inside
    assert not enters(c, 1.0, top, to_edge - 1e-6, -1)


def test_chord_through_an_edge_and_arc_wholly_inside():
    # a small arc bulging into the square through its left edge
    assert enters((-0.5, 0.5), 0.6, -0.5, 1.0, +1)
    assert not enters((-0.5, 0.5), 0.6, 0.6, 1.0, +1)                 # the part outside
    # an arc wholly inside a big box (no crossing at all)
    big = (np.array([[-10.0, -10.0]]), np.array([[10.0, 10.0]]))
    assert enters((0.0, 0.0), 1.0, 0.0, 0.3, +1, box=big)
    # a disk containing a small box while the arc stays outside the box
    small = (np.array([[-0.1, -0.1]]), np.array([[0.1, 0.1]]))
    assert not enters((0.0, 0.0), 1.0, 0.0, 2 * math.pi, +1, box=small)
    # zero sweep never enters
    assert not enters((0.0, 0.0), 1.0, 0.0, 0.0, +1, box=big)


def test_exact_test_agrees_with_dense_sampling_and_gives_witnesses():
    rng = np.random.default_rng(7)
    n, m = 400, 30
    centers = rng.uniform(-3, 3, (n, 2))
    radii = rng.uniform(0.2, 2.0, n)
    a0 = rng.uniform(-math.pi, math.pi, n)
    sweeps = rng.uniform(0, 2 * math.pi, n)
    senses = rng.choice([-1.0, 1.0], n)
    lo = rng.uniform(-4, 3, (m, 2))
    hi = lo + rng.uniform(0.05, 1.5, (m, 2))
    hit, wit = arcs_enter_boxes(centers, radii, a0, sweeps, senses, lo, hi, tol=1e-12,
                                return_witness=True)
    t = np.linspace(0, 1, 4001)
    for k in range(n):
        phi = a0[k] + senses[k] * sweeps[k] * t
        pts = centers[k] + radii[k] * np.stack([np.cos(phi), np.sin(phi)], 1)
        depth = np.minimum(np.minimum(pts[:, None, 0] - lo[None, :, 0],
                                      hi[None, :, 0] - pts[:, None, 0]),
                           np.minimum(pts[:, None, 1] - lo[None, :, 1],
                                      hi[None, :, 1] - pts[:, None, 1]))
        sampled = bool((depth > 1e-9).any())
        if sampled:
            assert hit[k], k
        if hit[k]:
            w = wit[k]
            assert abs(math.dist(w, centers[k]) - radii[k]) < 1e-9
            ang = math.atan2(w[1] - centers[k, 1], w[0] - centers[k, 0])
            assert (senses[k] * (ang - a0[k])) % (2 * math.pi) <= sweeps[k] + 1e-12
            inside = (w > lo) & (w < hi)
            assert inside.all(axis=1).any(), k
    assert 20 < hit.sum() < n - 20       # the random cases exercise both outcomes


def test_vectorized_over_arcs_and_boxes_matches_pairwise():
    rng = np.random.default_rng(3)
    centers = rng.uniform(0, 5, (50, 2))
    lo = rng.uniform(0, 5, (40, 2))
    hi = lo + rng.uniform(0.1, 1.0, (40, 2))
    a0 = rng.uniform(0, 6, 50)
    sw = rng.uniform(0, 4, 50)
    se = rng.choice([-1.0, 1.0], 50)
    together = arcs_enter_boxes(centers, 0.8, a0, sw, se, lo, hi)
    one_by_one = [any(arcs_enter_boxes(centers[k:k + 1], 0.8, a0[k], sw[k], se[k],
                                       lo[b:b + 1], hi[b:b + 1])[0] for b in range(40))
                  for k in range(50)]
    assert together.tolist() == one_by_one


def test_arcs_leave_bounds_exactly():
    bounds = np.array([[0.0, 0.0], [4.0, 4.0]])
    # a unit circle about (2, 2) fits; about (1, 2) it touches x = 0 at angle pi
    assert not arcs_leave_bounds([[2.0, 2.0]], 1.0, 0.0, 2 * math.pi, 1, bounds)[0]
    assert not arcs_leave_bounds([[1.0, 2.0]], 1.0, 0.0, 2 * math.pi, 1, bounds, 1e-12)[0]
    assert arcs_leave_bounds([[0.9, 2.0]], 1.0, 0.0, 2 * math.pi, 1, bounds, 1e-12)[0]
    # about (0.5, 2): only the arcs passing angle pi leave (its extreme point)
    assert arcs_leave_bounds([[0.5, 2.0]], 1.0, 0.5 * math.pi, 0.6 * math.pi, 1, bounds)[0]
    assert not arcs_leave_bounds([[0.5, 2.0]], 1.0, 0.5 * math.pi, 0.6 * math.pi, -1,
                                 bounds)[0]
    rng = np.random.default_rng(5)
    c = rng.uniform(-0.5, 4.5, (300, 2))
    a0, sw = rng.uniform(-4, 4, 300), rng.uniform(0, 2 * math.pi, 300)
    se = rng.choice([-1.0, 1.0], 300)
    got = arcs_leave_bounds(c, 0.7, a0, sw, se, bounds)
    t = np.linspace(0, 1, 5001)
    phi = a0[:, None] + se[:, None] * sw[:, None] * t
    x, y = c[:, :1] + 0.7 * np.cos(phi), c[:, 1:] + 0.7 * np.sin(phi)
    # how far the sampled arc gets outside (sampling is within 2e-7 of the true extreme)
    excursion = np.max(np.stack([-x, x - 4, -y, y - 4]), axis=(0, 2))
    assert got[excursion > 1e-6].all()
    assert (excursion[got] > -1e-6).all()
    assert 30 < got.sum() < 270


# --- corners and the three circles --------------------------------------------------------

def test_convex_corners_single_box_pinch_and_seam():
    mins = np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 0.0], [4.0, 0.0]])
    maxs = np.array([[1.0, 1.0], [2.0, 2.0], [4.0, 1.0], [5.0, 1.0]])
    pts = np.array([[0.0, 0.0], [1.0, 1.0], [4.0, 1.0], [5.0, 1.0], [2.5, 0.5]])
    cc = convex_corners(pts, mins, maxs)
    q = {tuple(map(int, s)): k for k, s in enumerate(QUADRANTS)}
    assert cc[0].tolist() == [k == q[(1, 1)] for k in range(4)]          # lower-left corner
    assert cc[1].tolist() == [k in (q[(1, 1)], q[(-1, -1)]) for k in range(4)]  # pinch
    assert not cc[2].any()                                                # seam midpoint
    assert cc[3].tolist() == [k == q[(-1, -1)] for k in range(4)]         # end of the seam
    assert not cc[4].any()                                                # free point


def _heading_after(ht, k):
    """Heading at the comeback point from the comeback circle: perpendicular to the
    radius, in the comeback circle's sense."""
    r = ht.comeback[k] - ht.comeback_center[k]
    return -ht.sense[k] * np.array([-r[1], r[0]])


# a top-right box corner at the origin, obstacle in quadrant III, rounded clockwise
U_III = np.array([[-1.0, -1.0]]) / math.sqrt(2)
H_CW = np.array([[1.0, -1.0]]) / math.sqrt(2)


def _dir(deg):
    return np.array([[math.cos(math.radians(deg)), math.sin(math.radians(deg))]])


@pytest.mark.parametrize("out_deg", [-45.0, -50.0, -60.0, -75.0, -89.0, -90.0, -20.0, 0.0])
def test_half_turn_lands_tangentially_on_the_connection(out_deg):
    d = _dir(out_deg)
    ht = half_turns(np.zeros((1, 2)), U_III, H_CW, d)
    assert ht.valid[0]
    e = ht.comeback[0]
    assert abs(d[0, 0] * e[1] - d[0, 1] * e[0]) < 1e-12                  # on the line
    assert math.isclose(ht.s[0], math.sqrt(3))                            # √3 radii out
    assert math.isclose(np.linalg.norm(ht.comeback_center[0]), 2.0)      # tangent circles
    assert math.isclose(np.linalg.norm(ht.tangent[0]), 1.0)              # T on both
    assert math.isclose(math.dist(ht.tangent[0], ht.comeback_center[0]), 1.0)
    assert math.isclose(math.dist(e, ht.comeback_center[0]), 1.0)
    np.testing.assert_allclose(_heading_after(ht, 0), d[0], atol=1e-12)
    # heading change from the reference point = corner turn minus comeback turn (cw < 0)
    assert math.isclose(-(ht.alpha[0] - ht.beta[0]), math.radians(out_deg + 45.0),
                        abs_tol=1e-12)
    # the arcs stay out of the box the node is a corner of
    centers, a0, sw, se = ht.arcs()
    assert not arcs_enter_boxes(centers, 1.0, a0, sw, se, np.array([[-9.0, -9.0]]),
                                np.zeros((1, 2)), tol=1e-12).any()


def test_right_angle_turn_numbers():
    # down the right edge after rounding the corner clockwise: from the reference point
    # (on the bisector) 105 degrees on the corner circle, then 60 back on the comeback
    # circle, which touches x = 0 at (0, -√3)
    ht = half_turns(np.zeros((1, 2)), U_III, H_CW, _dir(-90.0))
    assert math.isclose(math.degrees(ht.alpha[0]), 105.0)
    assert math.isclose(math.degrees(ht.beta[0]), 60.0)
    np.testing.assert_allclose(ht.comeback[0], [0.0, -math.sqrt(3)], atol=1e-12)
    np.testing.assert_allclose(ht.ref[0], [math.sqrt(0.5), math.sqrt(0.5)], atol=1e-15)


def test_half_turns_needing_more_than_half_a_circle_are_invalid():
    for deg in (45.0, 90.0, 135.0):        # back over the obstacle's top: not a turn
        assert not half_turns(np.zeros((1, 2)), U_III, H_CW, _dir(deg)).valid[0]


# --- ellipses -----------------------------------------------------------------------------

def test_stopping_distances_are_the_semi_axes():
    assert stopping_semi_axes(2.0, 1.0, 3.0, 0.5) == (2.0, 9.0)
    shape = turn_shape(turn="ellipse", axis_limits=[2.0, 1.0, 3.0, 0.5])
    assert shape.semi_axes == (2.0, 9.0) and shape.kind == "ellipse"
    assert turn_shape(radius=0.0) is None
    assert turn_shape(radius=2.5).semi_axes == (2.5, 2.5)
    for bad in ([1, 0, 1, 1], [1, 1, -1, 1], [1, 1, 1]):
        with pytest.raises(InvalidConfig):
            turn_shape(turn="ellipse", axis_limits=bad)
    with pytest.raises(InvalidConfig):
        turn_shape(radius=-1)
    with pytest.raises(InvalidConfig):
        turn_shape(turn="ellipse")


@pytest.mark.parametrize("ab", [(1.0, 1.0), (3.0, 0.5), (0.2, 5.0), (10.0, 1.0)])
def test_elliptic_arc_lengths_match_quadrature(ab):
    rng = np.random.default_rng(1)
    a0 = rng.uniform(-4, 4, 12)
    sw = rng.uniform(0, 2 * math.pi, 12)
    se = rng.choice([-1.0, 1.0], 12)
    got = arc_lengths(np.array(ab), a0, sw, se)
    for k in range(12):
        want = quad(lambda t: math.hypot(ab[0] * math.sin(t), ab[1] * math.cos(t)),
                    min(a0[k], a0[k] + se[k] * sw[k]), max(a0[k], a0[k] + se[k] * sw[k]),
                    limit=200)[0]
        assert math.isclose(got[k], want, rel_tol=1e-9)


def test_scaling_maps_the_unit_circle_geometry_to_the_ellipse():
    # a half turn computed on unit circles, mapped by diag(sx, sy): the images of the
    # corner and comeback circles are ellipses through the mapped points, tangent to the
    # mapped connection at the mapped comeback point.
    sx, sy = 4.0, 0.5
    d_true = np.array([0.3, -1.0])
    d = d_true / np.array([sx, sy])
    d /= np.linalg.norm(d)
    ht = half_turns(np.zeros((1, 2)), U_III, H_CW, d[None])
    e_true = ht.comeback[0] * (sx, sy)
    c2_true = ht.comeback_center[0] * (sx, sy)
    assert abs(np.cross(d_true, e_true)) < 1e-12                         # on the true line
    # ellipse (x-c)²/sx² + (y-c)²/sy² = 1 at E, with gradient normal to the line
    g = (e_true - c2_true) / np.array([sx, sy]) ** 2
    assert math.isclose(np.sum(((e_true - c2_true) / (sx, sy)) ** 2), 1.0)
    assert abs(np.dot(g, d_true)) < 1e-12


# --- sampling -----------------------------------------------------------------------------

def test_sample_route_spacing_and_endpoints():
    segs = [{"type": "line", "from": [0.0, 0.0], "to": [3.0, 0.0]},
            {"type": "arc", "center": [3.0, 1.0], "radius": 1.0, "from": [3.0, 0.0],
             "to": [4.0, 1.0], "ccw": True},
            {"type": "ellipse_arc", "center": [6.0, 1.0], "semi_axes": [2.0, 0.5],
             "from": [4.0, 1.0], "to": [6.0, 1.5], "ccw": False}]
    lengths = segment_lengths(segs)
    assert math.isclose(lengths[1], math.pi / 2)
    want = quad(lambda t: math.hypot(2 * math.sin(t), 0.5 * math.cos(t)), math.pi / 2,
                math.pi)[0]
    assert math.isclose(lengths[2], want, rel_tol=1e-10)
    pts = sample_route(segs, 0.05)
    np.testing.assert_allclose(pts[0], [0, 0])
    np.testing.assert_allclose(pts[-1], [6.0, 1.5])
    steps = np.linalg.norm(np.diff(pts[:-1], axis=0), axis=1)
    # chord lengths of spacing-0.05 arc-length steps: at most 0.05, nearly 0.05
    assert steps.max() <= 0.05 + 1e-12 and steps.min() > 0.05 * 0.99
    assert len(pts) == math.floor(lengths.sum() / 0.05) + 2 or \
        len(pts) == math.ceil(lengths.sum() / 0.05) + 1
    # points on the ellipse satisfy its equation
    on_e = pts[(pts[:, 0] > 4.0 + 1e-9)]
    np.testing.assert_allclose(((on_e[:, 0] - 6) / 2) ** 2 + ((on_e[:, 1] - 1) / 0.5) ** 2,
                               1.0, atol=1e-9)
    with pytest.raises(InvalidConfig):
        sample_route(segs, 0.0)
