"""The receding-horizon controller's optimization problem, solved by PIQP (report §5, §7).

Both axes of the planning plane are predicted with their (discrete, augmented) controller
models over ``Np`` steps with ``Nc <= Np`` free inputs per axis (move blocking: the inputs
after ``Nc`` repeat the last free one). The states are eliminated (condensed form), so the
decision vector is small and dense and PIQP's dense solver is used::

    v = [ U (d Nc) | s (<= 5) | t (d Kw) | e (d Nc) | g (d Nc) ]
          inputs    soft       only for the l1 cost: |tracking| at the Kw steps with
                    slacks     non-zero weight, |input|, |rate|

(one slack per predicted step up to Np = 5, beyond that one per block of steps, so a long
horizon does not grow the dense problem by Np slacks)

Predictions, per axis ``a`` with augmented state ``z_a = [x_a; d_a]`` (disturbance)::

    Y_a = F_a z_a + Gamma_a U_a        (F_a, Gamma_a fixed; z_a new every step)

Costs (``e_aj = (y_aj - r_aj) / sigma_a``, errors in steps of travel, ``sigma_a`` the
axis's distance per step at maximum velocity, so the two axes' units are comparable):

* ``l2`` (default): ``sum_j w_j sum_a e_aj^2 + rho_u sum (u + d)^2 + rho_du sum du^2
  + rho_s1 sum s + rho_s2 sum s^2``;
* ``l1``, the report's ``min W . |R - Y(U)|`` (§7.1) as a linear program:
  ``sum_j w_j sum_a t_aj + rho_u sum e + rho_du sum g + rho_s1 sum s`` with
  ``-t <= e_aj <= t`` and likewise for the input and its rate.

The input weight acts on ``u + d``, the input that holds the model still given the
estimated disturbance, so weighting it does not cost offset (§ estimator).

Constraints: input bounds (variable bounds, hard), input-rate bounds (hard, double-sided
rows), per predicted step ``j`` the obstacle rows ``a_jk . y_j - s_j <= b_jk`` (soft),
and the walls, the field's bounds inside the axes' end-stops, ``lo_aj <= y_aj <= hi_aj``:
hard, one double-sided row per axis and step here (bounds on the predicted outputs in
:class:`SparsePlaneMPC`). A wall is widened only where the model's quickest stop from
now would leave it (:meth:`PlaneMPC._wall_bounds`): that stop is then a feasible point,
so the problem is always feasible, and no prediction is let further out than stopping
would take it. The corridor gives ``rows_per_step`` rows a step (``R``): the
``[mpc] corridor_rows`` obstacle half-planes in use, then the two walls per axis
(``+e_a`` rows, then ``-e_a`` rows, :func:`~.corridor.route_corridors`); ``R`` fixes
the shape of the problem.

Why the walls are hard: as soft rows they shared the obstacle rows' slack (an overshoot
past a wall loosened every obstacle row of its block), and as rows they were half of
the multistage problem's inequality rows (PIQP's time goes to those, docs/mpc.md).

What is fixed and what is updated: ``P``, the rate rows of ``G`` and the variable bounds
are built once per problem shape; every step updates ``c``, ``h_l``, ``h_u``; the corridor
rows of ``G`` (``a_jk Gamma_a[j]``) are recomputed, by one ``einsum``, only when the
corridor in force at some predicted step changes (a new leg). PIQP is set up once and
``update()``-d with these arrays (same shapes: allocation free).

Weights over the horizon (§7.4): the report writes them last prediction first,
``[w(y_k+6) ... w(y_k+2)]`` for ``Np = 5``, so ``W1 = [1 0 0 0 1e-5]`` puts weight 1 on
the *last* prediction and ``1e-5`` on the *first*. The presets are defined for any
``Np`` by the same rule (element ``i`` of the report's order weighs prediction
``Np - i``); a user vector is given in the report's order and must have ``Np`` elements.
The report's predictions start at ``k+2`` (its Matlab solve took a step, so the input
applied at ``k+1``); here the solve takes well under a millisecond and the input applies
at once, so the predictions are ``y_k+1 .. y_k+Np``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.config.settings import MPCConfig

E = math.e
#: the report's weight functions (§7.4) as a rule for element i = 0..Np-1, last prediction
#: first
WEIGHT_PRESETS = {
    "W1": lambda i, n: 1.0 if i == 0 else (1e-5 if i == n - 1 else 0.0),
    "W2": lambda i, n: 3.0 ** -(i + 1),
    "W3": lambda i, n: E ** -(i + 1),
    "W4": lambda i, n: 2.0 ** -(i + 1),
    "W5": lambda i, n: 1.5 ** -(i + 1),
    "W6": lambda i, n: 1.0,
    "W7": lambda i, n: 1.0 / (i + 1),
    "W8": lambda i, n: 1.0 if i in (0, n - 1) else 0.0,
}
#: soft-constraint slack variables at most (one per step for Np <= 5, else per block)
SLACK_BLOCKS = 5
#: PIQP's absolute and relative tolerances
PIQP_EPS_ABS = PIQP_EPS_REL = 1e-7


def horizon_weights(spec: str | list[float] | np.ndarray, horizon: int) -> np.ndarray:
    """Weights of the predictions ``y_k+1 .. y_k+Np`` (time order) from a preset or vector.

    ``spec`` is a preset name ``W1`` .. ``W8`` or a vector in the report's order (last
    prediction first) of length ``horizon``; see the module docstring (§7.4).
    """
    if isinstance(spec, str):
        key = spec.strip().upper()
        if key not in WEIGHT_PRESETS:
            raise InvalidConfig(f"weights: unknown preset {spec!r} (W1 .. W8 or a vector)")
        report_order = np.array([WEIGHT_PRESETS[key](i, horizon) for i in range(horizon)])
    else:
        try:
            report_order = np.asarray(spec, dtype=float).ravel()
        except (TypeError, ValueError):
            raise InvalidConfig(f"weights: {spec!r} is not a preset or a vector") from None
        if report_order.size != horizon:
            raise InvalidConfig(f"weights: a vector needs Np = {horizon} elements (last "
                                f"prediction first), got {report_order.size}")
    if not np.all(np.isfinite(report_order)) or np.any(report_order < 0) or \
            not np.any(report_order > 0):
        raise InvalidConfig("weights must be finite, >= 0 and not all zero")
    return report_order[::-1].copy()


def parse_weights(text: str) -> str | list[float]:
    """A ``--weights`` argument: a preset name or a comma/space separated vector."""
    t = text.strip()
    if t.upper() in WEIGHT_PRESETS:
        return t.upper()
    try:
        return [float(v) for v in t.replace(",", " ").split()]
    except ValueError:
        raise InvalidConfig(f"weights: {text!r} is neither W1 .. W8 nor a list of "
                            f"numbers") from None


def check_shape(settings: MPCConfig) -> None:
    """:class:`InvalidConfig` unless ``Nc <= Np`` and the weights fit the horizon (§7.4);
    every other setting is checked as ``[mpc]`` is read (:class:`MPCConfig`)."""
    if not settings.control_horizon <= settings.horizon:
        raise InvalidConfig(f"[mpc] control_horizon must be an integer in 1 .. horizon "
                            f"({settings.horizon}), got {settings.control_horizon!r}")
    horizon_weights(_weights(settings), settings.horizon)


def _weights(settings: MPCConfig) -> str | list[float]:
    w = settings.weights
    return w if isinstance(w, str) else list(w)


@dataclass(slots=True)
class MPCSolution:
    """One solve: the first input per axis, the whole sequence and how it went."""

    u: np.ndarray                # (d,) inputs to apply now
    sequence: np.ndarray         # (Nc, d) the free inputs
    status: str                  # "solved" or PIQP's status name on failure
    ok: bool
    slack: float                 # largest obstacle-row slack or wall widening (plane units)
    iterations: int
    solve_ms: float              # PIQP solve() alone
    update_ms: float             # building the vectors and update()
    predicted: np.ndarray        # (Np, d) predicted outputs


def prediction_matrices(Az: np.ndarray, Bz: np.ndarray, Cz: np.ndarray, horizon: int,
                        control_horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``F`` (Np, nz) and ``Gamma`` (Np, Nc) with ``Y = F z + Gamma U`` (move blocking)."""
    nz = Az.shape[0]
    F = np.empty((horizon, nz))
    impulse = np.empty(horizon)            # C A^(j-1) B, j = 1..Np
    Ak = np.eye(nz)
    for j in range(horizon):
        impulse[j] = float((Cz @ Ak @ Bz)[0, 0])
        Ak = Az @ Ak
        F[j] = (Cz @ Ak)[0]
    full = np.zeros((horizon, horizon))    # y_j from u_i, i < j
    for j in range(horizon):
        full[j, : j + 1] = impulse[j::-1]
    block = np.zeros((horizon, control_horizon))
    block[np.arange(horizon), np.minimum(np.arange(horizon), control_horizon - 1)] = 1.0
    return F, full @ block


class PlaneMPC:
    """The condensed MPC QP of the plane axes, set up once and updated every step (§5).

    Parameters
    ----------
    augmented
        Per plane axis the augmented discrete model ``(Az, Bz, Cz)`` of the estimator
        (outputs in plane units).
    settings
        The ``[mpc]`` settings (:class:`~shovel.config.settings.MPCConfig`): horizons,
        weights, cost, input, rate and slack weights, PIQP's iteration budget.
    rows_per_step
        Corridor rows of the QP per predicted step: the ``[mpc] corridor_rows`` obstacle
        half-planes in use plus the walls (two per axis, last: ``+e_a`` then ``-e_a``).
        Fixes the shape of ``G``.
    sigma
        ``(d,)`` distance per step at maximum velocity per axis (error normalization).
    u_min, u_max, rate_max
        ``(d,)`` input bounds and the largest input change per step.
    """

    def __init__(self, augmented: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                 settings: MPCConfig, rows_per_step: int, sigma: np.ndarray,
                 u_min: np.ndarray, u_max: np.ndarray, rate_max: np.ndarray) -> None:
        check_shape(settings)
        self.settings = settings
        self.d = len(augmented)
        self.Np, self.Nc = settings.horizon, settings.control_horizon
        self.R = rows_per_step
        self.Rc = rows_per_step - 2 * len(augmented)      # obstacle rows (soft) per step
        if self.Rc < 0:
            raise ValueError(f"rows_per_step {rows_per_step} < the {2 * len(augmented)} "
                             f"walls")
        self.l1 = settings.cost == "l1"
        self.sigma = np.asarray(sigma, dtype=float)
        self.u_min, self.u_max = np.asarray(u_min, float), np.asarray(u_max, float)
        self.rate_max = np.asarray(rate_max, float)
        self._predictions(augmented)
        self._layout()
        self._constraint_rows()
        if self.l1:
            self._l1_cost()
        else:
            self._l2_cost()
        self._bounds()
        self._per_step_data()
        self._setup_piqp()

    def _predictions(self, augmented: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
                     ) -> None:
        """The condensed predictions ``Y_a = F_a z_a + Gamma_a U_a`` per axis (§5, move
        blocking after ``Nc``) and the weights of the predicted steps (§7.4)."""
        Np, Nc = self.Np, self.Nc
        self.w = horizon_weights(_weights(self.settings), Np)            # (Np,) time order
        mats = [prediction_matrices(Az, Bz, Cz, Np, Nc) for Az, Bz, Cz in augmented]
        self.F = [m[0] for m in mats]
        self.Gam = np.stack([m[1] for m in mats])                         # (d, Np, Nc)
        # blocking multiplicity of each free input over the horizon
        self.mult = np.bincount(np.minimum(np.arange(Np), Nc - 1), minlength=Nc).astype(float)
        self.Dm = np.eye(Nc) - np.eye(Nc, k=-1)                           # rate differences

    def _layout(self) -> None:
        """Where everything sits: the decision vector ``v = [U | s | t | e | g]`` (module
        docstring) and the rows of ``G``: rate (d Nc) | obstacles (Np Rc) | walls (d Np,
        by axis) | l1 abs rows."""
        d, Np, Nc = self.d, self.Np, self.Nc
        # soft-constraint slacks: one per predicted step up to SLACK_BLOCKS, beyond that
        # one per block of consecutive steps (keeps the dense problem small for long Np)
        self.nS = nS = min(Np, SLACK_BLOCKS)
        self.block = (np.arange(Np) * nS) // Np                            # step -> slack
        self._slacks_used = int(self.block[-1]) + 1
        # l1: tracking slacks only where the weight is not zero (W1: 2 of Np steps)
        self.tracked = np.flatnonzero(self.w > 0)
        nU = d * Nc
        nT, nE, nG = (d * self.tracked.size, d * Nc, d * Nc) if self.l1 else (0, 0, 0)
        self.nU, self.nT, self.nE, self.nG = nU, nT, nE, nG
        self.iU, self.iS = 0, nU
        self.iT, self.iE = nU + nS, nU + nS + nT
        self.iG = self.iE + nE
        self.n = self.iG + nG
        self.r_rate = 0
        self.r_corr = d * Nc
        self.r_wall = self.r_corr + Np * self.Rc
        self.r_abs = self.r_wall + self._wall_rows()
        self.nGr = nG                     # |du| rows (pairs); SparsePlaneMPC's l1: none
        self.m = self.r_abs + (2 * (nT + nE + nG) if self.l1 else 0)

    def _wall_rows(self) -> int:
        """Rows of ``G`` for the walls: one double-sided row per axis and step."""
        return self.d * self.Np

    def _constraint_rows(self) -> None:
        """The fixed part of ``G``: the input-rate rows, the obstacle rows' slack column
        (their input part is :meth:`set_corridor`'s) and the walls' rows
        (``Gamma_a[j] U_a``)."""
        G = np.zeros((self.m, self.n))
        Nc, Np, Rc = self.Nc, self.Np, self.Rc
        for a in range(self.d):
            G[a * Nc:(a + 1) * Nc, a * Nc:(a + 1) * Nc] = self.Dm
            G[self.r_wall + a * Np:self.r_wall + (a + 1) * Np, a * Nc:(a + 1) * Nc] = \
                self.Gam[a]
        for j in range(Np):
            G[self.r_corr + j * Rc: self.r_corr + (j + 1) * Rc, self.iS + self.block[j]] = -1.0
        self.G = G
        self.P = np.zeros((self.n, self.n))
        self.c0 = np.zeros(self.n)

    def _l1_cost(self) -> None:
        """The report's ``min W . |R - Y(U)|`` (§7.1) as a linear program: ``|.|`` by
        slacks ``-t <= e <= t`` for the tracking error, the input and its rate."""
        G, d, Nc = self.G, self.d, self.Nc
        Kw = self.tracked.size
        r = self.r_abs
        for a in range(d):
            Ga = self.Gam[a][self.tracked] / self.sigma[a]
            for sign in (1.0, -1.0):                                  # tracking
                G[r:r + Kw, a * Nc:(a + 1) * Nc] = sign * Ga
                G[r:r + Kw, self.iT + a * Kw: self.iT + (a + 1) * Kw] = -np.eye(Kw)
                r += Kw
        for base in (self.iE, self.iG):
            for a in range(d):
                blk = np.eye(Nc) if base == self.iE else self.Dm
                for sign in (1.0, -1.0):
                    G[r:r + Nc, a * Nc:(a + 1) * Nc] = sign * blk
                    G[r:r + Nc, base + a * Nc: base + (a + 1) * Nc] = -np.eye(Nc)
                    r += Nc
        self._l1_weights()

    def _l1_weights(self) -> None:
        """The LP's cost vector, the same in both forms: the weighted tracking slacks, the
        input and rate slacks, the corridor slacks."""
        s, d = self.settings, self.d
        ws = np.repeat(self.w[None, :], d, axis=0)                        # (d, Np)
        c0 = self.c0
        c0[self.iT:self.iT + self.nT] = ws[:, self.tracked].ravel()
        c0[self.iE:self.iE + self.nE] = s.input_weight * np.tile(self.mult, d)
        c0[self.iG:self.iG + self.nG] = s.rate_weight
        c0[self.iS:self.iS + self.nS] = s.slack_weight

    def _l2_cost(self) -> None:
        """The quadratic cost (default): weighted tracking errors in steps of travel, the
        input (on ``u + d``) and its rate, and the slacks linearly and quadratically."""
        s, P, Nc, nS = self.settings, self.P, self.Nc, self.nS
        for a in range(self.d):
            Ga = self.Gam[a] / self.sigma[a]
            cols = slice(a * Nc, (a + 1) * Nc)
            P[cols, cols] = 2.0 * (Ga.T * self.w) @ Ga \
                + 2.0 * s.input_weight * np.diag(self.mult) \
                + 2.0 * s.rate_weight * self.Dm.T @ self.Dm
        P[self.iS:self.iS + nS, self.iS:self.iS + nS] = 2.0 * s.slack_quadratic * np.eye(nS)
        self.c0[self.iS:self.iS + nS] = s.slack_weight

    def _bounds(self) -> None:
        """The row and variable bounds: hard input bounds, non-negative slacks, and a
        first, neutral corridor (no row binding) so the set-up has valid data."""
        self.h_l = np.full(self.m, -np.inf)
        self.h_u = np.zeros(self.m)
        self.x_l = np.full(self.n, 0.0)
        self.x_u = np.full(self.n, np.inf)
        self.x_l[:self.nU] = np.repeat(self.u_min, self.Nc)
        self.x_u[:self.nU] = np.repeat(self.u_max, self.Nc)
        self.h_u[self.r_corr:self.r_abs] = 1e6
        self.h_l[self.r_wall:self.r_abs] = -1e6
        self._corr_key: tuple | None = None
        self._G_dirty = False
        self._normals = np.zeros((self.Np, self.Rc, self.d))
        eye = np.eye(self.d)
        self._wall_normals = np.broadcast_to(np.vstack([eye, -eye]),
                                             (self.Np, 2 * self.d, self.d))

    def _setup_piqp(self) -> None:
        """PIQP's dense solver, set up once with these arrays; every step ``update()``s the
        vectors (and ``G`` on a new corridor) in place: same shapes, allocation free."""
        import piqp

        self.G = np.asfortranarray(self.G)
        self.solver = piqp.DenseSolver()
        st = self.solver.settings
        st.verbose = False
        st.max_iter = self.settings.max_iter
        st.eps_abs, st.eps_rel = PIQP_EPS_ABS, PIQP_EPS_REL
        st.compute_timings = False
        self._set_rate_bounds(np.zeros(self.d))
        self.solver.setup(self.P, self.c0.copy(), None, None, self.G, self.h_l, self.h_u,
                          self.x_l, self.x_u)
        self._solved_ok = piqp.PIQP_SOLVED

    def qp_data(self) -> dict[str, np.ndarray]:
        """The QP of the last :meth:`solve` (``1/2 v'Pv + c'v``, ``h_l <= Gv <= h_u``,
        ``x_l <= v <= x_u``), for cross-checks against other solvers (``bench/mpc.py``)."""
        return {"P": self.P.copy(), "c": getattr(self, "_c", self.c0).copy(),
                "G": np.array(self.G), "h_l": self.h_l.copy(), "h_u": self.h_u.copy(),
                "x_l": self.x_l.copy(), "x_u": self.x_u.copy()}

    # -- per-step data -------------------------------------------------------------------
    def _obstacle_normals(self, normals: np.ndarray) -> np.ndarray:
        """The obstacle rows of a corridor's normals ``(Np, R, d)``; the rest must be the
        walls (``ValueError`` otherwise: their bounds are computed, not read from ``G``)."""
        if not np.array_equal(normals[:, self.Rc:], self._wall_normals):
            raise ValueError("corridor: the last 2 d rows of every step must be the walls "
                             "(+e_a, then -e_a)")
        return normals[:, :self.Rc]

    def set_corridor(self, normals: np.ndarray, key: tuple | None = None) -> bool:
        """Install the corridor normals ``(Np, R, d)`` (rows of ``G``); True if changed.

        ``key`` identifies the corridor assignment (e.g. the leg per step): when it equals
        the installed one nothing is recomputed.
        """
        if key is not None and key == self._corr_key:
            return False
        normals = self._obstacle_normals(normals)
        Np, Rc = self.Np, self.Rc
        rows = np.einsum("jka,ajc->jkac", normals, self.Gam).reshape(Np * Rc,
                                                                     self.d * self.Nc)
        self.G[self.r_corr:self.r_wall, :self.d * self.Nc] = rows
        self._corridor_free_part(normals)
        self._corr_key = key
        self._G_dirty = True
        return True

    def _corridor_free_part(self, normals: np.ndarray) -> None:
        """``a_jk . (free response at j)`` as rows on ``z`` of the step's one product."""
        Fr = self._Fblk.reshape(self.d, self.Np, self.nz_plane)
        self._Theta[self._at_corr, :self.nz_plane] = \
            -np.einsum("jka,ajc->jkc", normals, Fr).reshape(-1, self.nz_plane)
        self._normals = normals.copy()

    def _stop_inputs(self, z: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """``(d Nc,)`` by axis: the model's quickest stop from now, each input ramped at
        its rate limit from ``u_prev`` to the one that holds the model still (``-d``, the
        disturbance estimate, inside the input bounds). It keeps every hard constraint
        (input bounds, rates), so bounds that contain its prediction are feasible."""
        # ufuncs into buffers, no np.clip/np.repeat: this runs every step (at Np = 5 the
        # step's Python time is as long as PIQP's solve, docs/mpc.md)
        hold = np.minimum(np.maximum(np.negative(z[self._dist_at]), self.u_min), self.u_max)
        ramp = self._ramp                                    # (d, Nc)
        ramp[:] = (u_prev - hold)[:, None]
        np.subtract(ramp, np.minimum(np.maximum(ramp, self._k_rate_lo), self._k_rate),
                    out=ramp)
        ramp += hold[:, None]
        return self._ramp_flat

    def _wall_bounds(self, lo: np.ndarray, hi: np.ndarray, room: np.ndarray,
                     z: np.ndarray, u_prev: np.ndarray) -> None:
        """The bounds ``lo <= Gamma U <= hi`` (``(d Np,)`` by axis: the walls less the free
        response ``F z``) widened in place only where the quickest stop
        (:meth:`_stop_inputs`) would leave them; the largest widening, in plane units,
        goes to the step's reported slack.

        ``room`` ``(2 d Np,)`` is each wall's distance from the free response less the
        farthest any input inside its bounds takes ``Gamma U`` (``_any_reach``):
        ``[hi - reach; -lo - reach]``. Where all of it is >= 0 (the common case) no stop
        can leave a wall and nothing more is computed."""
        if np.minimum.reduce(room) >= 0.0:
            self._widened = 0.0
            return
        stop = self._Gblk @ self._stop_inputs(z, u_prev)
        self._widened = max(0.0, float(np.maximum.reduce(stop - hi)),
                            float(np.maximum.reduce(lo - stop)))
        np.maximum(hi, stop, out=hi)
        np.minimum(lo, stop, out=lo)

    def _per_step_data(self) -> None:
        """Index arrays and matrices that let :meth:`solve` update every vector with a few
        whole-array operations (the step's Python time is what the loop pays besides
        the solver: ``bench/mpc.py`` prints the ratio). ``z`` is the plane axes' stacked
        augmented states, each axis's disturbance last."""
        d, Np, Nc = self.d, self.Np, self.Nc
        nU = d * Nc
        self._first = np.arange(d) * Nc
        self._rate_lo = np.repeat(-self.rate_max, Nc)
        self._rate_hi = np.repeat(self.rate_max, Nc)
        if self.r_corr:                   # the rate rows (SparsePlaneMPC's l1: bounds)
            self.h_l[:nU], self.h_u[:nU] = self._rate_lo, self._rate_hi
            self._rate_rows = (self.h_l[0:nU:Nc], self.h_u[0:nU:Nc])   # views: du_0/axis
        self._u_lo = np.repeat(self.u_min, Nc)
        self._u_hi = np.repeat(self.u_max, Nc)
        nzs = [f.shape[1] for f in self.F]
        self.nz_plane = sum(nzs)
        self._zsl = [slice(int(o), int(o) + k) for o, k in
                     zip(np.cumsum([0] + nzs[:-1]), nzs, strict=True)]
        # the free response of every axis at once: [F_0 z_0, F_1 z_1, ...] by axis
        Fb = np.zeros((d * Np, self.nz_plane))
        for a in range(d):
            Fb[a * Np:(a + 1) * Np, self._zsl[a]] = self.F[a]
        self._Fblk = Fb
        self._dist_at = np.cumsum(nzs) - 1                # each axis's disturbance state
        G = np.zeros((d * Np, nU))                        # outputs from inputs, by axis
        for a in range(d):
            G[a * Np:(a + 1) * Np, a * Nc:(a + 1) * Nc] = self.Gam[a]
        self._Gblk = G
        # |Gamma U| at most, any U inside the input bounds, by axis
        ulim = np.repeat(np.maximum(np.abs(self.u_min), np.abs(self.u_max)), Nc)
        self._any_reach = np.abs(G) @ ulim
        self._c = self.c0.copy()
        self._hu_corr = self.h_u[self.r_corr:self.r_wall]           # a view: the obstacles
        self._k_rate = np.arange(1, Nc + 1)[None, :] * self.rate_max[:, None]   # (d, Nc)
        self._k_rate_lo = -self._k_rate
        self._ramp_flat = np.zeros(d * Nc)
        self._ramp = self._ramp_flat.reshape(d, Nc)
        self._widened = 0.0
        if self.l1:
            Kw, r = self.tracked.size, self.r_abs
            tp, ep, gp = [], [], []
            for a in range(d):
                tp.append(r + a * 2 * Kw + np.arange(Kw))
            r += 2 * Kw * d
            for a in range(d):
                ep.append(r + a * 2 * Nc + np.arange(Nc))
            r += 2 * Nc * d
            for a in range(d if self.nGr else 0):
                gp.append(r + a * 2 * Nc)
            self._tp = np.concatenate(tp)
            self._ep = np.concatenate(ep)
            self._gp = np.array(gp, dtype=int)
            self.h_u[r:] = 0.0
        self._step_products()

    def _step_products(self) -> None:
        """This form's every-step product ``Θ θ`` (:meth:`solve`), built once.

        l2: ``c_U = H err + 2 rho_u mult dist - 2 rho_du u_prev e_first`` (``Dm' e0 = e0``)
        with ``err = (Fblk z - refs) / sigma``: linear in ``θ = [z | refs (Np, d) | u_prev]``;
        l1: the tracking errors at the weighted steps instead of ``c_U`` (the cost is fixed).
        """
        d, Np, Nc, Fb = self.d, self.Np, self.Nc, self._Fblk
        nU = d * Nc
        s = self.settings
        sig = np.repeat(self.sigma, Np)                    # by axis, as Fblk's rows
        He = np.zeros((nU, d * Np))
        for a in range(d):
            He[a * Nc:(a + 1) * Nc, a * Np:(a + 1) * Np] = \
                2.0 * (self.Gam[a] / self.sigma[a]).T * self.w
        Hz = He @ (Fb / sig[:, None])
        for a in range(d):
            Hz[a * Nc:(a + 1) * Nc, self._dist_at[a]] += 2.0 * s.input_weight * self.mult
        # refs arrive (Np, d) row-major: column j d + a is axis a at step j
        Hr = -(He / sig[None, :]).reshape(nU, d, Np).transpose(0, 2, 1).reshape(nU, Np * d)
        Hu = np.zeros((nU, d))
        Hu[self._first, np.arange(d)] = -2.0 * s.rate_weight
        H = np.hstack([Hz, Hr, Hu])
        nz, R = self.nz_plane, self.R
        at_off = nz + Np * d + d
        self._theta = np.empty(at_off + Np * R + 1)        # [z | refs | u_prev | offsets | 1]
        self._theta[-1] = 1.0
        self._at_off = slice(at_off, at_off + Np * R)
        if self.l1:
            rows = np.concatenate([a * Np + self.tracked for a in range(d)])
            # the tracking errors at the weighted steps, by axis (its rows replace H's)
            H = np.hstack([Fb[rows] / sig[rows, None],
                           -np.eye(Np * d)[[j * d + a for a in range(d)
                                            for j in self.tracked]]
                           / sig[rows, None], np.zeros((rows.size, d))])
        # every vector of the step from one product, Θ θ, written in place into one buffer
        # whose parts are c, h_l and h_u themselves (the arrays PIQP is updated with),
        # then the walls' room (:meth:`_wall_bounds`) and the free response F z (for the
        # predictions). Constants come from θ's last entry, 1 (the infinite ones too: a
        # row holding only -inf there stays -inf); set_corridor writes the obstacle
        # rows' z part, -a_jk . F_j z
        n, m, nC, nW, Rc = self.n, self.m, Np * self.Rc, d * Np, self.Rc
        iL, iU, iW = n, n + m, n + 2 * m                 # where h_l, h_u, the room start
        Th = np.zeros((iW + 3 * nW, self._theta.size))
        if self.l1:
            Th[:n, -1] = self.c0                          # the LP's cost does not move
        else:
            Th[:nU, :H.shape[1]] = H                      # c_U; the slacks' weights: c0
            Th[nU:n, -1] = self.c0[nU:]
        Th[iL:iU, -1] = self.h_l                          # the set-up's h_l, h_u: rate
        Th[iU:iW, -1] = self.h_u                          # limits, -inf, l1 rows' zeros
        Th[iL + self._first, at_off - d + np.arange(d)] = 1.0     # du_0 = u_0 - u_prev
        Th[iU + self._first, at_off - d + np.arange(d)] = 1.0
        oc = iU + self.r_corr + np.arange(nC)             # the obstacle rows' offsets
        j, k = np.divmod(np.arange(nC), Rc) if Rc else (np.zeros(0, int),) * 2
        Th[oc, -1] = 0.0
        Th[oc, at_off + j * R + k] = 1.0
        ja = np.arange(nW)
        a, j = np.divmod(ja, Np)
        hi_col, nlo_col = at_off + j * R + Rc + a, at_off + j * R + Rc + d + a
        wl, wu = iL + self.r_wall + ja, iU + self.r_wall + ja     # the walls' rows
        Th[wl, -1] = Th[wu, -1] = 0.0
        Th[wu, hi_col] = 1.0                                       # hi - F z
        Th[wl, nlo_col] = -1.0                                     # lo - F z
        Th[wu, :nz] = Th[wl, :nz] = -Fb
        Th[iW + ja, hi_col] = 1.0                                  # room: hi - F z - reach
        Th[iW + nW + ja, nlo_col] = 1.0                            # F z - lo - reach
        Th[iW:iW + 2 * nW, :nz] = np.vstack([-Fb, Fb])
        Th[iW:iW + 2 * nW, -1] = -np.tile(self._any_reach, 2)
        Th[iW + 2 * nW:, :nz] = Fb
        if self.l1:     # the |.| rows: tracking errors, u + d, du_0 = u_0 - u_prev
            Kw = self.tracked.size
            Th[iU + self._tp, :H.shape[1]] = -H
            Th[iU + self._tp + Kw, :H.shape[1]] = H
            for a in range(d):
                ep = self._ep[a * Nc:(a + 1) * Nc]
                Th[iU + ep, self._dist_at[a]] = -1.0
                Th[iU + ep + Nc, self._dist_at[a]] = 1.0
                if self.nGr:
                    Th[iU + self._gp[a], at_off - d + a] = 1.0
                    Th[iU + self._gp[a] + Nc, at_off - d + a] = -1.0
        self._Theta = Th
        self._prod = buf = np.zeros(Th.shape[0])
        buf[:n], buf[iL:iU], buf[iU:iW] = self._c, self.h_l, self.h_u
        self._c, self.h_l, self.h_u = buf[:n], buf[iL:iU], buf[iU:iW]     # views
        self._rate_rows = (self.h_l[0:nU:Nc], self.h_u[0:nU:Nc])
        self._hu_corr = self.h_u[self.r_corr:self.r_wall]
        self._hl_wall = self.h_l[self.r_wall:self.r_abs]
        self._hu_wall = self.h_u[self.r_wall:self.r_abs]
        self._at_corr = slice(iU + self.r_corr, iU + self.r_wall)
        self._at_room = slice(iW, iW + 2 * nW)
        self._at_free = slice(iW + 2 * nW, None)

    def _set_rate_bounds(self, u_prev: np.ndarray) -> None:
        """The rate rows ``du_0 = u_0 - u_prev``: only their first row per axis moves."""
        lo, hi = self._rate_rows
        np.subtract(u_prev, self.rate_max, out=lo)
        np.add(u_prev, self.rate_max, out=hi)

    def solve(self, z: np.ndarray, u_prev: np.ndarray, refs: np.ndarray,
              offsets: np.ndarray) -> MPCSolution:
        """Update the vectors for this step and solve.

        ``z`` the plane axes' augmented states stacked (axis by axis, each
        ``[x_a; d_a]``), ``u_prev`` (d,) the inputs applied over the last step, ``refs``
        (Np, d) the reference, ``offsets`` (Np, R) the corridor bounds matching the
        installed normals, finite: the walls make every corridor row so
        (:func:`~.corridor.route_corridors`), and PIQP zeroes a row whose bounds are
        infinite.
        """
        t0 = time.perf_counter()
        th = self._theta
        nz = self.nz_plane
        th[:nz] = z
        th[nz:self._at_off.start - self.d] = refs.ravel()
        th[self._at_off.start - self.d:self._at_off.start] = u_prev
        th[self._at_off] = offsets.ravel()
        prod = self._prod
        np.matmul(self._Theta, th, out=prod)            # c, h_l, h_u, the walls' room
        self._wall_bounds(self._hl_wall, self._hu_wall, prod[self._at_room], z, u_prev)
        free = prod[self._at_free]
        if self._G_dirty:
            self._update_with_G(c=self._c, h_l=self.h_l, h_u=self.h_u)
        else:
            self.solver.update(c=self._c, h_l=self.h_l, h_u=self.h_u)
        t1 = time.perf_counter()
        status = self.solver.solve()
        t2 = time.perf_counter()
        return self._solution(status, free, t0, t1, t2)

    def _update_with_G(self, **vectors: np.ndarray) -> None:
        """PIQP's ``update()`` with a new corridor's ``G`` and this step's vectors. PIQP's
        scaling (preconditioner) is computed again only here; every other update reuses
        it (re-equilibrating at every update cost more than the solve at long horizons)."""
        st = self.solver.settings
        st.preconditioner_reuse_on_update = False
        self.solver.update(G=self.G, **vectors)
        self._G_dirty = False
        st.preconditioner_reuse_on_update = True

    def _solution(self, status, free: np.ndarray, t0: float, t1: float, t2: float,
                  ) -> MPCSolution:
        """The step's :class:`MPCSolution` from PIQP's result (``free``: the outputs'
        free response by axis, dense form; the sparse form passes its constant output
        part)."""
        res = self.solver.result
        x = res.x
        ok = status == self._solved_ok
        if ok:   # finite: one dot product (NaN and inf pass through it; C-level calls only,
            # ndarray.max/.sum are Python functions, costly at this size)
            ok = math.isfinite(float(x @ x))
        if ok:
            uf = np.minimum(np.maximum(x[:self.nU], self._u_lo), self._u_hi)
            pred = self._predicted(x, uf, free)
            slack = max(x[self.iS:self.iS + self._slacks_used].tolist() + [self._widened])
            U = uf.reshape(self.d, self.Nc).T
            slack = slack if slack > 0.0 else 0.0
            state = "solved"
        else:
            U = np.full((self.Nc, self.d), np.nan)
            pred = np.full((self.Np, self.d), np.nan)
            slack = float("nan")
            state = str(status).split(".")[-1].lower()
        return MPCSolution(u=U[0], sequence=U, status=state, ok=ok, slack=slack,
                           iterations=int(res.info.iter), solve_ms=1e3 * (t2 - t1),
                           update_ms=1e3 * (t1 - t0), predicted=pred)

    def dense_point(self, x: np.ndarray) -> np.ndarray:
        """The point ``x`` of this form's QP as the dense form's decision vector
        ``[U | s | t | e | g]`` (the tests and ``bench/mpc.py`` compare the forms)."""
        return np.array(x[:self.iG + self.nG], dtype=float)

    def _predicted(self, x: np.ndarray, uf: np.ndarray, free: np.ndarray) -> np.ndarray:
        """``(Np, d)`` predicted outputs: free response plus the inputs' ``uf`` (by axis)."""
        return (free + self._Gblk @ uf).reshape(self.d, self.Np).T


def _without_disturbance(Az: np.ndarray, Bz: np.ndarray) -> np.ndarray:
    """The model's own dynamics: ``Az`` with the disturbance state (constant over the
    horizon, :mod:`.estimator`, kept last) taken out, so its characteristic polynomial
    is the one the inputs see. A model whose last state is not such a constant keeps
    every state (its polynomial is then one order longer: still exact, one more band)."""
    Az, Bz = np.asarray(Az, dtype=float), np.asarray(Bz, dtype=float)
    n = Az.shape[0]
    last = np.zeros(n)
    last[-1] = 1.0
    if n > 1 and np.array_equal(Az[-1], last) and Bz[-1, 0] == 0.0:
        return Az[:-1, :-1]
    return Az


def output_recursion(A: np.ndarray, Gamma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(E, EG)``: banded rows that tie a model's predicted outputs to its inputs.

    With ``alpha`` the characteristic polynomial of ``A`` (order ``n``), Cayley-Hamilton
    gives, for every initial state, ``sum_i alpha_i y_(j-i) = sum_m beta_m u_(j-m)`` for
    ``j > n``: the outputs' difference equation (the model's transfer function). ``E``
    (Np, Np) has identity rows for ``y_1 .. y_n`` and these recursions after them, so
    ``E Y = E F z + (E Gamma) U`` with ``E Gamma`` (``EG``) banded: ``n`` inputs a row
    (the prediction ``Y = F z + Gamma U`` of :func:`prediction_matrices`, move blocking
    included). The entries ``E Gamma`` has outside that band are rounding and are
    dropped."""
    Np, Nc = Gamma.shape
    n = A.shape[0]
    alpha = np.real(np.poly(A))                                   # [1, a_1 .. a_n]
    E = np.eye(Np)
    j = np.arange(n, Np)                                          # the recursion rows
    for i in range(1, n + 1):
        E[j, j - i] = alpha[i]
    EG = E @ Gamma
    band = np.zeros((Np, Nc), dtype=bool)                        # y_(j+1) from u_0 .. u_j
    for j in range(Np):
        k = np.arange(0 if j < n else j + 1 - n, j + 1)
        band[j, np.minimum(k, Nc - 1)] = True
    EG[~band] = 0.0
    return E, EG


class SparsePlaneMPC(PlaneMPC):
    """The same QP in multistage form: the predicted outputs are variables, PIQP's sparse
    solver (§5).

    The decision vector is the dense form's followed by the predicted outputs, relative
    to the current output of each axis (so the QP's numbers are the horizon's travel,
    not the position)::

        v = [ U | s | t | e | g | Y ]     Y = y_a,1 .. y_a,Np - y_a,0 per axis

    with the model as its difference equation in equality rows (:func:`output_recursion`:
    ``E_a Y_a - (E_a Gamma_a) U_a = E_a (F_a z_a - y_a,0)``, ``b`` updated every step),
    the outputs themselves in the cost and the obstacle rows, and the walls as bounds on
    the outputs (a row of ``G`` costs PIQP more than a bound). Where no input inside the
    input bounds can reach a wall the bound is the reach itself plus a step: PIQP needs a
    finite bound there, free outputs of zero weight made some QPs take 46 iterations
    instead of 11. Every matrix is banded in
    ``j``: the KKT system grows linearly in ``Np`` where the condensed one grows as
    ``Np^3``, and with one variable and one row per axis and step whatever the model's
    order (the states as variables took two of each at order 2, and 1.2-1.5x the time
    per solve at Np = 50, docs/mpc.md). Same costs, same constraints, same slack blocking as
    :class:`PlaneMPC`, so the optimum is the same (the tests compare the two). The
    matrices are built once per shape, in compressed columns; a new corridor rewrites
    only the values of its rows (same pattern: zero normal components are stored),
    every step updates ``c``, ``b``, ``h_l``, ``h_u``, ``x_l``, ``x_u``.

    The l1 LP's input changes are variables too: the ``g`` block holds ``du+`` then
    ``du-`` (``du = du+ - du-``, each in ``[0, rate_limit]``), tied to the inputs by
    equality rows ``Dm U - du+ + du- = u_prev e_0`` after the model's, and weighted
    ``du+ + du-``, which at the optimum is ``|du|`` (the LP never pays for both parts).
    So the rate limit is two bounds and ``|du|`` needs no rows: ``d Nc`` equality rows
    for ``3 d Nc`` inequality rows, the same LP, a fifth off PIQP's solve at Np = 50
    (docs/mpc.md). :meth:`dense_point` maps a point back.
    """

    def _wall_rows(self) -> int:
        return 0                                 # the walls are the outputs' bounds

    def _layout(self) -> None:
        super()._layout()
        d, Np, Nc = self.d, self.Np, self.Nc
        self.p = d * Np                                               # equality rows
        if self.l1:             # du+, du- as variables: no rate rows, no |du| rows
            self.nG, self.nGr = 2 * d * Nc, 0
            self.n = self.iG + self.nG
            self.r_corr = 0
            self.r_wall = self.r_abs = Np * self.Rc
            self.m = self.r_abs + 2 * (self.nT + self.nE)
            self.p += d * Nc                                          # du = du+ - du-
        self.iY = self.n
        self.n = self.iY + d * Np

    def _predictions(self, augmented: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
                     ) -> None:
        super()._predictions(augmented)
        self._cz = [np.asarray(Cz, dtype=float)[0] for _, _, Cz in augmented]
        rec = [output_recursion(_without_disturbance(Az, Bz), self.Gam[a])
               for a, (Az, Bz, _) in enumerate(augmented)]
        self._E = [r[0] for r in rec]
        self._EG = [r[1] for r in rec]

    def _ycols(self, a: int) -> np.ndarray:
        """``(Np,)`` the column of axis ``a``'s output at each predicted step."""
        return self.iY + a * self.Np + np.arange(self.Np)

    def _constraint_rows(self) -> None:
        """``G`` (rate, obstacle, l1 rows) and ``A`` (the model) as triplets, then in
        compressed columns with the corridor values' positions remembered."""
        import scipy.sparse as sp

        d, Np, Nc, R = self.d, self.Np, self.Nc, self.Rc
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []

        def put(r, c, v):
            r, c = np.broadcast_arrays(np.asarray(r), np.asarray(c))
            rows.append(r.ravel())
            cols.append(c.ravel())
            vals.append(np.broadcast_to(np.asarray(v, float), r.shape).ravel())

        ar = np.arange(Nc)
        for a in range(d if self.r_corr else 0):                    # rate rows: Dm U_a
            put(a * Nc + ar, a * Nc + ar, 1.0)
            put(a * Nc + ar[1:], a * Nc + ar[:-1], -1.0)
        jr = self.r_corr + np.arange(Np * R)
        put(jr, self.iS + np.repeat(self.block, R), -1.0)            # corridor slacks
        self._corr_at = sum(v.size for v in vals)
        r = self.r_corr + np.arange(Np)[:, None] * R + np.arange(R)[None, :]   # (Np, R)
        for a in range(d):                                          # corridor: n_a y_a
            put(r, self._ycols(a)[:, None], 0.0)
        self._corr_n = sum(v.size for v in vals) - self._corr_at
        if self.l1:
            self._l1_rows(put)
        r = np.concatenate(rows)
        c = np.concatenate(cols)
        v = np.concatenate(vals)
        order = np.lexsort((r, c))
        where = np.empty_like(order)
        where[order] = np.arange(order.size)
        self._corr_pos = where[self._corr_at:self._corr_at + self._corr_n]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(c, minlength=self.n))])
        self.G = sp.csc_matrix((v[order], r[order].astype(np.int32),
                                indptr.astype(np.int32)), shape=(self.m, self.n))
        self._G_data = self.G.data          # the matrix's own values: set_corridor writes them
        # the model: E_a Y_a - (E_a Gamma_a) U_a = b_a
        A = np.zeros((self.p, self.n))
        for a in range(d):
            rr = slice(a * Np, (a + 1) * Np)
            A[rr, self._ycols(a)] = self._E[a]
            A[rr, a * Nc:(a + 1) * Nc] = -self._EG[a]
        if self.l1:             # Dm U_a - du+_a + du-_a = u_prev,a e_0
            nU = d * Nc
            for a in range(d):
                rr = slice(d * Np + a * Nc, d * Np + (a + 1) * Nc)
                A[rr, a * Nc:(a + 1) * Nc] = self.Dm
                A[rr, self.iG + a * Nc:self.iG + (a + 1) * Nc] = -np.eye(Nc)
                A[rr, self.iG + nU + a * Nc:self.iG + nU + (a + 1) * Nc] = np.eye(Nc)
        self.A = sp.csc_matrix(A)
        self.b = np.zeros(self.p)
        self.P = np.zeros((self.n, self.n))
        self.c0 = np.zeros(self.n)

    def _l1_rows(self, put) -> None:
        """``|.|`` by slacks as in the dense form, the tracking rows on the outputs; no
        ``|du|`` rows (``du+ + du-``, :class:`SparsePlaneMPC`)."""
        d, Nc = self.d, self.Nc
        Kw = self.tracked.size
        r = self.r_abs
        kk = np.arange(Kw)
        for a in range(d):
            yc = self._ycols(a)[self.tracked]
            for sign in (1.0, -1.0):
                put(r + kk, yc, sign / self.sigma[a])
                put(r + kk, self.iT + a * Kw + kk, -1.0)
                r += Kw
        ar = np.arange(Nc)
        for a in range(d):
            for sign in (1.0, -1.0):
                put(r + ar, a * Nc + ar, sign)
                put(r + ar, self.iE + a * Nc + ar, -1.0)
                r += Nc

    def _l1_cost(self) -> None:
        self._l1_weights()   # (the |.| rows are among the constraint rows here)

    def _l2_cost(self) -> None:
        s, P, Nc, nS = self.settings, self.P, self.Nc, self.nS
        for a in range(self.d):
            cols = slice(a * Nc, (a + 1) * Nc)
            P[cols, cols] = 2.0 * s.input_weight * np.diag(self.mult) \
                + 2.0 * s.rate_weight * self.Dm.T @ self.Dm
            yc = self._ycols(a)
            P[yc, yc] = 2.0 * self.w / self.sigma[a] ** 2
        P[self.iS:self.iS + nS, self.iS:self.iS + nS] = 2.0 * s.slack_quadratic * np.eye(nS)
        self.c0[self.iS:self.iS + nS] = s.slack_weight

    def _bounds(self) -> None:
        super()._bounds()
        self.x_l[self.iY:] = -np.inf                                  # outputs are free
        self.x_u[self.iT:self.iY] = 1e3         # finite from the set-up: _abs_bounds
        if self.l1:                             # du+, du-: the rate limit
            self.x_u[self.iG:self.iY] = np.tile(np.repeat(self.rate_max, self.Nc), 2)

    def _setup_piqp(self) -> None:
        """PIQP's sparse solver, set up once; ``update()`` with same-pattern data."""
        import piqp
        import scipy.sparse as sp

        self.P_csc = sp.csc_matrix(np.triu(self.P))
        self.solver = piqp.SparseSolver()
        st = self.solver.settings
        st.verbose = False
        st.max_iter = self.settings.max_iter
        st.eps_abs, st.eps_rel = PIQP_EPS_ABS, PIQP_EPS_REL
        # the duality gap at the residuals' tolerance: the multistage LP's gap stalls
        # near 1e-7 absolute (rounding over the longer KKT system) where PIQP's default
        # 1e-8 + 1e-9 |objective| ran out the iteration budget on a solved problem
        st.eps_duality_gap_abs, st.eps_duality_gap_rel = PIQP_EPS_ABS, PIQP_EPS_REL
        st.compute_timings = False
        self._set_rate_bounds(np.zeros(self.d))
        self.solver.setup(self.P_csc, self.c0.copy(), self.A, self.b, self.G, self.h_l,
                          self.h_u, self.x_l, self.x_u)
        self._solved_ok = piqp.PIQP_SOLVED

    def qp_data(self) -> dict:
        """As :meth:`PlaneMPC.qp_data`, plus the equality rows ``A v = b`` (the model);
        ``P`` and ``G`` dense (for the peers of ``bench/mpc.py``)."""
        return {"P": self.P.copy(), "c": getattr(self, "_c", self.c0).copy(),
                "G": self.G.toarray(), "h_l": self.h_l.copy(), "h_u": self.h_u.copy(),
                "x_l": self.x_l.copy(), "x_u": self.x_u.copy(), "A": self.A.toarray(),
                "b": self.b.copy()}

    def _step_products(self) -> None:
        """This form's maps from ``z`` (and ``u_prev``), each built once from the model:
        the current outputs ``out = Mo z``, the model rows' right-hand side ``b = Mb z``,
        the cost ``c = c0 + Mc [z | u_prev] + (refs at the output columns)``."""
        d, Np, Nc, nzp = self.d, self.Np, self.Nc, self.nz_plane
        s = self.settings
        Mo = np.zeros((d, nzp))
        Mb = np.zeros((self.p, nzp))
        Mc = np.zeros((self.n, nzp + d))
        for a in range(d):
            o, dist = self._zsl[a], self._dist_at[a]
            Mo[a, o] = self._cz[a]                       # y_a,0 = Cz z_a
            Mb[a * Np:(a + 1) * Np, o] = self._E[a] @ (self.F[a] - self._cz[a][None, :])
            if not self.l1:
                Mc[a * Nc:(a + 1) * Nc, dist] = 2.0 * s.input_weight * self.mult
                Mc[a * Nc, nzp + a] = -2.0 * s.rate_weight
                # 2 w_j (y_j - r_j) / sigma^2 with y_j = Y_j + y_0: the y_0 part here
                Mc[self._ycols(a), :nzp] = (2.0 * self.w / self.sigma[a] ** 2)[:, None] \
                    * Mo[a][None, :]
        self._Mc = Mc
        self._du0 = d * Np + np.arange(d) * Nc          # l1: the rows of du_0 in A
        self._any_reach2 = np.tile(self._any_reach, 2)
        # one product a step: the model rows' b, the free response F z (the walls), the
        # outputs' free part Y_free = F z - y_0 (the bounds' shift) and the outputs y_0
        self._Mstep = np.vstack([Mb, self._Fblk, self._Fblk - np.repeat(Mo, Np, axis=0), Mo])
        # Gamma U over every input inside the input bounds and a step beyond (sigma: a
        # step's travel at full speed)
        up = [np.full(Nc, v) for v in self.u_max]
        dn = [np.full(Nc, v) for v in self.u_min]
        hi = np.concatenate([np.maximum(G, 0) @ up[a] + np.minimum(G, 0) @ dn[a]
                             for a, G in enumerate(self.Gam)])
        lo = np.concatenate([np.maximum(G, 0) @ dn[a] + np.minimum(G, 0) @ up[a]
                             for a, G in enumerate(self.Gam)])
        step = np.repeat(self.sigma, Np)
        self._reach_hi, self._reach_lo = hi + step, lo - step
        self._zu = np.empty(nzp + d)
        if not self.l1:
            self._cyi = np.concatenate([self._ycols(a) for a in range(d)])
            self._cri = np.concatenate([np.arange(Np) * d + a for a in range(d)])
            self._cyc = np.concatenate([-2.0 * self.w / self.sigma[a] ** 2
                                        for a in range(d)])
        if self.l1:     # the l1 slacks' bounds (_abs_bounds): what does not move, once
            ulim = np.maximum(np.abs(self.u_min), np.abs(self.u_max))
            Kw = self.tracked.size
            rows = np.concatenate([a * Np + self.tracked for a in range(d)])
            self._Ft = self._Fblk[rows]
            self._reach_t = self._any_reach[rows]      # sum |Gamma| u_max at those steps
            self._sig_t = np.repeat(self.sigma, Kw)
            self._ulim1 = ulim + 1.0

    def _abs_bounds(self, z: np.ndarray, refs: np.ndarray, u_prev: np.ndarray,
                    dist: np.ndarray) -> None:
        """Upper bounds on the l1 slacks that no feasible point reaches (the inputs are
        hard-bounded, so ``|y_j - r_j|``, ``|u + d|`` and ``|du|`` are): they change
        nothing in the optimum but keep the interior point from starting the slacks of a
        tiny weight (W1's 1e-5) at 1e4 and crawling back (PIQP hit its iteration budget
        on the multistage problem without them)."""
        x_u = self.x_u
        free = self._Ft @ z
        x_u[self.iT:self.iT + self.nT] = \
            (np.abs(free - refs[self.tracked].T.ravel()) + self._reach_t) / self._sig_t + 1.0
        x_u[self.iE:self.iE + self.nE] = np.repeat(self._ulim1 + np.abs(dist), self.Nc)

    def set_corridor(self, normals: np.ndarray, key: tuple | None = None) -> bool:
        """Install the corridor normals ``(Np, R, d)``: only the obstacle rows' values of
        ``G`` change (``n_jka`` on ``y_a,j``); True if changed."""
        if key is not None and key == self._corr_key:
            return False
        normals = self._obstacle_normals(normals)
        self._G_data[self._corr_pos] = normals.transpose(2, 0, 1).ravel()  # in G, in place
        self._normals = normals.copy()
        self._corr_key = key
        self._G_dirty = True
        return True

    def solve(self, z: np.ndarray, u_prev: np.ndarray, refs: np.ndarray,
              offsets: np.ndarray) -> MPCSolution:
        """As :meth:`PlaneMPC.solve`: the same arguments, the same solution."""
        t0 = time.perf_counter()
        bf = self._Mstep @ z                     # the model rows' b; F z; Y_free; y_a,0
        out = bf[-self.d:]                       # the outputs now
        self.b[:] = bf[:self.p]
        h_u, c = self.h_u, self._c
        if self.l1:
            dist = z[self._dist_at]
            self._abs_bounds(z, refs, u_prev, dist)
            ra = ((refs[self.tracked] - out) / self.sigma).T.ravel()
            h_u[self._tp] = ra
            h_u[self._tp + self.tracked.size] = -ra
            dr = np.repeat(dist, self.Nc)             # the |u + d| rows
            h_u[self._ep] = -dr
            h_u[self._ep + self.Nc] = dr
        else:
            zu = self._zu
            zu[:self.nz_plane] = z
            zu[self.nz_plane:] = u_prev
            np.matmul(self._Mc, zu, out=c)
            c += self.c0
            c[self._cyi] += self._cyc * refs.ravel()[self._cri]
        self._set_rate_bounds(u_prev)
        np.subtract(offsets[:, :self.Rc].ravel(), (self._normals @ out).ravel(),
                    out=self._hu_corr)
        self._output_bounds(offsets, bf, z, u_prev)
        vectors = dict(c=c, b=self.b, h_l=self.h_l, h_u=h_u, x_l=self.x_l, x_u=self.x_u)
        if self._G_dirty:
            self._update_with_G(**vectors)
        else:
            self.solver.update(**vectors)
        t1 = time.perf_counter()
        status = self.solver.solve()
        t2 = time.perf_counter()
        return self._solution(status, out, t0, t1, t2)

    def _set_rate_bounds(self, u_prev: np.ndarray) -> None:
        """l2: the rate rows (:meth:`PlaneMPC._set_rate_bounds`); l1: the right-hand side
        of ``du_0 = u_0 - u_prev`` in the equality rows."""
        if self.r_corr:
            super()._set_rate_bounds(u_prev)
        else:
            self.b[self._du0] = u_prev

    def dense_point(self, x: np.ndarray) -> np.ndarray:
        v = super().dense_point(x)
        if not self.l1:
            return v
        nU = self.nU                                    # |du| = du+ + du- at the optimum
        return np.concatenate([v[:self.iG], v[self.iG:self.iG + nU] + v[self.iG + nU:]])

    def _output_bounds(self, offsets: np.ndarray, bf: np.ndarray, z: np.ndarray,
                       u_prev: np.ndarray) -> None:
        """The walls as bounds on ``Y = (F z - y_0) + Gamma U`` (:meth:`_wall_bounds`'s on
        ``Gamma U``, shifted by the free part), no wider than where ``Gamma U`` can reach
        with the inputs inside their bounds, plus a step: a bound that never
        binds (``_reach_lo`` .. ``_reach_hi``). ``bf`` is this step's ``_Mstep z``."""
        d, p, Rc = self.d, self.p, self.Rc
        nW = d * self.Np
        free, shift = bf[p:p + nW], bf[p + nW:p + 2 * nW]
        walls = offsets[:, Rc:].T                                    # (2 d, Np)
        hi = walls[:d].ravel() - free
        lo = np.negative(walls[d:].ravel()) - free
        room = np.concatenate([hi, -lo]) - self._any_reach2
        self._wall_bounds(lo, hi, room, z, u_prev)
        np.add(np.minimum(hi, self._reach_hi), shift, out=self.x_u[self.iY:])
        np.add(np.maximum(lo, self._reach_lo), shift, out=self.x_l[self.iY:])

    def _predicted(self, x: np.ndarray, uf: np.ndarray, out: np.ndarray) -> np.ndarray:
        return x[self.iY:].reshape(self.d, self.Np).T + out


#: per cost, from this many predicted steps ``form = "auto"`` takes the sparse form: where
#: it was the faster in bench/mpc.py (the l1 LP's condensed rows are dense in U early)
SPARSE_FROM_HORIZON = {"l2": 9, "l1": 3}


def plane_mpc(augmented: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
              settings: MPCConfig, rows_per_step: int, sigma: np.ndarray,
              u_min: np.ndarray, u_max: np.ndarray, rate_max: np.ndarray) -> PlaneMPC:
    """The plane QP in the form ``[mpc] form`` asks for (``auto``: by the horizon)."""
    form = getattr(settings, "form", "auto")
    if form == "auto":
        form = "sparse" if settings.horizon >= SPARSE_FROM_HORIZON[settings.cost] else "dense"
    cls = SparsePlaneMPC if form == "sparse" else PlaneMPC
    mpc = cls(augmented, settings, rows_per_step, sigma, u_min, u_max, rate_max)
    mpc.form = form
    return mpc
