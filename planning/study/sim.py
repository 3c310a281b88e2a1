"""Closed-loop simulation: coarse plan, MPC and the loopback plant (``shovel sim``).

The loop is the daemon's cycle without the clock: read the encoders, ``controller.step``,
apply the inputs for one step. The plant is the loopback core
(:class:`shovel.drivers.loopback.LoopbackPlant`):

* ``plant="real"`` — the full identified models (App. D, the report's "actual system")
  with the encoders quantized to whole counts;
* ``plant="model"`` — the controller's own (reduced) models, read without quantization
  (the report's "model only" runs, figs. 7.3–7.4).

Between two control steps the plant is advanced in sub-steps of about 1 ms and its exact
output is kept, so ``collided`` and ``min_clearance`` are measured on the motion between
the samples too, and against the *original* obstacles, not the ones grown by the margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.planning.coarse.field import Field, points_in_obstacles
from shovel.planning.control.reference import _steps


@dataclass(frozen=True)
class Route:
    """A given route (no planning): what the simulation needs of a plan."""

    waypoints: np.ndarray
    field: Field
    length: float


@dataclass(frozen=True)
class SimOptions:
    """Options of one simulation; ``None`` takes the rig's ``[mpc]`` value or App. C's."""

    dt: float | None = None
    horizon: int | None = None
    control_horizon: int | None = None
    weights: Any = None
    reference: int | None = None
    cost: str | None = None
    plant: str = "real"
    radius: float = 0.0
    margin: float = 0.0
    max_steps: int | None = None
    sample_dt: float = 0.001
    mpc: dict = field(default_factory=dict)    # any other [mpc] key


@dataclass
class SimResult:
    """Outcome of :func:`simulate`; ``to_json()`` is the output of ``shovel sim --json``."""

    reached: bool
    steps: int
    sim_time_s: float
    collided: bool
    min_clearance: float | None
    solve_ms: np.ndarray
    step_ms: np.ndarray
    fallbacks: int
    slack_steps: int
    trajectory: np.ndarray          # (steps + 1, 1 + d): t, plane position (plant output)
    samples: np.ndarray             # (S, d) the finely sampled plant output
    references: list[np.ndarray]    # per step (Np, d)
    plan: Any
    field: Field
    final_error: np.ndarray
    options: SimOptions
    inputs: np.ndarray              # (steps, d) plane inputs applied
    axis_labels: tuple = ("x", "y")

    def to_json(self) -> dict:
        def pct(a: np.ndarray, q: float) -> float | None:
            return float(np.percentile(a, q)) if a.size else None

        return {
            "ok": True,
            "reached": self.reached,
            "steps": self.steps,
            "sim_time_s": self.sim_time_s,
            "collided": self.collided,
            "min_clearance": self.min_clearance,
            "p50_solve_ms": pct(self.solve_ms, 50),
            "p99_solve_ms": pct(self.solve_ms, 99),
            "max_solve_ms": float(self.solve_ms.max()) if self.solve_ms.size else None,
            "p50_step_ms": pct(self.step_ms, 50),
            "p99_step_ms": pct(self.step_ms, 99),
            "fallbacks": self.fallbacks,
            "slack_steps": self.slack_steps,
            "final_error": [float(v) for v in self.final_error],
            "route": np.asarray(self.plan.waypoints).tolist(),
            "route_length": float(getattr(self.plan, "length", float("nan"))),
            "plant": self.options.plant,
            "trajectory": self.trajectory.tolist(),
        }


def signed_clearance(mins: np.ndarray, maxs: np.ndarray, points: np.ndarray,
                     chunk: int = 20000) -> np.ndarray:
    """Per point, the signed distance to the nearest box (negative inside: depth).

    Vectorized over (points, boxes) in chunks of points. ``inf`` when there are no boxes.
    """
    points = np.atleast_2d(points)
    out = np.full(points.shape[0], np.inf)
    if mins.shape[0] == 0:
        return out
    for s in range(0, points.shape[0], chunk):
        p = points[s:s + chunk, None, :]
        below, above = mins[None] - p, p - maxs[None]
        outside = np.linalg.norm(np.maximum(np.maximum(below, above), 0.0), axis=2)
        depth = np.min(np.minimum(-below, -above), axis=2)       # > 0 inside the box
        inside = depth > 0
        out[s:s + chunk] = np.min(np.where(inside, -depth, outside), axis=1)
    return out


def plan_for_control(field: Field, start: Any, goal: Any, margin: float, radius: Any,
                     clearance: np.ndarray) -> Any:
    """The coarse plan the controller can follow without touching an obstacle (§4, §6).

    Planned around the boxes grown by ``margin`` and then by the controller's
    ``clearance`` per axis (:attr:`~.controller.PlaneController.clearance`), handed over
    with the field grown by ``margin`` only: the corridors take the clearance off those
    boxes again, so the route lies inside every tightened corridor. Where the start or
    the goal lies within the clearance of a box (no such plan), the plan around the
    boxes grown by ``margin`` alone, as before.
    """
    from dataclasses import replace

    from shovel.config.errors import ShovelError
    from shovel.planning.coarse.planner import plan as make_plan
    from shovel.planning.control.controller import room_for_control

    grown = field.grown(margin)
    # a radius > 0 needs the turning planner; until then plan() refuses it with a typed
    # error that the command line reports
    try:
        room = make_plan(room_for_control(grown, clearance), start, goal, margin=0.0,
                         radius=radius)
    except ShovelError:
        return make_plan(field, start, goal, margin=margin, radius=radius)
    return replace(room, field=grown)


def simulate(field: Field, start: Any = None, goal: Any = None,
             options: SimOptions | None = None, cfg: Any = None, plan: Any = None,
             models: dict | None = None) -> SimResult:
    """Run the closed loop from ``start`` to ``goal`` (default: the field's).

    Parameters
    ----------
    field
        The obstacle field (original, ungrown).
    start, goal
        Plane positions; the field's own when ``None``.
    options
        :class:`SimOptions`.
    cfg
        The rig configuration (default ``config/rig.toml``).
    plan
        A precomputed coarse plan (otherwise :func:`plan_for_control`: margin, radius and
        the controller's clearance), or a ``(K, d)`` array of waypoints to follow around
        ``field``'s own boxes.
    models
        The "actual system" models (default: the rig's model file).
    """
    from shovel.config.rig import load_config
    from shovel.planning.control.controller import PlaneController
    from shovel.planning.control.models import load_models
    from shovel.planning.control.plant import LoopbackPlant

    o = options or SimOptions()
    if o.plant not in ("model", "real"):
        raise InvalidConfig(f"plant must be 'model' or 'real', got {o.plant!r}")
    cfg = cfg or load_config()
    if field.dim != len(cfg.plane):
        raise InvalidConfig(f"field is {field.dim}-D but the rig's plane has "
                            f"{len(cfg.plane)} axes")
    models = models or load_models(cfg.models_path, axes=list(cfg.axes))
    ctl = PlaneController(cfg, models, horizon=o.horizon, control_horizon=o.control_horizon,
                          weights=o.weights, reference=o.reference, cost=o.cost, dt=o.dt,
                          **o.mpc)
    if plan is None:
        plan = plan_for_control(field, start, goal, o.margin, o.radius, ctl.clearance)
    elif isinstance(plan, (np.ndarray, list)):
        wp = np.atleast_2d(np.asarray(plan, dtype=float))
        plan = Route(wp, field.grown(o.margin), float(np.sum(np.linalg.norm(
            np.diff(wp, axis=0), axis=1))))
    dt = ctl.dt
    plane = ctl.plane
    wp0 = np.asarray(plan.waypoints, dtype=float)
    out = np.nonzero(np.any((wp0 < ctl.axis_box[0]) | (wp0 > ctl.axis_box[1]), axis=0))[0]
    if out.size:
        k = int(out[0])
        ax = cfg.axes[plane[k]]
        raise InvalidConfig(
            f"the route leaves the travel of axis {plane[k]} ([{ctl.axis_box[0][k]:g}, "
            f"{ctl.axis_box[1][k]:g}] {ax.units}, encoder range inside the end-stop margin) "
            f"between {wp0[:, k].min():g} and {wp0[:, k].max():g}: the field and the rig "
            f"({cfg.path}) disagree; use --config with a rig whose travel covers the field")
    wp = np.asarray(plan.waypoints, dtype=float)
    init = {a: 0.0 for a in ctl.axes}
    for i, a in enumerate(plane):
        init[a] = float(cfg.axes[a].to_counts(wp[0, i]))
    sub = max(1, int(round(dt / o.sample_dt)))
    plant_models = ctl.models if o.plant == "model" else ctl.full_models
    limits = {a: (cfg.axes[a].counts_min, cfg.axes[a].counts_max) for a in ctl.axes}
    plant = LoopbackPlant(plant_models, internal_dt=dt / sub, initial_counts=init,
                          limits=limits)

    def read() -> dict[str, float]:
        return plant.output() if o.plant == "model" else plant.counts()

    def plane_out() -> np.ndarray:
        y = plant.output()
        return np.array([ctl.to_units[a](y[a]) for a in plane])

    max_steps = o.max_steps
    if max_steps is None:
        route_steps = float(np.sum(_steps(np.diff(wp, axis=0), ctl.step_distance)))
        max_steps = int(min(200_000, math.ceil(4 * route_steps + 300)))
    if max_steps < 1:
        raise InvalidConfig(f"max-steps must be >= 1, got {max_steps}")

    ctl.reset(read())
    ctl.set_plan(plan)
    samples = [plane_out()]
    traj = [np.r_[0.0, samples[0]]]
    refs, solve, stepms, inputs = [], [], [], []
    fallbacks = slack_steps = 0
    reached = False
    for k in range(max_steps):
        st = ctl.step(read(), dt)
        refs.append(st.reference)
        solve.append(st.solve_ms)
        stepms.append(st.step_ms)
        fallbacks += st.fallback
        slack_steps += st.slack_active
        inputs.append([st.inputs[a] for a in plane])
        for _ in range(sub):
            plant.step(st.inputs, dt / sub)
            samples.append(plane_out())
        traj.append(np.r_[(k + 1) * dt, samples[-1]])
        if st.arrived:
            reached = True
            break
    steps = k + 1
    samp = np.array(samples)
    clear = signed_clearance(field.mins, field.maxs, samp)
    collided = bool(points_in_obstacles(field.mins, field.maxs, samp).any())
    min_clear = float(clear.min()) if np.isfinite(clear).any() else None
    goal_pt = wp[-1]
    result = SimResult(
        reached=reached, steps=steps, sim_time_s=steps * dt, collided=collided,
        min_clearance=min_clear, solve_ms=np.array(solve), step_ms=np.array(stepms),
        fallbacks=int(fallbacks), slack_steps=int(slack_steps), trajectory=np.array(traj),
        samples=samp, references=refs, plan=plan, field=field,
        final_error=samples[-1] - goal_pt, options=o, inputs=np.array(inputs))
    result.axis_labels = tuple(f"{a} [{cfg.axes[a].units}]" for a in plane)
    return result


def plot(result: SimResult, path: str) -> None:
    """Field (original boxes filled, grown outlines dashed), coarse route, references and
    the trajectory, to a PNG (in a 3D field a perspective view and the three
    projections)."""
    from shovel.planning.coarse.space import space_of

    space_of(result.field.dim).plot_sim(result, path)
