"""The record of one run of the experiment: every sample, saved as ``.npz`` (report §3)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shovel.config.errors import InvalidRecord
from shovel.config.settings import IdentSettings
from shovel.ident.plan import MEASURE


@dataclass
class Record:
    """Everything measured in one run (all samples), saved as ``.npz``.

    ``t`` is the reading time from the start (s); ``r``, ``e``, ``y`` are counts;
    ``w`` the injected noise and ``u`` the input actually applied (after the driver's
    clamp), both normalized. ``meta`` holds the settings, the plan and how the run ended.
    """

    axis: str
    rate: float
    t: np.ndarray
    r: np.ndarray
    w: np.ndarray
    u: np.ndarray
    e: np.ndarray
    y: np.ndarray
    phase: np.ndarray
    meta: dict

    SIGNALS = ("t", "r", "w", "u", "e", "y", "phase")

    @property
    def settings(self) -> IdentSettings:
        return IdentSettings.from_json(self.meta.get("settings", {}))

    def measured(self) -> dict[str, np.ndarray]:
        """The signals of the measurement phase (the part the estimate uses)."""
        m = self.phase == MEASURE
        return {k: getattr(self, k)[m] for k in ("t", "r", "w", "u", "e", "y")}

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        arrays = {k: np.asarray(getattr(self, k)) for k in self.SIGNALS}
        np.savez_compressed(p, axis=np.array(self.axis), rate=np.array(self.rate),
                            meta=np.array(json.dumps(_jsonable(self.meta))), **arrays)
        # numpy appends .npz when the name lacks it
        return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> Record:
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                missing = [k for k in (*cls.SIGNALS, "axis", "rate", "meta") if k not in z]
                if missing:
                    raise InvalidRecord(f"{p}: not an ident record (missing "
                                        f"{', '.join(missing)})")
                arrays = {k: np.asarray(z[k]) for k in cls.SIGNALS}
                axis, rate, meta = str(z["axis"]), float(z["rate"]), json.loads(str(z["meta"]))
        except FileNotFoundError:
            raise InvalidRecord(f"{p}: no such record") from None
        except InvalidRecord:
            raise
        except (OSError, ValueError, json.JSONDecodeError) as e:
            raise InvalidRecord(f"{p}: cannot read the record: {e}") from None
        n = arrays["t"].size
        if any(a.ndim != 1 or a.size != n for a in arrays.values()):
            raise InvalidRecord(f"{p}: signals of different lengths")
        if not (math.isfinite(rate) and rate > 0):
            raise InvalidRecord(f"{p}: rate must be > 0")
        if not isinstance(meta, dict):
            raise InvalidRecord(f"{p}: meta must be an object")
        for k in ("w", "u", "y"):
            if not np.all(np.isfinite(arrays[k])):
                raise InvalidRecord(f"{p}: {k} holds non-finite samples")
        return cls(axis=axis, rate=rate, meta=meta, **arrays)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v
