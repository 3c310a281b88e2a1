"""The z axis's pulse-width modulation (report App. B), as pure functions.

The RT100 drives its z motor with its own amplifier, controlled by three TTL-style
signals: *speed* and *direction*, constant levels, and *enable*, pulse-width modulated to
set the speed. App. B builds the PWM from a saw-tooth and a comparator, sampled at the
I/O system's rate (25 kHz on the dSPACE), and warns that the saw-tooth's frequency must be
much lower than that rate: a saw-tooth with only a few samples a period is aliased, the
comparator's output then takes only a few distinct duty cycles, and the speed can no
longer be varied.

Here the I/O board runs the saw-tooth as a counter ``0 .. N-1`` at its sample rate
(``N = sample_rate / carrier`` samples a period) and compares it with a threshold; the
host computes the duty cycle and direction from the command and sends the board ``N``
and the threshold (:func:`z_command`). The carrier is validated against the sample rate
(:func:`pwm_design`): at least ``min_samples`` samples a period, i.e. duty steps of at
most ``1 / min_samples``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.config.validate import integer, positive


@dataclass(frozen=True)
class PWMDesign:
    """A carrier on a board's sample grid."""

    sample_rate_hz: float
    period_samples: int          # N: saw-tooth samples a period

    @property
    def carrier_hz(self) -> float:
        """The carrier the board really produces (``sample_rate / N``)."""
        return self.sample_rate_hz / self.period_samples

    @property
    def duty_step(self) -> float:
        """The finest change of duty cycle (``1 / N``)."""
        return 1.0 / self.period_samples


def pwm_design(sample_rate_hz: float, carrier_hz: float, min_samples: int = 50) -> PWMDesign:
    """The PWM of ``carrier_hz`` on a board sampling at ``sample_rate_hz``.

    Raises :class:`InvalidConfig` if the carrier is not well below the sample rate
    (fewer than ``min_samples`` samples a period: App. B's aliasing warning).
    """
    for name, v in (("board sample rate", sample_rate_hz), ("PWM carrier", carrier_hz)):
        positive(v, name, unit="Hz")
    integer(min_samples, "pwm_min_samples", lo=2)
    n = int(round(sample_rate_hz / carrier_hz))
    if n < min_samples:
        raise InvalidConfig(
            f"PWM carrier {carrier_hz:g} Hz is too close to the board's sample rate "
            f"{sample_rate_hz:g} Hz: {sample_rate_hz / carrier_hz:.1f} samples a period, "
            f"need >= {min_samples} (App. B: the saw-tooth is aliased and the speed can no "
            f"longer be varied); use a carrier <= {sample_rate_hz / min_samples:g} Hz")
    return PWMDesign(float(sample_rate_hz), n)


def duty_direction(u: float, max_duty: float = 1.0) -> tuple[float, int]:
    """Duty cycle in ``[0, max_duty]`` and direction bit (1: negative) of command ``u``."""
    u = min(1.0, max(-1.0, float(u)))
    return abs(u) * max_duty, int(u < 0)


def threshold(duty: float, design: PWMDesign) -> int:
    """The comparator's level in saw-tooth counts for ``duty`` (``round(duty N)``)."""
    return int(round(min(1.0, max(0.0, duty)) * design.period_samples))


def sawtooth(n_samples: int, period: int, start: int = 0) -> np.ndarray:
    """The board's saw-tooth counter for ``n_samples`` samples from count ``start``."""
    return (np.arange(n_samples, dtype=np.int64) + int(start)) % int(period)


def comparator(saw: np.ndarray, level: int) -> np.ndarray:
    """The enable signal: high while the saw-tooth is below the level."""
    return saw < level


def enable_signal(level: int, period: int, n_samples: int, start: int = 0) -> np.ndarray:
    """Enable samples of the PWM (saw-tooth + comparator)."""
    return comparator(sawtooth(n_samples, period, start), level)


@dataclass(frozen=True)
class ZCommand:
    """What the I/O board needs for the z amplifier this cycle."""

    speed: int             # TTL level, constant
    direction: int         # TTL level: 1 drives towards negative counts
    enable: bool           # False: enable held low (the amplifier off)
    period_samples: int    # saw-tooth period N
    level: int             # comparator threshold, 0..N

    @property
    def duty(self) -> float:
        return (self.level / self.period_samples) if self.enable else 0.0

    def drive(self) -> float:
        """The normalized drive this gives on average (what the motor integrates)."""
        return -self.duty if self.direction else self.duty


def z_command(u: float, design: PWMDesign, speed_level: int = 1,
              max_duty: float = 1.0) -> ZCommand:
    """The z amplifier's signals for command ``u`` (``u = 0``: enable held low)."""
    duty, direction = duty_direction(u, max_duty)
    level = threshold(duty, design)
    return ZCommand(speed=int(bool(speed_level)), direction=direction, enable=level > 0,
                    period_samples=design.period_samples, level=level)
