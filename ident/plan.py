"""Planning the experiment before anything moves (report §3, fig. 3.1).

The reference ``r`` and the noise ``w`` are open-loop signals, so the excursion they
cause can be predicted on the prior model (:func:`predicted_excursion`) and the
experiment refused if it could reach an end-stop, or if the controller does not
stabilize the prior (:func:`closed_loop_stable`). :func:`plan_experiment` lays out every
sample of the run (approach, settle, measure, fade out) as an :class:`ExperimentPlan`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from shovel.config.errors import IdentRefused, InvalidConfig
from shovel.config.settings import AxisGains, IdentSettings, validate_settings
from shovel.ident.excitation import band_limited_noise, fade_envelope, multisine, snap_to_grid
from shovel.ident.pid import PIDController

if TYPE_CHECKING:
    from shovel.config.rig import AxisConfig, RigConfig
    from shovel.planning.control.models import AxisModel

#: phases of a run, as stored in :attr:`ExperimentPlan.phase` and
#: :attr:`~shovel.ident.record.Record.phase`
APPROACH, SETTLE, MEASURE, FADE_OUT = 0, 1, 2, 3
PHASE_NAMES = ("approach", "settle", "measure", "fade_out")

#: how many standard deviations of the noise-driven motion the plan allows for
EXCURSION_SIGMAS = 5.0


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
