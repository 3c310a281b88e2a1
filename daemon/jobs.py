"""The daemon's side of the driver's procedures (homing, jogging) and of where they leave
the rig: the bus requests' parsing, the loop's step for a back end, and the entry into the
field of a rig that homing left outside it.

The procedures themselves run in the driver (``Driver.home``, ``Driver.jog``), one step a
cycle on the loop's thread (:func:`shovel.daemon.requests.job_phase`); docs/daemon.md and
docs/drivers.md describe the whole flow.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np

from shovel.config.errors import InvalidGoal
from shovel.config.rig import RigConfig


def parse_job_request(obj: dict, cfg: RigConfig, driver: Any) -> dict:
    """The loop request's arguments for a bus ``cmd`` ``home`` or ``jog``.

    ``{"cmd": "home"}``; ``{"cmd": "jog", "axis": A, "distance": D, "seconds": S}`` with
    ``D`` in the axis's engineering units (signed, turned into counts here) and ``S``
    optional (default: the driver's ``jog_max_time_s``). Raises :class:`InvalidGoal` with
    the reason for a malformed request (the driver checks the limits and the travel).
    """
    kind = obj["cmd"]
    allowed = {"cmd"} if kind == "home" else {"cmd", "axis", "distance", "seconds"}
    extra = sorted(str(k)[:40] for k in obj if k not in allowed)
    if extra:
        raise InvalidGoal(f"unknown key(s) {', '.join(extra)} for {kind}; allowed: "
                          f"{', '.join(sorted(allowed))}")
    if kind == "home":
        return {}
    axis, distance = obj.get("axis"), obj.get("distance")
    if not isinstance(axis, str) or axis not in driver.axes:
        raise InvalidGoal(f"jog needs axis: one of {', '.join(driver.axes)}")
    if isinstance(distance, bool) or not isinstance(distance, int | float) or \
            not math.isfinite(distance) or distance == 0:
        raise InvalidGoal(f"jog needs distance: a finite non-zero number of "
                          f"{cfg.axes[axis].units}")
    limit = getattr(getattr(driver, "safety", None), "jog_max_time_s", 10.0)
    seconds = obj.get("seconds", limit)
    if isinstance(seconds, bool) or not isinstance(seconds, int | float) or \
            not math.isfinite(seconds) or seconds <= 0:
        raise InvalidGoal("jog seconds must be a positive number")
    counts = round(float(distance) / cfg.axes[axis].units_per_count)
    if counts == 0:
        raise InvalidGoal(f"a jog of {distance:g} {cfg.axes[axis].units} is less than a count")
    return {"axis": axis, "counts": int(counts), "seconds": float(seconds)}


def rig_for_driver(cfg: RigConfig, driver: Any) -> RigConfig:
    """The rig as ``driver`` runs it: a back end with a ``step`` of its own (the serial
    line cannot carry ``[rig] step``; ``[driver.serial] step``) sets the loop's and the
    MPC's step."""
    step = getattr(driver, "step", None)
    if isinstance(step, float) and step > 0 and step != cfg.step:
        return replace(cfg, step=step)
    return cfg


def entry_field(field: Any, start: Any, travel: np.ndarray) -> Any:
    """The field a goal is planned on when the rig starts outside its bounds (where
    homing leaves it): the bounds grown to take the start in, the obstacles unchanged.

    The route then enters the field around its obstacles, planned and followed like any
    other; what lies outside the field's bounds is taken as clear — as homing itself
    takes the whole travel to be, sweeping every axis end to end. A start beyond the
    axes' travel (``[[lo...], [hi...]]``, field units) is left to the planner to refuse.
    """
    if field.bounds is None:
        return field
    p = np.asarray(start, dtype=float)
    lo, hi = field.bounds
    if np.all((p >= lo) & (p <= hi)) or np.any((p < travel[0]) | (p > travel[1])):
        return field
    return replace(field, bounds=np.stack([np.minimum(lo, p), np.maximum(hi, p)]))
