"""Every typed failure of shovel, one class per error code.

Every exception the package raises on bad input, an impossible request or a hardware
fault is a :class:`ShovelError` with a stable ``code``. The command line turns it into one
line on stderr (or ``{"ok": false, "error": code, "message": ...}`` with ``--json``) and
exit code 2; the bus into a refused reply ``{"accepted": false, "error": code, ...}``.
Callers catch the base or a branch (``PlanningError``, ``DriverFault``, ...); no class
mixes in a built-in, so ``except OSError`` or ``except ValueError`` never catches one.

The tree (codes in brackets)::

    ShovelError [error]
     ├── InvalidConfig [invalid_config]
     ├── OutputError [output_error]
     ├── Unsupported [unsupported]
     ├── PlanningError
     │    ├── InvalidField [invalid_field]
     │    ├── StartInObstacle [start_in_obstacle]
     │    ├── GoalInObstacle [goal_in_obstacle]
     │    ├── OutOfBounds [out_of_bounds]
     │    ├── NoPath [no_path]
     │    ├── PlannerFailed [planner_failed]
     │    └── PlanningTimeout [planning_timeout]
     ├── StudyError
     │    ├── UnknownStudy [unknown_study]
     │    └── MissingResults [missing_results]
     ├── DriverFault [driver_fault]
     │    ├── NotOpen [driver_not_open]
     │    ├── LinkLost [link_lost]
     │    │    └── HeartbeatLost [heartbeat_lost]
     │    ├── DeviceEmergency [device_emergency]
     │    ├── DeviceRefused [device_refused]
     │    ├── ProtocolError [protocol_error]
     │    ├── StaleReading [stale_reading]
     │    ├── EncoderJump [encoder_jump]
     │    ├── AxisStalled [axis_stalled]
     │    ├── InvalidCommand [invalid_command]
     │    ├── FaultLatched [fault_latched]
     │    ├── StopFailed [stop_failed]
     │    ├── MovedAfterStop [moved_after_stop]
     │    ├── LinkTooSlow [link_too_slow]
     │    └── HomingFailed [homing_failed]
     ├── IdentError
     │    ├── IdentRefused [ident_refused]
     │    ├── IdentAborted [ident_aborted]
     │    ├── FitFailed [fit_failed]
     │    └── InvalidRecord [invalid_record]
     └── DaemonError
          ├── InvalidGoal [invalid_goal]
          ├── StartupFailed [startup_failed]
          ├── LogUnreadable [log_unreadable]
          ├── BusError [bus_error]
          │    ├── ListenFailed [listen_failed]
          │    └── NameTaken [name_taken]
          ├── NoDaemon [no_daemon]
          ├── Rejected [rejected, or the daemon's own code]
          └── WaitFailed [not_arrived, or why]
"""

from __future__ import annotations


class ShovelError(Exception):
    """Base of every expected failure; ``code`` is the machine-readable reason."""

    code = "error"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message

    def to_json(self) -> dict:
        return {"ok": False, "error": self.code, "message": self.message}


# -- configuration and output -------------------------------------------------------------
class InvalidConfig(ShovelError):
    """A configuration or model file (or an option) is malformed or asks for the impossible."""

    code = "invalid_config"


class OutputError(ShovelError):
    """An output file (a plot, a log, a table) cannot be written."""

    code = "output_error"


class Unsupported(ShovelError):
    """An optional capability this back end (or controller) does not have: fault injection,
    a stepped clock, a solver that can be starved (``Driver.inject``, ``Driver.advance``)."""

    code = "unsupported"


# -- coarse planning (report §4, §8) ------------------------------------------------------
class PlanningError(ShovelError):
    """A planning request that cannot be answered with a route."""


class InvalidField(PlanningError):
    """The obstacle field (file or inline object) is malformed."""

    code = "invalid_field"


class StartInObstacle(PlanningError):
    """The start lies in an obstacle's interior (report fig. 4.7)."""

    code = "start_in_obstacle"


class GoalInObstacle(PlanningError):
    """The goal lies in an obstacle's interior."""

    code = "goal_in_obstacle"


class OutOfBounds(PlanningError):
    """The start or the goal lies outside the field's bounds."""

    code = "out_of_bounds"


class NoPath(PlanningError):
    """No collision-free route joins start and goal (with the turning limits, if any)."""

    code = "no_path"


class PlannerFailed(PlanningError):
    """The planner process died or failed in an unexpected way (it is restarted)."""

    code = "planner_failed"


class PlanningTimeout(PlanningError):
    """The coarse planner did not answer within the configured time."""

    code = "planning_timeout"


class RouteTooComplex(PlanningError):
    """A route whose corridors would cost more than ``[limits] max_route_work`` (sampled
    legs x obstacles): refused before that work is spent."""

    code = "route_too_complex"


# -- the offline study (report ch. 7) -----------------------------------------------------
class StudyError(ShovelError):
    """A study request that cannot be carried out."""


class UnknownStudy(StudyError):
    """``shovel study NAME`` with a name that is not one of the report's studies."""

    code = "unknown_study"


class MissingResults(StudyError):
    """``--replot`` without the study's CSV in the output folder."""

    code = "missing_results"


# -- drivers (report ch. 2, App. B) -------------------------------------------------------
class DriverFault(ShovelError):
    """The hardware (or its link) failed; outputs have been zeroed."""

    code = "driver_fault"

    def __init__(self, message: str, axis: str | None = None) -> None:
        super().__init__(message)
        self.axis = axis

    def to_json(self) -> dict:
        d = super().to_json()
        if self.axis is not None:
            d["axis"] = self.axis
        return d


class NotOpen(DriverFault):
    """``read``/``write`` on a driver that is not open."""

    code = "driver_not_open"


class LinkLost(DriverFault):
    """The connection to the hardware is gone (cable, port, bus, silent board)."""

    code = "link_lost"


class HeartbeatLost(LinkLost):
    """A CANopen node's heartbeat stopped, or it reports a state other than OPERATIONAL
    (it rebooted, or its own watchdog took it out of operation)."""

    code = "heartbeat_lost"


class DeviceEmergency(DriverFault):
    """A CANopen node sent an emergency (EMCY) frame: the device reports an error."""

    code = "device_emergency"


class DeviceRefused(DriverFault):
    """A device refused its configuration at start-up (a CANopen SDO abort, or a node that
    is not the device profile expected); it was not started."""

    code = "device_refused"


class ProtocolError(DriverFault):
    """The hardware answered, but not with what the protocol allows (garbage, bad ack)."""

    code = "protocol_error"


class StaleReading(DriverFault):
    """The newest reading is older than the configured age."""

    code = "stale_reading"


class EncoderJump(DriverFault):
    """An encoder moved further between two readings than the axis physically can."""

    code = "encoder_jump"


class AxisStalled(DriverFault):
    """An axis commanded to move did not (a stuck axis, a blown amplifier, a jam)."""

    code = "axis_stalled"


class InvalidCommand(DriverFault):
    """A command that is not a finite number, or for an axis the driver does not have."""

    code = "invalid_command"


class FaultLatched(DriverFault):
    """A write after a fault, before ``reset()``; outputs stay at zero."""

    code = "fault_latched"


class StopFailed(DriverFault):
    """A stop the hardware did not acknowledge, however often it was repeated."""

    code = "stop_failed"


class MovedAfterStop(DriverFault):
    """An axis went on moving after an acknowledged stop (the stop did not take)."""

    code = "moved_after_stop"


class LinkTooSlow(DriverFault):
    """The link, as measured, cannot sustain the loop's step for these axes."""

    code = "link_too_slow"


class HomingFailed(DriverFault):
    """The homing procedure could not finish (an axis never came to rest at its stop)."""

    code = "homing_failed"


# -- identification (report ch. 3) --------------------------------------------------------
class IdentError(ShovelError):
    """An identification experiment or fit that cannot be carried out."""


class IdentRefused(IdentError):
    """The experiment was refused before anything moved (unknown axis, a rate the driver
    cannot sustain, an amplitude that would reach an end-stop, an unstable controller)."""

    code = "ident_refused"


class IdentAborted(IdentError):
    """The experiment stopped part-way (a driver fault, the end-stop guard, a missed
    deadline); the outputs were zeroed. ``record`` holds what was measured until then."""

    code = "ident_aborted"

    def __init__(self, message: str, record: object | None = None) -> None:
        super().__init__(message)
        self.record = record


class FitFailed(IdentError):
    """The measured data do not support a model (too few coherent bins, unstable fit)."""

    code = "fit_failed"


class InvalidRecord(IdentError):
    """A saved experiment record (``.npz``) is missing, malformed or incomplete."""

    code = "invalid_record"


# -- the daemon and its clients -----------------------------------------------------------
class DaemonError(ShovelError):
    """A failure of the daemon or of a client talking to it."""


class InvalidGoal(DaemonError):
    """A goal request whose shape is wrong (not an object, bad target, bad option)."""

    code = "invalid_goal"


class FieldMismatch(DaemonError):
    """A goal that carries a field other than the daemon's active one, without asking to
    replace it (``replace_field``)."""

    code = "field_mismatch"


class StartupFailed(DaemonError):
    """The daemon could not start (driver, log folder, bus)."""

    code = "startup_failed"


class LogUnreadable(DaemonError):
    """An MCAP log file that cannot be opened or holds no readable record."""

    code = "log_unreadable"


class BusError(DaemonError):
    """The Zenoh session could not be opened with the given endpoints."""

    code = "bus_error"


class ListenFailed(BusError):
    """The daemon cannot listen on an endpoint (the port is taken, the address is not the
    machine's, no permission); ``errno`` is the operating system's code when known (systemd
    is told it, ``ERRNO=``)."""

    code = "listen_failed"

    def __init__(self, message: str, errno: int | None = None) -> None:
        super().__init__(message)
        self.errno = errno


class NameTaken(BusError):
    """Another rig is alive under this rig's name where it connects (a fleet's router):
    two rigs under one name would both take the goals and commands meant for one."""

    code = "name_taken"


class NoDaemon(DaemonError):
    """No daemon answered on the bus (not running, wrong --rig or --connect)."""

    code = "no_daemon"


class Rejected(DaemonError):
    """The daemon refused a request; the message is its reason, the code its own."""

    code = "rejected"

    def __init__(self, message: str, code: str | None = None, reply: dict | None = None) -> None:
        super().__init__(message)
        if code:
            self.code = code
        self.reply = reply or {}

    def to_json(self) -> dict:
        return {"ok": False, "error": self.code, "message": self.message, **self.reply}


class WaitFailed(DaemonError):
    """``shovel goal --wait`` saw a fault, a stop or no arrival before its timeout."""

    code = "not_arrived"

    def __init__(self, message: str, code: str = "not_arrived") -> None:
        super().__init__(message)
        self.code = code
