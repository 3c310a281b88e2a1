"""What every benchmark prints about the machine it ran on, and the one set-up every
benchmark shares with the ``shovel`` command: imported before numpy (``import _machine``
sorts first among the third-party imports), it keeps the BLAS libraries to one thread, as
the command does (:func:`shovel.daemon.realtime.single_threaded_math`), so a benchmark
measures what the daemon runs."""

from __future__ import annotations

import platform
from pathlib import Path

from shovel.daemon.realtime import single_threaded_math

single_threaded_math()


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (or what ``platform`` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "?"
