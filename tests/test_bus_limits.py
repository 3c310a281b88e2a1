"""The transport limits bite (docs/security.md, "Limits"): tried as an attacker would, with
plain Zenoh clients (Zenoh's own defaults, shared memory on) against the real daemon.

A limit whose key Zenoh ignores would pass a test that only reads the configuration back,
so each one is shown by what it does: an oversized message never reaches the daemon, a
connection that does not finish its handshake is closed after ``accept_timeout``, no
more than ``accept_pending`` wait at once, no more than ``max_sessions`` sessions open.
The cap per user is in ``test_security.py`` (it needs logins).
"""

from __future__ import annotations

import json
import socket
import time

import pytest
import zenoh
from rig_watch import UNRELATED_MISSES, Recorder, rig_file

from shovel.config.rig import load_config
from shovel.daemon.bus import DEFAULT_LIMITS, zenoh_config
from shovel.daemon.spawn import DaemonProcess

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

CFG = load_config()


def plain_client(endpoint: str) -> zenoh.Session:
    """A client with Zenoh's defaults (1 GiB messages, shared memory on), as anyone has."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(cfg)


def rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def replies(session, key: str, payload: bytes, timeout: float = 2.0) -> list[dict]:
    return [json.loads(r.ok.payload.to_bytes())
            for r in session.get(key, payload=payload, timeout=timeout) if r.ok is not None]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = DaemonProcess(tmp_path_factory.mktemp("limits")).start()
    yield d
    d.terminate()


def test_oversized_messages_never_reach_the_daemon(rig):
    d = rig
    host, port = d.endpoint.split("/", 1)[1].rsplit(":", 1)
    with d.client() as c, plain_client(d.endpoint) as attacker:
        rec = Recorder(c)
        before = rec.last()
        rss0 = rss_mb(d.proc.pid)
        key = f"shovel/{d.rig}/goal"
        # over [limits] max_request_bytes, under the message limit: refused by its length,
        # on Zenoh's thread, before a copy (reply at once)
        r = replies(attacker, key, b"x" * (CFG.limits.max_request_bytes + 1))
        assert r and f"exceeds {CFG.limits.max_request_bytes}" in r[0]["reason"]
        # over the message limit: Zenoh drops it unassembled, in shared memory or not
        big = b"x" * (40 * 1024 * 1024)
        for _ in range(5):
            assert replies(attacker, key, big, timeout=1.5) == []
            attacker.put(f"shovel/{d.rig}/state", big)       # a put as well (dropped too)
        rss1 = rss_mb(d.proc.pid)
        after = rec.last()
        # and the session goes on: an ordinary request still gets its answer
        r = replies(attacker, f"shovel/{d.rig}/cmd", b'{"cmd": "hold"}')
        assert r and r[0]["accepted"], r
    assert DEFAULT_LIMITS.max_message_bytes < len(big)
    assert rss1 - rss0 < 40, f"resident memory {rss0:.0f} -> {rss1:.0f} MiB"
    assert after["missed"] - before["missed"] <= UNRELATED_MISSES


def test_handshakes_are_bounded_in_number_and_time(rig):
    d = rig
    host, port = d.endpoint.split("/", 1)[1].rsplit(":", 1)
    lim = DEFAULT_LIMITS
    # a connection that never starts its handshake is closed after accept_timeout
    s = socket.create_connection((host, int(port)))
    s.settimeout(lim.accept_timeout_ms / 1000 + 5)
    t0 = time.monotonic()
    assert s.recv(16) == b""
    took = time.monotonic() - t0
    s.close()
    assert lim.accept_timeout_ms / 1000 - 0.3 < took < lim.accept_timeout_ms / 1000 + 1.5, took
    # no more than accept_pending wait at once: the rest are closed straight away
    held = d.client()        # an operator's session, open before the flood
    idle = [socket.create_connection((host, int(port))) for _ in range(lim.accept_pending + 8)]
    time.sleep(0.5)
    closed = 0
    for k in idle:
        k.setblocking(False)
        try:
            closed += k.recv(16) == b""
        except BlockingIOError:
            pass
        except OSError:
            closed += 1
    assert closed == 8, closed
    # ... which locks new sessions out until they time out (why an operator keeps a
    # session open: docs/security.md); then sessions open again
    t0 = time.monotonic()
    cfg = zenoh_config(None, [d.endpoint], "client")
    try:
        zenoh.open(cfg).close()
        opened_during = time.monotonic() - t0 > lim.accept_timeout_ms / 1000 - 0.5
    except zenoh.ZError:
        opened_during = True          # refused: that is the lock-out
    assert opened_during
    # ... but not a session that is open already: it keeps commanding the rig
    assert held.query("cmd", {"cmd": "stop"}, timeout=2)["accepted"]
    assert held.query("cmd", {"cmd": "arm"}, timeout=2)["accepted"]
    held.close()
    time.sleep(lim.accept_timeout_ms / 1000 + 0.5)
    with d.client() as c:
        assert c.alive()
    for k in idle:
        k.close()


def test_no_more_sessions_than_max_sessions(tmp_path):
    cfg = rig_file(tmp_path, max_sessions="3", max_sessions_per_user="0")
    d = DaemonProcess(tmp_path / "logs", config=cfg).start()
    sessions = []
    try:
        for _ in range(3):                      # DaemonProcess.start's probe has closed
            sessions.append(plain_client(d.endpoint))
        with pytest.raises(zenoh.ZError):
            sessions.append(plain_client(d.endpoint))
        sessions.pop(0).close()
        time.sleep(0.3)
        sessions.append(plain_client(d.endpoint))   # a slot freed: one more gets in
    finally:
        for s in sessions:
            s.close()
        d.terminate()
