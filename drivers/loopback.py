"""The loopback driver: the simulated plant (App. D models) behind the driver interface.

The plant itself is the pure core :class:`~shovel.planning.control.plant.LoopbackPlant`,
shared with the closed-loop simulator. :class:`LoopbackDriver` puts it behind the driver
interface (and its safety layer), on the wall clock (the daemon) or stepped (simulation,
tests), with injectable faults.
"""

from __future__ import annotations

import time
from collections.abc import Generator, Mapping
from typing import TYPE_CHECKING, Any

from shovel.config.errors import AxisStalled, HomingFailed, InvalidConfig, LinkLost
from shovel.drivers.base import Reading, SafeDriver, driver_settings, home_counts
from shovel.planning.control.models import AxisModel
from shovel.planning.control.plant import LoopbackPlant

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig


FAULTS = ("stale", "disconnect", "jump", "stuck")
#: the simulated drive's input while jogging, and at most while homing with its gain
JOB_COMMAND = 0.5
HOME_COMMAND = 1.0
HOME_GAIN = 0.03          # input per count of error
HOME_TIMEOUT_S = 120.0


class LoopbackDriver(SafeDriver):
    """The simulated rig behind the driver interface (every optional capability of
    :class:`~shovel.drivers.base.Driver`: a stepped clock, fault injection, homing and
    jogging).

    The simulated encoders are absolute (``homed`` from the start), so homing needs no end
    stops here: it drives every axis to where the real rig's homing leaves it
    (``[axes.NAME] home_counts``), the first of the RT100's homing order (z) last, so a
    simulated run sees the same pose after ``shovel cmd home``. A jog drives its axis to
    its target (at most ``u = ±0.5``), or until the time is up.

    Parameters
    ----------
    cfg
        The rig configuration: the axes, their encoder ranges (the plant's hard
        end-stops), the model file and ``[driver.loopback]``
        (:class:`~shovel.config.settings.LoopbackConfig`: ``clock``, ``seed``,
        ``noise_counts``, ``internal_dt``, ``axes``, ``initial_counts``, the safety
        settings).
    models
        ``{axis: AxisModel}``; default: the configured model file (App. D).
    **options
        Any setting of ``[driver.loopback]``, over the configured one. ``clock``:
        ``"wall"``, the plant advances with the real time elapsed between calls (the
        daemon); ``"stepped"``, it advances only in :meth:`advance` and readings are timed
        by the simulated clock (simulation, tests). ``axes``: default every configured
        axis, plane axes first. ``initial_counts``: default the middle of each axis's
        encoder range.
    """

    injectable = FAULTS

    def __init__(self, cfg: RigConfig, models: Mapping[str, AxisModel] | None = None,
                 **options: Any) -> None:
        s = driver_settings(cfg, "loopback", **options)
        axes = s.axes
        if axes is None:
            axes = tuple(cfg.plane) + tuple(a for a in cfg.axes if a not in cfg.plane)
        super().__init__(cfg, tuple(axes), "loopback", s.safety)
        if models is None:
            from shovel.planning.control.models import load_models

            models = load_models(cfg.models_path, list(self.axes))
        missing = [a for a in self.axes if a not in models]
        if missing:
            raise InvalidConfig(f"loopback driver: no model for axis {', '.join(missing)}")
        start = {a: (cfg.axes[a].counts_min + cfg.axes[a].counts_max) / 2 for a in self.axes}
        if s.start is not None:          # a plane position, field units
            if len(s.start) != len(cfg.plane):
                raise InvalidConfig(f"loopback driver: start needs {len(cfg.plane)} numbers "
                                    f"(one per plane axis: {', '.join(cfg.plane)})")
            for a, v in zip(cfg.plane, s.start, strict=True):
                ax = cfg.axes[a]
                c = ax.to_counts(float(v))
                if not ax.counts_min <= c <= ax.counts_max and a in start:
                    raise InvalidConfig(f"loopback driver: start {v:g} on axis {a} is "
                                        f"outside its travel")
                if a in start:
                    start[a] = float(c)
        for a, v in (s.initial_counts or {}).items():
            if a not in start:
                raise InvalidConfig(f"loopback driver: initial_counts names unknown axis {a!r}")
            start[a] = float(v)
        self.clock = s.clock
        self.plant = LoopbackPlant({a: models[a] for a in self.axes}, s.internal_dt, start,
                                   s.noise_counts, s.seed,
                                   limits={a: (cfg.axes[a].counts_min, cfg.axes[a].counts_max)
                                           for a in self.axes})
        self._u: dict[str, float] = {a: 0.0 for a in self.axes}
        self.command_timeout = float(s.safety.command_timeout_s)
        self._cmd_t = 0.0                  # plant time of the last command
        self.watchdog_trips = 0            # times the amplifier watchdog zeroed the inputs
        self._t0 = 0.0                     # wall time at plant time 0
        self._stale: Reading | None = None
        self._disconnected = False
        self._offsets: dict[str, int] = {}

    # -- clock ------------------------------------------------------------------------
    def _now(self) -> float:
        return self.plant.t if self.clock == "stepped" else time.monotonic()

    def _sync(self) -> None:
        """Wall clock: bring the plant up to now with the held input."""
        if self.clock != "wall" or not self.is_open:
            return
        lag = time.monotonic() - self._t0 - self.plant.t
        self._run_plant(int(lag / self.plant.internal_dt))

    def _run_plant(self, n: int) -> None:
        """``n`` internal steps of the plant with the held input, as the amplifiers would
        apply it: ``command_timeout_s`` after the last command their watchdog puts every
        input at zero (a frozen controller must not leave its last command applied)."""
        u = self._plant_input()
        if n <= 0:
            return
        if self.command_timeout > 0 and any(u.values()):
            dt = self.plant.internal_dt
            k = max(0, min(n, int((self._cmd_t + self.command_timeout - self.plant.t) / dt)))
            self.plant.steps(u, k)
            if k < n:
                self._u = {a: 0.0 for a in self.axes}
                self.watchdog_trips += 1
                self.plant.steps(self._u, n - k)
            return
        self.plant.steps(u, n)

    def _commanded(self, u: Mapping[str, float]) -> None:
        self._u = {a: float(u.get(a, 0.0)) for a in self.axes}
        self._cmd_t = self.plant.t

    def _plant_input(self) -> dict[str, float]:
        # a lost link leaves the amplifiers unpowered (their watchdog), as on the rig
        return {a: 0.0 for a in self.axes} if self._disconnected else self._u

    @property
    def stepped(self) -> bool:
        """True with ``clock="stepped"``: the plant moves only in :meth:`advance`."""
        return self.clock == "stepped"

    def advance(self, dt: float) -> None:
        """Stepped clock: move the simulation on by ``dt`` with the held input."""
        if self.clock != "stepped":
            raise InvalidConfig("loopback driver: advance() is for the stepped clock")
        if self.command_timeout > 0 and any(self._plant_input().values()) and \
                self.plant.t + dt > self._cmd_t + self.command_timeout:
            self._run_plant(int(round(dt / self.plant.internal_dt)))
            return
        self.plant.step(self._plant_input(), dt)

    def min_step(self) -> float:
        """The plant's internal integration step."""
        return self.plant.internal_dt

    # -- back end ---------------------------------------------------------------------
    def _open(self) -> None:
        if self._disconnected:
            raise LinkLost("loopback driver: connection lost (injected)")
        self._t0 = time.monotonic() - self.plant.t
        self._u = {a: 0.0 for a in self.axes}

    def _read(self) -> Reading:
        self._sync()
        if self._disconnected:
            raise LinkLost("loopback driver: connection lost (injected)")
        if self._stale is not None:
            return self._stale
        counts = self.plant.counts()
        for a, off in self._offsets.items():
            counts[a] += off
        t = self.plant.t if self.clock == "stepped" else self._t0 + self.plant.t
        return Reading(t, counts)

    def _write(self, commands: Mapping[str, float]) -> None:
        self._sync()
        if self._disconnected:
            raise LinkLost("loopback driver: connection lost (injected)")
        self._commanded(commands)

    def _stop(self) -> None:
        self._sync()
        self._u = {a: 0.0 for a in self.axes}
        if self._disconnected:
            raise LinkLost("loopback driver: connection lost (injected)")

    def _close(self) -> None:
        self._sync()
        self._u = {a: 0.0 for a in self.axes}

    def _detail(self) -> dict:
        return {"clock": self.clock, "plant_t": self.plant.t,
                "injected": self.injected(), "watchdog_trips": self.watchdog_trips}

    # -- homing and jogging (simulated: the plant driven directly) ---------------------
    def _drive(self, u: Mapping[str, float]) -> dict[str, int]:
        """Hold ``u`` on the plant from now; the counts now."""
        self._sync()
        if self._disconnected:
            raise LinkLost("loopback driver: connection lost (injected)")
        self._commanded(u)
        return self.plant.counts()

    def _home_steps(self) -> Generator[dict, None, dict]:
        from shovel.drivers.rt100_protocol import HOME_ORDER

        order = [a for a in HOME_ORDER if a in self.axes] + \
            [a for a in self.axes if a not in HOME_ORDER]
        targets = {a: home_counts(self.cfg, a) for a in self.axes}
        phases = [order[1:], order[:1]] if len(order) > 1 else [order]
        t0, last = self._now(), None
        for group in phases:
            while True:
                counts = self._drive({})
                err = {a: targets[a] - counts[a] for a in group}
                if all(abs(e) <= 1 for e in err.values()) and counts == last:
                    break
                if self._now() - t0 > HOME_TIMEOUT_S:
                    raise HomingFailed(f"loopback driver: {', '.join(group)} not home within "
                                       f"{HOME_TIMEOUT_S:g} s")
                last = counts
                self._drive({a: max(-HOME_COMMAND, min(HOME_COMMAND, HOME_GAIN * e))
                             for a, e in err.items()})
                yield {"phase": "to_home", "axis": group[0], "order": order,
                       "counts": counts, "target": {a: targets[a] for a in group}}
        counts = self._drive({})
        return {"phase": "done", "order": order, "counts": counts}

    def _jog_steps(self, axis: str, counts: int, seconds: float
                   ) -> Generator[dict, None, dict]:
        sign = 1 if counts > 0 else -1
        start = self._drive({})[axis]
        end, t0 = start + counts, self._now()
        best, best_t, last, ended = start, t0, None, None
        pos = start
        try:
            while True:
                pos = self._drive({})[axis]
                t = self._now()
                if abs(end - pos) <= 1 and pos == last:
                    ended = "distance"
                elif t - t0 >= seconds:
                    ended = "time"
                elif (pos - best) * sign > self.safety.stall_counts:
                    best, best_t = pos, t
                elif abs(end - pos) > 1 and t - best_t > max(0.5, self.safety.stall_time_s):
                    raise AxisStalled(f"loopback driver: {axis} did not move while jogging",
                                      axis=axis)
                if ended:
                    break
                last = pos
                self._drive({axis: max(-JOB_COMMAND, min(JOB_COMMAND,
                                                         HOME_GAIN * (end - pos)))})
                yield {"phase": "jogging", "axis": axis, "counts": {axis: pos}, "target": end}
        finally:
            self._u = {a: 0.0 for a in self.axes}
        return {"phase": "done", "axis": axis, "counts": {axis: pos}, "target": end,
                "moved": pos - start, "ended_by": ended}

    # -- fault injection (tests) ------------------------------------------------------
    def inject(self, fault: str, axis: str | None = None, **params: Any) -> None:
        """Make the simulated rig misbehave.

        ``"stale"``: readings freeze (same time, same counts) from now on;
        ``"disconnect"``: every call fails as a lost link, the plant's input drops to 0;
        ``"jump"``: the encoder of ``axis`` (default: the first) gains ``counts`` (default
        500) at once; ``"stuck"``: ``axis`` (default: the first) stops dead and stays.
        """
        if fault not in FAULTS:
            raise InvalidConfig(f"loopback driver: unknown fault {fault!r} "
                                f"(one of {', '.join(FAULTS)})")
        if axis is not None and axis not in self.axes:
            raise InvalidConfig(f"loopback driver: no axis {axis!r}")
        target = axis or self.axes[0]
        self._sync()
        if fault == "stale":
            counts = self.plant.counts()
            for a, off in self._offsets.items():
                counts[a] += off
            t = self.plant.t if self.clock == "stepped" else self._t0 + self.plant.t
            self._stale = Reading(t, counts)
        elif fault == "disconnect":
            self._disconnected = True
        elif fault == "jump":
            self._offsets[target] = self._offsets.get(target, 0) + int(params.get("counts", 500))
        else:
            self.plant.hold(target)
            self.plant.stuck.add(target)

    def clear_faults(self) -> None:
        """Undo every injected fault (the driver's latched fault needs ``reset()``)."""
        self._sync()
        self._stale = None
        self._disconnected = False
        self._offsets.clear()
        self.plant.stuck.clear()

    def injected(self) -> list[str]:
        """The injected faults in force: ``stale``, ``disconnect``, ``jump:AXIS``,
        ``stuck:AXIS``."""
        out = (["stale"] if self._stale is not None else []) \
            + (["disconnect"] if self._disconnected else [])
        out += [f"jump:{a}" for a in self._offsets] + [f"stuck:{a}" for a in self.plant.stuck]
        return out
