"""The components' settings: one frozen dataclass per table of the rig file.

Each field is declared with its default and its check (:func:`~.validate.setting`) and
documented by the line under it (units, meaning); :func:`~.validate.read_table` reads a
table into its class, refusing an unknown key. Keyword overrides (the command line,
``PlaneController(cfg, horizon=3)``, ``make_driver(cfg, clock="stepped")``) go through
the same reader with ``base=`` the configured settings, so they are checked alike.

=========================  =======================  =========================================
table                      class                    read by
=========================  =======================  =========================================
``[driver]``               :class:`DriverConfig`    drivers/registry.py, drivers/base.py
  its own keys             :class:`SafetyConfig`    drivers/base.py (the shared safety layer)
``[driver.loopback]``      :class:`LoopbackConfig`  drivers/loopback.py
``[driver.serial]``        :class:`SerialConfig`    drivers/rt100_serial.py
``[driver.can]``           :class:`CANConfig`       drivers/can_io.py
``[driver.can.channels]``  :class:`CANChannel`      drivers/can_io.py (one per axis)
``[driver.canopen]``       :class:`CANopenConfig`  drivers/canopen_io.py
  ``.channels``            :class:`CANopenChannel` drivers/canopen_io.py (one per axis)
``[daemon]``               :class:`DaemonConfig`    daemon/daemon.py, daemon/cli/ident.py
``[log]``                  :class:`LogConfig`       daemon/daemon.py (the MCAP logger)
``[bus]``                  :class:`BusConfig`       daemon/daemon.py (Zenoh)
``[viz]``                  :class:`VizConfig`       daemon/viz.py (the Foxglove live view)
``[mpc]``                  :class:`MPCConfig`       planning/control/controller.py, mpc.py
``[ident]``                :class:`IdentSettings`   ident/ (via ``ident_settings``)
``[ident.AXIS]``           :class:`AxisGains`       ident/experiment.py (the controller C)
=========================  =======================  =========================================
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, replace
from typing import TYPE_CHECKING, Any

from shovel.config.errors import InvalidConfig
from shovel.config.validate import (
    as_table,
    boolean,
    choice,
    flat,
    integer,
    integers,
    number,
    numbers,
    positive,
    read_table,
    refuse_unknown,
    setting,
    short_repr,
    strings,
    sub_where,
    table,
    text,
)

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig


def _mapping(v: Any, what: str, *, value: Any = None) -> dict:
    """A table of values keyed by name (an axis), each passing ``value`` if given."""
    if not isinstance(v, Mapping):
        raise InvalidConfig(f"{what} must be a table, got {short_repr(v)}")
    return {str(k): (value(x, f"{what}.{k}") if value is not None else x)
            for k, x in v.items()}


# -- [driver] ----------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """The shared safety layer's settings (drivers/base.py, docs/drivers.md).

    Given in ``[driver]`` (every back end), in ``[driver.KIND]`` (one back end, over
    ``[driver]``) or as a keyword argument of the driver (over both).
    """

    max_command: float = setting(1.0, number, lo=0.0, lo_open=True, hi=1.0)
    """|u| clamp (normalized command, (0, 1]); default 1"""
    soft_margin_counts: float = setting(20.0, positive, allow_zero=True)
    """counts; a command driving further into an end-stop this close to it is zeroed; 20"""
    max_age_s: float = setting(0.1, positive, unit="s")
    """s; a reading older than this is a fault (:class:`StaleReading`); 0.1"""
    jump_speed_factor: float = setting(3.0, positive, allow_zero=True)
    """an encoder step beyond ``factor x max_velocity x dt + allowance`` is a fault; 3"""
    jump_allowance_counts: float = setting(20.0, positive, allow_zero=True)
    """counts, the allowance of the jump check; 20"""
    stall_time_s: float = setting(0.5, positive, allow_zero=True, unit="s")
    """s an axis commanded at ``|u| >= stall_command`` may not move (0: no stall check); 0.5"""
    stall_command: float = setting(0.25, positive, allow_zero=True)
    """the |u| from which an axis must move; 0.25"""
    stall_counts: float = setting(3.0, positive, allow_zero=True)
    """counts; an axis whose counts span no more than this has not moved; 3"""
    command_timeout_s: float = setting(0.1, positive, allow_zero=True, unit="s")
    """s; the amplifier watchdog: no command for this long and the outputs drop to zero
    (the loopback plant models it; the CANopen module's watchdog defaults to it; which
    back ends have one: docs/drivers.md; 0: none); 0.1"""
    jog_max_counts: int = setting(400, integer, lo=1)
    """counts; the longest jog (``Driver.jog``, ``shovel jog``); 400"""
    jog_max_time_s: float = setting(10.0, positive, unit="s")
    """s; the longest a jog may last; 10"""


@dataclass(frozen=True, kw_only=True)
class LoopbackConfig:
    """``[driver.loopback]``: the simulated plant (drivers/loopback.py)."""

    clock: str = setting("wall", choice, options=("wall", "stepped"))
    """``wall``: the plant follows the real time (the daemon); ``stepped``: it advances
    only in ``advance()`` (simulation, tests); default wall"""
    seed: int = setting(0, integer, lo=0)
    """seed of the measurement noise; 0"""
    noise_counts: float = setting(0.0, positive, allow_zero=True)
    """counts, std of the measurement noise before quantization; 0"""
    internal_dt: float = setting(0.001, positive, unit="s")
    """s, the plant's exact zero-order-hold sub-step; 0.001"""
    axes: tuple[str, ...] | None = setting(None, strings)
    """the axes to simulate; default every configured axis, plane axes first"""
    initial_counts: Mapping[str, float] | None = setting(None, _mapping, value=number)
    """counts per axis at the start; default the middle of each encoder range"""
    start: tuple[float, ...] | None = setting(None, numbers)
    """the plane position (field units, one number per plane axis) the simulated arm
    powers on at, e.g. inside the rig's field (``initial_counts`` and ``shovel run
    --sim-start`` win); default the middle of each encoder range"""
    safety: SafetyConfig = flat(SafetyConfig)
    """``[driver]``'s safety settings, overridden by any given here"""


@dataclass(frozen=True, kw_only=True)
class SerialConfig:
    """``[driver.serial]``: the RT100's own boards over RS232 (drivers/rt100_serial.py,
    docs/drivers.md: the protocol and where each of its facts comes from)."""

    port: str | None = setting(None, text)
    """the serial device or any pyserial URL (``/dev/ttyUSB0``); needed to open"""
    axes: tuple[str, ...] | None = setting(None, strings)
    """the axes to drive; default every configured axis, plane axes first (the controller
    drives every configured axis: a list without one of them is refused)"""
    controllers: Mapping[str, Any] | None = setting(None, _mapping)
    """``{axis: [board, controller]}`` over the RT100's wiring"""
    baudrate: int = setting(9600, integer, lo=1)
    """line speed, baud; the boards' 9600"""
    timeout_s: float = setting(0.05, positive, unit="s")
    """s; a reply not here by then: the transaction failed (retried, then the link is
    lost); 0.05"""
    turnaround_s: float = setting(0.002, positive, allow_zero=True, unit="s")
    """s, the board's reply latency assumed before it is measured at open; 0.002"""
    step: float | None = setting(None, positive, unit="s")
    """s, the loop's and the MPC's step with this back end (the line cannot carry the
    default 0.03 s; ``shovel run`` runs at it); default ``[rig] step``"""
    strict_step: bool = setting(True, boolean)
    """refuse a step shorter than the line sustains (as configured, and as measured at
    open: ``link_too_slow``); false: a warning in the health and on stderr; true"""
    counts_per_s: Mapping[str, float] | None = setting(None, _mapping, value=number)
    """counts/s at ``u = 1`` per axis; default from the axis models (App. D)"""
    max_lead_counts: float | None = setting(None, positive, allow_zero=True)
    """counts a target may lead the measured position; default 3 x gain x step"""
    stop_mode: str = setting("dead", choice, options=("dead", "ramp", "free"))
    """what a stop sends: dead | ramp | free (mode 3 is not a stop: the reference sends it
    to allow power before homing); dead"""
    stop_attempts: int = setting(3, integer, lo=1, hi=20)
    """a stop not acknowledged is repeated (the line resynchronised first) this many
    times a board before ``stop_failed``; 3"""
    stop_drift_counts: float = setting(25.0, positive)
    """counts an axis may move after an acknowledged stop before ``moved_after_stop``; 25"""
    retries: int = setting(1, integer, lo=0)
    """a garbled or unanswered transaction is retried this often (after the line is
    resynchronised); 1"""
    parameters: Mapping[str, Mapping[str, int]] | None = setting(None, _mapping, value=_mapping)
    """``{axis: {PARAM: value}}`` written at open (``SPEED``, ``KP``, ...)"""
    assume_homed: bool = setting(False, boolean)
    """true: trust the counters at open (the boards stayed powered since a homing);
    false: goals are refused until ``shovel cmd home``; false"""
    home_timeout_s: float = setting(60.0, positive, unit="s")
    """s an axis may take to come to rest at its end stop, or at its home count; 60"""
    home_settle_s: float = setting(0.3, positive, allow_zero=True, unit="s")
    """s after a manual drive before "not moving" counts (the motor must get going); 0.3"""
    safety: SafetyConfig = flat(SafetyConfig)
    """``[driver]``'s safety settings, overridden by any given here"""


@dataclass(frozen=True, kw_only=True)
class CANChannel:
    """``[driver.can.channels] AXIS = {...}``: how one axis is wired to the I/O board."""

    encoder: int | None = setting(None, integer, lo=0)
    """the encoder channel (needed for an axis the default wiring lacks)"""
    output: str = setting("analog", choice, options=("analog", "pwm"))
    """``analog``: an amplifier command; ``pwm``: the z amplifier's PWM (App. B)"""
    command: int = setting(0, integer, lo=0)
    """the analog command channel (0 .. 3)"""
    pwm: int = setting(0, integer, lo=0)
    """the PWM output"""
    encoder_scale: float = setting(1.0, number)
    """raw encoder units per count (not 0; App. B)"""
    encoder_offset: float = setting(0.0, number)
    """the raw reading at count 0"""
    sign: float = setting(1.0, number)
    """< 0: the amplifier's positive drives the counts down"""


#: the RT100's wiring on the I/O board (App. B, fig. B.1)
DEFAULT_CHANNELS: dict[str, CANChannel] = {
    "elbow": CANChannel(encoder=0, output="analog", command=0),
    "shoulder": CANChannel(encoder=1, output="analog", command=1),
    "z": CANChannel(encoder=2, output="pwm", pwm=0),
}


def _channels(v: Any, what: str) -> dict[str, CANChannel]:
    """The default wiring with each axis's table over it (a partial table keeps the rest)."""
    given = _mapping(v, what)
    out = dict(DEFAULT_CHANNELS)
    for a, t in given.items():
        out[a] = read_table(CANChannel, t, f"{what}.{a}", base=DEFAULT_CHANNELS.get(a))
    return out


def _channel_name(v: Any, what: str) -> Any:
    if isinstance(v, str):
        return v
    return integer(v, what, lo=0)


@dataclass(frozen=True, kw_only=True)
class CANBusConfig:
    """The python-can bus of a CAN back end (keys of ``[driver.can]``, ``[driver.canopen]``)."""

    interface: str = setting("socketcan", text)
    """any python-can interface (tests: ``virtual``); socketcan"""
    channel: Any = setting("can0", _channel_name)
    """the python-can channel; can0"""
    bitrate: int | None = setting(None, integer, lo=1)
    """bit/s; default the interface's"""
    bus_options: Mapping[str, Any] = setting(MISSING, _mapping, factory=dict)
    """further keyword arguments of ``can.Bus``"""


@dataclass(frozen=True, kw_only=True)
class PWMConfig:
    """The z amplifier's PWM'd enable (App. B; drivers/pwm.py): keys of ``[driver.can]``
    and ``[driver.canopen]``."""

    board_sample_hz: float = setting(25000.0, positive, unit="Hz")
    """Hz, the board's sample rate (the dSPACE's 25 kHz)"""
    pwm_carrier_hz: float = setting(250.0, positive, unit="Hz")
    """Hz, the z PWM's carrier; 250 (100 samples a period, 1 % duty steps)"""
    pwm_min_samples: int = setting(50, integer, lo=2)
    """carriers with fewer samples a period are refused (App. B: aliasing); 50"""
    speed_level: int = setting(1, integer, lo=0, hi=1)
    """the z amplifier's constant speed signal; 1"""
    max_duty: float = setting(1.0, number, lo=0.0, lo_open=True, hi=1.0)
    """the PWM duty cycle at |u| = 1, (0, 1]; 1"""


@dataclass(frozen=True, kw_only=True)
class CANConfig:
    """``[driver.can]``: the I/O board on a CAN bus (drivers/can_io.py, docs/drivers.md)."""

    bus: CANBusConfig = flat(CANBusConfig)
    """the python-can bus (``interface``, ``channel``, ``bitrate``, ``bus_options``)"""
    axes: tuple[str, ...] | None = setting(None, strings)
    """the axes; default every configured axis with a channel"""
    channels: Mapping[str, CANChannel] = setting(MISSING, _channels,
                                                 factory=lambda: dict(DEFAULT_CHANNELS))
    """per axis its :class:`CANChannel`, over the RT100's wiring"""
    mode: str = setting("sync", choice, options=("sync", "stream"))
    """``sync``: a sync frame samples every encoder; ``stream``: the board reports alone"""
    sync_id: int = setting(0x080, integer, lo=0, hi=0x7FF)
    """the sync frame's ID; 0x080"""
    encoder_id: int = setting(0x180, integer, lo=0, hi=0x7FF)
    """the encoder frames' base ID (+ channel); 0x180"""
    command_id: int = setting(0x200, integer, lo=0, hi=0x7FF)
    """the amplifier commands' ID (4 x int16); 0x200"""
    pwm_id: int = setting(0x210, integer, lo=0, hi=0x7FF)
    """the z PWM frames' base ID (+ output); 0x210"""
    timeout_s: float = setting(0.02, positive, unit="s")
    """s; no encoder frames by then: the board is silent; 0.02"""
    dac_full_scale: int = setting(32767, integer, lo=1, hi=32767)
    """the command value at u = 1 (+10 V); 32767"""
    pwm: PWMConfig = flat(PWMConfig)
    """the z PWM (``board_sample_hz``, ``pwm_carrier_hz``, ``pwm_min_samples``, ...)"""
    safety: SafetyConfig = flat(SafetyConfig)
    """``[driver]``'s safety settings, overridden by any given here"""


@dataclass(frozen=True, kw_only=True)
class CANopenChannel:
    """``[driver.canopen.channels] AXIS = {...}``: one axis's encoder node (CiA 406) and its
    output on the I/O module (CiA 401); docs/drivers.md."""

    encoder_node: int | None = setting(None, integer, lo=1, hi=127)
    """the CiA 406 encoder's node ID (needed for an axis the default wiring lacks)"""
    output: str = setting("analog", choice, options=("analog", "pwm"))
    """``analog``: an analogue output (0x6411); ``pwm``: the z amplifier (App. B)"""
    analog_out: int = setting(1, integer, lo=1, hi=254)
    """the analogue output: sub-index of 0x6411 (1 = the first)"""
    pwm_out: int = setting(1, integer, lo=1, hi=254)
    """the PWM output: sub-index of the manufacturer-specific PWM objects"""
    digital_out: int = setting(1, integer, lo=1, hi=254)
    """the 8-bit digital output group (sub-index of 0x6200) of the speed and direction"""
    speed_bit: int = setting(0, integer, lo=0, hi=7)
    """bit of the speed signal in that group; 0"""
    direction_bit: int = setting(1, integer, lo=0, hi=7)
    """bit of the direction signal in that group; 1"""
    encoder_scale: float = setting(1.0, number)
    """position value units (0x6004) per count (not 0; App. B)"""
    encoder_offset: float = setting(0.0, number)
    """the position value at count 0 (the 32-bit value read as signed)"""
    sign: float = setting(1.0, number)
    """< 0: the amplifier's positive drives the counts down"""


#: the RT100 on a CANopen I/O module and three encoders (App. B, fig. B.1)
DEFAULT_CANOPEN_CHANNELS: dict[str, CANopenChannel] = {
    "elbow": CANopenChannel(encoder_node=0x11, output="analog", analog_out=1),
    "shoulder": CANopenChannel(encoder_node=0x12, output="analog", analog_out=2),
    "z": CANopenChannel(encoder_node=0x13, output="pwm", pwm_out=1),
}


def _canopen_channels(v: Any, what: str) -> dict[str, CANopenChannel]:
    """The default CANopen wiring with each axis's table over it."""
    given = _mapping(v, what)
    out = dict(DEFAULT_CANOPEN_CHANNELS)
    for a, t in given.items():
        out[a] = read_table(CANopenChannel, t, f"{what}.{a}",
                            base=DEFAULT_CANOPEN_CHANNELS.get(a))
    return out


def _pdo_transmission(v: Any, what: str) -> int:
    """An RPDO transmission type: 0 .. 240 (applied at the next SYNC) or 254, 255 (at once)."""
    t = integer(v, what, lo=0, hi=255)
    if 240 < t < 254:
        raise InvalidConfig(f"{what} must be 0 .. 240 (synchronous) or 254, 255 (event), "
                            f"got {t}")
    return t


@dataclass(frozen=True, kw_only=True)
class CANopenConfig:
    """``[driver.canopen]``: a CiA 401 I/O module and CiA 406 encoders (drivers/canopen_io.py,
    docs/drivers.md)."""

    bus: CANBusConfig = flat(CANBusConfig)
    """the python-can bus (``interface``, ``channel``, ``bitrate``, ``bus_options``)"""
    axes: tuple[str, ...] | None = setting(None, strings)
    """the axes; default every configured axis with a channel"""
    channels: Mapping[str, CANopenChannel] = setting(
        MISSING, _canopen_channels, factory=lambda: dict(DEFAULT_CANOPEN_CHANNELS))
    """per axis its :class:`CANopenChannel`, over the RT100's wiring"""
    io_node: int = setting(0x10, integer, lo=1, hi=127)
    """the I/O module's node ID; 0x10"""
    io_eds: str | None = setting(None, text, empty=False)
    """the module's EDS (relative to the rig file); default the shipped
    config/canopen/io401.eds (the simulated module)"""
    encoder_eds: str | None = setting(None, text, empty=False)
    """the encoders' EDS (relative to the rig file); default config/canopen/encoder406.eds"""
    master_node: int = setting(0x7F, integer, lo=1, hi=127)
    """the node ID this host's heartbeat goes out under (0x700 + it); 0x7F"""
    heartbeat_ms: int = setting(20, integer, lo=1, hi=0xFFFF)
    """ms, the nodes' producer heartbeat time (0x1017) set at start-up; 20"""
    heartbeat_timeout_s: float = setting(0.1, positive, unit="s")
    """s; a node whose heartbeat is older than this is lost; 0.1"""
    module_watchdog_ms: int | None = setting(None, integer, lo=1, hi=0xFFFF)
    """ms the module waits for this host's heartbeat before zeroing its outputs by itself
    (its consumer heartbeat time, 0x1016); default ``[driver] command_timeout_s`` where the
    safety layer has it, else 100"""
    timeout_s: float = setting(0.02, positive, unit="s")
    """s; an encoder's TPDO not here by then after the SYNC: the link is lost; 0.02"""
    sdo_timeout_s: float = setting(0.3, positive, unit="s")
    """s; an SDO answer not here by then: the node does not answer; 0.3"""
    boot_timeout_s: float = setting(1.0, positive, unit="s")
    """s the nodes have to report OPERATIONAL after the NMT start; 1"""
    rpdo: int = setting(1, integer, lo=1, hi=512)
    """the module's RPDO that carries the outputs; 1"""
    tpdo: int = setting(1, integer, lo=1, hi=512)
    """each encoder's TPDO that carries the position; 1"""
    rpdo_transmission: int = setting(255, _pdo_transmission)
    """the RPDO's transmission type: 255 (applied on arrival) or 1 .. 240 (at the next SYNC)"""
    dac_full_scale: int = setting(32767, integer, lo=1, hi=32767)
    """the 0x6411 value at u = 1 (+10 V); 32767"""
    pwm_period_index: int = setting(0x2100, integer, lo=0x2000, hi=0x5FFF)
    """the module's manufacturer-specific PWM period object (saw-tooth samples); 0x2100"""
    pwm_level_index: int = setting(0x2101, integer, lo=0x2000, hi=0x5FFF)
    """its PWM comparator level object (mapped into the RPDO); 0x2101"""
    pwm_error_index: int = setting(0x2102, integer, lo=0x2000, hi=0x5FFF)
    """its PWM level in the error state (as 0x6444 for analogue outputs); 0x2102"""
    check_device_type: bool = setting(True, boolean)
    """refuse a node whose device type (0x1000) is not the profile expected (401, 406)"""
    pwm: PWMConfig = flat(PWMConfig)
    """the z PWM (``board_sample_hz``, ``pwm_carrier_hz``, ``pwm_min_samples``, ...)"""
    safety: SafetyConfig = flat(SafetyConfig)
    """``[driver]``'s safety settings, overridden by any given here"""


#: the back ends that have a table of their own, ``[driver.KIND]``
DRIVER_TABLES = ("loopback", "serial", "can", "canopen")


@dataclass(frozen=True, kw_only=True)
class DriverConfig:
    """``[driver]``: which back end, the safety settings they share, and each one's own."""

    kind: str = setting("loopback", text)
    """the back end: loopback | serial | can | canopen (drivers/registry.py); loopback"""
    safety: SafetyConfig = flat(SafetyConfig)
    """the shared safety layer's settings (keys of ``[driver]`` itself)"""
    loopback: LoopbackConfig = table(LoopbackConfig)
    """``[driver.loopback]``"""
    serial: SerialConfig = table(SerialConfig)
    """``[driver.serial]``"""
    can: CANConfig = table(CANConfig)
    """``[driver.can]``"""
    canopen: CANopenConfig = table(CANopenConfig)
    """``[driver.canopen]``"""

    def backend(self, kind: str) -> LoopbackConfig | SerialConfig | CANConfig | CANopenConfig:
        """The settings of back end ``kind`` (its table over the shared ones)."""
        if kind not in DRIVER_TABLES:
            raise InvalidConfig(f"no settings for driver {kind!r} (one of "
                                f"{', '.join(DRIVER_TABLES)})")
        return getattr(self, kind)


# -- [daemon], [log], [bus] ----------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class DaemonConfig:
    """``[daemon]``: the loop and goal handling (daemon/loop.py, docs/daemon.md)."""

    arrival_tolerance: float = setting(0.25, positive, allow_zero=True)
    """field units; arrived within this of the route's end (for ``settle_time``); 0.25"""
    settle_time: float = setting(0.3, positive, allow_zero=True, unit="s")
    """s within ``arrival_tolerance`` before "arrived"; 0.3"""
    arrived_time: float = setting(1.0, positive, allow_zero=True, unit="s")
    """s "arrived" lasts before "idle"; 1"""
    margin: float = setting(0.0, positive, allow_zero=True)
    """field units, obstacle growth for planning goals (§6); 0"""
    radius: float = setting(0.0, positive, allow_zero=True)
    """field units, the default turning radius of goals (§4.3); 0"""
    turn: str = setting("circle", choice, options=("circle", "ellipse"))
    """circle | ellipse (§4.5); circle"""
    planning_timeout: float = setting(10.0, number, lo=0.1, unit="s")
    """s; a planner running longer is killed and restarted; 10"""
    max_fallback_cycles: int = setting(10, integer, lo=1)
    """solver failures in a row before the fault ``solver_failed``; 10"""
    progress_timeout: float = setting(10.0, positive, allow_zero=True, unit="s")
    """s a move may not get closer to its goal before ``no_progress`` (0: off); 10"""
    max_late_steps: float = setting(10.0, number, lo=1.0, hi=1000.0)
    """steps; a cycle starting more than this many steps late is the fault
    ``loop_stalled`` (outputs zero: no command stays applied across a stall); 10"""
    range_slack_counts: int = setting(200, integer, lo=0)
    """counts; a reading this far past an end-stop is a fault; 200"""
    realtime_priority: int = setting(0, integer, lo=0)
    """SCHED_FIFO priority of the loop thread (0: normal scheduling); 0"""
    helper_priority: int = setting(0, integer, lo=0)
    """SCHED_FIFO priority of the logger and bus threads, below the loop's (0: normal); 0"""
    mlockall: bool = setting(False, boolean)
    """lock the process's memory; false"""
    cpus: tuple[int, ...] = setting((), integers, lo=0)
    """CPU affinity of the loop thread, e.g. [1]; none"""


@dataclass(frozen=True, kw_only=True)
class LogConfig:
    """``[log]``: the MCAP log (daemon/logger.py)."""

    dir: str = setting("out/logs", text)
    """the folder of the logs (``shovel run --log-dir`` and ``$LOGS_DIRECTORY`` win)"""
    chunk_kb: float = setting(64.0, number, lo=1.0)
    """kB, the MCAP chunk size (uncompressed); 64"""
    flush_interval: float = setting(0.25, number, lo=0.01, unit="s")
    """s, the most a killed daemon can lose; 0.25"""
    rotate_mb: float = setting(512.0, number, lo=1.0)
    """MB; a new file starts past this size; 512"""
    queue_mb: float = setting(8.0, number, lo=0.0625)
    """MB of encoded records the logger's queue holds before dropping (requests' topics
    half of it); 8 (about 90 s of cycles)"""
    compression: str = setting("zstd", choice, options=("zstd", "lz4", "none"))
    """zstd | lz4 | none; zstd"""
    max_lag: float = setting(1.0, positive, allow_zero=True, unit="s")
    """s the writer may fall behind (published in the state as ``log_lag_ms``) before it
    is a ``log_failed`` fault; 0 = no limit; 1"""
    refused_per_s: float = setting(2.0, positive, allow_zero=True)
    """refused requests logged a second (as digests; the rest counted); 2"""


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """``[bus]``: the Zenoh endpoints (daemon/bus.py, docs/security.md)."""

    listen: tuple[str, ...] | None = setting(None, strings, one=True)
    """endpoints to listen on; default the bus's ``tcp/127.0.0.1:7447``"""
    connect: tuple[str, ...] = setting((), strings, one=True)
    """endpoints to connect to; none"""
    zenoh_config: str | None = setting(None, text)
    """a Zenoh JSON5 file (TLS, access control); its endpoints replace ``listen``"""
    max_message_kb: float = setting(1024.0, number, lo=1.0)
    """KiB, the largest Zenoh message taken (``transport/link/rx/max_message_size``; at
    least ``[limits] max_request_bytes`` + 64 KiB); 1024. This and the three below shape
    the built-in configuration; a ``zenoh_config`` file sets its own"""
    accept_timeout: float = setting(2.0, positive, unit="s")
    """s a connection has for its handshake and login (``transport/unicast/accept_timeout``); 2"""
    accept_pending: int = setting(256, integer, lo=1)
    """connections in their handshake at once (``transport/unicast/accept_pending``); 256"""
    max_sessions: int = setting(32, integer, lo=1)
    """sessions at once (``transport/unicast/max_sessions``); 32"""
    max_sessions_per_user: int = setting(8, integer, lo=0)
    """sessions one user may hold at once (by client certificate with mutual TLS, else by
    client address), enforced by the daemon over any Zenoh file; 0 = no cap; 8"""


#: the Foxglove app's own default connection (``ws://127.0.0.1:8765``)
VIZ_DEFAULT = "127.0.0.1:8765"


def viz_listen(v: Any, what: str, *, error: type[InvalidConfig] = InvalidConfig
               ) -> tuple[str, int] | None:
    """A Foxglove listen address: ``"HOST:PORT"`` (``[::1]:PORT`` for IPv6) as
    ``(host, port)``, or ``0`` / ``"0"`` / ``"off"`` for no server (None). The host must
    be an IP address (no name to resolve); port 1 .. 65535."""
    import ipaddress

    if v == 0 and not isinstance(v, bool) or v in ("0", "off"):
        return None
    s = text(v, what, empty=False, error=error)
    host, sep, port = s.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        ipaddress.ip_address(host)
        p = int(port)
    except ValueError:
        p = -1
    if not sep or not 1 <= p <= 65535:
        raise error(f"{what} must be HOST:PORT with an IP address and a port 1..65535 "
                    f"(e.g. {VIZ_DEFAULT}), or 0 for no server; got {short_repr(v)}")
    return host, p


@dataclass(frozen=True, kw_only=True)
class VizConfig:
    """``[viz]``: the Foxglove live view (daemon/viz.py, docs/foxglove.md). The server
    only publishes (no client may send it anything), but whoever reaches it sees the rig:
    it listens on loopback unless ``listen`` names another address."""

    listen: tuple[str, int] | None = setting(("127.0.0.1", 8765), viz_listen)
    """HOST:PORT of the Foxglove WebSocket server, or 0 for none; 127.0.0.1:8765
    (``shovel run --foxglove`` wins)"""
    scene_rate: float = setting(10.0, number, lo=0.5, hi=100.0, unit="Hz")
    """Hz, how often the live scene (bucket, prediction, references) is re-drawn; 10"""
    backlog: int = setting(256, integer, lo=16, hi=1 << 16)
    """messages queued per client before its oldest is dropped (a slow client loses
    samples, never slows the daemon); 256"""


# -- [mpc] -----------------------------------------------------------------------------

def _weights(v: Any, what: str) -> str | tuple[float, ...]:
    """A preset name (``W1`` .. ``W8``, checked with the horizon) or a vector."""
    if isinstance(v, str):
        return v
    try:
        v = list(v)  # a numpy array from code
    except TypeError:
        raise InvalidConfig(f"{what} must be W1 .. W8 or a vector, got {short_repr(v)}") \
            from None
    return numbers(v, what, lo=0.0)


def _order(v: Any, what: str) -> int | str:
    return "none" if v == "none" else integer(v, what, lo=1)


def _reduction(v: Any, what: str) -> int | str | dict[str, int | str]:
    if isinstance(v, Mapping):
        return _mapping(v, what, value=_order)
    if v != "none" and (isinstance(v, bool) or not isinstance(v, int)):
        raise InvalidConfig(f"{what} must be an order, a table of orders or 'none', "
                            f"got {short_repr(v)}")
    return _order(v, what)


def _rate_limit(v: Any, what: str) -> float | str:
    return "auto" if v == "auto" else positive(v, what)


@dataclass(frozen=True, kw_only=True)
class MPCConfig:
    """``[mpc]``: the controller and its QP (planning/control, docs/mpc.md).

    The defaults are the report's (App. C: Np = Nc = 5, W1, reference method 2) where it
    gives one. ``PlaneController(cfg, **overrides)`` applies keyword overrides with
    :func:`~.validate.read_table` (``base=cfg.mpc``).
    """

    horizon: int = setting(5, integer, lo=1, hi=500)
    """prediction horizon Np, steps (App. C: 5)"""
    control_horizon: int = setting(5, integer, lo=1, hi=500)
    """control horizon Nc, steps; inputs after Nc repeat (move blocking); never longer
    than Np unless asked for (App. C: 5)"""
    weights: str | tuple[float, ...] = setting("W1", _weights)
    """W1 .. W8 (§7.4) or a vector of Np weights, last prediction first (App. C: W1)"""
    reference: int = setting(2, integer, lo=1, hi=3)
    """reference method of §7.1: 1, 2 or 3 (App. C: 2)"""
    cost: str = setting("l2", choice, options=("l1", "l2"))
    """l2 (quadratic) | l1 (the report's ``min W . |R - Y|``); l2"""
    form: str = setting("auto", choice, options=("auto", "dense", "sparse"))
    """the QP's form (docs/mpc.md): ``dense`` (states eliminated, PIQP's dense solver),
    ``sparse`` (predicted outputs kept as variables, PIQP's sparse solver: grows
    linearly in Np),
    ``auto``: dense below ``SPARSE_FROM_HORIZON`` predicted steps (planning/control/mpc.py,
    measured by bench/mpc.py), sparse from there; auto"""
    reduction: int | str | Mapping[str, int | str] = setting(2, _reduction)
    """controller model order per axis (§6 "model"): an order, ``{z = 2, ...}`` or
    ``"none"`` (the full App. D models); 2"""
    input_weight: float = setting(1e-3, positive, allow_zero=True)
    """weight on (u + estimated disturbance); 1e-3"""
    rate_weight: float = setting(1e-2, positive, allow_zero=True)
    """weight on the input change per step; 1e-2"""
    slack_weight: float = setting(1e5, positive, allow_zero=True)
    """linear (exact-penalty) weight per unit of corridor violation; 1e5"""
    slack_quadratic: float = setting(1e4, positive, allow_zero=True)
    """quadratic weight on the violation; 1e4"""
    corridor_rows: int = setting(8, integer, lo=0)
    """obstacle half-planes per predicted step (the QP adds the walls); 8"""
    backoff_counts: float = setting(1.0, positive, allow_zero=True)
    """counts of corridor tightening beyond half a step's travel (§6, fig. 6.1); 1"""
    endstop_margin_counts: float = setting(25.0, positive, allow_zero=True)
    """counts; the walls stay this far inside each encoder end; 25"""
    rate_limit: float | str = setting(1.0, _rate_limit)
    """|input change| per step, or ``"auto"`` (from max_acceleration); 1"""
    input_limit: float = setting(1.0, number, lo=0.0, lo_open=True, hi=1.0)
    """|u| bound (normalized command, (0, 1]); 1"""
    max_iter: int = setting(60, integer, lo=1)
    """PIQP's iteration budget; beyond it the braking fallback; 60"""
    arrive_tolerance_counts: float = setting(3.0, positive)
    """counts; arrived when every plane axis is this close; 3"""
    measurement_noise_counts: float = setting(0.0, positive, allow_zero=True)
    """counts of encoder noise beyond quantization (1/sqrt(12) count); 0"""
    kalman_input_std: float = setting(0.05, positive)
    """the Kalman filter's input noise (normalized input); 0.05"""
    kalman_disturbance_std: float = setting(0.01, positive)
    """the Kalman filter's disturbance random walk per step; 0.01"""


# -- [ident] ---------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class AxisGains:
    """``[ident.AXIS]``: gains of the stabilizing controller
    ``C(s) = kp + ki/s + kd s / (1 + s/ω_d)`` (report §3, fig. 3.1)."""

    kp: float = setting(MISSING, positive)
    """normalized input per count (required)"""
    kd: float = setting(0.0, positive, allow_zero=True)
    """input-seconds per count; 0"""
    ki: float = setting(0.0, positive, allow_zero=True)
    """input per count-second; 0"""
    derivative_corner: float = setting(20.0, positive, unit="Hz")
    """Hz, ``ω_d / 2π``, the derivative's low-pass; 20"""


#: safe defaults (crossover near 1 Hz on the App. D models, phase margin above 60°)
DEFAULT_GAINS = AxisGains(kp=0.08, kd=0.0005)


@dataclass(frozen=True, kw_only=True)
class IdentSettings:
    """``[ident]``: everything that defines an experiment and its analysis (report §3,
    docs/ident.md), with the gains per axis from ``[ident.AXIS]``.

    Signal amplitudes are in the driver's units: ``noise_rms`` in normalized input,
    ``sine_amplitude`` and ``guard_counts`` in encoder counts.
    """

    rate: float = setting(1000.0, positive, unit="Hz")
    """Hz, the experiment's own sampling rate; 1000"""
    duration: float = setting(60.0, positive, unit="s")
    """s measured (after the settle time); 60"""
    settle: float = setting(2.0, positive, allow_zero=True, unit="s")
    """s of excitation discarded before measuring; 2"""
    fade: float = setting(1.0, positive, allow_zero=True, unit="s")
    """s of raised-cosine fade in (and out), at most ``settle``; 1"""
    noise_rms: float = setting(0.4, positive, allow_zero=True)
    """RMS of the shaped noise w (normalized input, at most 1); 0.4"""
    noise_corner: float = setting(20.0, positive, unit="Hz")
    """Hz, corner of the noise's 2nd-order low-pass (§3: 20 Hz)"""
    sine_amplitude: float = setting(10.0, positive, allow_zero=True)
    """counts, the reference sine r (keeps the axis moving); 10"""
    sine_frequency: float = setting(0.25, positive, unit="Hz")
    """Hz, the reference sine's; 0.25"""
    guard_counts: float = setting(100.0, positive, allow_zero=True)
    """counts; the run keeps at least this far from the end-stops; 100"""
    approach_speed: float = setting(0.5, number, lo=0.0, lo_open=True, hi=1.0)
    """fraction of the axis's max_velocity on the way to the centre, (0, 1]; 0.5"""
    center: float | None = setting(None, number)
    """counts to centre the run on; default the nearest feasible to the start"""
    seed: int = setting(0, integer, lo=0)
    """seed of the noise; 0"""
    excitation: str = setting("noise", choice, options=("noise", "sines"))
    """``noise`` or ``sines`` (the sine-only check, §3); noise"""
    sine_check: tuple[float, ...] = setting((1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0), numbers,
                                            lo=0.0, lo_open=True, unit="Hz")
    """Hz, the frequencies of the sine-only check"""
    resolution: float = setting(0.25, positive, unit="Hz")
    """Hz, Welch resolution (segments of 1/resolution s); 0.25"""
    band: tuple[float, float] = setting((0.5, 20.0), numbers, n=2)
    """Hz, ``[fmin, fmax]`` the fit may use; [0.5, 20]"""
    min_coherence: float = setting(0.5, number, lo=0.0, hi=1.0, hi_open=True)
    """bins where S or PS is less coherent are not fitted, [0, 1); 0.5"""
    order: int = setting(4, integer, lo=1, hi=12)
    """poles of the fitted model, the integrator included; 4"""
    zeros: int | None = setting(None, integer, lo=0)
    """zeros of the model, below ``order``; default order - 2 (relative degree 2)"""
    prune: bool = setting(True, boolean)
    """drop pole-zero pairs the data do not support; true"""
    gains: Mapping[str, AxisGains] = setting(MISSING, None, factory=dict)
    """``[ident.AXIS]`` per axis; an axis without one takes :data:`DEFAULT_GAINS`"""

    def check(self, where: str) -> None:
        """The rules between fields (:func:`~.validate.read_table` runs it last)."""
        if self.noise_rms > 1:
            raise InvalidConfig(f"{where}: noise_rms {self.noise_rms} exceeds the input "
                                f"range [-1, 1]")
        if self.fade > self.settle + 1e-12:
            raise InvalidConfig(f"{where}: fade ({self.fade} s) must not exceed settle "
                                f"({self.settle} s)")
        if self.duration * self.resolution < 2:
            raise InvalidConfig(f"{where}: duration {self.duration} s holds fewer than two "
                                f"Welch segments of 1/resolution = {1 / self.resolution:g} s")
        lo, hi = self.band
        if not 0 < lo < hi:
            raise InvalidConfig(f"{where}: band must be [fmin, fmax] with 0 < fmin < fmax, "
                                f"got [{lo:g}, {hi:g}]")
        if self.excitation == "sines" and not self.sine_check:
            raise InvalidConfig(f"{where}: sine excitation needs sine_check frequencies")
        if self.zeros is not None and not self.zeros < self.order:
            raise InvalidConfig(f"{where}: zeros must be an integer in 0 .. order - 1 "
                                f"({self.order - 1}), got {self.zeros}")

    def gains_for(self, axis: str) -> AxisGains:
        return self.gains.get(axis, DEFAULT_GAINS)

    def to_json(self) -> dict:
        d = asdict(self)
        d["gains"] = {a: asdict(g) for a, g in self.gains.items()}
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> IdentSettings:
        known = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in d.items() if k in known}
        kw["gains"] = {a: AxisGains(**g) for a, g in dict(kw.get("gains", {})).items()}
        for k in ("sine_check", "band"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


def ident_table(tbl: Any, where: str, axes: tuple[str, ...]) -> IdentSettings:
    """``[ident]`` with its ``[ident.AXIS]`` gains, read strictly (a sub-table that names
    no configured axis is refused)."""
    if not isinstance(tbl, Mapping):
        raise InvalidConfig(f"{where} must be a table, got {short_repr(tbl)}")
    rest = dict(tbl)
    gains = {a: read_table(AxisGains, rest.pop(a), sub_where(where, a))
             for a in axes if a in rest}
    tables = [str(k) for k, v in rest.items() if isinstance(v, Mapping)]
    if tables:
        raise InvalidConfig(f"{sub_where(where, tables[0][:40])}: no such axis "
                            f"(axes: {', '.join(axes)})")
    return read_table(IdentSettings, rest, where, gains=gains)


def validate_settings(s: IdentSettings, where: str = "[ident]") -> IdentSettings:
    """``s`` (built in code or loaded from a record) checked as if read from ``[ident]``;
    :class:`InvalidConfig` for settings no experiment can have."""
    tbl = as_table(s)
    tbl.pop("gains")
    tbl.update({a: as_table(g) for a, g in s.gains.items()})
    return ident_table(tbl, where, tuple(s.gains))


def with_overrides(s: IdentSettings, *, where: str = "[ident]", **kw: Any) -> IdentSettings:
    """``s`` with the given fields replaced (``None`` values ignored), validated."""
    given = {k: v for k, v in kw.items() if v is not None}
    refuse_unknown(given, [k for k in IdentSettings.__dataclass_fields__ if k != "gains"],
                   where)
    return validate_settings(replace(s, **given), where)


def ident_settings(cfg: RigConfig, **overrides: Any) -> IdentSettings:
    """The rig's ``[ident]`` settings (``cfg.ident``) with ``overrides`` (keyword
    arguments whose value is ``None`` are ignored), validated."""
    return with_overrides(cfg.ident, where=f"{cfg.path}: [ident]", **overrides)
