"""The driver interface every back end implements, and the safety layer they share.

Report ch. 2 and App. B: the controller never touches I/O. The daemon's loop calls
``read`` → (controller) → ``write`` on a :class:`Driver`. Commands are the normalized
amplifier input per axis in ``[-1, 1]``; readings are encoder counts per axis with the
monotonic time they were taken. A fault always leaves the outputs at zero and raises a
:class:`DriverFault`.

:class:`SafeDriver` is the base of every back end. Its public ``read``/``write``/``stop``
apply the same safety to all of them (docs/reference.md: encoder ranges end-stop to end-stop):

* commands are clamped to ``[-max_command, max_command]`` (``max_command`` <= 1);
* soft end-stops: within ``soft_margin_counts`` of an end of the axis's encoder range, a
  command that drives further into that end is zeroed (one that drives out is kept);
* a reading older than ``max_age_s`` raises :class:`StaleReading`;
* an encoder step between two readings larger than the axis can physically move
  (``jump_speed_factor`` x its configured ``max_velocity`` x the time between the readings,
  plus ``jump_allowance_counts``) raises :class:`EncoderJump`;
* an axis commanded at ``|u| >= stall_command`` in one direction for ``stall_time_s``
  whose counts span no more than ``stall_counts`` raises :class:`AxisStalled`;
* any fault (these, a lost link, garbage on the line, a bad command) zeroes every
  output, latches (``health().ok`` is False, further non-zero writes raise
  :class:`FaultLatched`) until :meth:`SafeDriver.reset` or a fresh ``open``.

Back ends implement ``_open``, ``_read``, ``_write``, ``_stop``, ``_close`` (and may
override ``_now`` for a simulated clock and ``_detail`` for their health figures). A back
end that can home or jog its axes gives the procedure as a generator (``_home_steps``,
``_jog_steps``): each ``next`` does a bounded amount of I/O and yields its progress, so the
daemon's loop runs it one step a cycle on its own thread (:class:`DriverJob`) and the line
never has two users.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Generator, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from shovel.config.errors import (
    AxisStalled,
    DriverFault,
    EncoderJump,
    FaultLatched,
    InvalidCommand,
    InvalidConfig,
    LinkLost,
    MovedAfterStop,
    NotOpen,
    ProtocolError,
    StaleReading,
    Unsupported,
)
from shovel.config.settings import SafetyConfig
from shovel.config.validate import read_table

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig


@dataclass(frozen=True)
class Reading:
    """Encoder counts per axis, read at monotonic time ``t`` (seconds)."""

    t: float
    counts: Mapping[str, int]


@dataclass
class Health:
    """What a driver knows about itself; ``ok`` is False after a fault until reset."""

    ok: bool = True
    fault: str | None = None
    detail: dict = field(default_factory=dict)


class Driver(ABC):
    """The interface the daemon and the controller code against.

    Every back end has ``open``, ``read``, ``write``, ``stop``, ``close`` and ``health``.
    The optional capabilities have a default here, so callers use them without probing:

    * :meth:`reset` — clear a latched fault; by default a fresh ``open`` and ``read``.
    * a stepped clock — :attr:`stepped` is True when time passes only in :meth:`advance`
      (a simulation); by default False, and :meth:`advance` raises :class:`Unsupported`.
    * fault injection — :attr:`injectable` names the faults :meth:`inject` can cause;
      by default none, and :meth:`inject` / :meth:`clear_faults` raise
      :class:`Unsupported` (:meth:`injected` lists nothing).
    * homing — :attr:`homed` says whether the counts mean positions (by default True:
      absolute encoders need no homing); :meth:`home` starts the homing procedure as a
      :class:`DriverJob`; by default it raises :class:`Unsupported`.
    * jogging — :meth:`jog` drives one axis by hand (bounded in distance and time) as a
      :class:`DriverJob`; by default it raises :class:`Unsupported`.
    * watching a stopped rig — :meth:`watch`, called while the outputs are held at zero
      (a stop, a fault), returns a new fault if the rig moves after a stop; by default it
      checks nothing and returns None.
    """

    #: the back end's registry name (``loopback``, ``serial``, ``can``), for health and logs
    kind: str = "driver"

    #: the axes this driver reads and writes, in order
    axes: tuple[str, ...] = ()

    #: the faults :meth:`inject` can cause (empty: this back end has no fault injection)
    injectable: tuple[str, ...] = ()

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def read(self) -> Reading: ...

    @abstractmethod
    def write(self, commands: Mapping[str, float]) -> dict[str, float]:
        """Apply ``commands`` (axis → u in [-1, 1]; missing axes get 0); return the commands
        actually applied, one per axis (after clamping and the soft end-stops)."""

    @abstractmethod
    def stop(self) -> None:
        """Zero every output (the safe state)."""

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def health(self) -> Health: ...

    def min_step(self) -> float:
        """The shortest loop step (s) this back end sustains for its axes (0: no limit)."""
        return 0.0

    def reset(self) -> Reading:
        """Clear a latched fault and return a fresh reading.

        Default: close (best effort), open again and read; a fault that persists raises.
        """
        try:
            self.close()
        except Exception:  # noqa: BLE001 - the link may be what failed; open decides
            pass
        self.open()
        return self.read()

    # -- optional: a stepped clock (simulation) ---------------------------------------
    @property
    def stepped(self) -> bool:
        """True if time passes only in :meth:`advance` (a simulated clock)."""
        return False

    def advance(self, dt: float) -> None:
        """Stepped clock: let ``dt`` seconds of simulated time pass with the held input."""
        raise Unsupported(f"{type(self).__name__}: no stepped clock (it runs on the wall "
                          f"clock)")

    # -- optional: fault injection (simulators, tests) --------------------------------
    def inject(self, fault: str, axis: str | None = None, **params: Any) -> None:
        """Make the (simulated) rig misbehave with ``fault``, one of :attr:`injectable`."""
        raise Unsupported(f"{type(self).__name__}: this driver has no fault injection")

    def clear_faults(self) -> None:
        """Undo every injected fault (a latched fault still needs :meth:`reset`)."""
        raise Unsupported(f"{type(self).__name__}: this driver has no fault injection")

    def injected(self) -> list[str]:
        """The injected faults in force (none without fault injection)."""
        return []

    # -- optional: homing, jogging, watching a stopped rig -----------------------------
    @property
    def homed(self) -> bool:
        """True when the counts mean positions (absolute encoders, or homed since power-on)."""
        return True

    def home(self) -> DriverJob:
        """Start homing every axis; the returned job is stepped once a cycle."""
        raise Unsupported(f"{type(self).__name__}: this driver has no homing (its encoders "
                          f"are absolute)")

    def jog(self, axis: str, counts: int, seconds: float) -> DriverJob:
        """Start driving ``axis`` by hand ``counts`` (signed) within ``seconds``."""
        raise Unsupported(f"{type(self).__name__}: this driver cannot jog")

    def watch(self) -> DriverFault | None:
        """While the outputs are held at zero: a fault of its own (latched) if the rig moves
        after a stop; None otherwise."""
        return None

    def __enter__(self) -> Driver:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop()
        finally:
            self.close()


class DriverJob:
    """A bounded procedure of a driver (homing, a jog), advanced by :meth:`step`.

    The daemon's loop calls :meth:`step` once a cycle instead of ``read``/``write`` while
    the job runs; each step does a bounded amount of I/O and returns the progress (a JSON
    object: ``phase``, ``axis``, ``counts`` read, ...). A failure latches in the driver
    like any fault (its outputs stopped) and is raised from :meth:`step`.
    """

    def __init__(self, driver: SafeDriver, kind: str,
                 steps: Generator[dict, None, dict | None]) -> None:
        self.driver = driver
        self.kind = kind
        self._steps = steps
        self.done = False
        self.cancelled = False
        self.progress: dict = {"phase": "starting"}
        self.t0 = driver._now()

    def step(self) -> dict:
        """Advance by one step; the progress. Raises the :class:`DriverFault` it ends in."""
        if self.done or self.cancelled:
            return self.progress
        d = self.driver
        try:
            self.progress = dict(next(self._steps))
        except StopIteration as e:
            self.done = True
            self.progress = dict(e.value or self.progress, phase="done")
            d._job_finished(self)
        except DriverFault as e:
            self.cancelled = True
            d._job = None
            d._trip(e)
        except Exception as e:  # noqa: BLE001 - any I/O error of a back end is a lost link
            self.cancelled = True
            d._job = None
            d._trip(LinkLost(f"{d.kind} driver: {self.kind} failed: {e}"))
        self.progress["elapsed"] = round(d._now() - self.t0, 3)
        return self.progress

    def cancel(self) -> None:
        """End the job where it is (the driver's stop follows)."""
        if not self.done and not self.cancelled:
            self.cancelled = True
            self._steps.close()


def home_counts(cfg: RigConfig, axis: str, inset: int = 50) -> int:
    """Where homing leaves ``axis``: its ``[axes.NAME] home_counts``, default 0 (where the
    RT100 reference's homing leaves every axis), moved ``inset`` counts inside its ends."""
    ax = cfg.axes[axis]
    target = 0 if ax.home_counts is None else ax.home_counts
    return int(min(ax.counts_max - inset, max(ax.counts_min + inset, target)))


@dataclass(frozen=True)
class AxisLimits:
    """The safety figures of one axis, in counts and counts/s."""

    counts_min: int
    counts_max: int
    max_counts_per_s: float


def axis_limits(cfg: RigConfig, axes: tuple[str, ...], kind: str) -> dict[str, AxisLimits]:
    """The safety figures of ``axes`` from their ``[axes.NAME]`` tables."""
    limits = {}
    for a in axes:
        if a not in cfg.axes:
            raise InvalidConfig(f"{cfg.path}: [driver.{kind}]: driver axis {a!r} has no "
                                f"[axes.{a}] table")
        ax = cfg.axes[a]
        limits[a] = AxisLimits(ax.counts_min, ax.counts_max,
                               ax.max_velocity / ax.units_per_count)
    return limits


def driver_settings(cfg: RigConfig, kind: str, **overrides: Any) -> Any:
    """Back end ``kind``'s settings: ``[driver.KIND]`` over ``[driver]`` (``cfg.driver``),
    then the keyword arguments of the driver (``None``: unset), checked by the same reader
    (:func:`~shovel.config.validate.read_table`)."""
    given = {k: v for k, v in overrides.items() if v is not None}
    return read_table(type(cfg.driver.backend(kind)), given, f"[driver.{kind}]",
                      base=cfg.driver.backend(kind))


class SafeDriver(Driver):
    """A back end with the shared safety layer in its public methods (see the module).

    Parameters
    ----------
    cfg
        The rig configuration (axis ranges and velocity limits).
    axes
        The axes this driver reads and writes.
    kind
        The registry name of the back end (for messages and health).
    safety
        The safety layer's settings (the back end's, from :func:`driver_settings`);
        default ``[driver]``'s.
    """

    def __init__(self, cfg: RigConfig, axes: tuple[str, ...], kind: str,
                 safety: SafetyConfig | None = None) -> None:
        self.cfg = cfg
        self.kind = kind
        self.axes = tuple(axes)
        self.safety = safety if safety is not None else cfg.driver.safety
        self.limits = axis_limits(cfg, self.axes, kind)
        self.is_open = False
        self.outputs: dict[str, float] = {a: 0.0 for a in self.axes}
        self.limited: dict[str, str] = {}          # axis -> "min"/"max" end-stop engaged
        self.last_reading: Reading | None = None
        self._fault: DriverFault | None = None
        self._stall: dict[str, tuple[float, float, int, int]] = {}  # t0, sign, lo, hi
        self.reads = 0
        self.writes = 0
        self.faults = 0
        self._job: DriverJob | None = None
        self._homed = not self._needs_homing()

    # -- the back end's part ----------------------------------------------------------
    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _read(self) -> Reading: ...

    @abstractmethod
    def _write(self, commands: Mapping[str, float]) -> None:
        """Send ``commands`` (already safe: one value per axis, finite, clamped)."""

    @abstractmethod
    def _stop(self) -> None:
        """Zero every output on the hardware."""

    @abstractmethod
    def _close(self) -> None: ...

    def _now(self) -> float:
        """The clock readings are timed by (monotonic seconds)."""
        return time.monotonic()

    def _detail(self) -> dict:
        return {}

    def _needs_homing(self) -> bool:
        """True if the counts mean nothing until :meth:`home` (a counter, not an absolute
        encoder); default False."""
        return False

    def _home_steps(self) -> Generator[dict, None, dict | None]:
        """The homing procedure, one bounded step a ``next``; default: none."""
        raise Unsupported(f"{type(self).__name__}: this driver has no homing")

    def _jog_steps(self, axis: str, counts: int,
                   seconds: float) -> Generator[dict, None, dict | None]:
        """Drive ``axis`` by hand ``counts`` within ``seconds``; default: none."""
        raise Unsupported(f"{type(self).__name__}: this driver cannot jog")

    def _watch(self) -> DriverFault | None:
        """The back end's check that a stopped rig stays at rest; default: none."""
        return None

    # -- the public, safe interface ---------------------------------------------------
    def open(self) -> None:
        """Connect to the hardware (a fresh ``open`` also clears a latched fault)."""
        if self.is_open:
            self.close()
        self._fault = None
        self.last_reading = None
        self._stall.clear()
        try:
            self._open()
        except DriverFault as e:
            self._best_effort_close()
            self._fault = e
            self.faults += 1
            raise
        self.is_open = True
        self.outputs = {a: 0.0 for a in self.axes}

    def read(self) -> Reading:
        """The encoders now; raises a :class:`DriverFault` (outputs zeroed) on a fault."""
        if not self.is_open:
            raise NotOpen(f"{self.kind} driver: read before open")
        try:
            reading = self._read()
            self._check_reading(reading)
        except DriverFault as e:
            self._trip(e)
        except Exception as e:  # noqa: BLE001 - any I/O error of a back end is a lost link
            self._trip(LinkLost(f"{self.kind} driver: read failed: {e}"))
        self.last_reading = reading
        self.reads += 1
        return reading

    def write(self, commands: Mapping[str, float]) -> dict[str, float]:
        """Apply ``commands`` (axis → u in [-1, 1]; missing axes get 0) after the safety
        layer; returns what was applied."""
        if not self.is_open:
            raise NotOpen(f"{self.kind} driver: write before open")
        if self._fault is None and self.last_reading is None:
            self.read()                        # the end-stops need a position (trips itself)
        try:
            safe = self._safe_commands(commands)
            if self._fault is not None:
                # the outputs were zeroed when the fault tripped; leave the hardware alone
                if any(v != 0.0 for v in safe.values()):
                    raise FaultLatched(f"{self.kind} driver: outputs held at zero after "
                                       f"{self._fault.code}: {self._fault.message} "
                                       f"(reset() to resume)")
                return dict(safe)
            safe = self._end_stops(safe)
            self._check_stall(safe)
            self._write(safe)
        except FaultLatched:
            raise
        except DriverFault as e:
            self._trip(e)
        except Exception as e:  # noqa: BLE001
            self._trip(LinkLost(f"{self.kind} driver: write failed: {e}"))
        self.outputs = safe
        self.writes += 1
        return dict(safe)

    def stop(self) -> None:
        """Zero every output (the safe state), ending a running job; a failure to do so is
        a fault."""
        self._cancel_job()
        self.outputs = {a: 0.0 for a in self.axes}
        self._stall.clear()
        if not self.is_open:
            return
        try:
            self._stop()
        except DriverFault as e:
            self._trip(e, stop=False)
        except Exception as e:  # noqa: BLE001
            self._trip(LinkLost(f"{self.kind} driver: stop failed: {e}"), stop=False)

    def reset(self) -> Reading:
        """Clear a latched fault once the hardware reads healthily again."""
        self._fault = None
        self.last_reading = None
        self._stall.clear()
        if not self.is_open:
            self.open()
        return self.read()

    def close(self) -> None:
        self._cancel_job()
        if not self.is_open:
            return
        self.is_open = False
        self.outputs = {a: 0.0 for a in self.axes}
        self._best_effort_close()

    def health(self) -> Health:
        f = self._fault
        detail = {"kind": self.kind, "open": self.is_open, "axes": list(self.axes),
                  "reads": self.reads, "writes": self.writes, "faults": self.faults,
                  "outputs": dict(self.outputs), "end_stops": dict(self.limited),
                  "min_step": self.min_step(), "homed": self._homed,
                  "job": None if self._job is None else self._job.kind}
        if self.last_reading is not None:
            detail["last_reading_age"] = self._now() - self.last_reading.t
        if f is not None:
            detail["message"] = f.message
            if f.axis is not None:
                detail["axis"] = f.axis
        detail.update(self._detail())
        return Health(ok=f is None and self.is_open, fault=f.code if f else None, detail=detail)

    @property
    def fault(self) -> DriverFault | None:
        """The latched fault, if any."""
        return self._fault

    # -- homing, jogging, watching ----------------------------------------------------
    @property
    def homed(self) -> bool:
        return self._homed

    @property
    def job(self) -> DriverJob | None:
        """The homing or jog in progress, if any."""
        return self._job

    def _job_start(self, kind: str) -> None:
        if not self.is_open:
            raise NotOpen(f"{self.kind} driver: {kind} before open")
        if self._fault is not None:
            raise FaultLatched(f"{self.kind} driver: no {kind} in fault ({self._fault.code}: "
                               f"{self._fault.message}); reset() first")
        if self._job is not None:
            raise FaultLatched(f"{self.kind} driver: a {self._job.kind} is in progress")

    def home(self) -> DriverJob:
        """Start homing (:meth:`_home_steps`); step the job once a cycle until ``done``."""
        self._job_start("home")
        self._job = DriverJob(self, "home", self._home_steps())
        return self._job

    def jog(self, axis: str, counts: int, seconds: float) -> DriverJob:
        """Start a jog: ``axis`` driven by hand ``counts`` (signed, at most
        ``jog_max_counts``) within ``seconds`` (at most ``jog_max_time_s``), never past the
        soft end-stops; refused in fault, before homing and while a job runs."""
        self._job_start("jog")
        s = self.safety
        if axis not in self.limits:
            raise InvalidCommand(f"{self.kind} driver: no axis {axis!r} (has "
                                 f"{', '.join(self.axes)})", axis=str(axis))
        if not self._homed:
            raise InvalidCommand(f"{self.kind} driver: not homed: the travel of {axis} is "
                                 f"unknown until home()", axis=axis)
        counts = int(counts)
        if counts == 0 or abs(counts) > s.jog_max_counts:
            raise InvalidCommand(f"{self.kind} driver: a jog is 1 .. {s.jog_max_counts} "
                                 f"counts, got {counts}", axis=axis)
        if not 0 < float(seconds) <= s.jog_max_time_s:
            raise InvalidCommand(f"{self.kind} driver: a jog lasts at most "
                                 f"{s.jog_max_time_s:g} s, got {seconds}", axis=axis)
        here = (self.last_reading or self.read()).counts[axis]
        lim, m = self.limits[axis], s.soft_margin_counts
        end = here + counts
        if not lim.counts_min + m <= end <= lim.counts_max - m:
            raise InvalidCommand(f"{self.kind} driver: a jog of {axis} to {end} counts leaves "
                                 f"its travel [{lim.counts_min + m}, {lim.counts_max - m}] "
                                 f"(soft end-stops)", axis=axis)
        self.outputs = {a: 0.0 for a in self.axes}
        self._job = DriverJob(self, "jog", self._jog_steps(axis, counts, float(seconds)))
        return self._job

    def _job_finished(self, job: DriverJob) -> None:
        """A job ended well: readings start afresh (homing redefined the counts)."""
        self._job = None
        self.last_reading = None
        self._stall.clear()
        if job.kind == "home":
            self._homed = True

    def _cancel_job(self) -> None:
        job, self._job = self._job, None
        if job is not None:
            job.cancel()
            self.last_reading = None
            self._stall.clear()

    def watch(self) -> DriverFault | None:
        """While the outputs are held at zero (a stop, a fault): the back end's check that
        the rig stays at rest (:meth:`_watch`); a new fault it finds is latched and
        returned (once)."""
        if not self.is_open or self._job is not None \
                or any(v != 0.0 for v in self.outputs.values()):
            return None
        try:
            found = self._watch()
        except Exception:  # noqa: BLE001 - a watch never raises; the fault it looks for does
            return None
        if found is None or isinstance(self._fault, MovedAfterStop):
            return None
        self._fault = found
        self.faults += 1
        return found

    # -- the safety layer -------------------------------------------------------------
    def _trip(self, fault: DriverFault, stop: bool = True) -> None:
        """Zero the outputs, end a running job, latch ``fault`` and raise it."""
        self._cancel_job()
        self.outputs = {a: 0.0 for a in self.axes}
        self._stall.clear()
        self.faults += 1
        self._fault = fault
        if stop:
            try:
                self._stop()
            except Exception:  # noqa: BLE001 - the link may be what failed; the fault stands
                pass
        raise fault

    def _best_effort_close(self) -> None:
        try:
            self._stop()
        except Exception:  # noqa: BLE001
            pass
        try:
            self._close()
        except Exception:  # noqa: BLE001
            pass

    def _safe_commands(self, commands: Mapping[str, float]) -> dict[str, float]:
        extra = [a for a in commands if a not in self.outputs]
        if extra:
            raise InvalidCommand(f"{self.kind} driver: no axis {', '.join(map(str, extra))} "
                                 f"(has {', '.join(self.axes)})", axis=str(extra[0]))
        lim = self.safety.max_command
        out = {}
        for a in self.axes:
            v = commands.get(a, 0.0)
            try:
                u = float(v)
            except (TypeError, ValueError):
                raise InvalidCommand(f"{self.kind} driver: command for {a} is not a number: "
                                     f"{v!r}", axis=a) from None
            if not math.isfinite(u):
                raise InvalidCommand(f"{self.kind} driver: command for {a} is {u}", axis=a)
            out[a] = min(lim, max(-lim, u)) + 0.0
        return out

    def _end_stops(self, commands: dict[str, float]) -> dict[str, float]:
        """Zero commands that drive further into an end-stop (positive u = counts up)."""
        counts = self.last_reading.counts if self.last_reading else {}
        m = self.safety.soft_margin_counts
        self.limited = {}
        for a, u in commands.items():
            lim, c = self.limits[a], counts.get(a)
            if c is None:
                continue
            if u > 0 and c >= lim.counts_max - m:
                commands[a] = 0.0
                self.limited[a] = "max"
            elif u < 0 and c <= lim.counts_min + m:
                commands[a] = 0.0
                self.limited[a] = "min"
        return commands

    def _check_reading(self, r: Reading) -> None:
        missing = [a for a in self.axes if a not in r.counts]
        if missing:
            raise ProtocolError(f"{self.kind} driver: reading lacks {', '.join(missing)}")
        age = self._now() - r.t
        if age > self.safety.max_age_s:
            raise StaleReading(f"{self.kind} driver: newest reading is {age * 1e3:.0f} ms old "
                               f"(limit {self.safety.max_age_s * 1e3:.0f} ms)")
        prev = self.last_reading
        if prev is None:
            return
        dt = max(0.0, r.t - prev.t)
        for a in self.axes:
            lim = self.limits[a]
            step = abs(r.counts[a] - prev.counts[a])
            allowed = self.safety.jump_speed_factor * lim.max_counts_per_s * dt \
                + self.safety.jump_allowance_counts
            if step > allowed:
                raise EncoderJump(f"{self.kind} driver: {a} encoder moved {step} counts in "
                                  f"{dt * 1e3:.0f} ms (at most {allowed:.0f} possible)", axis=a)
        self._track_stall(r)

    def _track_stall(self, r: Reading) -> None:
        for a, (t0, sign, lo, hi) in list(self._stall.items()):
            c = r.counts[a]
            lo, hi = min(lo, c), max(hi, c)
            self._stall[a] = (t0, sign, lo, hi)
            if hi - lo > self.safety.stall_counts:
                self._stall[a] = (r.t, sign, c, c)     # it moves: start a fresh window
            elif r.t - t0 >= self.safety.stall_time_s:
                raise AxisStalled(f"{self.kind} driver: {a} commanded at "
                                  f"{self.outputs.get(a, 0.0):+.2f} for {r.t - t0:.2f} s but "
                                  f"moved only {hi - lo} counts", axis=a)

    def _check_stall(self, commands: Mapping[str, float]) -> None:
        if self.safety.stall_time_s <= 0 or self.last_reading is None:
            return
        r = self.last_reading
        for a, u in commands.items():
            sign = math.copysign(1.0, u) if abs(u) >= self.safety.stall_command else 0.0
            cur = self._stall.get(a)
            if sign == 0.0:
                self._stall.pop(a, None)
            elif cur is None or cur[1] != sign:
                c = r.counts[a]
                self._stall[a] = (r.t, sign, c, c)
