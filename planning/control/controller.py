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
import operator
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from shovel.config.errors import InvalidConfig, RouteTooComplex
from shovel.config.rig import RigConfig
from shovel.config.settings import MPCConfig
from shovel.config.validate import number, read_table
from shovel.planning.control.corridor import Corridors, route_corridors
from shovel.planning.control.estimator import KalmanFilter, rest_state
from shovel.planning.control.models import AxisModel, load_models
from shovel.planning.control.mpc import PlaneMPC, plane_mpc
from shovel.planning.control.reduction import controller_models
from shovel.planning.control.reference import _steps, plan_horizon, route_steps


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


@dataclass(frozen=True)
class RouteSpec:
    """What preparing a route needs of the controller (:meth:`PlaneController.route_spec`);
    plain numbers and arrays, so the planner process can prepare routes too."""

    dim: int
    sample_step: float          # spacing of a turning route's samples (field units)
    axis_box: np.ndarray        # (2, d) walls inside the end-stops
    backoff: np.ndarray         # (d,) corridor tightening
    rows: int                   # obstacle rows per corridor at most


@dataclass(frozen=True)
class PreparedRoute:
    """A route ready to follow: the polyline, its corridors and the QP's obstacle rows
    (:func:`prepare_route`, off the control loop; :meth:`PlaneController.install_route`
    only swaps it in)."""

    waypoints: np.ndarray
    corridors: Corridors
    rows: int
    work: int                   # legs x obstacles the corridors cost

    @property
    def legs(self) -> int:
        return int(self.waypoints.shape[0] - 1)


#: legs whose corridors are computed at once (bounds the (legs, obstacles, candidates)
#: arrays of :func:`~.corridor.route_corridors` to tens of MB)
CORRIDOR_CHUNK_WORK = 200_000


def prepare_route(plan: Any, spec: RouteSpec, max_work: int | None = None) -> PreparedRoute:
    """Everything following ``plan`` needs, computed from the plan alone (pure; the planner
    process or a worker thread runs it, never the loop): a route planned with turning
    limits (§4.3-4.5) sampled about every two steps' travel along its smooth segments (the
    arcs' chords stay outside the obstacles: each arc is collision-free and its chords span
    small angles), and the corridors of every leg around ``plan.field`` (as planned, grown
    by the margin). More than ``max_work`` legs x obstacles is :class:`RouteTooComplex`,
    raised before the work is done."""
    route = plan.waypoints
    if getattr(plan, "turning", None) is not None and plan.segments:
        from shovel.planning.coarse.turning import sample_route

        route = sample_route(plan.segments, spec.sample_step, spec.dim)
    return prepare_waypoints(route, getattr(plan, "field", None), spec, max_work)


def prepare_waypoints(waypoints: Any, field: Any, spec: RouteSpec,
                      max_work: int | None = None) -> PreparedRoute:
    """The polyline ``waypoints`` ``(K, d)`` and its corridors from ``field``'s boxes
    (:func:`prepare_route`)."""
    d = spec.dim
    wp = np.atleast_2d(np.asarray(waypoints, dtype=float))
    if wp.ndim != 2 or wp.shape[1] != d or wp.shape[0] < 1 or not np.all(np.isfinite(wp)):
        raise InvalidConfig(f"route: waypoints must be finite, shape (K, {d})")
    if wp.shape[0] == 1:
        wp = np.vstack([wp, wp])
    mins = np.zeros((0, d)) if field is None else np.asarray(field.mins, float)
    maxs = np.zeros((0, d)) if field is None else np.asarray(field.maxs, float)
    walls = np.asarray(spec.axis_box, float).copy()
    if field is not None and field.bounds is not None:
        walls = np.stack([np.maximum(walls[0], field.bounds[0]),
                          np.minimum(walls[1], field.bounds[1])])
    legs, n = wp.shape[0] - 1, mins.shape[0]
    work = legs * n
    if max_work is not None and work > max_work:
        raise RouteTooComplex(
            f"the route has {legs} legs (sampled every {spec.sample_step:g} along its "
            f"turns) among {n} obstacles: {work} legs x obstacles, over [limits] "
            f"max_route_work = {max_work}; use fewer obstacles, a smaller turning radius or "
            f"a shorter route")
    # no more obstacle rows than the field has obstacles: padding rows cost solve time
    rows = min(spec.rows, n)
    chunk = max(1, CORRIDOR_CHUNK_WORK // max(1, n))
    parts = []
    for i in range(0, legs, chunk):
        j = min(legs, i + chunk)
        parts.append(route_corridors(wp[i:j + 1], mins, maxs, walls, rows, spec.backoff,
                                     goal_relax=j == legs))
    corr = parts[0] if len(parts) == 1 else Corridors(
        *(np.concatenate([getattr(c, k) for c in parts]) for k in
          ("normals", "offsets", "obstacle")))
    return PreparedRoute(wp, corr, rows, work)


def mpc_settings(cfg: RigConfig, **overrides: Any) -> MPCConfig:
    """The rig's ``[mpc]`` settings (``cfg.mpc``) with keyword ``overrides`` (``None``:
    unset), checked as the table was (:func:`~shovel.config.validate.read_table`).

    A control horizon not asked for is the configured one, but never longer than the
    prediction horizon (``--horizon 3`` alone gives Np = Nc = 3).
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    s = read_table(MPCConfig, given, "[mpc]", base=cfg.mpc)
    if "control_horizon" not in given:
        s = replace(s, control_horizon=min(s.control_horizon, s.horizon))
    return s


def _orders(spec: Any, axes: list[str]) -> dict[str, int | None]:
    """Controller model order per axis from ``[mpc] reduction`` (None: the full model)."""
    if spec == "none":
        return {a: None for a in axes}
    if isinstance(spec, Mapping):
        bad = [a for a in spec if a not in axes]
        if bad:
            raise InvalidConfig(f"mpc.reduction: unknown axis {', '.join(bad)}")
        return {a: (None if spec.get(a, "none") == "none" else int(spec[a])) for a in axes}
    return {a: int(spec) for a in axes}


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
        The rig configuration (plane axes, units, limits, step, ``[mpc]`` settings).
    models
        Identified models per axis (the "actual system", §6); default: the rig's model
        file (App. D).
    dt
        The controller's step, s; default ``[rig] step`` (App. C: 0.03).
    **overrides
        Any ``[mpc]`` setting (:class:`~shovel.config.settings.MPCConfig`: ``horizon``,
        ``control_horizon``, ``weights``, ``reference``, ``cost``, ``reduction``,
        ``input_weight``, ...), over the rig's; ``None`` leaves it as configured.
    """

    def __init__(self, cfg: RigConfig, models: Mapping[str, AxisModel] | None = None, *,
                 dt: float | None = None, **overrides: Any) -> None:
        self.cfg = cfg
        self._settings(cfg, dt, overrides)
        self._models(cfg, models)
        self._filters()
        self._limits(cfg)
        self._rows_in_use = -1
        self._build_mpc(self.obstacle_rows)
        self._clear_route()

    def _settings(self, cfg: RigConfig, dt: float | None, overrides: dict) -> None:
        """The step and the ``[mpc]`` settings in force (App. C defaults)."""
        self.dt = number(float(dt if dt is not None else cfg.step), "mpc: step", lo=0.001,
                         hi=1.0, unit="s")
        self.settings = mpc_settings(cfg, **overrides)
        self.method = self.settings.reference
        self.plane = tuple(cfg.plane)
        self.axes = tuple(cfg.axes)
        self.held = tuple(a for a in self.axes if a not in self.plane)

    def _models(self, cfg: RigConfig, models: Mapping[str, AxisModel] | None) -> None:
        """The identified models (the "actual system", App. D) and the controller's own,
        reduced per ``[mpc] reduction`` (the §6 "model"), in their native time domain."""
        if models is None:
            models = load_models(cfg.models_path, axes=list(self.axes))
        missing = [a for a in self.axes if a not in models]
        if missing:
            raise InvalidConfig(f"no model for axis {', '.join(missing)}")
        self.full_models = {a: models[a] for a in self.axes}
        self.models = controller_models(self.full_models, _orders(self.settings.reduction,
                                                                  list(self.axes)))
        self.upc = {a: cfg.axes[a].units_per_count for a in self.axes}
        self.to_units = {a: cfg.axes[a].to_units for a in self.axes}

    def _filters(self) -> None:
        """Per axis the model discretized at the step in engineering units, its velocity
        gain and its steady-state Kalman filter with an input disturbance (:mod:`.estimator`);
        the held axes' LQ regulators; the fine-step blocks for late steps."""
        s = self.settings
        meas = math.sqrt(1.0 / 12.0 + s.measurement_noise_counts ** 2)
        self._disc: dict[str, AxisModel] = {}
        self.filters: dict[str, KalmanFilter] = {}
        self.gain = {}
        for a in self.axes:
            m = self.models[a].discretize(self.dt)
            m = AxisModel(a, m.A, m.B, m.C * self.upc[a], m.D * self.upc[a], m.dt, m.source)
            self._disc[a] = m
            self.gain[a] = m.velocity_gain()             # units/s per unit input
            self.filters[a] = KalmanFilter.design(m, meas * self.upc[a], s.kalman_input_std,
                                                  s.kalman_disturbance_std)
        self.hold_gain = {a: _lq_gain(self._disc[a], 1.0 / self.upc[a] ** 2, 30.0)
                          for a in self.held}
        # the held axes' input -K (x - x_rest(setpoint)) - d as one product on the
        # augmented state: -[K, 1] z + (K x_rest(1)) setpoint (the rest state is linear)
        self._hold_z = [np.append(self.hold_gain[a][0], 1.0) for a in self.held]
        self._hold_set = [float(self.hold_gain[a][0] @ rest_state(self._disc[a], 1.0))
                          for a in self.held]
        self._dt_cache: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        # late steps: the ZOH block at a fine step, raised to a power (_filter_matrices)
        self._fine = {a: self._fine_block(a) for a in self.axes}
        self._filter_block()

    def _limits(self, cfg: RigConfig) -> None:
        """Input and rate bounds; each axis's travel per step (the references' spacing,
        §7.1); the corridor tightening that keeps the chord between two predicted points
        clear of a corner (§6, fig. 6.1); the arrival tolerance; the walls inside the
        end-stops."""
        s, P = self.settings, self.plane
        self.u_lim = s.input_limit
        self.rate_max = {}
        for a in self.axes:
            if s.rate_limit == "auto":
                r = cfg.axes[a].max_acceleration * self.dt / abs(self.gain[a])
            else:
                r = s.rate_limit
            self.rate_max[a] = min(float(r), 2.0 * self.u_lim)
        self.step_distance = np.array([cfg.axes[a].max_velocity * self.dt for a in P])
        self.backoff = np.array([0.5 * abs(self.gain[a]) * self.u_lim * self.dt
                                 + s.backoff_counts * self.upc[a] for a in P])
        self.tolerance = np.array([s.arrive_tolerance_counts * self.upc[a] for a in P])
        # within this many steps of a corner the leg may advance (_advance)
        self._near = 1.0 + float(_steps(2.0 * self.backoff, self.step_distance))
        self._slack_tol = 1e-6 * float(np.max(self.step_distance))
        em = s.endstop_margin_counts
        lo = np.array([self.to_units[a](cfg.axes[a].counts_min + em) for a in P])
        hi = np.array([self.to_units[a](cfg.axes[a].counts_max - em) for a in P])
        if np.any(lo >= hi):
            raise InvalidConfig("mpc: endstop_margin_counts leaves no range on some axis")
        self.axis_box = np.stack([lo, hi])
        self.obstacle_rows = s.corridor_rows

    @property
    def clearance(self) -> np.ndarray:
        """Per plane axis, the room the corridors take off every obstacle (the
        tightening: half a step's travel at full input plus the encoder quantization and
        ``backoff_counts``, §6, fig. 6.1). A route planned around the obstacles grown by
        it (:func:`room_for_control`) lies inside every tightened corridor; a route that
        touches the obstacles (margin 0) does not, the QP then lives on its slack
        (one per step, shared by every obstacle row) and the motion between samples could
        cut a corner by a fraction of a count (``shovel study weights``: W3, real
        plant)."""
        return self.backoff.copy()

    def _clear_route(self) -> None:
        """No route yet: hold where the first reading says, every input at zero."""
        self.waypoints: np.ndarray | None = None
        self.corridors: Corridors | None = None
        self._corr_gen = getattr(self, "_corr_gen", 0) + 1
        self._legs_key: tuple | None = None
        self.leg = 0
        self.mode = "hold"
        self.hold_point: np.ndarray | None = None
        self.setpoint: dict[str, float] = {}
        self._initialized = False
        self._u[:] = 0.0
        self._good: np.ndarray | None = None
        self._since_good = 0

    def _build_mpc(self, rows: int) -> None:
        """Set PIQP up for a problem shape (§5): ``rows`` obstacle half-planes per step,
        plus two walls per axis (:class:`~.mpc.PlaneMPC`'s ``rows_per_step``).

        Called at start-up and by :meth:`install_route` when a route needs fewer (or more)
        rows than the shape in use and none was prepared (:meth:`prepare_mpc`); every other
        step only updates vectors.
        """
        if rows == self._rows_in_use:
            return
        self.mpc = self._new_mpc(rows)
        self._rows_in_use = rows

    def _new_mpc(self, rows: int) -> PlaneMPC:
        """The QP in the form ``[mpc] form`` asks for (:func:`~.mpc.plane_mpc`)."""
        P = self.plane
        return plane_mpc([(self.filters[a].Az, self.filters[a].Bz, self.filters[a].Cz)
                          for a in P], self.settings, rows + 2 * len(P), self.step_distance,
                         np.full(len(P), -self.u_lim), np.full(len(P), self.u_lim),
                         np.array([self.rate_max[a] for a in P]))

    def route_spec(self) -> RouteSpec:
        """What :func:`prepare_route` needs of this controller."""
        return RouteSpec(len(self.plane), float(np.min(self.step_distance)) * 2.0,
                         self.axis_box.copy(), self.backoff.copy(), int(self.obstacle_rows))

    def prepare_mpc(self, rows: int) -> PlaneMPC | None:
        """The QP for ``rows`` obstacle rows, built now (any thread: it only reads the
        filters' matrices) if the shape in use differs, for :meth:`install_route`."""
        return None if rows == self._rows_in_use else self._new_mpc(rows)

    # -- commands ------------------------------------------------------------------------
    def reset(self, counts: Mapping[str, float]) -> None:
        """Re-initialise every filter at rest at this reading; inputs and history cleared."""
        for a in self.axes:
            self.filters[a].reset(self.to_units[a](float(counts[a])))
        self._u[:] = 0.0
        self.setpoint = {a: self.to_units[a](float(counts[a])) for a in self.held}
        self._good, self._since_good = None, 0
        self._initialized = True
        if self.mode == "hold" and self.hold_point is None:
            self.hold_point = self.position()

    def position(self) -> np.ndarray:
        """The estimated position in the plane (field units)."""
        return self._Cp @ self._Z[:self.nz_plane]

    def set_plan(self, plan: Any) -> None:
        """Follow this coarse route: ``plan.waypoints`` (plane units) around the obstacles
        of ``plan.field``, the field as planned (grown by the margin); prepared here
        (:func:`prepare_route`: the daemon prepares off its loop and calls
        :meth:`install_route`)."""
        self.install_route(prepare_route(plan, self.route_spec()))

    def set_route(self, waypoints: Any, field: Any = None) -> None:
        """Follow the polyline ``waypoints`` ``(K, d)``; corridors from ``field``'s boxes."""
        self.install_route(prepare_waypoints(waypoints, field, self.route_spec()))

    def install_route(self, route: PreparedRoute, mpc: PlaneMPC | None = None) -> None:
        """Follow a prepared route: only references swapped (the loop's side), the QP
        ``mpc`` from :meth:`prepare_mpc` taken if the route needs another shape."""
        if route.rows != self._rows_in_use:
            if mpc is not None and mpc.R == route.rows + 2 * len(self.plane):
                self.mpc, self._rows_in_use = mpc, route.rows
            else:
                self._build_mpc(route.rows)
        self.waypoints = route.waypoints
        self._along = route_steps(route.waypoints, self.step_distance)
        self.corridors = route.corridors
        self._corr_gen += 1
        self.leg = 0
        self.mode = "follow"

    def hold(self, position: Any = None) -> None:
        """Hold this plane position (the current estimate if ``None``)."""
        self.mode = "hold"
        self.hold_point = None if position is None else np.asarray(position, dtype=float)
        if self.hold_point is None and self._initialized:
            self.hold_point = self.position()

    def limit_solver(self, max_iter: int | None) -> None:
        """Fault injection: cap the QP solver at ``max_iter`` iterations a solve (1: every
        solve fails, not converged, and :meth:`step` takes its fallback); ``None``: the
        configured ``max_iter`` again. A solver rebuilt for a new field starts uncapped."""
        st = self.mpc.solver.settings
        st.max_iter = self.mpc.settings.max_iter if max_iter is None else int(max_iter)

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

    def _filter_block(self) -> None:
        """Every axis's filter state in one vector ``Z`` (plane axes first, the filters'
        ``z`` are views of it) and the on-time step's whole update as one affine map on
        ``w = [Z | u | counts | 1]``: ``z+ = (I - L C)(Az z + Bz u) + L y`` per axis with
        ``y = (counts - zero) * units_per_count``, stacked block-diagonally."""
        order = self.plane + self.held
        blocks = []
        for a in order:
            f = self.filters[a]
            K = np.eye(f.Az.shape[0]) - f.L @ f.Cz
            blocks.append((K @ f.Az, K @ f.Bz[:, 0], f.L[:, 0]))
        n, k_ax = sum(b[0].shape[0] for b in blocks), len(order)
        W = np.zeros((n, n + 2 * k_ax + 1))
        self._Z = np.zeros(n)
        self._zsl: dict[str, slice] = {}
        r = 0
        for i, (a, (Ma, Na, La)) in enumerate(zip(order, blocks, strict=True)):
            k = Ma.shape[0]
            ax = self.cfg.axes[a]
            W[r:r + k, r:r + k] = Ma
            W[r:r + k, n + i] = Na
            W[r:r + k, n + k_ax + i] = La * ax.units_per_count
            W[r:r + k, -1] = -La * ax.units_per_count * ax.zero_counts
            self._zsl[a] = slice(r, r + k)
            self._Z[r:r + k] = self.filters[a].z
            self.filters[a].z = self._Z[r:r + k]
            r += k
        self._order = order
        self._counts_of = operator.itemgetter(*order)
        self._w = np.zeros(n + 2 * k_ax + 1)
        self._w[-1] = 1.0
        self._u = self._w[n:n + k_ax]          # the inputs applied over the last step
        self.nz_plane = self._zsl[self.plane[-1]].stop
        C = np.zeros((len(self.plane), self.nz_plane))        # the plane position
        for i, a in enumerate(self.plane):
            C[i, self._zsl[a]] = self.filters[a].Cz[0]
        self._Cp = C
        self._z_held = [self._Z[self._zsl[a]] for a in self.held]     # views
        # the update's rows, then the new position's (C z+ = C W w): one product a step
        self._fblock = np.vstack([W, C @ W[:self.nz_plane]])

    @property
    def u_prev(self) -> dict[str, float]:
        """The inputs applied over the last step, per axis."""
        return {a: float(v) for a, v in zip(self._order, self._u, strict=True)}

    @u_prev.setter
    def u_prev(self, inputs: Mapping[str, float]) -> None:
        self._u[:] = [float(inputs[a]) for a in self._order]

    def _estimate(self, counts: Mapping[str, float], dt: float) -> np.ndarray:
        """The filters' step on this reading; returns the new plane position."""
        late = abs(dt - self.dt) > 0.01 * self.dt
        if not late:
            w, n, k = self._w, self._Z.size, len(self._order)
            w[:n] = self._Z
            w[n + k:n + 2 * k] = self._counts_of(counts) if k > 1 else [counts[self._order[0]]]
            zp = self._fblock @ w
            self._Z[:] = zp[:n]
            return zp[n:]
        for a, u in zip(self._order, self._u, strict=True):
            # predict over the step that really elapsed, correct with the gain
            self.filters[a].update(self.to_units[a](float(counts[a])), float(u),
                                   *self._filter_matrices(a, dt))
        return self.position()

    def _advance(self, p: np.ndarray) -> float | None:
        """Drop the next corner once the position is in the next leg's corridor and near
        the corner (or less than a step from it), so the horizon's first corridor holds.
        Returns the steps to the corner now next (None if not measured: the last leg).

        Also when, inside the next corridor and within a horizon of ``near``, the distance
        to the corner has not shrunk for a horizon of steps: a corner the references
        cannot close in on (in 3D, a leg lying in a box face keeps the position a backoff
        off it while the next corner pulls the last reference away; docs/field3d.md)."""
        assert self.waypoints is not None and self.corridors is not None
        last = self.waypoints.shape[0] - 2
        near = self._near
        horizon = self.settings.horizon
        while self.leg < last:
            c = self.waypoints[self.leg + 1]
            steps = float(_steps(c - p, self.step_distance))
            best_leg, best, stall = getattr(self, "_progress", (-1, np.inf, 0))
            stall = 0 if best_leg != self.leg or steps < best else stall + 1
            self._progress = (self.leg, min(steps, best) if best_leg == self.leg else steps,
                              stall)
            stalled = stall >= horizon and steps <= near + horizon
            # the corridor test only where it can decide (it is the costly part)
            if steps <= 1.0 or ((steps <= near or stalled) and
                                self._inside(self.leg + 1, p)):
                self.leg += 1
            else:
                return steps
        return None

    def _inside(self, leg: int, p: np.ndarray) -> bool:
        """Whether ``p`` satisfies every row of leg ``leg``'s corridor."""
        c = self.corridors
        return bool(np.all(c.normals[leg] @ p <= c.offsets[leg] + 1e-9))

    def _plan_step(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple]:
        Np = self.settings.horizon
        if self.mode == "follow" and self.waypoints is not None:
            first = self._advance(p)
            k = self.leg + 1
            refs, corners = plan_horizon(self.waypoints[k:], self._along[k:], p,
                                         self.step_distance, Np, self.method, first)
            legs, corr = corners, self.corridors
        else:
            if self.hold_point is None:
                self.hold_point = p.copy()
            refs = np.repeat(self.hold_point[None, :], Np, axis=0)
            if self.corridors is not None:
                legs = np.zeros(Np, dtype=int)
                corr = self.corridors
            else:
                corr = route_corridors(self.hold_point[None, :], np.zeros((0, len(p))),
                                       np.zeros((0, len(p))), self.axis_box,
                                       self._rows_in_use, self.backoff)
                self.corridors = corr
                self._corr_gen += 1
                legs = np.zeros(Np, dtype=int)
        # which corridors (a count, never an id() a new object may reuse) and legs (the
        # leg and the corner each step heads to, counted from it)
        key = (self._corr_gen, self.leg, legs.tobytes())
        if key != self._legs_key:   # the legs in force changed
            self._legs_key = key
            legs = self.leg + legs
            self._legs_rows = corr.normals[legs], corr.offsets[legs]
        return refs, self._legs_rows[0], self._legs_rows[1], key

    def _brake(self) -> np.ndarray:
        """Fallback inputs: the last good sequence shifted, then a ramp down to zero."""
        P = self.plane
        self._since_good += 1
        if self._good is not None and self._since_good < self._good.shape[0]:
            u = self._good[self._since_good].copy()
        else:
            u = np.zeros(len(P))
        prev = self._u[:len(P)].copy()
        rate = np.array([self.rate_max[a] for a in P])
        return prev + np.clip(u - prev, -rate, rate)

    def step(self, counts: Mapping[str, float], dt: float | None = None) -> ControlStep:
        """One control step from an encoder reading (counts per axis, any extra ignored)."""
        t0 = time.perf_counter()
        dt = self.dt if dt is None else float(dt)
        if not self._initialized:
            self.reset(counts)
            p = self.position()
        else:
            p = self._estimate(counts, dt if math.isfinite(dt) and dt > 0 else self.dt)
        t1 = time.perf_counter()
        refs, normals, offsets, key = self._plan_step(p)
        self.mpc.set_corridor(normals, key)
        P = self.plane
        detail = ""
        try:
            sol = self.mpc.solve(self._Z[:self.nz_plane], self._u[:len(P)], refs, offsets)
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
        inputs = dict(zip(P, u.tolist(), strict=True))
        n = len(P)
        self._u[:n] = u
        for i, a in enumerate(self.held):
            v = self._hold_set[i] * self.setpoint.get(a, 0.0) \
                - float(self._hold_z[i] @ self._z_held[i])
            prev, rate = float(self._u[n + i]), self.rate_max[a]
            v = prev + min(max(v - prev, -rate), rate)
            inputs[a] = v = min(max(v, -self.u_lim), self.u_lim)
            self._u[n + i] = v
        goal = self.waypoints[-1] if self.waypoints is not None and self.mode == "follow" \
            else (self.hold_point if self.hold_point is not None else p)
        t2 = time.perf_counter()
        slack = 0.0 if sol is None or not sol.ok else sol.slack
        off = p - goal
        return ControlStep(
            inputs=inputs, plane=p, reference=refs,
            solve_ms=0.0 if sol is None else sol.solve_ms,
            estimate_ms=1e3 * (t1 - t0),
            status=status, fallback=fallback,
            slack_active=slack > self._slack_tol,
            arrived_distance=math.sqrt(float(off @ off)),
            update_ms=0.0 if sol is None else sol.update_ms, step_ms=1e3 * (t2 - t0),
            slack=slack, iterations=0 if sol is None else sol.iterations, leg=self.leg,
            arrived=bool(np.logical_and.reduce(np.abs(off) <= self.tolerance)),
            predicted=None if sol is None else sol.predicted,
            disturbance={a: self.filters[a].disturbance for a in self.axes}, detail=detail)


def room_for_control(field: Any, clearance: np.ndarray) -> Any:
    """``field`` with every box grown by ``clearance`` per axis, for the planner only:
    the controller follows the route so planned inside corridors of the field's own
    boxes, tightened by the same amount (:attr:`PlaneController.clearance`)."""
    c = np.asarray(clearance, dtype=float)
    if field is None or np.asarray(field.mins).shape[0] == 0 or not np.any(c > 0):
        return field
    return replace(field, mins=np.asarray(field.mins) - c, maxs=np.asarray(field.maxs) + c)
