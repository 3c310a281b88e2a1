"""The excitation signals of the experiment (report §3): the band-limited noise ``w``, the
multisine of the sine-only check, and the raised-cosine fade in and out."""

from __future__ import annotations

import math

import numpy as np

#: salt of the excitation's random stream (see :func:`band_limited_noise`)
NOISE_SALT = 0x1DE47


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
