"""The stabilizing controller ``C`` of the closed-loop experiment (report §3, fig. 3.1)."""

from __future__ import annotations

import numpy as np

from shovel.config.settings import AxisGains


class PIDController:
    """The stabilizing controller ``C`` of fig. 3.1, discretized (Tustin) at ``dt``.

    ``C(s) = kp + ki/s + kd s/(1 + s/ω_d)``; :meth:`step` maps the error ``e`` (counts)
    to the controller's output (normalized input), one sample at a time.
    """

    def __init__(self, gains: AxisGains, dt: float) -> None:
        from scipy.signal import cont2discrete

        self.gains = gains
        self.dt = float(dt)
        wd = 2 * np.pi * gains.derivative_corner
        # kp + kd s/(1 + s/wd) = ((kp/wd + kd) s + kp)/(s/wd + 1); with ki over s(s/wd + 1)
        num, den = np.array([gains.kp / wd + gains.kd, gains.kp]), np.array([1.0 / wd, 1.0])
        if gains.ki > 0:
            num = np.polyadd(np.polymul(num, [1.0, 0.0]), gains.ki * den)
            den = np.polymul(den, [1.0, 0.0])
        bd, ad, _ = cont2discrete((num, den), self.dt, method="bilinear")
        bd = np.ravel(bd)
        self.b = bd / ad[0]
        self.a = np.asarray(ad, dtype=float) / ad[0]
        self._z = np.zeros(len(self.a) - 1)

    def reset(self) -> None:
        self._z[:] = 0.0

    def step(self, e: float) -> float:
        """Advance one sample (transposed direct form II)."""
        b, a, z = self.b, self.a, self._z
        y = b[0] * e + (z[0] if z.size else 0.0)
        for i in range(z.size - 1):
            z[i] = b[i + 1] * e + z[i + 1] - a[i + 1] * y
        if z.size:
            z[-1] = b[-1] * e - a[-1] * y
        return float(y)

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        zi = np.exp(-2j * np.pi * np.asarray(f_hz, dtype=float) * self.dt)
        return np.polyval(self.b[::-1], zi) / np.polyval(self.a[::-1], zi)
