"""The daemon's lifecycle: one explicit state machine, pure (no I/O, no clock of its own).

::

                 ready                goal accepted
    starting ──────────► idle ◄─────────────────────┐
                         │  ▲ ▲                      │
          goal accepted  │  │ └── hold / dwell over ─┤
                         ▼  │                        │
                       moving ── within tolerance ─► arrived
                         │        for settle_time
         stop (any mode but starting) ─► stopped (latched) ── arm ─► idle
         fault (any mode) ─► fault ── reset (driver recovered) ─► idle (stopped if latched)
         home / jog (idle, arrived) ─► homing / jogging ── job done ─► idle

``idle`` and ``arrived`` hold position (the controller's hold), ``moving`` follows the
accepted plan, ``starting``, ``stopped`` and ``fault`` put every output at zero. A goal
arrives when the controller's distance to the route's end stays within ``tolerance``
(field units) for ``settle_time`` seconds; ``arrived`` then lasts ``arrived_time``
seconds (so every subscriber sees it) before the daemon calls itself ``idle`` again,
still holding the goal. A fault is left only by ``reset``, and only once the loop has
re-opened the driver and read it (:meth:`Lifecycle.recovered`).

A ``stop`` *latches* (``latched``): from then on every goal, hold, reset out of
``stopped`` and job is refused with the code ``stopped`` until an operator sends the one
explicit re-arm command, ``arm`` (``shovel cmd arm``), which holds the rig where it is. A
stop in fault latches too: the reset that clears the fault then leaves the rig
``stopped``, not holding. (The loop also cancels every goal that arrived before the stop;
daemon/requests.py.)

``homing`` and ``jogging`` are the driver's own procedures (``Driver.home``, ``Driver.jog``,
run by the loop one step a cycle): the loop's outputs are zero and the job drives the
motors; a stop, a hold or a fault ends the job. Until the driver is homed (``homed``, kept
by the loop from ``Driver.homed``) goals are refused with ``not_homed``.

The loop owns the one :class:`Lifecycle` and calls it from the loop thread only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum


class Mode(StrEnum):
    STARTING = "starting"
    IDLE = "idle"
    MOVING = "moving"
    ARRIVED = "arrived"
    STOPPED = "stopped"
    FAULT = "fault"
    HOMING = "homing"
    JOGGING = "jogging"


class Action(StrEnum):
    """What the loop does with the outputs in a mode."""

    FOLLOW = "follow"   # track the accepted plan
    HOLD = "hold"       # hold the current hold point
    ZERO = "zero"       # every output 0 (the safe state)


ACTIONS = {Mode.STARTING: Action.ZERO, Mode.IDLE: Action.HOLD, Mode.MOVING: Action.FOLLOW,
           Mode.ARRIVED: Action.HOLD, Mode.STOPPED: Action.ZERO, Mode.FAULT: Action.ZERO,
           Mode.HOMING: Action.ZERO, Mode.JOGGING: Action.ZERO}
COMMANDS = ("stop", "hold", "reset", "arm")
#: the driver's procedures and the mode each runs in
JOBS = {"home": Mode.HOMING, "jog": Mode.JOGGING}
JOB_MODES = frozenset(JOBS.values())


@dataclass(frozen=True)
class Transition:
    t: float
    old: Mode
    new: Mode
    cause: str


@dataclass(frozen=True)
class Verdict:
    """The answer to a request: accepted or not, and why (the bus reply's ``reason``)."""

    accepted: bool
    reason: str
    error: str | None = None


@dataclass
class Lifecycle:
    """The state machine; every method takes the loop's time ``t`` (seconds).

    Parameters
    ----------
    tolerance
        Arrival distance in field units.
    settle_time
        How long the distance must stay within ``tolerance``, seconds.
    arrived_time
        How long ``arrived`` lasts before ``idle``, seconds.
    """

    tolerance: float = 0.5
    settle_time: float = 0.3
    arrived_time: float = 1.0
    mode: Mode = Mode.STARTING
    since: float = 0.0
    goal_id: int | None = None
    fault_kind: str | None = None
    homed: bool = True
    latched: bool = False
    history: list[Transition] = field(default_factory=list)
    _within_since: float | None = None

    @property
    def action(self) -> Action:
        return ACTIONS[self.mode]

    @property
    def outputs_enabled(self) -> bool:
        return self.action is not Action.ZERO

    def _go(self, t: float, new: Mode, cause: str) -> Transition:
        tr = Transition(t, self.mode, new, cause)
        self.mode, self.since = new, t
        self._within_since = None
        self.history.append(tr)
        del self.history[:-64]
        return tr

    def ready(self, t: float) -> Transition:
        """The driver is open and the first reading is in."""
        if self.mode is not Mode.STARTING:
            raise RuntimeError(f"ready() in mode {self.mode}")
        return self._go(t, Mode.IDLE, "ready")

    def latched_verdict(self) -> Verdict:
        """The refusal of anything that would drive the rig while the stop latch holds."""
        return Verdict(False, "stopped: the stop latch holds; re-arm with `shovel cmd arm` "
                       "(the rig then holds where it is)", "stopped")

    def goal_verdict(self) -> Verdict:
        """Whether a goal may be planned now (before any planning is spent on it)."""
        if self.mode is Mode.STARTING:
            return Verdict(False, "the daemon is starting", "not_ready")
        if self.latched and self.mode is not Mode.FAULT:
            return self.latched_verdict()
        if self.mode is Mode.FAULT:
            return Verdict(False, f"in fault ({self.fault_kind}): send reset first", "fault")
        if self.mode in JOB_MODES:
            return Verdict(False, f"{self.mode.value}: wait for it to end, or send stop",
                           "busy")
        if not self.homed:
            return Verdict(False, "the rig is not homed (its counters mean nothing since "
                           "power-on): send `shovel cmd home` first", "not_homed")
        return Verdict(True, "ok")

    def start_goal(self, t: float, goal_id: int) -> Verdict:
        """An accepted, planned goal starts: ``moving``."""
        v = self.goal_verdict()
        if v.accepted:
            self.goal_id = goal_id
            self._go(t, Mode.MOVING, f"goal {goal_id}")
        return v

    def progress(self, t: float, distance: float | None) -> Transition | None:
        """Called every cycle with the distance to the route's end (None if unknown)."""
        if self.mode is Mode.MOVING:
            if distance is not None and distance <= self.tolerance:
                if self._within_since is None:
                    self._within_since = t
                if t - self._within_since >= self.settle_time - 1e-9:
                    return self._go(t, Mode.ARRIVED, f"goal {self.goal_id} arrived")
            else:
                self._within_since = None
        elif self.mode is Mode.ARRIVED and t - self.since >= self.arrived_time:
            return self._go(t, Mode.IDLE, "holding at goal")
        return None

    def fault(self, t: float, kind: str) -> Transition | None:
        """A fault, from any mode: outputs zero until a reset."""
        if self.mode is Mode.FAULT:
            return None
        self.fault_kind = kind
        return self._go(t, Mode.FAULT, f"fault: {kind}")

    def command(self, t: float, cmd: str) -> Verdict:
        """``stop``, ``hold``, ``reset`` or ``arm``. A ``reset`` in fault is only accepted
        here; the loop then recovers the driver and calls :meth:`recovered`. ``stop``
        latches; only ``arm`` releases the latch (module docstring)."""
        m = self.mode
        if cmd == "stop":
            if m is Mode.STARTING:
                return Verdict(False, "the daemon is starting (outputs are zero)", "not_ready")
            self.latched = True
            if m is Mode.FAULT:
                return Verdict(True, "in fault: outputs are already zero; stop latched "
                               "(after reset: `shovel cmd arm`)")
            if m is not Mode.STOPPED:
                self._go(t, Mode.STOPPED, "stop")
            return Verdict(True, "stopped: outputs zero, latched until `shovel cmd arm`")
        if cmd == "arm":
            if m is Mode.FAULT:
                return Verdict(False, f"in fault ({self.fault_kind}): send reset first", "fault")
            if m is not Mode.STOPPED:
                return Verdict(False, f"not stopped (mode {m}): nothing to arm", "not_stopped")
            self.latched = False
            self._go(t, Mode.IDLE, "arm")
            return Verdict(True, "armed: holding position")
        if cmd == "hold":
            if m is Mode.STARTING:
                return Verdict(False, "the daemon is starting", "not_ready")
            if m is Mode.FAULT:
                return Verdict(False, f"in fault ({self.fault_kind}): send reset first", "fault")
            if self.latched:
                return self.latched_verdict()
            self._go(t, Mode.IDLE, "hold")
            return Verdict(True, "holding position")
        if cmd == "reset":
            if m is Mode.FAULT:
                return Verdict(True, "resetting: re-opening the driver")
            if m is Mode.STOPPED:
                return self.latched_verdict()
            return Verdict(False, f"nothing to reset (mode {m})", "not_faulted")
        return Verdict(False, f"unknown command {cmd[:40]!r}; one of {', '.join(COMMANDS)}",
                       "unknown_command")

    def job_verdict(self, kind: str) -> Verdict:
        """Whether the driver's procedure ``kind`` (``home``, ``jog``) may start now: from
        idle or arrived (not while moving: stop or hold first; not while the stop latch
        holds: arm first)."""
        m = self.mode
        if m is Mode.STARTING:
            return Verdict(False, "the daemon is starting", "not_ready")
        if m is Mode.FAULT:
            return Verdict(False, f"in fault ({self.fault_kind}): send reset first", "fault")
        if m in JOB_MODES:
            return Verdict(False, f"{m.value}: wait for it to end, or send stop", "busy")
        if m is Mode.MOVING:
            return Verdict(False, "moving to a goal: send stop or hold first", "busy")
        if self.latched:
            return self.latched_verdict()
        return Verdict(True, "ok")

    def start_job(self, t: float, kind: str) -> Transition:
        """The driver's procedure ``kind`` started (after :meth:`job_verdict`)."""
        return self._go(t, JOBS[kind], kind)

    def job_done(self, t: float, cause: str) -> Transition:
        """The procedure ended well: hold position."""
        if self.mode not in JOB_MODES:
            raise RuntimeError(f"job_done() in mode {self.mode}")
        return self._go(t, Mode.IDLE, cause)

    def recovered(self, t: float) -> Transition:
        """The driver is back after a reset: hold position (``stopped`` if a stop latched:
        outputs zero until ``arm``)."""
        if self.mode is not Mode.FAULT:
            raise RuntimeError(f"recovered() in mode {self.mode}")
        self.fault_kind = None
        return self._go(t, Mode.STOPPED if self.latched else Mode.IDLE, "reset")
