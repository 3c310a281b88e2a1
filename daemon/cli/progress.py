"""Say what a command is doing once it has taken more than a moment.

``with saying("simulating narrow-passage"):`` prints ``shovel sim: simulating
narrow-passage ...`` on stderr if the block is still running after ``after`` seconds (and
``... done in 12.3 s`` when it ends), and nothing if it ends sooner — so a command that
fails on its input at once still says one line, its error (docs/reference.md).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def saying(prog: str, what: str, after: float = 2.0) -> Iterator[None]:
    """Announce ``what`` on stderr if the block outlasts ``after`` seconds."""
    t0 = time.monotonic()
    said = threading.Event()

    def announce() -> None:
        said.set()
        print(f"{prog}: {what} ...", file=sys.stderr, flush=True)

    timer = threading.Timer(after, announce)
    timer.daemon = True
    timer.start()
    ok = False
    try:
        yield
        ok = True
    finally:
        timer.cancel()
        timer.join()
        if said.is_set() and ok:
            print(f"{prog}: {what}: done in {time.monotonic() - t0:.1f} s", file=sys.stderr,
                  flush=True)
