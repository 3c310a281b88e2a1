"""Who may do what by default (docs/security.md, "Who can do what"): the fault injection
exists only when asked for, the systemd unit runs with logins and the access-control list,
and a daemon that cannot listen says why in one line, exits 2 and tells systemd.
"""

from __future__ import annotations

import configparser
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_daemon_e2e import Datagrams

from shovel.config import CONFIG_DIR
from shovel.config.errors import NoDaemon
from shovel.daemon.spawn import DaemonProcess

ROOT = CONFIG_DIR.parent
UNIT = ROOT / "systemd" / "shovel.service"
SHOVEL = [sys.executable, "-m", "shovel.daemon"]


@pytest.mark.slow
@pytest.mark.e2e
def test_fault_injection_exists_only_when_asked_for(tmp_path):
    with DaemonProcess(tmp_path / "plain") as d, d.client() as c, d.client() as other:
        assert c.alive()
        assert c.query("cmd", {"cmd": "hold"})["accepted"]      # the rig answers ...
        with pytest.raises(NoDaemon):                           # ... but not on sim
            c.query("sim", {"inject": "solver", "cycles": 100}, timeout=1.5)
        assert c.query("cmd", {"cmd": "hold"})["mode"] == "idle"   # nothing was injected
        # what docs/security.md says of the built-in configuration (no login, no ACL):
        # any local client can publish a state the others take for the rig's
        seen: list[dict] = []
        other.subscribe("state", seen.append)
        time.sleep(0.3)
        forger = c.session.declare_publisher(f"shovel/{d.rig}/state")
        for _ in range(10):
            forger.put(json.dumps({"mode": "arrived", "forged": True}))
            time.sleep(0.02)
        time.sleep(0.3)
        assert any(s.get("forged") for s in seen)
    # and a real driver refuses the flag (there is nothing to inject into)
    out = subprocess.run(SHOVEL + ["run", "--driver", "serial", "--allow-fault-injection",
                                   "--log-dir", str(tmp_path / "serial")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert [line for line in out.stderr.splitlines() if "invalid_config" in line] == [
        "shovel run: invalid_config: --allow-fault-injection: the serial driver has no "
        "fault injection (the loopback rig has)"]
    assert "Traceback" not in out.stderr


@pytest.mark.slow
@pytest.mark.e2e
def test_a_daemon_that_cannot_listen_says_why_and_systemd_is_told(tmp_path):
    """Another process holds the port (a user squatting it while systemd restarts the
    daemon): one line, exit 2, and STATUS= / ERRNO= on the notification socket."""
    squatter = socket.socket()
    squatter.bind(("127.0.0.1", 0))
    squatter.listen()
    port = squatter.getsockname()[1]
    notify = Datagrams()
    try:
        out = subprocess.run(SHOVEL + ["run", "--listen", f"tcp/127.0.0.1:{port}",
                                       "--log-dir", str(tmp_path)],
                             capture_output=True, text=True, timeout=60,
                             env={"NOTIFY_SOCKET": "@" + notify.name,
                                  "PATH": "/usr/bin:/bin"})
        time.sleep(0.3)
    finally:
        squatter.close()
        notify.close()
    assert out.returncode == 2, out
    errors = [line for line in out.stderr.splitlines() if "listen_failed" in line]
    assert errors == [f"shovel run: listen_failed: cannot listen on tcp/127.0.0.1:{port}: "
                      f"Address already in use (errno 98; another process holds it "
                      f"(another `shovel run`?))"], out.stderr
    assert "Traceback" not in out.stderr and ".rs:" not in out.stderr
    status = [line for _, line in notify.lines("STATUS")]
    assert any(line.startswith("STATUS=listen_failed: cannot listen on") for line in status)
    assert [line for _, line in notify.lines("ERRNO")] == ["ERRNO=98"]
    assert not notify.lines("READY")


def test_the_systemd_unit_runs_with_logins_and_the_acl():
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(UNIT)
    start = unit["Service"]["ExecStart"]
    assert "--zenoh-config /etc/shovel/zenoh.json5" in start
    assert "--allow-fault-injection" not in start
    assert unit["Unit"]["AssertPathExists"] == "/etc/shovel/zenoh.json5"
    assert unit["Service"]["Type"] == "notify" and unit["Service"]["NotifyAccess"] == "main"
    # the file it points at is a copy of a shipped rig file: TLS only, logins (or client
    # certificates), the ACL with default deny (test_security.py runs both)
    for name in ("rig-tls", "rig-mtls"):
        text = (CONFIG_DIR / "zenoh" / f"{name}.json5").read_text()
        assert 'default_permission: "deny"' in text and 'protocols: ["tls"]' in text
    assert "dictionary_file" in (CONFIG_DIR / "zenoh" / "rig-tls.json5").read_text()
    verify_unit(UNIT)


def verify_unit(unit: Path) -> None:
    """``systemd-analyze verify`` of a shipped unit, its ExecStart's program made ``true``
    (skipped where systemd-analyze is missing)."""
    if shutil.which("systemd-analyze") is None:
        pytest.skip("no systemd-analyze to verify the unit with")
    local = Path("/tmp") / f"{unit.stem}-test-{time.monotonic_ns()}.service"
    local.write_text(unit.read_text().replace("/opt/shovel/.venv/bin/shovel",
                                              shutil.which("true") or "/bin/true"))
    try:
        out = subprocess.run(["systemd-analyze", "verify", str(local)], capture_output=True,
                             text=True, timeout=60)
    finally:
        local.unlink()
    assert out.returncode == 0 and not out.stderr.strip(), out.stderr
