"""The dSPACE-style set-up over CAN (python-can): report ch. 2 and App. B.

In the report's second set-up the encoders are read directly and the amplifiers driven
directly, all updated together. Here an I/O board on a CAN bus does the sampling: encoder
counts arrive in frames, amplifier commands leave in frames. The frames (IDs from
``[driver.can]``, all little-endian):

=============== ========= ===== =================================================
frame           id        dlc   data
=============== ========= ===== =================================================
sync            sync_id   1     ``u8 seq``: sample every encoder now and report
encoder         enc_id+ch 8     ``i32 raw count, u16 sample seq, u8 sync echo,
                                u8 status`` (bit 0: board's outputs off)
amplifiers      cmd_id    8     ``4 x i16``: channel ``k``'s command,
                                ``round(u * dac_full_scale)`` (±10 V full scale)
z PWM           pwm_id+k  6     ``u8 flags`` (bit 0 speed, 1 direction, 2 enable),
                                ``u8 0, u16 period N, u16 comparator level``
=============== ========= ===== =================================================

Counts are ``(raw - encoder_offset) / encoder_scale`` (App. B: the counts do not match the
encoder specification, but by a constant scale). In ``mode = "sync"`` (default) a read
sends a sync frame and waits ``timeout_s`` for every channel's reply (no reply: the board
is silent, :class:`LinkLost`); in ``mode = "stream"`` the board reports on its own and a
read takes the newest frames. A sample whose sequence number has not advanced carries the
time it first arrived, so a board that repeats itself ends as a :class:`StaleReading`.
The board is expected to turn its outputs off if commands stop (a watchdog).

The z axis is driven through its own amplifier (App. B) with speed, direction and a
pulse-width modulated enable: :mod:`shovel.drivers.pwm`.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from shovel.config import settings
from shovel.config.errors import InvalidConfig, LinkLost, ProtocolError
from shovel.config.validate import as_table
from shovel.drivers import pwm
from shovel.drivers.base import Reading, SafeDriver, driver_settings

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig

ENCODER = struct.Struct("<iHBB")
COMMAND = struct.Struct("<4h")
PWM = struct.Struct("<BBHH")
N_ANALOG = 4
STATUS_OUTPUTS_OFF = 0x01
FLAG_SPEED, FLAG_DIRECTION, FLAG_ENABLE = 0x01, 0x02, 0x04

#: the RT100's wiring on the I/O board (App. B, fig. B.1) as tables, from
#: :data:`shovel.config.settings.DEFAULT_CHANNELS`
DEFAULT_CHANNELS: dict[str, dict[str, Any]] = {
    a: as_table(c) for a, c in settings.DEFAULT_CHANNELS.items()}


# -- frames (pure; the board simulator uses the same functions) ------------------------
def encode_encoder(raw: int, seq: int, echo: int = 0, status: int = 0) -> bytes:
    return ENCODER.pack(int(raw), int(seq) & 0xFFFF, int(echo) & 0xFF, int(status) & 0xFF)


def decode_encoder(data: bytes) -> tuple[int, int, int, int]:
    """``(raw, seq, echo, status)`` of an encoder frame."""
    if len(data) != ENCODER.size:
        raise ProtocolError(f"can driver: encoder frame of {len(data)} bytes, expected 8")
    return ENCODER.unpack(bytes(data))


def encode_command(values: list[int]) -> bytes:
    return COMMAND.pack(*[max(-32768, min(32767, int(v))) for v in values])


def decode_command(data: bytes) -> tuple[int, ...]:
    return COMMAND.unpack(bytes(data))


def encode_pwm(z: pwm.ZCommand) -> bytes:
    flags = (FLAG_SPEED if z.speed else 0) | (FLAG_DIRECTION if z.direction else 0) \
        | (FLAG_ENABLE if z.enable else 0)
    return PWM.pack(flags, 0, z.period_samples, z.level)


def decode_pwm(data: bytes) -> pwm.ZCommand:
    flags, _, period, level = PWM.unpack(bytes(data))
    return pwm.ZCommand(speed=int(bool(flags & FLAG_SPEED)),
                        direction=int(bool(flags & FLAG_DIRECTION)),
                        enable=bool(flags & FLAG_ENABLE), period_samples=period, level=level)


@dataclass(frozen=True)
class Channel:
    """How one axis is wired to the board."""

    axis: str
    encoder: int
    output: str            # "analog" | "pwm"
    index: int             # analog channel or PWM output
    encoder_scale: float = 1.0
    encoder_offset: float = 0.0
    sign: float = 1.0      # -1: the amplifier's positive drives counts down


class CANIODriver(SafeDriver):
    """The I/O board on a CAN bus.

    Parameters
    ----------
    cfg
        The rig configuration and its ``[driver.can]``
        (:class:`~shovel.config.settings.CANConfig`).
    **options
        Any setting of ``[driver.can]``, over the configured one: ``interface``,
        ``channel``, ``bitrate``, ``bus_options`` (the python-can bus,
        ``can.Bus(interface=..., channel=..., ...)``); ``axes`` (default every configured
        axis with a channel); ``channels`` (``{axis: {encoder, output = "analog"|"pwm",
        command | pwm, encoder_scale, encoder_offset, sign}}`` over
        :data:`DEFAULT_CHANNELS`); ``mode`` (``"sync"`` or ``"stream"``, see the module);
        ``sync_id``, ``encoder_id``, ``command_id``, ``pwm_id`` (frame IDs; encoder and
        PWM: base + channel); ``timeout_s`` (how long a read waits for the board);
        ``dac_full_scale`` (the amplifier command value at ``u = 1``);
        ``board_sample_hz``, ``pwm_carrier_hz``, ``pwm_min_samples``, ``speed_level``,
        ``max_duty`` (the z PWM, :func:`~shovel.drivers.pwm.pwm_design`; refused when
        aliased); the safety settings.
    """

    def __init__(self, cfg: RigConfig, **options: Any) -> None:
        s = driver_settings(cfg, "can", **options)
        where = f"{cfg.path}: [driver.can]"
        wiring = s.channels
        axes = s.axes
        if axes is None:
            axes = tuple(a for a in (*cfg.plane, *cfg.axes) if a in wiring)
            axes = tuple(dict.fromkeys(axes))
        super().__init__(cfg, tuple(axes), "can", s.safety)
        self.channels: dict[str, Channel] = {}
        for a in self.axes:
            w = wiring.get(a)
            if w is None or w.encoder is None:
                raise InvalidConfig(f"{where}: no channel for axis {a} "
                                    f"(set channels.{a}.encoder = N)")
            idx = w.command if w.output == "analog" else w.pwm
            if w.output == "analog" and not 0 <= idx < N_ANALOG:
                raise InvalidConfig(f"{where}: channels.{a}.command must be 0..{N_ANALOG - 1}")
            if w.encoder_scale == 0:
                raise InvalidConfig(f"{where}: channels.{a}.encoder_scale must not be 0")
            self.channels[a] = Channel(a, w.encoder, w.output, idx, w.encoder_scale,
                                       w.encoder_offset, -1.0 if w.sign < 0 else 1.0)
        enc = [c.encoder for c in self.channels.values()]
        outs = [(c.output, c.index) for c in self.channels.values()]
        if len(set(enc)) != len(enc) or len(set(outs)) != len(outs):
            raise InvalidConfig(f"{where}: two axes share an encoder or an output channel")
        self.pwm = pwm.pwm_design(s.pwm.board_sample_hz, s.pwm.pwm_carrier_hz,
                                  s.pwm.pwm_min_samples)
        self.interface, self.channel, self.bitrate = s.bus.interface, s.bus.channel, s.bus.bitrate
        self.bus_options = dict(s.bus.bus_options)
        self.mode, self.timeout_s = s.mode, s.timeout_s
        self.sync_id, self.encoder_id = s.sync_id, s.encoder_id
        self.command_id, self.pwm_id = s.command_id, s.pwm_id
        self.dac_full_scale, self.speed_level, self.max_duty = \
            s.dac_full_scale, s.pwm.speed_level, s.pwm.max_duty
        self._by_id = {self.encoder_id + c.encoder: c for c in self.channels.values()}
        self._bus = None
        self._seq = 0
        self._samples: dict[str, tuple[int, int, float]] = {}   # axis -> seq, counts, t
        self.board_status = 0
        self.frames_in = self.frames_out = 0
        self.last_z: dict[str, pwm.ZCommand] = {}

    # -- back end ---------------------------------------------------------------------
    def _open(self) -> None:
        import can

        kw = dict(self.bus_options)
        if self.bitrate is not None:
            kw["bitrate"] = self.bitrate
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self._by_id]
        try:
            self._bus = can.Bus(interface=self.interface, channel=self.channel,
                                can_filters=filters, **kw)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise LinkLost(f"can driver: cannot open {self.interface}:{self.channel}: {e}") \
                from None
        self._samples.clear()
        self._send_outputs({a: 0.0 for a in self.axes})

    def _send(self, arbitration_id: int, data: bytes) -> None:
        import can

        self._bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                   is_extended_id=False), timeout=self.timeout_s)
        self.frames_out += 1

    def _take(self, msg: Any, echo: int | None) -> Channel | None:
        """Record an encoder frame; its channel if it is an answer we are waiting for."""
        ch = self._by_id.get(msg.arbitration_id)
        if ch is None:
            return None
        raw, seq, e, status = decode_encoder(msg.data)
        self.frames_in += 1
        self.board_status = status
        if echo is not None and e != echo:
            return None                                    # a late answer to an older sync
        counts = int(round((raw - ch.encoder_offset) / ch.encoder_scale))
        prev = self._samples.get(ch.axis)
        if prev is not None and prev[0] == seq:
            t = prev[2]                                    # not a new sample
        else:                                              # when it arrived, monotonic
            age = time.time() - msg.timestamp if msg.timestamp else 0.0
            t = time.monotonic() - min(max(0.0, age), 1.0)
        self._samples[ch.axis] = (seq, counts, t)
        return ch

    def _wait_for(self, waiting: set[str], echo: int | None) -> None:
        deadline = time.monotonic() + self.timeout_s
        while waiting:
            remaining = deadline - time.monotonic()
            msg = self._bus.recv(timeout=remaining) if remaining > 0 else None
            if msg is None:
                break
            ch = self._take(msg, echo)
            if ch is not None:
                waiting.discard(ch.axis)

    def _read(self) -> Reading:
        if self.mode == "sync":
            self._seq = (self._seq + 1) & 0xFF
            self._send(self.sync_id, bytes((self._seq,)))
            waiting = set(self.axes)
            self._wait_for(waiting, self._seq)
        else:
            for _ in range(10_000):                        # drain what the board streamed
                msg = self._bus.recv(timeout=0.0)
                if msg is None:
                    break
                self._take(msg, None)
            waiting = {a for a in self.axes if a not in self._samples}
            self._wait_for(waiting, None)
        if waiting:
            raise LinkLost(f"can driver: board silent: no encoder frame for "
                           f"{', '.join(sorted(waiting))} within {self.timeout_s * 1e3:.0f} ms"
                           + (" of the sync" if self.mode == "sync" else ""))
        counts = {a: self._samples[a][1] for a in self.axes}
        return Reading(min(self._samples[a][2] for a in self.axes), counts)

    def _send_outputs(self, commands: Mapping[str, float]) -> None:
        analog = [0] * N_ANALOG
        zs = {}
        for a, ch in self.channels.items():
            u = ch.sign * commands.get(a, 0.0)
            if ch.output == "analog":
                analog[ch.index] = round(max(-1.0, min(1.0, u)) * self.dac_full_scale)
            else:
                zs[a] = pwm.z_command(u, self.pwm, self.speed_level, self.max_duty)
        self._send(self.command_id, encode_command(analog))
        for a, z in zs.items():
            self._send(self.pwm_id + self.channels[a].index, encode_pwm(z))
        self.last_z = zs

    def _write(self, commands: Mapping[str, float]) -> None:
        self._send_outputs(commands)

    def _stop(self) -> None:
        if self._bus is not None:
            self._send_outputs({a: 0.0 for a in self.axes})

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def _detail(self) -> dict:
        return {"interface": self.interface, "channel": str(self.channel), "mode": self.mode,
                "frames_in": self.frames_in, "frames_out": self.frames_out,
                "board_outputs_off": bool(self.board_status & STATUS_OUTPUTS_OFF),
                "pwm": {"carrier_hz": self.pwm.carrier_hz,
                        "period_samples": self.pwm.period_samples,
                        "duty_step": self.pwm.duty_step},
                "z": {a: {"duty": z.duty, "direction": z.direction, "level": z.level}
                      for a, z in self.last_z.items()}}
