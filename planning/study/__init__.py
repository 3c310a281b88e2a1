"""The offline study (report ch. 7): the closed loop simulated, the report's grids run.

:func:`simulate` (:mod:`.sim`) runs plan + controller + simulated plant from start to goal;
:mod:`.study` holds the report's studies (reference methods, step size, horizons,
weights) and runs them in parallel; :mod:`.figures` draws the report's figures from the
results.
"""

from shovel.planning.study.sim import SimOptions, SimResult, simulate
from shovel.planning.study.study import run_studies

__all__ = ["SimOptions", "SimResult", "run_studies", "simulate"]
