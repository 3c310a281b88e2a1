"""Following the coarse route (report App. D, §5, §6, §7.1), one pure step at a time.

:class:`PlaneController` is the daemon's "update" phase: an estimator per axis
(:mod:`.estimator`) on a reduced model (:mod:`.reduction`, :mod:`.models`), references
along the route (:mod:`.reference`, §7.1), obstacle corridors (:mod:`.corridor`) and the
QP solved by PIQP (:mod:`.mpc`, §5). :class:`LoopbackPlant` (:mod:`.plant`) simulates the
App. D models for the loopback driver and the simulator.
"""

from shovel.planning.control.controller import ControlStep, PlaneController
from shovel.planning.control.models import AxisModel, load_models
from shovel.planning.control.mpc import PlaneMPC
from shovel.planning.control.plant import LoopbackPlant
from shovel.planning.control.reference import reference_points

__all__ = ["AxisModel", "ControlStep", "LoopbackPlant", "PlaneController",
           "PlaneMPC", "load_models", "reference_points"]
