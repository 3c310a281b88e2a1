"""The closed-loop 3-point frequency-response experiment (report §3, fig. 3.1).

::

         r    e  +-----+     w      u   +-----+   y
        ---->o-->|  C  |---->o-------->|  H  |----+---->
             ^-  +-----+    +          +-----+    |
             |                                    |
             +------------------------------------+

A stabilizing PD/PID controller ``C`` closes the loop around the axis ``H`` (it has an
integrator, so an open-loop experiment would drift into an end-stop); a sine reference
``r`` keeps the axis moving (against stick-slip); band-limited white noise ``w``, shaped
by a second-order low-pass (20 Hz in the report), is added between ``C`` and ``H``. The
three signals ``w``, ``u = C e + w`` and ``y`` (with ``e = r - y``) give the sensitivity
``S = T(w→u)`` and the process sensitivity ``PS = T(w→y)``, whose ratio is ``H``
(:mod:`shovel.ident.frf`).

The experiment runs at its own rate (default 1 kHz; the MPC's 0.03 s step cannot see
20 Hz) through the :class:`~shovel.drivers.base.Driver` interface. It is planned in full
before anything moves (:func:`~shovel.ident.plan.plan_experiment`): the reference and
the noise are open-loop signals, so the excursion they cause can be predicted on the
prior model and the experiment refused if it could reach an end-stop. While it runs, a
guard band stops it (outputs zeroed) should the axis get closer to an end-stop than
planned, and any driver fault stops it likewise; what was recorded until then is kept.

By job: the settings (:mod:`shovel.config.settings`), the excitation signals
(:mod:`shovel.ident.excitation`), the controller ``C`` (:mod:`shovel.ident.pid`), the plan
(:mod:`shovel.ident.plan`) and the record (:mod:`shovel.ident.record`) never sleep, print
or touch I/O; this module's :func:`run_experiment` is the thin loop around a driver.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from shovel.config.errors import IdentAborted, IdentRefused
from shovel.ident.pid import PIDController
from shovel.ident.plan import ExperimentPlan, plan_experiment
from shovel.ident.record import Record

if TYPE_CHECKING:
    from shovel.config.rig import RigConfig
    from shovel.config.settings import IdentSettings
    from shovel.drivers.base import Driver
    from shovel.planning.control.models import AxisModel

#: wall clock: the share of samples that may be more than a period late, and the
#: longest the loop may stall (the controller holds its output meanwhile; at least five
#: periods)
LATE_FRACTION = 0.01
MAX_STALL = 0.05

ProgressFn = Callable[[int, int], None]


def run_experiment(driver: Driver, cfg: RigConfig, axis: str, settings: IdentSettings,
                   model: AxisModel | None = None,
                   progress: ProgressFn | None = None) -> Record:
    """Run the experiment on an open ``driver`` and return its :class:`Record`.

    The plan (:func:`plan_experiment`) is made from the first reading and refuses
    before any command is written. Each sample: read the encoders, ``e = r - y``,
    ``u = C e + w``, write ``u`` (0 to the other axes), then wait for the next sample —
    on a stepped clock (``driver.stepped``: the loopback driver with ``clock="stepped"``)
    by advancing the simulation (``driver.advance``), otherwise by sleeping to the next
    deadline of a fixed grid (a late sample is caught up); more than
    :data:`LATE_FRACTION` of the samples late, or one stall longer than
    :data:`MAX_STALL` (or five periods), aborts the run: the rate is not sustained.
    That, a driver fault or leaving the guard band stops the run with the outputs zeroed
    and raises :class:`IdentAborted` carrying the partial record.
    """
    from shovel.config.errors import DriverFault

    if axis not in cfg.axes:
        raise IdentRefused(f"unknown axis {axis!r} (axes: {', '.join(cfg.axes)})")
    if axis not in driver.axes:
        raise IdentRefused(f"the driver has no axis {axis!r} (has {', '.join(driver.axes)})")
    min_step = float(driver.min_step())
    try:
        first = driver.read()
    except DriverFault as e:
        raise IdentRefused(f"cannot read {axis} before the experiment: {e.code}: "
                           f"{e.message}") from None
    plan = plan_experiment(cfg, axis, float(first.counts[axis]), settings, model, min_step)
    return run_plan(driver, plan, progress)


def run_plan(driver: Driver, plan: ExperimentPlan,
             progress: ProgressFn | None = None) -> Record:
    """The loop of :func:`run_experiment` for a plan already made (see there)."""
    from shovel.config.errors import DriverFault

    s, axis, n = plan.settings, plan.axis, plan.steps
    dt = 1.0 / plan.rate
    ctrl = PIDController(s.gains_for(axis), dt)
    others = {a: 0.0 for a in driver.axes if a != axis}
    stepped = driver.stepped
    t_arr, u_arr, y_arr = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    lo, hi = plan.guard
    every = max(1, n // 200)
    late_allowed = max(3, int(LATE_FRACTION * n))
    stall_limit = max(MAX_STALL, 5 * dt)
    late = 0
    worst = 0.0
    k = 0
    ended = "completed"
    error: IdentAborted | None = None
    t0 = None
    t_start = time.perf_counter()
    try:
        for k in range(n):
            reading = driver.read()
            if t0 is None:
                t0 = reading.t
            y = float(reading.counts[axis])
            t_arr[k], y_arr[k] = reading.t - t0, y
            if not lo <= y <= hi:
                ended = "guard"
                raise IdentAborted(f"{axis} at {y:g} counts left the guard band "
                                   f"{lo:g} .. {hi:g}; stopped with outputs zeroed")
            uc = ctrl.step(plan.r[k] - y) + plan.w[k]
            uk = min(1.0, max(-1.0, uc))
            applied = driver.write({axis: uk, **others})
            u_arr[k] = applied[axis]
            if stepped:
                driver.advance(dt)
            else:
                # a fixed grid: a late sample is caught up, never dropped, so sample k
                # stays at k dt on average (a re-anchored grid would drift in phase)
                deadline = t_start + (k + 1) * dt
                now = time.perf_counter()
                if now < deadline:
                    time.sleep(deadline - now)
                elif now - deadline > dt:
                    late += 1
                    worst = max(worst, now - deadline)
                    if now - deadline > stall_limit:
                        ended = "rate"
                        raise IdentAborted(f"the loop stalled for {(now - deadline) * 1e3:.0f} "
                                           f"ms (limit {stall_limit * 1e3:g} ms)")
                    if late > late_allowed:
                        ended = "rate"
                        raise IdentAborted(f"{late} samples more than a period late (limit "
                                           f"{late_allowed}); {plan.rate:g} Hz is not "
                                           f"sustained on this machine and driver")
            if progress is not None and (k % every == 0):
                progress(k, n)
        k = n
    except DriverFault as e:
        ended = "fault"
        error = IdentAborted(f"driver fault at sample {k} ({k * dt:.2f} s): {e.code}: "
                             f"{e.message}; outputs zeroed")
    except IdentAborted as e:
        error = e
    except BaseException:
        ended = "interrupted"
        _safe_stop(driver)
        raise
    finally:
        _safe_stop(driver)
    if progress is not None:
        progress(k, n)
    done = k
    rec = Record(axis=axis, rate=plan.rate, t=t_arr[:done], r=plan.r[:done].copy(),
                 w=plan.w[:done].copy(), u=u_arr[:done], e=plan.r[:done] - y_arr[:done],
                 y=y_arr[:done], phase=plan.phase[:done].copy(),
                 meta={"settings": s.to_json(), "plan": plan.to_json(), "ended": ended,
                       "samples": done, "late": late, "worst_late_s": worst,
                       "stepped": stepped,
                       "driver": driver.kind})
    if error is not None:
        error.record = rec
        raise error
    return rec


def _safe_stop(driver: Driver) -> None:
    try:
        driver.stop()
    except Exception:  # noqa: BLE001 - the stop is best effort once a fault has happened
        pass
