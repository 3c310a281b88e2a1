"""The dSPACE-style I/O (report ch. 2, App. B) as CANopen devices, with the ``canopen`` library.

An off-the-shelf CANopen I/O module (profile CiA 401) drives the amplifiers and one CiA 406
encoder per axis reads the position; this host is the bus master. docs/drivers.md lists each
CANopen fact used here with its source, and which are assumptions.

* **Outputs** (the module, one RPDO, ``[driver.canopen] rpdo``): the amplifier commands as
  analogue outputs, ``0x6411`` sub ``analog_out`` (INTEGER16, ``round(u * dac_full_scale)``);
  z's speed and direction as bits of the 8-bit digital outputs ``0x6200`` sub
  ``digital_out``; z's PWM'd enable (App. B) through the module's manufacturer-specific PWM
  objects, since CiA 401 has none: the comparator level ``pwm_level_index`` (0x2101) in the
  RPDO, the saw-tooth period ``pwm_period_index`` (0x2100) written once by SDO.
* **Positions**: each encoder's TPDO ``tpdo`` maps ``0x6004`` (position value, 32 bits),
  transmission type 1 (sent on every SYNC). A read sends the SYNC and waits ``timeout_s``
  for every encoder; the reading is timed at the SYNC (when the encoders sample).
* **Start-up** (:meth:`CANopenDriver.open`): NMT enter pre-operational; per node, by SDO: the
  device type (0x1000) checked against the profile, the producer heartbeat time (0x1017),
  every other PDO of the node disabled, the PDO's mapping and transmission type written
  (the library's :meth:`canopen.pdo.PdoMap.save`: disable, set, re-enable); on the module
  also its watchdog (below), the PWM period and the outputs zeroed; then NMT start and a
  wait for every node's heartbeat to say OPERATIONAL.
* **Faults**: a node's heartbeat older than ``heartbeat_timeout_s``, or a heartbeat that
  says a state other than OPERATIONAL, is :class:`~shovel.config.errors.HeartbeatLost`; an
  EMCY frame (other than an error reset) is :class:`~shovel.config.errors.DeviceEmergency`;
  an SDO abort during start-up is :class:`~shovel.config.errors.DeviceRefused` (the node
  is left un-started); an encoder silent after the SYNC, or a node that does not answer an
  SDO, is :class:`~shovel.config.errors.LinkLost`. The shared safety layer
  (:class:`~shovel.drivers.base.SafeDriver`) zeroes the outputs.
* **The module's own watchdog** (the hardware watchdog): this host produces a heartbeat
  (``0x700 + master_node``) from its read/write calls, i.e. from the daemon's loop; the
  module consumes it (0x1016 sub 1 = ``master_node << 16 | module_watchdog_ms``), and its
  outputs' error mode/value are set so that on that heartbeat event it zeroes them by
  itself: 0x6443 = 1 and 0x6444 = 0 for the analogue outputs, 0x6206 = 0xFF and
  0x6207 = 0 for the digital outputs, the PWM error level (0x2102) = 0. A frozen or dead
  loop, a pulled cable or a crashed host all end in zero outputs within
  ``module_watchdog_ms``, without this host's help. :meth:`close` sends NMT stop, which
  CiA 401 also answers with the error values.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shovel.config import settings
from shovel.config.errors import (
    DeviceEmergency,
    DeviceRefused,
    HeartbeatLost,
    InvalidConfig,
    LinkLost,
)
from shovel.drivers import pwm
from shovel.drivers.base import Reading, SafeDriver, driver_settings

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig

# -- CANopen facts (sources: docs/drivers.md, "CANopen facts") ---------------------------
ANALOG_OUT = 0x6411            # CiA 401: write analogue output 16-bit, INTEGER16, sub = channel
ANALOG_ERROR_MODE = 0x6443     # CiA 401: 1 = the error value is applied in the error state
ANALOG_ERROR_VALUE = 0x6444    # CiA 401: INTEGER32 error value
DIGITAL_OUT = 0x6200           # CiA 401: write digital output 8-bit, UNSIGNED8, sub = group
DIGITAL_ERROR_MODE = 0x6206    # CiA 401: bit set = that output takes its error value
DIGITAL_ERROR_VALUE = 0x6207   # CiA 401: the error values of the 8 outputs
POSITION = 0x6004              # CiA 406: position value, UNSIGNED32
DEVICE_TYPE = 0x1000           # CiA 301: bits 0-15 the device profile number
CONSUMER_HEARTBEAT = 0x1016    # CiA 301: node ID << 16 | consumer time in ms
PRODUCER_HEARTBEAT = 0x1017    # CiA 301: UNSIGNED16, ms (0: off)
RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
HEARTBEAT_BASE = 0x700         # heartbeat COB-ID = 0x700 + node ID, one byte: the NMT state
OPERATIONAL = 0x05             # NMT state byte in a heartbeat (canopen.nmt.NMT_STATES)
PROFILE_IO, PROFILE_ENCODER = 401, 406
SYNC_TRANSMISSION = 1          # TPDO transmission type: sent on every SYNC
#: EMCY codes named more precisely than the library's classes (CiA 301's table)
EMCY_CODES = {0x8130: "life guard error or heartbeat error", 0x8110: "CAN overrun",
              0x8120: "CAN in error passive mode", 0x8140: "recovered from bus off",
              0x8210: "PDO not processed due to length error", 0x8250: "RPDO timeout"}

#: the shipped EDS files (the simulated devices of tests/canopen_sim.py)
EDS_DIR = Path(settings.__file__).resolve().parent / "canopen"
IO_EDS = EDS_DIR / "io401.eds"
ENCODER_EDS = EDS_DIR / "encoder406.eds"


@dataclass(frozen=True)
class Channel:
    """How one axis is wired: its encoder node and its output on the module."""

    axis: str
    encoder_node: int
    output: str                 # "analog" | "pwm"
    analog_out: int             # 0x6411 sub-index
    pwm_out: int                # PWM objects' sub-index
    digital_out: int            # 0x6200 sub-index of the speed/direction bits
    speed_bit: int
    direction_bit: int
    encoder_scale: float = 1.0
    encoder_offset: float = 0.0
    sign: float = 1.0


# -- the pure core ----------------------------------------------------------------------
def signed32(raw: int) -> int:
    """A 32-bit position value (UNSIGNED32 on the bus) read as two's complement, so a
    position just below the encoder's zero is negative."""
    raw = int(raw) & 0xFFFFFFFF
    return raw - (1 << 32) if raw & 0x80000000 else raw


def counts_of(raw: int, ch: Channel) -> int:
    """Encoder counts of a position value (App. B: a constant scale and an offset)."""
    return int(round((signed32(raw) - ch.encoder_offset) / ch.encoder_scale))


def position_of(counts: float, ch: Channel) -> int:
    """The position value (UNSIGNED32) an encoder reports at ``counts`` (the inverse)."""
    return int(round(counts * ch.encoder_scale + ch.encoder_offset)) & 0xFFFFFFFF


def rpdo_layout(channels: Mapping[str, Channel], pwm_level_index: int
                ) -> list[tuple[int, int, int]]:
    """The objects the outputs' RPDO maps, in order: ``(index, sub, bits)`` — the analogue
    outputs used (16 bits each), the digital output groups used (8), the PWM levels (16)."""
    analog = sorted({c.analog_out for c in channels.values() if c.output == "analog"})
    digital = sorted({c.digital_out for c in channels.values() if c.output == "pwm"})
    levels = sorted({c.pwm_out for c in channels.values() if c.output == "pwm"})
    return ([(ANALOG_OUT, s, 16) for s in analog] + [(DIGITAL_OUT, s, 8) for s in digital]
            + [(pwm_level_index, s, 16) for s in levels])


def output_values(channels: Mapping[str, Channel], commands: Mapping[str, float],
                  design: pwm.PWMDesign, dac_full_scale: int, pwm_level_index: int,
                  speed_level: int = 1, max_duty: float = 1.0
                  ) -> tuple[dict[tuple[int, int], int], dict[str, pwm.ZCommand]]:
    """The value of every mapped object for ``commands`` (missing axes: 0), and z's PWM."""
    values: dict[tuple[int, int], int] = {}
    zs: dict[str, pwm.ZCommand] = {}
    for a, ch in channels.items():
        u = ch.sign * float(commands.get(a, 0.0))
        if ch.output == "analog":
            values[(ANALOG_OUT, ch.analog_out)] = int(round(max(-1.0, min(1.0, u))
                                                            * dac_full_scale))
            continue
        z = pwm.z_command(u, design, speed_level, max_duty)
        zs[a] = z
        values[(pwm_level_index, ch.pwm_out)] = z.level
        key = (DIGITAL_OUT, ch.digital_out)
        bits = values.get(key, 0) | (z.speed << ch.speed_bit) | (z.direction << ch.direction_bit)
        values[key] = bits
    return values, zs


def consumer_entry(node_id: int, time_ms: int) -> int:
    """A consumer heartbeat time entry (0x1016 sub n): ``node_id << 16 | time_ms``."""
    return (int(node_id) & 0xFF) << 16 | (int(time_ms) & 0xFFFF)


def frame_bits(n_bytes: int) -> int:
    """Bits on the wire of a standard data frame of ``n_bytes`` with worst-case stuffing."""
    return 47 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4


class _Refused(Exception):
    """An SDO abort during start-up, with what was being done (turned into DeviceRefused)."""


class CANopenDriver(SafeDriver):
    """The RT100 (or the shovel) through a CiA 401 I/O module and CiA 406 encoders.

    Parameters
    ----------
    cfg
        The rig configuration and its ``[driver.canopen]``
        (:class:`~shovel.config.settings.CANopenConfig`, every setting documented there).
    **options
        Any setting of ``[driver.canopen]`` over the configured one: the bus
        (``interface``, ``channel``, ``bitrate``, ``bus_options``), ``axes``, ``channels``
        (``{axis: {encoder_node, output, analog_out | pwm_out, digital_out, speed_bit,
        direction_bit, encoder_scale, encoder_offset, sign}}``), ``io_node``, ``io_eds``,
        ``encoder_eds``, ``master_node``, the heartbeat and watchdog times, the PDOs, the
        PWM and the safety settings.
    """

    def __init__(self, cfg: RigConfig, **options: Any) -> None:
        s = driver_settings(cfg, "canopen", **options)
        where = f"{cfg.path}: [driver.canopen]"
        wiring = s.channels
        axes = s.axes
        if axes is None:
            axes = tuple(dict.fromkeys(a for a in (*cfg.plane, *cfg.axes) if a in wiring))
        super().__init__(cfg, tuple(axes), "canopen", s.safety)
        self.settings = s
        self.channels: dict[str, Channel] = {}
        for a in self.axes:
            w = wiring.get(a)
            if w is None or w.encoder_node is None:
                raise InvalidConfig(f"{where}: no channel for axis {a} "
                                    f"(set channels.{a}.encoder_node = N)")
            if w.encoder_scale == 0:
                raise InvalidConfig(f"{where}: channels.{a}.encoder_scale must not be 0")
            if w.output == "pwm" and w.speed_bit == w.direction_bit:
                raise InvalidConfig(f"{where}: channels.{a}: speed_bit and direction_bit "
                                    f"are the same bit")
            self.channels[a] = Channel(a, w.encoder_node, w.output, w.analog_out, w.pwm_out,
                                       w.digital_out, w.speed_bit, w.direction_bit,
                                       w.encoder_scale, w.encoder_offset,
                                       -1.0 if w.sign < 0 else 1.0)
        chans = list(self.channels.values())
        nodes = [c.encoder_node for c in chans]
        outs = [(c.output, c.analog_out if c.output == "analog" else c.pwm_out) for c in chans]
        bits = [(c.digital_out, b) for c in chans if c.output == "pwm"
                for b in (c.speed_bit, c.direction_bit)]
        if len(set(nodes)) != len(nodes) or len(set(outs)) != len(outs) \
                or len(set(bits)) != len(bits):
            raise InvalidConfig(f"{where}: two axes share an encoder node, an output or a "
                                f"digital output bit")
        if s.io_node in nodes or s.master_node in (s.io_node, *nodes):
            raise InvalidConfig(f"{where}: the I/O module (node {s.io_node}), the encoders "
                                f"({', '.join(map(str, nodes))}) and this host (master_node "
                                f"{s.master_node}) need node IDs of their own")
        self.pwm = pwm.pwm_design(s.pwm.board_sample_hz, s.pwm.pwm_carrier_hz,
                                  s.pwm.pwm_min_samples)
        if s.heartbeat_timeout_s * 1e3 <= s.heartbeat_ms:
            raise InvalidConfig(f"{where}: heartbeat_timeout_s ({s.heartbeat_timeout_s:g} s) "
                                f"must exceed the nodes' heartbeat period (heartbeat_ms = "
                                f"{s.heartbeat_ms})")
        watchdog = s.module_watchdog_ms
        if watchdog is None:
            t = getattr(s.safety, "command_timeout_s", None)   # issue 14's, where it exists
            watchdog = int(round(t * 1e3)) if t else 100
        self.module_watchdog_ms = watchdog
        if watchdog < 2e3 * cfg.step:
            raise InvalidConfig(f"{where}: module_watchdog_ms = {watchdog} is shorter than two "
                                f"loop steps ({2e3 * cfg.step:.0f} ms): the module would "
                                f"zero its outputs between two cycles")
        self.layout = rpdo_layout(self.channels, s.pwm_level_index)
        if len(self.layout) > 8 or sum(b for *_, b in self.layout) > 64:
            raise InvalidConfig(f"{where}: the outputs need {len(self.layout)} objects, "
                                f"{sum(b for *_, b in self.layout)} bits: more than one "
                                f"RPDO carries (8 objects, 64 bits)")
        self.io_eds = self._eds_path(cfg, s.io_eds, IO_EDS, where, "io_eds")
        self.encoder_eds = self._eds_path(cfg, s.encoder_eds, ENCODER_EDS, where,
                                          "encoder_eds")
        self._io_od = self._load_od(self.io_eds, s.io_node, where)
        self._encoder_ods = {c.encoder_node: self._load_od(self.encoder_eds, c.encoder_node,
                                                           where) for c in chans}
        self._check_objects(where)
        self.role = {s.io_node: "I/O module", **{c.encoder_node: f"{c.axis} encoder"
                                                 for c in chans}}
        self._net = None
        self._nodes: dict[int, Any] = {}
        self._rpdo = None
        self._rpdo_vars: list[Any] = []
        self._lock = threading.Condition()
        self._sync_gen = 0
        self._positions: dict[str, tuple[int, int]] = {}     # axis -> (sync gen, raw)
        self._heartbeats: dict[int, tuple[int, float]] = {}  # node -> (state, monotonic)
        self._emcy: list[tuple[int, Any]] = []
        self.emcy_log: list[dict] = []
        self._last_beat = -1e9
        self._doing = "starting"
        self.syncs = 0
        self.last_z: dict[str, pwm.ZCommand] = {}

    # -- configuration ----------------------------------------------------------------
    @staticmethod
    def _eds_path(cfg: RigConfig, given: str | None, default: Path, where: str,
                  key: str) -> Path:
        p = default if given is None else Path(given)
        if not p.is_absolute():
            p = Path(cfg.path).parent / p
        if not p.is_file():
            raise InvalidConfig(f"{where} {key}: no EDS file {p}")
        return p

    @staticmethod
    def _load_od(path: Path, node_id: int, where: str) -> Any:
        import canopen

        try:
            return canopen.import_od(str(path), node_id)
        except Exception as e:  # noqa: BLE001 - a malformed EDS, whatever the parser says
            raise InvalidConfig(f"{where}: cannot read the EDS {path}: {e}") from None

    def _check_objects(self, where: str) -> None:
        """Every object the driver uses exists in the EDS (a module without the PWM object
        is refused here, naming it, rather than by the device at start-up)."""
        s = self.settings
        need = [(PRODUCER_HEARTBEAT, None, "producer heartbeat time"),
                (CONSUMER_HEARTBEAT, 1, "consumer heartbeat time (the module's watchdog)"),
                (RPDO_COMM + s.rpdo - 1, 1, f"RPDO{s.rpdo} communication parameter"),
                (RPDO_MAP + s.rpdo - 1, len(self.layout), f"RPDO{s.rpdo} mapping parameter")]
        for c in self.channels.values():
            if c.output == "analog":
                need += [(ANALOG_OUT, c.analog_out, "write analogue output 16-bit"),
                         (ANALOG_ERROR_MODE, c.analog_out, "analogue output error mode"),
                         (ANALOG_ERROR_VALUE, c.analog_out, "analogue output error value")]
            else:
                need += [(DIGITAL_OUT, c.digital_out, "write digital output 8-bit"),
                         (DIGITAL_ERROR_MODE, c.digital_out, "digital output error mode"),
                         (DIGITAL_ERROR_VALUE, c.digital_out, "digital output error value"),
                         (s.pwm_period_index, c.pwm_out, "PWM period (manufacturer-"
                                                         "specific, pwm_period_index)"),
                         (s.pwm_level_index, c.pwm_out, "PWM level (pwm_level_index)"),
                         (s.pwm_error_index, c.pwm_out, "PWM error level (pwm_error_index)")]
        self._require(self._io_od, need, self.io_eds, where)
        for od in self._encoder_ods.values():
            self._require(od, [(POSITION, None, "position value"),
                               (PRODUCER_HEARTBEAT, None, "producer heartbeat time"),
                               (TPDO_COMM + s.tpdo - 1, 2, f"TPDO{s.tpdo} communication "
                                                           f"parameter"),
                               (TPDO_MAP + s.tpdo - 1, 1, f"TPDO{s.tpdo} mapping parameter")],
                          self.encoder_eds, where)

    @staticmethod
    def _require(od: Any, need: list, path: Path, where: str) -> None:
        for index, sub, what in need:
            obj = od.get(index)
            ok = obj is not None
            if ok and sub is not None:
                ok = hasattr(obj, "subindices") and sub in obj.subindices
            if not ok:
                at = f"0x{index:04X}" + (f" sub {sub}" if sub is not None else "")
                raise InvalidConfig(f"{where}: {path.name} has no {at} ({what}); this back "
                                    f"end needs it (docs/drivers.md)")

    # -- callbacks (the library's notifier thread) -----------------------------------
    def _on_heartbeat(self, node_id: int, state: int) -> None:
        with self._lock:
            self._heartbeats[node_id] = (state, time.monotonic())

    def _on_emcy(self, node_id: int, entry: Any) -> None:
        with self._lock:
            self._emcy.append((node_id, entry))

    def _on_position(self, axis: str, var: Any, pdo_map: Any) -> None:
        raw = var.raw
        with self._lock:
            self._positions[axis] = (self._sync_gen, raw)
            self._lock.notify_all()

    # -- start-up ---------------------------------------------------------------------
    def _open(self) -> None:
        import can
        import canopen

        s = self.settings
        net = canopen.Network()
        net.NOTIFIER_CYCLE = 0.05                 # close() waits at most this for the thread
        kw = dict(s.bus.bus_options)
        if s.bus.bitrate is not None:
            kw["bitrate"] = s.bus.bitrate
        try:
            net.connect(interface=s.bus.interface, channel=s.bus.channel, **kw)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise LinkLost(f"canopen driver: cannot open {s.bus.interface}:{s.bus.channel}: "
                           f"{e}") from None
        self._net = net
        with self._lock:
            self._positions.clear()
            self._heartbeats.clear()
            self._emcy.clear()
        self._nodes = {}
        for node_id, od in ((s.io_node, self._io_od), *self._encoder_ods.items()):
            node = canopen.RemoteNode(node_id, od)
            net.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = s.sdo_timeout_s
            node.nmt.add_heartbeat_callback(lambda st, n=node_id: self._on_heartbeat(n, st))
            node.emcy.add_callback(lambda e, n=node_id: self._on_emcy(n, e))
            self._nodes[node_id] = node
        for node in self._nodes.values():
            node.nmt.state = "PRE-OPERATIONAL"
        try:
            for c in self.channels.values():
                self._configure_encoder(self._nodes[c.encoder_node], c)
            self._configure_module(self._nodes[s.io_node])
        except _Refused as e:
            raise DeviceRefused(f"canopen driver: {e}") from None
        except canopen.SdoCommunicationError as e:
            raise LinkLost(f"canopen driver: {self._doing}: no SDO answer within "
                           f"{s.sdo_timeout_s * 1e3:.0f} ms ({e})") from None
        for c in self.channels.values():
            self._nodes[c.encoder_node].nmt.state = "OPERATIONAL"
        self._nodes[s.io_node].nmt.state = "OPERATIONAL"
        self._beat(force=True)
        self._await_operational()

    def _sdo(self, node: Any, index: int, sub: int | None, value: int, what: str) -> None:
        """Write ``value`` to ``index``:``sub`` of ``node`` by SDO (an abort: _Refused)."""
        import canopen

        at = f"0x{index:04X}" + (f":{sub:02X}" if sub is not None else "")
        self._doing = f"node {node.id} ({self.role[node.id]}): writing {at} ({what})"
        try:
            obj = node.sdo[index] if sub is None else node.sdo[index][sub]
            obj.raw = value
        except canopen.SdoAbortedError as e:
            raise _Refused(f"node {node.id} ({self.role[node.id]}) refused writing {at} "
                           f"({what}) = {value}: SDO abort {e}") from None

    def _read_sdo(self, node: Any, index: int, sub: int | None, what: str) -> int:
        import canopen

        at = f"0x{index:04X}" + (f":{sub:02X}" if sub is not None else "")
        self._doing = f"node {node.id} ({self.role[node.id]}): reading {at} ({what})"
        try:
            return (node.sdo[index] if sub is None else node.sdo[index][sub]).raw
        except canopen.SdoAbortedError as e:
            raise _Refused(f"node {node.id} ({self.role[node.id]}) refused reading {at} "
                           f"({what}): SDO abort {e}") from None

    def _check_profile(self, node: Any, profile: int) -> None:
        if not self.settings.check_device_type:
            return
        t = self._read_sdo(node, DEVICE_TYPE, None, "device type")
        if t & 0xFFFF != profile:
            raise _Refused(f"node {node.id} is not a CiA {profile} device: device type "
                           f"0x{t:08X} (profile {t & 0xFFFF}); check its node ID")

    def _disable_other_pdos(self, node: Any, pdos: Any, keep: int, comm_base: int) -> None:
        """Every PDO but ``keep`` made invalid (bit 31 of its COB-ID): no unplanned
        traffic, no stale mapping applied (a PDO already invalid is left alone)."""
        for n in pdos.map:
            if n == keep:
                continue
            cob = self._read_sdo(node, comm_base + n - 1, 1, f"PDO{n} COB-ID")
            if not cob & (1 << 31):
                self._sdo(node, comm_base + n - 1, 1, cob | (1 << 31), f"PDO{n} COB-ID, off")

    def _save_pdo(self, node: Any, m: Any, what: str) -> None:
        """The library's PDO save (disable, transmission type, mapping, enable) by SDO."""
        import canopen

        self._doing = f"node {node.id} ({self.role[node.id]}): configuring {what}"
        try:
            m.save()
        except canopen.SdoAbortedError as e:
            raise _Refused(f"node {node.id} ({self.role[node.id]}) refused the {what} "
                           f"configuration: SDO abort {e}") from None

    def _configure_encoder(self, node: Any, ch: Channel) -> None:
        s = self.settings
        self._check_profile(node, PROFILE_ENCODER)
        self._sdo(node, PRODUCER_HEARTBEAT, None, s.heartbeat_ms, "producer heartbeat time")
        self._disable_other_pdos(node, node.tpdo, s.tpdo, TPDO_COMM)
        m = node.tpdo[s.tpdo]
        m.clear()
        var = m.add_variable(POSITION, 0, 32)
        m.cob_id = m.predefined_cob_id or (0x180 + node.id)
        m.trans_type = SYNC_TRANSMISSION
        m.enabled = True
        self._save_pdo(node, m, f"TPDO{s.tpdo} (position value on every SYNC)")
        m.add_callback(lambda pm, a=ch.axis, v=var: self._on_position(a, v, pm))

    def _configure_module(self, node: Any) -> None:
        s = self.settings
        self._check_profile(node, PROFILE_IO)
        self._sdo(node, PRODUCER_HEARTBEAT, None, s.heartbeat_ms, "producer heartbeat time")
        # the hardware watchdog: error values first, then the heartbeat it watches
        for c in self.channels.values():
            if c.output == "analog":
                self._sdo(node, ANALOG_ERROR_MODE, c.analog_out, 1, "analogue output error "
                          "mode: the error value")
                self._sdo(node, ANALOG_ERROR_VALUE, c.analog_out, 0, "analogue output error "
                          "value: 0 V")
            else:
                self._sdo(node, DIGITAL_ERROR_MODE, c.digital_out, 0xFF, "digital output "
                          "error mode: every bit")
                self._sdo(node, DIGITAL_ERROR_VALUE, c.digital_out, 0, "digital output error "
                          "value: low")
                self._sdo(node, s.pwm_error_index, c.pwm_out, 0, "PWM error level: enable low")
                self._sdo(node, s.pwm_period_index, c.pwm_out, self.pwm.period_samples,
                          "PWM period, saw-tooth samples")
        self._sdo(node, CONSUMER_HEARTBEAT, 1,
                  consumer_entry(s.master_node, self.module_watchdog_ms),
                  f"consumer heartbeat time: node {s.master_node}, {self.module_watchdog_ms} ms")
        values, _ = self._values({})
        for (index, sub), v in values.items():
            self._sdo(node, index, sub, v, "output zero")
        self._disable_other_pdos(node, node.rpdo, s.rpdo, RPDO_COMM)
        m = node.rpdo[s.rpdo]
        m.clear()
        self._rpdo_vars = [m.add_variable(index, sub, bits) for index, sub, bits in self.layout]
        m.cob_id = m.predefined_cob_id or (0x200 + node.id)
        m.trans_type = s.rpdo_transmission
        m.enabled = True
        self._save_pdo(node, m, f"RPDO{s.rpdo} (the outputs)")
        self._rpdo = m

    def _await_operational(self) -> None:
        s = self.settings
        deadline = time.monotonic() + s.boot_timeout_s
        while True:
            with self._lock:
                hb = dict(self._heartbeats)
            late = [n for n in self._nodes if hb.get(n, (None,))[0] != OPERATIONAL]
            if not late:
                return
            if time.monotonic() > deadline:
                raise HeartbeatLost(
                    "canopen driver: after the NMT start no OPERATIONAL heartbeat within "
                    f"{s.boot_timeout_s:g} s from " + ", ".join(
                        f"node {n} ({self.role[n]}, {self._state_name(hb.get(n))})"
                        for n in late))
            self._beat()
            time.sleep(0.002)

    @staticmethod
    def _state_name(hb: tuple[int, float] | None) -> str:
        from canopen.nmt import NMT_STATES

        if hb is None:
            return "no heartbeat"
        return NMT_STATES.get(hb[0], f"state {hb[0]}")

    # -- the cycle --------------------------------------------------------------------
    def _beat(self, force: bool = False) -> None:
        """This host's heartbeat (the module's watchdog), at most every 5 ms."""
        now = time.monotonic()
        if force or now - self._last_beat >= 0.005:
            self._net.send_message(HEARTBEAT_BASE + self.settings.master_node,
                                   bytes((OPERATIONAL,)))
            self._last_beat = now

    def _check_nodes(self) -> None:
        """An EMCY or a missing / non-operational heartbeat is a fault."""
        s = self.settings
        now = time.monotonic()
        with self._lock:
            emcy, self._emcy = self._emcy, []
            hb = dict(self._heartbeats)
        for node_id, e in emcy:
            entry = {"node": node_id, "code": e.code, "register": e.register,
                     "data": bytes(e.data).hex()}
            self.emcy_log = (self.emcy_log + [entry])[-20:]
            if e.code & 0xFF00 == 0:
                continue                           # "error reset / no error"
            what = EMCY_CODES.get(e.code) or e.get_desc() or "device specific"
            raise DeviceEmergency(f"canopen driver: EMCY from node {node_id} "
                                  f"({self.role[node_id]}): code 0x{e.code:04X} ({what}), "
                                  f"error register 0x{e.register:02X}")
        for node_id in self._nodes:
            h = hb.get(node_id)
            if h is None or now - h[1] > s.heartbeat_timeout_s:
                age = "none received" if h is None else f"last {(now - h[1]) * 1e3:.0f} ms ago"
                raise HeartbeatLost(f"canopen driver: heartbeat of node {node_id} "
                                    f"({self.role[node_id]}) lost: {age} (limit "
                                    f"{s.heartbeat_timeout_s * 1e3:.0f} ms)")
            if h[0] != OPERATIONAL:
                raise HeartbeatLost(f"canopen driver: node {node_id} ({self.role[node_id]}) "
                                    f"reports {self._state_name(h)}, not OPERATIONAL")

    def _read(self) -> Reading:
        s = self.settings
        self._check_nodes()
        with self._lock:
            self._sync_gen += 1
            gen = self._sync_gen
        t_sync = time.monotonic()
        self._net.sync.transmit()
        self.syncs += 1
        self._beat()
        deadline = t_sync + s.timeout_s
        with self._lock:
            while True:
                waiting = [a for a in self.axes if self._positions.get(a, (0,))[0] != gen]
                remaining = deadline - time.monotonic()
                if not waiting or remaining <= 0:
                    break
                self._lock.wait(remaining)
            got = dict(self._positions)
        if waiting:
            raise LinkLost("canopen driver: no position within "
                           f"{s.timeout_s * 1e3:.0f} ms of the SYNC from " + ", ".join(
                               f"node {self.channels[a].encoder_node} ({a} encoder)"
                               for a in waiting))
        counts = {a: counts_of(got[a][1], self.channels[a]) for a in self.axes}
        return Reading(t_sync, counts)

    def _values(self, commands: Mapping[str, float]
                ) -> tuple[dict[tuple[int, int], int], dict[str, pwm.ZCommand]]:
        s = self.settings
        return output_values(self.channels, commands, self.pwm, s.dac_full_scale,
                             s.pwm_level_index, s.pwm.speed_level, s.pwm.max_duty)

    def _send_outputs(self, commands: Mapping[str, float]) -> None:
        values, zs = self._values(commands)
        for var, (index, sub, _) in zip(self._rpdo_vars, self.layout, strict=True):
            var.raw = values[(index, sub)]
        self._rpdo.transmit()
        self.last_z = zs
        self._beat()

    def _write(self, commands: Mapping[str, float]) -> None:
        self._send_outputs(commands)

    def _stop(self) -> None:
        if self._net is not None and self._rpdo is not None:
            self._send_outputs({})

    def _close(self) -> None:
        net, self._net = self._net, None
        if net is None:
            return
        try:
            for node in self._nodes.values():   # CiA 401: stopped = outputs at error values
                node.nmt.state = "STOPPED"
        except Exception:  # noqa: BLE001 - the bus may be what failed; disconnect anyway
            pass
        finally:
            self._rpdo = None
            net.disconnect()

    def reset(self) -> Reading:
        """Clear a latched fault: the whole CANopen start-up again (a node that lost its
        heartbeat or rebooted is configured anew), then a fresh reading."""
        self.open()
        return self.read()

    def min_step(self) -> float:
        """Twice the bus time of a cycle (SYNC, the positions, the outputs, the heartbeats)
        at the configured bit rate (500 kbit/s if unset): the bus stays under half load."""
        s = self.settings
        rate = s.bus.bitrate or 500_000
        bits = frame_bits(0) + len(self.channels) * frame_bits(4) \
            + frame_bits(sum(b for *_, b in self.layout) // 8) + frame_bits(1)
        per_s = (1 + len(self.channels)) * frame_bits(1) * 1e3 / s.heartbeat_ms
        return 2.0 * bits / max(1.0, rate - per_s)

    def _detail(self) -> dict:
        now = time.monotonic()
        with self._lock:
            hb = dict(self._heartbeats)
        s = self.settings
        return {"interface": s.bus.interface, "channel": str(s.bus.channel),
                "syncs": self.syncs, "module_watchdog_ms": self.module_watchdog_ms,
                "nodes": {str(n): {"role": self.role[n], "state": self._state_name(hb.get(n)),
                                   "heartbeat_age_ms": (now - hb[n][1]) * 1e3 if n in hb
                                   else None} for n in self._nodes},
                "emcy": list(self.emcy_log),
                "rpdo": [f"0x{i:04X}:{sub:02X}/{b}" for i, sub, b in self.layout],
                "pwm": {"carrier_hz": self.pwm.carrier_hz,
                        "period_samples": self.pwm.period_samples,
                        "duty_step": self.pwm.duty_step},
                "z": {a: {"duty": z.duty, "direction": z.direction, "level": z.level}
                      for a, z in self.last_z.items()}}
