"""A fleet (issue 21): one ``shovel router`` and three loopback rigs connected to it, each
under its own name, commanded and watched through the router by the ``shovel`` commands
as a user runs them. Real processes, real Zenoh on loopback ports, scouting off.

The tests share the fleet and run in this file's order: goals by name, then the router
killed and restarted (the rigs run on, safe, and every rig's state flows again), then one
rig killed (``watch --all`` drops it within a second).
"""

from __future__ import annotations

import configparser
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from fleet_harness import WatchAll, field_file, shovel, start_all
from rig_watch import MID_TRAVEL, Recorder
from test_daemon_e2e import Datagrams
from test_who_may import verify_unit

from shovel.daemon.spawn import DaemonProcess, RouterProcess, free_endpoint

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # real daemons and a router in subprocesses

RIGS = ("r1", "r2", "r3")
#: a different goal per rig, all in rig_watch.FIELD around the start (0, 420.65)
TARGETS = {"r1": [12.0, 420.65], "r2": [-12.0, 420.65], "r3": [0.0, 600.0]}
#: how soon a rig's state must flow again through a restarted router: Zenoh retries a
#: lost connect endpoint after 1 s, then 2 s, 4 s (connect/retry, DEFAULT_CONFIG.json5);
#: measured ~1.5 s idle, room for a loaded 2-core machine
BACK_WITHIN = 20.0


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    router = RouterProcess(d / "router").start()
    rigs = {name: DaemonProcess(d / name, rig=name, connect=[router.endpoint],
                                args=MID_TRAVEL) for name in RIGS}
    try:
        start_all(list(rigs.values()))
        yield router, rigs, d
    finally:
        for rig in rigs.values():
            rig.kill()
        router.kill()


def via(router: RouterProcess, rig: str) -> list[str]:
    return ["--rig", rig, "--connect", router.endpoint]


def test_watch_all_lists_every_rig_alive(fleet):
    router, rigs, _ = fleet
    p = shovel("watch", "--all", "--once", "--connect", router.endpoint)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert lines[0].split()[:2] == ["rig", "mode"]
    assert [ln.split()[0] for ln in lines[1:]] == list(RIGS)
    assert all(ln.split()[1] == "idle" for ln in lines[1:]), lines


def test_a_second_rig_under_a_name_alive_is_refused(fleet, tmp_path):
    router, rigs, _ = fleet
    p = shovel("run", "--rig", "r2", "--connect", router.endpoint, "--listen",
               free_endpoint(), "--log-dir", str(tmp_path))
    assert p.returncode == 2, p
    assert [ln for ln in p.stderr.splitlines() if "name_taken" in ln] == [
        f"shovel run: name_taken: another rig is alive as 'r2' at {router.endpoint} "
        f"(shovel/r2/alive): give this one another --rig name"], p.stderr
    assert "Traceback" not in p.stderr
    assert rigs["r2"].running()


def test_goals_reach_each_rig_by_name_through_the_router(fleet):
    router, rigs, d = fleet
    field = str(field_file(d))
    watch = WatchAll(router.endpoint)
    try:
        ids = {}
        for name, target in TARGETS.items():
            p = shovel("goal", *map(str, target), "--field", field, "--replace-field", "--json",
                       *via(router, name))
            assert p.returncode == 0, p.stderr
            reply = json.loads(p.stdout)
            assert reply["accepted"], reply
            ids[name] = reply["id"]

        def each_on_its_own_goal(table: dict) -> bool:
            return set(table) == set(RIGS) and all(
                (table[r]["goal"] or {}).get("target") == TARGETS[r] for r in RIGS)
        _, table = watch.wait(each_on_its_own_goal, 30.0, what="each rig on its own goal")
        assert {r: table[r]["goal"]["id"] for r in RIGS} == ids
        # every rig gets there: its own route, its own loop
        _, table = watch.wait(lambda t: all((t.get(r, {}).get("goal") or {}).get("status")
                                            == "arrived" for r in RIGS), 120.0,
                              what="every rig arrived")
        for r in RIGS:
            plane = table[r]["plane"]
            assert max(abs(a - b) for a, b in zip(plane, TARGETS[r], strict=True)) < 1.0
            assert table[r]["faults"] == 0
    finally:
        watch.close()
    # the one-rig watch and cmd reach a rig by name through the router too
    p = shovel("watch", "--once", "--json", *via(router, "r2"))
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["goal"]["target"] == TARGETS["r2"]
    p = shovel("cmd", "hold", "--json", *via(router, "r3"))
    assert p.returncode == 0 and json.loads(p.stdout)["accepted"], p.stderr
    # a name no rig has: a clear error, exit 2
    p = shovel("cmd", "stop", "--timeout", "2", *via(router, "nobody"))
    assert p.returncode == 2 and "no_daemon" in p.stderr, p.stderr


def test_rigs_run_on_safely_without_the_router_and_flow_again_when_it_is_back(fleet):
    router, rigs, d = fleet
    field = str(field_file(d))
    watch = WatchAll(router.endpoint)
    # r1 reached from its own endpoint (not through the router) all along
    with rigs["r1"].client() as direct:
        rec = Recorder(direct)
        try:
            watch.wait(lambda t: set(t) == set(RIGS), 30.0, what="all rigs")
            # r1 on its way back to the start when the router dies
            p = shovel("goal", "0", "420.65", "--field", field, "--replace-field", "--json",
                       *via(router, "r1"))
            assert p.returncode == 0 and json.loads(p.stdout)["accepted"], p.stderr
            goal = json.loads(p.stdout)["id"]
            rec.wait(lambda s: (s.get("goal") or {}).get("id") == goal
                     and s["mode"] == "moving", 10.0, "r1 moving")
            router.proc.send_signal(signal.SIGKILL)   # the router's machine fails
            router.wait(10)
            t_down = time.monotonic()
            # the watch, still running, sees the rigs go (their tokens came via the router)
            watch.wait(lambda t: not t, 15.0, after=t_down, what="an empty table")
            # r1 runs on: it arrives, no fault, its loop never stopped
            before = rec.last()
            s = rec.wait(lambda s: (s.get("goal") or {}).get("id") == goal
                         and s["goal"]["status"] == "arrived", 60.0, "r1 arrived")
            assert s["mode"] != "fault" and s["faults"] == 0
            assert all(x["mode"] != "fault" for x in rec.states)
            assert s["cycle"] > before["cycle"]
            assert all(r.running() for r in rigs.values())
            # the router back on the same endpoint: every rig's state flows again, to the
            # same watch process (its client session reconnects by itself)
            t_up = time.monotonic()
            router.start()
            t_back, table = watch.wait(
                lambda t: set(t) == set(RIGS) and all(
                    t[r]["age"] is not None and t[r]["age"] < 0.5 for r in RIGS),
                BACK_WITHIN, after=t_up, what="every rig's state after the restart")
            print(f"router restart: every rig's state back {t_back - t_up:.2f} s after "
                  f"the router was started again")
            # and they take commands again, by name
            for name in RIGS:
                p = shovel("cmd", "hold", "--json", *via(router, name))
                assert p.returncode == 0 and json.loads(p.stdout)["accepted"], p.stderr
        finally:
            watch.close()


def test_a_rig_killed_drops_from_watch_all_within_a_second(fleet):
    router, rigs, _ = fleet
    watch = WatchAll(router.endpoint, rate=20.0)
    try:
        watch.wait(lambda t: set(t) == set(RIGS), 30.0, what="all rigs")
        rigs["r3"].proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        t_gone, table = watch.wait(lambda t: "r3" not in t, 10.0, after=t_kill,
                                   what="a table without r3")
        print(f"rig killed: gone from watch --all after {t_gone - t_kill:.3f} s")
        assert t_gone - t_kill < 1.0
        assert set(table) == {"r1", "r2"}
        # the others stay, with fresh states
        _, table = watch.wait(lambda t: set(t) == {"r1", "r2"} and all(
            t[r]["age"] < 0.5 for r in t), 5.0, after=t_gone, what="r1 and r2 fresh")
    finally:
        watch.close()
    p = shovel("watch", "--all", "--once", "--connect", router.endpoint)
    assert p.returncode == 0, p.stderr
    assert [ln.split()[0] for ln in p.stdout.strip().splitlines()[1:]] == ["r1", "r2"]


ROUTER_UNIT = Path(__file__).resolve().parent.parent / "systemd" / "shovel-router.service"


def test_the_router_tells_systemd_ready_and_stopping_and_says_why_it_cannot_listen(tmp_path):
    notify = Datagrams()
    router = RouterProcess(tmp_path, env={"NOTIFY_SOCKET": "@" + notify.name})
    try:
        router.start()
        # a second router on the same port: one line, exit 2, STATUS= and ERRNO=
        p = subprocess.run([sys.executable, "-m", "shovel.daemon", "router", "--listen",
                            router.endpoint], capture_output=True, text=True, timeout=60,
                           env={**os.environ, "NOTIFY_SOCKET": "@" + notify.name})
        assert p.returncode == 2, p
        assert p.stderr.strip().splitlines() == [
            f"shovel router: listen_failed: cannot listen on {router.endpoint}: Address "
            f"already in use (errno 98; another process holds it (another `shovel run`?))"]
        assert router.terminate() == 0
        time.sleep(0.2)
    finally:
        router.kill()
        notify.close()
    ready = [line for _, line in notify.lines("READY")]
    assert ready == ["READY=1"]
    assert [line for _, line in notify.lines("ERRNO")] == ["ERRNO=98"]
    assert notify.lines("STOPPING")
    assert "stopping on SIGTERM" in router.stderr()


def test_the_router_unit_runs_with_logins_and_the_acl():
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(ROUTER_UNIT)
    assert unit["Service"]["ExecStart"].endswith(
        "shovel router --zenoh-config /etc/shovel/router.json5")
    assert unit["Unit"]["AssertPathExists"] == "/etc/shovel/router.json5"
    assert unit["Service"]["Type"] == "notify"
    verify_unit(ROUTER_UNIT)


def test_the_name_check_waits_for_a_stale_token_to_go():
    """A token under the rig's name that goes within the wait (the rig's own previous
    session timing out) lets it start; one that stays refuses it (in-process Zenoh)."""
    from shovel.config.errors import NameTaken
    from shovel.daemon.bus import DaemonBus, open_session
    from shovel.daemon.router import Router

    router = Router([free_endpoint()], max_sessions_per_user=0, say=lambda m: None)
    router.open()
    old = open_session(None, router.listen, "client")
    try:
        token = old.liveliness().declare_token("shovel/r9/alive")
        bus = DaemonBus("r9", lambda k, p: {}, listen=None, connect=router.listen)
        with pytest.raises(NameTaken, match="another rig is alive as 'r9'"):
            bus.check_name(wait=1.0)
        timer = threading.Timer(1.0, token.undeclare)
        timer.start()
        t0 = time.monotonic()
        assert bus.check_name(wait=10.0) is True
        assert 0.9 < time.monotonic() - t0 < 5.0
        timer.join()
    finally:
        old.close()
        router.close()
