"""Faults of the daemon's I/O: a Zenoh peer that disappears and returns, the log disk full.

Real daemons on the loopback rig; a real Zenoh router in a child process; the full disk
is a file-size limit on the daemon (``RLIMIT_FSIZE``: writes past it fail with EFBIG, as
a full disk fails with ENOSPC), so no privileges are needed.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from rig_watch import (
    MID_TRAVEL,
    UNRELATED_MISSES,
    Recorder,
    assert_every_cycle,
    log_parts,
    log_records,
    rig_file,
    start_move,
    zero_outputs,
)

from shovel.config.rig import load_config
from shovel.daemon.bus import BusClient
from shovel.daemon.logger import read_log
from shovel.daemon.spawn import DaemonProcess, free_endpoint

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

STEP = load_config().step
RATE_FLOOR = 0.75 / STEP

ROUTER = textwrap.dedent("""
    import json, sys, time, zenoh
    c = zenoh.Config()
    c.insert_json5("mode", '"router"')
    c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    s = zenoh.open(c)
    print("up", flush=True)
    time.sleep(120)
""")

CLIENT = textwrap.dedent("""
    import json, sys, zenoh
    from shovel.daemon.bus import BusClient
    c = BusClient("rt100", [sys.argv[1]])
    c.subscribe("state", lambda s: None)
    print("up", flush=True)
    while True:   # goals (planned before they are answered) and commands, until killed
        c.session.get("shovel/rt100/goal", payload=json.dumps({"target": [1, 1]}), timeout=5)
        c.session.get("shovel/rt100/cmd", payload=b'{"cmd": "hold"}', timeout=5)
""")


def child(code: str, *args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, text=True)
    assert p.stdout.readline().strip() == "up"
    return p


def stop(p: subprocess.Popen) -> None:
    p.kill()
    p.wait(10)


def missed_slots_between(log_dir, t0_ns: int, t1_ns: int) -> tuple[int, int]:
    """(cycles logged, slots missed) in the wall-clock window [t0, t1]."""
    msgs, _ = log_records(log_dir, {"/timing"})
    w = [m.data for m in msgs if t0_ns <= m.log_time <= t1_ns]
    return len(w), w[-1]["missed"] - w[0]["missed"]


def test_client_killed_mid_request_and_back(tmp_path):
    with DaemonProcess(tmp_path) as d, d.client() as c:
        rec = Recorder(c)
        rec.during(1.0)
        t0 = time.time_ns()
        for _ in range(3):  # a client that vanishes mid-query, three times over
            p = child(CLIENT, d.endpoint)
            time.sleep(0.3)
            p.send_signal(signal.SIGKILL)
            p.wait(10)
        states = rec.during(1.0)
        assert len(states) >= RATE_FLOOR
        with BusClient("rt100", [d.endpoint]) as again:   # a new client is served at once
            assert again.query("cmd", {"cmd": "hold"}, timeout=5)["accepted"]
        t1 = time.time_ns()
        assert d.terminate() == 0
    n, missed = missed_slots_between(tmp_path, t0, t1)
    assert n > 1.0 / STEP and missed <= UNRELATED_MISSES


def test_router_disappears_and_returns(tmp_path):
    """The daemon reaches its watchers through a router (``[bus] connect``): the router
    dies and comes back; the loop never notices, the watchers get the state again."""
    router_ep = free_endpoint()
    cfg = rig_file(tmp_path, connect=json.dumps([router_ep]))
    router = child(ROUTER, router_ep)
    try:
        with DaemonProcess(tmp_path / "logs", config=cfg) as d, \
                BusClient("rt100", [router_ep]) as via_router, d.client() as direct:
            far = Recorder(via_router)
            near = Recorder(direct)
            far.during(1.0)
            assert len(far.during(0.5)) > 5                   # through the router
            t0 = time.time_ns()
            stop(router)
            assert len(near.during(1.5)) >= 1.5 * RATE_FLOOR  # the loop goes on
            router = child(ROUTER, router_ep)
            far.wait(lambda s: True, timeout=15, what="state through the new router")
            assert len(far.during(1.0)) >= RATE_FLOOR
            assert via_router.query("cmd", {"cmd": "hold"}, timeout=5)["accepted"]
            t1 = time.time_ns()
            assert d.terminate() == 0
    finally:
        stop(router)
    n, missed = missed_slots_between(tmp_path / "logs", t0, t1)
    assert n > 2.0 / STEP and missed <= UNRELATED_MISSES


class LimitedDaemon(DaemonProcess):
    """The daemon under a file-size limit: its log fills up like a full disk."""

    def __init__(self, *args, fsize: int, **kw) -> None:
        super().__init__(*args, **kw)
        self.fsize = fsize

    def command(self) -> list[str]:
        wrap = ("import os, resource, sys; n = int(sys.argv[1]); "
                "resource.setrlimit(resource.RLIMIT_FSIZE, (n, n)); "
                "os.execv(sys.executable, [sys.executable] + sys.argv[2:])")
        return [sys.executable, "-c", wrap, str(self.fsize)] + super().command()[1:]


def test_log_disk_full_mid_move(tmp_path):
    cfg = rig_file(tmp_path, compression='"none"', chunk_kb="8", flush_interval="0.1")
    d = LimitedDaemon(tmp_path / "logs", config=cfg, fsize=192 * 1024, args=MID_TRAVEL).start()
    try:
        with d.client() as c:
            rec = Recorder(c)
            start_move(c, rec)
            s = rec.wait(lambda s: s["mode"] == "fault", 30, "log_failed fault")
            assert s["fault"] == "log_failed" and zero_outputs(s)
            f = rec.wait_fault("log_failed")
            assert "File too large" in f["message"]
            after = rec.during(1.0)                          # the loop keeps its rate
            assert len(after) >= RATE_FLOOR
            assert all(x["mode"] == "fault" and zero_outputs(x) for x in after)
            r = c.query("cmd", {"cmd": "reset"})             # a new file: back in business
            assert r["accepted"], r
            rec.wait(lambda s: s["mode"] == "idle", 3)
            rec.during(0.5)
        assert d.terminate() == 0
    finally:
        d.kill()
    loop_cycles = int(re.search(r"stopping \(SIGTERM\): .*cycles=(\d+)", d.stderr()).group(1))
    parts = log_parts(tmp_path / "logs")
    assert len(parts) == 2
    full, fresh = (read_log(p, {"/state", "/log"}) for p in parts)
    assert not full.finalized and fresh.finalized  # cut off where the disk filled; new part
    c0 = [m.data["cycle"] for m in full.messages if m.topic == "/state"]
    c1 = [m.data["cycle"] for m in fresh.messages if m.topic == "/state"]
    assert_every_cycle(c0)                         # readable, whole, up to there
    assert_every_cycle(c1, c1[0])
    assert c1[-1] == loop_cycles - 1               # ... and on to the loop's last cycle
    reopened = next(m.data for m in fresh.messages
                    if m.topic == "/log" and m.data.get("event") == "reopened")
    assert reopened["lost"] >= c1[0] - c0[-1] - 1  # every cycle in the gap is accounted
