"""Fitting a continuous-time model with an integrator to the measured H (report §3).

The model is ``H(s) = B(s) / (s A(s))``: ``order`` poles of which one is the integrator
at ``s = 0`` (fixed, every axis has one), ``A`` monic of degree ``order - 1``, ``B`` of
degree ``zeros``. It is fitted to the measured response at the bins inside the band
whose coherences (S and PS) reach the threshold, each bin weighted by the inverse of the
relative standard deviation of its estimate, ``1/sqrt(Σ (1-γ²)/γ²)`` over the two
coherences (Bendat & Piersol), so bins the data trust more count more.

Method, in two stages:

1. **Sanathanan–Koerner iterations** (linearized weighted least squares): at iteration
   ``t``, minimize ``Σ |v_k / (s_k A_{t-1}(s_k))|² |B(s_k) - H_k s_k A(s_k)|²``, linear in
   the coefficients; the first iteration (``A_0 = 1``) is Levy's method. Frequencies are
   scaled by the band's geometric centre so the normal equations stay well conditioned.
   Poles that come out unstable are reflected into the left half plane.
2. **Gauss–Newton refinement** (``scipy.optimize.least_squares``, Levenberg–Marquardt)
   of the true output-error criterion, the weighted log ratio
   ``v_k log(H_model(s_k) / H_k)`` — its real part is the magnitude error in nepers, its
   imaginary part the phase error in radians, i.e. the dB and degrees the result is
   judged by. SK's fixed point is known not to be the minimum of that criterion (it
   weights by the previous denominator, not the current one); the refinement removes that
   bias. ``A`` is parametrized as a product of second-order sections
   ``s² + 2ζω s + ω²`` with ``ζ = ζ_min + e^α``, ``ω = e^β`` (and one ``s + e^γ``), so
   every iterate is stable, and damped at least ``ζ_min``, by construction.

3. **Order check**: a pole pair nearly cancelled by a zero pair (within 5 %) is a mode
   the data barely see; with whole-count encoders and no other noise the quantization
   error is not white and an order-4 fit spends its spare pair on such a dipole. The fit
   two orders lower replaces it when the cost rises by less than the Bayesian
   information criterion's price of the four parameters. A genuine dipole, like z's
   resonance at 10.5 Hz with its anti-resonance at 10.2 Hz, costs far more to drop.

Vector fitting would also do; for the orders an axis needs (4-6) on ~100 bins SK with
frequency scaling is well conditioned, and the refinement makes the result the weighted
least-squares optimum either way.

The fitted transfer function is realized as the stable part ``G = B/A`` (balanced
controllable form) in series with the integrator, whose state is the position in counts
(as in App. D), and discretized by zero-order hold at the MPC's step.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shovel.config.errors import FitFailed
from shovel.ident.frf import FrequencyResponse
from shovel.planning.control.models import AxisModel

#: coherences are clipped to this before weighting (a perfect bin gets a finite weight)
MAX_COHERENCE = 0.9999

#: least damping ratio of a fitted complex pole pair (see :func:`fit_frf`)
MIN_DAMPING = 0.02

#: a pole with a zero closer than this (relative to its modulus) is a near-cancellation
CANCEL_DISTANCE = 0.05


@dataclass
class FittedModel:
    """A fitted ``H(s) = num(s)/den(s)`` (descending powers, ``den`` monic with a root at 0).

    ``f``, ``H``, ``weight`` are the bins the fit used (Hz, measured response, weight).
    """

    axis: str
    num: np.ndarray
    den: np.ndarray
    f: np.ndarray
    H: np.ndarray
    weight: np.ndarray
    band: tuple[float, float]
    min_coherence: float
    iterations: dict = field(default_factory=dict)

    @property
    def order(self) -> int:
        return int(self.den.size - 1)

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        s = 2j * np.pi * np.asarray(f_hz, dtype=float)
        return np.polyval(self.num, s) / np.polyval(self.den, s)

    def poles(self) -> np.ndarray:
        return _sorted_roots(self.den)

    def zeros(self) -> np.ndarray:
        return _sorted_roots(np.trim_zeros(self.num, "f")) if np.any(self.num) else \
            np.zeros(0, complex)

    def cancellations(self, rel: float = CANCEL_DISTANCE) -> list[dict]:
        """Poles with a zero within ``rel`` of their modulus: a near pole-zero
        cancellation, whose mode the data hardly see (a lower order may do as well)."""
        zs = self.zeros()
        out = []
        for p in self.poles():
            if abs(p) == 0 or p.imag < 0 or zs.size == 0:
                continue
            d = np.abs(zs - p)
            j = int(np.argmin(d))
            if d[j] <= rel * abs(p):
                out.append({"pole": [float(p.real), float(p.imag)],
                            "zero": [float(zs[j].real), float(zs[j].imag)],
                            "distance": float(d[j] / abs(p))})
        return out

    def velocity_gain(self) -> float:
        """Counts/s per unit input at rest: ``num(0) / (den(s)/s)(0)``."""
        return float(self.num[-1] / self.den[-2]) if self.den.size >= 2 else float("nan")

    def errors(self, f: np.ndarray | None = None, H: np.ndarray | None = None) -> dict:
        """Magnitude (dB) and phase (°) error of the fit against ``H`` at ``f`` (default:
        the bins used)."""
        f = self.f if f is None else np.asarray(f)
        H = self.H if H is None else np.asarray(H)
        ratio = self.response(f) / H
        db = 20 * np.log10(np.abs(ratio))
        deg = np.degrees(np.angle(ratio))
        if f.size == 0:
            return {"bins": 0}
        return {"bins": int(f.size), "f_min": float(f.min()), "f_max": float(f.max()),
                "mag_db_rms": float(np.sqrt(np.mean(db ** 2))),
                "mag_db_max": float(np.max(np.abs(db))),
                "phase_deg_rms": float(np.sqrt(np.mean(deg ** 2))),
                "phase_deg_max": float(np.max(np.abs(deg)))}

    def axis_model(self, source: str = "shovel ident") -> AxisModel:
        """The continuous state-space model: ``G = B/A`` then the integrator (the last
        state, the position in counts)."""
        from scipy.linalg import matrix_balance
        from scipy.signal import tf2ss

        a = np.polydiv(self.den, [1.0, 0.0])[0]            # den = s A(s)
        n = a.size - 1
        if n == 0:
            g = self.num[-1] / a[0]
            return AxisModel(self.axis, np.zeros((1, 1)), np.array([[g]]), np.ones((1, 1)),
                             np.zeros((1, 1)), None, source)
        Ag, Bg, Cg, Dg = tf2ss(self.num, a)
        _, (sc, _) = matrix_balance(Ag, permute=False, separate=True)
        Ag = Ag * sc[None, :] / sc[:, None]                 # T^-1 A T with T = diag(sc)
        Bg, Cg = Bg / sc[:, None], Cg * sc[None, :]
        A = np.zeros((n + 1, n + 1))
        A[:n, :n], A[n, :n] = Ag, Cg[0]
        B = np.vstack([Bg, Dg])
        C = np.zeros((1, n + 1))
        C[0, n] = 1.0
        return AxisModel(self.axis, A, B, C, np.zeros((1, 1)), None, source)

    def to_json(self, step: float | None = None) -> dict:
        m = self.axis_model()
        out = {"axis": self.axis, "order": self.order, "num": self.num, "den": self.den,
               "poles": _pairs(self.poles()), "zeros": _pairs(self.zeros()),
               "gain": self.velocity_gain(), "gain_units": "counts/s per unit input",
               "near_cancellations": self.cancellations(),
               "continuous": {"A": m.A, "B": m.B, "C": m.C, "D": m.D}}
        if step is not None:
            d = m.discretize(step)
            out["discrete"] = {"dt": step, "A": d.A, "B": d.B, "C": d.C, "D": d.D}
        out["fit"] = {"method": "weighted Sanathanan-Koerner + Levenberg-Marquardt "
                                "(log output error)",
                      "band": list(self.band), "min_coherence": self.min_coherence,
                      **self.errors(), **self.iterations}
        return out


def _sorted_roots(p: np.ndarray) -> np.ndarray:
    r = np.roots(p) if p.size > 1 else np.zeros(0, complex)
    r = np.where(np.abs(r) < 1e-9 * max(1.0, float(np.max(np.abs(r), initial=0.0))), 0.0, r)
    return np.asarray(sorted(r.astype(complex), key=lambda z: (abs(z), z.imag)))


def _pairs(z: np.ndarray) -> list[list[float]]:
    return [[float(v.real), float(v.imag)] for v in z]


def coherence_weights(coh_S: np.ndarray, coh_PS: np.ndarray) -> np.ndarray:
    """Inverse relative standard deviation of H = PS/S from the two coherences."""
    gu = np.clip(coh_S, 1e-3, MAX_COHERENCE)
    gy = np.clip(coh_PS, 1e-3, MAX_COHERENCE)
    return 1.0 / np.sqrt((1 - gu) / gu + (1 - gy) / gy)


def fit_frf(frf: FrequencyResponse, axis: str, order: int = 4, zeros: int | None = None,
            band: tuple[float, float] = (0.5, 20.0), min_coherence: float = 0.5,
            sk_iterations: int = 30, refine: bool = True,
            min_damping: float = MIN_DAMPING, prune: bool = True) -> FittedModel:
    """Fit ``B(s)/(s A(s))`` to the coherent part of a measured response.

    Parameters
    ----------
    frf
        The measurement (:func:`shovel.ident.frf.estimate_frf`).
    axis
        Name of the axis (for the model).
    order
        Number of poles, the integrator included (App. D: 4 for shoulder and z).
    zeros
        Degree of ``B``; default ``order - 2`` (relative degree 2, like App. D's).
    band
        Frequencies (Hz) the fit may use.
    min_coherence
        Bins where either coherence is lower are left out.
    sk_iterations
        Upper bound on Sanathanan–Koerner iterations (they stop on convergence).
    refine
        Polish by Gauss–Newton on the log output error (see the module).
    min_damping
        Least damping ratio of a fitted complex pole pair (refinement only). Without a
        floor, spare poles can sit on the imaginary axis between two bins, cancelled by
        zeros, invisible in the fit and marginally stable in the model.
    prune
        Drop a pole pair nearly cancelled by a zero pair (within :data:`CANCEL_DISTANCE`)
        when the data do not support it: the fit two orders lower is kept if its cost
        rises by less than the Bayesian information criterion's price of the four
        parameters, ``N ln(c_low / c) < 4 ln N`` (``N`` real residuals).

    Notes
    -----
    The model's ``iterations`` record the requested order and what was pruned.
    """
    zeros = order - 2 if zeros is None else zeros
    zeros = max(0, zeros)
    if not 1 <= order or not 0 <= zeros < order:
        raise FitFailed(f"order {order} with {zeros} zeros is not a proper model")
    m = frf.mask(band, min_coherence) & np.isfinite(frf.H) & (np.abs(frf.H) > 0)
    f, H = frf.f[m], frf.H[m]
    wt = coherence_weights(frf.coh_S[m], frf.coh_PS[m])
    n_par = order + zeros      # (order - 1) denominator + (zeros + 1) numerator coefficients
    if f.size < max(2 * n_par, n_par + 3):
        raise FitFailed(f"only {f.size} bins in {band[0]:g}-{band[1]:g} Hz have coherence >= "
                        f"{min_coherence:g}; a model of order {order} with {zeros} zeros needs "
                        f"at least {max(2 * n_par, n_par + 3)} (lengthen the run, raise the "
                        f"noise, lower min_coherence or the order)")
    band_ = (float(band[0]), float(band[1]))
    fit = _fit_once(axis, f, H, wt, order, zeros, band_, float(min_coherence), sk_iterations,
                    refine, min_damping)
    pruned, kept = [], []
    n_res = 2 * f.size
    while prune and fit.order >= 3 and zeros >= 2 and fit.cancellations(CANCEL_DISTANCE):
        low = _fit_once(axis, f, H, wt, fit.order - 2, zeros - 2, band_,
                        float(min_coherence), sk_iterations, refine, min_damping)
        gain = n_res * np.log(low.iterations["cost"] / fit.iterations["cost"])
        c = {**fit.cancellations(CANCEL_DISTANCE)[0], "cost_ratio": float(np.exp(gain / n_res))}
        if gain >= 4 * np.log(n_res):
            kept.append(c)
            break
        pruned.append(c)
        fit, zeros = low, zeros - 2
    fit.iterations = {**fit.iterations, "requested_order": order, "pruned": pruned,
                      "kept": kept}
    return fit


def _fit_once(axis: str, f: np.ndarray, H: np.ndarray, wt: np.ndarray, order: int,
              zeros: int, band: tuple[float, float], min_coherence: float,
              sk_iterations: int, refine: bool, min_damping: float) -> FittedModel:
    w0 = 2 * np.pi * float(np.exp(np.mean(np.log(f))))
    s = 2j * np.pi * f / w0                             # scaled Laplace variable
    v = wt / np.abs(H)                                  # weights for the relative error
    b, a, sk_done = _sanathanan_koerner(s, H, v, order - 1, zeros, sk_iterations)
    a = _stabilize(a)
    info: dict = {"cost": _cost(s, H, wt, b, a)}
    if refine:
        b, a, info = _refine(s, H, wt, b, a, min_damping)
    # back to physical s: B(s/w0) / ((s/w0) A(s/w0)), made monic
    num = b * w0 ** -np.arange(b.size - 1, -1, -1.0)
    den_a = a * w0 ** -np.arange(a.size - 1, -1, -1.0)
    den = np.r_[den_a, 0.0] / w0
    num, den = num / den[0], den / den[0]
    return FittedModel(axis, num, den, f, H, wt, band, min_coherence,
                       {"sk_iterations": sk_done, "frequency_scale_rad_s": w0, **info})


def _cost(s: np.ndarray, H: np.ndarray, wt: np.ndarray, b: np.ndarray,
          a: np.ndarray) -> float:
    """The refinement's criterion, ``½ Σ |wt log(B/(s A) / H)|²``."""
    with np.errstate(all="ignore"):
        r = wt * np.log(np.polyval(b, s) / (s * np.polyval(a, s)) / H)
    r = np.where(np.isfinite(r), r, 1e3)
    return 0.5 * float(np.sum(r.real ** 2 + r.imag ** 2))


def _sanathanan_koerner(s: np.ndarray, H: np.ndarray, v: np.ndarray, na: int, nb: int,
                        iterations: int) -> tuple[np.ndarray, np.ndarray, int]:
    """SK iterations for ``B(s)/(s A(s))``, ``A`` monic of degree ``na``, ``B`` of ``nb``.

    Returns ``b`` and ``a`` in descending powers (``a[0] = 1``) and the iterations done.
    """
    sb = np.vander(s, nb + 1, increasing=True)                 # s^0 .. s^nb
    sa = np.vander(s, na, increasing=True) if na else np.zeros((s.size, 0))  # s^0..s^(na-1)
    cols = np.hstack([sb, -(H * s)[:, None] * sa])
    rhs = H * s ** (na + 1)
    a_prev = np.ones(s.size, dtype=complex)                   # Levy's first step
    a = np.r_[1.0, np.zeros(na)]
    b = np.zeros(nb + 1)
    done = 0
    for it in range(max(1, iterations)):
        wk = v / np.abs(s * a_prev)
        M = cols * wk[:, None]
        M = np.vstack([M.real, M.imag])
        y = np.r_[(rhs * wk).real, (rhs * wk).imag]
        scale = np.linalg.norm(M, axis=0)
        scale[scale == 0] = 1.0
        x, *_ = np.linalg.lstsq(M / scale, y, rcond=None)
        x = x / scale
        b_new = x[:nb + 1][::-1]
        a_new = np.r_[1.0, x[nb + 1:][::-1]]
        done = it + 1
        step = np.linalg.norm(a_new - a) / max(1.0, np.linalg.norm(a_new))
        a, b = a_new, b_new
        a_prev = np.polyval(a, s)
        if it > 0 and step < 1e-10:
            break
    return b, a, done


def _stabilize(a: np.ndarray) -> np.ndarray:
    """Reflect right-half-plane roots of the monic ``a`` into the left half plane."""
    if a.size <= 1:
        return a
    r = np.roots(a)
    r = np.where(r.real > 0, -r.real + 1j * r.imag, r)
    r = np.where(np.abs(r.real) < 1e-6, -1e-6 + 1j * r.imag, r)
    return np.real(np.poly(r))


def _sections_from_roots(r: np.ndarray, min_damping: float) -> np.ndarray:
    """Parameters ``[log(ζ - ζ_min), log ω, ...(, log c)]`` of
    ``Π(s² + 2ζω s + ω²) (s + c)`` for the stable roots ``r``."""
    cplx = sorted([z for z in r if z.imag > 1e-12], key=lambda z: abs(z))
    real = sorted([-z.real for z in r if abs(z.imag) <= 1e-12])
    pairs = [(abs(z), -z.real / abs(z)) for z in cplx]
    while len(real) >= 2:
        p, q = real.pop(0), real.pop(0)
        pairs.append((np.sqrt(p * q), (p + q) / (2 * np.sqrt(p * q))))
    params = []
    for w, zeta in pairs:
        params += [np.log(max(zeta - min_damping, 0.05 * min_damping + 1e-12)), np.log(w)]
    if real:
        params.append(np.log(real[0]))
    return np.asarray(params, dtype=float)


def _poly_from_sections(p: np.ndarray, na: int, min_damping: float) -> np.ndarray:
    a = np.array([1.0])
    k = 0
    for _ in range(na // 2):
        zeta, w = min_damping + np.exp(p[k]), np.exp(p[k + 1])
        a = np.polymul(a, [1.0, 2 * zeta * w, w * w])
        k += 2
    if na % 2:
        a = np.polymul(a, [1.0, np.exp(p[k])])
    return a


def _refine(s: np.ndarray, H: np.ndarray, wt: np.ndarray, b: np.ndarray, a: np.ndarray,
            min_damping: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Levenberg–Marquardt on ``wt · log(B/(s A) / H)`` with ``A`` stable, its complex
    poles damped at least ``min_damping``, by construction."""
    from scipy.optimize import least_squares

    na = a.size - 1
    pa = _sections_from_roots(np.roots(a), min_damping) if na else np.zeros(0)
    nb = b.size

    def model(x: np.ndarray) -> np.ndarray:
        aa = _poly_from_sections(x[nb:], na, min_damping)
        return np.polyval(x[:nb], s) / (s * np.polyval(aa, s))

    def resid(x: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            r = wt * np.log(model(x) / H)
        r = np.where(np.isfinite(r), r, 1e3)
        return np.r_[r.real, r.imag]

    x0 = np.r_[b, pa]
    cost0 = 0.5 * float(np.sum(resid(x0) ** 2))
    sol = least_squares(resid, x0, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=4000)
    x = sol.x if sol.cost <= cost0 else x0
    info = {"refine_evaluations": int(sol.nfev), "cost_sk": cost0,
            "cost": float(min(sol.cost, cost0))}
    return x[:nb], _poly_from_sections(x[nb:], na, min_damping), info


def step_response(model: AxisModel | FittedModel, t: np.ndarray) -> np.ndarray:
    """Output (counts) of a model at rest for a unit input step, at times ``t`` (s)."""
    from scipy.signal import lsim

    if isinstance(model, FittedModel):
        model = model.axis_model()
    if model.dt is not None:
        d = model.discretize(float(t[1] - t[0]))
        x = np.zeros(d.order)
        out = np.empty(t.size)
        for i in range(t.size):
            out[i] = (d.C @ x)[0]
            x = d.A @ x + d.B[:, 0]
        return out
    _, y, _ = lsim((model.A, model.B, model.C, model.D), np.ones(t.size), t)
    return np.asarray(y, dtype=float)
