"""The flight recorder under pressure: refused requests, a flood, a stalled writer, a kill.

What must hold (docs/reliability.md, "The log under pressure"): a refused request is logged
as a digest (size, SHA-256, first bytes) and at most ``[log] refused_per_s`` a second, the
rest counted; the logger's queue is bounded in bytes and a request's records can fill only
half of it; the writer's lag is measured, published in the state and a ``log_failed`` fault
past ``[log] max_lag``; a closed file says what it dropped; and under a flood of refused
goals (20 a second of 250 kB) every cycle is in the file, and a SIGKILL loses at most
2 × ``flush_interval``.
"""

from __future__ import annotations

import json
import math
import random
import re
import signal
import threading
import time

import pytest
from rig_watch import UNRELATED_MISSES, Recorder, assert_every_cycle, log_records
from test_log_recover import standard_readers
from test_loop import PointController

from shovel.config.rig import load_config
from shovel.daemon.cli import main
from shovel.daemon.jsonio import encode
from shovel.daemon.lifecycle import Lifecycle, Mode
from shovel.daemon.logger import McapLogger, RateLimit, read_log, request_digest
from shovel.daemon.loop import ControlLoop
from shovel.daemon.spawn import DaemonProcess
from shovel.drivers.loopback import LoopbackDriver

CFG = load_config()
STEP = CFG.step


def refused_goal_payload(seed: int = 1, n: int = 12_500) -> bytes:
    """A goal that decodes (250 kB of random numbers under an unknown key) and is refused:
    costly to encode in full and incompressible, the worst case for the log."""
    rng = random.Random(seed)
    return json.dumps({"target": [1.0, 2.0], "pad": [rng.random() for _ in range(n)]}).encode()


# -- the parts -------------------------------------------------------------------------------

def test_rate_limit_is_a_token_bucket():
    t = [0.0]
    r = RateLimit(2.0, 5.0, clock=lambda: t[0])
    assert sum(r.allow() for _ in range(20)) == 5            # the burst, then nothing
    t[0] = 1.0
    assert sum(r.allow() for _ in range(20)) == 2            # the rate a second
    t[0] = 100.0
    assert sum(r.allow() for _ in range(20)) == 5            # never more than the burst


def test_refused_requests_are_digests_at_a_bounded_rate(tmp_path):
    payload = refused_goal_payload()
    request = json.loads(payload)   # once: 100 decodes took > 1 s under load, and the
    log = McapLogger(tmp_path, refused_per_s=2.0)    # bucket grew tokens meanwhile
    log.start()
    for i in range(100):
        log.log_request("/goal", {"id": i, "event": "rejected", "accepted": False,
                                  "error": "invalid_goal", "reason": "unknown key 'pad'" * 100,
                                  "request": request}, payload)
    log.log_request("/goal", {"id": 100, "event": "accepted", "accepted": True,
                              "request": {"target": [1, 2]}}, b'{"target": [1, 2]}')
    log.close()
    msgs = read_log(log.path).messages
    goals = [m.data for m in msgs if m.topic == "/goal"]
    refused = [g for g in goals if not g["accepted"]]
    assert 1 <= len(refused) <= 10 + 1          # the burst (5 × rate), one more if a token grew
    digest = request_digest(payload)
    assert digest["bytes"] == len(payload) and len(digest["sha256"]) == 64
    for g in refused:
        assert g["request"] == digest           # not the request: what identifies it
        assert len(json.dumps(g)) < 1200 and g["reason"].endswith("characters)")
    assert goals[-1] == {"id": 100, "event": "accepted", "accepted": True,
                         "request": {"target": [1, 2]}}          # an accepted one, whole
    closed = msgs[-1].data
    assert closed["event"] == "closed"
    n = closed["refused"]
    assert n["logged"] == len(refused) and n["logged"] + n["suppressed"] == 100
    assert n["suppressed_bytes"] == n["suppressed"] * len(payload)
    assert log.path.stat().st_size < 40_000     # not 100 × 250 kB


def test_the_queue_is_bounded_in_bytes_and_requests_never_crowd_out_cycles(tmp_path):
    """Nothing is written until start(): the queue alone decides what is kept."""
    log = McapLogger(tmp_path, queue_bytes=64 * 1024)
    plan = {"id": 1, "waypoints": [[float(i), 2.0] for i in range(400)]}
    size = len(encode(plan))
    kept_plans = sum(log.log("/plan", plan) for _ in range(20))
    assert kept_plans == 32 * 1024 // size < 20                   # half the queue at most
    state = {"cycle": 0, "pad": "x" * 1000}
    kept_states = 0
    while log.log("/state", {**state, "cycle": kept_states}):
        kept_states += 1
    assert log.queued_bytes <= 64 * 1024                           # the other half is theirs
    assert kept_states >= (64 * 1024 - kept_plans * size) // 1030
    assert log.stats.dropped_topics == {"/plan": 20 - kept_plans, "/state": 1}
    log.start()
    log.close()
    msgs = read_log(log.path).messages
    assert [m.data["cycle"] for m in msgs if m.topic == "/state"] == list(range(kept_states))
    drops = [m.data for m in msgs if m.topic == "/log" and m.data["event"] == "dropped"]
    assert drops[0]["topics"] == {"/plan": 20 - kept_plans, "/state": 1}
    assert msgs[-1].data["dropped"] == 21 - kept_plans
    assert msgs[-1].data["topics"] == drops[0]["topics"]


def test_close_drains_within_its_time_or_says_what_it_dropped(tmp_path):
    log = McapLogger(tmp_path, drain_timeout=0.0)         # no time at all to drain
    n = 20_000                                            # ~0.1 s of the writer's work
    for i in range(n):
        log.log("/state", {"cycle": i})
    log.start()
    log.close()
    contents = read_log(log.path)
    assert contents.finalized
    closed = contents.messages[-1].data
    logged = [m.data["cycle"] for m in contents.messages if m.topic == "/state"]
    assert closed["event"] == "closed"
    assert logged == list(range(len(logged)))             # in order, up to where it stopped
    assert closed["dropped_at_close"] == n - len(logged) > 0
    assert closed["dropped_at_close_topics"] == {"/state": n - len(logged)}


def test_a_stalled_writer_is_a_fault_and_its_lag_is_in_the_state(tmp_path):
    """The writer takes nothing (as if its disk hung): the lag grows in the published
    state and, past max_lag, the loop faults with ``log_failed`` (outputs zero); once it
    writes again the lag is back to 0 and reset may re-arm."""
    log = McapLogger(tmp_path, max_lag=0.2)      # not started: nothing leaves the queue
    states = []
    drv = LoopbackDriver(CFG)
    loop = ControlLoop(CFG, drv, PointController(CFG), Lifecycle(0.5, 0.1, 0.2),
                       log=log.log, publish_state=lambda b: states.append(json.loads(b)),
                       log_failure=lambda: log.failure, log_lag=lambda: log.lag,
                       reopen_log=log.reopen,
                       max_late_steps=1e6)  # the log's fault is tested, not a loaded
    loop.start()                            # machine's stall (loop_stalled: test_command_path*)
    loop.run(duration=0.6)
    lags = [s["log_lag_ms"] for s in states]
    assert lags[0] < 50 and max(lags) > 200 and lags == sorted(lags)
    assert loop.mode is Mode.FAULT and loop.lifecycle.fault_kind == "log_failed"
    k = next(i for i, s in enumerate(states) if s["mode"] == "fault")
    faulted = states[k]
    # the fault came in the first cycle that saw the lag past the limit (each state's lag
    # is taken a moment after the cycle's check: up to a step more on a loaded machine)
    assert faulted["log_lag_ms"] >= 200 and states[k - 1]["log_lag_ms"] <= 200 + 1e3 * STEP
    assert all(u == 0.0 for u in faulted["inputs"].values())
    assert "behind" in log.failure and not log.reopen()
    log.start()
    log.flush()
    assert log.lag == 0.0 and log.failure is None and log.reopen()
    drv.close()
    log.close()
    cycles = [m.data["cycle"] for m in read_log(log.path).messages if m.topic == "/state"]
    assert cycles == list(range(loop.cycle))     # late, but every one of them


# -- the daemon under a flood -----------------------------------------------------------------

def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


class Flood:
    """Refused goals at ``rate`` a second from a thread, the replies counted by error."""

    def __init__(self, client, payload: bytes, rate: float = 20.0) -> None:
        self.client, self.payload, self.rate = client, payload, rate
        self.sent = 0
        self.replies: dict[str, int] = {}
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _on_reply(self, reply) -> None:
        if reply.ok is None:
            return
        r = json.loads(reply.ok.payload.to_bytes())
        with self.lock:
            key = "accepted" if r.get("accepted") else str(r.get("error"))
            self.replies[key] = self.replies.get(key, 0) + 1

    def _run(self) -> None:
        t0 = time.monotonic()
        key = self.client.keys.goal
        while not self._stop.is_set():
            wait = t0 + self.sent / self.rate - time.monotonic()
            if wait > 0 and self._stop.wait(wait):
                break
            self.client.session.get(key, self._on_reply, payload=self.payload, timeout=10)
            self.sent += 1

    def __enter__(self) -> Flood:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self.thread.join(5)


@pytest.mark.slow
@pytest.mark.e2e
def test_every_cycle_is_logged_under_a_flood_of_refused_goals(tmp_path):
    payload = refused_goal_payload()
    d = DaemonProcess(tmp_path).start()
    try:
        with d.client() as c:
            rec = Recorder(c)
            first = rec.during(1.0)
            rss0 = rss_mb(d.proc.pid)
            with Flood(c, payload) as flood:
                seen = rec.during(20.0)
            rss1 = rss_mb(d.proc.pid)
            time.sleep(0.5)                    # the last replies come in
        code = d.terminate()
    finally:
        d.kill()
    assert code == 0
    ran = int(re.search(r"cycles=(\d+)", d.stderr()).group(1))
    msgs, finalized = log_records(tmp_path, {"/state", "/goal", "/log"})
    assert finalized == [True]
    assert_every_cycle([m.data["cycle"] for m in msgs if m.topic == "/state"])
    assert sum(m.topic == "/state" for m in msgs) == ran          # every cycle, in the file
    closed = msgs[-1].data
    assert closed["event"] == "closed"
    assert closed["dropped"] == 0 and closed["dropped_at_close"] == 0, closed
    # the refusals: digests, at the rate, the rest counted, and nothing unaccounted for
    refused = [m.data for m in msgs if m.topic == "/goal" and m.data["event"] == "rejected"]
    assert flood.sent >= 380 and flood.replies.get("invalid_goal", 0) >= flood.sent - 5
    counted = closed["refused"]
    assert counted["logged"] == len(refused)
    assert counted["logged"] + counted["suppressed"] == sum(flood.replies.values())
    assert len(refused) <= 10 + 2.0 * 21
    assert all(r["request"]["bytes"] == len(payload) for r in refused)
    size = sum(p.stat().st_size for p in d.log_paths())
    assert size < 60_000 * (ran * STEP), f"{size} bytes in {ran * STEP:.0f} s"
    # the loop and the writer kept up: no slot lost, the lag small, memory flat
    missed = seen[-1]["missed"] - first[-1]["missed"]
    assert missed <= UNRELATED_MISSES, f"{missed} slots lost under the flood"
    assert max(s["log_lag_ms"] for s in seen) < 250
    assert closed["max_lag_s"] < 0.25
    assert rss1 - rss0 < 30, f"resident memory {rss0:.0f} -> {rss1:.0f} MiB"


@pytest.mark.slow
@pytest.mark.e2e
def test_sigkill_during_a_flood_loses_at_most_two_flush_intervals(tmp_path):
    d = DaemonProcess(tmp_path).start()
    try:
        with d.client() as c:
            rec = Recorder(c)
            rec.during(0.5)
            with Flood(c, refused_goal_payload()):
                last = rec.during(8.0)[-1]["cycle"]
                d.signal(signal.SIGKILL)
                d.wait(10)
    finally:
        d.kill()
    msgs, finalized = log_records(tmp_path, {"/state"})
    assert finalized == [False]
    cycles = [m.data["cycle"] for m in msgs]
    assert_every_cycle(cycles)
    lost = last - cycles[-1]
    print(f"SIGKILL during the flood: last cycle seen {last}, last logged {cycles[-1]}")
    assert lost <= math.ceil(2 * CFG.log.flush_interval / STEP) + 2, (cycles[-1], last)
    # `shovel log recover` makes the killed file one the standard readers read whole
    out = tmp_path / "recovered.mcap"
    assert main(["log", "recover", str(d.log_paths()[0]), str(out)]) == 0
    assert standard_readers(out) == [cycles, cycles]
