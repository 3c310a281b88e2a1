"""The daemon's parts on their own: MCAP logger, sd_notify, Zenoh bus, lifecycle."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import pytest

from shovel.config.errors import LogUnreadable, NoDaemon
from shovel.daemon.bus import BusClient, DaemonBus, decode_json
from shovel.daemon.lifecycle import Action, Lifecycle, Mode
from shovel.daemon.logger import SCHEMAS, McapLogger, read_log
from shovel.daemon.sdnotify import Notifier


def free_endpoint() -> str:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return f"tcp/127.0.0.1:{port}"


def state(i: int) -> dict:
    return {"t": i * 0.03, "cycle": i, "mode": "moving", "plane": [0.1 * i, -2.0],
            "axes": {"shoulder": i, "z": -i}, "reference": [[0.1 * i, -2.0]] * 5,
            "inputs": {"shoulder": 0.5, "z": -0.25}, "timing": {"read": 0.01}, "overruns": 0}


# -- MCAP logger --------------------------------------------------------------------------

def test_logger_writes_every_record_with_json_schemas(tmp_path):
    from mcap.reader import make_reader

    with McapLogger(tmp_path, "rigx") as log:
        for i in range(500):
            assert log.log("/state", state(i))
            assert log.log("/timing", {"cycle": i, "lateness_ms": 0.1})
    path = log.path
    assert path.name.startswith("shovel-rigx-") and path.suffix == ".mcap"
    # the reference reader: a finalized file with summary, schemas for every topic
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 1000 + 1   # and the closing /log record
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(SCHEMAS)
        for ch in topics.values():
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema" and ch.message_encoding == "json"
            json.loads(schema.data)
        cycles = [json.loads(m.data)["cycle"]
                  for _, _, m in reader.iter_messages(topics=["/state"])]
    assert cycles == list(range(500))
    contents = read_log(path)
    assert contents.finalized and not contents.truncated


def test_logger_never_blocks_and_reports_drops(tmp_path):
    log = McapLogger(tmp_path, queue_bytes=4 * 400)
    log.start()
    # the writer thread is busy with the first records; a flood overflows the tiny queue
    results = [log.log("/state", state(i)) for i in range(2000)]
    log.close()
    dropped = results.count(False)
    assert dropped > 0 and log.stats.dropped == dropped
    msgs = read_log(log.path).messages
    states = [m for m in msgs if m.topic == "/state"]
    reports = [m.data for m in msgs if m.topic == "/log" and m.data["event"] == "dropped"]
    assert len(states) == 2000 - dropped
    assert reports and reports[-1]["total_dropped"] == dropped
    assert sum(r["dropped"] for r in reports) == dropped
    assert sum(r["topics"]["/state"] for r in reports) == dropped
    closed = msgs[-1].data                   # the last record says it all
    assert closed["event"] == "closed" and closed["dropped"] == dropped
    assert closed["written"] == len(msgs) - 1 and closed["dropped_at_close"] == 0


def test_logger_flushes_small_chunks_while_running(tmp_path):
    """A reader sees the records of a still-open file within the flush interval."""
    log = McapLogger(tmp_path, flush_interval=0.1)
    log.start()
    try:
        for i in range(20):
            log.log("/state", state(i))
        time.sleep(0.5)
        contents = read_log(log.path)
        assert not contents.finalized
        assert [m.data["cycle"] for m in contents.messages if m.topic == "/state"] == \
            list(range(20))
    finally:
        log.close()


def test_logger_rotates_by_size(tmp_path):
    with McapLogger(tmp_path, rotate_bytes=20_000, compression="none") as log:
        for i in range(600):
            log.log("/state", state(i))
    assert len(log.paths) >= 3
    cycles = []
    for p in log.paths:
        c = read_log(p)
        assert c.finalized
        cycles += [m.data["cycle"] for m in c.messages if m.topic == "/state"]
    assert cycles == list(range(600))


def test_truncated_file_reads_up_to_last_whole_chunk(tmp_path):
    with McapLogger(tmp_path, chunk_size=4096) as log:
        for i in range(400):
            log.log("/state", state(i))
    data = log.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    c = read_log(cut)
    assert not c.finalized and c.truncated
    cycles = [m.data["cycle"] for m in c.messages]
    assert 50 < len(cycles) < 400 and cycles == list(range(len(cycles)))
    with pytest.raises(LogUnreadable):
        bad = tmp_path / "bad.mcap"
        bad.write_bytes(b"not an mcap file at all")
        read_log(bad)


# -- sd_notify ----------------------------------------------------------------------------

def _receiver(tmp_path, abstract: bool):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"shovel-test-{os.getpid()}-{time.monotonic_ns()}"
        sock.bind(b"\0" + name.encode())
        path = "@" + name
    else:
        path = str(tmp_path / "notify.sock")
        sock.bind(path)
    sock.settimeout(2.0)
    return sock, path


@pytest.mark.parametrize("abstract", [False, True])
def test_sd_notify_datagrams(tmp_path, abstract):
    sock, path = _receiver(tmp_path, abstract)
    n = Notifier(environ={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000"})
    assert n.enabled and n.watchdog_interval == pytest.approx(0.1)
    assert n.ready("idle")
    msg = sock.recv(4096).decode()
    assert "READY=1" in msg.splitlines() and "STATUS=idle" in msg.splitlines()
    assert f"MAINPID={os.getpid()}" in msg
    n.status("moving\ncycles=3")
    assert sock.recv(4096).decode() == "STATUS=moving cycles=3"
    # the watchdog: only when healthy, and at the required rate
    assert n.watchdog_due(10.0, healthy=True)
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert not n.watchdog_due(10.01, healthy=True)          # too soon
    assert not n.watchdog_due(10.2, healthy=False)          # unhealthy: silence
    assert n.watchdog_due(10.2, healthy=True)
    assert sock.recv(4096) == b"WATCHDOG=1"
    n.stopping("bye")
    assert sock.recv(4096).decode().splitlines() == ["STOPPING=1", "STATUS=bye"]
    sock.close()
    n.close()


def test_sd_notify_disabled_and_foreign_watchdog(tmp_path):
    n = Notifier(environ={})
    assert not n.enabled and not n.ready() and n.watchdog_interval is None
    n2 = Notifier(environ={"NOTIFY_SOCKET": str(tmp_path / "none.sock"),
                           "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert n2.watchdog_interval is None       # the watchdog is for another process
    assert not n2.ready()                     # nobody listening: counted, no exception
    assert n2.dropped == 1


# -- Zenoh bus ----------------------------------------------------------------------------

def test_bus_queryables_publications_and_liveliness():
    ep = free_endpoint()
    seen_cmd = threading.Event()

    def handler(kind, payload):
        req = decode_json(payload)
        if kind == "goal":
            seen_cmd.wait(5.0)  # a slow goal must not hold up a command
            return {"accepted": True, "reason": "ok", "target": req["target"]}
        if req.get("cmd") == "boom":
            raise RuntimeError("kaboom")
        seen_cmd.set()
        return {"accepted": True, "reason": f"did {req['cmd']}"}

    bus = DaemonBus("rigb", handler, listen=[ep])
    bus.open()
    try:
        with BusClient("rigb", [ep]) as client:
            assert client.alive()
            states, faults = [], []
            client.subscribe("state", states.append)
            client.subscribe("fault", faults.append)
            time.sleep(0.3)
            goal_reply = {}
            t = threading.Thread(
                target=lambda: goal_reply.update(client.query("goal", {"target": [1, 2]})))
            t.start()
            time.sleep(0.1)
            assert client.query("cmd", {"cmd": "stop"}) == {"accepted": True,
                                                            "reason": "did stop"}
            t.join(5)
            assert goal_reply == {"accepted": True, "reason": "ok", "target": [1, 2]}
            bad = client.query("cmd", {"cmd": "boom"})
            assert not bad["accepted"] and "kaboom" in bad["reason"]
            bad = client.query("cmd", b'{"cmd": NaN}')
            assert not bad["accepted"] and "NaN" in bad["reason"]
            for i in range(10):   # at a loop's pace: every one goes out
                assert bus.publish_state(json.dumps({"cycle": i}).encode())
                time.sleep(0.01)
            bus.publish_fault(b'{"kind": "test"}')
            deadline = time.monotonic() + 3
            while (len(states) < 10 or not faults) and time.monotonic() < deadline:
                time.sleep(0.02)
            assert [s["cycle"] for s in states] == list(range(10))
            assert faults == [{"kind": "test"}]
            # faster than the publisher thread: the newest state wins, the others are
            # counted as skipped (a watcher wants the latest state, not a backlog)
            for i in range(10, 2010):
                bus.publish_state(json.dumps({"cycle": i}).encode())
            deadline = time.monotonic() + 3
            while states[-1]["cycle"] != 2009 and time.monotonic() < deadline:
                time.sleep(0.02)
            got = [s["cycle"] for s in states[10:]]
            assert got == sorted(got) and got[-1] == 2009
            assert bus.state_skipped + bus.state_published == 2010
    finally:
        bus.close()


def test_bus_client_without_daemon():
    with pytest.raises(NoDaemon, match="no daemon reachable"):
        BusClient("rt100", [free_endpoint()])
    ep = free_endpoint()
    bus = DaemonBus("other", lambda kind, payload: {"accepted": True}, listen=[ep])
    bus.open()
    try:
        with BusClient("rt100", [ep]) as client:  # a daemon, but for another rig
            # nothing serves the key: said at once, naming the rig that is there
            with pytest.raises(NoDaemon, match="no rig named 'rt100'.*there: other"):
                client.query("cmd", {"cmd": "stop"}, timeout=5.0)
            assert not client.alive(timeout=0.3)
    finally:
        bus.close()


@pytest.mark.parametrize("payload, reason", [
    (b"{", "not valid JSON"), (b"\xff\xfe", "not UTF-8"), (b"[" * 100000, "nested too deeply"),
    (b'{"x": Infinity}', "Infinity"), (b"x" * (5 << 20), "exceeds"),
])
def test_decode_json_rejects_hostile_payloads(payload, reason):
    with pytest.raises(ValueError, match=reason):
        decode_json(payload)


# -- lifecycle ----------------------------------------------------------------------------

def test_lifecycle_goal_arrival_with_settle_time():
    lc = Lifecycle(tolerance=0.5, settle_time=0.3, arrived_time=1.0)
    assert lc.mode is Mode.STARTING and lc.action is Action.ZERO
    assert not lc.goal_verdict().accepted
    lc.ready(0.0)
    assert lc.mode is Mode.IDLE and lc.action is Action.HOLD
    assert lc.start_goal(1.0, 7).accepted and lc.mode is Mode.MOVING
    assert lc.action is Action.FOLLOW
    assert lc.progress(1.1, 5.0) is None
    assert lc.progress(1.2, 0.4) is None            # within, settling
    assert lc.progress(1.3, 0.6) is None            # out again: the settle clock restarts
    assert lc.progress(1.4, 0.3) is None
    assert lc.progress(1.6, 0.3) is None
    tr = lc.progress(1.7, 0.2)
    assert tr is not None and lc.mode is Mode.ARRIVED and lc.goal_id == 7
    assert lc.progress(2.5, 0.1) is None
    assert lc.progress(2.7, 0.1).new is Mode.IDLE


def test_lifecycle_fault_needs_reset_and_commands():
    lc = Lifecycle()
    lc.ready(0.0)
    lc.start_goal(0.1, 1)
    lc.fault(0.2, "disconnect")
    assert lc.mode is Mode.FAULT and not lc.outputs_enabled
    assert lc.fault(0.25, "again") is None
    assert not lc.goal_verdict().accepted and "reset" in lc.goal_verdict().reason
    assert not lc.command(0.3, "hold").accepted
    assert lc.command(0.4, "reset").accepted and lc.mode is Mode.FAULT  # until recovered
    lc.recovered(0.5)
    assert lc.mode is Mode.IDLE and lc.fault_kind is None
    assert not lc.command(0.6, "reset").accepted
    assert lc.command(0.7, "stop").accepted and lc.mode is Mode.STOPPED
    assert lc.action is Action.ZERO
    # the stop latches: hold, reset, a goal and a job are refused until arm
    for cmd in ("hold", "reset"):
        v = lc.command(0.75, cmd)
        assert not v.accepted and v.error == "stopped" and "arm" in v.reason
    assert lc.goal_verdict().error == "stopped" and lc.job_verdict("home").error == "stopped"
    assert lc.mode is Mode.STOPPED
    assert lc.command(0.8, "arm").accepted and lc.mode is Mode.IDLE
    assert lc.goal_verdict().accepted and lc.command(0.85, "arm").error == "not_stopped"
    v = lc.command(0.9, "dance")
    assert not v.accepted and v.error == "unknown_command"
    assert [t.new.value for t in lc.history] == ["idle", "moving", "fault", "idle",
                                                 "stopped", "idle"]


def test_lifecycle_stop_in_fault_latches_through_the_reset():
    lc = Lifecycle()
    lc.ready(0.0)
    lc.fault(0.2, "disconnect")
    assert lc.command(0.3, "stop").accepted and lc.mode is Mode.FAULT
    assert not lc.command(0.35, "arm").accepted          # a fault needs reset first
    assert lc.command(0.4, "reset").accepted
    lc.recovered(0.5)
    assert lc.mode is Mode.STOPPED and not lc.outputs_enabled
    assert lc.goal_verdict().error == "stopped"
    assert lc.command(0.6, "arm").accepted and lc.mode is Mode.IDLE


# --- one BLAS thread (daemon/realtime.py, single_threaded_math) -------------------------

THREADS_AFTER = """
import os, sys
{before}
import numpy as np, scipy.linalg
a = np.random.default_rng(0).random((400, 400))
scipy.linalg.lu_factor(a @ a)        # products large enough for OpenBLAS to hand out
print(len(os.listdir("/proc/self/task")))
"""


def _threads_after(before: str, **env: str) -> int:
    import subprocess
    import sys

    from shovel.daemon.realtime import MATH_THREAD_VARIABLES

    clean = {k: v for k, v in os.environ.items() if k not in MATH_THREAD_VARIABLES}
    out = subprocess.run([sys.executable, "-c", THREADS_AFTER.format(before=before)],
                         env={**clean, **env}, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not os.path.isdir("/proc/self/task") or (os.cpu_count() or 1) < 2,
                    reason="counts the threads in /proc; one core has no BLAS workers")
def test_the_shovel_command_keeps_numpy_and_scipy_to_one_thread():
    """The worker threads of the BLAS pools spin beside the loop (realtime.py's docstring);
    a ``shovel`` command (here ``plan``, through the command's own entry) runs without."""
    command = "from shovel.daemon.cli import main; main(['plan', 'narrow-passage', '--json'])"
    assert _threads_after("") > 1             # the default: a worker per extra core
    assert _threads_after(command) == 1
    # a count the user set is theirs
    assert _threads_after(command, OPENBLAS_NUM_THREADS="2") > 1


def test_single_threaded_math_sets_only_what_is_unset():
    from shovel.daemon.realtime import MATH_THREAD_VARIABLES, single_threaded_math

    env = {"OPENBLAS_NUM_THREADS": "4"}
    assert single_threaded_math(env) == [v for v in MATH_THREAD_VARIABLES
                                         if v != "OPENBLAS_NUM_THREADS"]
    assert env["OPENBLAS_NUM_THREADS"] == "4" and env["OMP_NUM_THREADS"] == "1"
    assert single_threaded_math(env) == []
