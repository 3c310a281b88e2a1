"""Per-step time of the MPC: PIQP dense (condensed) vs sparse (multistage) vs OSQP vs HiGHS.

For each cost and Np = Nc (default 5 and 50) and each form of the QP (``[mpc] form``:
dense, sparse; ``auto`` is the one the controller picks) the closed loop runs on the
loopback plant (full App. D models, whole-count encoders) around a two-box field inside
the axes' travel with the corridor constraints active. Every step's QP, in the row's form,
is also handed to OSQP (sparse matrices, set up once, warm-started, updated with the same
vectors) and, for the l1 cost, the LP to HiGHS through scipy.optimize.linprog — the
stand-in for the report's lpsolve, which took 1–10 s per step (figs. 7.2–7.5). Accuracy:
the relative objective gap to PIQP's optimum, the largest difference of the applied input.
PIQP and the controller step are timed on a closed loop of their own; the peers get the
same QPs from a second, identical run (deterministic), so their work does not sit in the
caches the next timed step uses (they ran between the timed steps before: measured side
by side, l2 Np = 5, that made the controller step 1.7x and PIQP's solve 1.3x slower,
0.28 vs 0.16 ms and 0.11 vs 0.085 ms). After the table, the ratios issue 18 names (one
run: this machine's speed varies), and beside the Np = 50 ones the floor under them: PIQP's
own ``update()`` + ``solve()`` time (its ``compute_timings``, a third run of the same QPs)
against the same Np = 5 step, and that third run's whole step beside it (the machine's
speed can change between the runs).

    .venv/bin/python bench/mpc.py [--steps 300] [--horizons 5,50] [--forms dense,sparse]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import _machine  # bench/_machine.py, beside this file: before numpy (one BLAS thread)
import numpy as np


def objective(q: dict, x: np.ndarray) -> float:
    return float(0.5 * x @ q["P"] @ x + q["c"] @ x)


def closed_loop(horizon: int, cost: str, steps: int, form: str,
                each: Callable[[Any, Any], None] | None = None, own_timings: bool = False
                ) -> tuple[Any, list[float], list[float]]:
    """The closed loop on the loopback plant for ``steps`` steps; ``each(ctl, st)`` after
    every step. Deterministic: a second run sees the same QPs. ``own_timings``: PIQP
    records its own ``update()`` and ``solve()`` times (``compute_timings``)."""
    from shovel.config.rig import load_config
    from shovel.planning.coarse.field import parse_field
    from shovel.planning.control.controller import PlaneController
    from shovel.planning.control.models import load_models
    from shovel.planning.control.plant import LoopbackPlant

    cfg = load_config()
    models = load_models(cfg.models_path, axes=list(cfg.axes))
    fld = parse_field({"bounds": [-10, 150, 10, 250],
                       "obstacles": [{"min": [-2, 190], "max": [2, 210]},
                                     {"min": [3, 170], "max": [5, 185]}]})
    route = np.array([[-6.0, 200.0], [-2, 190], [2, 190], [6.0, 200.0]])
    ctl = PlaneController(cfg, models, horizon=horizon, control_horizon=horizon, cost=cost,
                          form=form)
    init = {"shoulder": cfg.axes["shoulder"].to_counts(route[0, 0]),
            "z": cfg.axes["z"].to_counts(route[0, 1]), "elbow": 0.0}
    plant = LoopbackPlant(models, 0.001, init)
    ctl.reset(plant.counts())
    ctl.set_route(route, fld)
    ctl.mpc.solver.settings.compute_timings = own_timings    # the route's solver
    piqp_ms, step_ms = [], []
    for _ in range(steps):
        st = ctl.step(plant.counts(), ctl.dt)
        plant.step(st.inputs, ctl.dt)
        piqp_ms.append(st.solve_ms)
        step_ms.append(st.step_ms)
        if each is not None:
            each(ctl, st)
    return ctl, piqp_ms, step_ms


def run(horizon: int, cost: str, steps: int, with_peers: bool, form: str = "auto",
        floor: bool = False) -> dict:
    """One row: PIQP and the controller step timed on a run of their own (nothing else
    between the steps but the plant), then the same run again with the peers handed
    every step's QP (their work would otherwise sit in the caches the next step uses);
    ``floor``: a third run with PIQP's own timings (the rows the ratios compare)."""
    import osqp
    import scipy.sparse as sp
    from scipy.optimize import linprog

    closed_loop(horizon, cost, 30, form)         # warm-up (imports, first set-ups, caches)
    iterations: list[int] = []

    def count(ctl, st):      # after the timed step: PIQP's own count, in the step's result
        if not st.fallback:
            iterations.append(st.iterations)

    ctl, piqp_ms, step_ms = closed_loop(horizon, cost, steps, form, count)
    osqp_ms, highs_ms = [], []
    gap_osqp, gap_highs, du_osqp, du_highs = [], [], [], []
    peer = {"solver": None, "pattern": None}
    nU = ctl.mpc.d * ctl.mpc.Nc

    def peers(ctl, st):
        if st.fallback:
            return
        q = ctl.mpc.qp_data()
        x_piqp = np.asarray(ctl.mpc.solver.result.x).copy()
        u_piqp = ctl.mpc.dense_point(x_piqp)[:nU]     # the inputs, as in the dense form's
        # variables (the l1 multistage LP also holds du+, du-)
        f_piqp = objective(q, x_piqp)
        n = q["c"].size
        Aeq, beq = q.get("A", np.zeros((0, n))), q.get("b", np.zeros(0))
        A = sp.csc_matrix(np.vstack([q["G"], Aeq, np.eye(n)]))
        lo = np.r_[q["h_l"], beq, q["x_l"]]
        hi = np.r_[q["h_u"], beq, q["x_u"]]
        lo, hi = np.maximum(lo, -1e30), np.minimum(hi, 1e30)
        solver, pattern = peer["solver"], peer["pattern"]
        same = solver is not None and A.nnz == pattern[0].size and \
            np.array_equal(A.indices, pattern[0]) and np.array_equal(A.indptr, pattern[1])
        if not same:   # a new sparsity pattern (a leg change): set up again, cold
            solver = osqp.OSQP()
            solver.setup(sp.csc_matrix(np.triu(q["P"])), q["c"], A, lo, hi, verbose=False,
                         eps_abs=1e-6, eps_rel=1e-6, polish=True, warm_start=True,
                         max_iter=20000)
            peer["solver"], peer["pattern"] = solver, (A.indices.copy(), A.indptr.copy())
        else:
            solver.update(q=q["c"], l=lo, u=hi, Ax=A.data)
        t0 = time.perf_counter()
        r = solver.solve()
        osqp_ms.append(1e3 * (time.perf_counter() - t0))
        if r.x is not None and np.all(np.isfinite(r.x)):
            gap_osqp.append(abs(objective(q, r.x) - f_piqp) / max(1.0, abs(f_piqp)))
            du_osqp.append(float(np.max(np.abs(ctl.mpc.dense_point(r.x)[:nU] - u_piqp))))
        if cost == "l1":
            one_sided = np.isneginf(q["h_l"])
            A_ub = np.vstack([q["G"][one_sided], q["G"][~one_sided], -q["G"][~one_sided]])
            b_ub = np.r_[q["h_u"][one_sided], q["h_u"][~one_sided], -q["h_l"][~one_sided]]
            bounds = list(zip(q["x_l"], [None if np.isinf(v) else v for v in q["x_u"]],
                              strict=True))
            t0 = time.perf_counter()
            eq = {"A_eq": sp.csc_matrix(Aeq), "b_eq": beq} if beq.size else {}
            lp = linprog(q["c"], A_ub=sp.csc_matrix(A_ub), b_ub=b_ub, bounds=bounds,
                         method="highs", **eq)
            highs_ms.append(1e3 * (time.perf_counter() - t0))
            if lp.status == 0:
                gap_highs.append(abs(lp.fun - f_piqp) / max(1.0, abs(f_piqp)))
                du_highs.append(float(np.max(np.abs(ctl.mpc.dense_point(lp.x)[:nU]
                                                    - u_piqp))))

    if with_peers:
        closed_loop(horizon, cost, steps, form, peers)
    piqp_own: list[float] = []      # PIQP's own update + solve, a run of their own
    own_step_ms: list[float] = []

    def own(ctl, st):
        if not st.fallback:
            info = ctl.mpc.solver.result.info
            piqp_own.append(1e3 * (info.update_time + info.solve_time))

    if floor:
        _, _, own_step_ms = closed_loop(horizon, cost, steps, form, own, own_timings=True)

    def stats(a):
        a = np.asarray(a)
        return (float(np.median(a)), float(np.percentile(a, 99))) if a.size else (np.nan,
                                                                                  np.nan)

    return {"Np": horizon, "cost": cost, "form": ctl.mpc.form, "vars": ctl.mpc.n,
            "rows": ctl.mpc.m + getattr(ctl.mpc, "p", 0),
            "piqp": stats(piqp_ms), "step": stats(step_ms), "piqp_own": stats(piqp_own),
            "own_step": stats(own_step_ms),
            "iterations": float(np.median(iterations)) if iterations else np.nan,
            "osqp": stats(osqp_ms),
            "highs": stats(highs_ms),
            "gap_osqp": max(gap_osqp, default=np.nan), "gap_highs": max(gap_highs,
                                                                        default=np.nan),
            "du_osqp": max(du_osqp, default=np.nan), "du_highs": max(du_highs,
                                                                     default=np.nan)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--horizons", default="5,50")
    ap.add_argument("--costs", default="l2,l1")
    ap.add_argument("--forms", default="dense,sparse")
    ap.add_argument("--no-peers", action="store_true", help="PIQP only")
    args = ap.parse_args()
    print(f"# machine: {_machine.cpu_model()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; {args.steps} closed-loop steps per row; load "
          f"average {os.getloadavg()[0]:.1f}")
    print("| cost | Np=Nc | form | vars x rows | PIQP solve median / p99 (ms) | PIQP "
          "iterations (median), ms each | controller "
          "step median / p99 (ms) | step / solve (median) | OSQP median / p99 (ms) | "
          "HiGHS median / p99 (ms) | max rel. objective gap OSQP / HiGHS | "
          "max input diff OSQP / HiGHS |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = {}
    from shovel.planning.control.mpc import SPARSE_FROM_HORIZON

    for cost in args.costs.split(","):
        for h in (int(v) for v in args.horizons.split(",")):
            for form in args.forms.split(","):
                auto = "sparse" if h >= SPARSE_FROM_HORIZON[cost] else "dense"
                r = run(h, cost, args.steps, not args.no_peers, form,
                        floor=form == auto and h == 50)
                rows[cost, h, form] = r
                hi = "–" if cost == "l2" else f"{r['highs'][0]:.3f} / {r['highs'][1]:.3f}"
                gh = "–" if cost == "l2" else f"{r['gap_highs']:.1e}"
                dh = "–" if cost == "l2" else f"{r['du_highs']:.1e}"
                mark = " (auto)" if form == auto else ""
                print(f"| {cost} | {h} | {form}{mark} | {r['vars']} x {r['rows']} | "
                      f"{r['piqp'][0]:.3f} / {r['piqp'][1]:.3f} | {r['iterations']:.0f}, "
                      f"{r['piqp'][0] / r['iterations']:.4f} | {r['step'][0]:.3f} / "
                      f"{r['step'][1]:.3f} | {r['step'][0] / r['piqp'][0]:.2f}x | "
                      f"{r['osqp'][0]:.3f} / {r['osqp'][1]:.3f} | {hi} | "
                      f"{r['gap_osqp']:.1e} / {gh} | {r['du_osqp']:.1e} / {dh} |", flush=True)
    ratios(rows, SPARSE_FROM_HORIZON)


def ratios(rows: dict, sparse_from: dict) -> None:
    """The targets of issue 18 as ratios of this run's rows (the form ``auto`` picks)."""
    def auto(cost, h):
        form = "sparse" if h >= sparse_from[cost] else "dense"
        return rows.get((cost, h, form))

    print()
    base = auto("l2", 5)
    if base is None:
        return
    lines = []
    for cost, target in (("l2", 4.0), ("l1", 8.0)):
        r = auto(cost, 50)
        if r is not None:
            lines.append(f"{cost} Np=50 step p99 / l2 Np=5 step p99: "
                         f"{r['step'][1] / base['step'][1]:.1f}x (target <= {target:g}x); "
                         f"PIQP alone (its own update + solve) at Np=50, p99 / l2 Np=5 "
                         f"step p99: {r['piqp_own'][1] / base['step'][1]:.1f}x (its "
                         f"run's whole step: {r['own_step'][1] / base['step'][1]:.1f}x)")
    r = auto("l1", 50)
    if r is not None and np.isfinite(r["highs"][1]):
        lines.append(f"l1 Np=50 step p99 / HiGHS p99 on the same LPs: "
                     f"{r['step'][1] / r['highs'][1]:.2f}x (target < 1)")
    for cost in ("l2", "l1"):
        a, d = auto(cost, 5), rows.get((cost, 5, "dense"))
        if a is not None and d is not None:
            lines.append(f"{cost} Np=5 auto ({a['form']}) / dense step median: "
                         f"{a['step'][0] / d['step'][0]:.2f}x (target <= 1)")
    lines.append(f"l2 Np=5 controller step / PIQP solve (median): "
                 f"{base['step'][0] / base['piqp'][0]:.2f}x (target <= 2)")
    for line in lines:
        print("- " + line)


if __name__ == "__main__":
    main()
