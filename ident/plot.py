"""The report's figs. 3.2-3.5: measured magnitude and phase of H, the fitted model over
them, and the coherences of S and PS."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shovel.ident.fit import FittedModel
from shovel.ident.frf import FrequencyResponse, SineCheck
from shovel.planning.control.models import AxisModel


def _phase(h: np.ndarray) -> np.ndarray:
    """Phase in degrees, wrapped into [-270, 90) (an integrating plant lives near -90)."""
    return (np.degrees(np.angle(h)) + 270.0) % 360.0 - 270.0


def plot_bode(path: str | Path, frf: FrequencyResponse, fit: FittedModel | None = None,
              reference: AxisModel | None = None, reference_label: str = "model file",
              sines: SineCheck | None = None, title: str = "") -> Path:
    """Write the Bode plot of the measurement (and fit) to ``path`` (PNG).

    Measured bins are dots (the ones the fit used filled, the others faint); the fit is
    a solid line over the whole plotted range, ``reference`` (e.g. the rig's current
    model) dashed; the sine-only check, if given, as diamonds.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fmax = max(2 * (fit.band[1] if fit else 20.0), 40.0)
    keep = frf.f <= fmax
    f, H = frf.f[keep], frf.H[keep]
    used = np.zeros(f.size, bool)
    if fit is not None:
        used = np.isin(np.round(f, 9), np.round(fit.f, 9))
    grid = np.geomspace(f.min(), f.max(), 600)
    fig, (ax_m, ax_p, ax_c) = plt.subplots(3, 1, sharex=True, figsize=(8, 9),
                                           gridspec_kw={"height_ratios": [3, 2, 1.5]})
    mag = 20 * np.log10(np.abs(H))
    ph = _phase(H)
    ax_m.semilogx(f[~used], mag[~used], ".", color="0.7", ms=4, label="measured (not fitted)")
    ax_m.semilogx(f[used], mag[used], ".", color="C0", ms=5, label="measured (fitted bins)")
    ax_p.semilogx(f[~used], ph[~used], ".", color="0.7", ms=4)
    ax_p.semilogx(f[used], ph[used], ".", color="C0", ms=5)
    if reference is not None:
        hr = reference.frequency_response(grid)
        ax_m.semilogx(grid, 20 * np.log10(np.abs(hr)), "--", color="k", lw=1.0, zorder=4,
                      label=reference_label)
        ax_p.semilogx(grid, _phase(hr), "--", color="k", lw=1.0, zorder=4)
    if fit is not None:
        hf = fit.response(grid)
        ax_m.semilogx(grid, 20 * np.log10(np.abs(hf)), "-", color="C3", lw=1.5,
                      label=f"fitted model (order {fit.order})")
        ax_p.semilogx(grid, _phase(hf), "-", color="C3", lw=1.5)
        for a in (ax_m, ax_p, ax_c):
            a.axvspan(fit.band[0], fit.band[1], color="C0", alpha=0.04)
    if sines is not None and sines.f.size:
        ax_m.semilogx(sines.f, 20 * np.log10(np.abs(sines.H)), "D", color="C1", ms=6,
                      mfc="none", label="sine-only check")
        ax_p.semilogx(sines.f, _phase(sines.H), "D", color="C1", ms=6,
                      mfc="none")
    ax_c.semilogx(f, frf.coh_S[keep], "-", color="C0", lw=1, label="coherence S (w→u)")
    ax_c.semilogx(f, frf.coh_PS[keep], "-", color="C1", lw=1, label="coherence PS (w→y)")
    if fit is not None:
        ax_c.axhline(fit.min_coherence, color="0.5", lw=0.8, ls=":")
    ax_m.set_ylabel("|H| [dB counts/unit input]")
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_ylim(-270, 90)
    ax_p.set_yticks(np.arange(-270, 91, 90))
    ax_c.set_ylabel("coherence")
    ax_c.set_ylim(0, 1.02)
    ax_c.set_xlabel("frequency [Hz]")
    ax_m.legend(fontsize=8, loc="lower left")
    ax_c.legend(fontsize=8, loc="lower left")
    for a in (ax_m, ax_p, ax_c):
        a.grid(True, which="both", alpha=0.3)
    ax_m.set_title(title or "closed-loop 3-point measurement (report §3)")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
