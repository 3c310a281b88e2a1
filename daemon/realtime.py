"""Real-time scheduling for the loop thread, where privileges and configuration allow.

``SCHED_FIFO`` at a configured priority, ``mlockall`` (no page faults in the loop once
it runs), CPU affinity, and a 1 µs timer slack (Linux's default 50 µs slack would add
to every wake-up). Each is tried; whatever the kernel refuses is reported in one line
at start-up and the daemon runs on without it. ``sched_setscheduler``/``sched_setaffinity``
with pid 0 act on the calling thread only, so the daemon calls this from the loop thread
after its helper threads are started (they keep the normal policy).

Before any of that, :func:`single_threaded_math`, which the ``shovel`` command calls first
of all: numpy's and scipy's BLAS in one thread each.
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass, field

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK = 29
#: the thread-pool sizes of the BLAS and OpenMP libraries numpy and scipy may load
MATH_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass
class RealtimeReport:
    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def merge_helpers(self, helpers: RealtimeReport) -> None:
        """Add what was applied to (or refused for) the helper threads."""
        self.applied += [f"helpers {a}" for a in helpers.applied]
        self.refused += [f"helpers {r}" for r in helpers.refused]

    def line(self) -> str:
        if not self.refused:
            return "real-time: " + (", ".join(self.applied) or "not requested")
        return ("real-time: running without " + "; ".join(self.refused)
                + (" (have: " + ", ".join(self.applied) + ")" if self.applied else ""))


def single_threaded_math(environ: os._Environ | dict[str, str] = os.environ) -> list[str]:
    """One thread for the BLAS libraries, unless the environment already says how many;
    returns the variables set. Must run before numpy is imported: the libraries read
    these once, when they load (the ``shovel`` command calls it before anything else).

    Every matrix here is small (the QP's at most a few hundred rows), so a BLAS call
    never gains from a second thread, but numpy's and scipy's OpenBLAS each start a
    worker per extra core, hand it the larger products, and the worker then spins
    while calls keep coming. On the 2-core machine of the README, ``shovel study all
    --quick`` took 8.8–10.2 s with two-thread pools and 6.2–6.4 s with one, and in
    ``bench/mpc.py``'s back-to-back loop PIQP's solve lost 4–5 ms ticks to the spinner.
    The daemon's loop, which sleeps between cycles, measured the same either way
    (docs/daemon.md); under ``SCHED_FIFO`` it would otherwise have a worker of normal
    priority to wait on.
    """
    set_here = []
    for name in MATH_THREAD_VARIABLES:
        if name not in environ:
            environ[name] = "1"
            set_here.append(name)
    return set_here


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def apply_realtime(priority: int = 0, cpus: list[int] | None = None,
                   lock_memory: bool = False, timer_slack: bool = True) -> RealtimeReport:
    """Apply what is asked to the calling thread (priority 0: stay SCHED_OTHER);
    never raises."""
    rep = RealtimeReport()
    libc = _libc()
    if timer_slack and libc is not None and libc.prctl(_PR_SET_TIMERSLACK, 1000, 0, 0, 0) == 0:
        rep.applied.append("timer slack 1 us")
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            rep.applied.append(f"CPU {','.join(map(str, cpus))}")
        except (OSError, ValueError) as e:
            rep.refused.append(f"CPU affinity {cpus} ({e})")
    if lock_memory:
        if libc is None:
            rep.refused.append("mlockall (no libc)")
        elif libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            rep.applied.append("mlockall")
        else:
            rep.refused.append(f"mlockall ({os.strerror(ctypes.get_errno())})")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            rep.applied.append(f"SCHED_FIFO {priority}")
        except (OSError, AttributeError) as e:
            rep.refused.append(f"SCHED_FIFO {priority} ({getattr(e, 'strerror', e)})")
    return rep
