"""Fixtures shared by the test modules, and what the markers mean.

Fixtures
    ``cfg``
        The shipped rig configuration (``config/rig.toml``, the loopback rig), loaded once
        per module: a :class:`RigConfig` is frozen and nothing in the package writes to it,
        so the tests of a module may share one. A module that needs another rig (the 3D
        rig, a rig file written to a temporary folder) defines its own ``cfg``, which then
        stands for this one in that module, ``models`` included.
    ``models``
        The axis models (report App. D) of the ``cfg`` in force, every axis of the rig.

Module-level constants computed from the configuration (``CFG = load_config()`` where a
table of expected fault bounds or a Hypothesis strategy needs it at import time) stay in
their modules: a fixture cannot feed a module's constants.

Markers (registered in ``pyproject.toml``, ``--strict-markers`` refuses any other)
    ``slow``
        Takes a second or more on its own, or a slow module fixture: every ``e2e`` test,
        the offline runs (the quick study and other closed-loop study runs, simulated
        identification experiments), the wall-clock back ends of the driver interface
        suite (``driver_harness.harness_params``), checks against brute-force or sampling
        oracles, child processes. ``make test-fast`` leaves them out (``-m "not slow"``,
        and fewer Hypothesis examples); ``make test`` and CI run everything.
    ``e2e``
        Starts the real daemon (``shovel run`` in a subprocess, real Zenoh, real MCAP).
"""

from __future__ import annotations

import pytest

from shovel.config.rig import RigConfig, load_config
from shovel.daemon.realtime import single_threaded_math

# before numpy loads (models.py imports it): the tests' closed loops run with one BLAS
# thread, as the shovel command's do (docs/daemon.md, "One BLAS thread")
single_threaded_math()
from shovel.planning.control.models import AxisModel, load_models  # noqa: E402


@pytest.fixture(scope="module")
def cfg() -> RigConfig:
    """The shipped rig configuration, ``config/rig.toml``."""
    return load_config()


@pytest.fixture(scope="module")
def models(cfg: RigConfig) -> dict[str, AxisModel]:
    """The axis models of ``cfg`` (its ``[models]`` file), for every axis of the rig."""
    return load_models(cfg.models_path, axes=list(cfg.axes))
