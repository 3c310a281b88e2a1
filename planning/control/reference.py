"""Reference generation over the MPC horizon from the coarse route (report §7.1).

The measure of progress is the distance the system covers in one step at maximum
velocity (§7.1: "the only measure known to provide an estimate of the covered distance in
one time step"). The axes have their own maximum velocities ``v_i``, so that distance
depends on the direction: moving by ``delta`` takes every axis ``|delta_i| / v_i`` seconds
at full speed and the slowest axis sets the time. In steps of ``dt``::

    steps(delta) = max_i |delta_i| / (v_i dt) = max_i |delta_i| / step_distance_i

and the distance covered in one step along a unit direction ``e`` is
``s(e) = min_i step_distance_i / |e_i|`` (the axis slowest *relative to the direction*).
A scalar ``step_distance`` is the isotropic case ``steps = |delta| / step_distance``.

The three methods (``route`` holds the remaining corners, the next one first, the goal
last; ``N_m`` is the cumulative number of steps from the position to corner ``m``):

1. points one step apart along the straight line to the next corner; where a corner is
   less than a step ahead, on from the last point before it straight towards the corner
   after it;
2. corners by cumulative step distance: element ``j`` (1-based) is the first corner with
   ``floor(N_m) >= j`` — corners 1.8, 1.3 and 4.1 steps apart with ``Np = 5`` give
   ``[c1, c2, c2, c3, c3]``;
3. ``Np`` copies of the corner following the last one reachable within the horizon
   (``floor(N_m) <= Np``) — ``[c3] * 5`` in the same example.

Past the goal every method repeats the goal.
"""

from __future__ import annotations

import numpy as np

from shovel.config.errors import InvalidConfig

METHODS = (1, 2, 3)


def _steps(delta: np.ndarray, step_distance: np.ndarray | float) -> np.ndarray:
    """Steps needed for displacement(s) ``delta`` (..., d) at maximum velocity."""
    sd = np.asarray(step_distance, dtype=float)
    if sd.ndim == 0:
        return np.linalg.norm(delta, axis=-1) / float(sd)
    # the ufunc's reduce: np.max and ndarray.max are Python-level wrappers, and this
    # runs a few times every control step
    return np.maximum.reduce(np.abs(delta) / sd, axis=-1)


def step_length(direction: np.ndarray, step_distance: np.ndarray | float) -> float:
    """Distance covered in one step along ``direction`` at maximum velocity."""
    e = np.asarray(direction, dtype=float)
    n = float(np.linalg.norm(e))
    if n == 0.0:
        return 0.0
    return 1.0 / float(_steps(e / n, step_distance))


def cumulative_steps(route: np.ndarray, position: np.ndarray,
                     step_distance: np.ndarray | float) -> np.ndarray:
    """``N_m``: steps from ``position`` to each corner of ``route`` along the route."""
    pts = np.vstack([np.asarray(position, dtype=float)[None, :], route])
    return np.cumsum(_steps(np.diff(pts, axis=0), step_distance))


def _check(route: np.ndarray, position: np.ndarray, step_distance, horizon: int
           ) -> tuple[np.ndarray, np.ndarray]:
    route = np.atleast_2d(np.asarray(route, dtype=float))
    position = np.asarray(position, dtype=float)
    if route.shape[0] == 0 or route.shape[1] != position.shape[0]:
        raise InvalidConfig("reference: route must be a non-empty (M, d) array of corners "
                            "in the position's dimension")
    if not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise InvalidConfig(f"reference: horizon must be an integer >= 1, got {horizon!r}")
    sd = np.asarray(step_distance, dtype=float)
    if not (np.all(np.isfinite(sd)) and np.all(sd > 0)) or sd.ndim > 1 or \
            (sd.ndim == 1 and sd.shape[0] != position.shape[0]):
        raise InvalidConfig("reference: step_distance must be > 0 (a scalar or one per axis)")
    return route, position


def plan_horizon(route: np.ndarray, along: np.ndarray, position: np.ndarray,
                 step_distance: np.ndarray | float, horizon: int, method: int,
                 first: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The reference (method 1, 2 or 3) and the corner each step heads to, at once.

    The controller's per-step path (no argument checks: the route was checked when it
    was set): ``along[m] - along[0]`` is the steps from ``route[0]`` to ``route[m]``
    along the route (a slice of :func:`route_steps`, computed once per route), so ``N_m``
    costs one displacement (``first``, the steps from ``position`` to ``route[0]``, if the
    caller has it). :func:`reference_points` and :func:`horizon_corners` are this with
    checks.
    """
    # (array methods and ufuncs only: numpy's function wrappers cost more than the
    # arithmetic at these sizes, and this runs every step)
    if first is not None:
        s = first
    elif isinstance(step_distance, np.ndarray) and step_distance.ndim == 1:  # Python floats
        s = max([abs(v) / w for v, w in zip((route[0] - position).tolist(),
                                            step_distance.tolist(), strict=True)])
    else:
        s = float(_steps(route[0] - position, step_distance))
    N = along + (s - float(along[0]))
    last = route.shape[0] - 1
    # floor(N_m) >= j  <=>  N_m >= j for integer j
    corners = np.minimum(N.searchsorted(np.arange(1, horizon + 1)), last)
    if method == 2:
        return route.take(corners, axis=0), corners
    if method == 3:
        reachable = int(np.count_nonzero(np.floor(N) <= horizon))
        return np.repeat(route[min(reachable, last)][None, :], horizon, axis=0), corners
    out = np.empty((horizon, position.shape[0]))
    q, m = position.copy(), 0
    for j in range(horizon):
        # skip corners less than a step ahead: head from q to the corner after them
        while m < last and _steps(route[m] - q, step_distance) <= 1.0:
            m += 1
        n = float(_steps(route[m] - q, step_distance))
        q = route[m].copy() if n <= 1.0 else q + (route[m] - q) / n
        out[j] = q
    return out, corners


def route_steps(route: np.ndarray, step_distance: np.ndarray | float) -> np.ndarray:
    """``along`` of :func:`plan_horizon`: steps from ``route[0]`` to each corner."""
    return np.concatenate([[0.0], np.cumsum(_steps(np.diff(route, axis=0), step_distance))])


def horizon_corners(route: np.ndarray, position: np.ndarray,
                    step_distance: np.ndarray | float, horizon: int) -> np.ndarray:
    """For each horizon step ``j = 1..Np``, the index in ``route`` of the corner it heads to.

    That is the first corner with ``N_m >= j`` (the goal past the end), the corners of
    method 2; the controller uses it to pick the corridor (the leg ending at that corner)
    for each predicted step whatever the reference method.
    """
    route, position = _check(route, position, step_distance, horizon)
    N = cumulative_steps(route, position, step_distance)
    j = np.arange(1, horizon + 1)
    # floor(N_m) >= j  <=>  N_m >= j for integer j
    return np.minimum(np.searchsorted(np.floor(N), j, side="left"), route.shape[0] - 1)


def reference_points(route: np.ndarray, method: int, position: np.ndarray,
                     step_distance: np.ndarray | float, horizon: int) -> np.ndarray:
    """The reference over the horizon, ``(horizon, d)``, by method 1, 2 or 3 (§7.1).

    Parameters
    ----------
    route
        ``(M, d)`` remaining corners of the coarse route, next corner first, goal last.
    method
        1, 2 or 3 as in the module docstring (report §7.1).
    position
        ``(d,)`` current position.
    step_distance
        Distance per step at maximum velocity: one per axis (``v_i * dt``) or a scalar.
    horizon
        Prediction horizon ``Np``.
    """
    route, position = _check(route, position, step_distance, horizon)
    if method not in METHODS:
        raise InvalidConfig(f"reference method must be 1, 2 or 3, got {method!r}")
    if method == 2:
        return route[horizon_corners(route, position, step_distance, horizon)].copy()
    if method == 3:
        N = cumulative_steps(route, position, step_distance)
        reachable = int(np.count_nonzero(np.floor(N) <= horizon))
        return np.repeat(route[min(reachable, route.shape[0] - 1)][None, :], horizon, axis=0)
    out = np.empty((horizon, position.shape[0]))
    q, m = position.copy(), 0
    for j in range(horizon):
        # skip corners less than a step ahead: head from q to the corner after them
        while m < route.shape[0] - 1 and _steps(route[m] - q, step_distance) <= 1.0:
            m += 1
        n = float(_steps(route[m] - q, step_distance))
        q = route[m].copy() if n <= 1.0 else q + (route[m] - q) / n
        out[j] = q
    return out
