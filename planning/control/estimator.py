"""State estimation from encoder positions: a steady-state Kalman filter per axis.

Only the encoder positions are measured (report §2, App. B). Each axis's controller
model (discrete at the step) is augmented with an integrating *input* disturbance::

    x[k+1] = A x[k] + B (u[k] + d[k])        y[k] = C x[k]
    d[k+1] = d[k]

so a constant offset between the plant and the model (a model error, an amplifier
offset, friction) is estimated and the MPC, which predicts with the same augmented model,
tracks without steady-state offset. An *output* disturbance would not do for these
plants: with an integrator in ``A`` a constant output offset and the integrator state are
indistinguishable (the augmented pair is not observable); the input disturbance is
(``B`` has a component along the integrator mode).

The gains are computed once, from the discrete algebraic Riccati equation
(``scipy.linalg.solve_discrete_are``), in the "current estimator" form::

    predict   z- = Az z + Bz u
    correct   z  = z- + L (y - Cz z-)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shovel.config.errors import InvalidConfig
from shovel.planning.control.models import AxisModel


@dataclass
class KalmanFilter:
    """Steady-state Kalman filter on a model augmented with an input disturbance.

    ``model`` is discrete (at the controller step) with outputs in the units the
    measurements come in. ``z`` is the augmented state ``[x; d]``.
    """

    model: AxisModel
    Az: np.ndarray
    Bz: np.ndarray
    Cz: np.ndarray
    L: np.ndarray
    z: np.ndarray

    @classmethod
    def design(cls, model: AxisModel, measurement_std: float, input_std: float = 0.05,
               disturbance_std: float = 0.01) -> KalmanFilter:
        """Gains for the given noise levels (standard deviations per step).

        Parameters
        ----------
        model
            Discrete axis model (``dt`` set), output in measurement units.
        measurement_std
            Measurement noise, in output units (quantization to whole counts alone is
            ``1/sqrt(12)`` count).
        input_std
            Process noise entering like the input (unit: normalized command).
        disturbance_std
            Random-walk step of the input disturbance (normalized command per step);
            larger tracks a changing offset faster and filters less.
        """
        from scipy.linalg import solve_discrete_are

        if model.dt is None:
            raise InvalidConfig(f"model {model.name}: the estimator needs a discrete model")
        for name, v in (("measurement_std", measurement_std), ("input_std", input_std),
                        ("disturbance_std", disturbance_std)):
            if not (np.isfinite(v) and v > 0):
                raise InvalidConfig(f"estimator {model.name}: {name} must be > 0, got {v}")
        n = model.order
        Az = np.zeros((n + 1, n + 1))
        Az[:n, :n] = model.A
        Az[:n, n:] = model.B
        Az[n, n] = 1.0
        Bz = np.vstack([model.B, [[0.0]]])
        Cz = np.hstack([model.C, [[0.0]]])
        Gw = np.zeros((n + 1, 2))
        Gw[:n, 0] = model.B[:, 0]
        Gw[n, 1] = 1.0
        Q = Gw @ np.diag([input_std ** 2, disturbance_std ** 2]) @ Gw.T
        Q += 1e-9 * np.trace(Q) * np.eye(n + 1)  # keep the Riccati equation well posed
        R = np.array([[measurement_std ** 2]])
        P = solve_discrete_are(Az.T, Cz.T, Q, R)   # prior (predicted) covariance
        L = P @ Cz.T @ np.linalg.inv(Cz @ P @ Cz.T + R)
        return cls(model, Az, Bz, Cz, L, np.zeros(n + 1))

    @property
    def x(self) -> np.ndarray:
        return self.z[:-1]

    @property
    def disturbance(self) -> float:
        return float(self.z[-1])

    def output(self) -> float:
        return float((self.Cz @ self.z)[0])

    def reset(self, y: float) -> None:
        """At rest at output ``y``, no disturbance (the integrator state carries ``y``)."""
        self.z[-1] = 0.0                # in place: the controller's stacked state views it
        self.z[:-1] = rest_state(self.model, y)

    def update(self, y: float, u_prev: float, Az: np.ndarray | None = None,
               Bz: np.ndarray | None = None) -> np.ndarray:
        """One step: predict with the input applied over the last step, correct with ``y``.

        ``Az``, ``Bz``: the prediction over a step other than the design step (a late
        cycle), corrected with the same gain. Returns the corrected augmented state (also
        kept in ``self.z``, in place).
        """
        Az = self.Az if Az is None else Az
        Bz = self.Bz if Bz is None else Bz
        zp = Az @ self.z + Bz[:, 0] * u_prev
        self.z[:] = zp + self.L[:, 0] * (y - float(self.Cz[0] @ zp))
        return self.z


def rest_state(model: AxisModel, y: float) -> np.ndarray:
    """The state at rest whose output is ``y``: along the integrator's eigenvector."""
    lam0 = 0.0 if model.continuous else 1.0
    ev, vecs = np.linalg.eig(model.A)
    v = np.real(vecs[:, int(np.argmin(np.abs(ev - lam0)))])
    gain = float((model.C @ v)[0])
    return v * (y / gain)
