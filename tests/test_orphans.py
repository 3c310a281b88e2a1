"""No process outlives the one that started it (docs/reliability.md, "Nothing left behind").

A SIGKILLed daemon cannot clean up: its planner process (a multiprocessing child, with the
resource tracker multiprocessing starts beside it) must notice by itself, even in the
middle of a long plan; and a daemon started by :class:`DaemonProcess` (tests, the demo,
the benchmarks) must stop, cleanly, when the process that started it is SIGKILLed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rig_watch import Recorder, log_records

from shovel.daemon.spawn import DaemonProcess

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

#: the bound on how long an orphan may live on (the watch checks every 0.2 s)
EXIT_WITHIN = 3.0


def children(pid: int) -> dict[int, str]:
    """The processes whose parent is ``pid``: {pid: command line}."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


def alive(pid: int) -> bool:
    """Running (a zombie waiting for a reaper has exited)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_gone(pids, timeout: float) -> list[int]:
    """The pids still alive after ``timeout`` seconds (polling)."""
    deadline = time.monotonic() + timeout
    left = [p for p in pids if alive(p)]
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = [p for p in left if alive(p)]
    return left


def maze(around: list[float]) -> dict:
    """A field of 1600 small blocks (planning a turning-limited route through it takes
    ~20 s), none of them on ``around``."""
    obstacles = []
    for i in range(40):
        for j in range(40):
            x, z = -29 + i * 1.45, 100 + j * 16
            if x - 1 <= around[0] <= x + 1.6 and z - 1 <= around[1] <= z + 7:
                continue
            obstacles.append({"min": [x, z], "max": [x + 0.6, z + 6]})
    return {"name": "maze", "bounds": [-30, 95, 30, 745], "obstacles": obstacles}


def test_sigkilled_daemon_leaves_no_planner_behind_even_mid_plan(tmp_path):
    d = DaemonProcess(tmp_path).start()
    try:
        kids = children(d.proc.pid)
        planner = [p for p, cmd in kids.items() if "spawn_main" in cmd]
        tracker = [p for p, cmd in kids.items() if "resource_tracker" in cmd]
        assert len(planner) == 1, kids
        with d.client() as c:
            here = Recorder(c).last()["plane"]
            c.session.get(c.keys.goal, lambda r: None, timeout=60,
                          payload=json.dumps({"target": [29.5, 740.0], "radius": 0.5,
                                              "field": maze(here),
                                              "replace_field": True}).encode())
            # the planner is at work: its CPU time grows
            ticks = int(Path(f"/proc/{planner[0]}/stat").read_text().rsplit(")", 1)[1]
                        .split()[11])
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                time.sleep(0.2)
                now = int(Path(f"/proc/{planner[0]}/stat").read_text().rsplit(")", 1)[1]
                          .split()[11])
                if now > ticks + 50:       # half a second of planning
                    break
            else:
                raise AssertionError("the planner never started on the maze")
            d.signal(signal.SIGKILL)
            d.wait(10)
    finally:
        d.kill()
    left = wait_gone(planner + tracker, EXIT_WITHIN)
    assert not left, f"still running {EXIT_WITHIN:g} s after the daemon's SIGKILL: " \
                     f"{ {p: children(os.getppid()).get(p) for p in left} }"


PARENT = """
import sys, time
from shovel.daemon.spawn import DaemonProcess
d = DaemonProcess(sys.argv[1]).start()
print(d.proc.pid, flush=True)
time.sleep(600)
"""


def test_a_daemon_stops_cleanly_when_the_process_that_started_it_is_killed(tmp_path):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path)],
                              stdout=subprocess.PIPE, text=True)
    try:
        daemon = int(parent.stdout.readline())
        assert alive(daemon)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        left = wait_gone([daemon], EXIT_WITHIN + 5)      # its clean stop takes a moment
    finally:
        if parent.poll() is None:
            parent.kill()
    if left:
        os.kill(daemon, signal.SIGKILL)
    assert not left, "the daemon outlived the process that started it"
    stderr = (tmp_path / "daemon-stderr.txt").read_text()
    assert "stopping (SIGTERM)" in stderr, stderr[-1500:]
    _, finalized = log_records(tmp_path, {"/state"})
    assert finalized == [True]                # a clean stop: outputs zero, log finalized
