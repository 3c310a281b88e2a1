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

from shovel.config.errors import DriverFault, Unsupported
from shovel.daemon.lifecycle import JOB_MODES, Mode, Verdict

if TYPE_CHECKING:
    from shovel.daemon.loop import ControlLoop, Cycle


def serve_requests(loop: ControlLoop, t: float, limit: int = 8) -> None:
    """Answer up to ``limit`` posted requests; a handler's failure is a refusal, never a
    failure of the loop."""
    for _ in range(limit):
        try:
            req = loop.inbox.get_nowait()
        except queue.Empty:
            return
        if not req.take():   # cancelled by its poster (timed out): never carried out
            if loop.log is not None:
                loop.log("/log", {"event": "request_cancelled", "request": req.id,
                                  "kind": req.kind, "cycle": loop.cycle}, time.time_ns())
            continue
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
    """``stop``, ``hold``, ``reset`` or ``arm``
    (:meth:`~shovel.daemon.lifecycle.Lifecycle.command`); a ``reset`` in fault re-opens the
    driver (:func:`recover`) before it is accepted. An accepted ``stop`` latches and cancels
    every goal that arrived before it, queued or being planned (:func:`goal_cancelled`)."""
    lc = loop.lifecycle
    before = lc.mode
    if cmd == "stop":
        v = lc.command(t, cmd)
        if v.accepted:
            loop.cancel_before_ns, loop.cancel_why = time.monotonic_ns(), ("stopped", "stop")
            abandon_goal(loop, cmd)
        return v
    if cmd == "reset" and before is Mode.FAULT:
        lc.command(t, cmd)
        try:
            recover(loop)
        except Exception as e:
            return Verdict(False, f"reset failed, still in fault: {type(e).__name__}: {e}",
                           "reset_failed")
        lc.recovered(t)
        abandon_goal(loop, "reset")
        if lc.mode is Mode.STOPPED:
            return Verdict(True, "reset: driver re-opened; stopped, the stop latch holds: "
                           "re-arm with `shovel cmd arm`")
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
    return v


def goal_cancelled(loop: ControlLoop, arrived_ns: int | None) -> Verdict | None:
    """The refusal of a goal that arrived (bus time, ``time.monotonic_ns``) before the
    last stop or fault, else None: a stop cancels what came before it, wherever it is."""
    if arrived_ns is not None and arrived_ns <= loop.cancel_before_ns:
        code, why = loop.cancel_why
        return Verdict(False, f"cancelled: a {why} came after this goal arrived", code)
    return None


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
def prepare_goal(loop: ControlLoop, t: float, arrived_ns: int | None = None) -> dict:
    """Whether a goal may be planned now, where its plan must start and on which field:
    ``{"verdict", "start", "moving", "field", "field_version", "field_id"}``. Nothing
    changes here: a move in progress goes on while the goal is planned (and after, if it
    is refused)."""
    lc = loop.lifecycle
    v = goal_cancelled(loop, arrived_ns) or lc.goal_verdict()
    if not v.accepted:
        return {"verdict": v}
    moving = lc.mode is Mode.MOVING
    start = loop.plane.copy() if moving or loop.hold_point is None else loop.hold_point.copy()
    return {"verdict": v, "start": start, "moving": moving, "field": loop.field,
            "field_version": loop.field_version, "field_id": loop.field_id}


def start_goal(loop: ControlLoop, t: float, goal_id: int, plan: Any, target: Any,
               start: Any = None, arrived_ns: int | None = None,
               route: Any = None, mpc: Any = None, field_version: int | None = None,
               joined: bool = False) -> Verdict:
    """Follow ``plan`` to ``target`` (refused if the rig moved since :func:`prepare_goal`
    gave ``start``, or a stop or fault came after the goal arrived). ``route`` is the plan
    prepared off the loop (:func:`~shovel.planning.control.controller.prepare_route`) and
    ``mpc`` its QP if the shape changes: the loop only swaps them in. Without ``route``
    (tests) the plan is prepared here.

    A plan made on another field version than the active one is refused
    (``field_changed``). A goal planned while the rig moved has a ``joined`` route
    (:func:`~shovel.daemon.goals.join_moving`, off the loop: first the segment from where
    the rig was after planning back to the plan's start); refused (``superseded``) if the
    rig has left that first corridor since. A refusal leaves the move in progress going."""
    lc = loop.lifecycle
    cancelled = goal_cancelled(loop, arrived_ns)
    if cancelled is not None:
        return cancelled
    if field_version is not None and field_version != loop.field_version:
        return Verdict(False, f"the field changed while the goal was planned (version "
                       f"{field_version} -> {loop.field_version}): send the goal again",
                       "field_changed")
    if joined and route is not None:
        if lc.mode is not Mode.MOVING or not bool(route.corridors.contains(0, loop.plane)[0]):
            return Verdict(False, "the rig left the stretch of its route the goal was "
                           "joined to while it was planned; send the goal again",
                           "superseded")
    elif start is not None and loop.hold_point is not None and \
            lc.mode is not Mode.MOVING and not np.allclose(loop.hold_point, start):
        return Verdict(False, "the rig moved while the goal was planned (another goal or "
                       "command came in between); send the goal again", "superseded")
    elif start is not None and lc.mode is Mode.MOVING:
        return Verdict(False, "a move started while the goal was planned; send the goal "
                       "again", "superseded")
    before = lc.mode
    v = lc.start_goal(t, goal_id)
    if not v.accepted:
        return v
    if before is Mode.MOVING:
        abandon_goal(loop, "new goal")
    if route is not None:
        loop.controller.install_route(route, mpc)
    else:
        loop.controller.set_plan(plan)
    loop.progress.start(np.vstack([route.waypoints[:1], plan.waypoints]) if joined
                        else plan.waypoints, t)
    loop.goal = {"id": goal_id, "target": [float(x) for x in target], "status": "moving",
                 "length": float(plan.length), "started": t}
    return v


def install_field(loop: ControlLoop, field: Any, ident: dict | None = None,
                  record: dict | bytes | None = None) -> dict:
    """Make ``field`` the one active field, its version the next; its identity (``ident``:
    name and digest, computed off the loop) goes into every state and ``record`` on the
    ``/field`` topic: its whole JSON, encoded off the loop (bytes, made for this version:
    :func:`set_field`'s ``expect_version``) or a dict (at start-up)."""
    loop.field = field
    loop.field_version += 1
    loop.field_id = {**(ident or {"name": getattr(field, "name", None), "digest": None}),
                     "version": loop.field_version}
    if loop.log is not None:
        loop.log("/field", record if isinstance(record, bytes) else
                 {**(record or {}), **loop.field_id}, time.time_ns())
    return loop.field_id


def set_field(loop: ControlLoop, t: float, field: Any, ident: dict | None = None,
              record: dict | bytes | None = None,
              expect_version: int | None = None) -> Verdict:
    """Replace the obstacle field (:func:`install_field`); a move planned on the old one is
    abandoned. With ``expect_version``, refused if the active field is not that version any
    more (another replacement came in between)."""
    if expect_version is not None and expect_version != loop.field_version:
        return Verdict(False, f"the field was replaced meanwhile (version {expect_version} "
                       f"-> {loop.field_version}); send it again", "field_changed")
    install_field(loop, field, ident, record)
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
            else loop.hold_point.copy(), "plane": loop.plane.copy(), "field": loop.field,
            "field_version": loop.field_version, "field_id": loop.field_id}


# -- fault injection (the loopback rig) -------------------------------------------------
def inject(loop: ControlLoop, t: float, fault: str, axis: str | None = None,
           **params: Any) -> Verdict:
    """A driver fault (``Driver.inject``), ``"solver"`` (:func:`starve_solver`) or
    ``"freeze"``: the loop thread blocks ``ms`` milliseconds here (at most 10 s), as a loop
    stuck in a phase would, while the bus threads go on (the request timeouts, the
    ``loop_stalled`` fault that follows)."""
    if fault == "freeze":
        ms = int(params.get("ms", 1000))
        if not 1 <= ms <= 10_000:
            return Verdict(False, "ms must be 1 .. 10000", "invalid_request")
        if loop.log is not None:
            loop.log("/log", {"event": "inject", "fault": fault, "ms": ms,
                              "cycle": loop.cycle}, time.time_ns())
        time.sleep(ms / 1000.0)
        return Verdict(True, f"the loop was frozen for {ms} ms")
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


# -- the driver's procedures: homing and jogging ----------------------------------------
def home(loop: ControlLoop, t: float) -> Verdict:
    """Start the driver's homing (``Driver.home``); the loop steps it once a cycle
    (:func:`job_phase`), its progress in the state's ``job``."""
    return _start_job(loop, t, "home", lambda: loop.driver.home())


def jog(loop: ControlLoop, t: float, axis: str, counts: int, seconds: float) -> Verdict:
    """Start a jog of ``axis`` by ``counts`` within ``seconds`` (``Driver.jog``: refused in
    fault, before homing, beyond the soft end-stops or the jog limits)."""
    return _start_job(loop, t, "jog", lambda: loop.driver.jog(axis, counts, seconds),
                      f"{axis} {counts:+d} counts within {seconds:g} s")


def _start_job(loop: ControlLoop, t: float, kind: str, begin: Callable[[], Any],
               what: str = "") -> Verdict:
    lc = loop.lifecycle
    v = lc.job_verdict(kind)
    if not v.accepted:
        return v
    try:
        job = begin()
    except Unsupported as e:
        return Verdict(False, e.message, "unsupported")
    except DriverFault as e:
        return Verdict(False, e.message, e.code)
    loop.job = job
    loop.job_state = {"kind": kind, "status": "running", **job.progress}
    lc.start_job(t, kind)
    abandon_goal(loop, kind)
    if loop.log is not None:
        loop.log("/log", {"event": kind, "status": "started", "detail": what,
                          "cycle": loop.cycle}, time.time_ns())
    verb = "homing" if kind == "home" else "jogging"
    return Verdict(True, f"{verb} {what or ', '.join(loop.axes)} (progress in the state's "
                   f"job; stop ends it)")


def job_phase(loop: ControlLoop, cy: Cycle) -> bool:
    """The read phase while a job runs (one step of it instead of a read) or in fault (the
    driver's watch of the stopped rig); True if the cycle's read is done."""
    lc, drv = loop.lifecycle, loop.driver
    lc.homed = drv.homed
    if lc.mode is Mode.FAULT:
        if loop.job is not None:
            _end_job(loop, "cancelled", f"fault: {lc.fault_kind}")
        found = drv.watch()
        if found is not None:
            _fault_again(loop, cy.woke, found)
        return True
    job = loop.job
    if job is None or lc.mode not in JOB_MODES:
        return False
    try:
        progress = job.step()
    except DriverFault as e:
        _end_job(loop, "failed", e.message, error=e.code)
        cy.fault = (e.code, e.message)
        return True
    loop.job_state = {"kind": job.kind, "status": "running", **progress}
    loop.counts.update({a: int(v) for a, v in (progress.get("counts") or {}).items()})
    if not job.done:
        return True
    _end_job(loop, "done", "")
    lc.homed = drv.homed
    try:
        reading = drv.read()
    except Exception as e:  # noqa: BLE001 - the cycle's fault, entered after the requests
        cy.fault = (getattr(e, "code", type(e).__name__), str(e))
        return True
    loop._last_read_t = None
    cy.dt = loop._take_reading(reading)
    cy.fault = loop._check_reading()
    if cy.fault is None:
        resume(loop)
        lc.job_done(cy.woke, f"{job.kind} done")
    return True


def job_write(loop: ControlLoop, cy: Cycle) -> bool:
    """The write phase while a job runs (nothing: the job drives the motors); a job the
    lifecycle has left (a stop, a hold) is ended with the driver's stop, and a hold starts
    from where the rig is. True if the cycle's write is done."""
    if loop.job is None:
        return False
    lc = loop.lifecycle
    if lc.mode in JOB_MODES:
        return True
    _end_job(loop, "cancelled", f"{lc.mode.value}")
    cy.inputs = loop._zero
    try:
        loop.driver.stop()
    except Exception as e:  # noqa: BLE001
        loop._fault(cy.woke, getattr(e, "code", type(e).__name__), str(e))
        return True
    if lc.mode is Mode.IDLE:
        resume(loop)
    return True


def _end_job(loop: ControlLoop, status: str, reason: str, **extra: Any) -> None:
    job, loop.job = loop.job, None
    state = dict(loop.job_state or {"kind": getattr(job, "kind", None)})
    state.update(status=status, **({"reason": reason} if reason else {}), **extra)
    loop.job_state = state
    if loop.log is not None:
        loop.log("/log", {"event": state.get("kind"), "status": status, "reason": reason,
                          "cycle": loop.cycle, **extra}, time.time_ns())


def _fault_again(loop: ControlLoop, t: float, fault: DriverFault) -> None:
    """A new fault found while in fault (the rig moved after the stop): its own record on
    the fault topic and in the log, and the lifecycle's fault kind."""
    from shovel.daemon.loop import _encode

    loop.lifecycle.fault_kind = fault.code
    loop.faults += 1
    record = _encode({"t": t, "cycle": loop.cycle, "kind": fault.code,
                      "message": fault.message, "mode": Mode.FAULT.value,
                      "axes": dict(loop.counts), "plane": loop.plane.tolist()})
    if loop.publish_fault is not None:
        loop.publish_fault(record)
    if loop.log is not None:
        loop.log("/fault", record, time.time_ns())


#: request kind → handler
HANDLERS: dict[str, Callable[..., Any]] = {
    "cmd": cmd,
    "prepare_goal": prepare_goal,
    "start_goal": start_goal,
    "set_field": set_field,
    "snapshot": snapshot,
    "inject": inject,
    "clear_faults": clear_faults,
    "home": home,
    "jog": jog,
}
