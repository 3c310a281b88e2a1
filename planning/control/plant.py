"""The simulated plant: the identified models (App. D) of the configured axes, advanced.

It is the one thing that stands in for hardware, shared by the loopback driver
(:mod:`shovel.drivers.loopback`, the daemon and the tests) and the closed-loop simulator
(:mod:`shovel.planning.study.sim`). Each axis's model is advanced exactly by zero-order
hold at an internal step (``internal_dt``), its output quantized to whole encoder counts,
with optional Gaussian measurement noise and hard end-stops at the ends of the encoder
range. A pure core: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.planning.control.models import AxisModel


class LoopbackPlant:
    """Pure simulation core: ``step(u, dt)`` advances every axis by ``dt`` seconds.

    Parameters
    ----------
    models
        The axes' models in any time domain; they are discretized once at ``internal_dt``
        (zero-order hold, :meth:`AxisModel.discretize`).
    internal_dt
        The internal step (s); ``step(u, dt)`` takes ``round(dt / internal_dt)`` of them
        with ``u`` held (exact ZOH whenever ``dt`` is a multiple of ``internal_dt``).
    initial_counts
        Start positions (counts), the axis at rest; others start at 0.
    noise_counts
        Standard deviation of Gaussian measurement noise added before quantization.
    seed
        Seed of the noise generator (runs are repeatable).
    limits
        ``{axis: (counts_min, counts_max)}``: hard end-stops. An axis that reaches one
        stops dead there (its state set to rest at the stop) and stays while the input
        pushes into it.

    Notes
    -----
    ``output()`` is the exact (unquantized) position in counts; ``counts()`` the encoder
    reading. A step of ``n`` internal steps is taken with the precomputed ``A^n`` and
    ``sum A^i B``; only when it would end beyond an end-stop is it retaken internal step by
    internal step to find where the stop was hit. Axes in ``stuck`` do not move.
    """

    def __init__(self, models: Mapping[str, AxisModel], internal_dt: float = 0.001,
                 initial_counts: Mapping[str, float] | None = None,
                 noise_counts: float = 0.0, seed: int = 0,
                 limits: Mapping[str, tuple[float, float]] | None = None) -> None:
        self.internal_dt = float(internal_dt)
        if not (math.isfinite(self.internal_dt) and self.internal_dt > 0):
            raise InvalidConfig(f"loopback plant: internal_dt must be > 0, got {internal_dt}")
        self.axes = tuple(models)
        self._models = {a: m.discretize(self.internal_dt) for a, m in models.items()}
        self._x = {a: np.zeros(m.order) for a, m in self._models.items()}
        self._rng = np.random.default_rng(seed)
        self.noise_counts = float(noise_counts)
        self.limits = {a: (float(lo), float(hi)) for a, (lo, hi) in (limits or {}).items()}
        self.stuck: set[str] = set()
        self.n_steps = 0
        self._powers: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        self._rest: dict[str, np.ndarray] = {}
        for a, y0 in (initial_counts or {}).items():
            self.set_position(a, float(y0))

    @property
    def t(self) -> float:
        """Simulated time (s): the internal steps taken so far."""
        return self.n_steps * self.internal_dt

    def _rest_direction(self, axis: str) -> np.ndarray:
        """The state of the axis at rest at one count (the integrator's eigenvector)."""
        d = self._rest.get(axis)
        if d is None:
            m = self._models[axis]
            w, v = np.linalg.eig(m.A)
            k = int(np.argmin(np.abs(w - 1.0)))
            d = np.real(v[:, k])
            d = d / float((m.C @ d)[0])
            self._rest[axis] = d
        return d

    def set_position(self, axis: str, counts: float) -> None:
        """Place the axis at rest at ``counts`` (moves the integrator state)."""
        self._x[axis] = self._rest_direction(axis) * float(counts)

    def _power(self, axis: str, n: int) -> tuple[np.ndarray, np.ndarray]:
        key = (axis, n)
        p = self._powers.get(key)
        if p is None:
            m = self._models[axis]
            An, Bn = np.eye(m.order), np.zeros(m.order)
            for _ in range(n):
                Bn = m.A @ Bn + m.B[:, 0]
                An = m.A @ An
            p = self._powers[key] = (An, Bn)
        return p

    def step(self, u: Mapping[str, float], dt: float) -> None:
        """Advance by ``dt`` (rounded to whole internal steps, at least one) with ``u`` held."""
        self.steps(u, max(1, int(round(dt / self.internal_dt))))

    def steps(self, u: Mapping[str, float], n: int) -> None:
        """Advance by ``n`` internal steps with ``u`` held."""
        if n <= 0:
            return
        for a, m in self._models.items():
            if a in self.stuck:
                continue
            ua = float(u.get(a, 0.0))
            An, Bn = self._power(a, n)
            x0 = self._x[a]
            x = An @ x0 + Bn * ua
            lim = self.limits.get(a)
            if lim is not None and not lim[0] <= float((m.C @ x)[0]) <= lim[1]:
                x = self._fine_steps(a, x0, ua, n)
            self._x[a] = x
        self.n_steps += n

    def _fine_steps(self, axis: str, x: np.ndarray, u: float, n: int) -> np.ndarray:
        m = self._models[axis]
        lo, hi = self.limits[axis]
        bu = m.B[:, 0] * u
        for _ in range(n):
            x = m.A @ x + bu
            y = float((m.C @ x)[0])
            if y > hi:
                x = self._rest_direction(axis) * hi
            elif y < lo:
                x = self._rest_direction(axis) * lo
        return x

    def hold(self, axis: str) -> None:
        """Stop ``axis`` dead where it is (used for a stuck axis)."""
        self.set_position(axis, self.output()[axis])

    def output(self) -> dict[str, float]:
        return {a: float((m.C @ self._x[a])[0] + 0.0) for a, m in self._models.items()}

    def counts(self) -> dict[str, int]:
        y = self.output()
        if self.noise_counts > 0:
            y = {a: v + self._rng.normal(0.0, self.noise_counts) for a, v in y.items()}
        return {a: int(np.round(v)) for a, v in y.items()}
