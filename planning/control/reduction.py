"""Reduced-order axis models for the controller (report §6: "model" vs "actual system").

The report simulates the MPC with simplified models of the identified axes (figs. 6.4,
6.5) so that the effect of model error can be studied. Here a reduced model is made by
balanced truncation of the *stable part* of each axis model, keeping its integrator:

1. split ``G = G_int + G_stable`` exactly by the modal projection onto the integrator
   (eigenvalue 0 for a continuous model, 1 for a discrete one);
2. balance ``G_stable`` (square-root method on its Gramians) and keep the ``order - 1``
   states with the largest Hankel singular values;
3. optionally rescale the kept input vector so the stable part's DC gain, which is the
   position lag behind a constant-velocity motion, is preserved (``match_dc``);
4. recombine: one integrator state plus the kept stable states.

Balanced truncation keeps stability and bounds the error of the stable part by twice the
sum of the discarded Hankel singular values (Glover's bound) — reported by
:func:`reduce_model` so a user can see what an order costs.

For the App. D models the Hankel singular values of the stable part are
shoulder 2.88, 0.58, 0.27 and z 1.57, 0.057, 0.053 (counts per unit input), so order 2
(integrator + one lag) is nearly exact for z and a fair approximation for the shoulder.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.planning.control.models import AxisModel


@dataclass(frozen=True)
class Reduction:
    """A reduced model with what it cost.

    ``hsv`` are the Hankel singular values of the full model's stable part (descending);
    ``error_bound`` is Glover's H-infinity bound ``2 * sum(hsv[kept:])`` on the stable
    part's error, in output units per unit input (before any DC matching).
    """

    model: AxisModel
    hsv: np.ndarray
    error_bound: float


def split_integrator(model: AxisModel) -> tuple[np.ndarray, np.ndarray]:
    """Similarity transform ``T`` (and its inverse) that block-diagonalizes ``A``.

    The first transformed state is the integrator mode; the others span the stable
    modes. Raises :class:`InvalidConfig` unless the model has exactly one integrator.
    """
    from scipy.linalg import null_space

    A = model.A
    n = model.order
    lam0 = 0.0 if model.continuous else 1.0
    ev, vecs = np.linalg.eig(A)
    near = np.abs(ev - lam0) < 1e-6 * max(1.0, float(np.max(np.abs(ev))))
    if int(near.sum()) != 1:
        raise InvalidConfig(f"model {model.name}: expected exactly one integrator, found "
                            f"{int(near.sum())}")
    v = np.real(vecs[:, int(np.argmax(near))])
    v /= np.linalg.norm(v)
    # the complement must be A-invariant: the span of the other modes is the null space of
    # the integrator's left eigenvector
    left = null_space((A - lam0 * np.eye(n)).T)
    if left.shape[1] != 1:
        raise InvalidConfig(f"model {model.name}: integrator is not a simple eigenvalue")
    N = null_space(left.T)
    T = np.column_stack([v, N])
    return T, np.linalg.inv(T)


def _gramians(A: np.ndarray, B: np.ndarray, C: np.ndarray,
              continuous: bool) -> tuple[np.ndarray, np.ndarray]:
    from scipy.linalg import solve_continuous_lyapunov, solve_discrete_lyapunov

    if continuous:
        Wc = solve_continuous_lyapunov(A, -B @ B.T)
        Wo = solve_continuous_lyapunov(A.T, -C.T @ C)
    else:
        Wc = solve_discrete_lyapunov(A, B @ B.T)
        Wo = solve_discrete_lyapunov(A.T, C.T @ C)
    return (Wc + Wc.T) / 2, (Wo + Wo.T) / 2


def _psd_factor(W: np.ndarray) -> np.ndarray:
    """``L`` with ``W = L L^T`` for a symmetric positive semi-definite ``W``."""
    w, V = np.linalg.eigh(W)
    return V * np.sqrt(np.clip(w, 0.0, None))


def _dc_gain(A: np.ndarray, B: np.ndarray, C: np.ndarray, continuous: bool) -> float:
    if continuous:
        return float(-(C @ np.linalg.solve(A, B))[0, 0])
    return float((C @ np.linalg.solve(np.eye(A.shape[0]) - A, B))[0, 0])


def reduce_model(model: AxisModel, order: int, match_dc: bool = True) -> Reduction:
    """Balanced truncation of ``model``'s stable part to a model of ``order`` states.

    Parameters
    ----------
    model
        An axis model with one integrator (continuous or discrete, as loaded).
    order
        States of the reduced model, integrator included: ``1`` is a pure integrator
        with the model's velocity gain, ``model.order`` returns the model unchanged.
    match_dc
        Rescale the kept stable part so its DC gain (the steady position lag at constant
        velocity) equals the full model's.

    Returns
    -------
    Reduction
        The reduced model (same time domain and ``dt`` as ``model``), the Hankel
        singular values and the error bound.

    Notes
    -----
    Report §6: the controller's "model" is a simplification of the "actual system".
    """
    n = model.order
    if not isinstance(order, (int, np.integer)) or isinstance(order, bool) or not 1 <= order:
        raise InvalidConfig(f"model {model.name}: reduced order must be an integer >= 1, "
                            f"got {order!r}")
    T, Ti = split_integrator(model)
    A = Ti @ model.A @ T
    B = Ti @ model.B
    C = model.C @ T
    As, Bs, Cs = A[1:, 1:], B[1:], C[:, 1:]
    cont = model.continuous
    Wc, Wo = _gramians(As, Bs, Cs, cont)
    Lc, Lo = _psd_factor(Wc), _psd_factor(Wo)
    U, hsv, Vt = np.linalg.svd(Lo.T @ Lc)
    if order >= n:
        return Reduction(model, hsv, 0.0)
    k = order - 1
    if k > 0:
        S = np.diag(hsv[:k] ** -0.5)
        Tl = S @ U[:, :k].T @ Lo.T          # balanced coordinates, kept rows
        Tr = Lc @ Vt[:k].T @ S
        Ar, Br, Cr = Tl @ As @ Tr, Tl @ Bs, Cs @ Tr
        if match_dc:
            full, red = _dc_gain(As, Bs, Cs, cont), _dc_gain(Ar, Br, Cr, cont)
            if abs(red) > 1e-12 * max(1.0, abs(full)):
                Br = Br * (full / red)
    else:
        Ar, Br, Cr = np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0))
    Ared = np.zeros((order, order))
    Ared[0, 0] = A[0, 0]
    Ared[1:, 1:] = Ar
    Bred = np.vstack([B[:1], Br])
    Cred = np.hstack([C[:, :1], Cr])
    reduced = AxisModel(model.name, Ared, Bred, Cred, model.D.copy(), model.dt,
                        f"{model.source} (balanced truncation to order {order})")
    return Reduction(reduced, hsv, float(2.0 * hsv[k:].sum()))


def controller_models(models: dict[str, AxisModel],
                      orders: dict[str, int | None] | int | None) -> dict[str, AxisModel]:
    """The controller's models: each axis reduced to its order (``None``: full model)."""
    out = {}
    for axis, m in models.items():
        order = orders.get(axis) if isinstance(orders, dict) else orders
        out[axis] = m if order is None or order >= m.order else reduce_model(m, order).model
    return out
