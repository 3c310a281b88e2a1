"""A simulated CANopen rig on python-can's virtual bus: a CiA 401 I/O module and one CiA 406
encoder per axis, each the ``canopen`` library's own slave, :class:`canopen.LocalNode` (its
SDO server, NMT slave with heartbeat producer, EMCY producer and PDO maps), built from the
EDS files the driver ships (config/canopen/), driving the loopback plant (the App. D models,
the only stand-in for hardware). No frame is made by hand here: every frame is the library's.

What a LocalNode leaves to the device's application is here, read from the node's own
object dictionary (facts and assumptions: docs/drivers.md, "CANopen facts"):

* encoders: on a SYNC, in OPERATIONAL, each valid TPDO with a synchronous transmission type
  (1 .. 240: every n-th SYNC) is filled (0x6004 = the plant's position, scaled) and sent;
* the module: an RPDO received in OPERATIONAL writes its mapped objects (type 254/255 at once,
  0 .. 240 at the next SYNC); the terminals follow 0x6411, 0x6200 and the PWM objects
  (0x2100 period, 0x2101 level) outside the error state; in the error state (a consumer
  heartbeat event, 0x1016, or NMT stopped) each output with its error mode set takes its
  error value (0x6443/0x6444, 0x6206/0x6207, the PWM error level 0x2102), later writes
  reach no terminal until an NMT start; the heartbeat event also sends EMCY 0x8130 and,
  per 0x1029 sub 1 = 0, takes an OPERATIONAL module to PRE-OPERATIONAL;
* a PDO mapping entry naming an object the EDS does not allow in a PDO is refused (SDO
  abort 0x06040041), as is one naming no object (0x06020000).

Faults: :attr:`CANopenRigSim.cut` (the cable: nothing in, nothing out),
:meth:`stop_heartbeat`, :meth:`emergency`, :meth:`refuse` (an SDO abort for one object),
:meth:`jump`, :meth:`stick`.
"""

from __future__ import annotations

import threading
import time

import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from shovel.config import settings
from shovel.config.validate import as_table
from shovel.drivers import pwm
from shovel.drivers.canopen_io import (
    ANALOG_ERROR_MODE,
    ANALOG_ERROR_VALUE,
    ANALOG_OUT,
    CONSUMER_HEARTBEAT,
    DIGITAL_ERROR_MODE,
    DIGITAL_ERROR_VALUE,
    DIGITAL_OUT,
    ENCODER_EDS,
    HEARTBEAT_BASE,
    IO_EDS,
    POSITION,
    Channel,
    position_of,
)
from shovel.planning.control.models import load_models
from shovel.planning.control.plant import LoopbackPlant

PWM_PERIOD, PWM_LEVEL, PWM_ERROR = 0x2100, 0x2101, 0x2102
EMCY_HEARTBEAT = 0x8130            # CiA 301: life guard error or heartbeat error
ERROR_REGISTER_COMMUNICATION = 0x11  # 0x1001: bit 0 generic, bit 4 communication


class _Periodic:
    """A periodic frame (the NMT slave's heartbeat) sent by the simulator's own thread, so
    that a cut cable silences it too (the interface of canopen's PeriodicMessageTask)."""

    def __init__(self, wire: _Wire, can_id: int, data: bytes, period: float) -> None:
        self.wire, self.can_id, self.data, self.period = wire, can_id, bytes(data), period
        self.next = time.monotonic()
        self.stopped = False

    def stop(self) -> None:
        self.stopped = True

    def update(self, data: bytes) -> None:
        self.data = bytes(data)


class _Wire(canopen.Network):
    """The simulator's network: the library's, with a cable that can be cut."""

    NOTIFIER_CYCLE = 0.05

    def __init__(self) -> None:
        super().__init__()
        self.cut = False
        self.tasks: list[_Periodic] = []

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.cut:
            super().notify(can_id, data, timestamp)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if not self.cut:
            super().send_message(can_id, data, remote)

    def send_periodic(self, can_id, data, period, remote=False):  # noqa: ANN001
        task = _Periodic(self, can_id, bytes(data or b""), period)
        self.tasks.append(task)
        return task

    def tick(self, now: float) -> None:
        self.tasks = [t for t in self.tasks if not t.stopped]
        for t in self.tasks:
            if now >= t.next:
                t.next = max(t.next + t.period, now - t.period)
                self.send_message(t.can_id, t.data)


class CANopenRigSim:
    """The module (node ``io_node``) and the encoders of ``channels`` on ``channel``."""

    def __init__(self, cfg, channel: str, initial_counts=None, channels=None,
                 io_node: int = 0x10, sample_hz: float = 25000.0,
                 dac_full_scale: int = 32767) -> None:
        wiring = {a: as_table(c) for a, c in settings.DEFAULT_CANOPEN_CHANNELS.items()}
        for a, v in (channels or {}).items():
            wiring[a] = {**wiring.get(a, {}), **v}
        self.channels = {a: Channel(a, w["encoder_node"], w.get("output", "analog"),
                                    w.get("analog_out", 1), w.get("pwm_out", 1),
                                    w.get("digital_out", 1), w.get("speed_bit", 0),
                                    w.get("direction_bit", 1), w.get("encoder_scale", 1.0),
                                    w.get("encoder_offset", 0.0),
                                    -1.0 if w.get("sign", 1.0) < 0 else 1.0)
                         for a, w in wiring.items() if a in cfg.axes}
        axes = list(self.channels)
        start = {a: (cfg.axes[a].counts_min + cfg.axes[a].counts_max) / 2 for a in axes}
        start.update(initial_counts or {})
        self.plant = LoopbackPlant(load_models(cfg.models_path, axes), 0.001, start,
                                   limits={a: (cfg.axes[a].counts_min, cfg.axes[a].counts_max)
                                           for a in axes})
        self.sample_hz, self.dac = sample_hz, dac_full_scale
        self.offsets: dict[str, int] = {}
        self._lock = threading.RLock()
        self._phase = 0
        self._t0 = time.monotonic()
        self.wire = _Wire()
        self.wire.connect(interface="virtual", channel=channel)
        self.module = self._node(io_node, str(IO_EDS))
        self.encoders = {c.encoder_node: self._node(c.encoder_node, str(ENCODER_EDS))
                         for c in self.channels.values()}
        self._axis_of = {c.encoder_node: a for a, c in self.channels.items()}
        self._refused: dict[tuple[int, int, int], int] = {}
        self.held: dict[tuple[int, int], int] = {}      # the module's terminal values
        self.error_state = False
        self.heartbeat_events = 0
        self.emcy_sent: list[tuple[int, int]] = []
        self.syncs = 0
        self.rpdos = 0
        self._sync_count: dict[int, int] = {}
        self._pending: dict[int, bytes] = {}            # synchronous RPDOs, for the next SYNC
        self._consumers: dict[int, dict] = {}           # 0x1016 sub -> node, ms, active, last
        self._load_terminals()
        self.wire.subscribe(0x80, self._on_sync)
        self.wire.subscribe(0, self._on_nmt)
        for n in self.all_nodes():
            n.add_write_callback(lambda n=n, **kw: self._on_write(n, **kw))
            n.add_read_callback(lambda n=n, **kw: self._on_read(n, **kw))
            n.nmt.send_command(0x81)                    # boot: INITIALISING, boot-up frame
            n.nmt.send_command(0x80)                    # ... then PRE-OPERATIONAL
            self._load_pdos(n)
        for m in self.module.rpdo.map.values():
            m.add_callback(self._on_rpdo)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="canopen-rig", daemon=True)
        self._thread.start()

    def _node(self, node_id: int, eds: str) -> canopen.LocalNode:
        node = canopen.LocalNode(node_id, canopen.import_od(eds, node_id))
        self.wire.add_node(node)
        return node

    def all_nodes(self) -> list[canopen.LocalNode]:
        return [self.module, *self.encoders.values()]

    # -- controls and views (tests) -----------------------------------------------------
    @property
    def cut(self) -> bool:
        return self.wire.cut

    @cut.setter
    def cut(self, v: bool) -> None:
        self.wire.cut = bool(v)

    def value(self, node_id: int, index: int, sub: int | None = None):
        """An object of a node's dictionary as the node holds it (written or default)."""
        node = self.module if node_id == self.module.id else self.encoders[node_id]
        obj = node.sdo[index] if sub is None else node.sdo[index][sub]
        return obj.raw

    def preset(self, node_id: int, index: int, sub: int, value) -> None:
        """Set an object as a previous configuration would have left it (stored values)."""
        node = self.module if node_id == self.module.id else self.encoders[node_id]
        node.sdo[index][sub].raw = value

    def state(self, node_id: int) -> str:
        node = self.module if node_id == self.module.id else self.encoders[node_id]
        return node.nmt.state

    def terminal(self, index: int, sub: int) -> int:
        with self._lock:
            return self.held.get((index, sub), 0)

    def refuse(self, node_id: int, index: int, sub: int, code: int = 0x06090030) -> None:
        """The node answers a write of ``index``:``sub`` with an SDO abort ``code``."""
        self._refused[(node_id, index, sub)] = code

    def stop_heartbeat(self, node_id: int) -> None:
        node = self.module if node_id == self.module.id else self.encoders[node_id]
        node.nmt.stop_heartbeat()

    def emergency(self, node_id: int, code: int, register: int = 0x01) -> None:
        node = self.module if node_id == self.module.id else self.encoders[node_id]
        node.emcy.send(code, register)
        self.emcy_sent.append((node_id, code))

    def jump(self, axis: str, counts: int = 500) -> None:
        with self._lock:
            self.offsets[axis] = self.offsets.get(axis, 0) + counts

    def stick(self, axis: str) -> None:
        with self._lock:
            self.plant.hold(axis)
            self.plant.stuck.add(axis)

    def heal(self) -> None:
        with self._lock:
            self.cut = False
            self.offsets.clear()
            self.plant.stuck.clear()

    def drive(self, axis: str) -> float:
        """The amplifier input of ``axis`` now, averaged over one carrier period."""
        with self._lock:
            return self._drive(axis, None)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.wire.disconnect()

    # -- the devices' applications ------------------------------------------------------
    def _on_read(self, node, index, subindex, od):  # noqa: ANN001
        if index == POSITION and node.id in self._axis_of:
            with self._lock:
                self._advance()
                return self._position(self._axis_of[node.id])
        return None

    def _on_write(self, node, index, subindex, od, data):  # noqa: ANN001
        code = self._refused.get((node.id, index, subindex))
        if code is not None:
            raise SdoAbortedError(code)
        value = od.decode_raw(data)
        if (0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00) and subindex and value:
            self._check_mapping(node, value)
        if node is self.module:
            with self._lock:
                if index == CONSUMER_HEARTBEAT:
                    self._set_consumer(subindex, value)
                elif index in (ANALOG_OUT, DIGITAL_OUT, PWM_LEVEL, PWM_PERIOD) \
                        and not self.error_state:
                    self._advance()
                    self.held[(index, subindex)] = value

    @staticmethod
    def _check_mapping(node, entry: int) -> None:  # noqa: ANN001
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        od = node.object_dictionary
        obj = od.get(index)
        if obj is None:
            raise SdoAbortedError(0x06020000)            # object does not exist
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            if sub not in obj.subindices:
                raise SdoAbortedError(0x06090011)        # sub-index does not exist
            obj = obj[sub]
        if not obj.pdo_mappable or len(obj) != bits:
            raise SdoAbortedError(0x06040041)            # cannot be mapped to the PDO

    def _load_terminals(self) -> None:
        for index in (ANALOG_OUT, DIGITAL_OUT, PWM_LEVEL, PWM_PERIOD):
            for sub in self.module.object_dictionary[index].subindices:
                if sub:
                    self.held[(index, sub)] = self.value(self.module.id, index, sub)

    def _load_pdos(self, node) -> None:  # noqa: ANN001
        """Read the node's PDO configuration from its own dictionary (as a device does when
        it enters OPERATIONAL), re-subscribing a changed COB-ID."""
        for pdos in (node.rpdo, node.tpdo):
            for m in pdos.map.values():
                old = m.cob_id if m.enabled else None
                m.read()
                if old is not None and (not m.enabled or old != m.cob_id):
                    try:
                        self.wire.unsubscribe(old, m.on_message)
                    except (KeyError, ValueError):
                        pass

    def _on_nmt(self, can_id, data, timestamp) -> None:  # noqa: ANN001
        cmd, target = data[0], data[1]
        for n in self.all_nodes():
            if target not in (0, n.id):
                continue
            if cmd == 0x01:                              # start: PDOs as now configured
                self._load_pdos(n)
                if n is self.module:
                    with self._lock:
                        self.error_state = False
            elif cmd == 0x02 and n is self.module:       # stop: CiA 401 error values
                with self._lock:
                    self._enter_error_state()

    def _on_sync(self, can_id, data, timestamp) -> None:  # noqa: ANN001
        with self._lock:
            self.syncs += 1
            self._advance()
            for mapno, payload in list(self._pending.items()):
                self._apply_rpdo(self.module.rpdo.map[mapno], payload)
            self._pending.clear()
            for node_id, node in self.encoders.items():
                if node.nmt.state != "OPERATIONAL":
                    continue
                k = self._sync_count[node_id] = self._sync_count.get(node_id, 0) + 1
                raw = self._position(self._axis_of[node_id])
                for m in node.tpdo.map.values():
                    if not m.enabled or not 1 <= (m.trans_type or 0) <= 240 \
                            or k % m.trans_type:
                        continue
                    for var in m.map:
                        if var.index == POSITION:
                            var.raw = raw
                    m.transmit()

    def _on_rpdo(self, m) -> None:  # noqa: ANN001
        if self.module.nmt.state != "OPERATIONAL" or not m.enabled:
            return                                       # PDOs only in OPERATIONAL
        with self._lock:
            self.rpdos += 1
            if m.trans_type is not None and m.trans_type <= 240:
                mapno = next(k for k, v in self.module.rpdo.map.items() if v is m)
                self._pending[mapno] = bytes(m.data)
            else:
                self._apply_rpdo(m, bytes(m.data))

    def _apply_rpdo(self, m, payload: bytes) -> None:  # noqa: ANN001
        m.data = bytearray(payload)
        for var in m.map:
            if var.length:
                self.module.set_data(var.index, var.subindex, var.get_data())

    # -- heartbeat consumer and the error state -----------------------------------------
    def _set_consumer(self, sub: int, value: int) -> None:
        old = self._consumers.pop(sub, None)
        if old is not None:
            self.wire.unsubscribe(HEARTBEAT_BASE + old["node"], old["callback"])
        node, ms = (value >> 16) & 0xFF, value & 0xFFFF
        if node and ms:
            entry = {"node": node, "ms": ms, "active": False, "last": 0.0}

            def seen(can_id, data, timestamp, e=entry):  # noqa: ANN001
                with self._lock:
                    if data and data[0] != 0:            # a heartbeat (not a boot-up)
                        e["active"], e["last"] = True, time.monotonic()
            entry["callback"] = seen
            self._consumers[sub] = entry
            self.wire.subscribe(HEARTBEAT_BASE + node, seen)

    def _check_consumers(self, now: float) -> None:
        for e in self._consumers.values():
            if e["active"] and now - e["last"] > e["ms"] / 1000.0:
                e["active"] = False                      # monitoring resumes on a heartbeat
                self.heartbeat_events += 1
                self._enter_error_state()
                self.module.emcy.send(EMCY_HEARTBEAT, ERROR_REGISTER_COMMUNICATION)
                self.emcy_sent.append((self.module.id, EMCY_HEARTBEAT))
                if self.value(self.module.id, 0x1029, 1) == 0 \
                        and self.module.nmt.state == "OPERATIONAL":
                    self.module.nmt.send_command(0x80)  # to PRE-OPERATIONAL

    def _enter_error_state(self) -> None:
        self._advance()
        self.error_state = True
        m = self.module.id
        for (index, sub) in list(self.held):
            if index == ANALOG_OUT and self.value(m, ANALOG_ERROR_MODE, sub) == 1:
                ev = self.value(m, ANALOG_ERROR_VALUE, sub)
                self.held[(index, sub)] = int(np.int16(ev >> 16))   # left-adjusted INTEGER32
            elif index == DIGITAL_OUT:
                mask = self.value(m, DIGITAL_ERROR_MODE, sub)
                self.held[(index, sub)] = (self.held[(index, sub)] & ~mask & 0xFF) | \
                    (self.value(m, DIGITAL_ERROR_VALUE, sub) & mask)
            elif index == PWM_LEVEL:
                self.held[(index, sub)] = self.value(m, PWM_ERROR, sub)

    # -- the plant ----------------------------------------------------------------------
    def _position(self, axis: str) -> int:
        c = self.plant.counts()[axis] + self.offsets.get(axis, 0)
        return position_of(c, self.channels[axis])

    def _drive(self, axis: str, n_samples: int | None) -> float:
        ch = self.channels[axis]
        if ch.output == "analog":
            return ch.sign * self.held.get((ANALOG_OUT, ch.analog_out), 0) / self.dac
        period = self.held.get((PWM_PERIOD, ch.pwm_out), 0)
        level = self.held.get((PWM_LEVEL, ch.pwm_out), 0)
        if period <= 0 or level <= 0:
            return 0.0
        n = n_samples or period
        duty = float(np.mean(pwm.enable_signal(level, period, n, self._phase)))
        direction = (self.held.get((DIGITAL_OUT, ch.digital_out), 0) >> ch.direction_bit) & 1
        return ch.sign * (-duty if direction else duty)

    def _advance(self) -> None:
        n = int((time.monotonic() - self._t0) / self.plant.internal_dt) - self.plant.n_steps
        per_step = max(1, int(round(self.sample_hz * self.plant.internal_dt)))
        for _ in range(max(0, min(n, 1000))):
            u = {a: self._drive(a, per_step) for a in self.channels}
            self._phase += per_step
            self.plant.steps(u, 1)

    def _serve(self) -> None:
        while not self._stop.is_set():
            time.sleep(0.001)
            now = time.monotonic()
            with self._lock:
                self._advance()
                self._check_consumers(now)
            self.wire.tick(now)
