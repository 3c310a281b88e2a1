"""The UMI RT100 controller boards' serial protocol, in one module (report ch. 2).

Everything the driver (``rt100_serial.py``) knows about the wire is here, as constants and
pure encode/decode functions, so a fact that turns out wrong on a real board is corrected
in one place. The source is the public reverse-engineering of the RT100, ``rt100.py`` in
the GitHub repository BarnabyShearer/rt100 (its functions named in brackets; also
``joy.py``, ``gcode2rt100.py``); docs/drivers.md has the same facts as a table, each with
its source, and marks the assumptions.

* 9600 baud, 8N1, no flow control [``Rtx.__init__``]; 10 bits a byte, 960 bytes/s.
* Start-up: ``0x00``, wait 10 ms, flush the input [``Rtx.__init__``].
* Two boards ("IPs") on the line. To talk to board ``b``: ``0x29`` (answer ``0x00``), then
  ``0x01`` (answer ``0x20 + board now listening``), repeated until ``b`` answers
  [``_cmd``]. ``0x01`` is only ever sent right after ``0x29``.
* Board 1: elbow 0, shoulder 1, z 2, yaw 3, gripper 4; board 0: wrist 2 and 3 [``CTRLS``].
* ``0x48 + c`` → a byte, then the counter as int16 little-endian [``_immediateRead``].
* ``0x58 + c, lo, hi`` **defines** the counter (the current position) as that value, ack
  ``checksum | 0xA0`` [``_immediateWrite``]; used only in homing, it moves nothing.
* A parameter is written in two frames: ``0x70 + c, param, 0xCC`` (ack ``0xE0``), then
  ``0x78 + c, lo, hi`` (ack ``checksum | 0xF0``) [``_deferredWrite``]; :class:`Param`.
* **A move** is NEW_POSITION (parameter 3) by that write [``numeric``], then **start**,
  ``0xA0 | mask`` with bit ``c`` for controller ``c`` (0xAC to board 0, 0xBF to board 1 in
  [``start``]); the board runs its own trajectory at SPEED (parameter 4). The start's reply
  is not checked ("start doesn't always return success").
* ``0x24 + mode`` stops the board's motors, reply ``0x00`` [``stop``], to both boards.
* ``0x80, lo, hi``: manual drive, 2 bits a controller at bit ``2c`` (:class:`Drive`),
  reply ``0x00`` [``manual``], to both boards.
* ``0x17``: status; bit 0 of reply byte 1: a motor is moving; at least 2 bytes [``wait``].
* The checksum of a value is the XOR of the four nibbles of its int16 [``_checksum``].
* Homing [``home``, ``home_ctrl``]: stop mode 3 ("Allow power"); SPEED 150 and MAX_FORCE
  30 on every controller; per axis (gripper, z, shoulder, yaw, elbow, then the wrist):
  three times manual forwards and wait until not moving; ``0x58`` with the axis's maximum
  count; manual stop; NEW_POSITION 0 and start; wait.

Assumptions (not in the reference; check them on a real board): the first byte of a
position reply is not a value (the reference skips it); a status reply's extra bytes mean
nothing to us; every request is 1 or 3 bytes and a board waits for a 3-byte request's
arguments however long they take (so after a timeout or a garbled reply two ``0x00`` bytes
complete any frame the board may be waiting on, :func:`resync_bytes`); a start answers at
most one byte; NEW_POSITION is absolute (the reference's homing moves to 0 after defining
the counter at the maximum, "then center").
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

BAUDRATE = 9600
BYTESIZE = 8
PARITY = "N"
STOPBITS = 1
#: start bit + 8 data bits + stop bit
BITS_PER_BYTE = 1 + BYTESIZE + STOPBITS

INIT = 0x00                   # start-up: send, wait INIT_SETTLE_S, flush
INIT_SETTLE_S = 0.01
SWITCH_BOARD = 0x29           # reply 0x00; then IDENTIFY
SWITCH_BOARD_REPLY = 0x00
IDENTIFY = 0x01               # only after SWITCH_BOARD; reply 0x20 + board
IDENTIFY_REPLY = 0x20
STATUS = 0x17                 # reply >= 2 bytes; bit 0 of byte 1: moving
STATUS_MOVING = 0x01
STATUS_MIN_BYTES = 2
STOP = 0x24                   # + StopMode; reply 0x00
STOP_REPLY = 0x00
READ_POSITION = 0x48          # + ctrl; reply: a byte, lo, hi
DEFINE_POSITION = 0x58        # + ctrl, lo, hi; ack checksum | 0xA0
DEFINE_POSITION_ACK = 0xA0
PARAM_SELECT = 0x70           # + ctrl, param, 0xCC; ack 0xE0
PARAM_SELECT_PAD = 0xCC
PARAM_SELECT_ACK = 0xE0
PARAM_VALUE = 0x78            # + ctrl, lo, hi; ack checksum | 0xF0
PARAM_VALUE_ACK = 0xF0
START = 0xA0                  # | mask (bit c: controller c); reply not checked
MANUAL_DRIVE = 0x80           # lo, hi: 2 bits a controller; reply 0x00
MANUAL_DRIVE_REPLY = 0x00

BOARDS = (0, 1)
#: controllers a start mask can name (0xA0 | 0x1F = 0xBF, the reference's board-1 start)
MAX_CONTROLLERS = 5

#: (board, controller) of each axis on the RT100 [CTRLS]
CONTROLLERS: dict[str, tuple[int, int]] = {
    "wrist1": (0, 2), "wrist2": (0, 3),
    "elbow": (1, 0), "shoulder": (1, 1), "z": (1, 2), "yaw": (1, 3), "gripper": (1, 4),
}
#: the order the reference homes the axes in [home]
HOME_ORDER = ("gripper", "z", "shoulder", "yaw", "elbow", "wrist1", "wrist2")
#: the parameters the reference sets before homing [home]
HOME_SPEED = 150
HOME_MAX_FORCE = 30
#: manual-drive-and-wait rounds before the counter is defined at the end stop [home_ctrl]
HOME_ROUNDS = 3
#: the reference's pause between status polls while waiting (5 x DELAY) [wait]
WAIT_POLL_S = 0.05


class Param(enum.IntEnum):
    """The controllers' parameters, numbered as the board numbers them [rt100.py]."""

    CP_ERROR = 0
    CURRENT_POSITION = 1
    ERROR_LIMIT = 2
    NEW_POSITION = 3
    SPEED = 4
    KP = 5
    KI = 6
    KD = 7
    DEAD_BAND = 8
    OFFSET = 9
    MAX_FORCE = 10
    CURRENT_FORCE = 11
    ACCELERATION_TIME = 12
    USER_RAM = 13
    USER_IO = 14
    ACTUAL_POSITION = 15


class StopMode(enum.IntEnum):
    """The stop command's modes [rt100.py]. ``FREE_OFF`` is sent before homing to "Allow
    power" [home] — but gcode2rt100.py sends the same value to disable the motors (M18,
    M112): its meaning is not settled, so it is never the driver's stop."""

    DEAD = 0
    RAMP = 1
    FREE = 2
    FREE_OFF = 3


class Drive(enum.IntEnum):
    """A controller's two bits in the manual-drive field [rt100.py]."""

    STOP_POWERED = 0
    FORWARDS = 1          # toward the counter's maximum (homing defines it there)
    BACKWARDS = 2
    STOP_UNPOWERED = 3


class ProtocolViolation(ValueError):
    """Bytes that the protocol does not allow (raised by the decoders)."""


@dataclass(frozen=True)
class Transaction:
    """One request and the reply it gets.

    ``reply_len`` is the number of reply bytes awaited (a status may send more, ``more``);
    ``expect`` the exact first reply byte required (None: not checked); ``optional``: the
    board may not answer at all (a start).
    """

    request: bytes
    reply_len: int
    expect: int | None = None
    what: str = ""
    more: bool = False
    optional: bool = False

    @property
    def wire_bytes(self) -> int:
        return len(self.request) + self.reply_len


def checksum(value: int) -> int:
    """XOR of the four nibbles of ``value`` as a 16-bit word (two's complement)."""
    v = int(value) & 0xFFFF
    return (v ^ (v >> 4) ^ (v >> 8) ^ (v >> 12)) & 0x0F


def _ctrl(ctrl: int) -> int:
    if not 0 <= int(ctrl) < MAX_CONTROLLERS:
        raise ValueError(f"controller must be 0..{MAX_CONTROLLERS - 1}, got {ctrl}")
    return int(ctrl)


def _int16(value: int) -> bytes:
    v = int(value)
    if not -0x8000 <= v <= 0x7FFF:
        raise ValueError(f"{v} does not fit a 16-bit value")
    return struct.pack("<h", v)


def decode_int16(lo: int, hi: int) -> int:
    return struct.unpack("<h", bytes((lo, hi)))[0]


def switch_board() -> Transaction:
    return Transaction(bytes((SWITCH_BOARD,)), 1, SWITCH_BOARD_REPLY, "switch board")


def identify() -> Transaction:
    """Which board listens now; only right after :func:`switch_board`."""
    return Transaction(bytes((IDENTIFY,)), 1, None, "identify board")


def decode_board(reply: bytes) -> int:
    """The board number in the reply to :func:`identify`."""
    if len(reply) != 1 or reply[0] - IDENTIFY_REPLY not in BOARDS:
        raise ProtocolViolation(f"board identification answered {reply.hex() or 'nothing'}, "
                                f"expected 20 or 21")
    return reply[0] - IDENTIFY_REPLY


def status() -> Transaction:
    return Transaction(bytes((STATUS,)), STATUS_MIN_BYTES, None, "status", more=True)


def decode_status(reply: bytes) -> dict:
    if len(reply) < STATUS_MIN_BYTES:
        raise ProtocolViolation(f"status reply must be at least {STATUS_MIN_BYTES} bytes, "
                                f"got {len(reply)}")
    return {"moving": bool(reply[1] & STATUS_MOVING), "bytes": reply.hex()}


def read_position(ctrl: int) -> Transaction:
    return Transaction(bytes((READ_POSITION + _ctrl(ctrl),)), 3, None, f"read position {ctrl}")


def decode_position(reply: bytes) -> int:
    """The int16 counter in a 3-byte reply to :func:`read_position`."""
    if len(reply) != 3:
        raise ProtocolViolation(f"position reply must be 3 bytes, got {len(reply)}")
    return decode_int16(reply[1], reply[2])


def define_position(ctrl: int, counts: int) -> Transaction:
    """Define controller ``ctrl``'s counter as ``counts`` (homing only; moves nothing)."""
    return Transaction(bytes((DEFINE_POSITION + _ctrl(ctrl),)) + _int16(counts), 1,
                       DEFINE_POSITION_ACK | checksum(counts), f"define position {ctrl}")


def write_parameter(ctrl: int, param: int, value: int) -> tuple[Transaction, Transaction]:
    """The two transactions that write ``value`` to parameter ``param`` of ``ctrl``."""
    p = Param(param)
    c = _ctrl(ctrl)
    return (Transaction(bytes((PARAM_SELECT + c, p, PARAM_SELECT_PAD)), 1, PARAM_SELECT_ACK,
                        f"select {p.name} of {c}"),
            Transaction(bytes((PARAM_VALUE + c,)) + _int16(value), 1,
                        PARAM_VALUE_ACK | checksum(value), f"write {p.name} of {c}"))


def new_position(ctrl: int, counts: int) -> tuple[Transaction, Transaction]:
    """A move's target (NEW_POSITION); it starts with :func:`start`."""
    return write_parameter(ctrl, Param.NEW_POSITION, counts)


def start(ctrls: Iterable[int]) -> Transaction:
    """Start the numeric moves of ``ctrls`` (one board): ``0xA0 | mask``; the reply (if any)
    is not checked."""
    mask = 0
    for c in ctrls:
        mask |= 1 << _ctrl(c)
    if not mask:
        raise ValueError("start needs at least one controller")
    return Transaction(bytes((START | mask,)), 1, None, f"start {mask:05b}", optional=True)


def stop(mode: StopMode | int = StopMode.DEAD) -> Transaction:
    m = StopMode(mode)
    return Transaction(bytes((STOP + m,)), 1, STOP_REPLY, f"stop {m.name.lower()}")


def encode_drives(drives: Mapping[int, Drive | int]) -> int:
    """The 16-bit manual-drive field: controller ``c`` at bits ``2c, 2c+1``."""
    field = 0
    for c, d in drives.items():
        field |= (Drive(d) & 0b11) << (2 * _ctrl(c))
    return field


def decode_drives(field: int) -> dict[int, Drive]:
    return {c: Drive((field >> (2 * c)) & 0b11) for c in range(MAX_CONTROLLERS)}


def manual_drive(drives: Mapping[int, Drive | int]) -> Transaction:
    """Manual drive of one board's controllers (the others: stop powered)."""
    return Transaction(bytes((MANUAL_DRIVE,)) + struct.pack("<H", encode_drives(drives)), 1,
                       MANUAL_DRIVE_REPLY, "manual drive")


def resync_bytes() -> bytes:
    """What completes any frame a board may be waiting on after a timeout or a garbled
    reply: the longest request is 3 bytes, so two more bytes end any frame begun; ``0x00``
    is the start-up byte (a manual drive completed by them stops every motor; a parameter
    value written by them does not move until a start; a counter defined by them shows as
    an encoder jump). Assumption: see the module docstring."""
    return bytes((INIT, INIT))


def request_length(first: int) -> int | None:
    """Bytes in the request that starts with ``first`` (None: not one this module sends)."""
    if first in (INIT, IDENTIFY, SWITCH_BOARD, STATUS) \
            or STOP <= first < STOP + len(StopMode) \
            or READ_POSITION <= first < READ_POSITION + 8 or START < first <= START | 0x1F:
        return 1
    if DEFINE_POSITION <= first < DEFINE_POSITION + 8 \
            or PARAM_SELECT <= first < PARAM_VALUE + 8 or first == MANUAL_DRIVE:
        return 3
    return None


# -- the sustained rate -------------------------------------------------------------------
@dataclass(frozen=True)
class SerialRate:
    """What one control cycle costs on the line: per axis a position read and a
    NEW_POSITION write, per board a start (and a board switch when there are two)."""

    axes: int
    boards: int
    transactions: int         # per cycle
    bytes: int                # per cycle, both directions
    turnaround_s: float       # the board's reply latency used
    cycle_s: float            # wire time + turnarounds
    min_step: float           # cycle_s with the margin, rounded up to the millisecond
    transactions_per_s: float
    encoder_update_hz: float  # each encoder is read once a cycle

    def to_json(self) -> dict:
        return dict(self.__dict__)


def transaction_time(tx: Transaction, baudrate: int = BAUDRATE,
                     turnaround_s: float = 0.0) -> float:
    """Seconds on the line: every byte at ``BITS_PER_BYTE / baudrate``, plus the board's
    turnaround before it answers."""
    return tx.wire_bytes * BITS_PER_BYTE / baudrate + turnaround_s


def cycle_transactions(ctrls: Iterable[tuple[int, int]]) -> list[Transaction]:
    """One worst-case cycle: read every position, write every NEW_POSITION, start each
    board; with more than one board, a switch (``0x29``, ``0x01``) before each board's
    share."""
    by_board: dict[int, list[int]] = {}
    for b, c in ctrls:
        by_board.setdefault(b, []).append(c)
    txs: list[Transaction] = []
    for cs in by_board.values():
        if len(by_board) > 1:
            txs += [switch_board(), identify()]
        txs += [read_position(c) for c in cs]
        for c in cs:
            txs += list(new_position(c, 0))
        txs.append(start(cs))
    return txs


def serial_rate(ctrls: int | Iterable[tuple[int, int]], baudrate: int = BAUDRATE,
                turnaround_s: float = 0.002, margin: float = 0.2) -> SerialRate:
    """The step a cycle of :func:`cycle_transactions` sustains.

    ``ctrls`` is the axes' ``(board, controller)`` pairs, or a number of axes on one board.
    ``margin`` is the fraction added for the host's own work in a cycle (the MPC's solve
    runs between the read and the write) before the loop's step may be set to it.
    """
    if isinstance(ctrls, int):
        ctrls = [(1, c) for c in range(ctrls)]
    ctrls = list(ctrls)
    txs = cycle_transactions(ctrls)
    cycle = sum(transaction_time(t, baudrate, turnaround_s) for t in txs)
    return SerialRate(axes=len(ctrls), boards=len({b for b, _ in ctrls}),
                      transactions=len(txs), bytes=sum(t.wire_bytes for t in txs),
                      turnaround_s=turnaround_s, cycle_s=cycle,
                      min_step=math.ceil(cycle * (1 + margin) * 1000 - 1e-9) / 1000,
                      transactions_per_s=len(txs) / cycle if cycle else math.inf,
                      encoder_update_hz=1 / cycle if cycle else math.inf)


def turnaround(elapsed_s: float, tx: Transaction, got: int,
               baudrate: int = BAUDRATE) -> float:
    """The board's turnaround in a timed transaction: the elapsed time less the wire time
    of the request and the ``got`` reply bytes."""
    return max(0.0, elapsed_s - (len(tx.request) + got) * BITS_PER_BYTE / baudrate)
