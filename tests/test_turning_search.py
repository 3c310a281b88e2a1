"""The modified reverse Dijkstra with turning circles and ellipses (§4.4, §4.5, figs. 4.8-4.10)."""

import math

import numpy as np
import pytest

from shovel.config.errors import NoPath
from shovel.planning.coarse.field import load_field, parse_field, points_in_obstacles
from shovel.planning.coarse.planner import plan
from shovel.planning.coarse.turning import (
    route_enters_obstacles,
    sample_route,
    segment_lengths,
    turn_shape,
    turning_dijkstra,
)

# Two ways past a wall from (2, 10) to (38, 10): under it through a gap (short, but the
# two corners under the wall are only 2 apart) or over a wide cap (long corners 24 apart,
# but only 0.5 of head room under the top bound).
TWO_WAYS = {"name": "two-ways", "bounds": [0, 0, 40, 18.5],
            "obstacles": [{"min": [19, 3], "max": [21, 17]},
                          {"min": [10, 0], "max": [30, 1]},
                          {"min": [8, 17], "max": [32, 18]}],
            "start": [2, 10], "goal": [38, 10]}
UNDER = [[2.0, 10.0], [19.0, 3.0], [21.0, 3.0], [38.0, 10.0]]
OVER = [[2.0, 10.0], [8.0, 18.0], [32.0, 18.0], [38.0, 10.0]]


def check_smooth_route(segments, field, shape, tol=1e-9):
    """Independent checks of a smooth route: joined, tangent-continuous, inside the
    bounds, never in an obstacle (exactly, and by dense sampling), arcs of the shape."""
    assert segments
    for a, b in zip(segments[:-1], segments[1:], strict=True):
        np.testing.assert_allclose(a["to"], b["from"], atol=1e-9)
        np.testing.assert_allclose(_tangent(a, end=True), _tangent(b, end=False), atol=1e-7)
    for s in segments:
        if s["type"] == "arc":
            assert shape.kind == "circle" and s["radius"] == shape.semi_axes[0]
            for p in (s["from"], s["to"]):
                assert math.isclose(math.dist(p, s["center"]), s["radius"], rel_tol=1e-9)
        elif s["type"] == "ellipse_arc":
            assert shape.kind == "ellipse" and tuple(s["semi_axes"]) == shape.semi_axes
            for p in (s["from"], s["to"]):
                q = (np.asarray(p) - s["center"]) / s["semi_axes"]
                assert math.isclose(float(q @ q), 1.0, rel_tol=1e-9)
    assert not route_enters_obstacles(segments, field).any()
    total = segment_lengths(segments).sum()
    pts = sample_route(segments, min(total / 20000, min(shape.semi_axes) / 20))
    # the length formulas (r * angle, elliptic integrals) against the chords of the curve
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    assert total * (1 - 1e-6) < chords <= total * (1 + 1e-12)
    assert not points_in_obstacles(field.mins, field.maxs, pts, tol=-tol).any()
    if field.bounds is not None:
        assert (pts >= field.bounds[0] - tol).all() and (pts <= field.bounds[1] + tol).all()
    return pts


def _tangent(seg, end):
    if seg["type"] == "line":
        d = np.subtract(seg["to"], seg["from"])
        return d / np.linalg.norm(d)
    ab = np.full(2, seg["radius"]) if seg["type"] == "arc" else np.asarray(seg["semi_axes"])
    p = np.asarray(seg["to"] if end else seg["from"]) - seg["center"]
    q = p / ab                                    # unit circle point, parametric angle
    t = np.array([-q[1], q[0]]) * ab * (1 if seg["ccw"] else -1)
    return t / np.linalg.norm(t)


def test_small_radius_follows_the_straight_route_and_length_converges():
    f = parse_field(TWO_WAYS)
    straight = plan(f)
    assert straight.waypoints.tolist() == UNDER
    for r in (1e-3, 0.05, 0.3):
        p = plan(f, radius=r)
        assert p.waypoints.tolist() == UNDER
        check_smooth_route(p.segments, p.field, turn_shape(r))
        assert math.isclose(p.smooth_length, segment_lengths(p.segments).sum(), rel_tol=1e-12)
        assert p.smooth_length > straight.length
        assert math.isclose(p.length, straight.length, rel_tol=1e-12)
    # the detour of the smooth route is O(r): at each of the 2 corners the turn runs
    # 2π/3 + θ (corner) + 2 * π/3 (leave, comeback) instead of 2√3 straight
    r = 1e-3
    p = plan(f, radius=r)
    d1 = np.subtract(UNDER[1], UNDER[0])
    theta = math.atan2(-d1[1], d1[0])             # both turns are this angle (symmetry)
    extra = 2 * r * (4 * math.pi / 3 + theta - 2 * math.sqrt(3))
    assert math.isclose(p.smooth_length - straight.length, extra, rel_tol=1e-9)


def test_leave_and_comeback_points_are_sqrt3_radii_from_the_corner():
    r = 0.4
    p = plan(parse_field(TWO_WAYS), radius=r)
    lines = [s for s in p.segments if s["type"] == "line"]
    assert len(lines) == 3
    np.testing.assert_allclose(lines[0]["from"], UNDER[0])
    assert math.isclose(math.dist(lines[0]["to"], UNDER[1]), math.sqrt(3) * r)
    assert math.isclose(math.dist(lines[1]["from"], UNDER[1]), math.sqrt(3) * r)
    assert math.isclose(math.dist(lines[1]["to"], UNDER[2]), math.sqrt(3) * r)
    np.testing.assert_allclose(lines[2]["to"], UNDER[3])
    # three circles per corner: leave, corner (centred on the corner), comeback
    arcs = [s for s in p.segments if s["type"] == "arc"]
    assert len(arcs) == 6
    np.testing.assert_allclose(arcs[1]["center"], UNDER[1])
    np.testing.assert_allclose(arcs[4]["center"], UNDER[2])
    assert [a["ccw"] for a in arcs] == [False, True, False, False, True, False]


def test_no_circle_radius_takes_the_route_the_ellipse_takes():
    """Strongly anisotropic dynamics: the x axis needs 3 to stop, the y axis 0.3.
    The ellipse cannot make the two corners under the wall (2 apart), but can go over the
    cap (corners 24 apart, 0.5 head room); every circle radius either goes under or finds
    nothing (a circle small enough for the head room is small enough for the gap)."""
    f = parse_field(TWO_WAYS)
    shape = turn_shape(turn="ellipse", axis_limits=[3.0, 0.3])
    p = plan(f, turn="ellipse", axis_limits=[3.0, 0.3])
    assert p.waypoints.tolist() == OVER
    pts = check_smooth_route(p.segments, p.field, shape)
    assert pts[:, 1].max() > 18.0                     # it does use the head room
    assert {s["type"] for s in p.segments} == {"line", "ellipse_arc"}
    for r in np.geomspace(0.01, 20.0, 60):
        try:
            q = plan(f, radius=float(r))
        except NoPath:
            continue
        assert q.waypoints.tolist() != OVER, r
    # and the same limits as --axis-limits VX AX VY AY: v^2 / (2a)
    q = plan(f, turn="ellipse", axis_limits=[math.sqrt(6.0), 1.0, math.sqrt(0.6), 1.0])
    assert q.waypoints.tolist() == OVER
    assert math.isclose(q.smooth_length, p.smooth_length, rel_tol=1e-12)


def test_an_ellipse_with_equal_axes_is_the_circle():
    f = parse_field(TWO_WAYS)
    c = plan(f, radius=0.4)
    e = plan(f, turn="ellipse", axis_limits=[0.4, 0.4])
    assert c.waypoints.tolist() == e.waypoints.tolist()
    assert math.isclose(c.smooth_length, e.smooth_length, rel_tol=1e-12)


def test_too_large_radius_says_the_turning_radius_is_the_reason():
    f = parse_field(TWO_WAYS)
    with pytest.raises(NoPath, match="turning radius 0.6"):
        plan(f, radius=0.6)
    # a field with no route at all says so without blaming the radius
    walled = dict(TWO_WAYS, obstacles=TWO_WAYS["obstacles"] + [
        {"min": [35, -1], "max": [36, 19.5]}])
    with pytest.raises(NoPath) as e:
        plan(parse_field(walled), radius=0.1)
    assert "turning" not in str(e.value)


# --- the narrow passage (report figs. 4.4, 4.8-4.10) --------------------------------------

SLOT = [[1.0, 16.0], [5.0, 24.0], [5.0, 36.0], [2.0, 44.0]]       # through the 0.5 slot
CORRIDOR = [[1.0, 16.0], [8.0, 24.0], [8.0, 36.0], [2.0, 44.0]]   # round the barrier's end


@pytest.mark.parametrize("r", [0.05, 0.3, 0.5])
def test_narrow_passage_small_radius_goes_through_the_slot(r):
    """Fig. 4.8: very tight corners; the route of the straight-line planner is feasible.
    At r = 0.5 the corner circle just touches the far side of the 0.5-wide slot."""
    p = plan(load_field("narrow-passage"), radius=r)
    assert p.waypoints.tolist() == SLOT == plan(load_field("narrow-passage")).waypoints.tolist()
    check_smooth_route(p.segments, p.field, turn_shape(r))


@pytest.mark.parametrize("r", [0.51, 1.0, 2.0, 3.4])
def test_narrow_passage_larger_radius_takes_the_corridor(r):
    """Fig. 4.9: the corner circle no longer fits the slot; the wide corridor is taken."""
    p = plan(load_field("narrow-passage"), radius=r)
    assert p.waypoints.tolist() == CORRIDOR
    check_smooth_route(p.segments, p.field, turn_shape(r))
    # the slot route is not feasible with this radius: forcing it fails
    f = load_field("narrow-passage")
    corridor_closed = parse_field(dict(f.to_json(), obstacles=f.to_json()["obstacles"] + [
        {"min": [8.0, 30.0], "max": [13.0, 31.0]}]))
    with pytest.raises(NoPath, match=f"turning radius {r:g}"):
        plan(corridor_closed, radius=r)


@pytest.mark.parametrize("r", [3.5, 5.0, 20.0])
def test_narrow_passage_too_large_radius_is_no_path_because_of_the_radius(r):
    """Fig. 4.10: no route can be created; the message names the turning radius."""
    with pytest.raises(NoPath, match=f"turning radius {r:g}"):
        plan(load_field("narrow-passage"), radius=r)


def test_narrow_passage_with_the_rigs_turning_ellipse():
    """The default rig's limits (shoulder 2.5 deg/s, 10 deg/s²; z 20 mm/s, 60 mm/s²) give
    semi-axes 0.3125 deg x 3.33 mm: narrow across the slot, long along it."""
    shape = turn_shape(turn="ellipse", axis_limits=[2.5, 10.0, 20.0, 60.0])
    p = plan(load_field("narrow-passage"), turn="ellipse", axis_limits=[2.5, 10.0, 20.0, 60.0])
    assert p.waypoints.tolist() == SLOT
    check_smooth_route(p.segments, p.field, shape)
    # a circle as wide as the ellipse is long cannot use the slot
    assert plan(load_field("narrow-passage"), radius=shape.semi_axes[1]).waypoints.tolist() \
        == CORRIDOR


# --- the search against brute force ------------------------------------------------------

def _brute_force(graph, field, r, max_corners=4):
    """Shortest feasible smooth route by enumerating node paths and turning senses, with
    the three circles placed by their closed form and the arcs checked by dense sampling
    (independent of the planner's vectorized geometry and exact arc test)."""
    pts = graph.points
    n = len(pts)
    adj = {k: set() for k in range(n)}
    for a, b in graph.edges.tolist():
        adj[a].add(b)
        adj[b].add(a)
    s, g = graph.start, graph.goal
    best = math.inf
    sq3 = math.sqrt(3.0)

    def free(samples):
        bad = points_in_obstacles(field.mins, field.maxs, samples, tol=-1e-7)
        lo, hi = field.bounds
        out = ((samples < lo - 1e-7) | (samples > hi + 1e-7)).any(axis=1)
        return not (bad.any() or out.any())

    def arc_pts(c, a0, sweep, sense):
        t = a0 + sense * np.linspace(0.0, sweep, 400)
        return np.asarray(c) + r * np.stack([np.cos(t), np.sin(t)], 1)

    memo = {}

    def corner_cost(prev, node, nxt, sense):
        key = (prev, node, nxt, sense)
        if key not in memo:
            memo[key] = _corner_cost(prev, node, nxt, sense)
        return memo[key]

    def _corner_cost(prev, node, nxt, sense):
        i = pts[node]
        d1 = (i - pts[prev]) / np.linalg.norm(i - pts[prev])
        d2 = (pts[nxt] - i) / np.linalg.norm(pts[nxt] - i)
        left = lambda v: np.array([-v[1], v[0]])  # noqa: E731
        lpt, ept = i - sq3 * r * d1, i + sq3 * r * d2
        cl, ce = lpt - sense * r * left(d1), ept - sense * r * left(d2)
        tl, te = (cl + i) / 2, (ce + i) / 2
        ang = lambda v: math.atan2(v[1], v[0])  # noqa: E731
        a_l, a_e = ang(tl - i), ang(te - i)
        sweep = (sense * (a_e - a_l)) % (2 * math.pi)
        # the corner circle is split at the outward bisector of the obstacle corner
        out = None
        for q in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            probe = i + 1e-6 * np.array(q)
            if points_in_obstacles(field.mins, field.maxs, probe[None])[0]:
                out = ang(-np.array(q, float))
        if out is None:
            return math.inf
        first = (sense * (out - a_l)) % (2 * math.pi)
        if first > math.pi or sweep - first > math.pi or first > sweep:
            return math.inf
        arcs = [arc_pts(cl, ang(lpt - cl), math.pi / 3, -sense),
                arc_pts(i, a_l, sweep, sense),
                arc_pts(ce, ang(te - ce), math.pi / 3, -sense)]
        if not free(np.concatenate(arcs)):
            return math.inf
        return r * (2 * math.pi / 3 + sweep) - 2 * sq3 * r

    def walk(path):
        for nxt in adj[path[-1]]:
            if nxt in path or nxt == s:
                continue
            if nxt == g:
                score(path + [g])
            elif len(path) - 1 < max_corners:
                walk(path + [nxt])

    def score(route):
        nonlocal best
        corners = route[1:-1]
        for senses in np.ndindex(*([2] * len(corners))):
            total = 0.0
            for k, node in enumerate(corners):
                c = corner_cost(route[k], node, route[k + 2], 1 - 2 * senses[k])
                total += c
                if not math.isfinite(total):
                    break
            if not math.isfinite(total):
                continue
            pairs = list(zip(route[:-1], route[1:], strict=True))
            legs = [np.linalg.norm(pts[b] - pts[a]) for a, b in pairs]
            need = [sq3 * r * ((a not in (s, g)) + (b not in (s, g))) for a, b in pairs]
            if any(n_ > leg + 1e-9 for n_, leg in zip(need, legs, strict=True)):
                continue
            best = min(best, total + sum(legs))

    walk([s])
    return best


def small_random_field(seed, n):
    """``n`` random boxes (possibly overlapping) in a 12 x 12 field, corner to corner."""
    rng = np.random.default_rng(seed)
    lo = rng.uniform(1, 9, (n, 2))
    hi = lo + rng.uniform(0.5, 2.5, (n, 2))
    return parse_field({"bounds": [0, 0, 12, 12],
                        "obstacles": [{"min": a.tolist(), "max": b.tolist()}
                                      for a, b in zip(lo, hi, strict=True)],
                        "start": [0.5, 0.5], "goal": [11.5, 11.5]})


@pytest.mark.parametrize("seed, r", [(1, 0.15), (2, 0.3), (3, 0.5), (4, 0.25), (5, 0.8),
                                     (6, 0.4), (7, 0.2), (8, 0.6), (9, 0.35), (10, 0.45),
                                     (11, 1.0), (12, 0.1)])
def test_search_matches_brute_force_on_small_fields(seed, r):
    f = small_random_field(seed, 5)
    straight = plan(f)
    want = _brute_force(straight.graph, straight.field, r)
    if math.isinf(want):
        with pytest.raises(NoPath):
            turning_dijkstra(straight.graph, straight.field, turn_shape(r))
        return
    got = turning_dijkstra(straight.graph, straight.field, turn_shape(r))
    assert math.isclose(got.smooth_length, want, rel_tol=1e-9)
    check_smooth_route(got.segments, straight.field, turn_shape(r))


@pytest.mark.parametrize("seed", range(8))
def test_pruning_loses_no_turning_route(seed):
    """Turns are placed on tangent connections, which pruning keeps: the search on the
    graph before pruning finds nothing shorter (nor anything where pruned finds none)."""
    f = small_random_field(100 + seed, 6)
    for r in (0.3, 0.8):
        lengths = []
        for prune in (True, False):
            try:
                lengths.append(plan(f, radius=r, prune=prune).smooth_length)
            except NoPath:
                lengths.append(math.inf)
        assert lengths[0] == pytest.approx(lengths[1], rel=1e-12)
