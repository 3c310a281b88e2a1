"""Axis models: loading the identified models of App. D, discretizing them at the step.

Assumptions (docs/reference.md, "The report's facts the code assumes"), made here where
the models are loaded:

* the input of every model is the normalized amplifier command in ``[-1, 1]`` (dSPACE
  scales 0-10 V to 0-1), the output is encoder counts; with these the shoulder and z
  velocity gains are about 77 and 79 counts/s per unit input;
* App. D prints all matrices as "discrete time ... for a step size of 0.03 s", but only
  the elbow's (11 states) is: the shoulder's and z's (4 states each) have the eigenvalues
  of continuous-time models (-19.2+-22.5j, -23.1, 0 and -6.7+-66.2j, -25.1, 0), so the
  model file marks them continuous and they are discretized by zero-order hold
  (``scipy.signal.cont2discrete``) at the configured step.

A model file is TOML with one table per axis::

    [shoulder]
    time = "continuous"        # or "discrete" (with dt = ...) or "tf"
    A = [[...]]; B = [[...]]; C = [[...]]; D = [[...]]
    # or, for a transfer function: num = [...], den = [...] (continuous unless dt given)

``shovel ident`` writes the same format (:func:`write_models`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.config.validate import read_toml


@dataclass(frozen=True)
class AxisModel:
    """A single-input single-output linear model of one axis.

    ``dt`` is ``None`` for a continuous-time model, else the sample time in seconds.
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float | None = None
    source: str = ""

    @property
    def order(self) -> int:
        return int(self.A.shape[0])

    @property
    def continuous(self) -> bool:
        return self.dt is None

    def discretize(self, dt: float) -> AxisModel:
        """This model as a discrete model at step ``dt`` (zero-order hold).

        A continuous model is discretized with ``scipy.signal.cont2discrete``; a discrete
        model is returned as is at its own step, raised to an integer power for an integer
        multiple of it, and otherwise resampled through its matrix logarithm where that is
        real (it is not for models with negative real poles, such as the elbow's).
        """
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise InvalidConfig(f"model {self.name}: step must be > 0, got {dt}")
        if self.dt is None:
            from scipy.signal import cont2discrete

            Ad, Bd, Cd, Dd, _ = cont2discrete((self.A, self.B, self.C, self.D), dt, "zoh")
            return AxisModel(self.name, Ad, Bd, Cd, Dd, dt, self.source)
        ratio = dt / self.dt
        if abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1:
            k = int(round(ratio))
            Ad = np.linalg.matrix_power(self.A, k)
            Bd = sum((np.linalg.matrix_power(self.A, i) for i in range(k)),
                     np.zeros_like(self.A)) @ self.B
            return AxisModel(self.name, Ad, Bd, self.C.copy(), self.D.copy(), dt, self.source)
        return self.to_continuous().discretize(dt)

    def to_continuous(self) -> AxisModel:
        """The continuous model whose zero-order-hold discretization is this one."""
        if self.dt is None:
            return self
        from scipy.linalg import logm

        n, m = self.B.shape
        M = np.zeros((n + m, n + m))
        M[:n, :n], M[:n, n:], M[n:, n:] = self.A, self.B, np.eye(m)
        L = logm(M) / self.dt
        if np.max(np.abs(np.imag(L))) > 1e-6 * max(1.0, np.max(np.abs(L))):
            raise InvalidConfig(
                f"model {self.name} is discrete at {self.dt:g} s with poles on the negative "
                f"real axis; it has no real continuous equivalent and can only be used at "
                f"integer multiples of {self.dt:g} s")
        L = np.real(L)
        return AxisModel(self.name, L[:n, :n], L[:n, n:], self.C.copy(), self.D.copy(), None,
                         self.source)

    def frequency_response(self, f_hz: np.ndarray) -> np.ndarray:
        """Complex response at frequencies ``f_hz`` (Hz)."""
        f_hz = np.asarray(f_hz, dtype=float)
        if self.dt is None:
            z = 2j * np.pi * f_hz
        else:
            z = np.exp(2j * np.pi * f_hz * self.dt)
        eye = np.eye(self.order)
        out = np.empty(f_hz.shape, dtype=complex)
        for i, zi in enumerate(np.ravel(z)):
            out.flat[i] = (self.C @ np.linalg.solve(zi * eye - self.A, self.B) + self.D)[0, 0]
        return out

    def poles(self) -> np.ndarray:
        """Poles as continuous-time values (rad/s) for both kinds of model."""
        ev = np.linalg.eigvals(self.A)
        if self.dt is None:
            return ev
        with np.errstate(divide="ignore"):
            return np.log(ev.astype(complex)) / self.dt

    def velocity_gain(self) -> float:
        """Steady-state output rate per unit constant input (counts/s per unit input).

        Each model has one integrator; this is the gain of ``s G(s)`` at ``s = 0`` (or of
        ``(z - 1)/dt G(z)`` at ``z = 1``), computed on the model with the integrator
        removed by a small-shift limit.
        """
        eps = 1e-7
        if self.dt is None:
            s = eps
            g = (self.C @ np.linalg.solve(s * np.eye(self.order) - self.A, self.B))[0, 0]
            return float(np.real(s * g))
        z = 1.0 + eps * self.dt
        g = (self.C @ np.linalg.solve(z * np.eye(self.order) - self.A, self.B))[0, 0]
        return float(np.real((z - 1.0) / self.dt * g))


def _matrix(v: Any, where: str, rows: int | None = None, cols: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise InvalidConfig(f"{where}: must be a matrix of numbers") from None
    if a.ndim == 1:
        a = a[None, :] if rows == 1 else a[:, None]
    if a.ndim != 2:
        raise InvalidConfig(f"{where}: must be a 2-D matrix")
    if not np.all(np.isfinite(a)):
        raise InvalidConfig(f"{where}: must hold finite numbers")
    if (rows is not None and a.shape[0] != rows) or (cols is not None and a.shape[1] != cols):
        raise InvalidConfig(f"{where}: shape {a.shape} does not fit (expected "
                            f"{rows or '?'}x{cols or '?'})")
    return a


def parse_model(name: str, table: dict, source: str = "<model>") -> AxisModel:
    """One axis table of a model file, in its native time domain."""
    where = f"{source}: [{name}]"
    if not isinstance(table, dict):
        raise InvalidConfig(f"{where}: must be a table")
    kind = table.get("time", "discrete" if "dt" in table else "continuous")
    dt = table.get("dt")
    if dt is not None:
        if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not dt > 0:
            raise InvalidConfig(f"{where}: dt must be a number > 0")
        dt = float(dt)
    origin = str(table.get("source", source))
    if kind == "tf":
        from scipy.signal import tf2ss

        num = np.atleast_1d(np.asarray(table.get("num"), dtype=float))
        den = np.atleast_1d(np.asarray(table.get("den"), dtype=float))
        if num.size == 0 or den.size == 0 or not np.all(np.isfinite(np.r_[num, den])):
            raise InvalidConfig(f"{where}: num and den must be finite coefficient lists")
        if num.size > den.size:
            raise InvalidConfig(f"{where}: improper transfer function (num longer than den)")
        A, B, C, D = tf2ss(num, den)
        return AxisModel(name, A, B, C, D, dt, origin)
    if kind not in ("discrete", "continuous"):
        raise InvalidConfig(f"{where}: time must be 'discrete', 'continuous' or 'tf'")
    if kind == "discrete" and dt is None:
        raise InvalidConfig(f"{where}: a discrete model needs dt")
    for k in "ABC":
        if k not in table:
            raise InvalidConfig(f"{where}: missing matrix {k}")
    A = _matrix(table["A"], f"{where}.A")
    n = A.shape[0]
    if A.shape != (n, n):
        raise InvalidConfig(f"{where}.A: must be square, got {A.shape}")
    B = _matrix(table["B"], f"{where}.B", n, None)
    C = _matrix(table["C"], f"{where}.C", None, n)
    D = _matrix(table.get("D", [[0.0]]), f"{where}.D", C.shape[0], B.shape[1])
    if B.shape[1] != 1 or C.shape[0] != 1:
        raise InvalidConfig(f"{where}: axis models are single-input single-output")
    return AxisModel(name, A, B, C, D, dt if kind == "discrete" else None, origin)


def load_models(path: str | Path, axes: list[str] | None = None) -> dict[str, AxisModel]:
    """Read a model file; returns ``{axis: AxisModel}`` in each model's native domain."""
    data = read_toml(Path(path), "model file")
    models = {k: parse_model(k, v, str(path)) for k, v in data.items() if isinstance(v, dict)}
    if axes is not None:
        missing = [a for a in axes if a not in models]
        if missing:
            raise InvalidConfig(f"{path}: no model for axis {', '.join(missing)} "
                                f"(has {', '.join(models) or 'none'})")
        models = {a: models[a] for a in axes}
    return models


def default_models_path() -> Path:
    from shovel.config import MODELS_DIR

    return MODELS_DIR / "rt100.toml"


def write_models(path: str | Path, models: dict[str, AxisModel], header: str = "") -> None:
    """Write models in the format :func:`load_models` reads (used by ``shovel ident``)."""

    def mat(a: np.ndarray) -> str:
        rows = ",\n".join("  [" + ", ".join(repr(float(x)) for x in r) + "]"
                          for r in np.atleast_2d(a))
        return "[\n" + rows + ",\n]"

    lines = [f"# {h}" for h in header.splitlines()] + [""]
    for name, m in models.items():
        lines.append(f"[{name}]")
        lines.append(f'time = "{"continuous" if m.dt is None else "discrete"}"')
        if m.dt is not None:
            lines.append(f"dt = {m.dt!r}")
        if m.source:
            lines.append(f"source = {m.source!r}".replace("'", '"'))
        for k in "ABCD":
            lines.append(f"{k} = {mat(getattr(m, k))}")
        lines.append("")
    Path(path).write_text("\n".join(lines))
