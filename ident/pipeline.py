"""From a record to a model file: estimate (frf.py), fit (fit.py), discretize, write.

The steps ``shovel ident`` runs after the experiment (or on a saved record, so a fit can
be redone without the rig).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from shovel.config.settings import IdentSettings
from shovel.ident.fit import FittedModel, fit_frf
from shovel.ident.frf import FrequencyResponse, SineCheck, record_frf
from shovel.ident.record import Record
from shovel.planning.control.models import AxisModel, load_models, write_models

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig


@dataclass
class Identification:
    """The outcome of one identification: measurement, fit and the model at the step."""

    record: Record
    settings: IdentSettings
    frf: FrequencyResponse
    fit: FittedModel
    continuous: AxisModel
    discrete: AxisModel
    sines: SineCheck | None = None

    def coherent_band(self, threshold: float = 0.9) -> list[float] | None:
        """The widest contiguous band (Hz) inside ``settings.band`` where both
        coherences exceed ``threshold``, or None."""
        f, c = self.frf.f, self.frf.coherence
        m = (f >= self.settings.band[0]) & (f <= self.settings.band[1])
        f, good = f[m], c[m] > threshold
        if not np.any(good):
            return None
        edges = np.diff(np.r_[0, good.astype(int), 0])
        starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
        i = int(np.argmax(ends - starts))
        return [float(f[starts[i]]), float(f[ends[i]])]

    def compare(self, truth: AxisModel, band: tuple[float, float] = (0.5, 15.0),
                threshold: float = 0.9) -> dict:
        """Errors of the measured H against a known model where coherence > threshold
        (used on the loopback plant, whose model is known)."""
        m = self.frf.mask(band, threshold) & (self.frf.coherence > threshold)
        if not np.any(m):
            return {"bins": 0, "band": list(band), "coherence_above": threshold}
        ratio = self.frf.H[m] / truth.frequency_response(self.frf.f[m])
        db, deg = 20 * np.log10(np.abs(ratio)), np.degrees(np.angle(ratio))
        return {"band": list(band), "coherence_above": threshold, "bins": int(m.sum()),
                "f_max": float(self.frf.f[m].max()),
                "mag_db_max": float(np.max(np.abs(db))),
                "phase_deg_max": float(np.max(np.abs(deg))),
                "true_poles": [[float(p.real), float(p.imag)] for p in
                               sorted(truth.poles().astype(complex), key=abs)],
                "true_gain": truth.velocity_gain()}

    def to_json(self, step: float) -> dict:
        plan = self.record.meta.get("plan", {})
        out = {"ok": True, "axis": self.record.axis, "rate": self.record.rate,
               "experiment": {"ended": self.record.meta.get("ended"),
                              "driver": self.record.meta.get("driver"),
                              "samples": int(self.record.t.size), **plan},
               "frf": {"averages": self.frf.averages, "resolution": self.frf.resolution,
                       "bins": int(self.frf.f.size),
                       "coherence_above_0.9": self.coherent_band(0.9)},
               "model": self.fit.to_json(step)}
        if self.sines is not None:
            out["sine_check"] = self.sines.to_json()
        return out


def identify(record: Record, step: float, settings: IdentSettings | None = None,
             sines: Record | None = None) -> Identification:
    """Estimate and fit ``record``; the model is discretized at ``step`` (the MPC's).

    ``settings`` overrides the record's own (for the analysis keys: resolution, band,
    min_coherence, order, zeros, prune); ``sines`` is an optional sine-excited record.
    """
    from shovel.ident.frf import sine_check

    s = settings if settings is not None else record.settings
    frf = record_frf(record, s.resolution)
    fit = fit_frf(frf, record.axis, s.order, s.zeros, s.band, s.min_coherence, prune=s.prune)
    cont = fit.axis_model(source=f"shovel ident ({record.meta.get('driver', 'record')})")
    disc = cont.discretize(step)
    check = sine_check(sines) if sines is not None else None
    return Identification(record, s, frf, fit, cont, disc, check)


def write_model_file(path: str | Path, cfg: RigConfig, model: AxisModel,
                     header: str = "") -> Path:
    """Write ``model`` into the model file ``path`` (rt100.toml format).

    The other axes come from ``path`` if it exists, else from the rig's model file, so
    the result is a complete model set the MPC loads directly.
    """
    p = Path(path)
    base = p if p.exists() else cfg.models_path
    models = load_models(base) if Path(base).exists() else {}
    models = {**models, model.name: model}
    if p.exists():      # keep the history of the file's header comments
        old = []
        for line in p.read_text().splitlines():
            if not line.startswith("#"):
                break
            old.append(line[1:].strip())
        header = "\n".join([*old, header] if header else old)
    write_models(p, models, header=header)
    load_models(p)          # what was written must load
    return p
