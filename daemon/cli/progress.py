"""Say what a command is doing once it has taken more than a moment.

``with saying("shovel sim", "simulating narrow-passage"):`` prints ``shovel sim:
simulating narrow-passage ...`` on stderr if the block is still running after ``after``
seconds (and ``... done in 12.3 s`` when it ends), and nothing if it ends sooner — so a
command that fails on its input at once still says one line, its error (docs/reference.md).

The block may also report how far it is: ``with saying(...) as progress:`` gives a
:class:`Progress`, a ``progress(phase, fraction)`` callable (the planner's ``progress=``).
Once the block has outlasted ``after``, it draws a bar on a terminal (``\\r``, one line
redrawn) and, off a terminal (a log, a pipe), prints a line per phase and per tenth done.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TextIO

#: Width of the terminal bar in characters.
BAR = 30


class Progress:
    """``progress(phase, fraction)``: shown on ``stream`` once ``after`` seconds have passed
    since ``t0`` (the announcement comes first); a bar on a terminal, lines otherwise."""

    def __init__(self, prog: str, what: str, after: float, stream: TextIO | None = None,
                 t0: float | None = None) -> None:
        self.prog, self.what, self.after = prog, what, after
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.monotonic() if t0 is None else t0
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.said = False
        self._lock = threading.Lock()
        self._phase: str | None = None
        self._tenth = -1
        self._bar_open = False

    def announce(self) -> None:
        """Say what the block does (once)."""
        with self._lock:
            self._announce()

    def _announce(self) -> None:
        if not self.said:
            self.said = True
            self.stream.write(f"{self.prog}: {self.what} ...\n")
            self.stream.flush()

    def __call__(self, phase: str, fraction: float) -> None:
        elapsed = time.monotonic() - self.t0
        if elapsed < self.after:
            return
        fraction = min(1.0, max(0.0, float(fraction)))
        with self._lock:
            self._announce()
            if self.tty:
                filled = int(fraction * BAR)
                self.stream.write(f"\r{self.prog}: {phase} [{'#' * filled}"
                                  f"{'.' * (BAR - filled)}] {100 * fraction:3.0f} % "
                                  f"{elapsed:5.1f} s\033[K")
                self._bar_open = True
            else:
                tenth = int(fraction * 10)
                if phase == self._phase and tenth == self._tenth:
                    return
                self.stream.write(f"{self.prog}: {phase}: {100 * fraction:.0f} % "
                                  f"({elapsed:.1f} s)\n")
                self._tenth = tenth
            self._phase = phase
            self.stream.flush()

    def finish(self, ok: bool) -> None:
        """End the bar's line; say how long it took (when it said anything)."""
        with self._lock:
            if self._bar_open:
                self.stream.write("\n")
                self._bar_open = False
            if self.said and ok:
                self.stream.write(f"{self.prog}: {self.what}: done in "
                                  f"{time.monotonic() - self.t0:.1f} s\n")
            self.stream.flush()


@contextmanager
def saying(prog: str, what: str, after: float = 2.0,
           stream: TextIO | None = None) -> Iterator[Progress]:
    """Announce ``what`` on stderr if the block outlasts ``after`` seconds; the block may
    report its progress through the :class:`Progress` it is given."""
    progress = Progress(prog, what, after, stream)
    timer = threading.Timer(after, progress.announce)
    timer.daemon = True
    timer.start()
    ok = False
    try:
        yield progress
        ok = True
    finally:
        timer.cancel()
        timer.join()
        progress.finish(ok)
