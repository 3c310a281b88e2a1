"""A fleet in a test: ``shovel router`` and rigs in subprocesses, the ``shovel`` commands
run as a user runs them, and ``shovel watch --all --json`` followed line by line."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from rig_watch import FIELD

from shovel.daemon.spawn import DaemonProcess


def shovel(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``shovel ARGS`` in a subprocess (stdout, stderr as text)."""
    return subprocess.run([sys.executable, "-m", "shovel.daemon", *args], text=True,
                          capture_output=True, timeout=timeout, stdin=subprocess.DEVNULL)


def field_file(folder: Path) -> Path:
    """The test field (rig_watch.FIELD) as a JSON file for ``shovel goal --field``."""
    p = folder / "fleet-field.json"
    p.write_text(json.dumps(FIELD))
    return p


def start_all(daemons: list[DaemonProcess], timeout: float = 120.0) -> None:
    """Start the daemons at once (each waits for its own liveliness token)."""
    with ThreadPoolExecutor(len(daemons)) as ex:
        for f in [ex.submit(d.start, timeout) for d in daemons]:
            f.result()


class WatchAll:
    """``shovel watch --all --json`` running; every table it prints, with its arrival."""

    def __init__(self, connect: str, *extra: str, rate: float = 20.0) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "shovel.daemon", "watch", "--all", "--json", "--rate",
             str(rate), "--timeout", "60", "--connect", connect, *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
            text=True)
        self.cond = threading.Condition()
        self.tables: list[tuple[float, dict]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for text in self.proc.stdout:
            try:
                table = json.loads(text)["rigs"]
            except (ValueError, KeyError):
                continue
            with self.cond:
                self.tables.append((time.monotonic(), table))
                self.cond.notify_all()

    def wait(self, pred: Callable[[dict], bool], timeout: float, after: float | None = None,
             what: str = "a table") -> tuple[float, dict]:
        """The first table (printed after ``after``, a monotonic time) with ``pred``."""
        deadline = time.monotonic() + timeout
        i = 0
        with self.cond:
            while True:
                while i < len(self.tables):
                    t, table = self.tables[i]
                    i += 1
                    if (after is None or t >= after) and pred(table):
                        return t, table
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    last = self.tables[-1][1] if self.tables else None
                    err = self.proc.stderr.read() if self.proc.poll() is not None else ""
                    raise AssertionError(f"no {what} within {timeout:g} s; last: {last} {err}")
                self.cond.wait(min(left, 0.5))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
