"""Is an identified model fit to drive the rig? A judgement of the fit (report §3).

The fit of ``ident/fit.py`` always returns *a* model; from too short a record it returns
a poor one with a straight face (a 10 s z record: a +16 dB resonance at 30 Hz the data
never saw and a right-half-plane zero; a 10 s shoulder record: 155° phase error in the
fit band). This module looks at the model and the data it came from and says so:

``poor`` (``shovel ident --out`` refuses to write it; ``--accept-poor-fit`` overrides):

* a pole in the right half plane (other than the integrator at 0): the App. D models are
  stable with one integrator (report App. D), and an MPC model that diverges is wrong;
* a zero in the right half plane: non-minimum phase, which none of the App. D models
  has and the closed-loop measurement cannot resolve beyond its coherent band;
* a lightly damped pole pair (ζ < :data:`RESONANCE_ZETA`) at more than
  :data:`RESONANCE_BEYOND` × the top of the coherent band: a resonance the data do not
  support (where coherence is low, H is noise and a fit may put a peak there);
* no coherent data: both coherences exceed 0.9 nowhere in the band;
* the fit misses the measurement grossly: rms error over the bins it used above
  :data:`POOR_DB_RMS` dB or :data:`POOR_DEG_RMS` degrees, or any bin above
  :data:`POOR_DEG_MAX` degrees.

``warnings`` (printed loudly, kept in the JSON; the model is written):

* rms fit errors above :data:`WARN_DB_RMS` dB or :data:`WARN_DEG_RMS` degrees;
* little coherent data: the widest band where both coherences exceed 0.9 spans less than
  :data:`MIN_BAND_RATIO` (an octave) — a warning only, as a long record with a dip in
  coherence (at the sine's frequency) has that too and fits well;
* disagreement with the prior model (the rig's model file; on the loopback driver the
  true plant): velocity gain off by more than :data:`WARN_GAIN` (relative), or the two
  responses more than :data:`WARN_PRIOR_DB` dB / :data:`WARN_PRIOR_DEG` degrees apart
  where the data are coherent. A real rig may differ from App. D — that is what the
  identification is for — so this alone never refuses.

The thresholds are assumptions, set from the loopback plant (App. D models): the default
60 s record of each axis passes (the elbow, 11 states fitted by 4, with a warning), the
10 s records of the issue are poor (docs/ident.md, "Judging the fit"). Pure: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from shovel.ident.pipeline import Identification
    from shovel.planning.control.models import AxisModel

RESONANCE_ZETA = 0.2
RESONANCE_BEYOND = 2.0
MIN_BAND_RATIO = 2.0
POOR_DB_RMS = 3.0
POOR_DEG_RMS = 20.0
POOR_DEG_MAX = 60.0
WARN_DB_RMS = 1.5
WARN_DEG_RMS = 10.0
WARN_GAIN = 0.10
WARN_PRIOR_DB = 3.0
WARN_PRIOR_DEG = 20.0


@dataclass
class Quality:
    """The verdict on one identified model: ``poor`` if any ``problems``."""

    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        return "poor" if self.problems else "good"

    def to_json(self) -> dict:
        return {"verdict": self.verdict, "problems": list(self.problems),
                "warnings": list(self.warnings)}


def _hz(p: complex) -> float:
    return abs(p) / (2 * np.pi)


def judge(ident: Identification, prior: AxisModel | None = None,
          prior_label: str = "the rig's model file") -> Quality:
    """Judge ``ident`` (measurement, fit) and its agreement with ``prior``."""
    q = Quality()
    fit = ident.fit
    poles, zeros = fit.poles(), fit.zeros()
    scale = max([abs(p) for p in poles] + [1.0])
    for p in poles:
        if p.real > 1e-6 * scale and p.imag >= 0:
            q.problems.append(f"unstable pole at {p.real:.4g}{p.imag:+.4g}j rad/s")
    for z in zeros:
        if z.real > 1e-6 * scale and z.imag >= 0:
            q.problems.append(f"right-half-plane zero at {z.real:.4g}{z.imag:+.4g}j rad/s "
                              f"(non-minimum phase; the data cannot support it)")
    band = ident.coherent_band(0.9)
    if band is None:
        q.problems.append("coherence > 0.9 nowhere: the measurement is noise (measure "
                          "longer, or raise the excitation)")
    else:
        lo, hi = band
        if hi < MIN_BAND_RATIO * lo:
            q.warnings.append(f"coherence > 0.9 only over {lo:g} .. {hi:g} Hz (less than an "
                              f"octave): too little data to fit (measure longer: --duration)")
        for p in poles:
            if p.imag > 0:
                zeta = -p.real / abs(p)
                if zeta < RESONANCE_ZETA and _hz(p) > RESONANCE_BEYOND * hi:
                    q.problems.append(
                        f"a resonance at {_hz(p):.3g} Hz (damping {zeta:.2g}) where the data "
                        f"are not coherent (coherence > 0.9 only up to {hi:g} Hz)")
    e = fit.errors()
    if e.get("bins"):
        if e["mag_db_rms"] > POOR_DB_RMS or e["phase_deg_rms"] > POOR_DEG_RMS:
            q.problems.append(f"the fit misses the measurement: rms {e['mag_db_rms']:.2f} dB, "
                              f"{e['phase_deg_rms']:.1f} deg over {e['bins']} bins")
        elif e["mag_db_rms"] > WARN_DB_RMS or e["phase_deg_rms"] > WARN_DEG_RMS:
            q.warnings.append(f"the fit is loose: rms {e['mag_db_rms']:.2f} dB, "
                              f"{e['phase_deg_rms']:.1f} deg over {e['bins']} bins")
        if e["phase_deg_max"] > POOR_DEG_MAX:
            q.problems.append(f"the fit's phase is {e['phase_deg_max']:.0f} deg off at worst "
                              f"(in {e['f_min']:g} .. {e['f_max']:g} Hz)")
    if prior is not None:
        _against_prior(q, ident, prior, band, prior_label)
    return q


def _against_prior(q: Quality, ident: Identification, prior: AxisModel,
                   band: list[float] | None, label: str) -> None:
    g, g0 = ident.fit.velocity_gain(), prior.velocity_gain()
    if np.isfinite(g) and np.isfinite(g0) and g0 != 0 and abs(g / g0 - 1) > WARN_GAIN:
        q.warnings.append(f"velocity gain {g:.4g} counts/s per unit input is "
                          f"{100 * (g / g0 - 1):+.0f} % from {label}'s {g0:.4g}")
    if band is None:
        return
    f = ident.frf.f
    f = f[(f >= band[0]) & (f <= band[1])]
    if f.size == 0:
        return
    ratio = ident.continuous.frequency_response(f) / prior.frequency_response(f)
    db = float(np.max(np.abs(20 * np.log10(np.abs(ratio)))))
    deg = float(np.max(np.abs(np.degrees(np.angle(ratio)))))
    if db > WARN_PRIOR_DB or deg > WARN_PRIOR_DEG:
        q.warnings.append(f"the model is up to {db:.1f} dB and {deg:.0f} deg from {label} "
                          f"over {band[0]:g} .. {band[1]:g} Hz")
