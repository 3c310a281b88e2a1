"""Per-step time of the MPC: PIQP (dense, updated in place) vs OSQP, and the l1 LP by HiGHS.

For Np = Nc in 1, 2, 5, 10, 20, 50 the closed loop runs on the loopback plant (full App. D
models, whole-count encoders) around a two-box field with the corridor constraints
active. Every step's QP is also handed to OSQP (set up once, warm-started, updated with
the same vectors) and, for the l1 cost, the LP to HiGHS through scipy.optimize.linprog —
the stand-in for the report's lpsolve, which took 1–10 s per step (figs. 7.2–7.5).
Accuracy: the relative objective gap to PIQP's optimum, the largest difference of the
applied input.

    .venv/bin/python bench/mpc.py [--steps 300] [--horizons 1,2,5,10,20,50]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from _machine import cpu_model  # bench/_machine.py, beside this file


def objective(q: dict, x: np.ndarray) -> float:
    return float(0.5 * x @ q["P"] @ x + q["c"] @ x)


def run(horizon: int, cost: str, steps: int, with_peers: bool) -> dict:
    import osqp
    import scipy.sparse as sp
    from scipy.optimize import linprog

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
    ctl = PlaneController(cfg, models, horizon=horizon, control_horizon=horizon, cost=cost)
    init = {"shoulder": cfg.axes["shoulder"].to_counts(route[0, 0]),
            "z": cfg.axes["z"].to_counts(route[0, 1]), "elbow": 0.0}
    plant = LoopbackPlant(models, 0.001, init)
    ctl.reset(plant.counts())
    ctl.set_route(route, fld)
    piqp_ms, step_ms, osqp_ms, highs_ms = [], [], [], []
    gap_osqp, gap_highs, du_osqp, du_highs = [], [], [], []
    solver, pattern = None, None
    nU = ctl.mpc.d * ctl.mpc.Nc
    for _ in range(steps):
        st = ctl.step(plant.counts(), ctl.dt)
        plant.step(st.inputs, ctl.dt)
        piqp_ms.append(st.solve_ms)
        step_ms.append(st.step_ms)
        if not with_peers or st.fallback:
            continue
        q = ctl.mpc.qp_data()
        x_piqp = np.asarray(ctl.mpc.solver.result.x).copy()
        f_piqp = objective(q, x_piqp)
        n = q["c"].size
        A = sp.csc_matrix(np.vstack([q["G"], np.eye(n)]))
        lo = np.r_[q["h_l"], q["x_l"]]
        hi = np.r_[q["h_u"], q["x_u"]]
        lo, hi = np.maximum(lo, -1e30), np.minimum(hi, 1e30)
        same = solver is not None and A.nnz == pattern[0].size and \
            np.array_equal(A.indices, pattern[0]) and np.array_equal(A.indptr, pattern[1])
        if not same:   # a new sparsity pattern (a leg change): set up again, cold
            solver = osqp.OSQP()
            solver.setup(sp.csc_matrix(np.triu(q["P"])), q["c"], A, lo, hi, verbose=False,
                         eps_abs=1e-6, eps_rel=1e-6, polish=True, warm_start=True,
                         max_iter=20000)
            pattern = (A.indices.copy(), A.indptr.copy())
        else:
            solver.update(q=q["c"], l=lo, u=hi, Ax=A.data)
        t0 = time.perf_counter()
        r = solver.solve()
        osqp_ms.append(1e3 * (time.perf_counter() - t0))
        if r.x is not None and np.all(np.isfinite(r.x)):
            gap_osqp.append(abs(objective(q, r.x) - f_piqp) / max(1.0, abs(f_piqp)))
            du_osqp.append(float(np.max(np.abs(r.x[:nU] - x_piqp[:nU]))))
        if cost == "l1":
            one_sided = np.isneginf(q["h_l"])
            A_ub = np.vstack([q["G"][one_sided], q["G"][~one_sided], -q["G"][~one_sided]])
            b_ub = np.r_[q["h_u"][one_sided], q["h_u"][~one_sided], -q["h_l"][~one_sided]]
            bounds = list(zip(q["x_l"], [None if np.isinf(v) else v for v in q["x_u"]],
                              strict=True))
            t0 = time.perf_counter()
            lp = linprog(q["c"], A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
            highs_ms.append(1e3 * (time.perf_counter() - t0))
            if lp.status == 0:
                gap_highs.append(abs(lp.fun - f_piqp) / max(1.0, abs(f_piqp)))
                du_highs.append(float(np.max(np.abs(lp.x[:nU] - x_piqp[:nU]))))

    def stats(a):
        a = np.asarray(a)
        return (float(np.median(a)), float(np.percentile(a, 99))) if a.size else (np.nan,
                                                                                  np.nan)

    return {"Np": horizon, "cost": cost, "vars": ctl.mpc.n, "rows": ctl.mpc.m,
            "piqp": stats(piqp_ms), "step": stats(step_ms), "osqp": stats(osqp_ms),
            "highs": stats(highs_ms),
            "gap_osqp": max(gap_osqp, default=np.nan), "gap_highs": max(gap_highs,
                                                                        default=np.nan),
            "du_osqp": max(du_osqp, default=np.nan), "du_highs": max(du_highs,
                                                                     default=np.nan)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--horizons", default="1,2,5,10,20,50")
    ap.add_argument("--costs", default="l2,l1")
    ap.add_argument("--no-peers", action="store_true", help="PIQP only")
    args = ap.parse_args()
    print(f"# machine: {cpu_model()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}; {args.steps} closed-loop steps per row")
    print("| cost | Np=Nc | vars x rows | PIQP solve median / p99 (ms) | controller step "
          "median / p99 (ms) | OSQP median / p99 (ms) | PIQP speed-up (median) | "
          "HiGHS median / p99 (ms) | max rel. objective gap OSQP / HiGHS | "
          "max input diff OSQP / HiGHS |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for cost in args.costs.split(","):
        for h in (int(v) for v in args.horizons.split(",")):
            r = run(h, cost, args.steps, not args.no_peers)
            sp = r["osqp"][0] / r["piqp"][0] if r["piqp"][0] > 0 else np.nan
            hi = "–" if cost == "l2" else f"{r['highs'][0]:.3f} / {r['highs'][1]:.3f}"
            gh = "–" if cost == "l2" else f"{r['gap_highs']:.1e}"
            dh = "–" if cost == "l2" else f"{r['du_highs']:.1e}"
            print(f"| {cost} | {h} | {r['vars']} x {r['rows']} | {r['piqp'][0]:.3f} / "
                  f"{r['piqp'][1]:.3f} | {r['step'][0]:.3f} / {r['step'][1]:.3f} | "
                  f"{r['osqp'][0]:.3f} / {r['osqp'][1]:.3f} | {sp:.1f}x | {hi} | "
                  f"{r['gap_osqp']:.1e} / {gh} | {r['du_osqp']:.1e} / {dh} |", flush=True)


if __name__ == "__main__":
    main()
