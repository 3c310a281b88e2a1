"""The controller on a late cycle (the daemon hands it the true elapsed time): exact, and
without a discretization per new dt (a matrix logarithm and exponential, 10-100 ms, that
made a late cycle later still and the loop's overruns cascade)."""

from __future__ import annotations

import numpy as np
import pytest

from shovel.config.rig import load_config
from shovel.planning.control.controller import PlaneController
from shovel.planning.control.models import AxisModel


@pytest.fixture(scope="module")
def ctl():
    return PlaneController(load_config())


@pytest.mark.parametrize("dt", [0.0312, 0.045, 0.0601, 0.2])
def test_late_step_matrices_are_the_zoh_discretization(ctl, dt):
    h = ctl.dt / 300
    for a in ctl.axes:
        Az, Bz = ctl._filter_matrices(a, dt)
        m = ctl.models[a].discretize(round(dt / h) * h)
        n = m.order
        assert np.allclose(Az[:n, :n], m.A, atol=1e-12, rtol=1e-9)
        assert np.allclose(Az[:n, n:], m.B, atol=1e-12, rtol=1e-9)
        assert np.allclose(Bz[:n], m.B, atol=1e-12, rtol=1e-9)
        assert np.allclose(Az[n], np.eye(n + 1)[n])


def test_late_steps_never_discretize_in_the_cycle(ctl, monkeypatch):
    counts = {a: 0 for a in ctl.axes}
    counts["z"] = -1777
    ctl.reset(counts)
    ctl.hold()

    def refuse(self, dt):
        raise AssertionError(f"discretize({dt}) called inside a control step")

    monkeypatch.setattr(AxisModel, "discretize", refuse)
    for dt in (0.03, 0.0317, 0.0444, 0.091, 0.0299):
        step = ctl.step(counts, dt)
        assert all(np.isfinite(list(step.inputs.values())))
