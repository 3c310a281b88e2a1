"""Spectral estimates of the 3-point measurement (report §3, fig. 3.1): S, PS and H.

With ``w`` the injected noise, ``u = C e + w`` the plant input and ``y`` the output
(``e = r - y``), the loop gives::

    S  = T(w→u) = 1/(1 + C H)        PS = T(w→y) = H/(1 + C H)        H = PS / S

The report writes PS as the transfer from ``w`` to the error ``e``; since ``e = r - y``
and ``r`` is independent of ``w``, that is ``-PS``; the estimate here uses ``y`` and so
needs no sign flip. Each transfer is a Welch cross-spectrum over the noise's
auto-spectrum, ``T(w→x) = Φ_wx / Φ_ww`` (``scipy.signal.csd``, ``welch``), and
``H = Φ_wy / Φ_wu``: the noise acts as an instrument, so measurement noise on ``y`` and
its feedback through ``C`` into ``u`` do not bias the estimate (only widen it), and
neither does a clamp of ``u`` as long as ``u`` is the input actually applied.
Coherences (``scipy.signal.coherence``) of ``w→u`` and ``w→y`` say where to trust it.

The reference sine's deterministic response (and its first harmonics, which friction
would create) is removed from ``u`` and ``y`` by least squares before the spectra, so its
leakage does not pollute the low bins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shovel.config.errors import InvalidRecord
from shovel.ident.excitation import snap_to_grid
from shovel.ident.record import Record


@dataclass
class FrequencyResponse:
    """Measured S, PS and H at ``f`` (Hz, ``f > 0``) with their coherences."""

    f: np.ndarray
    S: np.ndarray
    PS: np.ndarray
    H: np.ndarray
    coh_S: np.ndarray
    coh_PS: np.ndarray
    averages: int
    resolution: float

    @property
    def coherence(self) -> np.ndarray:
        """The lower of the two coherences: ``H`` is as good as the worse of S and PS."""
        return np.minimum(self.coh_S, self.coh_PS)

    def mask(self, band: tuple[float, float], min_coherence: float) -> np.ndarray:
        """Bins inside ``band`` (Hz, closed) where both coherences reach ``min_coherence``."""
        return (self.f >= band[0]) & (self.f <= band[1]) & (self.coherence >= min_coherence)

    def to_json(self) -> dict:
        return {"f": self.f, "H_re": self.H.real, "H_im": self.H.imag,
                "coh_S": self.coh_S, "coh_PS": self.coh_PS,
                "averages": self.averages, "resolution": self.resolution}


def remove_periodic(x: np.ndarray, rate: float, freq: float, harmonics: int = 3) -> np.ndarray:
    """``x`` less its least-squares fit by a constant, a trend and sines at ``freq``,
    ``2 freq``, ..., ``harmonics × freq`` (the reference's response)."""
    n = x.size
    t = np.arange(n) / rate
    cols = [np.ones(n), t - t.mean()]
    if freq > 0:
        for h in range(1, harmonics + 1):
            if h * freq < rate / 2:
                cols += [np.sin(2 * np.pi * h * freq * t), np.cos(2 * np.pi * h * freq * t)]
    X = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(X, x, rcond=None)
    return x - X @ coef


def estimate_frf(w: np.ndarray, u: np.ndarray, y: np.ndarray, rate: float,
                 resolution: float = 0.25, reference_frequency: float = 0.0,
                 harmonics: int = 3) -> FrequencyResponse:
    """S, PS, H and coherences from one closed-loop record (§3, fig. 3.1).

    Parameters
    ----------
    w, u, y
        Injected noise, applied input and measured output, sampled at ``rate``.
    rate
        Sampling rate (Hz).
    resolution
        Frequency resolution (Hz): Welch segments of ``rate/resolution`` samples, Hann
        window, 50 % overlap. Finer resolves the low frequencies better, coarser averages
        more segments (less variance).
    reference_frequency
        Frequency of the reference sine; its response (and ``harmonics``) is removed.

    Returns
    -------
    FrequencyResponse
        At the Welch frequencies above zero.

    References
    ----------
    P. D. Welch, "The use of fast Fourier transform for the estimation of power
    spectra", IEEE Trans. Audio Electroacoust. 15 (1967). Report §3, fig. 3.1.
    """
    from scipy import signal

    w, u, y = (np.asarray(a, dtype=float) for a in (w, u, y))
    nper = int(round(rate / resolution))
    if w.size < 2 * nper:
        raise InvalidRecord(f"{w.size / rate:.1f} s of data hold fewer than two Welch "
                            f"segments of {nper / rate:g} s (resolution {resolution:g} Hz)")
    u = remove_periodic(u, rate, reference_frequency, harmonics)
    y = remove_periodic(y, rate, reference_frequency, harmonics)
    kw = {"fs": rate, "nperseg": nper, "noverlap": nper // 2, "window": "hann"}
    f, p_ww = signal.welch(w, **kw)
    _, p_wu = signal.csd(w, u, **kw)      # conj(W) U: the transfer w -> u
    _, p_wy = signal.csd(w, y, **kw)
    _, c_u = signal.coherence(w, u, **kw)
    _, c_y = signal.coherence(w, y, **kw)
    keep = f > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        S = p_wu / p_ww
        PS = p_wy / p_ww
        H = p_wy / p_wu
    averages = (w.size - nper) // (nper - nper // 2) + 1
    return FrequencyResponse(f[keep], S[keep], PS[keep], H[keep],
                             np.nan_to_num(c_u[keep]), np.nan_to_num(c_y[keep]),
                             int(averages), float(rate / nper))


def record_frf(record: Record, resolution: float | None = None) -> FrequencyResponse:
    """:func:`estimate_frf` over the measurement phase of ``record``."""
    s = record.settings
    m = record.measured()
    if m["w"].size == 0:
        raise InvalidRecord("the record holds no measurement phase (the run was cut short "
                            f"at sample {record.t.size})")
    return estimate_frf(m["w"], m["u"], m["y"], record.rate,
                        resolution if resolution is not None else s.resolution,
                        s.sine_frequency)


@dataclass
class SineCheck:
    """The sine-only check of §3: H read at the excited frequencies only."""

    f: np.ndarray
    H: np.ndarray
    coh_S: np.ndarray
    coh_PS: np.ndarray

    def to_json(self) -> list[dict]:
        return [{"f": float(f), "mag_db": float(20 * np.log10(abs(h))),
                 "phase_deg": float(np.degrees(np.angle(h))), "coh_S": float(cs),
                 "coh_PS": float(cp)}
                for f, h, cs, cp in zip(self.f, self.H, self.coh_S, self.coh_PS, strict=True)]


def sine_check(record: Record) -> SineCheck:
    """H at the frequencies of a sine-excited record (``excitation = "sines"``).

    The sines sit on the Welch grid (:func:`snap_to_grid`), so each falls in one bin with
    whole periods per segment; there the coherence is high, elsewhere it is meaningless
    (the report: "very bad ... at most frequencies, but very good at the frequencies of
    the added sine waves").
    """
    s = record.settings
    if s.excitation != "sines":
        raise InvalidRecord("the record was excited by noise, not sines")
    frf = record_frf(record)
    fk = snap_to_grid(np.asarray(s.sine_check), frf.resolution)
    idx = np.array([int(np.argmin(np.abs(frf.f - f))) for f in fk])
    return SineCheck(frf.f[idx], frf.H[idx], frf.coh_S[idx], frf.coh_PS[idx])
