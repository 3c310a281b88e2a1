"""The original RT100 controller boards over RS232 (pyserial), report ch. 2.

The boards run the servo loops and their own trajectories, so over serial the controller
cannot send amplifier voltages: this driver turns each normalized command ``u`` (the MPC's
amplifier input) into a position target by integrating it as a velocity,

    sp[k] = sp[k-1] + u[k] * g * dt,

where ``g`` is the axis's velocity gain at ``u = 1`` (from the App. D model: about 77
counts/s for the shoulder, 79 for z) and ``dt`` the time since the last write (about the
loop's step). Each cycle a changed target is sent as a **move**, NEW_POSITION and start
(``rt100_protocol``: the reference's ``numeric`` and ``start``); the board's trajectory then
moves the axis at about the velocity the MPC's model predicts for ``u``. A target never
leads the measured position by more than ``max_lead_counts`` and never leaves the soft
end-stops; ``u = 0`` sends nothing (the board finishes its last target); a write of zeros
after a move **stops** the boards.

The line has one user, the daemon's loop thread. Every transaction's reply is checked; a
timeout or a garbled reply marks the line dirty, and before anything else is sent it is
resynchronised: the line left to settle, two ``0x00`` bytes end any frame a board may be
waiting on, the board selected again — so a stop is never taken as the arguments of a
half-received frame. A stop goes to both boards and is repeated (resynchronised first)
until each acknowledges it; an axis that moves after an acknowledged stop is a fault of its
own (``moved_after_stop``), found by the reads of a stopped loop and by :meth:`watch` in
fault. ``reset()`` closes and reopens the port (a USB adapter put back is a new device).

The counters mean nothing at power-on: homing (:meth:`home`, the reference's procedure)
defines them at the end stops; until then ``homed`` is False (the daemon refuses goals).
At open the board's turnaround is measured and the step the line sustains for these axes
(:func:`~shovel.drivers.rt100_protocol.serial_rate`) compared with the loop's: a step the
link cannot carry is refused (``link_too_slow``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Generator, Mapping
from typing import TYPE_CHECKING, Any, TypeVar

from shovel.config.errors import (
    AxisStalled,
    DriverFault,
    EncoderJump,
    HomingFailed,
    InvalidConfig,
    LinkLost,
    LinkTooSlow,
    MovedAfterStop,
    ProtocolError,
    StopFailed,
)
from shovel.drivers import rt100_protocol as proto
from shovel.drivers.base import Reading, SafeDriver, driver_settings, home_counts

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig

T = TypeVar("T")
#: the retries of a transaction in homing and jogging (slow procedures, no cycle to keep)
JOB_RETRIES = 3


class _NoReply(LinkLost):
    """A transaction not answered within the timeout (the port itself still works)."""


def default_axes(cfg: RigConfig) -> tuple[str, ...]:
    """Every configured axis, plane axes first (the controller drives them all)."""
    return tuple(cfg.plane) + tuple(a for a in cfg.axes if a not in cfg.plane)


class RT100SerialDriver(SafeDriver):
    """The RT100 boards on a serial port.

    Parameters
    ----------
    cfg
        The rig configuration and its ``[driver.serial]``
        (:class:`~shovel.config.settings.SerialConfig`).
    **options
        Any setting of ``[driver.serial]``, over the configured one: ``port`` (the serial
        device or any pyserial URL); ``axes`` (default every configured axis);
        ``controllers`` (``{axis: [board, controller]}`` over
        :data:`~rt100_protocol.CONTROLLERS`); ``baudrate``, ``timeout_s``,
        ``turnaround_s`` (the board's latency until measured at open); ``step`` (the
        loop's step with this back end), ``strict_step``; ``counts_per_s``,
        ``max_lead_counts``; ``stop_mode``, ``stop_attempts``, ``stop_drift_counts``;
        ``retries``; ``parameters`` (``{axis: {PARAM: value}}`` written at open);
        ``assume_homed``, ``home_timeout_s``, ``home_settle_s``; the safety settings.
    """

    def __init__(self, cfg: RigConfig, **options: Any) -> None:
        s = driver_settings(cfg, "serial", **options)
        where = f"{cfg.path}: [driver.serial]"
        self.assume_homed = bool(s.assume_homed)
        super().__init__(cfg, tuple(s.axes or default_axes(cfg)), "serial", s.safety)
        ctrls = {**proto.CONTROLLERS, **{k: tuple(v) if isinstance(v, list | tuple) else (v,)
                                         for k, v in (s.controllers or {}).items()}}
        missing = [a for a in self.axes if a not in ctrls]
        if missing:
            raise InvalidConfig(f"{where}: no controller for axis {', '.join(missing)} "
                                f"(set controllers.{missing[0]} = [board, controller])")
        self.controllers: dict[str, tuple[int, int]] = {}
        for a in self.axes:
            bc = ctrls[a]
            if len(bc) != 2 or not all(isinstance(v, int) and not isinstance(v, bool)
                                       for v in bc) \
                    or bc[0] not in proto.BOARDS or not 0 <= bc[1] < proto.MAX_CONTROLLERS:
                raise InvalidConfig(f"{where}: controllers.{a} must be [board 0|1, "
                                    f"controller 0..{proto.MAX_CONTROLLERS - 1}], got "
                                    f"{list(bc)}")
            if bc in self.controllers.values():
                raise InvalidConfig(f"{where}: controllers.{a} {list(bc)} is another axis's")
            self.controllers[a] = (bc[0], bc[1])
        self.stop_mode = proto.StopMode[s.stop_mode.upper()]
        self.stop_attempts, self.stop_drift = s.stop_attempts, float(s.stop_drift_counts)
        self.port, self.baudrate, self.timeout_s = s.port, s.baudrate, s.timeout_s
        self.turnaround_s, self.retries = s.turnaround_s, s.retries
        self.home_timeout_s, self.home_settle_s = s.home_timeout_s, s.home_settle_s
        self.step = float(cfg.step if s.step is None else s.step)
        self.strict_step = s.strict_step
        self.measured_turnaround: float | None = None
        self.turnaround_samples: list[float] = []
        self.rate = proto.serial_rate(list(self.controllers.values()), self.baudrate,
                                      self.turnaround_s)
        if s.strict_step and self.step < self.rate.min_step:
            raise InvalidConfig(f"{where}: {self._rate_text()}")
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
        self.home_targets = {a: home_counts(cfg, a) for a in self.axes}
        self._serial = None
        self._board: int | None = None
        self._want: int | None = None     # the board the next transaction is for
        self._patience = 0                # extra retries while a job runs
        self._dirty = False              # the line must be resynchronised before the next byte
        self._suspect: str | None = None  # a resync completed a counter definition
        self._sp: dict[str, float] = {}
        self._sent: dict[str, int | None] = {a: None for a in self.axes}
        self._pos: dict[str, int] = {}
        self._pos_t: float | None = None
        self._rest: dict[str, int] | None = None   # positions after an acknowledged stop
        self._moving = False
        self._last_write_t: float | None = None
        self.warnings: list[str] = []
        self.transactions = self.protocol_errors = self.timeouts = self.resyncs = 0
        self.stops = self.unanswered_starts = self.late_bytes = 0
        self.last_resync: dict | None = None
        self.status: dict[int, dict] = {}

    def _needs_homing(self) -> bool:
        return not self.assume_homed

    def min_step(self) -> float:
        """Shortest loop step (s) the line sustains for these axes (see ``self.rate``; after
        open, with the measured turnaround)."""
        return self.rate.min_step

    def _rate_text(self) -> str:
        r = self.rate
        how = "measured" if self.measured_turnaround is not None else "assumed"
        return (f"{r.axes} axes take {r.cycle_s * 1e3:.1f} ms a cycle at {self.baudrate} baud "
                f"({r.bytes} bytes, {r.transactions} transactions, {how} board turnaround "
                f"{r.turnaround_s * 1e3:.1f} ms): the step {self.step:g} s is shorter than "
                f"the {r.min_step:g} s this sustains; set [driver.serial] step = "
                f"{r.min_step:g} or more (on a USB adapter, set its latency timer to 1 ms)")

    # -- the line ---------------------------------------------------------------------
    def _quiet_s(self) -> float:
        """How long the line must stay silent to be settled: the longest exchange (a 3-byte
        request and a 3-byte reply) and twice the board's turnaround."""
        byte = proto.BITS_PER_BYTE / self.baudrate
        return max(6 * byte + 2 * (self.measured_turnaround or self.turnaround_s), 0.002)

    def _settle(self) -> bytes:
        """Wait until nothing has arrived for a quiet period; what did arrive."""
        s, got = self._serial, b""
        quiet = self._quiet_s()
        deadline = time.monotonic() + max(self.timeout_s, 5 * quiet)
        while True:
            time.sleep(quiet)
            n = s.in_waiting
            if not n or time.monotonic() > deadline:
                return got
            got += s.read(n)

    def _resync(self) -> None:
        """After a timeout or a garbled reply, before any other byte: let the line settle,
        end any frame a board may be waiting on (two ``0x00``), let it settle again, and
        select the board afresh (garbage may have switched it)."""
        self._dirty = False
        self._board = None
        self.resyncs += 1
        before = self._settle()
        self._serial.write(proto.resync_bytes())
        after = self._settle()
        self.last_resync = {"before": before.hex(), "after": after.hex()}
        if any(proto.DEFINE_POSITION_ACK <= b <= proto.DEFINE_POSITION_ACK | 0x0F
               for b in after):
            self._homed = False
            self._suspect = (f"serial driver: the line was resynchronised and a board "
                             f"answered {after.hex()}: a counter may have been redefined by "
                             f"a garbled frame; home again")

    def _transact(self, tx: proto.Transaction) -> bytes:
        """Send ``tx`` and return its checked reply (after a resync if the line is dirty)."""
        import serial

        s = self._serial
        if s is None:
            raise LinkLost(f"serial driver: {self.port} is not open")
        try:
            if self._dirty:
                self._resync()
                if self._want is not None and tx.request[0] not in (proto.SWITCH_BOARD,
                                                                    proto.IDENTIFY):
                    self._select(self._want)
            waiting = s.in_waiting
            if waiting:                        # a late reply (a start's) or stray bytes
                self.late_bytes += len(s.read(waiting))
            s.write(tx.request)
            reply = s.read(tx.reply_len)
            if tx.more and len(reply) == tx.reply_len:
                time.sleep(2 * proto.BITS_PER_BYTE / self.baudrate)
                reply += s.read(s.in_waiting)
        except serial.SerialTimeoutException:
            # pyserial also says this when the write went out but took its thread longer
            # than write_timeout: whatever was sent, the line is resynchronised first
            self._dirty = True
            self.timeouts += 1
            raise _NoReply(f"serial driver: writing {tx.what} ({tx.request.hex()}) to "
                           f"{self.port} timed out") from None
        except (serial.SerialException, OSError) as e:
            raise LinkLost(f"serial driver: {self.port}: {e}") from None
        self.transactions += 1
        if len(reply) < tx.reply_len:
            if tx.optional and not reply:
                self.unanswered_starts += 1
                return b""
            self._dirty = True
            self.timeouts += 1
            raise _NoReply(f"serial driver: no reply to {tx.what} ({tx.request.hex()}) "
                           f"within {self.timeout_s * 1e3:.0f} ms on {self.port}"
                           + (f" (got {reply.hex()})" if reply else ""))
        if tx.expect is not None and reply[0] != tx.expect:
            self._dirty = True
            self.protocol_errors += 1
            raise ProtocolError(f"serial driver: {tx.what} ({tx.request.hex()}) answered "
                                f"{reply.hex()}, expected {tx.expect:02x}")
        return reply

    def _retrying(self, fn: Callable[[], T]) -> T:
        """``fn()``, again after a resync on a timeout or a garbled reply (``retries``; at
        least :data:`JOB_RETRIES` in homing and jogging, where patience costs no cycle)."""
        retries = max(self.retries, self._patience)
        for attempt in range(retries + 1):
            try:
                return fn()
            except (_NoReply, ProtocolError):
                if attempt == retries:
                    raise
        raise AssertionError("unreachable")

    def _decode(self, decode: Callable[[bytes], T], reply: bytes) -> T:
        try:
            return decode(reply)
        except proto.ProtocolViolation as e:
            self._dirty = True
            self.protocol_errors += 1
            raise ProtocolError(f"serial driver: {e}") from None

    def _select(self, board: int) -> None:
        """Make ``board`` the one listening: ``0x29`` then ``0x01``, until it answers (after
        a resync if the line is dirty)."""
        self._want = board
        if self._dirty:
            self._resync()
        if self._board == board:
            return
        for _ in range(2 * len(proto.BOARDS)):
            self._board = None
            self._transact(proto.switch_board())
            now = self._decode(proto.decode_board, self._transact(proto.identify()))
            self._board = now
            if now == board:
                return
        raise ProtocolError(f"serial driver: board {board} did not answer "
                            f"(switched {2 * len(proto.BOARDS)} times)")

    def _on(self, axis: str, tx: proto.Transaction) -> bytes:
        self._select(self.controllers[axis][0])
        return self._transact(tx)

    def _position(self, axis: str) -> int:
        c = self.controllers[axis][1]
        value = self._decode(proto.decode_position, self._on(axis, proto.read_position(c)))
        lim = self.limits[axis]
        slack = self.safety.jump_allowance_counts + self.safety.soft_margin_counts + 100
        if not self._homed:                   # a counter from power-on: anywhere in a span
            slack += lim.counts_max - lim.counts_min
        if not lim.counts_min - slack <= value <= lim.counts_max + slack:
            self._dirty = True
            self.protocol_errors += 1
            raise ProtocolError(f"serial driver: {axis} reads {value} counts, not a position "
                                f"of that axis (garbage on the line?)")
        return value

    def _positions(self) -> dict[str, int]:
        return {a: self._retrying(lambda a=a: self._position(a)) for a in self.axes}

    def _write_param(self, axis: str, param: proto.Param, value: int) -> None:
        for tx in proto.write_parameter(self.controllers[axis][1], param, int(value)):
            self._on(axis, tx)

    def _move(self, axis: str, target: int) -> None:
        """NEW_POSITION ``target`` and start, for one axis (homing)."""
        self._retrying(lambda: self._write_param(axis, proto.Param.NEW_POSITION, target))
        self._retrying(lambda: self._on(axis, proto.start([self.controllers[axis][1]])))
        self._moving = True

    def _manual(self, drives: Mapping[str, proto.Drive], boards: tuple[int, ...] = proto.BOARDS
                ) -> None:
        """Manual drive (``0x80``) on ``boards``: ``drives`` per axis, the rest stopped
        powered (the reference drives both boards)."""
        for b in sorted(boards, key=lambda b: b != self._board):
            field = {self.controllers[a][1]: d for a, d in drives.items()
                     if self.controllers[a][0] == b}

            def send(b=b, field=field) -> None:
                self._select(b)
                self._transact(proto.manual_drive(field))

            self._retrying(send)

    def _stop_boards(self, mode: proto.StopMode) -> None:
        """Stop both boards, each repeated until it acknowledges (``stop_attempts``, the
        line resynchronised before each repeat); :class:`StopFailed` if one never does.
        On a line where a board stayed silent, the other board gets one try."""
        attempts, failures = self.stop_attempts, []
        for b in sorted(proto.BOARDS, key=lambda b: b != self._board):
            last: DriverFault | None = None
            silent = True
            for _ in range(attempts):
                try:
                    self._select(b)
                    self._transact(proto.stop(mode))
                    self.stops += 1
                    last = None
                    break
                except (_NoReply, ProtocolError) as e:
                    last = e
                    silent = silent and isinstance(e, _NoReply)
            if last is not None:
                failures.append(f"board {b}: {last.message}")
                if silent:
                    attempts = 1
        if failures:
            raise StopFailed(f"serial driver: a stop was not acknowledged (repeated "
                             f"{self.stop_attempts} times, the line resynchronised before "
                             f"each): {'; '.join(failures)}")

    def _after_stop(self) -> None:
        """The boards acknowledged a stop: where every axis rests now (for the check that
        it stays there), and no targets in flight."""
        self._moving = False
        self._last_write_t = None
        self._sent = {a: None for a in self.axes}
        try:
            pos = {a: self._position(a) for a in self.axes}
        except DriverFault:
            self._rest = None
            return
        self._pos, self._pos_t = pos, self._now()
        self._rest = dict(pos)
        self._sp = {a: float(p) for a, p in pos.items()}

    def _moved_since_stop(self, counts: Mapping[str, int]) -> tuple[str, int] | None:
        if self._rest is None:
            return None
        moved = {a: counts[a] - self._rest[a] for a in self.axes
                 if abs(counts[a] - self._rest[a]) > self.stop_drift}
        if not moved:
            return None
        a = max(moved, key=lambda k: abs(moved[k]))
        return a, moved[a]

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
        self._board, self._dirty, self._suspect = None, False, None
        self.warnings = []
        try:
            self._serial.write(bytes((proto.INIT,)))          # [Rtx.__init__]
            time.sleep(proto.INIT_SETTLE_S)
            self._serial.reset_input_buffer()
            self._measure()
            for b in sorted({b for b, _ in self.controllers.values()}):
                def status(b=b) -> dict:
                    self._select(b)
                    return self._decode(proto.decode_status, self._transact(proto.status()))

                self.status[b] = self._retrying(status)
            for a, ps in self.parameters.items():
                for name, value in ps.items():
                    self._retrying(lambda a=a, n=name, v=value: self._write_param(
                        a, proto.Param[n.upper()], int(v)))
            pos = self._positions()
        except (serial.SerialException, OSError) as e:
            raise LinkLost(f"serial driver: {self.port}: {e}") from None
        if self._homed and self._pos:
            drift = {a: pos[a] - self._pos[a] for a in self.axes if a in self._pos
                     and abs(pos[a] - self._pos[a]) > self.stop_drift + self.max_lead[a]}
            if drift:
                self._homed = False
                changes = ", ".join(f"{a} {d:+d}" for a, d in drift.items())
                self.warnings.append(f"the counters changed while the port was closed "
                                     f"({changes} counts; the boards lost power?): home "
                                     f"again")
        self._pos, self._pos_t = pos, self._now()
        self._sp = {a: float(p) for a, p in pos.items()}
        self._sent = {a: None for a in self.axes}
        self._rest, self._moving, self._last_write_t = None, False, None

    def _measure(self) -> None:
        """Time a few position reads: the board's turnaround (the shortest of them less
        the wire time: the host's own scheduling delays are not the board's, they show as
        overruns), and with it the step the line sustains; refuse a shorter loop step."""
        a = self.axes[0]
        self._retrying(lambda: self._select(self.controllers[a][0]))
        samples = []
        for _ in range(5):
            tx = proto.read_position(self.controllers[a][1])
            t0 = time.perf_counter()
            reply = self._retrying(lambda tx=tx: self._transact(tx))
            samples.append(proto.turnaround(time.perf_counter() - t0, tx, len(reply),
                                            self.baudrate))
        self.measured_turnaround = min(samples)
        self.turnaround_samples = [round(v, 6) for v in samples]
        self.rate = proto.serial_rate(list(self.controllers.values()), self.baudrate,
                                      self.measured_turnaround)
        if self.step < self.rate.min_step:
            if self.strict_step:
                raise LinkTooSlow(f"serial driver: {self._rate_text()}")
            self.warnings.append(self._rate_text())

    def _read(self) -> Reading:
        if self._suspect is not None:
            why, self._suspect = self._suspect, None
            self._homed = False
            raise EncoderJump(why)
        t_first = None
        counts = {}
        for a in self.axes:
            counts[a] = self._retrying(lambda a=a: self._position(a))
            if t_first is None:
                t_first = self._now()
        self._pos, self._pos_t = counts, t_first
        moved = self._moved_since_stop(counts)
        if moved is not None:
            raise MovedAfterStop(f"serial driver: {moved[0]} moved {moved[1]:+d} counts after "
                                 f"an acknowledged stop", axis=moved[0])
        return Reading(t_first, counts)

    def _write(self, commands: Mapping[str, float]) -> None:
        if all(u == 0.0 for u in commands.values()):
            if self._moving:                     # zeros after a move: stop the boards
                self._stop_boards(self.stop_mode)
                self._after_stop()
            return
        now = self._now()
        dt = self.step if self._last_write_t is None else \
            min(2 * self.step, max(0.0, now - self._last_write_t))
        self._last_write_t = now
        m = self.safety.soft_margin_counts
        starts: dict[int, list[int]] = {}
        for a in self.axes:
            u = commands[a]
            if u == 0.0:
                continue                         # the board finishes its last target
            lim, pos = self.limits[a], self._pos[a]
            sp = self._sp[a] + u * self.gain[a] * dt
            sp = min(pos + self.max_lead[a], max(pos - self.max_lead[a], sp))
            if self._homed:
                sp = min(lim.counts_max - m, max(lim.counts_min + m, sp))
            self._sp[a] = sp
            target = round(sp)
            if target == self._sent[a]:
                continue
            self._retrying(lambda a=a, t=target: self._write_param(
                a, proto.Param.NEW_POSITION, t))
            self._sent[a] = target
            b, c = self.controllers[a]
            starts.setdefault(b, []).append(c)
        for b, cs in starts.items():
            def begin(b=b, cs=cs) -> None:
                self._select(b)
                self._transact(proto.start(cs))

            self._retrying(begin)
        if starts:
            self._moving, self._rest = True, None

    def _stop(self) -> None:
        if self._serial is None:
            return
        self._stop_boards(self.stop_mode)
        self._after_stop()

    def _close(self) -> None:
        s, self._serial = self._serial, None
        self._board = None
        if s is not None:
            s.close()

    def reset(self) -> Reading:
        """After a fault: close the port and open it again (a USB adapter pulled and put
        back is a new device; the old handle never works again), then read."""
        self.open()
        return self.read()

    def _watch(self) -> DriverFault | None:
        """In fault: read the rig; an axis that moved after the acknowledged stop gets the
        stop again and is a fault of its own."""
        if self._serial is None or self._rest is None or isinstance(self._fault, LinkLost):
            return None
        moved = self._moved_since_stop({a: self._position(a) for a in self.axes})
        if moved is None:
            return None
        try:
            self._stop_boards(self.stop_mode)
            self._after_stop()
        except DriverFault:
            pass
        return MovedAfterStop(f"serial driver: {moved[0]} moved {moved[1]:+d} counts after "
                              f"an acknowledged stop (the stop was sent again)", axis=moved[0])

    # -- homing and jogging (the reference's procedures, one step a cycle) --------------
    def _wait_still(self, axis: str, progress: dict) -> Generator[dict, None, None]:
        """Poll until ``axis`` has come to rest (the board says not moving and the counter
        holds, after ``home_settle_s``); one poll a step [wait]."""
        b = self.controllers[axis][0]
        t0, last = self._now(), None
        while True:
            def poll(b=b) -> tuple[bool, int]:
                self._select(b)
                st = self._decode(proto.decode_status, self._transact(proto.status()))
                return st["moving"], self._position(axis)

            moving, pos = self._retrying(poll)
            t = self._now()
            if not moving and pos == last and t - t0 >= self.home_settle_s:
                return
            if t - t0 > self.home_timeout_s:
                raise HomingFailed(f"serial driver: {axis} did not come to rest within "
                                   f"{self.home_timeout_s:g} s ({progress.get('phase')}; at "
                                   f"{pos} counts)", axis=axis)
            last = pos
            yield {**progress, "counts": {axis: pos}, "moving": moving}

    def _home_steps(self) -> Generator[dict, None, dict]:
        """:meth:`_homing` with a job's patience (:data:`JOB_RETRIES`)."""
        self._patience = JOB_RETRIES
        try:
            return (yield from self._homing())
        finally:
            self._patience = 0

    def _homing(self) -> Generator[dict, None, dict]:
        """The reference's homing [home, home_ctrl] for this driver's axes, in its order:
        power allowed (stop mode 3); SPEED 150 and MAX_FORCE 30; per axis three rounds of
        manual forwards and wait, the counter defined at the axis's maximum, manual stop,
        a move to the axis's home count. The first axis (z) waits at its top end stop and
        moves to its home count last, so the others sweep their travel with it there."""
        order = [a for a in proto.HOME_ORDER if a in self.axes] + \
            [a for a in self.axes if a not in proto.HOME_ORDER]

        def progress(phase: str, axis: str | None = None, **kw: Any) -> dict:
            return {"phase": phase, "axis": axis, "order": order,
                    "index": order.index(axis) if axis else None, **kw}

        self._rest = None
        self._stop_boards(proto.StopMode.FREE_OFF)        # "Allow power" [home]
        self._moving = False
        yield progress("power")
        for a in order:
            self._retrying(lambda a=a: self._write_param(a, proto.Param.SPEED,
                                                         proto.HOME_SPEED))
            self._retrying(lambda a=a: self._write_param(a, proto.Param.MAX_FORCE,
                                                         proto.HOME_MAX_FORCE))
            yield progress("parameters", a)
        for k, a in enumerate(order):
            for r in range(proto.HOME_ROUNDS):
                self._manual({a: proto.Drive.FORWARDS})
                yield from self._wait_still(a, progress("end_stop", a, round=r + 1))
            top = self.limits[a].counts_max
            self._retrying(lambda a=a, top=top: self._on(
                a, proto.define_position(self.controllers[a][1], top)))
            self._manual({})
            yield progress("defined", a, counts={a: top})
            if k > 0 or len(order) == 1:
                self._move(a, self.home_targets[a])
                yield from self._wait_still(a, progress("to_home", a, target=self.home_targets[a]))
        if len(order) > 1:
            a = order[0]
            self._move(a, self.home_targets[a])
            yield from self._wait_still(a, progress("to_home", a, target=self.home_targets[a]))
        pos = self._positions()
        self._pos, self._pos_t = pos, self._now()
        self._sp = {a: float(p) for a, p in pos.items()}
        self._sent = {a: None for a in self.axes}
        self._moving = False
        return progress("done", counts=pos)

    def _jog_steps(self, axis: str, counts: int, seconds: float
                   ) -> Generator[dict, None, dict]:
        """:meth:`_jogging` with a job's patience (:data:`JOB_RETRIES`)."""
        self._patience = JOB_RETRIES
        try:
            return (yield from self._jogging(axis, counts, seconds))
        finally:
            self._patience = 0

    def _jogging(self, axis: str, counts: int, seconds: float
                 ) -> Generator[dict, None, dict]:
        """A move of ``axis`` by ``counts`` (NEW_POSITION and start): the board's own
        trajectory ends it at the target, so the distance is bounded even if the link is
        lost mid-jog (a manual drive would run on to the end stop); stopped (checked, both
        boards) if ``seconds`` run out first. An axis that makes no progress for
        ``stall_time_s`` (at least 0.5 s) is stalled."""
        start = self._retrying(lambda: self._position(axis))
        end = start + counts
        self._rest = None
        self._move(axis, end)
        t0 = best_t = self._now()
        pos = last = best = start
        sign = 1 if counts > 0 else -1
        stall_s = max(0.5, self.safety.stall_time_s)
        ended = None
        while ended is None:
            yield {"phase": "jogging", "axis": axis, "counts": {axis: pos}, "target": end}
            last, pos, t = pos, self._retrying(lambda: self._position(axis)), self._now()
            if abs(end - pos) <= 1 and pos == last:
                ended = "distance"
            elif t - t0 >= seconds:
                ended = "time"
                self._stop_boards(self.stop_mode)
                self._after_stop()
            elif (pos - best) * sign > self.safety.stall_counts:
                best, best_t = pos, t
            elif abs(end - pos) > 1 and t - best_t > stall_s:
                raise AxisStalled(f"serial driver: {axis} did not move while jogging "
                                  f"({t - best_t:.1f} s)", axis=axis)
        final = self._retrying(lambda: self._position(axis))
        self._pos[axis] = final
        self._sp[axis] = float(final)
        self._sent[axis] = end if ended == "distance" else None
        self._moving = False
        return {"phase": "done", "axis": axis, "counts": {axis: final}, "target": end,
                "moved": final - start, "ended_by": ended}

    def _detail(self) -> dict:
        return {"port": self.port, "baudrate": self.baudrate, "rate": self.rate.to_json(),
                "step": self.step, "measured_turnaround_s": self.measured_turnaround,
                "turnaround_samples_s": self.turnaround_samples,
                "transactions": self.transactions, "protocol_errors": self.protocol_errors,
                "timeouts": self.timeouts, "resyncs": self.resyncs, "stops": self.stops,
                "unanswered_starts": self.unanswered_starts, "late_bytes": self.late_bytes,
                "last_resync": self.last_resync, "warnings": list(self.warnings),
                "targets": {a: v for a, v in self._sent.items() if v is not None},
                "board_status": {str(b): s for b, s in self.status.items()}}
