"""A simulated CAN I/O board (the dSPACE set-up of App. B) on python-can's virtual bus.

A thread with its own ``can.Bus(interface="virtual", channel=...)`` plays the board of
``shovel.drivers.can_io``: it answers sync frames with encoder frames (or streams them),
takes amplifier and z-PWM frames, and drives the loopback plant (the App. D models, the
only stand-in for hardware) with them in real time. The z input is the board's own
saw-tooth + comparator output (``shovel.drivers.pwm``) averaged over each 1 ms plant step,
so the carrier's ripple reaches the plant. A watchdog turns the outputs off when commands
stop for ``watchdog_s``.

Faults: ``silent`` (the board sends nothing), ``frozen`` (it repeats its last sample),
:meth:`jump`, :meth:`stick`, :meth:`send_malformed`.
"""

from __future__ import annotations

import threading
import time

import can
import numpy as np

from shovel.drivers import can_io, pwm
from shovel.planning.control.models import load_models
from shovel.planning.control.plant import LoopbackPlant


class CANBoardSim:
    def __init__(self, cfg, channel: str, initial_counts=None, mode: str = "sync",
                 report_hz: float = 200.0, sample_hz: float = 25000.0,
                 watchdog_s: float = 0.1, channels=None, dac_full_scale: int = 32767,
                 sync_id: int = 0x080, encoder_id: int = 0x180, command_id: int = 0x200,
                 pwm_id: int = 0x210) -> None:
        wiring = {a: dict(v) for a, v in can_io.DEFAULT_CHANNELS.items()}
        for a, v in (channels or {}).items():
            wiring[a] = {**wiring.get(a, {}), **v}
        self.wiring = {a: w for a, w in wiring.items() if a in cfg.axes}
        axes = list(self.wiring)
        models = load_models(cfg.models_path, axes)
        start = {a: (cfg.axes[a].counts_min + cfg.axes[a].counts_max) / 2 for a in axes}
        start.update(initial_counts or {})
        self.plant = LoopbackPlant(models, 0.001, start,
                                   limits={a: (cfg.axes[a].counts_min, cfg.axes[a].counts_max)
                                           for a in axes})
        self.mode, self.report_hz, self.sample_hz = mode, report_hz, sample_hz
        self.watchdog_s, self.dac = watchdog_s, dac_full_scale
        self.sync_id, self.encoder_id = sync_id, encoder_id
        self.command_id, self.pwm_id = command_id, pwm_id
        self.analog = [0] * can_io.N_ANALOG
        self.pwm: dict[int, pwm.ZCommand] = {}
        self.pwm_frames: list[pwm.ZCommand] = []
        self.outputs_off = True
        self.silent = False
        self.frozen = False
        self.offsets: dict[str, int] = {}
        self.seq = 0
        self.syncs = 0
        self._frozen_frames: list[can.Message] | None = None
        self._phase = 0                          # the saw-tooth counter, in board samples
        self._last_command = -1e9
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.bus = can.Bus(interface="virtual", channel=channel)
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._serve, name="can-board", daemon=True)
        self._thread.start()

    # -- controls ---------------------------------------------------------------------
    def jump(self, axis: str, counts: int = 500) -> None:
        with self._lock:
            self.offsets[axis] = self.offsets.get(axis, 0) + counts

    def stick(self, axis: str) -> None:
        with self._lock:
            self.plant.hold(axis)
            self.plant.stuck.add(axis)

    def heal(self) -> None:
        with self._lock:
            self.silent = self.frozen = False
            self._frozen_frames = None
            self.offsets.clear()
            self.plant.stuck.clear()

    def send_malformed(self) -> None:
        ch = self.wiring["shoulder"]["encoder"]
        self.bus.send(can.Message(arbitration_id=self.encoder_id + ch, data=b"\x01\x02\x03",
                                  is_extended_id=False))

    def drive(self, axis: str) -> float:
        """The amplifier input of ``axis`` now, averaged over one carrier period."""
        with self._lock:
            return self._drive(axis, None)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.bus.shutdown()

    # -- the board --------------------------------------------------------------------
    def _drive(self, axis: str, n_samples: int | None) -> float:
        w = self.wiring[axis]
        if self.outputs_off:
            return 0.0
        sign = -1.0 if float(w.get("sign", 1.0)) < 0 else 1.0
        if w.get("output", "analog") == "analog":
            return sign * self.analog[int(w.get("command", 0))] / self.dac
        z = self.pwm.get(int(w.get("pwm", 0)))
        if z is None or not z.enable or z.period_samples == 0:
            return 0.0
        n = n_samples or z.period_samples
        duty = float(np.mean(pwm.enable_signal(z.level, z.period_samples, n, self._phase)))
        return sign * (-duty if z.direction else duty)

    def _advance(self) -> None:
        n = int((time.monotonic() - self._t0) / self.plant.internal_dt) - self.plant.n_steps
        per_step = max(1, int(round(self.sample_hz * self.plant.internal_dt)))
        for _ in range(max(0, min(n, 1000))):
            if time.monotonic() - self._last_command > self.watchdog_s:
                self.outputs_off = True
            u = {a: self._drive(a, per_step) for a in self.wiring}
            self._phase += per_step
            self.plant.steps(u, 1)

    def _frames(self, echo: int) -> list[can.Message]:
        counts = self.plant.counts()
        self.seq = (self.seq + 1) & 0xFFFF
        out = []
        for a, w in self.wiring.items():
            scale = float(w.get("encoder_scale", 1.0))
            raw = round((counts[a] + self.offsets.get(a, 0)) * scale
                        + float(w.get("encoder_offset", 0.0)))
            status = can_io.STATUS_OUTPUTS_OFF if self.outputs_off else 0
            out.append(can.Message(arbitration_id=self.encoder_id + int(w["encoder"]),
                                   data=can_io.encode_encoder(raw, self.seq, echo, status),
                                   is_extended_id=False))
        return out

    def _report(self, echo: int) -> None:
        if self.silent:
            return
        frames = self._frames(echo)
        if self.frozen:
            if self._frozen_frames is None:
                self._frozen_frames = frames
            frames = [can.Message(arbitration_id=m.arbitration_id,
                                  data=m.data[:6] + bytes((echo,)) + m.data[7:],
                                  is_extended_id=False) for m in self._frozen_frames]
        for m in frames:
            self.bus.send(m)

    def _serve(self) -> None:
        next_report = time.monotonic()
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.001)
            with self._lock:
                self._advance()
                if msg is not None:
                    self._handle(msg)
                if self.mode == "stream" and time.monotonic() >= next_report:
                    next_report += 1.0 / self.report_hz
                    self._report(0)

    def _handle(self, msg: can.Message) -> None:
        i = msg.arbitration_id
        if i == self.sync_id and self.mode == "sync":
            self.syncs += 1
            self._report(msg.data[0] if msg.data else 0)
        elif i == self.command_id and len(msg.data) == 8:
            self.analog = list(can_io.decode_command(msg.data))
            self._last_command = time.monotonic()
            self.outputs_off = False
        elif self.pwm_id <= i < self.pwm_id + 4 and len(msg.data) == 6:
            z = can_io.decode_pwm(msg.data)
            self.pwm[i - self.pwm_id] = z
            self.pwm_frames.append(z)
