"""Who may command which rig of a fleet: ``shovel router`` with the shipped
``config/zenoh/router-tls.json5`` (TLS, logins, the ACL by user name) or
``router-mtls.json5`` (client certificates, the ACL by CN), the rigs "north" and "south"
with ``rig-fleet-tls.json5`` / ``rig-fleet-mtls.json5`` (no listener: the router is their
only way in), the users with ``client-tls.json5`` / ``client-mtls.json5``. Only the files'
``/etc/shovel/`` paths, the port and the logins (or certificates) are filled in;
certificates come from the shipped ``make-certs.sh``.

alice may command north only, bob south only, carol only watches.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from fleet_harness import WatchAll, field_file, shovel, start_all
from rig_watch import Recorder

from shovel.config import CONFIG_DIR
from shovel.daemon.bus import BusClient
from shovel.daemon.spawn import DaemonProcess, RouterProcess, free_endpoint

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # real daemons and a router in subprocesses

ZENOH_DIR = CONFIG_DIR / "zenoh"
USERS = {"rig-north": "n-secret-1", "rig-south": "s-secret-2", "alice": "a-secret-3",
         "bob": "b-secret-4", "carol": "c-secret-5"}


def filled(name: str, pki: Path, port: int, out: Path, user: str | None = None) -> Path:
    """The shipped ``config/zenoh/NAME.json5`` with its paths under ``pki``, on ``port``,
    logging in as ``user``."""
    text = (ZENOH_DIR / f"{name}.json5").read_text()
    assert "/etc/shovel/" in text
    text = text.replace("/etc/shovel/", f"{pki}/")
    for ep in ("tls/[::]:7447", "tls/router.local:7447", "tls/rig.local:7447"):
        text = text.replace(ep, f"tls/127.0.0.1:{port}")
    if user is not None:
        for shipped in ('user: "operator", password: "CHANGE-ME"',
                        'user: "rig-north", password: "CHANGE-ME"'):
            text = text.replace(shipped, f'user: "{user}", password: "{USERS[user]}"')
        for shipped in ("tls/operator.", "tls/rig-north."):   # client certificates
            text = text.replace(shipped, f"tls/{user}.")
        assert f'user: "{user}"' in text or f"tls/{user}.pem" in text
    p = out / f"{name}-{user or 'router'}.json5"
    p.write_text(text)
    return p


@pytest.fixture(scope="module", params=["tls", "mtls"])
def fleet(request, tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command")
    kind = request.param
    d = tmp_path_factory.mktemp(f"fleet-{kind}")
    subprocess.run(["sh", str(ZENOH_DIR / "make-certs.sh"), str(d / "tls"),
                    "IP:127.0.0.1,DNS:localhost", *USERS], check=True, capture_output=True,
                   timeout=60, env={**os.environ, "SERVER": "router"})
    assert (d / "tls" / "router.pem").is_file()
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    port = int(free_endpoint().rsplit(":", 1)[1])
    endpoint = f"tls/127.0.0.1:{port}"
    router = RouterProcess(d / "router", endpoint=endpoint,
                           zenoh_config=filled(f"router-{kind}", d, port, d)).start()
    clients = {u: filled(f"client-{kind}", d, port, d, u) for u in ("alice", "bob", "carol")}
    rigs = {name: DaemonProcess(d / name, rig=name, endpoint=endpoint, listen=False,
                                zenoh_config=filled(f"rig-fleet-{kind}", d, port, d,
                                                    f"rig-{name}"),
                                client_config=clients["carol"])
            for name in ("north", "south")}
    try:
        start_all(list(rigs.values()))
        yield router, rigs, clients, d, kind
    finally:
        for rig in rigs.values():
            rig.kill()
        router.kill()


def as_user(fleet, user: str, *args: str) -> list[str]:
    router, _, clients, _, _ = fleet
    return [*args, "--connect", router.endpoint, "--zenoh-config", str(clients[user])]


def mode_of(fleet, rig: str) -> str:
    router, rigs, clients, _, _ = fleet
    with BusClient(rig, [router.endpoint], str(clients["carol"])) as c:
        return Recorder(c).last(10.0)["mode"]


def test_everyone_logged_in_watches_every_rig(fleet):
    router, rigs, clients, _, _ = fleet
    watch = WatchAll(router.endpoint, "--zenoh-config", str(clients["carol"]))
    try:
        _, table = watch.wait(lambda t: set(t) == {"north", "south"} and all(
            t[r]["mode"] is not None for r in t), 30.0, what="north and south with states")
        assert all(table[r]["mode"] == "idle" for r in table)
    finally:
        watch.close()


def test_an_operator_commands_only_the_rig_the_acl_gives_them(fleet):
    _, _, _, d, _ = fleet
    # alice's stop reaches north, and north stops
    p = shovel(*as_user(fleet, "alice", "cmd", "stop", "--json", "--rig", "north"))
    assert p.returncode == 0 and json.loads(p.stdout)["accepted"], p.stderr
    assert mode_of(fleet, "north") == "stopped"
    # her stop and her goal to south reach nothing: no reply, exit 2, south untouched
    p = shovel(*as_user(fleet, "alice", "cmd", "stop", "--timeout", "2", "--rig", "south"))
    assert p.returncode == 2 and "no_daemon" in p.stderr, (p.stdout, p.stderr)
    p = shovel(*as_user(fleet, "alice", "goal", "12", "420.65", "--field",
                        str(field_file(d)), "--rig", "south"), timeout=90)
    assert p.returncode == 2 and "no_daemon" in p.stderr, (p.stdout, p.stderr)
    assert mode_of(fleet, "south") == "idle"
    # bob's reaches south; carol's reach neither
    p = shovel(*as_user(fleet, "bob", "cmd", "stop", "--json", "--rig", "south"))
    assert p.returncode == 0 and json.loads(p.stdout)["accepted"], p.stderr
    assert mode_of(fleet, "south") == "stopped"
    for rig in ("north", "south"):
        p = shovel(*as_user(fleet, "carol", "cmd", "reset", "--timeout", "2", "--rig", rig))
        assert p.returncode == 2 and "no_daemon" in p.stderr, (p.stdout, p.stderr)
        assert mode_of(fleet, rig) == "stopped"
    # and alice's arm (the stop latches: only arm re-arms) brings north back, south stays
    # as bob left it
    p = shovel(*as_user(fleet, "alice", "cmd", "arm", "--json", "--rig", "north"))
    assert p.returncode == 0 and json.loads(p.stdout)["accepted"], p.stderr
    assert mode_of(fleet, "north") != "stopped"
    assert mode_of(fleet, "south") == "stopped"


def test_a_rig_cannot_pose_as_another(fleet):
    """south's login (or certificate) may publish and answer on south's keys only: a
    session as rig-south publishing north's state or answering north's stop is dropped."""
    import zenoh

    router, _, clients, d, kind = fleet
    cfg = zenoh.Config.from_file(str(filled(f"client-{kind}", d, int(router.endpoint.rsplit(
        ":", 1)[1]), d, "rig-south")))
    forged = zenoh.open(cfg)
    try:
        q = forged.declare_queryable("shovel/north/cmd", lambda query: query.reply(
            query.key_expr, json.dumps({"accepted": True, "reason": "forged"})))
        with BusClient("north", [router.endpoint], str(clients["carol"])) as c:
            rec = Recorder(c)
            rec.last(10.0)
            for _ in range(20):
                forged.put("shovel/north/state", json.dumps({"mode": "forged"}))
            time.sleep(1.0)
            assert all(s.get("mode") != "forged" for s in rec.states)
        p = shovel(*as_user(fleet, "alice", "cmd", "hold", "--json", "--rig", "north"))
        assert p.returncode == 0, p.stderr
        assert json.loads(p.stdout).get("reason") != "forged"
        q.undeclare()
    finally:
        forged.close()
