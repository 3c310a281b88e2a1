"""The requests other threads post to the control loop, answered on the loop thread.

The bus threads (goals, commands, fields, the loopback rig's fault injection) never touch
the controller, the driver or the lifecycle themselves: they post a
:class:`~shovel.daemon.loop.LoopRequest` (``ControlLoop.request``) and wait; the loop
serves up to eight a cycle in its requests phase (:func:`serve_requests`). A request's
``kind`` names its handler in :data:`HANDLERS`; each handler is ``(loop, t, **args)``,
``t`` the cycle's wake-up time, and answers with a
:class:`~shovel.daemon.lifecycle.Verdict` or a value.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from shovel.config.errors import Unsupported
from shovel.daemon.lifecycle import Mode, Verdict

if TYPE_CHECKING:
    from shovel.daemon.loop import ControlLoop


def serve_requests(loop: ControlLoop, t: float, limit: int = 8) -> None:
    """Answer up to ``limit`` posted requests; a handler's failure is a refusal, never a
    failure of the loop."""
    for _ in range(limit):
        try:
            req = loop.inbox.get_nowait()
        except queue.Empty:
            return
        handler = HANDLERS.get(req.kind)
        if handler is None:
            req.answer(Verdict(False, f"internal error: no request {req.kind!r}", "internal"))
            continue
        try:
            req.answer(handler(loop, t, **req.args))
        except Exception as e:  # never let a request break the loop
            req.answer(Verdict(False, f"internal error: {type(e).__name__}: {e}",
                               "internal"))


# -- commands ---------------------------------------------------------------------------
def cmd(loop: ControlLoop, t: float, cmd: str) -> Verdict:
    """``stop``, ``hold`` or ``reset`` (:meth:`~shovel.daemon.lifecycle.Lifecycle.command`);
    a ``reset`` in fault re-opens the driver (:func:`recover`) before it is accepted."""
    lc = loop.lifecycle
    before = lc.mode
    if cmd == "reset" and before is Mode.FAULT:
        lc.command(t, cmd)
        try:
            recover(loop)
        except Exception as e:
            return Verdict(False, f"reset failed, still in fault: {type(e).__name__}: {e}",
                           "reset_failed")
        lc.recovered(t)
        abandon_goal(loop, "reset")
        return Verdict(True, "reset: driver re-opened, holding position")
    v = lc.command(t, cmd)
    if v.accepted and lc.mode is Mode.IDLE and before is not Mode.IDLE:
        if before in (Mode.STOPPED, Mode.STARTING):
            resume(loop)
        else:
            loop._hold_at(loop.plane)
        abandon_goal(loop, cmd)
    elif v.accepted and lc.mode is Mode.IDLE and cmd == "hold":
        loop._hold_at(loop.plane)
    elif v.accepted and lc.mode is Mode.STOPPED:
        abandon_goal(loop, cmd)
    return v


def resume(loop: ControlLoop) -> None:
    """Before driving again from a zero-output mode: estimator at the reading, hold."""
    loop.controller.reset(dict(loop.counts))
    loop._hold_at(loop._measured_plane())


def recover(loop: ControlLoop) -> None:
    """Out of a fault: a log being written again, the driver reset (``Driver.reset``) and
    read within its travel, then hold there; raises why not."""
    if loop.log_failure is not None and loop.log_failure():
        if loop.reopen_log is None or not loop.reopen_log():
            raise RuntimeError(f"log_failed: {loop.log_failure()}")
    reading = loop.driver.reset()
    loop._last_read_t = None
    loop._take_reading(reading)
    bad = loop._check_reading()
    if bad is not None:
        loop.driver.stop()
        raise RuntimeError(f"{bad[0]}: {bad[1]}")
    resume(loop)


def abandon_goal(loop: ControlLoop, why: str) -> None:
    """Mark the goal being planned or moved to as abandoned (and log why)."""
    if loop.goal is not None and loop.goal.get("status") in ("moving", "planning"):
        loop.goal["status"] = "abandoned"
        if loop.log is not None:
            loop.log("/goal", {"id": loop.goal["id"], "event": "abandoned", "reason": why},
                     time.time_ns())


# -- goals and the field ----------------------------------------------------------------
def prepare_goal(loop: ControlLoop, t: float) -> dict:
    """Hold still for the planner; return where the plan must start."""
    lc = loop.lifecycle
    v = lc.goal_verdict()
    if not v.accepted:
        return {"verdict": v}
    if lc.mode is Mode.MOVING:
        lc.command(t, "hold")
        abandon_goal(loop, "new goal")
        loop._hold_at(loop.plane)
    elif lc.mode is Mode.STOPPED:
        loop.hold_point = loop._measured_plane()
    return {"verdict": v, "start": loop.hold_point.copy()}


def start_goal(loop: ControlLoop, t: float, goal_id: int, plan: Any, target: Any,
               field: Any = None, start: Any = None) -> Verdict:
    """Follow ``plan`` to ``target`` (refused if the rig moved since :func:`prepare_goal`
    gave ``start``)."""
    lc = loop.lifecycle
    if start is not None and loop.hold_point is not None and \
            not np.allclose(loop.hold_point, start):
        return Verdict(False, "the rig moved while the goal was planned (another goal or "
                       "command came in between); send the goal again", "superseded")
    before = lc.mode
    v = lc.start_goal(t, goal_id)
    if not v.accepted:
        return v
    if before is Mode.STOPPED:
        loop.controller.reset(dict(loop.counts))
    if field is not None:
        loop.field = field
    loop.controller.set_plan(plan)
    loop.progress.start(plan.waypoints, t)
    loop.goal = {"id": goal_id, "target": [float(x) for x in target], "status": "moving",
                 "length": float(plan.length)}
    return v


def set_field(loop: ControlLoop, t: float, field: Any) -> Verdict:
    """Replace the obstacle field; a move planned on the old one is abandoned."""
    loop.field = field
    if loop.lifecycle.mode is Mode.MOVING:
        loop.lifecycle.command(t, "hold")
        abandon_goal(loop, "field replaced")
        loop._hold_at(loop.plane)
        return Verdict(True, "field replaced; the route planned on the old field was "
                       "abandoned, holding position")
    return Verdict(True, "field replaced")


def snapshot(loop: ControlLoop, t: float) -> dict:
    """Mode, hold point, plane position and field, as the loop has them now."""
    return {"mode": loop.lifecycle.mode, "hold": None if loop.hold_point is None
            else loop.hold_point.copy(), "plane": loop.plane.copy(), "field": loop.field}


# -- fault injection (the loopback rig) -------------------------------------------------
def inject(loop: ControlLoop, t: float, fault: str, axis: str | None = None,
           **params: Any) -> Verdict:
    """A driver fault (``Driver.inject``) or ``"solver"`` (:func:`starve_solver`)."""
    if fault == "solver":
        v = starve_solver(loop, int(params.get("cycles", 10)))
    else:
        try:
            loop.driver.inject(fault, axis=axis, **params)
        except Unsupported:
            return Verdict(False, "this driver has no fault injection", "unsupported")
        v = Verdict(True, f"injected {fault}")
    if v.accepted and loop.log is not None:
        loop.log("/log", {"event": "inject", "fault": fault, "axis": axis,
                          "cycle": loop.cycle, **params}, time.time_ns())
    return v


def starve_solver(loop: ControlLoop, cycles: int) -> Verdict:
    """The real QP solver gets one iteration a solve for ``cycles`` cycles, so it fails
    (not converged) and the controller takes its fallback; the loop's update phase lifts
    the cap when they are over."""
    if not 1 <= cycles <= 100_000:
        return Verdict(False, "cycles must be 1 .. 100000", "invalid_request")
    try:
        loop.controller.limit_solver(1)
    except Unsupported:
        return Verdict(False, "this controller's solver cannot be starved", "unsupported")
    loop._starved = loop.cycle + cycles
    return Verdict(True, f"injected solver failure for {cycles} cycles")


def clear_faults(loop: ControlLoop, t: float) -> Verdict:
    """Undo the injected driver faults (``Driver.clear_faults``)."""
    try:
        loop.driver.clear_faults()
    except Unsupported:
        return Verdict(False, "this driver has no fault injection", "unsupported")
    return Verdict(True, "injected faults cleared (a latched fault still needs reset)")


#: request kind → handler
HANDLERS: dict[str, Callable[..., Any]] = {
    "cmd": cmd,
    "prepare_goal": prepare_goal,
    "start_goal": start_goal,
    "set_field": set_field,
    "snapshot": snapshot,
    "inject": inject,
    "clear_faults": clear_faults,
}
