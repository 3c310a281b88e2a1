"""The plane controller: estimator + reference + corridor + MPC, one call per step.

``PlaneController.step(counts, dt)`` is the whole "update" phase of the daemon's cycle
(read -> update -> write): encoder counts in, normalized inputs out, no I/O, no sleeping.

* counts <-> plane units through the rig configuration (``units_per_count``);
* each axis has a steady-state Kalman filter with an input-disturbance state on its
  controller model (:mod:`.estimator`), by default a reduced-order model
  (:mod:`.reduction`, order 2: integrator + one lag — the report's §6 "model", the
  identified App. D model being the "actual system");
* the plane axes are controlled together by one QP (:mod:`.mpc`) that follows the coarse
  route with references by §7.1 (:mod:`.reference`) inside per-leg corridors
  (:mod:`.corridor`); any other configured axis is held at its set point by an LQ
  regulator on its own filter;
* a failed solve never raises: the controller brakes (shifted last good sequence, then a
  ramp to zero within the rate limit) and flags the step.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.planning.control.corridor import Corridors, route_corridors
from shovel.planning.control.estimator import KalmanFilter, rest_state
from shovel.planning.control.models import AxisModel, load_models
from shovel.planning.control.mpc import MPCSettings, PlaneMPC
from shovel.planning.control.reduction import controller_models
from shovel.planning.control.reference import _steps, horizon_corners, reference_points

#: the ``[mpc]`` defaults (App. C: Np = Nc = 5, 0.03 s, W1, reference method 2)
DEFAULTS: dict[str, Any] = {
    "horizon": 5,
    "control_horizon": 5,
    "weights": "W1",
    "reference": 2,
    "cost": "l2",
    "reduction": 2,            # controller model order per axis (int, table, or "none")
    "input_weight": 1e-3,
    "rate_weight": 1e-2,
    "slack_weight": 1e5,
    "slack_quadratic": 1e4,
    "corridor_rows": 8,        # obstacle rows per predicted step (+ 2 d wall rows)
    "backoff_counts": 1.0,     # corridor tightening beyond half a step, in counts
    "endstop_margin_counts": 25.0,  # walls this far inside the encoder range
    "rate_limit": 1.0,         # |input change| per step, or "auto" (from max_acceleration)
    "input_limit": 1.0,        # |u| <= this
    "max_iter": 60,
    "arrive_tolerance_counts": 3.0,
    "measurement_noise_counts": 0.0,   # beyond quantization (1/sqrt(12) count)
    "kalman_input_std": 0.05,
    "kalman_disturbance_std": 0.01,
}


@dataclass
class ControlStep:
    """What one controller step decided (plane units are the field's units)."""

    inputs: dict[str, float]
    plane: np.ndarray
    reference: np.ndarray
    solve_ms: float
    estimate_ms: float
    status: str
    fallback: bool
    slack_active: bool
    arrived_distance: float
    update_ms: float = 0.0
    step_ms: float = 0.0
    slack: float = 0.0
    iterations: int = 0
    leg: int = 0
    arrived: bool = False
    predicted: np.ndarray | None = None
    disturbance: dict[str, float] = field(default_factory=dict)
    detail: str = ""              # why a fallback was taken (the solver's status)


def mpc_options(cfg: Any, **overrides: Any) -> dict[str, Any]:
    """``DEFAULTS`` < the rig's ``[mpc]`` table < ``overrides`` (``None`` means unset)."""
    opts = dict(DEFAULTS)
    table = cfg.section("mpc") if cfg is not None else {}
    unknown = sorted(set(table) - set(DEFAULTS) - {"dt"})
    if unknown:
        raise InvalidConfig(f"[mpc]: unknown key(s) {', '.join(unknown)}")
    opts.update(table)
    opts.update({k: v for k, v in overrides.items() if v is not None})
    return opts


def _positive(opts: dict, key: str, allow_zero: bool = False) -> float:
    v = opts[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
            or v < 0 or (v == 0 and not allow_zero):
        raise InvalidConfig(f"mpc: {key} must be a number {'>=' if allow_zero else '>'} 0, "
                            f"got {v!r}")
    return float(v)


def _orders(spec: Any, axes: list[str]) -> dict[str, int | None]:
    if spec is None or spec == "none":
        return {a: None for a in axes}
    if isinstance(spec, dict):
        bad = [a for a in spec if a not in axes]
        if bad:
            raise InvalidConfig(f"mpc.reduction: unknown axis {', '.join(bad)}")
        return {a: (None if spec.get(a) in (None, "none") else int(spec[a])) for a in axes}
    if isinstance(spec, int) and not isinstance(spec, bool):
        return {a: spec for a in axes}
    raise InvalidConfig(f"mpc.reduction must be an order, a table of orders or 'none', "
                        f"got {spec!r}")


def _lq_gain(model: AxisModel, q_output: float, r_input: float) -> np.ndarray:
    from scipy.linalg import solve_discrete_are

    Q = q_output * model.C.T @ model.C + 1e-9 * np.eye(model.order)
    R = np.array([[r_input]])
    X = solve_discrete_are(model.A, model.B, Q, R)
    return np.linalg.solve(R + model.B.T @ X @ model.B, model.B.T @ X @ model.A)


class PlaneController:
    """Follows a coarse route in the planning plane with the MPC (report §4, §5, §7).

    Parameters
    ----------
    cfg
        The rig configuration (plane axes, units, limits, step, ``[mpc]`` table).
    models
        Identified models per axis (the "actual system"); default: the rig's model file.
    horizon, control_horizon, weights, reference, cost
        Override the ``[mpc]`` table (App. C defaults).
    **kw
        Any other ``[mpc]`` key (``reduction``, ``input_weight``, ...) and ``dt``.
    """

    def __init__(self, cfg: Any, models: Mapping[str, AxisModel] | None = None, *,
                 horizon: int | None = None, control_horizon: int | None = None,
                 weights: Any = None, reference: int | None = None, cost: str | None = None,
                 **kw: Any) -> None:
        self.cfg = cfg
        dt = kw.pop("dt", None)
        self.dt = float(dt if dt is not None else cfg.step)
        if not (math.isfinite(self.dt) and 0.001 <= self.dt <= 1.0):
            raise InvalidConfig(f"mpc: step {self.dt} s is outside 0.001 .. 1 s")
        self.opts = o = mpc_options(cfg, horizon=horizon, control_horizon=control_horizon,
                                    weights=weights, reference=reference, cost=cost, **kw)
        if o["reference"] not in (1, 2, 3):
            raise InvalidConfig(f"mpc: reference method must be 1, 2 or 3, got "
                                f"{o['reference']!r}")
        if control_horizon is None and isinstance(o["horizon"], int) and \
                isinstance(o["control_horizon"], int):
            # Nc not asked for: the configured one, but never longer than Np
            o["control_horizon"] = min(o["control_horizon"], o["horizon"])
        self.method = int(o["reference"])
        self.plane = tuple(cfg.plane)
        self.axes = tuple(cfg.axes)
        self.held = tuple(a for a in self.axes if a not in self.plane)
        if models is None:
            models = load_models(cfg.models_path, axes=list(self.axes))
        missing = [a for a in self.axes if a not in models]
        if missing:
            raise InvalidConfig(f"no model for axis {', '.join(missing)}")
        self.full_models = {a: models[a] for a in self.axes}
        #: the controller's models in their native time domain (reduced per [mpc] reduction)
        self.models = controller_models(self.full_models, _orders(o["reduction"],
                                                                  list(self.axes)))
        self.upc = {a: cfg.axes[a].units_per_count for a in self.axes}
        self.to_units = {a: cfg.axes[a].to_units for a in self.axes}
        u_lim = _positive(o, "input_limit")
        if u_lim > 1.0:
            raise InvalidConfig("mpc: input_limit must be <= 1 (normalized command)")
        meas = math.sqrt(1.0 / 12.0 + _positive(o, "measurement_noise_counts", True) ** 2)

        # discrete models in the axes' engineering units, filters, limits
        self._disc: dict[str, AxisModel] = {}
        self.filters: dict[str, KalmanFilter] = {}
        self.gain = {}
        for a in self.axes:
            m = self.models[a].discretize(self.dt)
            m = AxisModel(a, m.A, m.B, m.C * self.upc[a], m.D * self.upc[a], m.dt, m.source)
            self._disc[a] = m
            self.gain[a] = m.velocity_gain()             # units/s per unit input
            self.filters[a] = KalmanFilter.design(
                m, meas * self.upc[a], _positive(o, "kalman_input_std"),
                _positive(o, "kalman_disturbance_std"))
        self.rate_max = {}
        for a in self.axes:
            if o["rate_limit"] == "auto":
                r = cfg.axes[a].max_acceleration * self.dt / abs(self.gain[a])
            else:
                r = _positive(o, "rate_limit")
            self.rate_max[a] = min(float(r), 2.0 * u_lim)
        P = self.plane
        self.step_distance = np.array([cfg.axes[a].max_velocity * self.dt for a in P])
        self.backoff = np.array([0.5 * abs(self.gain[a]) * u_lim * self.dt
                                 + _positive(o, "backoff_counts", True) * self.upc[a]
                                 for a in P])
        self.tolerance = np.array([_positive(o, "arrive_tolerance_counts") * self.upc[a]
                                   for a in P])
        em = _positive(o, "endstop_margin_counts", True)
        lo = np.array([self.to_units[a](cfg.axes[a].counts_min + em) for a in P])
        hi = np.array([self.to_units[a](cfg.axes[a].counts_max - em) for a in P])
        if np.any(lo >= hi):
            raise InvalidConfig("mpc: endstop_margin_counts leaves no range on some axis")
        self.axis_box = np.stack([lo, hi])
        self.obstacle_rows = int(o["corridor_rows"])
        if self.obstacle_rows < 0:
            raise InvalidConfig("mpc: corridor_rows must be >= 0")
        self.settings = MPCSettings(
            horizon=int(o["horizon"]), control_horizon=int(o["control_horizon"]),
            weights=o["weights"] if isinstance(o["weights"], str) else tuple(o["weights"]),
            cost=str(o["cost"]), input_weight=float(o["input_weight"]),
            rate_weight=float(o["rate_weight"]), slack_weight=float(o["slack_weight"]),
            slack_quadratic=float(o["slack_quadratic"]),
            corridor_rows=self.obstacle_rows + 2 * len(P), max_iter=int(o["max_iter"]))
        self.u_lim = u_lim
        self.settings.check()
        self._rows_in_use = -1
        self._build_mpc(self.obstacle_rows)
        self.hold_gain = {a: _lq_gain(self._disc[a], 1.0 / self.upc[a] ** 2, 30.0)
                          for a in self.held}
        self._dt_cache: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        # late steps: the ZOH block at a fine step, raised to a power (_filter_matrices)
        self._fine = {a: self._fine_block(a) for a in self.axes}
        self.waypoints: np.ndarray | None = None
        self.corridors: Corridors | None = None
        self.leg = 0
        self.mode = "hold"
        self.hold_point: np.ndarray | None = None
        self.setpoint: dict[str, float] = {}
        self._initialized = False
        self.u_prev = {a: 0.0 for a in self.axes}
        self._good: np.ndarray | None = None
        self._since_good = 0

    def _build_mpc(self, rows: int) -> None:
        """Set PIQP up for a problem shape: ``rows`` obstacle half-planes per step.

        Called at start-up and by :meth:`set_route` when a field needs fewer (or more)
        rows than the shape in use; every other step only updates vectors.
        """
        if rows == self._rows_in_use:
            return
        from dataclasses import replace

        P = self.plane
        self.settings = replace(self.settings, corridor_rows=rows + 2 * len(P))
        self.mpc = PlaneMPC([(self.filters[a].Az, self.filters[a].Bz, self.filters[a].Cz)
                             for a in P], self.settings, self.step_distance,
                            np.full(len(P), -self.u_lim), np.full(len(P), self.u_lim),
                            np.array([self.rate_max[a] for a in P]))
        self._rows_in_use = rows

    # -- commands ------------------------------------------------------------------------
    def reset(self, counts: Mapping[str, float]) -> None:
        """Re-initialise every filter at rest at this reading; inputs and history cleared."""
        for a in self.axes:
            self.filters[a].reset(self.to_units[a](float(counts[a])))
            self.u_prev[a] = 0.0
        self.setpoint = {a: self.to_units[a](float(counts[a])) for a in self.held}
        self._good, self._since_good = None, 0
        self._initialized = True
        if self.mode == "hold" and self.hold_point is None:
            self.hold_point = self.position()

    def position(self) -> np.ndarray:
        """The estimated position in the plane (field units)."""
        return np.array([self.filters[a].output() for a in self.plane])

    def set_plan(self, plan: Any) -> None:
        """Follow this coarse route: ``plan.waypoints`` (plane units) around the obstacles
        of ``plan.field``, the field as planned (grown by the margin).

        A route planned with turning limits (§4.3-4.5) is followed along its smooth
        segments, sampled about every step's travel: the arcs' chords stay outside the
        obstacles because each arc is collision-free and its chords span small angles.
        """
        route = plan.waypoints
        if getattr(plan, "turning", None) is not None and plan.segments:
            from shovel.planning.coarse.turning import sample_route

            route = sample_route(plan.segments, float(np.min(self.step_distance)) * 2.0,
                                 len(self.plane))
        self.set_route(route, getattr(plan, "field", None))

    def set_route(self, waypoints: Any, field: Any = None) -> None:
        """Follow the polyline ``waypoints`` ``(K, d)``; corridors from ``field``'s boxes."""
        wp = np.atleast_2d(np.asarray(waypoints, dtype=float))
        if wp.ndim != 2 or wp.shape[1] != len(self.plane) or wp.shape[0] < 1 or \
                not np.all(np.isfinite(wp)):
            raise InvalidConfig(f"route: waypoints must be finite, shape (K, {len(self.plane)})")
        if wp.shape[0] == 1:
            wp = np.vstack([wp, wp])
        d = wp.shape[1]
        mins = np.zeros((0, d)) if field is None else np.asarray(field.mins, float)
        maxs = np.zeros((0, d)) if field is None else np.asarray(field.maxs, float)
        walls = self.axis_box.copy()
        if field is not None and field.bounds is not None:
            walls = np.stack([np.maximum(walls[0], field.bounds[0]),
                              np.minimum(walls[1], field.bounds[1])])
        # no more obstacle rows than the field has obstacles: padding rows cost solve time
        rows = min(self.obstacle_rows, mins.shape[0])
        self._build_mpc(rows)
        self.waypoints = wp
        self.corridors = route_corridors(wp, mins, maxs, walls, rows, self.backoff)
        self.leg = 0
        self.mode = "follow"

    def hold(self, position: Any = None) -> None:
        """Hold this plane position (the current estimate if ``None``)."""
        self.mode = "hold"
        self.hold_point = None if position is None else np.asarray(position, dtype=float)
        if self.hold_point is None and self._initialized:
            self.hold_point = self.position()

    # -- the step ------------------------------------------------------------------------
    def _fine_block(self, a: str) -> tuple[np.ndarray, float]:
        """``([[A, B], [0, 1]], h)``: axis ``a``'s ZOH block at a fine step ``h`` (1/300 of
        the step), or at the model's own step where it has no real continuous form."""
        h = self.dt / 300.0
        try:
            m = self.models[a].discretize(h)
        except InvalidConfig:
            m = self.models[a]
            h = float(m.dt)
        n = m.order
        M = np.eye(n + 1)
        M[:n, :n], M[:n, n:] = m.A, m.B
        return M, h

    def _filter_matrices(self, a: str, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Augmented (Az, Bz) at an actual step that differs from the design step.

        The fine-step ZOH block raised to the nearest whole number of fine steps: exact on
        that 0.1 ms grid and a few small matrix products, where a discretization per new
        ``dt`` (a matrix logarithm and exponential, 10-100 ms) made a late cycle later still.
        """
        M, h = self._fine[a]
        k = max(1, int(round(dt / h)))
        key = (a, k)
        if key not in self._dt_cache:
            if len(self._dt_cache) > 4096:
                self._dt_cache.clear()
            P = np.linalg.matrix_power(M, k)
            n = M.shape[0] - 1
            Az = np.eye(n + 1)
            Az[:n, :n], Az[:n, n:] = P[:n, :n], P[:n, n:]
            self._dt_cache[key] = (Az, np.vstack([P[:n, n:], [[0.0]]]))
        return self._dt_cache[key]

    def _estimate(self, counts: Mapping[str, float], dt: float) -> None:
        late = abs(dt - self.dt) > 0.01 * self.dt
        for a in self.axes:
            f = self.filters[a]
            y = self.to_units[a](float(counts[a]))
            if late:  # predict over the step that really elapsed, correct with the gain
                Az, Bz = self._filter_matrices(a, dt)
                zp = Az @ f.z + Bz[:, 0] * self.u_prev[a]
                f.z = zp + f.L[:, 0] * (y - float(f.Cz[0] @ zp))
            else:
                f.update(y, self.u_prev[a])

    def _advance(self, p: np.ndarray) -> None:
        """Drop the next corner once the position is in the next leg's corridor and near
        the corner (or less than a step from it), so the horizon's first corridor holds.

        Also when, inside the next corridor and within a horizon of ``near``, the distance
        to the corner has not shrunk for a horizon of steps: a corner the references
        cannot close in on (in 3D, a leg lying in a box face keeps the position a backoff
        off it while the next corner pulls the last reference away; docs/field3d.md)."""
        assert self.waypoints is not None and self.corridors is not None
        last = self.waypoints.shape[0] - 2
        near = 1.0 + float(_steps(2.0 * self.backoff, self.step_distance))
        horizon = self.settings.horizon
        while self.leg < last:
            c = self.waypoints[self.leg + 1]
            steps = float(_steps(c - p, self.step_distance))
            inside = bool(self.corridors.contains(self.leg + 1, p, tol=1e-9)[0])
            best_leg, best, stall = getattr(self, "_progress", (-1, np.inf, 0))
            stall = 0 if best_leg != self.leg or steps < best else stall + 1
            self._progress = (self.leg, min(steps, best) if best_leg == self.leg else steps,
                              stall)
            stalled = stall >= horizon and steps <= near + horizon
            if steps <= 1.0 or (inside and (steps <= near or stalled)):
                self.leg += 1
            else:
                break

    def _plan_step(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple]:
        Np = self.settings.horizon
        if self.mode == "follow" and self.waypoints is not None:
            self._advance(p)
            remaining = self.waypoints[self.leg + 1:]
            refs = reference_points(remaining, self.method, p, self.step_distance, Np)
            legs = self.leg + horizon_corners(remaining, p, self.step_distance, Np)
            corr = self.corridors
        else:
            if self.hold_point is None:
                self.hold_point = p.copy()
            refs = np.repeat(self.hold_point[None, :], Np, axis=0)
            if self.corridors is not None:
                legs = np.full(Np, self.leg)
                corr = self.corridors
            else:
                corr = route_corridors(self.hold_point[None, :], np.zeros((0, len(p))),
                                       np.zeros((0, len(p))), self.axis_box,
                                       self._rows_in_use, self.backoff)
                self.corridors = corr
                legs = np.zeros(Np, dtype=int)
        return refs, corr.normals[legs], corr.offsets[legs], (id(corr),) + tuple(legs)

    def _brake(self) -> np.ndarray:
        """Fallback inputs: the last good sequence shifted, then a ramp down to zero."""
        P = self.plane
        self._since_good += 1
        if self._good is not None and self._since_good < self._good.shape[0]:
            u = self._good[self._since_good].copy()
        else:
            u = np.zeros(len(P))
        prev = np.array([self.u_prev[a] for a in P])
        rate = np.array([self.rate_max[a] for a in P])
        return prev + np.clip(u - prev, -rate, rate)

    def step(self, counts: Mapping[str, float], dt: float | None = None) -> ControlStep:
        """One control step from an encoder reading (counts per axis, any extra ignored)."""
        t0 = time.perf_counter()
        dt = self.dt if dt is None else float(dt)
        if not self._initialized:
            self.reset(counts)
        else:
            self._estimate(counts, dt if math.isfinite(dt) and dt > 0 else self.dt)
        p = self.position()
        t1 = time.perf_counter()
        refs, normals, offsets, key = self._plan_step(p)
        self.mpc.set_corridor(normals, key)
        P = self.plane
        z = [self.filters[a].z for a in P]
        u_prev = np.array([self.u_prev[a] for a in P])
        detail = ""
        try:
            sol = self.mpc.solve(z, u_prev, refs, offsets)
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as e:  # numerical trouble
            sol = None
            detail = f"solver error: {e}"
        fallback = sol is None or not sol.ok
        if sol is not None and not sol.ok:
            detail = sol.status
        if fallback:
            u = self._brake()
            status = "fallback"
        else:
            u = sol.u
            self._good, self._since_good = sol.sequence, 0
            status = "hold" if self.mode == "hold" else "solved"
        inputs = {a: float(u[i]) for i, a in enumerate(P)}
        for a in self.held:
            f = self.filters[a]
            target = rest_state(self._disc[a], self.setpoint.get(a, 0.0))
            v = float(-(self.hold_gain[a] @ (f.x - target))[0]) - f.disturbance
            prev = self.u_prev[a]
            v = prev + float(np.clip(v - prev, -self.rate_max[a], self.rate_max[a]))
            inputs[a] = float(np.clip(v, -self.u_lim, self.u_lim))
        self.u_prev = dict(inputs)
        goal = self.waypoints[-1] if self.waypoints is not None and self.mode == "follow" \
            else (self.hold_point if self.hold_point is not None else p)
        t2 = time.perf_counter()
        slack = 0.0 if sol is None or not sol.ok else sol.slack
        return ControlStep(
            inputs=inputs, plane=p, reference=refs,
            solve_ms=0.0 if sol is None else sol.solve_ms,
            estimate_ms=1e3 * (t1 - t0),
            status=status, fallback=fallback,
            slack_active=bool(slack > 1e-6 * float(np.max(self.step_distance))),
            arrived_distance=float(np.linalg.norm(p - goal)),
            update_ms=0.0 if sol is None else sol.update_ms, step_ms=1e3 * (t2 - t0),
            slack=slack, iterations=0 if sol is None else sol.iterations, leg=self.leg,
            arrived=bool(np.all(np.abs(p - goal) <= self.tolerance)),
            predicted=None if sol is None else sol.predicted,
            disturbance={a: self.filters[a].disturbance for a in self.axes}, detail=detail)
