"""The fleet table of ``shovel watch --all`` (daemon/fleet.py), the shipped fleet files and
``shovel router``'s refusals; no daemon (the fleet itself: test_fleet.py)."""

from __future__ import annotations

import json

import pytest
import zenoh

from shovel.config import CONFIG_DIR
from shovel.config.errors import BusError
from shovel.daemon.cli import main
from shovel.daemon.fleet import STALE_AFTER, FleetView, rig_of
from shovel.daemon.router import Router

ZENOH_DIR = CONFIG_DIR / "zenoh"


def state(mode: str = "idle", plane=(1.0, 2.0), goal=None, faults: int = 0, fault=None):
    return {"mode": mode, "plane": list(plane), "goal": goal, "faults": faults,
            "fault": fault}


def test_rig_of_keys():
    assert rig_of("shovel/north/state") == "north"
    assert rig_of("shovel/north/alive") == "north"
    assert rig_of("other/north/state") is None
    assert rig_of("shovel") is None
    assert rig_of("shovel//state") is None


def test_a_rig_is_listed_while_its_token_is_there():
    v = FleetView()
    v.alive("south", 0.0)
    v.alive("north", 0.0)
    v.state("north", state("moving", goal={"id": 3, "status": "moving",
                                           "target": [12, 420.65]}), 1.0)
    assert v.rigs() == ["north", "south"]
    lines = v.render(1.0).splitlines()
    assert lines[0].split() == ["rig", "mode", "position", "goal", "faults"]
    assert lines[1].split()[:2] == ["north", "moving"]
    assert "(1.00, 2.00)" in lines[1] and "3 moving (12.00, 420.65)" in lines[1]
    assert lines[2].split()[0] == "south" and "no state yet" in lines[2]
    v.gone("north")
    assert v.rigs() == ["south"]
    v.gone("south")
    assert v.render(2.0).splitlines()[1] == "(no rig alive)"
    # a state after the token went (a late sample) does not bring the rig back
    v.state("north", state(), 3.0)
    assert v.rigs() == []


def test_a_state_before_the_token_is_kept_for_its_line():
    v = FleetView()
    v.state("r1", state("arrived"), 0.0)
    assert v.rigs() == []
    v.alive("r1", 0.1)
    assert v.to_json(0.5)["rigs"]["r1"]["mode"] == "arrived"
    assert v.to_json(0.5)["rigs"]["r1"]["age"] == 0.5


def test_faults_and_a_stale_state_show():
    v = FleetView()
    v.alive("r1", 0.0)
    v.state("r1", state("fault", faults=2, fault="stale_reading"), 0.0)
    text = v.render(0.1)
    assert "2 FAULT stale_reading" in text and "old" not in text
    assert f"state {STALE_AFTER + 3:.0f} s old" in v.render(STALE_AFTER + 3)
    j = v.to_json(1.0)
    assert j == {"rigs": {"r1": {"age": 1.0, "mode": "fault", "plane": [1.0, 2.0],
                                 "goal": None, "faults": 2, "fault": "stale_reading"}}}
    json.dumps(j)


@pytest.mark.parametrize("kind", ["tls", "mtls"])
def test_shipped_fleet_files_lock_down(kind):
    r = zenoh.Config.from_file(str(ZENOH_DIR / f"router-{kind}.json5"))
    assert json.loads(r.get_json("mode")) == "router"
    assert json.loads(r.get_json("access_control/enabled")) is True
    assert json.loads(r.get_json("access_control/default_permission")) == "deny"
    assert json.loads(r.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(r.get_json("scouting/multicast/enabled")) is False
    assert json.loads(r.get_json("scouting/gossip/enabled")) is False
    assert json.loads(r.get_json("transport/shared_memory/enabled")) is False
    rules = {x["id"]: x for x in json.loads(r.get_json("access_control/rules"))}
    # nobody may reach a rig's fault injection through the router
    assert not any("sim" in k for x in rules.values() for k in x["key_exprs"])
    subjects = {x["id"]: x for x in json.loads(r.get_json("access_control/subjects"))}
    who = "usernames" if kind == "tls" else "cert_common_names"
    assert subjects["north operators"][who] == ["alice"]
    assert subjects["rig north"][who] == ["rig-north"]
    if kind == "mtls":
        assert json.loads(r.get_json("transport/link/tls/enable_mtls")) is True
    rig = zenoh.Config.from_file(str(ZENOH_DIR / f"rig-fleet-{kind}.json5"))
    assert json.loads(rig.get_json("mode")) == "peer"
    assert json.loads(rig.get_json("listen/endpoints")) == []   # the router is the way in
    assert json.loads(rig.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(rig.get_json("transport/shared_memory/enabled")) is False


def test_router_refuses_a_file_not_in_router_mode():
    with pytest.raises(BusError, match="needs mode: \"router\""):
        Router(file=str(ZENOH_DIR / "rig-tls.json5"))
    assert Router(["tcp/127.0.0.1:0"]).endpoints() == ["tcp/127.0.0.1:0"]


def test_router_cli_errors_exit_2(capsys):
    assert main(["router", "--zenoh-config", str(ZENOH_DIR / "rig-tls.json5")]) == 2
    assert "bus_error: " in capsys.readouterr().err
    assert main(["router", "--max-sessions", "0"]) == 2
    assert "--max-sessions must be at least 1" in capsys.readouterr().err
    assert main(["router", "--max-sessions-per-user", "-1"]) == 2
    assert main(["router", "--zenoh-config", str(ZENOH_DIR / "router-tls.json5"),
                 "--max-sessions", "9"]) == 2
    assert "transport/unicast/max_sessions" in capsys.readouterr().err


def test_run_connect_overrides_the_rig_files(cfg):
    from dataclasses import replace

    from shovel.daemon.daemon import DaemonSettings

    assert DaemonSettings.from_config(cfg).connect == list(cfg.bus.connect)
    fleet_cfg = replace(cfg, bus=replace(cfg.bus, connect=("tcp/10.0.0.2:7447",)))
    assert DaemonSettings.from_config(fleet_cfg).connect == ["tcp/10.0.0.2:7447"]
    s = DaemonSettings.from_config(fleet_cfg, connect=["tcp/127.0.0.1:9"])
    assert s.connect == ["tcp/127.0.0.1:9"]
    # a Zenoh file and no --listen: the file's endpoints (listen None), no crash in the bus
    s = DaemonSettings.from_config(cfg, zenoh_file=str(ZENOH_DIR / "rig-fleet-tls.json5"))
    assert s.listen is None


def test_the_name_check_asks_only_where_the_rig_connects():
    from shovel.daemon.bus import DaemonBus

    def handler(kind, payload):
        return {}

    # no connect endpoint: nothing to ask, at once
    assert DaemonBus("r1", handler, listen=None).check_name() is False
    # a router that is not there: the rig starts unchecked (Zenoh connects it later)
    free = "tcp/127.0.0.1:9"   # discard port: nothing listens on loopback
    assert DaemonBus("r1", handler, listen=None, connect=[free]).check_name() is False
