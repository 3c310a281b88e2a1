"""System identification (report ch. 3): the closed-loop 3-point frequency-response
measurement (:mod:`.experiment`), spectral estimates of S and PS (:mod:`.frf`), model
fitting (:mod:`.fit`), the whole job (:mod:`.pipeline`) and Bode plots (:mod:`.plot`)."""

from shovel.ident.experiment import Record, plan_experiment, run_experiment
from shovel.ident.fit import FittedModel, fit_frf
from shovel.ident.frf import FrequencyResponse, record_frf
from shovel.ident.pipeline import identify

__all__ = ["FittedModel", "FrequencyResponse", "Record", "fit_frf", "identify",
           "plan_experiment", "record_frf", "run_experiment"]
