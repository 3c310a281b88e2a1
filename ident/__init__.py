"""System identification (report ch. 3): the closed-loop 3-point frequency-response
measurement (:mod:`.experiment`, with its settings :mod:`.settings`, excitation signals
:mod:`.excitation`, controller :mod:`.pid`, plan :mod:`.plan` and record :mod:`.record`),
spectral estimates of S and PS (:mod:`.frf`), model fitting (:mod:`.fit`), the whole job
(:mod:`.pipeline`) and Bode plots (:mod:`.plot`)."""

from shovel.ident.experiment import run_experiment
from shovel.ident.fit import FittedModel, fit_frf
from shovel.ident.frf import FrequencyResponse, record_frf
from shovel.ident.pipeline import identify
from shovel.ident.plan import plan_experiment
from shovel.ident.record import Record

__all__ = ["FittedModel", "FrequencyResponse", "Record", "fit_frf", "identify",
           "plan_experiment", "record_frf", "run_experiment"]
