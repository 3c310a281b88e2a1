"""The fixed-rate control loop: read → estimate → reference → solve → write → publish → log.

The loop thread wakes on absolute deadlines ``origin + k·step`` (never "now + step", which
drifts by every cycle's lateness) and each cycle (:meth:`ControlLoop.run_cycle`) runs
its phases in order, one method each:

1. read the encoders (``driver.read``),
2. serve the requests other threads have posted (commands, an accepted plan, a new field;
   the handlers are in :mod:`shovel.daemon.requests`),
3. update: step the controller with the counts and the *true* elapsed time since the last
   reading (estimate, reference, solve: the controller times those phases itself),
4. write the input (or zeros when the lifecycle says so),
5. publish the state (a non-blocking put),
6. log: hand the cycle's records to the logger (a non-blocking queue put),

then pings the systemd watchdog while healthy. Each phase is timed into the state
(``timing``) and the ``/timing`` log topic.

Overrun policy — *run late at once, stay on the grid, skip what is lost*
    When a cycle ends after the next deadline, the next cycle starts at once (late) and
    the deadlines after it stay on the original grid; if whole periods went by, their
    slots are skipped, not run back to back. Overruns (cycles that ended past the next
    deadline) and skipped slots are counted and reported in every state. Why: the plant
    runs on regardless, so a burst of catch-up cycles would only apply inputs for
    near-zero intervals (useless to a model predictive controller whose model is
    discretized at the step); re-anchoring the grid at the late cycle would shift every
    later sample and drift against the wall clock. Running the late cycle at once keeps
    the delay of the correction as small as it can be, and handing the controller the
    measured ``dt`` keeps its estimator right across the longer interval.
"""

from __future__ import annotations

import itertools
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shovel.daemon.jsonio import encode as _encode
from shovel.daemon.lifecycle import Action, Lifecycle, Mode, Verdict
from shovel.daemon.requests import job_phase, job_write, serve_requests


@dataclass
class Scheduler:
    """Absolute deadlines ``origin + k·step`` and the overrun policy (module docstring)."""

    step: float
    origin: float
    slot: int = 0          # index of the current cycle's slot
    overruns: int = 0      # cycles that ended after the next slot's deadline
    missed: int = 0        # slots skipped entirely

    def deadline(self, slot: int | None = None) -> float:
        return self.origin + (self.slot if slot is None else slot) * self.step

    def next_slot(self, now: float) -> float:
        """After a cycle that ended at ``now``: move to the next slot, return its deadline.

        If ``now`` is past the next deadline the cycle overran: the next cycle runs at
        once in the latest slot already begun; the slots before it are skipped.
        """
        nxt = self.slot + 1
        if now > self.deadline(nxt):
            self.overruns += 1
            latest = int(math.floor((now - self.origin) / self.step))
            if latest > nxt:
                self.missed += latest - nxt
                nxt = latest
        self.slot = nxt
        return self.deadline(nxt)


@dataclass
class ProgressWatch:
    """A move that stops getting closer to its goal along its route is a fault.

    The remaining route length — from the position to the end of the controller's current
    leg, then along the route's later legs — must shrink by ``tolerance`` (field units)
    at least every ``timeout`` seconds while ``moving``; a controller that livelocks (it
    solves, it commands, the rig goes nowhere) or an axis stuck below the driver's stall
    threshold would otherwise leave the rig ``moving`` for ever. ``timeout`` 0 disables it.
    """

    timeout: float
    tolerance: float
    route: np.ndarray | None = None
    tail: np.ndarray | None = None      # route length from each vertex to the end
    best: float = math.inf
    since: float = 0.0

    def start(self, waypoints: Any, t: float) -> None:
        w = np.asarray(waypoints, dtype=float)
        seg = np.linalg.norm(np.diff(w, axis=0), axis=1)
        self.route = w
        self.tail = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
        self.best, self.since = math.inf, t

    def remaining(self, p: np.ndarray, leg: int) -> float:
        k = int(np.clip(leg, 0, len(self.route) - 2)) + 1 if len(self.route) > 1 else 0
        return float(np.linalg.norm(p - self.route[k]) + self.tail[k])

    def check(self, t: float, p: np.ndarray, leg: int) -> str | None:
        """None while the move progresses; else why it is a fault."""
        if self.route is None or not self.timeout > 0:
            return None
        left = self.remaining(p, leg)
        if left < self.best - self.tolerance or not math.isfinite(self.best):
            self.best, self.since = left, t
            return None
        if t - self.since > self.timeout:
            return (f"no progress along the route for {t - self.since:.1f} s: "
                    f"{left:.4g} left, {self.best:.4g} at best")
        return None


def sleep_until(deadline: float, clock: Callable[[], float] = time.monotonic) -> float:
    """Sleep until ``deadline`` on ``clock`` and return the wake-up time."""
    while True:
        now = clock()
        remaining = deadline - now
        if remaining <= 0:
            return now
        time.sleep(remaining)


_request_ids = itertools.count(1)


@dataclass
class LoopRequest:
    """A request posted to the loop by another thread; the loop answers within a cycle.

    A request is either served or cancelled, never both: the loop :meth:`take` s it
    before its handler runs, the poster :meth:`cancel` s it when it gives up waiting, and
    whichever comes first wins (under the request's own lock). A cancelled request is
    dropped unserved; a taken one is waited for, whatever the poster's timeout, so the
    reply tells what the loop did.
    """

    kind: str
    args: dict = field(default_factory=dict)
    done: threading.Event = field(default_factory=threading.Event)
    result: Any = None
    id: int = field(default_factory=lambda: next(_request_ids))
    state: str = "queued"            # queued | taken | cancelled
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def take(self) -> bool:
        """The loop is about to serve it: True unless it was cancelled."""
        with self._lock:
            if self.state != "queued":
                return False
            self.state = "taken"
            return True

    def cancel(self) -> bool:
        """The poster gives up: True if the loop had not taken it (it never will)."""
        with self._lock:
            if self.state != "queued":
                return False
            self.state = "cancelled"
            return True

    def answer(self, result: Any) -> None:
        self.result = result
        self.done.set()


@dataclass
class Cycle:
    """What one cycle has found and decided, handed from phase to phase."""

    woke: float                              # the cycle's time (its wake-up)
    dt: float                                # seconds since the last reading
    inputs: dict[str, float]                 # the commands (zeros unless the controller ran)
    timing: dict[str, float] = field(default_factory=dict)   # ms per phase
    fault: tuple[str, str] | None = None     # (kind, message) the read found
    step: Any = None                         # the controller's ControlStep, if it ran
    written: bool = False                    # the driver took this cycle's write
    state: dict = field(default_factory=dict)
    payload: bytes = b""                     # the state, encoded
    t_ns: int = 0                            # log time of the cycle's records


def _update_times(step: Any, update_ms: float) -> dict[str, float]:
    """The update phase's time split into the controller's own estimate and solve times
    and the rest (the reference and the loop's bookkeeping)."""
    est = float(getattr(step, "estimate_ms", 0.0) or 0.0) if step else 0.0
    sol = float(getattr(step, "solve_ms", 0.0) or 0.0) if step else 0.0
    return {"estimate": est, "reference": max(0.0, update_ms - est - sol), "solve": sol}


def _ms(seconds: float) -> float:
    return seconds * 1000.0


class Percentiles:
    """A window of the last ``n`` values with cheap percentiles (for STATUS lines)."""

    def __init__(self, n: int = 2000) -> None:
        self.values: deque[float] = deque(maxlen=n)

    def add(self, v: float) -> None:
        self.values.append(v)

    def p(self, q: float) -> float:
        if not self.values:
            return float("nan")
        return float(np.percentile(np.fromiter(self.values, float), q))


class ControlLoop:
    """The loop, its lifecycle and its per-cycle record.

    Parameters
    ----------
    cfg
        The rig configuration (step, plane axes, axis ranges).
    driver
        An opened-on-:meth:`start` :class:`~shovel.drivers.base.Driver`.
    controller
        A :class:`~shovel.planning.control.controller.PlaneController`-like object: ``set_plan``,
        ``hold``, ``reset``, ``step(counts, dt) -> ControlStep`` and ``limit_solver(max_iter)``
        (fault injection; may raise :class:`~shovel.config.errors.Unsupported`).
    lifecycle
        The state machine (tolerance, settle time).
    publish_state, publish_fault
        ``bytes -> bool``, non-blocking (the bus); None to skip.
    log
        ``(topic, message, log_time_ns) -> bool``, non-blocking (the MCAP logger).
    notifier
        An :class:`~shovel.daemon.sdnotify.Notifier` (READY, WATCHDOG, STATUS).
    range_slack
        Counts beyond an axis's end stops that a reading may show before it is a fault.
    healthy
        Extra health check for the watchdog (e.g. the logger thread is alive).
    log_failure, reopen_log
        ``() -> reason | None``: why the log is not being written (a fault: the rig does
        not move unrecorded); ``() -> bool``: start a new log file (``reset`` calls it).
    log_lag
        ``() -> seconds`` the log writer is behind, published in the state (``log_lag_ms``).
    max_fallback_cycles
        Consecutive cycles the controller may run on its fallback (the solver failed; it
        brakes along its last good input sequence) before that is a ``solver_failed``
        fault.
    progress_timeout
        Seconds a move may go without getting closer to its goal along the route before
        that is a ``no_progress`` fault (:class:`ProgressWatch`; 0 disables).
    max_late_steps
        A cycle that starts more than this many steps after the slot that follows the
        previous cycle's (the process was frozen, a phase blocked) is the fault
        ``loop_stalled``: the last command must not stay applied across a stall.
    """

    def __init__(self, cfg, driver, controller, lifecycle: Lifecycle | None = None, *,
                 publish_state: Callable[[bytes], bool] | None = None,
                 publish_fault: Callable[[bytes], bool] | None = None,
                 log: Callable[..., bool] | None = None, notifier=None,
                 range_slack: int = 200, healthy: Callable[[], bool] | None = None,
                 status_interval: float = 1.0, clock: Callable[[], float] = time.monotonic,
                 max_overrun_streak: int = 10,
                 log_failure: Callable[[], str | None] | None = None,
                 reopen_log: Callable[[], bool] | None = None,
                 max_fallback_cycles: int = 10, progress_timeout: float = 10.0,
                 log_lag: Callable[[], float] | None = None,
                 max_late_steps: float = 10.0) -> None:
        self.cfg = cfg
        self.step = float(cfg.step)
        self.driver = driver
        self.controller = controller
        self.lifecycle = lifecycle or Lifecycle()
        self.publish_state = publish_state
        self.publish_fault = publish_fault
        self.log = log
        self.notifier = notifier
        self.healthy_check = healthy
        self.log_failure = log_failure
        self.reopen_log = reopen_log
        self.log_lag = log_lag
        self.clock = clock
        self.status_interval = status_interval
        self.max_overrun_streak = max_overrun_streak
        self.max_fallback_cycles = int(max_fallback_cycles)
        self.max_late_steps = float(max_late_steps)
        # goals that arrived (bus time, time.monotonic_ns) before this are cancelled: the
        # last stop or fault, and why (daemon/requests.py)
        self.cancel_before_ns = 0
        self.cancel_why: tuple[str, str] = ("stopped", "stop")
        self.progress = ProgressWatch(float(progress_timeout), self.lifecycle.tolerance)
        self._fallback_streak = 0
        self._starved: int | None = None   # injected solver failure: the cycle it ends
        self.axes = tuple(driver.axes) if driver.axes else tuple(cfg.axes)
        self.plane_axes = tuple(cfg.plane)
        self._scale = np.array([cfg.axes[a].units_per_count for a in self.plane_axes])
        self._plane_zero = np.array([cfg.axes[a].zero_counts for a in self.plane_axes])
        self._lo = {a: cfg.axes[a].counts_min - range_slack for a in self.axes if a in cfg.axes}
        self._hi = {a: cfg.axes[a].counts_max + range_slack for a in self.axes if a in cfg.axes}
        self.inbox: queue.SimpleQueue[LoopRequest] = queue.SimpleQueue()
        self.cycle = 0
        self.scheduler: Scheduler | None = None
        self.counts: dict[str, int] = {}
        self.plane = np.zeros(len(self.plane_axes))
        self.hold_point: np.ndarray | None = None
        self.goal: dict | None = None
        self.job = None                    # the driver's homing or jog in progress
        self.job_state: dict | None = None  # its progress (the state's "job"), kept after it
        self.field = None                  # the one active field (requests.install_field)
        self.field_version = 0             # +1 at each change
        self.field_id: dict | None = None  # its name, digest and version, in every state
        self.faults = 0
        self.lateness = Percentiles()
        self.compute = Percentiles()
        self.running = False
        self._stop = threading.Event()
        self._last_read_t: float | None = None
        self._last_status = -1e9
        self._overrun_streak = 0
        self._zero = {a: 0.0 for a in self.axes}
        self._last_step = None
        self._prev_tail = {"publish": 0.0, "log": 0.0, "compute": 0.0}
        self._started: float | None = None   # when start() went idle (the state's since_start)

    # -- other threads' side ----------------------------------------------------------
    def request(self, kind: str, timeout: float = 2.0, **args: Any) -> Any:
        """Post a request and wait for the loop's answer (a :class:`Verdict` or a value).

        Not taken by the loop within ``timeout``: cancelled (the loop will never serve
        it) and refused with ``timeout``. Taken: the loop's own answer, however late."""
        req = LoopRequest(kind, args)
        self.inbox.put(req)
        if req.done.wait(timeout):
            return req.result
        if req.cancel():
            return Verdict(False, f"the loop did not answer within {timeout:g} s: request "
                           f"{req.id} ({kind}) cancelled, not carried out", "timeout")
        while not req.done.wait(0.5):   # the loop is serving it: its answer is the truth
            if not self.running and not req.done.is_set():
                return Verdict(False, f"the loop ended while serving request {req.id} "
                               f"({kind})", "not_running")
        return req.result

    def stop(self) -> None:
        """Ask the loop to finish after the current cycle (signal handlers call this)."""
        self._stop.set()

    @property
    def mode(self) -> Mode:
        return self.lifecycle.mode

    # -- start-up ---------------------------------------------------------------------
    def start(self) -> None:
        """Open the driver, take the first reading, hold there, and go ``idle``."""
        self.driver.open()
        reading = self.driver.read()
        self._take_reading(reading)
        counts = dict(reading.counts)
        # warm-up: the controller's first steps build its solver and caches and import
        # what a late cycle needs (tens to hundreds of ms); do them here, outputs
        # unwritten, so the first real cycles do not overrun
        for dt in (self.step, 1.5 * self.step):
            self.controller.reset(counts)
            self._hold_at(self._measured_plane())
            try:
                self.controller.step(counts, dt)
            except Exception:
                break  # a controller that cannot step faults in the first cycle, with why
        self.controller.reset(counts)
        self._hold_at(self._measured_plane())
        t = self.clock()
        self._started = t
        self.lifecycle.homed = self.driver.homed
        self.lifecycle.ready(t)
        if self.notifier is not None:
            self.notifier.ready(self.status_line())

    # -- the loop ---------------------------------------------------------------------
    def run(self, duration: float | None = None, max_cycles: int | None = None) -> None:
        """Run cycles until :meth:`stop`, ``duration`` seconds or ``max_cycles``."""
        self.running = True
        start = self.clock()
        self.scheduler = Scheduler(self.step, start)
        deadline = expected = start
        try:
            while not self._stop.is_set():
                woke = sleep_until(deadline, self.clock)
                if self._stop.is_set():
                    break
                self.run_cycle(woke, woke - deadline, woke - expected)
                if max_cycles is not None and self.cycle >= max_cycles:
                    break
                end = self.clock()
                if duration is not None and end - start >= duration:
                    break
                before = self.scheduler.overruns
                expected = self.scheduler.deadline(self.scheduler.slot + 1)
                deadline = self.scheduler.next_slot(end)
                self._overrun_streak = self._overrun_streak + 1 \
                    if self.scheduler.overruns > before else 0
        finally:
            self.running = False

    def run_cycle(self, woke: float, lateness: float, stall: float | None = None) -> None:
        """One cycle (public so tests can drive it on a stepped clock): read, serve
        requests, update, write, publish, log, each timed into ``timing`` (ms).

        ``stall`` is how late the cycle starts after the slot that follows the previous
        cycle's (``lateness`` is after its own slot, which skips the slots lost to an
        overrun); more than ``max_late_steps`` steps is the fault ``loop_stalled``."""
        c0 = self.clock()
        cy = Cycle(woke, self.step, self._zero)
        self._read(cy)
        late = lateness if stall is None else max(lateness, stall)
        if late > self.max_late_steps * self.step and self.cycle > 0 and \
                self.lifecycle.mode is not Mode.FAULT:
            cy.fault = ("loop_stalled", f"the cycle started {late:.3f} s late "
                        f"({late / self.step:.1f} steps, more than [daemon] max_late_steps "
                        f"{self.max_late_steps:g}): the last command was applied that long")
        t1 = self.clock()
        cy.timing["read"] = _ms(t1 - c0)
        self._serve_requests(cy)
        t2 = self.clock()
        cy.timing["requests"] = _ms(t2 - t1)
        if t2 - c0 > self.max_late_steps * self.step and self.lifecycle.mode is not Mode.FAULT:
            # a phase blocked (a request's handler): the reading is that old now, and a
            # command computed from it must not be written
            self._fault(woke, "loop_stalled", f"the cycle's read and requests took "
                        f"{t2 - c0:.3f} s ({(t2 - c0) / self.step:.1f} steps, more than "
                        f"[daemon] max_late_steps {self.max_late_steps:g})")
        self._update(cy)
        t3 = self.clock()
        cy.timing.update(_update_times(cy.step, _ms(t3 - t2)))
        self._write(cy)
        t4 = self.clock()
        cy.timing["write"] = _ms(t4 - t3)
        self._track_goal(cy)          # timed with the publish, as it always was
        self._publish(cy, lateness)
        t5 = self.clock()
        cy.timing["publish"] = _ms(t5 - t4)
        self._log_cycle(cy)
        t6 = self.clock()
        cy.timing["log"] = _ms(t6 - t5)
        self._log_timing(cy, lateness, t6 - c0)
        self._notify(t6)
        self.cycle += 1

    # -- the phases of a cycle ---------------------------------------------------------
    def _read(self, cy: Cycle) -> None:
        """Read the encoders (no I/O at all in fault: the link may be gone). A failed
        read, a reading outside the travel, an unhealthy driver or a log not being
        written is the cycle's fault (entered after the requests). While the driver
        homes or jogs, a step of that instead (:func:`~shovel.daemon.requests.job_phase`)."""
        if job_phase(self, cy):
            return
        if self.lifecycle.mode is Mode.FAULT:
            return
        try:
            reading = self.driver.read()
        except Exception as e:  # DriverFault, or any failure of the link
            cy.fault = (getattr(e, "code", type(e).__name__), str(e))
        else:
            cy.dt = self._take_reading(reading)
            cy.fault = self._check_reading()
        if cy.fault is None and self.log_failure is not None:
            why = self.log_failure()
            if why:
                cy.fault = ("log_failed", why)

    def _serve_requests(self, cy: Cycle) -> None:
        """Serve the requests other threads posted (:mod:`shovel.daemon.requests`), then
        enter the fault the read found, if any."""
        serve_requests(self, cy.woke)
        if cy.fault is not None:
            self._fault(cy.woke, *cy.fault)

    def _update(self, cy: Cycle) -> None:
        """Step the controller (estimate, reference, solve) with the counts and the true
        ``dt``, unless the lifecycle zeroes the outputs. A controller error, a non-finite
        input or more than ``max_fallback_cycles`` on the fallback is a fault."""
        if self._starved is not None and self.cycle >= self._starved:
            self.controller.limit_solver(None)      # the injected solver failure is over
            self._starved = None
        if self.lifecycle.action is Action.ZERO:
            return
        try:
            step = self.controller.step(dict(self.counts), cy.dt)
            inputs = {a: float(step.inputs.get(a, 0.0)) for a in self.axes}
            if not all(math.isfinite(u) for u in inputs.values()):
                raise FloatingPointError(f"non-finite input {inputs}")
            self.plane = np.asarray(step.plane, dtype=float)
            self._last_step = step
        except Exception as e:
            self._fault(cy.woke, "controller_error", f"{type(e).__name__}: {e}")
            return
        cy.step, cy.inputs = step, inputs
        self._fallback_streak = self._fallback_streak + 1 \
            if getattr(step, "fallback", False) else 0
        if self._fallback_streak > self.max_fallback_cycles:
            cy.inputs = self._zero
            self._fault(cy.woke, "solver_failed",
                        f"no solution for {self._fallback_streak} cycles in a row "
                        f"({getattr(step, 'detail', '') or 'fallback'})")
            self._fallback_streak = 0

    def _write(self, cy: Cycle) -> None:
        """Write the inputs, or zeros while the lifecycle says so (nothing at all in
        fault, nothing while the driver homes or jogs); a failed write is a fault."""
        if job_write(self, cy):
            return
        lc = self.lifecycle
        if lc.mode is not Mode.FAULT:
            try:
                self.driver.write(cy.inputs if lc.outputs_enabled else self._zero)
                cy.written = True
            except Exception as e:
                cy.inputs = self._zero
                self._fault(cy.woke, getattr(e, "code", type(e).__name__), str(e))
        if not lc.outputs_enabled:
            cy.inputs = self._zero

    def _track_goal(self, cy: Cycle) -> None:
        """The lifecycle's progress (arrival) on the controller's distance to the route's
        end; a move that stops getting closer (:class:`ProgressWatch`) is a fault."""
        step, lc = cy.step, self.lifecycle
        if step is not None and lc.mode in (Mode.MOVING, Mode.ARRIVED):
            tr = lc.progress(cy.woke, float(step.arrived_distance))
            if tr is not None:
                self._on_transition(tr)
        if step is not None and lc.mode is Mode.MOVING:
            why = self.progress.check(cy.woke, self.plane, int(getattr(step, "leg", 0)))
            if why is not None:
                cy.inputs = self._zero
                self._fault(cy.woke, "no_progress", why)

    def _publish(self, cy: Cycle, lateness: float) -> None:
        """Publish the state (a non-blocking put on the bus)."""
        cy.state = self._state(cy.woke, cy.inputs, cy.step, cy.timing, lateness)
        cy.payload = _encode(cy.state)
        if self.publish_state is not None:
            self.publish_state(cy.payload)

    def _log_cycle(self, cy: Cycle) -> None:
        """Hand the state and the command to the logger (non-blocking queue puts)."""
        if self.log is None:
            return
        step = cy.step
        cy.t_ns = time.time_ns()
        self.log("/state", cy.payload, cy.t_ns)
        self.log("/command", {"t": cy.state["t"], "cycle": self.cycle, "inputs": cy.inputs,
                              "status": getattr(step, "status", self.lifecycle.action.value),
                              "fallback": bool(getattr(step, "fallback", False)),
                              "slack_active": bool(getattr(step, "slack_active", False)),
                              "written": cy.written}, cy.t_ns)

    def _log_timing(self, cy: Cycle, lateness: float, compute: float) -> None:
        """After the cycle: its lateness and compute time into the percentiles, its
        publish/log/compute times for the next state, and the ``/timing`` record."""
        timing = cy.timing
        self._prev_tail = {"publish": timing["publish"], "log": timing["log"],
                           "compute": _ms(compute)}
        self.lateness.add(_ms(lateness))
        self.compute.add(_ms(compute))
        if self.log is not None:
            sch = self.scheduler
            self.log("/timing", {"t": cy.state["t"], "cycle": self.cycle, "dt": cy.dt,
                                 "lateness_ms": _ms(lateness), "compute_ms": _ms(compute),
                                 "phases": timing, "overruns": sch.overruns if sch else 0,
                                 "missed": sch.missed if sch else 0}, cy.t_ns)

    # -- pieces of a cycle -------------------------------------------------------------
    def _take_reading(self, reading) -> float:
        self.counts = {a: int(v) for a, v in reading.counts.items()}
        t = float(reading.t)
        dt = self.step if self._last_read_t is None else t - self._last_read_t
        self._last_read_t = t
        if not dt > 0:
            dt = self.step
        return dt

    def _measured_plane(self) -> np.ndarray:
        counts = np.array([self.counts[a] for a in self.plane_axes], dtype=float)
        return (counts - self._plane_zero) * self._scale

    def _check_reading(self) -> tuple[str, str] | None:
        for a, v in self.counts.items():
            lo, hi = self._lo.get(a), self._hi.get(a)
            if lo is not None and not lo <= v <= hi:
                return ("out_of_range", f"axis {a} reads {v} counts, outside its travel "
                        f"[{lo}, {hi}] (end stops and slack)")
        try:
            h = self.driver.health()
        except Exception as e:
            return ("health_error", f"{type(e).__name__}: {e}")
        if not h.ok:
            return (h.fault or "driver_unhealthy", f"driver reports {h.fault or 'not ok'}")
        return None

    def _hold_at(self, point: np.ndarray) -> None:
        self.hold_point = np.asarray(point, dtype=float).copy()
        self.controller.hold(self.hold_point.copy())

    def _fault(self, t: float, kind: str, message: str) -> None:
        lc = self.lifecycle
        before = lc.mode
        tr = lc.fault(t, kind)
        if tr is None:
            return
        self.cancel_before_ns, self.cancel_why = time.monotonic_ns(), ("cancelled",
                                                                       f"fault {kind}")
        try:
            self.driver.stop()
        except Exception:
            pass  # a driver that faulted has zeroed its outputs already (Driver contract)
        self.faults += 1
        if self.goal is not None and self.goal.get("status") in ("moving", "planning"):
            self.goal["status"] = "fault"
        record = {"t": t, "cycle": self.cycle, "kind": kind, "message": message,
                  "mode": before.value, "axes": dict(self.counts),
                  "plane": self.plane.tolist()}
        payload = _encode(record)
        if self.publish_fault is not None:
            self.publish_fault(payload)
        if self.log is not None:
            self.log("/fault", payload, time.time_ns())

    def _on_transition(self, tr) -> None:
        if tr.new is Mode.ARRIVED and self.goal is not None:
            self.goal["status"] = "arrived"
            target = np.asarray(self.goal["target"], dtype=float)
            self._hold_at(target)
            if self.log is not None:
                self.log("/goal", {"id": self.goal["id"], "event": "arrived",
                                   "target": self.goal["target"],
                                   "plane": self.plane.tolist(), "cycle": self.cycle},
                         time.time_ns())

    def _state(self, t: float, inputs: dict, step, timing: dict, lateness: float) -> dict:
        sch = self.scheduler
        if step is None:
            self.plane = self._measured_plane() if self.counts else self.plane
            reference: list = []
        else:
            reference = np.asarray(step.reference, dtype=float).tolist()
        # a message cannot carry its own send time: publish/log/compute are the last cycle's
        timing = dict(timing, lateness=_ms(lateness), **self._prev_tail)
        predicted = getattr(step, "predicted", None)
        goal = self._goal_state(t)
        return {"t": t, "cycle": self.cycle, "mode": self.lifecycle.mode.value,
                "plane": self.plane.tolist(), "axes": dict(self.counts),
                "reference": reference, "inputs": inputs, "timing": timing,
                "overruns": sch.overruns if sch else 0, "missed": sch.missed if sch else 0,
                "status": getattr(step, "status", self.lifecycle.action.value),
                "goal": goal,
                # the active field: its name, digest and version (requests.install_field)
                "field": self.field_id if self.field_id is not None else
                ({"name": self.field.name} if self.field is not None else None),
                "predicted": [] if predicted is None else np.asarray(predicted).tolist(),
                "since_start": t - self._started if self._started is not None else 0.0,
                "hold": self.hold_point.tolist() if self.hold_point is not None else None,
                "faults": self.faults, "fault": self.lifecycle.fault_kind,
                "homed": self.lifecycle.homed, "job": self.job_state,
                "log_lag_ms": _ms(self.log_lag()) if self.log_lag is not None else None}

    def _goal_state(self, t: float) -> dict | None:
        """The goal as the state shows it: with ``elapsed`` (s since it was accepted) and
        ``remaining`` (the route length still to go: to the end of the current leg, then
        along the later legs; :meth:`ProgressWatch.remaining`)."""
        if self.goal is None:
            return None
        g = dict(self.goal)
        if "started" in g:
            g["elapsed"] = t - g["started"]
        if self.progress.route is not None and g.get("status") != "arrived":
            g["remaining"] = self.progress.remaining(
                self.plane, int(getattr(self._last_step, "leg", 0) or 0))
        elif g.get("status") == "arrived":
            g["remaining"] = 0.0
        return g

    def healthy(self) -> bool:
        if self._overrun_streak >= self.max_overrun_streak:
            return False
        return self.healthy_check() if self.healthy_check is not None else True

    def status_line(self) -> str:
        sch = self.scheduler
        return (f"mode={self.lifecycle.mode.value} cycles={self.cycle} "
                f"overruns={sch.overruns if sch else 0} missed={sch.missed if sch else 0} "
                f"faults={self.faults} lateness_p99={self.lateness.p(99):.3f}ms "
                f"compute_p99={self.compute.p(99):.3f}ms")

    def _notify(self, now: float) -> None:
        n = self.notifier
        if n is None or not n.enabled:
            return
        n.watchdog_due(now, self.healthy())
        if now - self._last_status >= self.status_interval:
            self._last_status = now
            n.status(self.status_line())
