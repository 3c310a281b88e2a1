"""End to end: `shovel run` (loopback driver, real MPC) in a subprocess, real Zenoh on a
free loopback port with scouting off, a real sd_notify socket, real MCAP files.

The tests of this module share one daemon and run in file order; the last one stops it
with SIGTERM and checks the finished log. A second daemon is killed with SIGKILL.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from shovel.daemon.logger import read_log
from shovel.daemon.spawn import DaemonProcess
from shovel.planning.coarse.field import load_field, points_in_obstacles

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

FIELD = load_field("narrow-passage")
#: the simulated rig starts at the field's start
START_ARGS = ["--sim-start", *map(str, FIELD.start.tolist())]
SHOVEL = [sys.executable, "-m", "shovel.daemon"]


class Datagrams:
    """An abstract-namespace sd_notify socket collecting what the daemon sends."""

    def __init__(self) -> None:
        self.name = f"shovel-e2e-{os.getpid()}-{time.monotonic_ns()}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(b"\0" + self.name.encode())
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._run = True
        self._t = threading.Thread(target=self._recv, daemon=True)
        self._t.start()

    def _recv(self) -> None:
        while self._run:
            try:
                self.messages.append((time.monotonic(), self.sock.recv(4096).decode()))
            except TimeoutError:
                continue
            except OSError:
                return

    def lines(self, key: str) -> list[tuple[float, str]]:
        return [(t, line) for t, m in self.messages for line in m.splitlines()
                if line.startswith(key + "=")]

    def close(self) -> None:
        self._run = False
        self._t.join(1)
        self.sock.close()


class Stream:
    """Subscriber to a daemon's state and faults."""

    def __init__(self, client) -> None:
        self.states: list[dict] = []
        self.faults: list[dict] = []
        client.subscribe("state", self.states.append)
        client.subscribe("fault", self.faults.append)

    def wait(self, pred, timeout: float = 10.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for s in reversed(self.states[-50:]):
                if pred(s):
                    return s
            time.sleep(0.02)
        raise AssertionError(f"no state matched within {timeout} s; last: "
                             f"{self.states[-1] if self.states else None}")


@pytest.fixture(scope="module")
def notify():
    d = Datagrams()
    yield d
    d.close()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory, notify):
    log_dir = tmp_path_factory.mktemp("e2e-logs")
    d = DaemonProcess(log_dir, env={"NOTIFY_SOCKET": "@" + notify.name,
                                    "WATCHDOG_USEC": "1000000"}, args=START_ARGS,
                      fault_injection=True)
    d.start(timeout=60)
    yield d
    if d.running():
        d.kill()


@pytest.fixture(scope="module")
def client(daemon):
    with daemon.client() as c:
        yield c


@pytest.fixture(scope="module")
def stream(client):
    s = Stream(client)
    time.sleep(0.3)
    return s


def test_ready_status_and_watchdog_datagrams(daemon, notify):
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and len(notify.lines("WATCHDOG")) < 3:
        time.sleep(0.05)
    ready = notify.lines("READY")
    assert ready and ready[0][1] == "READY=1"
    assert notify.messages[0][1].splitlines()[0] == "READY=1"    # READY comes first
    assert any(f"MAINPID={daemon.proc.pid}" in m for _, m in notify.messages)
    dogs = [t for t, _ in notify.lines("WATCHDOG")]
    assert len(dogs) >= 3
    assert max(np.diff(dogs)) <= 0.5 + 0.1          # at least every half of WATCHDOG_USEC
    status = notify.lines("STATUS")
    assert any("mode=idle" in line and "overruns=" in line for _, line in status)


UNREACHABLE = {"name": "walled-in", "bounds": [0, 0, 12, 48], "obstacles": [
    {"min": [8, 36], "max": [12, 37]}, {"min": [8, 43], "max": [12, 44]},
    {"min": [8, 36], "max": [9, 44]}, {"min": [11, 36], "max": [12, 44]}]}


@pytest.mark.parametrize("payload, error, words", [
    (b'{"target": [2, 44', "invalid_request", "not valid JSON"),
    (b'{"target": [NaN, 44]}', "invalid_request", "NaN"),
    (b'{"target": [2, "high"]}', "invalid_goal", "is not a number"),
    (b'{"target": [2, 1e300]}', "invalid_goal", "largest coordinate"),
    (b'{"target": [2]}', "invalid_goal", "list of 2 numbers"),
    (b'[1, 2]', "invalid_goal", "JSON object"),
    (b'{"target": [2, 44], "speed": 9}', "invalid_goal", "unknown key"),
    (b'{"target": [30, 44]}', "out_of_bounds", "outside the bounds"),
    (b'{"target": [3, 30]}', "goal_in_obstacle", "inside obstacle 0"),
    (json.dumps({"target": [10, 40], "field": UNREACHABLE}).encode(), "field_mismatch",
     "not the active field"),
    (b'{"target": [2, 44], "field": "../../etc/passwd"}', "invalid_field", "plain name"),
    (b'{"target": [2, 44], "field": "no-such-field"}', "invalid_field", "no field named"),
    (b'{"target": [2, 44], "radius": -1}', "invalid_goal", "radius"),
    (b'{"a":' * 40 + b'1' + b'}' * 40, "invalid_request", "nested deeper"),
    (b'{"target": [' + b'1, ' * 200_000 + b'1]}', "invalid_request", "exceeds"),
    (b'\xff\xfe{}', "invalid_request", "UTF-8"),
])
def test_rejected_goals_get_their_reason_and_harm_nothing(client, stream, payload, error,
                                                          words):
    before = stream.states[-1]["cycle"]
    reply = client.query("goal", payload, timeout=20)
    assert reply["accepted"] is False
    assert reply["error"] == error, reply
    assert words in reply["reason"]
    after = stream.wait(lambda s: s["cycle"] > before + 3, timeout=5)
    assert after["mode"] == "idle" and after["faults"] == 0


def test_goal_through_the_narrow_passage_arrives_without_collision(daemon, stream):
    target = FIELD.goal.tolist()
    first = len(stream.states)
    out = subprocess.run(SHOVEL + ["goal", *map(str, target), "--wait", "--json",
                                   "--connect", daemon.endpoint, "--timeout", "90"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr + out.stdout
    result = json.loads(out.stdout)
    assert result["accepted"] and result["arrived"]
    wp = np.array(result["plan"]["waypoints"])
    # the plan starts where the rig is held: the field's start to within a count
    assert np.allclose(wp[0], FIELD.start, atol=0.05) and np.allclose(wp[-1], target)
    # it takes the narrow slot between the two barrier blocks (x 5 .. 5.5 at z 24 .. 36)
    assert np.any((wp[:, 0] >= 5) & (wp[:, 0] <= 5.5))
    states = [s for s in stream.states[first:] if s["goal"] and
              s["goal"]["id"] == result["id"]]
    plane = np.array([s["plane"] for s in states])
    assert len(states) > 30 and {s["mode"] for s in states} >= {"moving", "arrived"}
    assert not points_in_obstacles(FIELD.mins, FIELD.maxs, plane).any()
    assert np.linalg.norm(plane[-1] - target) <= 1.0
    assert result["clearance"] is True and "margin alone" not in result["reason"]


def test_a_goal_within_the_clearance_of_a_face_is_said_so(daemon, stream):
    """A goal a quarter of a count (0.009 deg) off the slot's left block: no route keeps
    the controller's clearance there (issue 18), so the daemon plans around the margin
    alone and says so; the goal is still reached (the soak's one goal that touched)."""
    target = [5.008771765999021, 29.262402155579306]
    assert not points_in_obstacles(FIELD.mins, FIELD.maxs, np.array([target])).any()
    out = subprocess.run(SHOVEL + ["goal", *map(str, target), "--wait", "--json",
                                   "--connect", daemon.endpoint, "--timeout", "90"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr + out.stdout
    result = json.loads(out.stdout)
    assert result["accepted"] and result["arrived"], result
    assert result["clearance"] is False
    assert "within the controller's clearance" in result["reason"], result["reason"]


def test_watch_once_and_cmd(daemon):
    out = subprocess.run(SHOVEL + ["watch", "--once", "--connect", daemon.endpoint],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert "mode" in out.stdout and "overruns" in out.stdout and "timing ms" in out.stdout
    out = subprocess.run(SHOVEL + ["cmd", "reset", "--connect", daemon.endpoint],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "nothing to reset" in out.stderr


def test_driver_fault_mid_move_stops_outputs_within_a_cycle(client, stream):
    reply = client.query("goal", {"target": FIELD.start.tolist()}, timeout=20)
    assert reply["accepted"], reply
    moving = stream.wait(lambda s: s["mode"] == "moving" and s["goal"]["id"] == reply["id"]
                         and max(abs(u) for u in s["inputs"].values()) > 0.05)
    assert client.query("sim", {"inject": "disconnect"})["accepted"]
    fault = stream.wait(lambda s: s["mode"] == "fault", timeout=5)
    seen = [s for s in stream.states if s["cycle"] >= moving["cycle"]]
    k = next(i for i, s in enumerate(seen) if s["mode"] == "fault")
    assert seen[k - 1]["mode"] == "moving"
    # the very cycle that saw the fault wrote nothing and reports zero outputs
    assert all(u == 0.0 for s in seen[k:] for u in s["inputs"].values())
    assert fault["fault"] == "link_lost" and fault["goal"]["status"] == "fault"
    deadline = time.monotonic() + 3
    while not stream.faults and time.monotonic() < deadline:
        time.sleep(0.02)
    assert stream.faults and stream.faults[0]["kind"] == "link_lost"
    assert stream.faults[0]["cycle"] == seen[k]["cycle"]
    # no goal until reset; reset fails while the link is down, works once it is back
    assert client.query("goal", {"target": [2, 44]})["error"] == "fault"
    assert not client.query("cmd", {"cmd": "reset"})["accepted"]
    assert client.query("sim", {"clear": True})["accepted"]
    r = client.query("cmd", {"cmd": "reset"})
    assert r["accepted"], r
    stream.wait(lambda s: s["mode"] == "idle" and s["fault"] is None, timeout=5)


def test_sigterm_finalizes_the_log_with_every_cycle(daemon, stream, notify, tmp_path):
    last_seen = stream.states[-1]["cycle"]
    assert daemon.terminate(timeout=20) == 0
    assert notify.lines("STOPPING")
    paths = daemon.log_paths()
    assert len(paths) == 1
    log = read_log(paths[0])
    assert log.finalized and not log.truncated
    states = [m.data for m in log.messages if m.topic == "/state"]
    cycles = [s["cycle"] for s in states]
    assert cycles == list(range(len(cycles))) and cycles[-1] >= last_seen
    for topic in ("/command", "/timing"):
        assert [m.data["cycle"] for m in log.messages if m.topic == topic] == cycles
    topics = {m.topic for m in log.messages}
    assert {"/goal", "/plan", "/fault", "/log"} <= topics
    # the mcap library's own reader opens it, with its summary and JSON schemas
    from mcap.reader import make_reader

    with paths[0].open("rb") as fh:
        summary = make_reader(fh).get_summary()
    by_topic = {c.topic: c.id for c in summary.channels.values()}
    assert summary.statistics.channel_message_counts[by_topic["/state"]] == len(states)
    out = subprocess.run(SHOVEL + ["log", "summary", str(paths[0]), "--json"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["cycles"] == len(states) and s["finalized"]
    assert s["goals"]["arrived"] >= 1 and s["goals"]["rejected"] >= 10
    assert [f["kind"] for f in s["faults"]] == ["link_lost"]
    png = tmp_path / "run.png"
    out = subprocess.run(SHOVEL + ["log", "plot", str(paths[0]), str(png)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert png.stat().st_size > 20_000


def test_sigkill_leaves_a_log_readable_to_its_last_chunk(tmp_path):
    d = DaemonProcess(tmp_path / "logs", args=START_ARGS).start(timeout=60)
    try:
        with d.client() as c:
            stream = Stream(c)
            stream.wait(lambda s: s["cycle"] > 60, timeout=10)
            d.signal(signal.SIGKILL)
            last_seen = stream.states[-1]["cycle"]
            d.wait(10)
    finally:
        d.kill()
    log = read_log(d.log_paths()[0])
    assert not log.finalized
    cycles = [m.data["cycle"] for m in log.messages if m.topic == "/state"]
    assert cycles == list(range(len(cycles)))
    # flushed at least every 0.25 s: at most that (plus a cycle in flight) is lost
    assert cycles[-1] >= last_seen - int(0.25 / 0.03) - 3
    out = subprocess.run(SHOVEL + ["log", "summary", str(d.log_paths()[0])],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "NOT finalized" in out.stdout


def test_make_demo_runs_to_arrival(tmp_path):
    """`make demo`: plan picture, daemon on the loopback rig, goal through the passage,
    arrival, clean stop, the log's summary, plot and where it is."""
    out = subprocess.run([sys.executable, "-m", "shovel.daemon.cli.demo", str(tmp_path),
                          "--timeout", "90"], capture_output=True, text=True, timeout=150)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert (tmp_path / "narrow-passage.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "demo-run.png").read_bytes()[:4] == b"\x89PNG"
    assert "narrow-passage: route of length" in out.stdout
    assert " arrived at " in out.stdout and "The MCAP log: " in out.stdout
    assert "Foxglove" in out.stdout
    logs = list((tmp_path / "logs").glob("*.mcap"))
    assert len(logs) == 1 and read_log(logs[0]).finalized


def test_sigint_finalizes_the_log_too(tmp_path):
    d = DaemonProcess(tmp_path / "logs", args=START_ARGS).start(timeout=60)
    try:
        with d.client() as c:
            Stream(c).wait(lambda s: s["cycle"] > 20, timeout=10)
        d.signal(signal.SIGINT)
        assert d.wait(20) == 0
    finally:
        d.kill()
    assert "stopping (SIGINT)" in d.stderr()
    log = read_log(d.log_paths()[0])
    assert log.finalized
    cycles = [m.data["cycle"] for m in log.messages if m.topic == "/state"]
    assert len(cycles) > 20 and cycles == list(range(len(cycles)))
