"""Model reduction, the Kalman filter, corridors, weights and the MPC QP (report §5–§7)."""

import numpy as np
import pytest

from shovel.config.errors import InvalidConfig
from shovel.planning.coarse.field import parse_field
from shovel.planning.control.controller import PlaneController
from shovel.planning.control.corridor import route_corridors
from shovel.planning.control.estimator import KalmanFilter
from shovel.planning.control.mpc import WEIGHT_PRESETS, horizon_weights, parse_weights
from shovel.planning.control.plant import LoopbackPlant
from shovel.planning.control.reduction import reduce_model


# -- reduction --------------------------------------------------------------------------
@pytest.mark.parametrize("axis, order, tol", [("z", 2, 0.1), ("shoulder", 2, 1.2),
                                              ("elbow", 3, 0.8)])
def test_reduced_models_keep_integrator_and_gain(models, axis, order, tol):
    full = models[axis]
    red = reduce_model(full, order)
    m = red.model
    assert m.order == order and m.dt == full.dt
    d = m.discretize(0.03)
    mag = np.sort(np.abs(np.linalg.eigvals(d.A)))
    assert abs(mag[-1] - 1) < 1e-9 and (order == 1 or mag[-2] < 0.999)
    assert d.velocity_gain() == pytest.approx(full.discretize(0.03).velocity_gain(), rel=1e-6)
    f = np.array([0.2, 1.0, 3.0, 8.0])       # Hz, below the 16.7 Hz Nyquist of 0.03 s
    err = np.abs(m.frequency_response(f) - full.frequency_response(f))
    assert err.max() < tol                       # counts per unit input
    assert red.error_bound > 0 and np.all(np.diff(red.hsv) <= 0)


def test_full_order_is_identity(models):
    m = models["shoulder"]
    assert reduce_model(m, m.order).model is m
    with pytest.raises(InvalidConfig):
        reduce_model(m, 0)


# -- estimator --------------------------------------------------------------------------
def test_kalman_disturbance_estimates_input_offset(models):
    """Plant = full model with a constant input offset; filter on the reduced model."""
    dt, bias = 0.03, 0.08
    plant = LoopbackPlant({"z": models["z"]}, internal_dt=0.001)
    kf = KalmanFilter.design(reduce_model(models["z"], 2).model.discretize(dt),
                             measurement_std=0.3)
    kf.reset(0.0)
    u = 0.0
    for k in range(400):
        u = 0.3 * np.sin(0.05 * k)
        plant.step({"z": u + bias}, dt)
        kf.update(float(plant.counts()["z"]), u)
    assert kf.disturbance == pytest.approx(bias, abs=0.01)
    assert abs(kf.output() - plant.output()["z"]) < 1.0


# -- weights (§7.4) ---------------------------------------------------------------------
def test_w1_weighs_last_prediction_most():
    # report order [w(y_k+6) .. w(y_k+2)] = [1 0 0 0 1e-5]: time order reversed
    np.testing.assert_allclose(horizon_weights("W1", 5), [1e-5, 0, 0, 0, 1])
    np.testing.assert_allclose(horizon_weights("W1", 8), [1e-5] + [0] * 6 + [1])
    np.testing.assert_allclose(horizon_weights("W2", 3), [1 / 27, 1 / 9, 1 / 3])
    np.testing.assert_allclose(horizon_weights("w8", 4), [1, 0, 0, 1])
    np.testing.assert_allclose(horizon_weights([3, 2, 1], 3), [1, 2, 3])
    assert set(WEIGHT_PRESETS) == {f"W{i}" for i in range(1, 9)}
    assert parse_weights("1, 0 0.5") == [1.0, 0.0, 0.5] and parse_weights("w3") == "W3"


@pytest.mark.parametrize("spec", ["W9", [1, 2], [0, 0, 0], [1, -1, 1], "x"])
def test_bad_weights(spec):
    with pytest.raises(InvalidConfig):
        horizon_weights(spec, 3)


# -- corridor ---------------------------------------------------------------------------
def test_corridor_contains_leg_and_excludes_obstacles():
    rng = np.random.default_rng(3)
    lo = rng.uniform(0, 90, size=(60, 2))
    boxes = (lo, lo + rng.uniform(1, 8, size=(60, 2)))
    fld = parse_field({"obstacles": [{"min": list(a), "max": list(b)}
                                     for a, b in zip(*boxes, strict=True)]})
    # legs that are clear of every box: sample random segments, keep the clear ones
    from shovel.planning.coarse.field import points_in_obstacles
    legs = []
    while len(legs) < 15:
        p, q = rng.uniform(0, 100, size=(2, 2))
        t = np.linspace(0, 1, 400)[:, None]
        if not points_in_obstacles(fld.mins, fld.maxs, p + t * (q - p)).any():
            legs.append((p, q))
    for p, q in legs:
        corr = route_corridors(np.stack([p, q]), fld.mins, fld.maxs, None, rows=60)
        seg = p + np.linspace(0, 1, 50)[:, None] * (q - p)
        assert corr.contains(0, seg, tol=1e-9).all()
        # every obstacle's interior is outside: its centre violates its own row
        kept = corr.obstacle[0] >= 0
        assert kept.sum() == 60
        idx = corr.obstacle[0][kept]
        centre = (fld.mins[idx] + fld.maxs[idx]) / 2
        a, b = corr.normals[0][kept], corr.offsets[0][kept]
        assert np.all(np.einsum("kd,kd->k", a, centre) > b)
        # and every box lies entirely on the far side of its half-plane
        box_lo = np.einsum("kd,kd->k", a, centre) - np.abs(a) @ np.ones(2) * 0 \
            - np.einsum("kd,kd->k", np.abs(a), (fld.maxs[idx] - fld.mins[idx]) / 2)
        assert np.all(box_lo >= b - 1e-9)


def test_corridor_shape_fixed_and_padded():
    mins, maxs = np.array([[1.0, 1.0]]), np.array([[2.0, 2.0]])
    walls = np.array([[-5.0, -5.0], [5.0, 5.0]])
    wp = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 3.0]])
    corr = route_corridors(wp, mins, maxs, walls, rows=6, backoff=0.1)
    assert corr.normals.shape == (2, 6 + 4, 2) and np.all(np.isfinite(corr.offsets))
    # leg 0 runs below the box: separated by y <= 1 - backoff; the goal stays inside
    assert corr.contains(0, np.array([[1.5, 0.85]]))[0]
    assert not corr.contains(0, np.array([[1.5, 0.95]]))[0]
    assert corr.contains(1, wp[-1:])[0]


# -- the controller's QP ----------------------------------------------------------------
def _controller(cfg, models, **kw):
    return PlaneController(cfg, models, **kw)


def _counts(ctl, p):
    c = {a: 0.0 for a in ctl.axes}
    for i, a in enumerate(ctl.plane):
        c[a] = p[i] / ctl.upc[a]
    return c


def test_matrices_built_once_vectors_updated(cfg, models):
    ctl = _controller(cfg, models)
    ctl.reset(_counts(ctl, [0.0, -50.0]))
    ctl.set_route([[0.0, -50.0], [1.0, -50.0], [1.0, -40.0]])
    P_before, solver = ctl.mpc.P.copy(), ctl.mpc.solver
    ctl.step(_counts(ctl, [0.0, -50.0]))
    G_first = ctl.mpc.G.copy()
    ctl.step(_counts(ctl, [0.0, -50.0]))
    assert ctl.mpc.solver is solver                       # set up once
    np.testing.assert_array_equal(ctl.mpc.P, P_before)   # never rebuilt
    np.testing.assert_array_equal(ctl.mpc.G, G_first)    # same corridor: G untouched
    assert not ctl.mpc.set_corridor(ctl.corridors.normals[[0] * 5], ctl.mpc._corr_key)


def test_stacked_estimate_is_every_filters_own_update(cfg, models):
    """The controller's one-product filter step (every axis at once, the filters' states
    views of one vector) is each axis's Kalman update (:meth:`KalmanFilter.update`) on
    the same reading and input, on time and late, and stays bound after a reset."""
    from dataclasses import replace

    ctl = _controller(cfg, models)
    ctl.reset(_counts(ctl, [0.0, -50.0]))
    ctl.set_route([[0.0, -50.0], [5.0, -40.0]])
    rng = np.random.default_rng(4)
    for k in range(40):
        if k == 20:
            ctl.reset(_counts(ctl, [0.5, -48.0]))
        before = {a: replace(ctl.filters[a], z=ctl.filters[a].z.copy()) for a in ctl.axes}
        u_before = ctl.u_prev
        counts = _counts(ctl, ctl.position() + rng.normal(0, [0.02, 0.3]))
        counts["elbow"] = float(rng.integers(-3, 3))
        if k % 7 == 3:                          # a late step goes the per-axis way
            ctl.step(counts, ctl.dt * 1.5)
            continue
        ctl.step(counts)
        for a in ctl.axes:
            want = before[a].update(ctl.to_units[a](counts[a]), u_before[a])
            np.testing.assert_allclose(ctl.filters[a].z, want, rtol=1e-12, atol=1e-9)
            assert np.shares_memory(ctl.filters[a].z, ctl._Z)
    want = np.array([ctl.filters[a].output() for a in ctl.plane])
    np.testing.assert_allclose(ctl.position(), want, rtol=1e-12)


def test_solver_failure_brakes_never_raises(cfg, models):
    """An exhausted iteration budget: shifted last sequence, then a ramp to zero."""
    ctl = _controller(cfg, models)
    ctl.reset(_counts(ctl, [0.0, -50.0]))
    ctl.set_route([[0.0, -50.0], [5.0, -40.0]])
    for _ in range(20):                     # get moving with a working solver
        st = ctl.step(_counts(ctl, ctl.position() + [0.02, 0.2]))
        assert st.status == "solved"
    ctl.mpc.solver.settings.max_iter = 1    # now every solve runs out of iterations
    mags = []
    for _ in range(40):
        st = ctl.step(_counts(ctl, ctl.position()))
        assert st.fallback and st.status == "fallback" and "max_iter" in st.detail
        u = np.array([st.inputs[a] for a in ctl.plane])
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1)
        mags.append(np.abs(u).max())
    assert mags[-1] == 0.0                  # braked to zero ...
    assert np.all(np.diff(mags[5:]) <= 1e-12)   # ... monotonically once the sequence ran out
    ctl.mpc.solver.settings.max_iter = 60
    assert ctl.step(_counts(ctl, ctl.position())).status == "solved"


def test_limit_solver_starves_then_restores_the_configured_budget(cfg, models):
    """The daemon's solver fault injection: a cap of one iteration, then the configured."""
    ctl = _controller(cfg, models)
    ctl.reset(_counts(ctl, [0.0, -50.0]))
    ctl.set_route([[0.0, -50.0], [5.0, -40.0]])
    assert ctl.step(_counts(ctl, ctl.position())).status == "solved"
    configured = ctl.mpc.solver.settings.max_iter
    ctl.limit_solver(1)
    assert ctl.mpc.solver.settings.max_iter == 1
    assert ctl.step(_counts(ctl, ctl.position())).fallback
    ctl.limit_solver(None)
    assert ctl.mpc.solver.settings.max_iter == configured == ctl.mpc.settings.max_iter
    assert ctl.step(_counts(ctl, ctl.position())).status == "solved"


def test_options_validated(cfg, models):
    with pytest.raises(InvalidConfig, match="control_horizon"):
        _controller(cfg, models, horizon=3, control_horizon=4)
    with pytest.raises(InvalidConfig, match="weights"):
        _controller(cfg, models, horizon=4, weights=[1, 2, 3])
    with pytest.raises(InvalidConfig, match="cost"):
        _controller(cfg, models, cost="l3")
    with pytest.raises(InvalidConfig, match="reference"):
        _controller(cfg, models, reference=4)


# -- the two forms of the QP (dense condensed, sparse multistage) -----------------------
def _two_forms(cfg, models, **kw):
    from shovel.planning.coarse.field import parse_field
    fld = parse_field({"bounds": [-10, 150, 10, 250],
                       "obstacles": [{"min": [-2, 190], "max": [2, 210]},
                                     {"min": [3, 170], "max": [5, 185]}]})
    route = np.array([[-6.0, 200.0], [-2, 190], [2, 190], [6.0, 200.0]])
    ctls = {f: _controller(cfg, models, form=f, **kw) for f in ("dense", "sparse")}
    init = {"shoulder": cfg.axes["shoulder"].to_counts(route[0, 0]),
            "z": cfg.axes["z"].to_counts(route[0, 1]), "elbow": 0.0}
    plant = LoopbackPlant(models, 0.001, init)
    for c in ctls.values():
        c.reset(plant.counts())
        c.set_route(route, fld)
    return ctls, plant


@pytest.mark.parametrize("cost, horizon, control, reduction", [
    ("l2", 5, 5, 2), ("l2", 20, 8, 2), ("l2", 12, 12, "none"), ("l1", 5, 5, 2),
    ("l1", 20, 20, 2)])
def test_sparse_and_dense_forms_agree(cfg, models, cost, horizon, control, reduction):
    """Same plant, same readings: the multistage QP's optimum is the condensed one's
    (the dense objective at the sparse solution within PIQP's tolerance, feasible), so
    the applied inputs agree (l2: strictly convex; l1: up to the LP's ties)."""
    ctls, plant = _two_forms(cfg, models, cost=cost, horizon=horizon,
                             control_horizon=control, reduction=reduction)
    dense, sparse = ctls["dense"].mpc, ctls["sparse"].mpc
    assert (dense.form, sparse.form) == ("dense", "sparse")
    worst_du = worst_gap = 0.0
    for _ in range(120):
        cnt = plant.counts()
        st = {f: c.step(cnt) for f, c in ctls.items()}
        assert st["dense"].status == st["sparse"].status == "solved"
        plant.step(st["dense"].inputs, ctls["dense"].dt)
        ctls["sparse"].u_prev = dict(ctls["dense"].u_prev)
        q = dense.qp_data()
        xd = np.asarray(dense.solver.result.x)
        xs = sparse.dense_point(np.asarray(sparse.solver.result.x))

        def f(x, q=q):
            return 0.5 * x @ q["P"] @ x + q["c"] @ x

        scale = max(1.0, abs(f(xd)), float(np.abs(q["c"]).max()))
        worst_gap = max(worst_gap, abs(f(xs) - f(xd)) / scale)
        if cost == "l1":   # the same LP: the sparse cost at its point is the dense cost at
            # the point mapped (|du| = du+ + du-), to rounding
            xr, cs = np.asarray(sparse.solver.result.x), sparse.qp_data()["c"]
            assert cs @ xr == pytest.approx(q["c"] @ xs, rel=1e-12, abs=1e-9)
        assert np.all(q["G"] @ xs <= q["h_u"] + 1e-5) and np.all(xs >= q["x_l"] - 1e-6)
        assert np.all(q["G"] @ xs >= q["h_l"] - 1e-5) and np.all(xs <= q["x_u"] + 1e-6)
        worst_du = max(worst_du, max(abs(st["dense"].inputs[a] - st["sparse"].inputs[a])
                                     for a in ctls["dense"].plane))
        # predictions apart by a fraction of a step's travel (a flat optimum's spread)
        spread = np.abs(st["sparse"].predicted - st["dense"].predicted) \
            / ctls["dense"].step_distance
        assert spread.max() < 0.5
    assert worst_gap < 1e-5
    assert worst_du < 0.1


@pytest.mark.parametrize("order, horizon, control", [(2, 12, 12), (4, 12, 5), (3, 3, 2)])
def test_output_recursion_is_the_prediction_in_banded_rows(order, horizon, control):
    """The multistage rows ``E Y - (E Gamma) U = E F z`` hold for the model's own
    prediction from any state and inputs, ``E Gamma`` keeps ``order`` inputs a row, and
    ``E`` is unit lower triangular (so the rows say exactly ``Y = F z + Gamma U``)."""
    from shovel.planning.control.mpc import output_recursion, prediction_matrices

    rng = np.random.default_rng(order)
    poles = np.r_[1.0, rng.uniform(0.2, 0.95, order - 1)]          # an integrator + lags
    T = rng.normal(size=(order, order))
    A = T @ np.diag(poles) @ np.linalg.inv(T)
    B, C = rng.normal(size=(order, 1)), rng.normal(size=(1, order))
    F, Gam = prediction_matrices(A, B, C, horizon, control)
    E, EG = output_recursion(A, Gam)
    assert np.allclose(np.diag(E), 1.0) and np.allclose(np.triu(E, 1), 0.0)
    assert np.all(np.count_nonzero(EG, axis=1) <= order)
    for _ in range(5):
        z, U = rng.normal(size=order), rng.normal(size=control)
        Y = F @ z + Gam @ U
        assert np.allclose(E @ Y - EG @ U, E @ F @ z, atol=1e-9 * max(1.0, np.abs(Y).max()))
    assert np.abs(E @ Gam - EG).max() < 1e-9 * np.abs(E @ Gam).max()


def test_sparse_form_has_one_variable_and_row_per_axis_and_step(cfg, models):
    """The outputs, not the states, are the multistage form's variables: its size does
    not grow with the model order."""
    for reduction in (2, "none"):
        dense = _controller(cfg, models, horizon=20, form="dense", reduction=reduction).mpc
        sparse = _controller(cfg, models, horizon=20, form="sparse",
                             reduction=reduction).mpc
        assert sparse.n == dense.n + dense.d * 20 and sparse.p == dense.d * 20
        assert sparse.A.shape == (dense.d * 20, sparse.n)


# -- the walls: hard, widened only where the quickest stop leaves them ---------------------
@pytest.mark.parametrize("form", ["dense", "sparse"])
def test_quickest_stop_keeps_the_hard_constraints_and_ends_holding(cfg, models, form):
    """The stop that makes the widened walls feasible: each input ramps at its rate limit
    from the last input to the one that holds the model still (-d), inside the input
    bounds, so it is a feasible point of every hard constraint."""
    m = _controller(cfg, models, horizon=12, control_horizon=12, form=form).mpc
    rng = np.random.default_rng(7)
    for _ in range(200):
        z = rng.normal(size=m.nz_plane)
        z[m._dist_at] = rng.uniform(-1.5, 1.5, m.d)     # beyond the bounds too
        u_prev = rng.uniform(m.u_min, m.u_max)
        U = m._stop_inputs(z, u_prev).reshape(m.d, m.Nc)
        du = np.diff(np.hstack([u_prev[:, None], U]), axis=1)
        assert np.all(np.abs(du) <= m.rate_max[:, None] + 1e-12)
        assert np.all(U >= m.u_min[:, None] - 1e-12) and np.all(U <= m.u_max[:, None] + 1e-12)
        hold = np.clip(-z[m._dist_at], m.u_min, m.u_max)
        steps = np.ceil(np.abs(u_prev - hold) / m.rate_max)
        done = steps <= m.Nc
        np.testing.assert_allclose(U[done, -1], hold[done], atol=1e-12)
        # monotone: never past the holding input, never back
        assert np.all(np.diff(np.hstack([u_prev[:, None], U]), axis=1)
                      * np.sign(hold - u_prev)[:, None] >= -1e-12)


@pytest.mark.parametrize("form", ["dense", "sparse"])
def test_walls_widen_only_where_the_stop_leaves_them(cfg, models, form):
    """Each wall moves out to the quickest stop's prediction where that leaves it, and
    nowhere else; the widening is the step's reported slack."""
    m = _controller(cfg, models, horizon=12, control_horizon=12, form=form).mpc
    rng = np.random.default_rng(3)
    nW = m.d * m.Np
    widened_some = 0
    for _ in range(200):
        z = rng.normal(size=m.nz_plane)
        u_prev = rng.uniform(m.u_min, m.u_max)
        stop = m._Gblk @ m._stop_inputs(z, u_prev)
        # walls around the stop: some crossed by it, some not
        hi = stop + rng.uniform(-2.0, 2.0, nW)
        lo = np.minimum(stop - rng.uniform(-2.0, 2.0, nW), hi - 0.1)
        hl, hu = lo.copy(), hi.copy()                   # widened in place
        room = np.concatenate([hi, -lo]) - np.tile(m._any_reach, 2)
        m._wall_bounds(hl, hu, room, z, u_prev)
        assert np.all(hl <= stop + 1e-12) and np.all(stop <= hu + 1e-12)     # feasible
        inside_hi, inside_lo = stop <= hi, stop >= lo
        np.testing.assert_allclose(hu[inside_hi], hi[inside_hi], rtol=0, atol=1e-12)
        np.testing.assert_allclose(hl[inside_lo], lo[inside_lo], rtol=0, atol=1e-12)
        np.testing.assert_allclose(hu[~inside_hi], stop[~inside_hi])         # just enough
        np.testing.assert_allclose(hl[~inside_lo], stop[~inside_lo])
        assert m._widened == pytest.approx(max(0.0, (stop - hi).max(), (lo - stop).max()))
        widened_some += m._widened > 0
    assert widened_some > 50
    # walls no input can reach: returned as they are, nothing widened
    far = m._any_reach + 1.0
    hl, hu = -far, far.copy()
    m._wall_bounds(hl, hu, np.ones(2 * nW), np.zeros(m.nz_plane), m.u_max.copy())
    np.testing.assert_allclose(hu, far)
    np.testing.assert_allclose(hl, -far)
    assert m._widened == 0.0


@pytest.mark.parametrize("form", ["dense", "sparse"])
def test_start_outside_the_walls_goes_back_never_further_out(cfg, models, form):
    """Parked 2 units beyond the field's bound (a wall), at rest: the hard walls are
    widened to where a stop leaves the plane, so every QP is solved (no fallback), the
    step reports the widening as its slack, the first input heads back, the plane never
    goes further out and ends inside."""
    fld = parse_field({"bounds": [-10, 30, 10, 130],
                       "obstacles": [{"min": [5, 90], "max": [7, 100]}]})
    route = np.array([[-8.0, 92.0], [-8.0, 110.0]])
    ctl = _controller(cfg, models, form=form, horizon=12, control_horizon=12)
    x0 = -12.0
    init = {"shoulder": cfg.axes["shoulder"].to_counts(x0),
            "z": cfg.axes["z"].to_counts(92.0), "elbow": 0.0}
    plant = LoopbackPlant(models, 0.001, init)
    ctl.reset(plant.counts())
    ctl.set_route(route, fld)
    wall = -10.0 + ctl.backoff[0]
    xs, first = [], None
    for _ in range(150):
        st = ctl.step(plant.counts())
        first = first or st
        assert st.status == "solved" and not st.fallback
        assert st.predicted[:, 0].min() >= min(x0, st.plane[0]) - 1e-6
        plant.step(st.inputs, ctl.dt)
        xs.append(cfg.axes["shoulder"].to_units(plant.output()["shoulder"]))
    assert first.slack_active and first.slack == pytest.approx(wall - x0, abs=0.05)
    assert first.inputs["shoulder"] > 0
    assert min(xs) >= x0 - 2 * ctl.upc["shoulder"]
    assert st.plane[0] >= wall - ctl.tolerance[0] and not st.slack_active


def test_corridor_padding_rows_are_inert(cfg, models):
    """Fewer obstacles near a leg than rows: the padding rows lie a travel's width past
    the first wall, so no point inside the walls comes near them (a copy of the wall
    would spend the obstacles' shared slack whenever the MPC widens that wall)."""
    mins, maxs = np.array([[1.0, 1.0]]), np.array([[2.0, 2.0]])
    walls = np.array([[-5.0, -4.0], [5.0, 6.0]])
    wp = np.array([[0.0, 0.0], [3.0, 0.0]])
    corr = route_corridors(wp, mins, maxs, walls, rows=3, backoff=0.1)
    pad = corr.obstacle[0] == -1
    assert pad[:3].tolist() == [False, True, True]
    np.testing.assert_array_equal(corr.normals[0, :3][pad[:3]], [[1.0, 0.0]] * 2)
    np.testing.assert_allclose(corr.offsets[0, :3][pad[:3]], 5.0 - 0.1 + 10.0)


def test_form_auto_by_horizon(cfg, models):
    from shovel.planning.control.mpc import SPARSE_FROM_HORIZON

    for cost, n in SPARSE_FROM_HORIZON.items():
        assert _controller(cfg, models, cost=cost, horizon=n).mpc.form == "sparse"
        if n > 1:
            assert _controller(cfg, models, cost=cost, horizon=n - 1).mpc.form == "dense"
    assert _controller(cfg, models, horizon=30, form="dense").mpc.form == "dense"
    with pytest.raises(InvalidConfig, match="form"):
        _controller(cfg, models, form="banded")
