"""Who may command the rig: ``shovel run --zenoh-config`` with the files of ``config/zenoh/``.

Throwaway certificates come from the shipped ``make-certs.sh`` (openssl); the shipped
files are used as they are, with only the ``/etc/shovel/`` paths pointed at the test's
folder, the port made a free loopback one and, in the client files, the user's name and
password filled in. The rig is the real daemon on the loopback rig.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh
from rig_watch import ACROSS, FIELD, MID_TRAVEL

from shovel.config import CONFIG_DIR
from shovel.daemon.bus import DEFAULT_LIMITS, TransportLimits
from shovel.daemon.spawn import DaemonProcess, free_endpoint

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

ZENOH_DIR = CONFIG_DIR / "zenoh"
RIG = "rt100"
COMMAND_KEYS = ("goal", "field", "cmd")
USERS = {"operator": "op-secret-1", "viewer": "view-secret-2"}


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """A CA, the rig's certificate (for 127.0.0.1) and client certs CN=operator, viewer."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command")
    d = tmp_path_factory.mktemp("pki")
    subprocess.run(["sh", str(ZENOH_DIR / "make-certs.sh"), str(d / "tls"),
                    "IP:127.0.0.1,DNS:localhost", "operator", "viewer", "intruder"],
                   check=True, capture_output=True, timeout=60)
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    # A second, unrelated CA: certificates from it must not be accepted.
    subprocess.run(["sh", str(ZENOH_DIR / "make-certs.sh"), str(d / "other"),
                    "IP:127.0.0.1", "operator"], check=True, capture_output=True, timeout=60)
    return d


def shipped(name: str, pki: Path, port: int, out: Path, user: str | None = None) -> Path:
    """The shipped ``config/zenoh/NAME.json5`` with its paths under ``pki``, on ``port``
    (and, for a client file, ``user``'s name and password or certificate)."""
    text = (ZENOH_DIR / f"{name}.json5").read_text()
    assert "/etc/shovel/" in text and ":7447" in text
    text = text.replace("/etc/shovel/", f"{pki}/")
    text = text.replace("tls/[::]:7447", f"tls/127.0.0.1:{port}")
    text = text.replace("tls/rig.local:7447", f"tls/127.0.0.1:{port}")
    if user is not None:
        text = text.replace('user: "operator", password: "CHANGE-ME"',
                            f'user: "{user}", password: "{USERS.get(user, "x")}"')
        text = text.replace("tls/operator.", f"tls/{user}.")
    p = out / f"{name}-{user or 'rig'}-{port}.json5"
    p.write_text(text)
    return p


class Rig:
    """The daemon started with a shipped rig file, and client files per user."""

    def __init__(self, kind: str, pki: Path, out: Path) -> None:
        self.kind, self.pki, self.out = kind, pki, out
        self.port = int(free_endpoint().rsplit(":", 1)[1])
        self.endpoint = f"tls/127.0.0.1:{self.port}"
        self.daemon = DaemonProcess(
            out / "logs", endpoint=self.endpoint,
            zenoh_config=shipped(f"rig-{kind}", pki, self.port, out),
            client_config=self.client_file("operator"), args=MID_TRAVEL).start()

    def client_file(self, user: str) -> Path:
        return shipped(f"client-{self.kind}", self.pki, self.port, self.out, user)

    def config(self, user: str | None = None, cert: str | None = None) -> zenoh.Config:
        """A client's Zenoh config: ``user`` from the shipped client file; ``user=None``
        without any credential (``cert`` an extra certificate path stem, for mTLS)."""
        cfg = zenoh.Config.from_file(str(self.client_file(user or "operator")))
        if user is None:
            cfg.insert_json5("transport/auth/usrpwd", '{"user": null, "password": null}')
            cfg.insert_json5("transport/link/tls/enable_mtls", "false")
            cfg.insert_json5("transport/link/tls/connect_certificate", "null")
            cfg.insert_json5("transport/link/tls/connect_private_key", "null")
        if cert is not None:
            cfg.insert_json5("transport/link/tls/connect_certificate", json.dumps(f"{cert}.pem"))
            cfg.insert_json5("transport/link/tls/connect_private_key", json.dumps(f"{cert}.key"))
        return cfg

    def mode(self) -> str:
        with self.daemon.client() as c:
            got: list[dict] = []
            c.subscribe("state", got.append)
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                time.sleep(0.02)
            return got[-1]["mode"]

    def close(self) -> None:
        self.daemon.terminate()


@pytest.fixture(scope="module")
def rig_tls(pki, tmp_path_factory):
    rig = Rig("tls", pki, tmp_path_factory.mktemp("tls"))
    yield rig
    rig.close()


@pytest.fixture(scope="module")
def rig_mtls(pki, tmp_path_factory):
    rig = Rig("mtls", pki, tmp_path_factory.mktemp("mtls"))
    yield rig
    rig.close()


def cannot_open(cfg: zenoh.Config) -> bool:
    try:
        s = zenoh.open(cfg)
    except zenoh.ZError:
        return True
    s.close()
    return False


def command(session, key: str, payload: dict, timeout: float = 1.5) -> list[dict]:
    """The decoded replies to a query on ``shovel/R/KEY``."""
    replies = session.get(f"shovel/{RIG}/{key}", payload=json.dumps(payload), timeout=timeout)
    return [json.loads(r.ok.payload.to_string()) for r in replies if r.ok is not None]


def watch_state(session, seconds: float = 1.0) -> list[dict]:
    """The states received in ``seconds`` from the first one (which may take a while to
    come on a busy machine: the subscription has to reach the rig first)."""
    got: list[dict] = []
    sub = session.declare_subscriber(f"shovel/{RIG}/state",
                                     lambda s: got.append(json.loads(s.payload.to_string())))
    deadline = time.monotonic() + 5.0
    while not got and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(seconds)
    sub.undeclare()
    return got


def alive(session) -> int:
    return sum(r.ok is not None
               for r in session.liveliness().get(f"shovel/{RIG}/alive", timeout=1.5))


def test_shipped_configs_parse_and_lock_down():
    for name in ("rig-tls", "rig-mtls"):
        cfg = zenoh.Config.from_file(str(ZENOH_DIR / f"{name}.json5"))
        acl = json.loads(cfg.get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        # the command keys are granted only through the operators' policy
        granted = {r["id"] for p in acl["policies"] if p["subjects"] == ["operators"]
                   for r in acl["rules"] if r["id"] in p["rules"]}
        for rule in acl["rules"]:
            if any(k.endswith(("/goal", "/field", "/cmd")) for k in rule["key_exprs"]):
                assert rule["id"] in granted
            assert not any(k.endswith("/sim") or k.endswith("**") for k in rule["key_exprs"])
        # the same transport limits as the built-in configuration (test_bus_limits.py
        # shows them biting), shared memory off
        assert TransportLimits.of(cfg) == DEFAULT_LIMITS
    for name in ("client-tls", "client-mtls"):
        cfg = zenoh.Config.from_file(str(ZENOH_DIR / f"{name}.json5"))
        lim = TransportLimits.of(cfg)
        assert lim.max_message_bytes == DEFAULT_LIMITS.max_message_bytes
        assert lim.shared_memory is False


def test_without_credentials_no_session(rig_tls):
    rig = rig_tls
    assert cannot_open(rig.config(None))                                # no user at all
    wrong = rig.config("operator")
    wrong.insert_json5("transport/auth/usrpwd/password", '"wrong"')
    assert cannot_open(wrong)                                           # wrong password
    assert cannot_open(rig.config("nobody"))                            # unknown user
    no_ca = rig.config("operator")
    no_ca.insert_json5("transport/link/tls/root_ca_certificate", "null")
    assert cannot_open(no_ca)                                           # rig not trusted
    plain = rig.config("operator")
    plain.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{rig.port}"]))
    assert cannot_open(plain)                                           # no TCP listener
    assert not cannot_open(rig.config("operator"))                      # the right ones do


def test_logged_in_viewer_watches_but_cannot_command(rig_tls):
    rig = rig_tls
    with zenoh.open(rig.config("viewer")) as viewer:
        states = watch_state(viewer)
        assert len(states) > 10 and states[-1]["mode"] == "idle"
        assert alive(viewer) == 1
        for key, req in (("cmd", {"cmd": "stop"}), ("goal", {"target": ACROSS,
                                                              "field": FIELD}),
                         ("field", FIELD), ("sim", {"inject": "disconnect"})):
            assert command(viewer, key, req) == [], key
    assert rig.mode() == "idle"          # the viewer's stop and goal never reached the loop
    # the command line says so too: no daemon answers this user
    out = subprocess.run([sys.executable, "-m", "shovel.daemon", "cmd", "stop", "--json",
                          "--zenoh-config", str(rig.client_file("viewer")),
                          "--connect", rig.endpoint], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and json.loads(out.stdout)["error"] == "no_daemon", out


def test_operator_commands(rig_tls):
    rig = rig_tls
    with zenoh.open(rig.config("operator")) as op:
        assert command(op, "cmd", {"cmd": "stop"})[0]["accepted"] is True
        assert rig.mode() == "stopped"
        assert command(op, "cmd", {"cmd": "arm"})[0]["accepted"] is True
        assert rig.mode() == "idle"
        assert len(watch_state(op)) > 10
        assert command(op, "sim", {"inject": "disconnect"}) == []   # not even operators
    out = subprocess.run([sys.executable, "-m", "shovel.daemon", "cmd", "hold", "--json",
                          "--zenoh-config", str(rig.client_file("operator")),
                          "--connect", rig.endpoint], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and json.loads(out.stdout)["ok"] is True, out


def test_viewer_cannot_impersonate_the_rig(rig_tls):
    """A logged-in user outside the ACL can neither answer commands meant for the rig nor
    publish a forged state to the others."""
    rig = rig_tls
    with zenoh.open(rig.config("viewer")) as viewer, \
            zenoh.open(rig.config("operator")) as op:
        fake = viewer.declare_queryable(
            f"shovel/{RIG}/cmd",
            lambda q: q.reply(q.key_expr, json.dumps({"accepted": True, "reason": "forged"})))
        forged = viewer.declare_publisher(f"shovel/{RIG}/state")
        got: list[dict] = []
        sub = op.declare_subscriber(f"shovel/{RIG}/state",
                                    lambda s: got.append(json.loads(s.payload.to_string())))
        time.sleep(0.3)
        for _ in range(20):
            forged.put(json.dumps({"mode": "arrived", "forged": True}))
            time.sleep(0.02)
        replies = command(op, "cmd", {"cmd": "hold"})
        fake.undeclare()
        sub.undeclare()
    assert len(replies) == 1 and "forged" not in replies[0]["reason"]
    assert len(got) > 10 and not any(s.get("forged") for s in got)


def test_mtls_certificate_is_the_identity(rig_mtls, pki):
    rig = rig_mtls
    assert cannot_open(rig.config(None))                            # no client certificate
    assert cannot_open(rig.config("operator", cert=str(pki / "other" / "operator")))
    for user in ("viewer", "intruder"):                             # valid cert, not operator
        with zenoh.open(rig.config(user)) as s:
            assert len(watch_state(s, 0.5)) > 5
            assert command(s, "cmd", {"cmd": "stop"}) == []
            assert command(s, "goal", {"target": ACROSS, "field": FIELD}) == []
    assert rig.mode() == "idle"
    with zenoh.open(rig.config("operator")) as op:
        r = command(op, "goal", {"target": ACROSS, "field": FIELD, "replace_field": True},
                    timeout=30)
        assert r and r[0]["accepted"] is True, r
        assert alive(op) == 1
        assert command(op, "cmd", {"cmd": "hold"})[0]["accepted"] is True


def test_a_connection_that_never_logs_in_is_closed_after_accept_timeout(rig_tls, pki):
    """A connection that completes TLS but never logs in holds one of the accept_pending
    handshake slots only for accept_timeout (Zenoh's default would be 10 s, 100 at once).
    (A TCP connection that does not even start TLS is closed by Zenoh's own TLS handshake
    timeout, 10 s, which no setting changes; it holds no handshake slot.)"""
    import socket
    import ssl

    ctx = ssl.create_default_context(cafile=str(pki / "tls" / "ca.pem"))
    s = ctx.wrap_socket(socket.create_connection(("127.0.0.1", rig_tls.port)),
                        server_hostname="127.0.0.1")
    s.settimeout(10)
    t0 = time.monotonic()
    assert s.recv(16) == b""
    assert time.monotonic() - t0 < DEFAULT_LIMITS.accept_timeout_ms / 1000 + 1.5
    s.close()


@contextmanager
def over_the_cap(rig: Rig, user: str, reference, cap: int = 8):
    """Open ``cap + 2`` sessions as ``user``, each subscribing to the state; yields how
    many states each got in a 2 s window (~66 at 0.03 s a cycle), with the sessions still
    open, and how many ``reference`` (a session under no cap) got in the same window: the
    daemon's own rate, which a busy machine lowers for every watcher alike."""
    got: dict[int, list] = {}
    ref: list = []
    sessions = []
    reference.declare_subscriber(f"shovel/{RIG}/state", lambda smp: ref.append(1))
    try:
        for k in range(cap + 2):
            got[k] = []
            try:
                v = zenoh.open(rig.config(user))
            except zenoh.ZError:
                continue                         # refused outright: also a cut-off
            sessions.append(v)
            v.declare_subscriber(f"shovel/{RIG}/state",
                                 lambda smp, k=k: got[k].append(smp.payload.to_bytes()))
            time.sleep(0.2)
        time.sleep(1.0)
        start, ref_start = {k: len(v) for k, v in got.items()}, len(ref)
        time.sleep(2.0)   # a window after the last one opened: a cut-off session
        #                   reconnects, and gets a few states before it is cut off again
        counts = [len(got[k]) - start[k] for k in sorted(got)]
        yield counts, len(ref) - ref_start
    finally:
        for v in sessions:
            v.close()


def watching(counts: list[int], ref: int) -> bool:
    """Every session got (nearly) what the uncapped reference got."""
    return ref > 20 and all(n >= 0.8 * ref for n in counts)


def cut_off(counts: list[int], ref: int) -> bool:
    """Every session was connected for under a third of the window (a cut-off one
    reconnects about once a second and is closed again as its link comes up)."""
    return all(n < ref / 3 for n in counts)


def test_a_user_over_the_session_cap_is_cut_off_and_an_operator_still_stops(rig_mtls):
    """With mutual TLS a session's user is its certificate: a viewer opening session after
    session gets [bus] max_sessions_per_user (8) of them, the next ones are closed by the
    daemon, and an operator still logs in and stops the rig (docs/security.md)."""
    rig = rig_mtls
    with zenoh.open(rig.config("viewer")) as first, \
            over_the_cap(rig, "viewer", first, cap=7) as (counts, ref):
        assert watching(counts[:7], ref), (counts, ref)      # with `first`, 8 watch
        assert cut_off(counts[7:], ref), (counts, ref)       # the rest are cut off
        assert len(watch_state(first, 0.3)) > 3              # the first one never was
        with zenoh.open(rig.config("operator")) as op:       # same address, another user
            assert command(op, "cmd", {"cmd": "stop"})[0]["accepted"] is True
            assert command(op, "cmd", {"cmd": "arm"})[0]["accepted"] is True


def at_second_address(rig: Rig, user: str) -> zenoh.Config:
    """``user``'s config, connecting from 127.0.0.2 (another client address)."""
    cfg = rig.config(user)
    cfg.insert_json5("connect/endpoints", json.dumps([f"{rig.endpoint}#bind=127.0.0.2:0"]))
    return cfg


def test_with_logins_the_session_cap_is_per_client_address(rig_tls):
    """Zenoh does not tell the daemon a ``usrpwd`` login's user name, so with rig-tls.json5
    the cap counts the sessions of one client address: 127.0.0.1 is cut off past 8, an
    operator connecting from 127.0.0.2 gets in."""
    rig = rig_tls
    with zenoh.open(at_second_address(rig, "viewer")) as other, \
            over_the_cap(rig, "viewer", other) as (counts, ref):
        assert watching(counts[:8], ref) and cut_off(counts[8:], ref), (counts, ref)
        cfg = at_second_address(rig, "operator")
        with zenoh.open(cfg) as op:
            assert command(op, "cmd", {"cmd": "hold"})[0]["accepted"] is True
