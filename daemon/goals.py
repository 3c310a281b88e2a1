"""Goal requests: validation before acceptance, and coarse planning beside the loop.

A goal request (``shovel/R/goal``) is checked in order, cheapest first, and the first
failure is the reply's reason:

1. the payload is sane JSON (size, UTF-8, no NaN/Infinity, nesting) — :func:`decode_json`;
2. its shape: an object with ``target`` (finite numbers, one per plane axis) and
   optionally ``field`` (an inline field object, or the *name* of a file in
   ``config/fields/`` — never a path), ``radius`` (finite, >= 0) and ``turn``;
3. the target lies within the field's bounds and within the axes' travel (encoder range
   converted to field units), and not inside an obstacle (grown by the margin);
4. the loop can take a goal (not starting, not in fault) — it then holds position and
   says where the plan must start;
5. the coarse planner finds a route with the turning limits (``plan()``), in a separate
   process (:class:`PlannerProcess`), so planning never takes the loop's CPU time slice
   or its interpreter lock; a planner that runs past its timeout is killed and restarted;
6. the same process prepares what following the route needs
   (:func:`~shovel.planning.control.controller.prepare_route`: the sampled route and every
   leg's corridor), refusing a route over ``[limits] max_route_work`` legs x obstacles
   (``route_too_complex``) before spending that work.

Only then is the finished route handed to the loop, which swaps it in and starts
``moving``: nothing a goal costs runs on the loop thread.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shovel.config.errors import (
    GoalInObstacle,
    InvalidField,
    InvalidGoal,
    OutOfBounds,
    PlannerFailed,
    PlanningTimeout,
    ShovelError,
)

GOAL_KEYS = {"target", "field", "radius", "turn", "replace_field"}
TURNS = ("circle", "ellipse")
FIELD_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$")


@dataclass
class GoalRequest:
    target: np.ndarray
    field: Any            # a Field, or None: the daemon's active field
    radius: float | None  # None: the configured default
    turn: str | None
    replace_field: bool = False   # make ``field`` the active one (as shovel/R/field)


def field_by_name(name: str, dirs: list[Path], max_obstacles: int):
    """A field named in a request: a file ``NAME.json`` in one of ``dirs``, nothing else."""
    from shovel.planning.coarse.field import load_field

    if not isinstance(name, str) or not FIELD_NAME.match(name) or ".." in name:
        raise InvalidField(f"field name {str(name)[:60]!r} is not a plain name "
                           f"(letters, digits, '_', '-', '.')")
    stem = name[:-5] if name.endswith(".json") else name
    for d in dirs:
        p = d / f"{stem}.json"
        if p.is_file():
            return load_field(p, max_obstacles=max_obstacles)
    raise InvalidField(f"no field named {stem!r} in {', '.join(str(d) for d in dirs)}")


def parse_goal_request(obj: Any, dim: int, field_dirs: list[Path],
                       max_obstacles: int = 2000) -> GoalRequest:
    """Check a decoded request's shape; :class:`InvalidGoal`/:class:`InvalidField` if wrong."""
    from shovel.planning.coarse.field import _vector, check_radius, parse_field

    if not isinstance(obj, dict):
        raise InvalidGoal(f"a goal request must be a JSON object, got {type(obj).__name__}")
    unknown = sorted(str(k)[:40] for k in obj if k not in GOAL_KEYS)
    if unknown:
        raise InvalidGoal(f"unknown key(s) {', '.join(unknown)}; allowed: "
                          f"{', '.join(sorted(GOAL_KEYS))}")
    if "target" not in obj:
        raise InvalidGoal("missing 'target'")
    t = obj["target"]
    if not isinstance(t, list) or len(t) != dim:
        raise InvalidGoal(f"target must be a list of {dim} numbers (one per plane axis)")
    try:  # the field format's own number checks (finite, not too large)
        target = _vector(t, dim, "target")
    except InvalidField as e:
        raise InvalidGoal(e.message) from None
    field = None
    f = obj.get("field")
    if isinstance(f, dict):
        field = parse_field(f, source="request field", max_obstacles=max_obstacles)
    elif f is not None:
        field = field_by_name(f, field_dirs, max_obstacles)
    if field is not None and field.dim != dim:
        raise InvalidField(f"the field is {field.dim}-D, the rig's plane {dim}-D")
    radius = None
    if obj.get("radius") is not None:     # checked as a coordinate is
        radius = check_radius(obj["radius"], "radius", error=InvalidGoal)
    turn = obj.get("turn")
    if turn is not None and turn not in TURNS:
        raise InvalidGoal(f"turn must be one of {', '.join(TURNS)}")
    replace = obj.get("replace_field", False)
    if not isinstance(replace, bool):
        raise InvalidGoal("replace_field must be true or false")
    if replace and field is None:
        raise InvalidGoal("replace_field needs a field")
    return GoalRequest(target, field, radius, turn, replace)


def plane_travel(cfg) -> np.ndarray:
    """The axes' travel in field units, ``[[lo...], [hi...]]`` over the plane axes."""
    lo, hi = [], []
    for a in cfg.plane:
        ax = cfg.axes[a]
        ends = sorted((ax.to_units(ax.counts_min), ax.to_units(ax.counts_max)))
        lo.append(ends[0])
        hi.append(ends[1])
    return np.array([lo, hi])


def check_target(field, target: np.ndarray, travel: np.ndarray, margin: float,
                 plane: tuple[str, ...]) -> None:
    """Bounds, travel and obstacles; the typed error with its reason if the target fails."""
    from shovel.planning.coarse.field import check_in_bounds, first_obstacle_containing

    check_in_bounds(field, target, "target")
    bad = np.nonzero((target < travel[0]) | (target > travel[1]))[0]
    if bad.size:
        k = int(bad[0])
        raise OutOfBounds(f"target {target[k]:g} on axis {plane[k]} is beyond its travel "
                          f"[{travel[0][k]:g}, {travel[1][k]:g}]")
    grown = field.grown(margin) if margin > 0 else field
    k = first_obstacle_containing(grown, target)
    if k is not None:
        extra = f" (grown by margin {margin:g})" if margin > 0 else ""
        raise GoalInObstacle(f"target ({', '.join(f'{v:g}' for v in target)}) lies inside "
                             f"obstacle {k}{extra} of field {field.name!r}")


def join_moving(plan: Any, route: Any, here: Any, spec: Any) -> Any:
    """A route planned from where a moving rig was (``plan.waypoints[0]``), joined to where
    it is now (``here``, it moved on meanwhile): the segment back to the plan's start,
    checked clear of the field as planned, and its corridor put before the route's (off
    the loop; the loop then checks the rig is still in that first corridor). The rig came
    from the plan's start along its old route, so the segment usually retraces it.
    :class:`~shovel.config.errors.NoPath` if the segment is blocked (the move goes on)."""
    from shovel.config.errors import NoPath
    from shovel.planning.coarse.visibility import segments_clear
    from shovel.planning.control.controller import PreparedRoute, prepare_waypoints
    from shovel.planning.control.corridor import Corridors

    here = np.asarray(here, dtype=float)
    p0 = np.asarray(plan.waypoints[0], dtype=float)
    if not bool(segments_clear(here[None, :], p0[None, :], plan.field,
                               check_bounds=False)[0]):
        raise NoPath("the rig moved on while the goal was planned and the way back to where "
                     "its plan starts is not clear; send the goal again")
    link = prepare_waypoints(np.stack([here, p0]), plan.field, spec)
    c, r = link.corridors, route.corridors
    joined = Corridors(*(np.concatenate([getattr(c, k), getattr(r, k)])
                         for k in ("normals", "offsets", "obstacle")))
    return PreparedRoute(np.vstack([here[None, :], route.waypoints]), joined, route.rows,
                         route.work + link.work)


# -- the planner process -----------------------------------------------------------------

def _planner_main(conn, nice: int, parent: int | None = None) -> None:
    """The planner process: plan requests in, plans (or typed errors) out, until EOF; it
    exits within 0.2 s of the daemon's death, mid-plan too (:func:`~.spawn.watch_parent`)."""
    if parent is not None:
        from shovel.daemon.spawn import watch_parent

        watch_parent(parent)
    try:
        os.nice(nice)
    except OSError:
        pass
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    from shovel.planning.coarse.planner import plan  # import once, up front

    try:
        conn.send(("ready", None))
        while True:
            job = conn.recv()
            if job is None:
                return
            kwargs = dict(job)
            prepare = kwargs.pop("prepare", None)
            try:
                result = plan(**kwargs)
                if prepare is not None:
                    from dataclasses import replace

                    from shovel.planning.control.controller import prepare_route

                    if prepare.get("obstacles") is not None:   # corridors around these
                        result = replace(result, field=prepare["obstacles"])
                    result = (result, prepare_route(result, prepare["spec"],
                                                    prepare["max_work"]))
                reply = ("ok", result)
            except ShovelError as e:
                reply = ("error", (type(e).__name__, e.code, e.message))
            except Exception as e:  # a planner bug: a reason for the reply, not a dead daemon
                reply = ("error", ("PlannerFailed", "planner_failed",
                                   f"planner failed: {type(e).__name__}: {e}"))
            conn.send(reply)
    except (EOFError, OSError):
        # the daemon closed its end (a failed start, a stop): nobody to answer, nothing to
        # say — the daemon reports its own error in one line (docs/reference.md)
        return


class PlannerProcess:
    """One planning worker process (spawned: the daemon's threads are never forked)."""

    def __init__(self, timeout: float = 10.0, nice: int = 5) -> None:
        self.timeout = float(timeout)
        self.nice = int(nice)
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._proc = None
        self._conn = None
        self.restarts = 0
        self.plans = 0

    def start(self) -> None:
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_planner_main,
                                       args=(child, self.nice, os.getpid()),
                                       name="shovel-planner", daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent
        self._ready = False

    def _await_ready(self, timeout: float) -> None:
        if self._ready:
            return
        if not self._conn.poll(timeout):
            raise PlanningTimeout(f"the planner process did not start within {timeout:g} s")
        tag, _ = self._conn.recv()
        self._ready = tag == "ready"

    def plan_route(self, spec: Any, max_work: int | None, obstacles: Any = None,
                   **kwargs: Any):
        """``(plan, prepared route)``: :meth:`plan`, then
        :func:`~shovel.planning.control.controller.prepare_route` with ``spec`` (the
        controller's :class:`~shovel.planning.control.controller.RouteSpec`) in the worker,
        within the same timeout; with ``obstacles`` (a field) the plan's field is that one
        and the corridors are prepared around its boxes (a route planned with the
        controller's clearance, issue 18)."""
        return self.plan(prepare={"spec": spec, "max_work": max_work,
                                  "obstacles": obstacles}, **kwargs)

    def plan(self, **kwargs: Any):
        """``plan(**kwargs)`` in the worker; its typed error re-raised here."""
        from shovel.config import errors

        known = vars(errors)
        with self._lock:
            if self._proc is None or not self._proc.is_alive():
                self.restarts += self._proc is not None
                self.start()
            try:
                self._await_ready(30.0)
                self._conn.send(kwargs)
                if not self._conn.poll(self.timeout):
                    self._restart()
                    raise PlanningTimeout(f"no route found within the planning time limit "
                                          f"of {self.timeout:g} s")
                tag, value = self._conn.recv()
            except (EOFError, OSError, BrokenPipeError):
                self._restart()
                raise PlannerFailed("the planner process died; it has been restarted") from None
            self.plans += 1
        if tag == "ok":
            return value
        name, code, message = value
        cls = known.get(name)
        if isinstance(cls, type) and issubclass(cls, ShovelError):
            err = cls(message)
        else:
            err = PlannerFailed(message)
        err.code = code
        raise err

    def _restart(self) -> None:
        self.restarts += 1
        self.close()
        self.start()

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.send(None)
            except (OSError, BrokenPipeError):
                pass
            self._conn.close()
            self._conn = None
        if self._proc is not None and self._proc.pid is not None:
            self._proc.join(timeout=1.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout=1.0)
            self._proc = None
