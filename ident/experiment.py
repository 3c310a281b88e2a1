"""The closed-loop 3-point frequency-response experiment (report §3, fig. 3.1).

::

         r    e  +-----+     w      u   +-----+   y
        ---->o-->|  C  |---->o-------->|  H  |----+---->
             ^-  +-----+    +          +-----+    |
             |                                    |
             +------------------------------------+

A stabilizing PD/PID controller ``C`` closes the loop around the axis ``H`` (it has an
integrator, so an open-loop experiment would drift into an end-stop); a sine reference
``r`` keeps the axis moving (against stick-slip); band-limited white noise ``w``, shaped
by a second-order low-pass (20 Hz in the report), is added between ``C`` and ``H``. The
three signals ``w``, ``u = C e + w`` and ``y`` (with ``e = r - y``) give the sensitivity
``S = T(w→u)`` and the process sensitivity ``PS = T(w→y)``, whose ratio is ``H``
(:mod:`shovel.ident.frf`).

The experiment runs at its own rate (default 1 kHz; the MPC's 0.03 s step cannot see
20 Hz) through the :class:`~shovel.drivers.base.Driver` interface. It is planned in full
before anything moves (:func:`plan_experiment`): the reference and the noise are
open-loop signals, so the excursion they cause can be predicted on the prior model and
the experiment refused if it could reach an end-stop. While it runs, a guard band stops
it (outputs zeroed) should the axis get closer to an end-stop than planned, and any
driver fault stops it likewise; what was recorded until then is kept.

The core here (signals, controller, plan) never sleeps, prints or touches I/O;
:func:`run_experiment` is the thin loop around a driver.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shovel.config.errors import IdentAborted, IdentRefused, InvalidConfig, InvalidRecord

if TYPE_CHECKING:
    from shovel.config.rig import AxisConfig, RigConfig
    from shovel.drivers.base import Driver
    from shovel.planning.control.models import AxisModel

#: phases of a run, as stored in :attr:`Record.phase`
APPROACH, SETTLE, MEASURE, FADE_OUT = 0, 1, 2, 3
PHASE_NAMES = ("approach", "settle", "measure", "fade_out")

#: salt of the excitation's random stream (see :func:`band_limited_noise`)
NOISE_SALT = 0x1DE47

#: wall clock: the share of samples that may be more than a period late, and the
#: longest the loop may stall (the controller holds its output meanwhile; at least five
#: periods)
LATE_FRACTION = 0.01
MAX_STALL = 0.05

#: how many standard deviations of the noise-driven motion the plan allows for
EXCURSION_SIGMAS = 5.0


@dataclass(frozen=True)
class AxisGains:
    """Gains of the stabilizing controller ``C(s) = kp + ki/s + kd s / (1 + s/ω_d)``.

    ``kp`` is in normalized input per count, ``ki`` per count-second, ``kd`` in
    input-seconds per count; ``derivative_corner`` is ``ω_d / 2π`` in Hz.
    """

    kp: float
    kd: float = 0.0
    ki: float = 0.0
    derivative_corner: float = 20.0


#: safe defaults (crossover near 1 Hz on the App. D models, phase margin above 60°)
DEFAULT_GAINS = AxisGains(kp=0.08, kd=0.0005)


@dataclass(frozen=True)
class IdentSettings:
    """Everything that defines an experiment and its analysis (``[ident]`` in rig.toml).

    Signal amplitudes are in the driver's units: ``noise_rms`` in normalized input,
    ``sine_amplitude`` and ``guard_counts`` in encoder counts.
    """

    rate: float = 1000.0                 # Hz, the experiment's own sampling rate
    duration: float = 60.0               # s measured (after the settle time)
    settle: float = 2.0                  # s of excitation discarded before measuring
    fade: float = 1.0                    # s of raised-cosine fade in (and out)
    noise_rms: float = 0.4               # RMS of the shaped noise w
    noise_corner: float = 20.0           # Hz, corner of the 2nd-order low-pass (§3)
    sine_amplitude: float = 10.0         # counts, the reference sine r
    sine_frequency: float = 0.25         # Hz
    guard_counts: float = 100.0          # keep at least this far from the end-stops
    approach_speed: float = 0.5          # fraction of the axis's max_velocity
    center: float | None = None          # counts; None: nearest feasible to the start
    seed: int = 0
    excitation: str = "noise"            # "noise" or "sines" (the sine-only check, §3)
    sine_check: tuple[float, ...] = (1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0)  # Hz
    # analysis (frf.py, fit.py)
    resolution: float = 0.25             # Hz, Welch segment length = 1/resolution
    band: tuple[float, float] = (0.5, 20.0)  # Hz, the band the fit may use
    min_coherence: float = 0.5           # bins below it (S or PS) are not fitted
    order: int = 4                       # poles, the integrator included
    zeros: int | None = None             # None: order - 2 (relative degree 2)
    prune: bool = True                   # drop pole-zero pairs the data do not support
    gains: Mapping[str, AxisGains] = field(default_factory=dict)

    def gains_for(self, axis: str) -> AxisGains:
        return self.gains.get(axis, DEFAULT_GAINS)

    def to_json(self) -> dict:
        d = asdict(self)
        d["gains"] = {a: asdict(g) for a, g in self.gains.items()}
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> IdentSettings:
        known = {f for f in cls.__dataclass_fields__}
        kw = {k: v for k, v in d.items() if k in known}
        kw["gains"] = {a: AxisGains(**g) for a, g in dict(kw.get("gains", {})).items()}
        for k in ("sine_check", "band"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


def ident_settings(cfg: RigConfig, **overrides: Any) -> IdentSettings:
    """The ``[ident]`` table of the rig configuration, validated, with ``overrides``
    (keyword arguments whose value is ``None`` are ignored)."""
    tbl = dict(cfg.section("ident"))
    where = f"{cfg.path}: [ident]"
    gains: dict[str, AxisGains] = {}
    for ax in cfg.axes:
        g = tbl.pop(ax, None)
        if g is None:
            continue
        if not isinstance(g, dict):
            raise InvalidConfig(f"{where}.{ax}: must be a table of gains")
        unknown = set(g) - set(AxisGains.__dataclass_fields__)
        if unknown:
            raise InvalidConfig(f"{where}.{ax}: unknown gain(s) {', '.join(sorted(unknown))}")
        try:
            gains[ax] = AxisGains(**{k: float(v) for k, v in g.items()})
        except (TypeError, ValueError):
            raise InvalidConfig(f"{where}.{ax}: gains must be numbers") from None
    tables = [k for k, v in tbl.items() if isinstance(v, dict)]
    if tables:
        raise InvalidConfig(f"{where}.{tables[0]}: no such axis (axes: {', '.join(cfg.axes)})")
    known = set(IdentSettings.__dataclass_fields__) - {"gains"}
    unknown = set(tbl) - known
    if unknown:
        raise InvalidConfig(f"{where}: unknown setting(s) {', '.join(sorted(unknown))}")
    tbl.update({k: v for k, v in overrides.items() if v is not None})
    for k in ("sine_check", "band"):
        if k in tbl:
            tbl[k] = tuple(tbl[k])
    try:
        s = IdentSettings(gains=gains, **tbl)
    except TypeError as e:
        raise InvalidConfig(f"{where}: {e}") from None
    validate_settings(s, where)
    return s


def validate_settings(s: IdentSettings, where: str = "[ident]") -> None:
    """Raise :class:`InvalidConfig` for settings no experiment can have."""

    def num(name: str, lo: float = 0.0, strict: bool = True) -> float:
        v = getattr(s, name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or (v <= lo if strict else v < lo):
            raise InvalidConfig(f"{where}: {name} must be a number {'>' if strict else '>='} "
                                f"{lo:g}, got {v!r}")
        return float(v)

    for k in ("rate", "duration", "noise_corner", "sine_frequency", "resolution"):
        num(k)
    for k in ("settle", "fade", "noise_rms", "sine_amplitude", "guard_counts"):
        num(k, strict=False)
    if not 0 < num("approach_speed") <= 1:
        raise InvalidConfig(f"{where}: approach_speed must be in (0, 1]")
    if not 0 <= num("min_coherence", strict=False) < 1:
        raise InvalidConfig(f"{where}: min_coherence must be in [0, 1)")
    if s.excitation not in ("noise", "sines"):
        raise InvalidConfig(f"{where}: excitation must be 'noise' or 'sines'")
    if s.noise_rms > 1:
        raise InvalidConfig(f"{where}: noise_rms {s.noise_rms} exceeds the input range [-1, 1]")
    if s.fade > s.settle + 1e-12:
        raise InvalidConfig(f"{where}: fade ({s.fade} s) must not exceed settle ({s.settle} s)")
    if s.duration * s.resolution < 2:
        raise InvalidConfig(f"{where}: duration {s.duration} s holds fewer than two Welch "
                            f"segments of 1/resolution = {1 / s.resolution:g} s")
    lo, hi = (s.band if len(s.band) == 2 else (math.nan, math.nan))
    if not (0 < lo < hi):
        raise InvalidConfig(f"{where}: band must be [fmin, fmax] with 0 < fmin < fmax")
    if s.excitation == "sines" and not s.sine_check:
        raise InvalidConfig(f"{where}: sine excitation needs sine_check frequencies")
    if any(not (isinstance(f, (int, float)) and 0 < f) for f in s.sine_check):
        raise InvalidConfig(f"{where}: sine_check frequencies must be numbers > 0")
    if not isinstance(s.order, int) or not 1 <= s.order <= 12:
        raise InvalidConfig(f"{where}: order must be an integer in 1..12 (poles, with the "
                            f"integrator)")
    if not isinstance(s.prune, bool):
        raise InvalidConfig(f"{where}: prune must be true or false")
    if s.zeros is not None and (not isinstance(s.zeros, int) or not 0 <= s.zeros < s.order):
        raise InvalidConfig(f"{where}: zeros must be an integer in 0..order-1")
    for ax, g in s.gains.items():
        for k in ("kp", "kd", "ki", "derivative_corner"):
            v = getattr(g, k)
            if not math.isfinite(v) or v < 0 or (k in ("kp", "derivative_corner") and v == 0):
                raise InvalidConfig(f"{where}.{ax}: {k} must be finite and "
                                    f"{'> 0' if k in ('kp', 'derivative_corner') else '>= 0'}")


# -- signals -------------------------------------------------------------------------

def band_limited_noise(n: int, rms: float, corner: float, rate: float,
                       seed: int = 0) -> np.ndarray:
    """White Gaussian noise through a second-order Butterworth low-pass (§3).

    Parameters
    ----------
    n
        Number of samples.
    rms
        RMS of the result (exact, over the ``n`` samples).
    corner
        Corner frequency of the low-pass, Hz (the report uses 20 Hz).
    rate
        Sampling rate, Hz.
    seed
        Seed of the generator (the experiment is reproducible). The stream is salted, so
        it is independent of a simulated plant's measurement noise drawn from the same
        seed (noise correlated with ``w`` would bias the estimate).
    """
    from scipy import signal

    if n <= 0:
        return np.zeros(0)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), NOISE_SALT]))
    warm = int(math.ceil(2.0 * rate / corner)) + 16   # let the filter reach steady state
    sos = signal.butter(2, min(corner, 0.45 * rate), fs=rate, output="sos")
    x = signal.sosfilt(sos, rng.standard_normal(n + warm))[warm:]
    s = float(np.std(x))
    return x * (rms / s) if s > 0 else x


def multisine(n: int, freqs: np.ndarray, rms: float, rate: float) -> np.ndarray:
    """Equal-amplitude sines at ``freqs`` (Hz) with Schroeder phases (low crest factor),
    scaled to ``rms``: the excitation of the sine-only check (§3)."""
    freqs = np.asarray(freqs, dtype=float)
    k = np.arange(1, freqs.size + 1)
    phases = -np.pi * k * (k - 1) / max(1, freqs.size)
    t = np.arange(n) / rate
    x = np.sin(2 * np.pi * freqs[None, :] * t[:, None] + phases[None, :]).sum(axis=1)
    s = float(np.std(x))
    return x * (rms / s) if s > 0 else x


def snap_to_grid(freqs: np.ndarray, resolution: float) -> np.ndarray:
    """Frequencies moved to the nearest multiple of ``resolution`` (a Welch bin), distinct."""
    k = np.maximum(1, np.round(np.asarray(freqs, dtype=float) / resolution))
    return np.unique(k) * resolution


def fade_envelope(n: int, n_fade: int) -> np.ndarray:
    """1 over ``n`` samples, with raised-cosine ramps of ``n_fade`` samples at both ends."""
    env = np.ones(n)
    m = min(n_fade, n // 2)
    if m > 0:
        ramp = 0.5 - 0.5 * np.cos(np.pi * (np.arange(m) + 0.5) / m)
        env[:m] = ramp
        env[n - m:] = ramp[::-1]
    return env


# -- the controller ------------------------------------------------------------------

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


# -- the plan ------------------------------------------------------------------------

@dataclass
class ExperimentPlan:
    """The whole experiment, computed before anything moves.

    ``r`` and ``w`` are the reference (counts) and the noise (normalized input) for every
    sample; ``phase`` says which part of the run a sample belongs to. ``excursion`` is the
    predicted largest distance of the axis from ``center`` while excited (counts), and
    ``guard`` the band ``(lo, hi)`` the axis must stay in while the experiment runs.
    """

    axis: str
    rate: float
    start: float
    center: float
    r: np.ndarray
    w: np.ndarray
    phase: np.ndarray
    excursion: float
    guard: tuple[float, float]
    settings: IdentSettings
    notes: list[str] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return int(self.r.size)

    def to_json(self) -> dict:
        counts = {PHASE_NAMES[p]: int(np.sum(self.phase == p)) for p in range(4)}
        return {"axis": self.axis, "rate": self.rate, "start": self.start,
                "center": self.center, "excursion": self.excursion,
                "guard": list(self.guard), "steps": self.steps,
                "seconds": {k: v / self.rate for k, v in counts.items()},
                "notes": list(self.notes)}


def prior_model(cfg: RigConfig, axis: str) -> AxisModel:
    """The axis's model from the rig's model file, else an integrator at the axis's
    configured top speed (used only to predict the excursion and check stability)."""
    from shovel.planning.control.models import AxisModel, load_models

    try:
        models = load_models(cfg.models_path)
    except InvalidConfig:
        models = {}
    if axis in models:
        return models[axis]
    ax = cfg.axes[axis]
    k = ax.max_velocity / ax.units_per_count
    return AxisModel(axis, np.zeros((1, 1)), np.array([[k]]), np.ones((1, 1)),
                     np.zeros((1, 1)), None, "integrator at max_velocity")


def closed_loop_responses(model: AxisModel, ctrl: PIDController,
                          f_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``S``, ``PS`` and ``T`` of fig. 3.1 for ``model`` under ``ctrl`` at ``f_hz``."""
    H = model.frequency_response(f_hz)
    CH = ctrl.frequency_response(f_hz) * H
    S = 1.0 / (1.0 + CH)
    return S, H * S, CH * S


def _noise_psd(f_hz: np.ndarray, s: IdentSettings) -> np.ndarray:
    """One-sided PSD of the shaped noise (normalized input²/Hz), integrating to rms²."""
    from scipy import signal
    from scipy.integrate import trapezoid

    sos = signal.butter(2, min(s.noise_corner, 0.45 * s.rate), fs=s.rate, output="sos")
    _, h = signal.sosfreqz(sos, worN=f_hz, fs=s.rate)
    grid = np.linspace(0.0, s.rate / 2, 8193)
    _, hg = signal.sosfreqz(sos, worN=grid, fs=s.rate)
    total = trapezoid(np.abs(hg) ** 2, grid)
    return s.noise_rms ** 2 * np.abs(h) ** 2 / total


def predicted_excursion(model: AxisModel, s: IdentSettings, gains: AxisGains) -> float:
    """Largest expected distance (counts) of the axis from the centre while excited.

    The sine's response ``|T(f_r)| A`` plus :data:`EXCURSION_SIGMAS` standard deviations
    of the noise-driven motion ``σ² = ∫ |PS(f)|² Φ_ww(f) df``, both on the prior model.
    """
    from scipy.integrate import trapezoid

    ctrl = PIDController(gains, 1.0 / s.rate)
    nyq = s.rate / 2
    if model.dt is not None:
        nyq = min(nyq, 0.5 / model.dt)
    f = np.unique(np.r_[np.geomspace(1e-3, nyq * 0.999, 1500), s.sine_frequency])
    S, PS, T = closed_loop_responses(model, ctrl, f)
    if s.excitation == "noise":
        var = float(trapezoid(np.abs(PS) ** 2 * _noise_psd(f, s), f))
        noise = EXCURSION_SIGMAS * math.sqrt(max(var, 0.0))
    else:  # the multisine's peak is at most the sum of its amplitudes
        fs_ = np.asarray(s.sine_check, dtype=float)
        _, ps_k, _ = closed_loop_responses(model, ctrl, fs_)
        amp = s.noise_rms * math.sqrt(2.0 / fs_.size)
        noise = float(np.sum(np.abs(ps_k)) * amp)
    t_r = float(np.abs(T[np.argmin(np.abs(f - s.sine_frequency))]))
    return t_r * s.sine_amplitude + noise


def closed_loop_stable(model: AxisModel, gains: AxisGains, rate: float) -> bool | None:
    """Whether ``C`` stabilizes the prior model at ``rate`` (None if it cannot be told:
    a discrete prior with no continuous equivalent)."""
    try:
        d = model.discretize(1.0 / rate)
    except InvalidConfig:
        return None
    ctrl = PIDController(gains, 1.0 / rate)
    # controller in state space (controllable form) from its difference equation
    from scipy.signal import tf2ss

    Ac, Bc, Cc, Dc = tf2ss(ctrl.b, ctrl.a)
    n, m = d.A.shape[0], Ac.shape[0]
    # u = Cc xc + Dc e + w, e = -y = -C x; x+ = A x + B u; xc+ = Ac xc + Bc e
    A = np.zeros((n + m, n + m))
    A[:n, :n] = d.A - d.B @ Dc @ d.C
    A[:n, n:] = d.B @ Cc
    A[n:, :n] = -Bc @ d.C
    A[n:, n:] = Ac
    return bool(np.max(np.abs(np.linalg.eigvals(A))) < 1.0 - 1e-9)


def plan_experiment(cfg: RigConfig, axis: str, start: float, s: IdentSettings,
                    model: AxisModel | None = None, min_step: float = 0.0) -> ExperimentPlan:
    """Plan the run from the axis's reading ``start`` (counts); raise
    :class:`IdentRefused` for anything that could not run safely.

    Parameters
    ----------
    cfg
        The rig (axis ranges and speed limits).
    axis
        The axis to identify.
    start
        Its encoder reading now, before anything moves.
    s
        The experiment's settings.
    model
        The prior model (default :func:`prior_model`), for the excursion and stability.
    min_step
        The driver's shortest sustainable step (s), ``Driver.min_step()``.
    """
    if axis not in cfg.axes:
        raise IdentRefused(f"unknown axis {axis!r} (axes: {', '.join(cfg.axes)})")
    validate_settings(s)
    ax: AxisConfig = cfg.axes[axis]
    dt = 1.0 / s.rate
    if min_step > 0 and dt < min_step * (1 - 1e-9):
        raise IdentRefused(f"rate {s.rate:g} Hz is faster than the driver sustains "
                           f"(its shortest step is {min_step * 1e3:g} ms, at most "
                           f"{1 / min_step:g} Hz)")
    top = max(s.band[1], s.noise_corner, max(s.sine_check) if s.excitation == "sines" else 0)
    if s.rate < 4 * top:
        raise IdentRefused(f"rate {s.rate:g} Hz is too slow for {top:g} Hz of excitation "
                           f"and band (needs at least {4 * top:g} Hz)")
    vmax = ax.max_velocity / ax.units_per_count
    v_sine = 2 * np.pi * s.sine_frequency * s.sine_amplitude
    if v_sine > vmax:
        raise IdentRefused(f"sine {s.sine_amplitude:g} counts at {s.sine_frequency:g} Hz "
                           f"needs {v_sine:.0f} counts/s; {axis} may move at most "
                           f"{vmax:.0f} counts/s (max_velocity)")
    if not ax.counts_min <= start <= ax.counts_max:
        raise IdentRefused(f"{axis} reads {start:g} counts, outside its configured range "
                           f"{ax.counts_min} .. {ax.counts_max} (check the rig config)")
    model = model if model is not None else prior_model(cfg, axis)
    gains = s.gains_for(axis)
    notes = []
    stable = closed_loop_stable(model, gains, s.rate)
    if stable is False:
        raise IdentRefused(f"the controller gains for {axis} (kp={gains.kp:g}, "
                           f"kd={gains.kd:g}, ki={gains.ki:g}) do not stabilize its prior "
                           f"model at {s.rate:g} Hz")
    if stable is None:
        notes.append("closed-loop stability not checked (the prior model is discrete)")
    exc = predicted_excursion(model, s, gains)
    lo_ok = ax.counts_min + s.guard_counts + exc
    hi_ok = ax.counts_max - s.guard_counts - exc
    if lo_ok > hi_ok:
        raise IdentRefused(
            f"{axis}: sine {s.sine_amplitude:g} counts with noise {s.noise_rms:g} moves the "
            f"axis up to ±{exc:.0f} counts; with the {s.guard_counts:g}-count guard that "
            f"needs {2 * (exc + s.guard_counts):.0f} counts, the axis has "
            f"{ax.counts_max - ax.counts_min}")
    if s.center is None:
        center = float(min(max(start, lo_ok), hi_ok))
    else:
        center = float(s.center)
        if not lo_ok <= center <= hi_ok:
            raise IdentRefused(
                f"{axis}: around {center:g} the sine and noise (±{exc:.0f} counts) would "
                f"come within {s.guard_counts:g} counts of an end-stop; centre it in "
                f"{math.ceil(lo_ok)} .. {math.floor(hi_ok)}")

    # approach: a ramp at approach_speed × max_velocity, then 0.5 s at rest
    v_app = s.approach_speed * vmax
    n_ramp = int(math.ceil(abs(center - start) / v_app * s.rate)) if center != start else 0
    n_rest = int(round(0.5 * s.rate)) if n_ramp else 0
    ramp = start + (center - start) * np.minimum(1.0, np.arange(1, n_ramp + 1) / max(n_ramp, 1))
    n_settle = int(round(s.settle * s.rate))
    n_meas = int(round(s.duration * s.rate))
    n_fade = int(round(s.fade * s.rate))
    n_exc = n_settle + n_meas + n_fade
    env = np.ones(n_exc)
    if n_fade:
        ramp_in = fade_envelope(2 * n_fade, n_fade)[:n_fade]
        env[:n_fade] = ramp_in
        env[n_exc - n_fade:] = ramp_in[::-1]
    t = np.arange(n_exc) / s.rate
    r_exc = center + s.sine_amplitude * np.sin(2 * np.pi * s.sine_frequency * t) * env
    if s.excitation == "noise":
        w_exc = band_limited_noise(n_exc, s.noise_rms, s.noise_corner, s.rate, s.seed)
    else:
        w_exc = multisine(n_exc, snap_to_grid(s.sine_check, s.resolution), s.noise_rms, s.rate)
    w_exc = w_exc * env
    r = np.r_[ramp, np.full(n_rest, center), r_exc]
    w = np.r_[np.zeros(n_ramp + n_rest), w_exc]
    phase = np.r_[np.full(n_ramp + n_rest, APPROACH), np.full(n_settle, SETTLE),
                  np.full(n_meas, MEASURE), np.full(n_fade, FADE_OUT)].astype(np.int8)
    half = s.guard_counts / 2
    jitter = 10.0    # a start outside the guard band (parked at a stop) may read this further
    guard = (min(ax.counts_min + half, start - jitter), max(ax.counts_max - half, start + jitter))
    return ExperimentPlan(axis, float(s.rate), float(start), center, r, w, phase, float(exc),
                          guard, s, notes)


# -- the record ----------------------------------------------------------------------

@dataclass
class Record:
    """Everything measured in one run (all samples), saved as ``.npz``.

    ``t`` is the reading time from the start (s); ``r``, ``e``, ``y`` are counts;
    ``w`` the injected noise and ``u`` the input actually applied (after the driver's
    clamp), both normalized. ``meta`` holds the settings, the plan and how the run ended.
    """

    axis: str
    rate: float
    t: np.ndarray
    r: np.ndarray
    w: np.ndarray
    u: np.ndarray
    e: np.ndarray
    y: np.ndarray
    phase: np.ndarray
    meta: dict

    SIGNALS = ("t", "r", "w", "u", "e", "y", "phase")

    @property
    def settings(self) -> IdentSettings:
        return IdentSettings.from_json(self.meta.get("settings", {}))

    def measured(self) -> dict[str, np.ndarray]:
        """The signals of the measurement phase (the part the estimate uses)."""
        m = self.phase == MEASURE
        return {k: getattr(self, k)[m] for k in ("t", "r", "w", "u", "e", "y")}

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        arrays = {k: np.asarray(getattr(self, k)) for k in self.SIGNALS}
        np.savez_compressed(p, axis=np.array(self.axis), rate=np.array(self.rate),
                            meta=np.array(json.dumps(_jsonable(self.meta))), **arrays)
        # numpy appends .npz when the name lacks it
        return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> Record:
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                missing = [k for k in (*cls.SIGNALS, "axis", "rate", "meta") if k not in z]
                if missing:
                    raise InvalidRecord(f"{p}: not an ident record (missing "
                                        f"{', '.join(missing)})")
                arrays = {k: np.asarray(z[k]) for k in cls.SIGNALS}
                axis, rate, meta = str(z["axis"]), float(z["rate"]), json.loads(str(z["meta"]))
        except FileNotFoundError:
            raise InvalidRecord(f"{p}: no such record") from None
        except InvalidRecord:
            raise
        except (OSError, ValueError, json.JSONDecodeError) as e:
            raise InvalidRecord(f"{p}: cannot read the record: {e}") from None
        n = arrays["t"].size
        if any(a.ndim != 1 or a.size != n for a in arrays.values()):
            raise InvalidRecord(f"{p}: signals of different lengths")
        if not (math.isfinite(rate) and rate > 0):
            raise InvalidRecord(f"{p}: rate must be > 0")
        if not isinstance(meta, dict):
            raise InvalidRecord(f"{p}: meta must be an object")
        for k in ("w", "u", "y"):
            if not np.all(np.isfinite(arrays[k])):
                raise InvalidRecord(f"{p}: {k} holds non-finite samples")
        return cls(axis=axis, rate=rate, meta=meta, **arrays)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# -- the loop ------------------------------------------------------------------------

ProgressFn = Callable[[int, int], None]


def run_experiment(driver: Driver, cfg: RigConfig, axis: str, settings: IdentSettings,
                   model: AxisModel | None = None,
                   progress: ProgressFn | None = None) -> Record:
    """Run the experiment on an open ``driver`` and return its :class:`Record`.

    The plan (:func:`plan_experiment`) is made from the first reading and refuses
    before any command is written. Each sample: read the encoders, ``e = r - y``,
    ``u = C e + w``, write ``u`` (0 to the other axes), then wait for the next sample —
    on a stepped clock (the loopback driver with ``clock="stepped"``) by advancing the
    simulation, otherwise by sleeping to the next deadline of a fixed grid (a late sample
    is caught up); more than :data:`LATE_FRACTION` of the samples late, or one stall
    longer than :data:`MAX_STALL` (or five periods), aborts the run: the rate is not
    sustained. That, a driver fault or leaving the guard band stops the run with the
    outputs zeroed and raises :class:`IdentAborted` carrying the partial record.
    """
    from shovel.config.errors import DriverFault

    if axis not in cfg.axes:
        raise IdentRefused(f"unknown axis {axis!r} (axes: {', '.join(cfg.axes)})")
    if axis not in driver.axes:
        raise IdentRefused(f"the driver has no axis {axis!r} (has {', '.join(driver.axes)})")
    min_step = float(driver.min_step())
    try:
        first = driver.read()
    except DriverFault as e:
        raise IdentRefused(f"cannot read {axis} before the experiment: {e.code}: "
                           f"{e.message}") from None
    plan = plan_experiment(cfg, axis, float(first.counts[axis]), settings, model, min_step)
    return run_plan(driver, plan, progress)


def run_plan(driver: Driver, plan: ExperimentPlan,
             progress: ProgressFn | None = None) -> Record:
    """The loop of :func:`run_experiment` for a plan already made (see there)."""
    from shovel.config.errors import DriverFault

    s, axis, n = plan.settings, plan.axis, plan.steps
    dt = 1.0 / plan.rate
    ctrl = PIDController(s.gains_for(axis), dt)
    others = {a: 0.0 for a in driver.axes if a != axis}
    stepped = driver.stepped
    t_arr, u_arr, y_arr = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    lo, hi = plan.guard
    every = max(1, n // 200)
    late_allowed = max(3, int(LATE_FRACTION * n))
    stall_limit = max(MAX_STALL, 5 * dt)
    late = 0
    worst = 0.0
    k = 0
    ended = "completed"
    error: IdentAborted | None = None
    t0 = None
    t_start = time.perf_counter()
    try:
        for k in range(n):
            reading = driver.read()
            if t0 is None:
                t0 = reading.t
            y = float(reading.counts[axis])
            t_arr[k], y_arr[k] = reading.t - t0, y
            if not lo <= y <= hi:
                ended = "guard"
                raise IdentAborted(f"{axis} at {y:g} counts left the guard band "
                                   f"{lo:g} .. {hi:g}; stopped with outputs zeroed")
            uc = ctrl.step(plan.r[k] - y) + plan.w[k]
            uk = min(1.0, max(-1.0, uc))
            applied = driver.write({axis: uk, **others})
            u_arr[k] = applied[axis]
            if stepped:
                driver.advance(dt)
            else:
                # a fixed grid: a late sample is caught up, never dropped, so sample k
                # stays at k dt on average (a re-anchored grid would drift in phase)
                deadline = t_start + (k + 1) * dt
                now = time.perf_counter()
                if now < deadline:
                    time.sleep(deadline - now)
                elif now - deadline > dt:
                    late += 1
                    worst = max(worst, now - deadline)
                    if now - deadline > stall_limit:
                        ended = "rate"
                        raise IdentAborted(f"the loop stalled for {(now - deadline) * 1e3:.0f} "
                                           f"ms (limit {stall_limit * 1e3:g} ms)")
                    if late > late_allowed:
                        ended = "rate"
                        raise IdentAborted(f"{late} samples more than a period late (limit "
                                           f"{late_allowed}); {plan.rate:g} Hz is not "
                                           f"sustained on this machine and driver")
            if progress is not None and (k % every == 0):
                progress(k, n)
        k = n
    except DriverFault as e:
        ended = "fault"
        error = IdentAborted(f"driver fault at sample {k} ({k * dt:.2f} s): {e.code}: "
                             f"{e.message}; outputs zeroed")
    except IdentAborted as e:
        error = e
    except BaseException:
        ended = "interrupted"
        _safe_stop(driver)
        raise
    finally:
        _safe_stop(driver)
    if progress is not None:
        progress(k, n)
    done = k
    rec = Record(axis=axis, rate=plan.rate, t=t_arr[:done], r=plan.r[:done].copy(),
                 w=plan.w[:done].copy(), u=u_arr[:done], e=plan.r[:done] - y_arr[:done],
                 y=y_arr[:done], phase=plan.phase[:done].copy(),
                 meta={"settings": s.to_json(), "plan": plan.to_json(), "ended": ended,
                       "samples": done, "late": late, "worst_late_s": worst,
                       "stepped": stepped,
                       "driver": getattr(driver, "kind", type(driver).__name__)})
    if error is not None:
        error.record = rec
        raise error
    return rec


def _safe_stop(driver: Driver) -> None:
    try:
        driver.stop()
    except Exception:  # noqa: BLE001 - the stop is best effort once a fault has happened
        pass


def with_overrides(s: IdentSettings, **kw: Any) -> IdentSettings:
    """``s`` with the given fields replaced (``None`` values ignored), validated."""
    out = replace(s, **{k: v for k, v in kw.items() if v is not None})
    validate_settings(out)
    return out
