"""Two simulated UMI RT100 controller boards on a real pseudo-terminal.

Written from the public reverse-engineering of the RT100 — ``rt100.py`` (and ``joy.py``,
``gcode2rt100.py``) in the GitHub repository BarnabyShearer/rt100 — and **not** from
shovel's driver: this module imports nothing of ``shovel.drivers`` and keeps its own
reading of the wire, so a misreading in the driver is not shared here. Where the reference
is silent the board's behaviour below is an assumption, marked "(assumption)".

What the boards do, byte by byte (reference function in brackets):

* 9600 8N1; two boards ("IPs") on one line, one listening at a time. ``0x29`` makes the
  other board listen and answers ``0x00``; ``0x01`` right after it answers ``0x20 +
  board`` [``Rtx._cmd``]. A lone ``0x01`` (not after ``0x29``) is not answered
  (assumption: the reference never sends one).
* ``0x00`` at start-up [``Rtx.__init__``]: no answer (assumption; the reference flushes
  whatever comes).
* ``0x48 + c``: three bytes, a byte (``0x00`` here, assumption) and the controller's
  counter as int16 little-endian [``_immediateRead``].
* ``0x58 + c, lo, hi``: **sets the counter** to that value (the motor does not move;
  [``_immediateWrite``], used only in homing); answers ``checksum | 0xA0``. A servo that
  holds a position target keeps the target in counter units, so redefining its counter
  makes it drive the arm toward the old target (assumption: what a position servo does).
* ``0x70 + c, param, 0xCC`` selects a parameter (``0xE0``), ``0x78 + c, lo, hi`` writes it
  (``checksum | 0xF0``) [``_deferredWrite``]; a value with no select before it is answered
  ``0x00`` and ignored (assumption). Parameter 3 is NEW_POSITION, 4 SPEED, 10 MAX_FORCE.
* ``0xA0 | mask``: **start** a numeric move of each controller ``c`` with bit ``c`` set,
  toward its NEW_POSITION [``start``, ``numeric``]; answers ``0x00`` — or, with
  ``start_reply=False``, nothing ("start doesn't always return success").
* ``0x24 + mode``: stop [``stop``]: dead (0) and ramp (1) stop the servo where it is and
  hold there powered; free (2) unpowers it; 3 ("FREE_OFF", "Allow power" in ``home``)
  powers it again, holding where it is (assumption). Answers ``0x00``.
* ``0x80, lo, hi``: manual drive, two bits per controller at bit ``2c`` (0 stop powered,
  1 forwards = counts up, 2 backwards, 3 stop unpowered) [``manual``]; answers ``0x00``.
  Forwards runs into the upper end stop, where the motor stalls (the homing's premise:
  [``home_ctrl``] sets the counter to the axis's maximum there).
* ``0x17``: board status, bit 0 of the second byte: a motor of the board is moving
  [``wait``]; ``0x10 + c`` (c < 7), the same for one controller (assumption, after
  ``mode``). Three bytes here (the reference needs at least two).
* every request is 1 or 3 bytes; a 3-byte request whose arguments have not all arrived
  **waits for them** — the next bytes on the line, whatever they are, complete it
  (assumption: what a byte-oriented parser does). Unknown first bytes are dropped.
* motion: a numeric move runs at ``SPEED × speed_scale`` counts/s to its target (no ramp);
  manual drive at the same speed; SPEED is 100 at power-on (assumption: the reference sets
  150 before homing and never says its unit). Every controller has physical end stops (the
  reference's ``CTRLS`` ranges in homed counts); **at power-on every counter reads 0,
  wherever the arm is** (the reason the reference homes).

Faults for tests: :meth:`unplug` / :meth:`replug` (the port's path is a symlink, as
``/dev/serial/by-id/...`` is: the pty vanishes and a new one takes its place; the boards
keep power), :meth:`power_cycle` (counters back to 0), :meth:`pull_cable` /
:meth:`plug_cable` (nothing gets through either way, the port stays), :meth:`garbage`
(stray bytes to the host), ``noisy`` (every reply garbled), :meth:`flip_next` (a byte the
host sends arrives changed: a flipped bit), :meth:`stray` (a stray byte before a reply),
:meth:`jump` (an encoder glitch), :meth:`stick` (a jammed axis), :meth:`runaway` (an axis
driving by itself),
``ignore_stops`` (a board that acknowledges stops and keeps driving).
With ``baudrate`` given, every reply is held back by the time the request and the reply
take on a line of that speed (a pty has none), plus ``turnaround_s``: a slow board.
"""

from __future__ import annotations

import os
import random
import select
import tempfile
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

# -- the wire, as the reference shows it ---------------------------------------------------
INIT, IDENTIFY, SWITCH, BOARD_STATUS = 0x00, 0x01, 0x29, 0x17
CTRL_STATUS, STOP, READ = 0x10, 0x24, 0x48
DEFINE, SELECT, VALUE, MANUAL, START = 0x58, 0x70, 0x78, 0x80, 0xA0
NEW_POSITION, SPEED, MAX_FORCE = 3, 4, 10
FORWARDS, BACKWARDS, STOP_UNPOWERED = 1, 2, 3
BYTE_BITS = 10                       # start + 8 data + stop

#: the reference's CTRLS: (board, controller) -> (min, max) in homed counts
TRAVEL: dict[tuple[int, int], tuple[int, int]] = {
    (0, 2): (-4000, 4000), (0, 3): (-4000, 4000),                 # wrist 1, wrist 2
    (1, 0): (-2630, 2206), (1, 1): (-2630, 2630), (1, 2): (-3554, 0),   # elbow, shoulder, z
    (1, 3): (-1080, 1080), (1, 4): (-30, 1200),                   # yaw, gripper
}


def nibble_xor(value: int) -> int:
    """XOR of the four nibbles of the int16 ``value`` [``_checksum``]."""
    v = value & 0xFFFF
    return ((v >> 12) ^ (v >> 8) ^ (v >> 4) ^ v) & 0xF


def frame_length(first: int) -> int | None:
    """Bytes of the request starting with ``first``; None: not a request."""
    if first in (INIT, IDENTIFY, SWITCH) or CTRL_STATUS <= first <= BOARD_STATUS \
            or STOP <= first <= STOP + 3 or READ <= first <= READ + 7 \
            or START <= first <= START + 0x1F:
        return 1
    if DEFINE <= first <= DEFINE + 7 or SELECT <= first <= VALUE + 7 or first == MANUAL:
        return 3
    return None


@dataclass
class Axis:
    """One servo channel: a physical position between its end stops and a counter."""

    lo: float
    hi: float
    pos: float                  # physical, in homed counts
    offset: float = 0.0         # counter = pos + offset
    state: str = "hold"         # hold | move | manual | free
    target: float = 0.0         # counter units (hold, move)
    direction: int = 0          # manual: +1 / -1
    velocity: float = 0.0       # counts/s in the last physics step
    params: dict[int, int] = field(default_factory=lambda: {SPEED: 100, MAX_FORCE: 50})
    selected: int | None = None
    stuck: bool = False
    glitch: int = 0             # encoder glitch added to what a read reports

    @property
    def counter(self) -> float:
        return self.pos + self.offset


class RT100BoardSim:
    """The boards on the master side of a pty; ``port`` is the path the driver opens.

    Parameters
    ----------
    positions
        ``{(board, controller): physical position}`` in homed counts; default the middle
        of each controller's travel.
    homed
        True: the counters already match the physical positions (a homed arm whose boards
        stayed powered); False: every counter reads 0 (power-on).
    speed_scale
        Counts/s per unit of SPEED (1: SPEED is counts/s; tests speed homing up).
    baudrate, turnaround_s
        Line timing: replies are held back by the wire time at ``baudrate`` (None: no
        line timing) plus the board's ``turnaround_s``.
    start_reply
        Whether a start (``0xA0 | mask``) is answered.
    status_bytes
        Length of a status reply (at least 2).
    realtime
        Serve at SCHED_FIFO 60 where allowed: a board is hardware, and must not wait for
        CPU behind a daemon's real-time threads (end-to-end tests).
    """

    def __init__(self, positions: dict[tuple[int, int], float] | None = None, *,
                 homed: bool = False, speed_scale: float = 1.0, baudrate: int | None = None,
                 turnaround_s: float = 0.0, start_reply: bool = True, status_bytes: int = 3,
                 realtime: bool = False, seed: int = 0) -> None:
        self.axes: dict[tuple[int, int], Axis] = {}
        for key, (lo, hi) in TRAVEL.items():
            p = float((positions or {}).get(key, (lo + hi) / 2))
            self.axes[key] = Axis(lo, hi, p, offset=0.0 if homed else -p)
            self.axes[key].target = self.axes[key].counter
        self.speed_scale = float(speed_scale)
        self.baudrate = baudrate
        self.turnaround_s = float(turnaround_s)
        self.start_reply = start_reply
        self.status_bytes = int(status_bytes)
        self.realtime = realtime
        self.error: Exception | None = None
        self.board = 1
        self.connected = True
        self.noisy = False
        self.ignore_stops = False
        self.log: list[bytes] = []             # every complete request, in order
        self.log_t: list[float] = []           # when each arrived (monotonic)
        self.stops: list[tuple[int, int]] = []  # (board, mode) received
        self._flips: list[tuple[int, int]] = []
        self._stray = b""
        self._after_switch = False
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._dir = Path(tempfile.mkdtemp(prefix="rt100-sim-"))
        self.port = str(self._dir / "ttyUSB0")
        self._t = time.monotonic()
        self._plugged = False
        self.replug()

    # -- the pty and its thread ---------------------------------------------------------
    def replug(self) -> None:
        """A (new) pty behind ``port``, served by a new thread (the boards keep state)."""
        with self._lock:
            if self._plugged:
                return
            self.master, self.slave = os.openpty()
            tty.setraw(self.slave)
            link = Path(self.port)
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(os.ttyname(self.slave))
            self._stop = threading.Event()
            self._plugged = True
            self._thread = threading.Thread(target=self._serve_guarded, args=(self._stop,),
                                            name="rt100-sim", daemon=True)
            self._thread.start()

    def unplug(self) -> None:
        """The USB adapter is pulled: the pty goes away (reads and writes on it fail)."""
        with self._lock:
            if not self._plugged:
                return
            self._plugged = False
            self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            Path(self.port).unlink()
        except OSError:
            pass

    def close(self) -> None:
        self.unplug()
        try:
            self._dir.rmdir()
        except OSError:
            pass

    # -- test controls ------------------------------------------------------------------
    def pull_cable(self) -> None:
        self.connected = False

    def plug_cable(self) -> None:
        self.connected = True

    def power_cycle(self) -> None:
        """The boards lose power: every counter reads 0 again, motors hold."""
        with self._lock:
            self._physics()
            for ax in self.axes.values():
                ax.offset = -ax.pos
                ax.state, ax.target, ax.selected = "hold", 0.0, None
                ax.params = {SPEED: 100, MAX_FORCE: 50}
            self.board, self._after_switch = 1, False

    def garbage(self, n: int = 5) -> None:
        """``n`` stray bytes from the boards to the host."""
        os.write(self.master, bytes(self._rng.randrange(256) for _ in range(n)))

    def flip_next(self, sent: int, received: int) -> None:
        """The next byte ``sent`` by the host arrives as ``received`` (a flipped bit)."""
        with self._lock:
            self._flips.append((sent, received))

    def stray(self, data: bytes = b"\x55") -> None:
        """``data`` goes out just before the next reply (a stray byte on the line)."""
        with self._lock:
            self._stray = bytes(data)

    def runaway(self, key: tuple[int, int], direction: int = 1) -> None:
        """``key`` starts driving by itself (as a garbled manual-drive frame would make it)."""
        with self._lock:
            self._physics()
            self.axes[key].state, self.axes[key].direction = "manual", direction

    def jump(self, key: tuple[int, int], counts: int = 500) -> None:
        with self._lock:
            self.axes[key].glitch += counts

    def stick(self, key: tuple[int, int]) -> None:
        with self._lock:
            self.axes[key].stuck = True

    def heal(self) -> None:
        with self._lock:
            self.connected, self.noisy, self.ignore_stops = True, False, False
            for ax in self.axes.values():
                ax.glitch, ax.stuck = 0, False

    def counter(self, key: tuple[int, int]) -> int:
        """What a read of ``key`` would say now (no glitch)."""
        with self._lock:
            self._physics()
            return round(self.axes[key].counter)

    def position(self, key: tuple[int, int]) -> float:
        """The arm's physical position of ``key`` (homed counts)."""
        with self._lock:
            self._physics()
            return self.axes[key].pos

    def moving(self, key: tuple[int, int]) -> float:
        """The sign of the motor's drive on ``key`` now (0: at rest or holding)."""
        with self._lock:
            self._physics()
            ax = self.axes[key]
            if ax.state == "manual":
                return float(ax.direction)
            if ax.state == "move" or (ax.state == "hold" and abs(ax.target - ax.counter) > 0.5):
                d = ax.target - ax.counter
                return 0.0 if abs(d) <= 0.5 else (1.0 if d > 0 else -1.0)
            return 0.0

    # -- physics ------------------------------------------------------------------------
    def _speed(self, ax: Axis) -> float:
        return max(0, ax.params.get(SPEED, 100)) * self.speed_scale

    def _physics(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        for ax in self.axes.values():
            before = ax.pos
            step = self._speed(ax) * dt
            if ax.stuck or ax.state == "free":
                pass
            elif ax.state == "manual":
                ax.pos += ax.direction * step
            elif ax.state in ("move", "hold"):
                d = ax.target - ax.counter
                ax.pos += max(-step, min(step, d))
                if ax.state == "move" and abs(ax.target - ax.counter) < 1e-9:
                    ax.state = "hold"
            ax.pos = min(ax.hi, max(ax.lo, ax.pos))           # the end stops
            ax.velocity = (ax.pos - before) / dt if dt > 0 else 0.0

    def _board_moving(self, board: int) -> bool:
        return any(abs(ax.velocity) > 1e-6 for (b, _), ax in self.axes.items() if b == board)

    # -- the serving thread -------------------------------------------------------------
    def _serve_guarded(self, stop: threading.Event) -> None:
        try:
            self._serve(stop)
        except Exception as e:  # noqa: BLE001 - kept for the test to see
            self.error = e
            raise

    def _serve(self, stop: threading.Event) -> None:
        if self.realtime:              # hardware is not starved by the host's real-time threads
            try:
                os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO,
                                      os.sched_param(60))
            except (OSError, AttributeError):
                pass
        buf = b""
        pending: list[tuple[float, bytes]] = []        # replies not yet due
        master = self.master
        while not stop.is_set():
            wait = max(0.0, pending[0][0] - time.monotonic()) if pending else 0.005
            try:
                r, _, _ = select.select([master], [], [], wait)
            except (OSError, ValueError):
                return
            with self._lock:
                self._physics()
            now = time.monotonic()
            while pending and pending[0][0] <= now:
                _, reply = pending.pop(0)
                if self.connected:
                    try:
                        os.write(master, reply)
                    except OSError:
                        return
            if not r:
                continue
            try:
                data = os.read(master, 256)
            except OSError:
                return
            if not self.connected:
                continue                                  # lost on the way
            with self._lock:
                for b in data:
                    for k, (sent, received) in enumerate(self._flips):
                        if b == sent:
                            b = received
                            del self._flips[k]
                            break
                    buf += bytes((b,))
                while buf:
                    n = frame_length(buf[0])
                    if n is None:
                        buf = buf[1:]                     # not a request: dropped
                        continue
                    if len(buf) < n:
                        break                             # wait for the arguments
                    req, buf = buf[:n], buf[n:]
                    self.log.append(req)
                    self.log_t.append(time.monotonic())
                    reply = self._handle(req)
                    if not reply:
                        continue
                    if self.noisy:
                        reply = bytes(self._rng.randrange(256) for _ in reply)
                    reply, self._stray = self._stray + reply, b""
                    delay = self.turnaround_s
                    if self.baudrate:
                        delay += (len(req) + len(reply)) * BYTE_BITS / self.baudrate
                    due = max([now + delay] + [t for t, _ in pending])
                    pending.append((due, reply))

    def _handle(self, req: bytes) -> bytes:
        c0 = req[0]
        after_switch, self._after_switch = self._after_switch, c0 == SWITCH
        board = self.board
        if c0 == INIT:
            return b""
        if c0 == SWITCH:
            self.board ^= 1
            return b"\x00"
        if c0 == IDENTIFY:
            return bytes((0x20 + self.board,)) if after_switch else b""
        if c0 == BOARD_STATUS:
            moving = self._board_moving(board)
            return bytes((0x00, 1 if moving else 0)) + bytes(self.status_bytes - 2)
        if CTRL_STATUS <= c0 < BOARD_STATUS:
            ax = self.axes.get((board, c0 - CTRL_STATUS))
            moving = ax is not None and abs(ax.velocity) > 1e-6
            return bytes((0x00, 1 if moving else 0)) + bytes(self.status_bytes - 2)
        if STOP <= c0 <= STOP + 3:
            mode = c0 - STOP
            self.stops.append((board, mode))
            if not self.ignore_stops:
                for (b, _), ax in self.axes.items():
                    if b == board:
                        ax.state = "free" if mode == 2 else "hold"
                        ax.target = ax.counter
            return b"\x00"
        if READ <= c0 <= READ + 7:
            ax = self.axes.get((board, c0 - READ))
            v = 0 if ax is None else round(ax.counter) + ax.glitch
            v = max(-0x8000, min(0x7FFF, v))
            return b"\x00" + int(v).to_bytes(2, "little", signed=True)
        if START <= c0 <= START + 0x1F:
            for c in range(5):
                ax = self.axes.get((board, c))
                if c0 & (1 << c) and ax is not None and ax.state != "free":
                    ax.state = "move"
                    ax.target = float(ax.params.get(NEW_POSITION, round(ax.counter)))
            return b"\x00" if self.start_reply else b""
        value = int.from_bytes(req[1:3], "little", signed=True)
        if DEFINE <= c0 <= DEFINE + 7:
            ax = self.axes.get((board, c0 - DEFINE))
            if ax is not None:
                ax.offset = value - ax.pos
            return bytes((0xA0 | nibble_xor(value),))
        if SELECT <= c0 < VALUE:
            ax = self.axes.get((board, c0 - SELECT))
            if ax is None or req[2] != 0xCC or req[1] > 15:
                return b"\x00"
            ax.selected = req[1]
            return b"\xe0"
        if VALUE <= c0 <= VALUE + 7:
            ax = self.axes.get((board, c0 - VALUE))
            if ax is None or ax.selected is None:
                return b"\x00"
            ax.params[ax.selected] = value
            ax.selected = None
            return bytes((0xF0 | nibble_xor(value),))
        if c0 == MANUAL:
            bits = int.from_bytes(req[1:3], "little")
            for (b, c), ax in self.axes.items():
                if b != board or ax.state == "free":
                    continue
                d = (bits >> (2 * c)) & 0b11
                if d in (FORWARDS, BACKWARDS):
                    ax.state, ax.direction = "manual", 1 if d == FORWARDS else -1
                elif ax.state == "manual" or d == STOP_UNPOWERED:
                    ax.state = "free" if d == STOP_UNPOWERED else "hold"
                    ax.target, ax.direction = ax.counter, 0
            return b"\x00"
        return b""
