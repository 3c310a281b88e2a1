"""The original RT100 controller boards over RS232 (pyserial), report ch. 2.

The servo loops run on the boards, so over serial the controller cannot send amplifier
voltages: this driver turns each normalized command ``u`` (the MPC's amplifier input)
into a position set point by integrating it as a velocity,

    sp[k] = sp[k-1] + u[k] * g * T,

where ``g`` is the axis's velocity gain at ``u = 1`` (from the App. D model: about 77
counts/s for the shoulder, 79 for z) and ``T`` the loop's step. The board's servo then
moves the axis at about the velocity the MPC's model predicts for ``u``. The set point
never leads the measured position by more than ``max_lead_counts`` (no wind-up when an
axis is held back) and never leaves the soft end-stop range. ``u = 0`` holds position.

One cycle is a position write and a position read per axis, 8 bytes an axis
(:func:`~shovel.drivers.rt100_protocol.serial_rate`); at 9600 baud the loop's step must
be at least :meth:`RT100SerialDriver.min_step` (the driver refuses a shorter ``[rig] step``
unless ``strict_step = false``).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from shovel.config.errors import InvalidConfig, LinkLost, ProtocolError
from shovel.drivers import rt100_protocol as proto
from shovel.drivers.base import Reading, SafeDriver, driver_settings

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig


class RT100SerialDriver(SafeDriver):
    """The RT100 boards on a serial port.

    Parameters
    ----------
    cfg
        The rig configuration and its ``[driver.serial]``
        (:class:`~shovel.config.settings.SerialConfig`).
    **options
        Any setting of ``[driver.serial]``, over the configured one: ``port`` (the serial
        device, ``/dev/ttyUSB0``, or any pyserial URL); ``axes`` (default the plane axes;
        each needs a controller); ``controllers`` (``{axis: [board, controller]}`` over
        :data:`~rt100_protocol.CONTROLLERS`); ``baudrate``, ``timeout_s``, ``turnaround_s``
        (line speed; how long to wait for a reply; the board's assumed reply latency, for
        the sustained rate only); ``counts_per_s`` (``{axis: g}`` velocity at ``u = 1``,
        default from the axis models); ``max_lead_counts`` (how far a set point may run
        ahead of the measured position, default ``3 g T``); ``stop_mode`` (``"dead"``,
        ``"ramp"``, ``"free"`` or ``"free_off"``: what stop sends); ``retries``
        (transactions retried, after flushing the line, on a protocol error);
        ``parameters`` (``{axis: {PARAM: value}}`` written at open, e.g. ``SPEED``,
        ``KP``); ``strict_step`` (refuse a loop step shorter than :meth:`min_step`);
        ``step`` (the loop's step ``T``, default ``[rig] step``: writes are expected once
        a step); the safety settings.
    """

    def __init__(self, cfg: RigConfig, **options: Any) -> None:
        s = driver_settings(cfg, "serial", **options)
        where = f"{cfg.path}: [driver.serial]"
        super().__init__(cfg, tuple(s.axes or cfg.plane), "serial", s.safety)
        ctrls = {**proto.CONTROLLERS, **{k: tuple(v) if isinstance(v, list | tuple) else (v,)
                                         for k, v in (s.controllers or {}).items()}}
        missing = [a for a in self.axes if a not in ctrls]
        if missing:
            raise InvalidConfig(f"{where}: no controller for axis {', '.join(missing)} "
                                f"(set controllers.{missing[0]} = [board, controller])")
        self.controllers = {}
        for a in self.axes:
            bc = ctrls[a]
            if len(bc) != 2 or not all(isinstance(v, int) and not isinstance(v, bool)
                                       for v in bc) \
                    or bc[0] not in (0, 1) or not 0 <= bc[1] < proto.MAX_CONTROLLERS:
                raise InvalidConfig(f"{where}: controllers.{a} must be [board 0|1, "
                                    f"controller 0..7], got {list(bc)}")
            self.controllers[a] = (bc[0], bc[1])
        try:
            self.stop_mode = proto.StopMode[s.stop_mode.upper()]
        except KeyError:
            raise InvalidConfig(f"{where}: stop_mode must be one of "
                                f"{', '.join(m.name.lower() for m in proto.StopMode)}") from None
        self.port, self.baudrate, self.timeout_s = s.port, s.baudrate, s.timeout_s
        self.turnaround_s, self.retries = s.turnaround_s, s.retries
        self.rate = proto.serial_rate(len(self.axes), self.baudrate, self.turnaround_s)
        self.step = float(cfg.step if s.step is None else s.step)
        if s.strict_step and self.step < self.rate.min_step:
            raise InvalidConfig(
                f"{where}: {len(self.axes)} axes take {self.rate.cycle_s * 1e3:.1f} ms a cycle "
                f"at {self.baudrate} baud ({self.rate.bytes} bytes); [rig] step "
                f"{self.step:g} s is shorter than the {self.rate.min_step:g} s this sustains")
        counts_per_s, max_lead_counts = s.counts_per_s, s.max_lead_counts
        if counts_per_s is None:
            from shovel.planning.control.models import load_models

            models = load_models(cfg.models_path, list(self.axes))
            counts_per_s = {a: models[a].velocity_gain() for a in self.axes}
        self.gain = {a: float(counts_per_s[a]) for a in self.axes}
        self.max_lead = {a: float(max_lead_counts) if max_lead_counts is not None
                         else 3 * self.gain[a] * self.step for a in self.axes}
        self.parameters = {a: dict(p) for a, p in (s.parameters or {}).items()}
        for a, ps in self.parameters.items():
            if a not in self.controllers:
                raise InvalidConfig(f"{where}: parameters for unknown axis {a!r}")
            for name in ps:
                if name.upper() not in proto.Param.__members__:
                    raise InvalidConfig(f"{where}: unknown parameter {name!r} "
                                        f"(one of {', '.join(proto.Param.__members__)})")
        self._serial = None
        self._board: int | None = None
        self._sp: dict[str, float] = {}
        self._pos: dict[str, int] = {}
        self.protocol_errors = 0
        self.transactions = 0
        self.status: dict[int, dict] = {}

    def min_step(self) -> float:
        """Shortest loop step (s) the line sustains for these axes (see ``self.rate``)."""
        return self.rate.min_step

    # -- the line ---------------------------------------------------------------------
    def _transact(self, tx: proto.Transaction) -> bytes:
        """Send ``tx`` and return its reply; flush and retry on garbage."""
        s = self._serial
        for attempt in range(self.retries + 1):
            if s.in_waiting:                      # bytes nobody asked for: garbage
                self.protocol_errors += 1
                s.reset_input_buffer()
            s.write(tx.request)
            reply = s.read(tx.reply_len)
            self.transactions += 1
            if len(reply) < tx.reply_len:
                raise LinkLost(f"serial driver: no reply to {tx.what} ({tx.request.hex()}) "
                               f"within {self.timeout_s * 1e3:.0f} ms on {self.port}")
            if tx.expect is None or reply[0] == tx.expect:
                return reply
            self.protocol_errors += 1
            time.sleep(min(self.timeout_s, 0.01))   # let the rest of the garbage arrive
            s.reset_input_buffer()
            if attempt == self.retries:
                raise ProtocolError(f"serial driver: {tx.what} answered {reply.hex()}, "
                                    f"expected {tx.expect:02x}")
        raise AssertionError("unreachable")

    def _select(self, board: int) -> None:
        if self._board == board:
            return
        try:
            now = proto.decode_board(self._transact(proto.query_board()))
            if now != board:
                self._transact(proto.switch_board())
                now = proto.decode_board(self._transact(proto.query_board()))
        except proto.ProtocolViolation as e:
            raise ProtocolError(f"serial driver: {e}") from None
        if now != board:
            raise ProtocolError(f"serial driver: board {board} not answering (got {now})")
        self._board = board

    def _position(self, axis: str) -> int:
        b, c = self.controllers[axis]
        lim = self.limits[axis]
        slack = self.safety.jump_allowance_counts + self.safety.soft_margin_counts + 100
        for attempt in range(self.retries + 1):
            self._select(b)
            value = proto.decode_position(self._transact(proto.read_position(c)))
            if lim.counts_min - slack <= value <= lim.counts_max + slack:
                return value
            self.protocol_errors += 1
            self._serial.reset_input_buffer()
            if attempt == self.retries:
                raise ProtocolError(f"serial driver: {axis} position {value} is not a "
                                    f"position of that axis (garbage on the line?)")
        raise AssertionError("unreachable")

    # -- back end ---------------------------------------------------------------------
    def _open(self) -> None:
        import serial

        if not self.port:
            raise InvalidConfig(f"{self.cfg.path}: [driver.serial] needs port = "
                                f"\"/dev/ttyUSB0\" (or a pyserial URL)")
        try:
            self._serial = serial.serial_for_url(
                self.port, baudrate=self.baudrate, bytesize=proto.BYTESIZE,
                parity=proto.PARITY, stopbits=proto.STOPBITS, timeout=self.timeout_s,
                write_timeout=self.timeout_s, xonxoff=False, rtscts=False, dsrdtr=False)
        except (serial.SerialException, ValueError, OSError) as e:
            raise LinkLost(f"serial driver: cannot open {self.port}: {e}") from None
        try:
            self._board = None
            self._serial.reset_input_buffer()
            for b in sorted({b for b, _ in self.controllers.values()}):
                self._select(b)
                self.status[b] = proto.decode_status(self._transact(proto.status()))
            for a, ps in self.parameters.items():
                b, c = self.controllers[a]
                self._select(b)
                for name, value in ps.items():
                    for tx in proto.write_parameter(c, proto.Param[name.upper()], int(value)):
                        self._transact(tx)
            self._pos = {a: self._position(a) for a in self.axes}
            self._sp = {a: float(p) for a, p in self._pos.items()}
        except proto.ProtocolViolation as e:
            raise ProtocolError(f"serial driver: {e}") from None
        except (serial.SerialException, OSError) as e:
            raise LinkLost(f"serial driver: {self.port}: {e}") from None

    def _read(self) -> Reading:
        t_first = None
        counts = {}
        for a in self.axes:
            counts[a] = self._position(a)
            if t_first is None:
                t_first = self._now()
        self._pos = counts
        return Reading(t_first, counts)

    def _write(self, commands: Mapping[str, float]) -> None:
        m = self.safety.soft_margin_counts
        for a in self.axes:
            u = commands[a]
            if u == 0.0:
                continue                       # the board holds the last set point
            lim, pos = self.limits[a], self._pos[a]
            sp = self._sp[a] + u * self.gain[a] * self.step
            sp = min(pos + self.max_lead[a], max(pos - self.max_lead[a], sp))
            sp = min(lim.counts_max - m, max(lim.counts_min + m, sp))
            self._sp[a] = sp
            b, c = self.controllers[a]
            self._select(b)
            self._transact(proto.write_position(c, round(sp)))

    def _stop(self) -> None:
        if self._serial is None:
            return
        for b in sorted({b for b, _ in self.controllers.values()}):
            self._select(b)
            self._transact(proto.stop(self.stop_mode))
        # the board now holds where it is; continue from the measured positions
        self._sp = {a: float(p) for a, p in self._pos.items()}

    def _close(self) -> None:
        s, self._serial = self._serial, None
        self._board = None
        if s is not None:
            s.close()

    def _detail(self) -> dict:
        return {"port": self.port, "baudrate": self.baudrate, "rate": self.rate.to_json(),
                "transactions": self.transactions, "protocol_errors": self.protocol_errors,
                "set_points": {a: round(v) for a, v in self._sp.items()},
                "board_status": {str(b): s for b, s in self.status.items()}}
