"""The report's simulation study (ch. 7): grids of closed-loop runs, their tables.

Each study of ch. 7 is a grid of closed-loop simulations (``shovel sim``'s machinery,
:func:`shovel.planning.study.sim.simulate`), every grid point run in the constrained and the
unconstrained environment (figs. 6.2/6.3, ``config/fields/``) and with two plants (§6):
``model`` ("model only": the plant is the controller's own model) and ``real``
("model/real": the plant is the full identified model of App. D, quantized to counts).
Each run records the steps to complete the trajectory, the total time, collisions and the
solve time per step (max and p99).

========================  ==========  ===================================================
study                     report      grid (App. C defaults elsewhere: 0.03 s, Np=Nc=5,
                                      W1, reference method 2)
========================  ==========  ===================================================
``reference``             §7.1, 7.1-2 reference methods 1, 2, 3 × Np = Nc = 1..8 × {W1, W3}
``step-size``             §7.2, 7.3   step 0.01..0.05 s (every 0.005 s)
``constant-horizon``      §7.3, 7.4   (step, Np = Nc): (0.02, 8), (0.03, 5), (0.04, 4),
                                      (0.05, 3)
``weights``               §7.4, 7.5   W1..W8, Np = Nc = 5
``horizons``              §7.5, 7.6-9 Np = 1..8 × Nc = 1..Np
========================  ==========  ===================================================

Runs are independent and deterministic (the simulated plant has no noise unless the rig
config asks for it, and then a fixed seed), so a study gives the same steps every time;
solve times are measured on the machine that runs it.
Like the report ("Simulations that took a very long time are cut off at a certain time
step", §7.5) a run is cut off after a bounded simulated time, :data:`CUTOFF` times the time
the route takes at the axes' maximum velocities plus a second, and a run the controller
cannot finish is recorded as not reached ("cut off"), never dropped.

The core here is pure apart from running simulations: :func:`run_cases` spreads the runs
over worker processes and reports each finished run to a callback; drawing the figures is
in :mod:`shovel.planning.study.figures`; the command line shell is
:mod:`shovel.daemon.cli.study`.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from shovel.config.errors import MissingResults, ShovelError, UnknownStudy

ENVIRONMENTS: tuple[str, ...] = ("constrained", "unconstrained")
PLANTS: tuple[str, ...] = ("model", "real")
WEIGHTS: tuple[str, ...] = tuple(f"W{i}" for i in range(1, 9))
#: App. C's simulation parameters, the defaults of every study
DEFAULTS: dict[str, Any] = {"dt": 0.03, "horizon": 5, "control_horizon": 5,
                            "weights": "W1", "reference": 2, "cost": "l2"}
#: a run is cut off after CUTOFF × (the route's time at maximum velocity) + 1 s simulated
#: (§7.5: "Simulations that took a very long time are cut off at a certain time step")
CUTOFF = 4.0

#: short labels as the report's legends write them
ENV_LABEL = {"constrained": "con.", "unconstrained": "unc."}
PLANT_LABEL = {"model": "model only", "real": "model/real"}


@dataclass(frozen=True, order=True)
class Case:
    """One closed-loop run: an environment, a plant and the controller's settings."""

    env: str
    plant: str
    dt: float = DEFAULTS["dt"]
    horizon: int = DEFAULTS["horizon"]
    control_horizon: int = DEFAULTS["control_horizon"]
    weights: str = DEFAULTS["weights"]
    reference: int = DEFAULTS["reference"]
    cost: str = DEFAULTS["cost"]
    margin: float = 0.0
    cutoff: float = CUTOFF

    def steps_limit(self, route_time_s: float) -> int:
        """The run's step budget for a route that takes ``route_time_s`` at full speed."""
        return int(math.ceil((self.cutoff * route_time_s + 1.0) / self.dt - 1e-9))

    @property
    def work_estimate(self) -> float:
        """Relative work of the run (steps × QP size), to start the longest runs first."""
        route = 2.0 if self.env == "unconstrained" else 1.0
        return route / self.dt * (self.horizon + self.control_horizon) ** 1.5


#: the columns of a result row, in CSV order
RESULT_COLUMNS: tuple[str, ...] = (
    "reached", "steps", "sim_time_s", "collided", "min_clearance", "p50_solve_ms",
    "p99_solve_ms", "max_solve_ms", "fallbacks", "cut_off", "error", "repeat", "wall_s")
CASE_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(Case)) + ("max_steps",)


def _grid(points: Iterable[dict[str, Any]]) -> list[Case]:
    """Every grid point in both environments with both plants (§6)."""
    return [Case(env=env, plant=plant, **p)
            for p in points for env in ENVIRONMENTS for plant in PLANTS]


def reference_cases(quick: bool = False) -> list[Case]:
    """§7.1, figs. 7.1-7.2: reference methods 1-3 over Np = 1..8 (Nc = Np), W1 and W3."""
    horizons = (2, 5) if quick else range(1, 9)
    weights = ("W1",) if quick else ("W1", "W3")
    return _grid({"reference": m, "horizon": n, "control_horizon": n, "weights": w}
                 for w in weights for m in (1, 2, 3) for n in horizons)


def step_size_cases(quick: bool = False) -> list[Case]:
    """§7.2, fig. 7.3: the step from 0.01 to 0.05 s (every 0.005 s), Np = Nc = 5."""
    steps = (0.02, 0.05) if quick else tuple(round(0.01 + 0.005 * i, 3) for i in range(9))
    return _grid({"dt": dt} for dt in steps)


#: §7.3: horizons held at about 0.15 s: (step, Np = Nc)
CONSTANT_HORIZON: tuple[tuple[float, int], ...] = ((0.02, 8), (0.03, 5), (0.04, 4), (0.05, 3))


def constant_horizon_cases(quick: bool = False) -> list[Case]:
    """§7.3, fig. 7.4: step and horizon together, (0.02 s, 8) ... (0.05 s, 3)."""
    pairs = CONSTANT_HORIZON[::3] if quick else CONSTANT_HORIZON
    return _grid({"dt": dt, "horizon": n, "control_horizon": n} for dt, n in pairs)


def weights_cases(quick: bool = False) -> list[Case]:
    """§7.4, fig. 7.5: the weight functions W1-W8 with Np = Nc = 5."""
    return _grid({"weights": w} for w in (("W1", "W6") if quick else WEIGHTS))


def horizons_cases(quick: bool = False) -> list[Case]:
    """§7.5, figs. 7.6-7.9: prediction × control horizon, 1..8 with Nc <= Np."""
    horizons = (1, 4) if quick else range(1, 9)
    return _grid({"horizon": n, "control_horizon": c}
                 for n in horizons for c in range(1, n + 1) if c in horizons or c == n)


@dataclass(frozen=True)
class Study:
    name: str
    section: str
    title: str
    cases: Callable[[bool], list[Case]]


STUDIES: dict[str, Study] = {s.name: s for s in (
    Study("reference", "7.1", "Reference generation", reference_cases),
    Study("step-size", "7.2", "Step size", step_size_cases),
    Study("constant-horizon", "7.3", "Constant horizon (seconds)", constant_horizon_cases),
    Study("weights", "7.4", "Weight function", weights_cases),
    Study("horizons", "7.5", "Horizon length", horizons_cases),
)}


def study_names(name: str) -> list[str]:
    """The studies ``name`` stands for (``all``: every one, in the report's order)."""
    if name == "all":
        return list(STUDIES)
    if name not in STUDIES:
        raise UnknownStudy(f"no study {name!r}; choose one of: {', '.join(STUDIES)}, all")
    return [name]


# --- running ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Environment:
    """Where the runs happen: the field file of each environment, the rig config, and how
    often each run is repeated to time its solves (see :func:`run_case`)."""

    fields: dict[str, str]
    config: str | None = None
    repeat: int = 1


def default_environment(config: str | None = None) -> Environment:
    return Environment(fields={e: e for e in ENVIRONMENTS}, config=config)


_WORKER_ENV: Environment | None = None
_LOADED: dict[tuple[str, str | None, float], Any] = {}


def fit_to_travel(field: Any, cfg: Any) -> tuple[Any, list[float]]:
    """The field moved, axis by axis, into the rig's travel where it lies outside it.

    A field and a rig may disagree on where the course lies (a rig whose z encoder zero
    makes the travel z <= 0 mm against fields at z = 0..80 mm, say). The axis models are
    linear, so where the obstacle course sits in the travel changes no result; a field
    that does not fit in the travel (end-stops with 5 % to spare) is centred in it.
    Returns the field and the offset added per plane axis (zeros when it already fits,
    as the shipped fields do on the shipped rig).
    """
    from dataclasses import replace as _replace

    import numpy as np

    ends = np.array([[cfg.axes[a].to_units(cfg.axes[a].counts_min),
                      cfg.axes[a].to_units(cfg.axes[a].counts_max)] for a in cfg.plane])
    lo_t, hi_t = ends.min(axis=1), ends.max(axis=1)
    spare = 0.05 * (hi_t - lo_t)
    if field.bounds is not None:
        lo, hi = field.bounds
    else:
        pts = np.vstack([p for p in (field.start, field.goal) if p is not None] or
                        [field.mins, field.maxs])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
    outside = (lo < lo_t + spare) | (hi > hi_t - spare)
    fits = hi - lo <= (hi_t - lo_t) - 2 * spare
    offset = np.where(outside & fits, (lo_t + hi_t) / 2 - (lo + hi) / 2, 0.0)
    if not offset.any():
        return field, [0.0] * field.dim

    def moved(v: Any) -> Any:
        return None if v is None else v + offset

    return _replace(field, mins=field.mins + offset, maxs=field.maxs + offset,
                    bounds=moved(field.bounds), start=moved(field.start),
                    goal=moved(field.goal)), [float(v) for v in offset]


def travel_offset(env: Environment, name: str) -> list[float]:
    """The offset :func:`load_environment` adds to environment ``name``'s field."""
    from shovel.config.rig import load_config
    from shovel.planning.coarse.field import load_field

    return fit_to_travel(load_field(env.fields[name]), load_config(env.config))[1]


def load_environment(env: Environment, name: str, margin: float = 0.0
                     ) -> tuple[Any, Any, Any]:
    """The field of environment ``name`` (moved into the rig's travel,
    :func:`fit_to_travel`), the rig config and the coarse plan through the field with its
    obstacles grown by ``margin`` (§4, §6; the same for every run of the environment),
    made once per process."""
    from shovel.config.rig import load_config
    from shovel.planning.coarse.field import load_field
    from shovel.planning.coarse.planner import plan

    key = (env.fields[name], env.config, margin)
    if key not in _LOADED:
        cfg = load_config(env.config)
        field, _ = fit_to_travel(load_field(env.fields[name]), cfg)
        _LOADED[key] = (field, cfg, plan(field, margin=margin))
    return _LOADED[key]


def route_time(waypoints: Any, cfg: Any) -> float:
    """Time to travel the coarse route at the plane axes' maximum velocities, each leg
    taking as long as its slowest axis needs (the measure of §7.1)."""
    import numpy as np

    vmax = np.array([cfg.axes[a].max_velocity for a in cfg.plane])
    legs = np.abs(np.diff(np.asarray(waypoints, dtype=float), axis=0))
    return float(np.sum(np.max(legs / vmax, axis=1))) if len(legs) else 0.0


def run_case(case: Case, env: Environment) -> dict[str, Any]:
    """Run one closed loop and return its result row (case columns + results).

    The run is deterministic, so with ``env.repeat`` > 1 it is run that many times and
    each step's solve time is the least of its repetitions: the same QP solved again,
    with the time the machine spent elsewhere (preemption on a shared computer) left out.
    The solve-time figures (p50, p99, max over the steps) are of those per-step times.
    A typed failure of the run (a bad setting) is recorded in ``error`` with the run
    counted as not reached, so one bad grid point never loses a whole study.
    """
    import numpy as np

    from shovel.planning.study.sim import SimOptions, simulate

    row: dict[str, Any] = asdict(case)
    t0 = time.perf_counter()
    try:
        field, cfg, plan = load_environment(env, case.env, case.margin)
        row["max_steps"] = max_steps = case.steps_limit(route_time(plan.waypoints, cfg))
        options = SimOptions(dt=case.dt, horizon=case.horizon,
                             control_horizon=case.control_horizon, weights=case.weights,
                             reference=case.reference, cost=case.cost, plant=case.plant,
                             margin=case.margin, max_steps=max_steps)
        # each run plans around the boxes grown by its controller's clearance
        # (sim.plan_for_control: the tightening depends on the step); ``plan`` sets
        # the step budget
        first = simulate(field, options=options, cfg=cfg)
        solve = np.asarray(first.solve_ms, dtype=float)
        for _ in range(env.repeat - 1):
            again = simulate(field, options=options, cfg=cfg)
            if again.steps == first.steps:
                solve = np.minimum(solve, again.solve_ms)
        result = first.to_json()
    except ShovelError as e:
        row.update({c: None for c in RESULT_COLUMNS})
        row.update(reached=False, collided=False, cut_off=False, error=e.code)
    else:
        for c in RESULT_COLUMNS:
            row[c] = result.get(c)
        if solve.size:
            row.update(p50_solve_ms=float(np.percentile(solve, 50)),
                       p99_solve_ms=float(np.percentile(solve, 99)),
                       max_solve_ms=float(solve.max()))
        row["error"] = ""
        row["cut_off"] = (not result["reached"]) and result["steps"] >= max_steps
    row["repeat"] = env.repeat
    row["wall_s"] = time.perf_counter() - t0
    return row


def _init_worker(env: Environment) -> None:
    global _WORKER_ENV
    _WORKER_ENV = env


def _run_indexed(item: tuple[int, Case]) -> tuple[int, dict[str, Any]]:
    i, case = item
    assert _WORKER_ENV is not None
    return i, run_case(case, _WORKER_ENV)


def default_jobs() -> int:
    """The number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def run_cases(cases: Sequence[Case], env: Environment, jobs: int | None = None,
              on_result: Callable[[int, int, dict[str, Any]], None] | None = None
              ) -> list[dict[str, Any]]:
    """Run every distinct case once, spread over ``jobs`` worker processes.

    Returns one row per entry of ``cases`` (a case that appears in several studies, such
    as App. C's defaults, is run once). ``on_result(done, total, row)`` is called in this
    process as each run finishes. The longest runs start first so the cores stay busy.
    """
    unique = sorted(set(cases), key=lambda c: (-c.work_estimate, c))
    jobs = max(1, min(jobs or default_jobs(), len(unique) or 1))
    results: dict[Case, dict[str, Any]] = {}
    done = 0

    def record(i: int, row: dict[str, Any]) -> None:
        nonlocal done
        results[unique[i]] = row
        done += 1
        if on_result is not None:
            on_result(done, len(unique), row)

    if jobs == 1:
        for i, case in enumerate(unique):
            record(i, run_case(case, env))
    else:
        import multiprocessing as mp

        # fork: workers start at once with the modules loaded; spawn would re-run the
        # command's __main__ in every worker (``python -m shovel.daemon`` has no guard)
        ctx = mp.get_context("fork")
        with ctx.Pool(jobs, initializer=_init_worker, initargs=(env,)) as pool:
            for i, row in pool.imap_unordered(_run_indexed, enumerate(unique), chunksize=1):
                record(i, row)
    return [dict(results[c]) for c in cases]


# --- tables -----------------------------------------------------------------------------

def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """One line per run: the case's parameters, then its results (full precision)."""
    columns = ["study", *CASE_COLUMNS, *RESULT_COLUMNS]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in columns})
    return path


def read_csv(path: Path) -> list[dict[str, Any]]:
    """Read a study CSV back into typed rows (the inverse of :func:`write_csv`)."""
    ints = {"horizon", "control_horizon", "reference", "max_steps", "steps",
            "fallbacks", "repeat"}
    floats = {"dt", "margin", "cutoff", "sim_time_s", "min_clearance", "p50_solve_ms",
              "p99_solve_ms", "max_solve_ms", "wall_s"}
    bools = {"reached", "collided", "cut_off"}
    out = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row: dict[str, Any] = {}
            for k, v in r.items():
                if v == "" and k != "error":
                    row[k] = None
                elif k in ints:
                    row[k] = int(v)
                elif k in floats:
                    row[k] = float(v)
                elif k in bools:
                    row[k] = v == "True"
                else:
                    row[k] = v
            out.append(row)
    return out


def outcome(row: dict[str, Any]) -> str:
    """``ok``, ``collided``, ``cut off`` (not finished in time), or the error code."""
    if row.get("error"):
        return str(row["error"])
    if row.get("collided"):
        return "collided"
    if row.get("reached"):
        return "ok"
    return "cut off" if row.get("cut_off") else "not reached"


def series_label(row: dict[str, Any]) -> str:
    """The report's legend for a row: ``con. model only`` ... ``unc. model/real``."""
    return f"{ENV_LABEL[row['env']]} {PLANT_LABEL[row['plant']]}"


def _cell(row: dict[str, Any] | None, metric: str) -> str:
    if row is None:
        return ""
    v = row.get(metric)
    if v is None:
        text = "–"
    elif metric == "steps":
        text = f"{v:d}"
    elif metric.endswith("_ms"):
        text = f"{v:.3g}"
    else:
        text = f"{v:.4g}"
    notes = [] if outcome(row) == "ok" else [outcome(row)]
    if metric.endswith("_ms") and row.get("fallbacks"):
        notes.append(f"{row['fallbacks']} fallback{'s' * (row['fallbacks'] > 1)}")
    return f"{text} ({', '.join(notes)})" if notes else text


#: the metrics a table can show, with their headings
METRICS: dict[str, str] = {
    "steps": "steps to complete",
    "sim_time_s": "total time [s]",
    "max_solve_ms": "max solve time per step [ms]",
    "p99_solve_ms": "p99 solve time per step [ms]",
}


def pivot_table(rows: Sequence[dict[str, Any]], row_key: str, col_key: Callable[[dict], str],
                metric: str, row_label: str | None = None,
                row_format: Callable[[Any], str] = str) -> str:
    """A markdown table of ``metric``: one line per value of ``row_key``, one column per
    series ``col_key(row)``; a run that did not finish cleanly is marked in its cell."""
    keys = sorted({r[row_key] for r in rows})
    cols: list[str] = []
    for r in rows:
        c = col_key(r)
        if c not in cols:
            cols.append(c)
    cell = {(r[row_key], col_key(r)): r for r in rows}
    lines = [f"| {row_label or row_key} | " + " | ".join(cols) + " |",
             "|" + " --- |" * (len(cols) + 1)]
    for k in keys:
        lines.append(f"| {row_format(k)} | "
                     + " | ".join(_cell(cell.get((k, c)), metric) for c in cols) + " |")
    return "\n".join(lines)


def _select(rows: Sequence[dict[str, Any]], **match: Any) -> list[dict[str, Any]]:
    return [r for r in rows if all(r[k] == v for k, v in match.items())]


def markdown_report(name: str, rows: Sequence[dict[str, Any]],
                    figures: Sequence[Path] = ()) -> str:
    """The study's markdown: what was run, the figures, and pivot tables like the figures."""
    study = STUDIES[name]
    n_bad = sum(outcome(r) != "ok" for r in rows)
    cutoff = rows[0]["cutoff"] if rows else CUTOFF
    cost = rows[0]["cost"] if rows else DEFAULTS["cost"]
    repeat = (rows[0].get("repeat") or 1) if rows else 1
    out = [f"# Study `{name}` (report §{study.section}, {study.title})", "",
           f"{len(rows)} runs with the {cost} cost; {len(rows) - n_bad} reached the goal "
           f"without collision, {n_bad} did not (marked in the tables: collided, cut off "
           f"after {cutoff:g}× the route's time at full speed + 1 s, or the error). Solve "
           "times are the controller's QP solve per step on this machine"
           + (f", each step's the least of {repeat} identical runs." if repeat > 1 else ".")
           + " The CSV has every run's numbers.", ""]
    out += [f"![{f.stem}]({f.name})" for f in figures]
    out.append("")

    def section(title: str, table: str) -> None:
        out.extend([f"## {title}", "", table, ""])

    if name == "reference":
        for w in sorted({r["weights"] for r in rows}):
            sub = _select(rows, weights=w)
            for metric in ("steps", "max_solve_ms"):
                section(f"{METRICS[metric]}, {w}, by prediction horizon (Nc = Np)",
                        pivot_table(sub, "horizon", lambda r: f"{series_label(r)} "
                                    f"method {r['reference']}", metric, "Np"))
    elif name in ("step-size", "constant-horizon"):
        def fmt(dt: float) -> str:
            if name == "constant-horizon":
                n = next(r["horizon"] for r in rows if r["dt"] == dt)
                return f"{dt:g} (Np = Nc = {n})"
            return f"{dt:g}"
        for metric in METRICS:
            section(METRICS[metric], pivot_table(rows, "dt", series_label, metric,
                                                 "step [s]", fmt))
    elif name == "weights":
        for metric in METRICS:
            section(METRICS[metric] + " (Np = Nc = 5)",
                    pivot_table(rows, "weights", series_label, metric, "weight function"))
    elif name == "horizons":
        for env in ENVIRONMENTS:
            for plant in PLANTS:
                sub = _select(rows, env=env, plant=plant)
                for metric in ("steps", "max_solve_ms"):
                    section(f"{env}, {PLANT_LABEL[plant]}: {METRICS[metric]} "
                            "(rows Np, columns Nc)",
                            pivot_table(sub, "horizon", lambda r: f"Nc = {r['control_horizon']}",
                                        metric, "Np"))
    return "\n".join(out)


@dataclass
class StudyOutput:
    name: str
    rows: list[dict[str, Any]]
    files: list[Path]


def write_study(name: str, rows: list[dict[str, Any]], out_dir: Path,
                plots: bool = True) -> StudyOutput:
    """Write ``NAME.csv``, the figures ``figN_*.png`` and ``NAME.md`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = write_csv(rows, out_dir / f"{name}.csv")
    figures: list[Path] = []
    if plots:
        from shovel.planning.study.figures import plot_study

        figures = plot_study(name, rows, out_dir)
    md = out_dir / f"{name}.md"
    md.write_text(markdown_report(name, rows, figures))
    return StudyOutput(name, rows, [csv_path, md, *figures])


def run_studies(name: str, out_dir: Path, env: Environment, jobs: int | None = None,
                quick: bool = False, cutoff: float = CUTOFF,
                cost: str = DEFAULTS["cost"], margin: float = 0.0, plots: bool = True,
                on_result: Callable[[int, int, dict[str, Any]], None] | None = None
                ) -> list[StudyOutput]:
    """Run study ``name`` (or ``all``) and write its outputs; runs shared by several studies
    (App. C's defaults are in all of them) are run once, all studies in one pool."""
    names = study_names(name)
    grids = {n: [replace(c, cutoff=cutoff, cost=cost, margin=margin)
                 for c in STUDIES[n].cases(quick)] for n in names}
    every = [c for n in names for c in grids[n]]
    rows = run_cases(every, env, jobs=jobs, on_result=on_result)
    outputs, i = [], 0
    for n in names:
        k = len(grids[n])
        study_rows = [{"study": n, **r} for r in rows[i:i + k]]
        i += k
        outputs.append(write_study(n, study_rows, out_dir, plots=plots))
    return outputs


def replot_studies(name: str, out_dir: Path) -> list[StudyOutput]:
    """Redraw the figures and tables of study ``name`` (or ``all``) from the CSVs a
    previous run left in ``out_dir``, without running anything."""
    outputs = []
    for n in study_names(name):
        path = out_dir / f"{n}.csv"
        if not path.is_file():
            raise MissingResults(f"{path}: no results of study {n!r} to redraw; run "
                                 f"`shovel study {n} --out {out_dir}` first")
        outputs.append(write_study(n, read_csv(path), out_dir))
    return outputs
