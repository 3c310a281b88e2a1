"""Reference generation over the horizon (report §7.1)."""

import numpy as np
import pytest

from shovel.config.errors import InvalidConfig
from shovel.planning.control.reference import (
    cumulative_steps,
    horizon_corners,
    reference_points,
    step_length,
)

# the report's example: corners 1.8, 1.3 and 4.1 steps apart (isotropic step 1)
P0 = np.array([0.0, 0.0])
C1, C2, C3 = np.array([1.8, 0.0]), np.array([1.8, 1.3]), np.array([5.9, 1.3])
ROUTE = np.stack([C1, C2, C3])


def test_report_example_method_2():
    ref = reference_points(ROUTE, 2, P0, 1.0, 5)
    np.testing.assert_allclose(ref, [C1, C2, C2, C3, C3])


def test_report_example_method_3():
    ref = reference_points(ROUTE, 3, P0, 1.0, 5)
    np.testing.assert_allclose(ref, [C3] * 5)


def test_report_example_with_per_axis_velocities():
    # the same example where the slower axis sets the steps: x moves 2 per step, y 0.5
    sd = np.array([2.0, 0.5])
    route = np.array([[3.6, 0.0], [3.6, 0.65], [11.8, 0.65]])   # 1.8, 1.3, 4.1 steps
    np.testing.assert_allclose(cumulative_steps(route, P0, sd), [1.8, 3.1, 7.2])
    np.testing.assert_allclose(reference_points(route, 2, P0, sd, 5),
                               route[[0, 1, 1, 2, 2]])
    np.testing.assert_allclose(reference_points(route, 3, P0, sd, 5), route[[2] * 5])
    np.testing.assert_array_equal(horizon_corners(route, P0, sd, 5), [0, 1, 1, 2, 2])


def test_step_length_slower_axis_relative_to_direction():
    sd = np.array([2.0, 0.5])
    assert step_length([1, 0], sd) == pytest.approx(2.0)
    assert step_length([0, -1], sd) == pytest.approx(0.5)
    # diagonal: y needs |0.707| / 0.5 = 1.41 steps per unit, x only 0.35: y limits
    assert step_length([1, 1], sd) == pytest.approx(0.5 * np.sqrt(2))


def test_method_1_points_one_step_apart_cutting_corners_within_a_step():
    route = np.array([[2.5, 0.0], [2.5, 3.0]])
    ref = reference_points(route, 1, P0, 1.0, 5)
    # along x: 1, 2; then 2.5 is only half a step ahead: on from (2, 0) towards (2.5, 3)
    np.testing.assert_allclose(ref[:2], [[1, 0], [2, 0]])
    d = route[1] - ref[1]
    np.testing.assert_allclose(ref[2], ref[1] + d / np.linalg.norm(d))
    np.testing.assert_allclose(np.linalg.norm(np.diff(ref[2:4], axis=0)), 1.0)
    # the goal is held once reached
    far = reference_points(np.array([[1.5, 0.0]]), 1, P0, 1.0, 4)
    np.testing.assert_allclose(far, [[1, 0], [1.5, 0], [1.5, 0], [1.5, 0]])


def test_past_goal_every_method_repeats_the_goal():
    g = np.array([[0.3, 0.0]])
    for m in (1, 2, 3):
        np.testing.assert_allclose(reference_points(g, m, P0, 1.0, 3), [[0.3, 0]] * 3)


@pytest.mark.parametrize("kw", [dict(method=4), dict(horizon=0), dict(step=0.0),
                                dict(step=np.array([1.0, 2.0, 3.0]))])
def test_bad_arguments(kw):
    with pytest.raises(InvalidConfig):
        reference_points(ROUTE, kw.get("method", 2), P0, kw.get("step", 1.0),
                         kw.get("horizon", 5))


def test_plan_horizon_is_the_checked_functions():
    """The controller's one-call path gives what reference_points and horizon_corners
    give, for every method, on random routes (per-axis and scalar step distances)."""
    from shovel.planning.control.reference import (
        horizon_corners,
        plan_horizon,
        reference_points,
        route_steps,
    )
    rng = np.random.default_rng(18)
    for _ in range(200):
        d = int(rng.integers(2, 4))
        route = np.cumsum(rng.normal(0, 1.5, size=(int(rng.integers(1, 6)), d)), axis=0)
        pos = rng.normal(0, 1, size=d)
        sd = rng.uniform(0.2, 1.0, size=d) if rng.random() < 0.7 else float(rng.uniform(0.2, 1))
        Np = int(rng.integers(1, 12))
        for method in (1, 2, 3):
            refs, corners = plan_horizon(route, route_steps(route, sd), pos, sd, Np, method)
            np.testing.assert_allclose(refs, reference_points(route, method, pos, sd, Np))
            np.testing.assert_array_equal(corners, horizon_corners(route, pos, sd, Np))
