"""3D fields (beyond the report, §8): the edge-subdivision visibility graph, its exact
segment test (seams of every kind), the error bound of the spacing, the 3D plan command
and its picture, and the three-axis rig configuration."""

import json
import math

import numpy as np
import pytest

from shovel.config.errors import GoalInObstacle, InvalidField, NoPath, OutOfBounds
from shovel.daemon.cli import main
from shovel.planning.coarse.boxes import direction_blocked, direction_code, solid_boxes
from shovel.planning.coarse.field import load_field, parse_field, points_in_obstacles
from shovel.planning.coarse.planner import plan, polyline_length
from shovel.planning.coarse.search import dijkstra
from shovel.planning.coarse.visibility import (
    SegmentTest,
    VisibilityGraph,
    segments_clear,
    visibility_graph,
)
from shovel.planning.coarse.visibility3d import DEFAULT_PIECES, edge_points, graph_nodes_3d

#: The over-the-wall case: start, goal and the exact shortest length (unfold the wall).
WALL_LENGTH = math.sqrt((2 * math.sqrt(20) + 2) ** 2 + 8 ** 2)


def field(obstacles, start=None, goal=None, bounds=None):
    obj = {"obstacles": [{"min": lo, "max": hi} for lo, hi in obstacles]}
    for key, v in (("start", start), ("goal", goal), ("bounds", bounds)):
        if v is not None:
            obj[key] = v
    return parse_field(obj, source="test")


# sampling oracle: on fields and segments of half-integer coordinates in [0, 5] every
# breakpoint of a segment against a box is a multiple of 1/840 of it, so the midpoints of
# 840 equal pieces meet every piece of the segment: the union-interior test on them is exact
_T = (np.arange(840) + 0.5) / 840


def sampled_clear(p, q, f):
    mins, maxs = solid_boxes(f.mins, f.maxs)
    out = np.ones(len(p), dtype=bool)
    for k in range(len(p)):
        pts = p[k] + _T[:, None] * (q[k] - p[k])
        out[k] = not points_in_obstacles(mins, maxs, pts).any()
    return out


def grid_field(rng, n):
    lo = rng.integers(0, 4, (n, 3))
    size = rng.integers(1, 3, (n, 3))
    return field([(a.tolist(), (a + s).tolist()) for a, s in zip(lo, size, strict=True)])


# --- known answers ---------------------------------------------------------------------

def test_over_the_wall_has_the_unfolded_length_and_bends_inside_the_top_edges():
    f = load_field("over-the-wall-3d")
    assert f.dim == 3
    h = 1 / 16
    p = plan(f, edge_spacing=h, count_unpruned=False)
    # the graph route is a free route (never shorter) within the bound 2 bends x h
    assert WALL_LENGTH - 1e-12 <= p.length <= WALL_LENGTH + 2 * h
    assert p.length - WALL_LENGTH < 1e-3                    # second order in practice
    w = p.waypoints
    assert len(w) == 4 and p.bends_on_edges == 2
    assert w[1][[0, 2]].tolist() == [4, 3] and w[2][[0, 2]].tolist() == [6, 3]
    # the exact bends (unfolding): y = -3 + 8 s / S at s = sqrt(20), sqrt(20) + 2
    s_total = 2 * math.sqrt(20) + 2
    for got, s in ((w[1][1], math.sqrt(20)), (w[2][1], math.sqrt(20) + 2)):
        assert abs(got - (-3 + 8 * s / s_total)) <= h
    # over the top edge is shorter than any way round a corner of the wall
    corners = plan(f, edge_spacing=math.inf)
    assert corners.length > p.length + 0.5
    assert all(abs(w[1]) == 10 for w in corners.waypoints[1:-1])   # round an end
    around = math.hypot(4, 13) + 2 + math.hypot(4, 5)          # round the end y = 10
    assert WALL_LENGTH < around


def test_error_falls_as_the_spacing_shrinks_and_stays_within_k_h():
    f = load_field("over-the-wall-3d")
    errors = []
    for h in (8, 4, 2, 1, 0.5, 0.25, 0.125):
        p = plan(f, edge_spacing=h, slide=False)      # the graph's own route
        err = p.length - WALL_LENGTH
        assert -1e-12 <= err <= 2 * h            # k = 2 bends inside edges
        errors.append(err)
    assert all(b <= a + 1e-12 for a, b in zip(errors, errors[1:], strict=False))  # nested
    assert errors[-1] < errors[0] / 100
    # the bends slid along the top edges: the unfolded length at any spacing
    for h in (8, 1, None):
        assert abs(plan(f, edge_spacing=h).length - WALL_LENGTH) < 1e-9


@pytest.mark.slow   # against a sampling oracle
def test_bound_against_a_fine_reference_on_random_fields():
    rng = np.random.default_rng(7)
    for _ in range(3):
        n = int(rng.integers(3, 6))
        lo = rng.uniform(1, 7, (n, 3))
        size = rng.uniform(1.5, 3, (n, 3))
        f = field([(a.tolist(), (a + s).tolist()) for a, s in zip(lo, size, strict=True)],
                  [0.2, 0.3, 0.1], [9.7, 9.9, 9.8], [0, 0, 0, 10, 10, 10])
        ref = plan(f, edge_spacing=1 / 8, count_unpruned=False, slide=False)
        k = ref.bends_on_edges
        previous = math.inf
        for h in (4, 2, 1, 0.5):
            length = plan(f, edge_spacing=h, count_unpruned=False, slide=False).length
            assert length - ref.length <= k * h + 1e-9
            assert length <= previous + 1e-12        # nested node sets: never longer
            previous = length
        assert route_is_free(ref)


def route_is_free(p) -> bool:
    w = p.waypoints
    return bool(np.all(segments_clear(w[:-1], w[1:], p.field))
                and np.all(sampled_free(w, p.field)))


def sampled_free(w, f):
    mins, maxs = solid_boxes(f.mins, f.maxs)
    t = np.linspace(0, 1, 2001)[1:-1, None]
    return [not points_in_obstacles(mins, maxs, a + t * (b - a)).any()
            for a, b in zip(w[:-1], w[1:], strict=True)]


def test_truck_field_clears_the_bank_and_the_truck_side():
    f = load_field("truck-3d")
    p = plan(f)
    assert route_is_free(p)
    assert p.waypoints[0].tolist() == [2, 15, 18] and p.waypoints[-1].tolist() == [17, 55, 15]
    # it has to rise above the truck's near side (75 mm) between swing 13 and 14 deg
    top = max(w[1] for w in p.waypoints if 13 <= w[0] <= 14)
    assert top >= 75
    finer = plan(f, edge_spacing=2.0, count_unpruned=False)
    assert finer.length <= p.length and route_is_free(finer)


# --- exactness of the segment test -------------------------------------------------------

@pytest.mark.slow   # against a sampling oracle
def test_segments_match_the_sampling_oracle_on_grid_fields():
    rng = np.random.default_rng(0)
    for _ in range(25):
        f = grid_field(rng, int(rng.integers(1, 6)))
        p = rng.integers(0, 11, (160, 3)) / 2
        q = rng.integers(0, 11, (160, 3)) / 2
        q[:60, 0] = p[:60, 0]           # many segments in face planes, along edges
        q[:30, 1] = p[:30, 1]
        assert np.array_equal(segments_clear(p, q, f), sampled_clear(p, q, f))


def test_prepared_segment_test_matches_the_oracle_also_beyond_its_scale():
    """SegmentTest (the field's scale, boxes and seams found once; the graph's, reused
    by the slide) answers as segments_clear and the sampling oracle, also for segments
    reaching past the scale it was made at (then it falls back to the one-shot test)."""
    rng = np.random.default_rng(5)
    for _ in range(15):
        f = grid_field(rng, int(rng.integers(1, 6)))
        p = rng.integers(0, 11, (160, 3)) / 2
        q = rng.integers(0, 11, (160, 3)) / 2
        q[:60, 0] = p[:60, 0]
        q[:30, 1] = p[:30, 1]
        test = SegmentTest.of(f, p, q)
        assert test.scale == 8.0                       # coordinates up to 5
        q[150:] = q[150:] * 2.0 + 1.0                  # up to 11: past the scale of 8
        want = segments_clear(p, q, f)
        assert np.array_equal(test(p, q), want)
        assert np.array_equal(want[:150], sampled_clear(p[:150], q[:150], f))
    g = field([([0, 0, 0], [1, 1, 1])], start=[-1, -1, -1], goal=[2, 2, 2])
    graph = visibility_graph(g, g.start, g.goal)
    assert graph.segment_test.scale == 4.0 and graph.segment_test.original is g


def test_seams_of_every_kind_are_blocked():
    # two boxes sharing the face z = 1: a segment lying in it is blocked, beside it free
    two = field([([0, 0, 0], [2, 2, 1]), ([1, 0, 1], [3, 2, 2])])
    p = np.array([[0.2, 1, 1], [1.5, 0.5, 1], [1.5, -1, 1], [2.5, 1, 1]], dtype=float)
    q = np.array([[0.9, 1, 1], [1.5, 1.5, 1], [1.5, 3, 1], [3.5, 1, 1]], dtype=float)
    assert segments_clear(p, q, two).tolist() == [True, False, False, True]
    # four boxes round the edge x = y = 1: blocked along it; three or two diagonal: free
    quads = [([0, 0, 0], [1, 1, 2]), ([1, 0, 0], [2, 1, 2]), ([0, 1, 0], [1, 2, 2]),
             ([1, 1, 0], [2, 2, 2])]
    along = (np.array([[1.0, 1.0, 0.5]]), np.array([[1.0, 1.0, 1.5]]))
    assert not segments_clear(*along, field(quads))[0]
    assert segments_clear(*along, field(quads[:3]))[0]
    assert segments_clear(*along, field([quads[0], quads[3]]))[0]
    # running along a single box's edge or face, or through its corner, is allowed
    one = field([([0, 0, 0], [1, 1, 1])])
    p = np.array([[0, 0, -1], [-1, 0.5, 1], [-1, -1, -1]], dtype=float)
    q = np.array([[0, 0, 2], [2, 0.5, 1], [0, 0, 0]], dtype=float)
    assert segments_clear(p, q, one).all()
    assert not segments_clear(np.array([[-1.0, 0.5, 0.5]]), np.array([[2.0, 0.5, 0.5]]),
                              one)[0]


def test_direction_table_matches_small_steps():
    rng = np.random.default_rng(3)
    for _ in range(10):
        f = grid_field(rng, int(rng.integers(1, 6)))
        mins, maxs = solid_boxes(f.mins, f.maxs)
        pts = rng.integers(0, 11, (60, 3)) / 2
        table = direction_blocked(pts, mins, maxs)
        signs = np.array([(c // 9 - 1, (c // 3) % 3 - 1, c % 3 - 1) for c in range(27)])
        assert np.array_equal(direction_code(signs), np.arange(27))
        for c, s in enumerate(signs):
            stepped = pts + 1e-3 * s[None, :]
            assert np.array_equal(table[:, c], points_in_obstacles(mins, maxs, stepped))


@pytest.mark.slow
def test_graph_matches_a_brute_force_reference():
    rng = np.random.default_rng(11)
    for trial in range(8):
        f = grid_field(rng, int(rng.integers(2, 6)))
        mins, maxs = solid_boxes(f.mins, f.maxs)
        while True:
            s = rng.integers(0, 11, 3) / 2 - 0.5
            g = rng.integers(0, 11, 3) / 2 + 0.5
            if not points_in_obstacles(mins, maxs, np.stack([s, g])).any():
                break
        spacing = (math.inf, 1.0)[trial % 2]
        graph = visibility_graph(f, s, g, spacing=spacing, prune=False)
        pts = graph.points
        i, j = np.triu_indices(len(pts), 1)
        ref = sampled_clear(pts[i], pts[j], f)
        edges = set(map(tuple, graph.edges.tolist()))
        got = np.array([(a, b) in edges for a, b in zip(i, j, strict=True)])
        assert not np.any(got & ~ref)                  # every edge is free
        # the only free pairs left out run along a line through another node
        for k in np.nonzero(ref & ~got)[0]:
            assert np.count_nonzero(pts[j[k]] - pts[i[k]]) == 1
        full = VisibilityGraph(points=pts, edges=np.stack([i[ref], j[ref]], axis=1),
                               lengths=np.linalg.norm(pts[j[ref]] - pts[i[ref]], axis=1),
                               start=0, goal=1, edges_unpruned=int(ref.sum()))
        lengths = []
        for gr in (full, graph, visibility_graph(f, s, g, spacing=spacing)):
            try:
                lengths.append(dijkstra(gr, 0, 1)[1])
            except NoPath:
                lengths.append(math.inf)
        assert lengths[0] == pytest.approx(lengths[1], abs=1e-9)   # lossless filter
        assert lengths[2] == pytest.approx(lengths[1], abs=1e-9)   # and pruning here


def test_literal_eps_pruning_agrees_with_the_exact_limit():
    f = load_field("truck-3d")
    exact = plan(f, edge_spacing=8.0)
    literal = plan(f, edge_spacing=8.0, eps=1e-6)
    assert literal.length == pytest.approx(exact.length, rel=1e-12)
    assert exact.edges_pruned > 0


# --- nodes -------------------------------------------------------------------------------

def test_edge_points_are_dyadic_nested_and_clipped_to_the_bounds():
    lo, hi = np.array([[0.0, 0, 0]]), np.array([[3.0, 1, 1]])
    coarse, h1, _ = edge_points(lo, hi, None, 1.0)
    fine, h2, _ = edge_points(lo, hi, None, 0.5)
    assert h1 == 1.0 and h2 == 0.5         # long edges: 4 and 8 pieces, short: 1 and 2
    assert len(coarse) == 4 * 5 + 8 * 2 and len(fine) == 4 * 9 + 8 * 3
    as_set = {tuple(p) for p in fine}
    assert {tuple(p) for p in coarse} <= as_set
    default, h, pieces = edge_points(lo, hi, None, None)
    assert h == 3 / DEFAULT_PIECES and pieces == DEFAULT_PIECES
    many = np.arange(400.0)[:, None] * np.ones(3) * 10     # 400 boxes: 4800 edges
    _, _, pieces = edge_points(many, many + 1, None, None)
    assert pieces == 1                                    # over the budget: corners only
    bounded, _, _ = edge_points(lo, hi, np.array([[0.0, 0, 0], [2.0, 5, 5]]), 1.0)
    assert bounded[:, 0].max() == 2.0                # the edge ends where it leaves them
    f = field([([0, 0, 0], [2, 2, 2]), ([2, 0, 0], [4, 2, 2])], [-1, -1, -1], [5, 5, 5])
    nodes = graph_nodes_3d(f, f.start, f.goal, 1.0)
    inner = nodes.points[2:]
    # points on the shared face's edges inside the union are not nodes
    assert not any(p[0] == 2 and 0 < p[1] < 2 and 0 < p[2] < 2 for p in inner)
    assert nodes.on_edge[:2].tolist() == [False, False]


# --- the plan: 2D unchanged, typed failures, the command ---------------------------------

def test_2d_fields_are_unchanged():
    f = load_field("one-block")
    p = plan(f)
    assert p.waypoints.tolist() == [[1, 24], [3, 14], [5, 14], [7, 24]]
    assert plan(f, edge_spacing=0.5).waypoints.tolist() == p.waypoints.tolist()
    assert not hasattr(p, "edge_spacing")


def test_3d_failures_are_typed():
    room = [([0, 0, 0], [4, 4, 1]), ([0, 0, 3], [4, 4, 4]), ([0, 0, 1], [1, 4, 3]),
            ([3, 0, 1], [4, 4, 3]), ([1, 0, 1], [3, 1, 3]), ([1, 3, 1], [3, 4, 3])]
    with pytest.raises(NoPath, match="edge spacing|finer"):
        plan(field(room, [2, 2, 2], [8, 8, 8]))
    with pytest.raises(GoalInObstacle):
        plan(field(room, [8, 8, 8], [0.5, 2, 2]))
    with pytest.raises(OutOfBounds):
        plan(field([], [0, 0, 0], [1, 1, 1], [0, 0, 0, 2, 2, 2]), start=[3, 1, 1])
    with pytest.raises(InvalidField, match="spacing"):
        plan(field([], [0, 0, 0], [1, 1, 1]), edge_spacing=0)
    with pytest.raises(InvalidField, match="3 numbers"):
        plan(field([], [0, 0, 0], [1, 1, 1]), goal=[1, 1])
    big = field([([0, 0, 0], [1000, 1000, 1000])], [-1, -1, -1], [1001, 1001, 1001])
    with pytest.raises(InvalidField, match="limit"):
        plan(big, edge_spacing=1.0)


def test_margin_grows_the_boxes_in_3d():
    f = load_field("over-the-wall-3d")
    p = plan(f, margin=0.5, edge_spacing=0.25)
    assert p.field.margin == 0.5 and p.length > plan(f, edge_spacing=0.25).length
    assert all(w[2] in (3.5,) for w in p.waypoints[1:-1])   # over the grown top


def run_json(capsys, *argv):
    code = main(["plan", *argv, "--json"])
    return code, json.loads(capsys.readouterr().out)


def test_plan_command_on_a_3d_field(capsys, tmp_path):
    code, out = run_json(capsys, "over-the-wall-3d", "--edge-spacing", "0.125")
    assert code == 0 and out["dim"] == 3 and len(out["waypoints"][0]) == 3
    assert out["length"] == pytest.approx(WALL_LENGTH, abs=0.25)
    assert out["edge_spacing"] == 0.125 and out["bends_on_edges"] == 2
    assert out["length"] == pytest.approx(polyline_length(np.array(out["waypoints"])))
    code, out = run_json(capsys, "over-the-wall-3d", "--start", "0", "0", "1",
                         "--goal", "10", "0", "1")
    assert code == 0 and out["waypoints"][1] == [4, 0, 3]     # edge midpoints are nodes
    assert out["length"] == pytest.approx(2 * math.sqrt(20) + 2)
    code, out = run_json(capsys, "over-the-wall-3d", "--start", "0", "0")
    assert code == 2 and out["error"] == "invalid_field" and "3 numbers" in out["message"]
    code, out = run_json(capsys, "over-the-wall-3d", "--edge-spacing", "-1")
    assert code == 2 and out["error"] == "invalid_field"
    png = tmp_path / "wall.png"
    code, out = run_json(capsys, "truck-3d", "--plot", str(png))
    assert code == 0 and png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 50_000
    fail = tmp_path / "fail.png"
    code, out = run_json(capsys, "over-the-wall-3d", "--start", "5", "0", "1",
                         "--plot", str(fail))
    assert code == 2 and out["error"] == "start_in_obstacle"
    assert fail.read_bytes()[:4] == b"\x89PNG"


def test_human_summary_names_the_spacing(capsys):
    assert main(["plan", "truck-3d"]) == 0
    text = capsys.readouterr().out
    assert "truck-3d: route of length" in text and "each edge in 4 pieces" in text


def test_three_axis_rig_extends_the_default():
    from shovel.config import CONFIG_DIR
    from shovel.config.rig import load_config

    base, rig3d = load_config(), load_config(CONFIG_DIR / "rig3d.toml")
    assert rig3d.plane == ("shoulder", "z", "elbow")
    assert rig3d.axes == base.axes and rig3d.step == base.step
    for table in ("limits", "driver", "daemon", "log", "bus", "mpc", "ident"):
        assert getattr(rig3d, table) == getattr(base, table), table   # inherited whole
    assert rig3d.field_path.name == "truck-3d.json"
    assert load_field(rig3d.field_path).dim == 3


def test_extends_errors_are_typed(tmp_path):
    from shovel.config.errors import InvalidConfig
    from shovel.config.rig import load_config

    loop = tmp_path / "a.toml"
    loop.write_text('extends = "a.toml"\n')
    with pytest.raises(InvalidConfig, match="deep"):
        load_config(loop)
    bad = tmp_path / "b.toml"
    bad.write_text("extends = 3\n")
    with pytest.raises(InvalidConfig, match="extends"):
        load_config(bad)
    missing = tmp_path / "c.toml"
    missing.write_text('extends = "nope.toml"\n')
    with pytest.raises(InvalidConfig, match="no such"):
        load_config(missing)


# --- turning limits in 3D -----------------------------------------------------------------

def smooth_route_is_free(p) -> bool:
    from shovel.planning.coarse.turning import route_enters_obstacles
    from shovel.planning.coarse.turning3d import _dense

    segs = p.segments
    if route_enters_obstacles(segs, p.field).any():
        return False
    pts = np.concatenate([_dense(s, 400) for s in segs])
    mins, maxs = solid_boxes(p.field.mins, p.field.maxs)
    lo, hi = p.field.bounds
    # deeper than rounding: arcs are tangent to faces where they join a leg lying in one
    return bool(not points_in_obstacles(mins + 1e-9, maxs - 1e-9, pts).any()
                and np.all((pts >= lo - 1e-9) & (pts <= hi + 1e-9)))


def check_smooth(p):
    from shovel.planning.coarse.turning import segment_lengths
    from shovel.planning.coarse.turning3d import _dense

    segs = p.segments
    assert segs[0]["from"] == p.waypoints[0].tolist()
    assert np.allclose(segs[-1]["to"], p.waypoints[-1], atol=1e-12)
    for a, b in zip(segs[:-1], segs[1:], strict=True):        # continuous and smooth
        assert math.dist(a["to"], b["from"]) < 1e-9
        da, db = _dense(a, 4000), _dense(b, 4000)
        ta, tb = da[-1] - da[-2], db[1] - db[0]
        assert ta @ tb / np.linalg.norm(ta) / np.linalg.norm(tb) > 1 - 1e-5
    assert segment_lengths(segs).sum() == pytest.approx(p.smooth_length, rel=1e-12)
    dense = np.concatenate([_dense(s, 4000) for s in segs])
    measured = np.sum(np.linalg.norm(np.diff(dense, axis=0), axis=1))
    assert measured == pytest.approx(p.smooth_length, rel=1e-6)
    assert p.smooth_length > p.length
    assert smooth_route_is_free(p)


def test_turning_sphere_over_the_wall_and_too_large_a_radius():
    f = load_field("over-the-wall-3d")
    p = plan(f, radius=0.5, edge_spacing=1.0)
    assert [w[[0, 2]].tolist() for w in p.waypoints[1:-1]] == [[4, 3], [6, 3]]
    assert sum(s["type"] == "arc" for s in p.segments) == 6
    check_smooth(p)
    # two bends need 2 sqrt(3) r between them: a larger radius crosses the 2-wide top
    # diagonally, farther from the straight route
    wide = plan(f, radius=1.5, edge_spacing=1.0)
    a, b = wide.waypoints[1:3]
    assert a[[0, 2]].tolist() == [4, 3] and b[[0, 2]].tolist() == [6, 3]
    assert np.linalg.norm(b - a) >= 2 * math.sqrt(3) * 1.5 > np.linalg.norm(
        p.waypoints[2] - p.waypoints[1])
    check_smooth(wide)
    with pytest.raises(NoPath, match="turning radius 6"):
        plan(f, radius=6.0, edge_spacing=1.0)


def test_a_larger_turning_radius_takes_another_route_in_the_truck_field():
    f = load_field("truck-3d")
    small, large = plan(f, radius=0.3), plan(f, radius=1.0)
    check_smooth(small)
    check_smooth(large)
    top = [max(w[1] for w in p.waypoints[1:-1]) for p in (small, large)]
    assert top[0] == 75 and top[1] == 95        # over the truck's side / over the cab
    assert large.smooth_length > small.smooth_length


def test_turning_ellipsoid_from_the_three_axis_rig(capsys):
    from shovel.config import CONFIG_DIR
    from shovel.config.rig import load_config
    from shovel.planning.coarse.space import space_of
    from shovel.planning.coarse.turning import turn_shape

    limits = space_of(3).axis_limits(load_config(CONFIG_DIR / "rig3d.toml"))
    shape = turn_shape(turn="ellipse", axis_limits=limits, dim=3)
    assert shape.semi_axes == (2.5 ** 2 / 20, 20 ** 2 / 120, 4 ** 2 / 40)
    f = load_field("truck-3d")
    p = plan(f, turn="ellipse", axis_limits=limits)
    assert all(s["type"] in ("line", "ellipse_arc") for s in p.segments)
    check_smooth(p)
    assert p.waypoints.tolist() != plan(f).waypoints.tolist()
    code, out = run_json(capsys, "truck-3d", "--turn", "ellipse", "--sample", "2")
    assert code == 0 and out["turn"] == {"turn": "ellipse", "semi_axes": list(shape.semi_axes)}
    assert out["smooth_length"] == pytest.approx(p.smooth_length, rel=1e-12)
    samples = np.array(out["samples"])
    assert samples.shape[1] == 3 and np.all(np.linalg.norm(np.diff(samples, axis=0),
                                                           axis=1) <= 2 + 1e-9)
    code, out = run_json(capsys, "truck-3d", "--turn", "ellipse", "--axis-limits", "1", "2")
    assert code == 2 and out["error"] == "invalid_config"
    with pytest.raises(Exception, match="three plane axes"):
        space_of(3).axis_limits(load_config())


def random_arc_planes(rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
    """``m`` random arc planes, each spanned by a unit ``u`` and a unit ``w`` normal to it."""
    u = rng.normal(size=(m, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(u, rng.normal(size=(m, 3)))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    return u, w


def test_arcs_against_boxes_match_sampling():
    from shovel.planning.coarse.turning3d import Arcs, arcs_enter_boxes_3d

    rng = np.random.default_rng(5)
    m = 400
    u, w = random_arc_planes(rng, m)
    u[:100], w[:100] = [1, 0, 0], [0, 1, 0]           # arcs in axis planes too
    arcs = Arcs(rng.uniform(-1, 1, (m, 3)), u, w, rng.uniform(-4, 4, m),
                rng.uniform(0, 2 * math.pi, m), rng.choice([-1.0, 1.0], m))
    lo = rng.uniform(-1.5, 1.0, (3, 3))
    hi = lo + rng.uniform(0.2, 1.0, (3, 3))
    got = arcs_enter_boxes_3d(arcs, lo, hi, 1e-9)
    tau = np.linspace(0, 1, 4001)
    for k in range(m):
        pts = arcs.take(np.full(tau.size, k)).point(tau * arcs.sweep[k])
        inside = np.any(np.all((pts[:, None, :] > lo + 1e-6) & (pts[:, None, :] < hi - 1e-6),
                               axis=2))
        assert got[k] or not inside
        if got[k]:     # entering by more than a sliver shows up in the samples
            deep = np.any(np.all((pts[:, None, :] > lo - 1e-3) & (pts[:, None, :] < hi + 1e-3),
                                 axis=2))
            assert deep


def test_elliptic_arc_lengths_match_integration():
    from shovel.planning.coarse.turning3d import Arcs, ellipse_arc_lengths

    rng = np.random.default_rng(2)
    m = 50
    u, w = random_arc_planes(rng, m)
    arcs = Arcs(np.zeros((m, 3)), u, w, rng.uniform(-4, 4, m), rng.uniform(0, 2 * math.pi, m),
                rng.choice([-1.0, 1.0], m))
    scale = np.array([0.3, 3.0, 1.2])
    got = ellipse_arc_lengths(scale, arcs)
    tau = np.linspace(0, 1, 20001)
    for k in range(m):
        pts = arcs.take(np.full(tau.size, k)).point(tau * arcs.sweep[k]) * scale
        assert got[k] == pytest.approx(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)),
                                       rel=1e-6)
    assert np.array_equal(ellipse_arc_lengths(np.full(3, 2.0), arcs), 2.0 * arcs.sweep)
