"""Issue 14, the safe command path, tried on the real daemon as an attacker and a fault
injector would: plain bus clients on the loopback rig (real Zenoh, real MCAP).

One daemon serves the scenarios in file order (each leaves the rig idle or stopped where
the next one expects it); the last test stops it and reads its log.

* a stop latches: it cancels every goal that arrived before it, queued or being planned,
  and the rig refuses goals (``stopped``) until ``arm``;
* a request refused for a timeout is never carried out afterwards;
* a frozen loop (SIGSTOP, a blocked phase) is the fault ``loop_stalled`` and the simulated
  amplifiers' watchdog drops the last command meanwhile;
* a goal's route is prepared off the loop: the loop keeps its rate while it is planned.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from rig_watch import ACROSS, FIELD, UNRELATED_MISSES, Recorder, log_records, running_rig

from shovel.config.rig import load_config
from shovel.planning.coarse.field import field_digest, parse_field

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

CFG = load_config()
STEP = CFG.step
BACK = [-12.0, 420.65]


def maze(n_walls: int = 10, extra: int = 40) -> dict:
    """FIELD's bounds with a maze of ``n_walls`` walls east of the start and ``extra``
    small blocks in the west: with turning radius 0.1 a route to (29.5, 420.65) of about
    35 000 sampled legs, about 1.8 M legs x obstacles (under ``max_route_work``), planned
    and prepared in a second or two."""
    obs = []
    for i, x in enumerate(np.linspace(5.0, 28.0, n_walls)):
        x = float(x)
        obs.append({"min": [x, 155.0], "max": [x + 1.0, 795.0]} if i % 2 == 0 else
                   {"min": [x, 45.0], "max": [x + 1.0, 685.0]})
    for k in range(extra):
        x, y = -28.0 + (k % 10) * 0.8, 110.0 + (k // 10) * 20.0
        obs.append({"min": [x, y], "max": [x + 0.5, y + 10.0]})
    return {"name": "maze", "bounds": FIELD["bounds"], "obstacles": obs}


MAZE_GOAL = {"target": [29.5, 420.65], "radius": 0.1}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with running_rig(tmp_path_factory.mktemp("command-path"), fault_injection=True) as r:
        d, c, rec = r
        assert c.query("field", FIELD)["accepted"]
        yield r


def query_at(c, kind: str, req: dict, out: list, timeout: float = 60.0) -> threading.Thread:
    """Send from a thread; append ``(reply, monotonic time of the reply)`` to ``out``."""
    def send() -> None:
        r = c.query(kind, req, timeout=timeout)
        out.append((r, time.monotonic()))
    t = threading.Thread(target=send, daemon=True)
    t.start()
    return t


def moving_to(c, rec: Recorder, target) -> dict:
    r = c.query("goal", {"target": target}, timeout=30)
    assert r["accepted"], r
    return rec.wait(lambda s: s["mode"] == "moving" and
                    max(abs(u) for u in s["inputs"].values()) > 0.1, 5, "moving")


def still_stopped(rec: Recorder, seconds: float) -> list[dict]:
    states = rec.during(seconds)
    assert len(states) > 0.5 * seconds / STEP, len(states)
    bad = [s for s in states if s["mode"] != "stopped" or any(s["inputs"].values())]
    assert not bad, bad[:2]
    return states


def arm(c, rec: Recorder) -> None:
    r = c.query("cmd", {"cmd": "arm"})
    assert r["accepted"] and r["mode"] == "idle", r
    rec.wait(lambda s: s["mode"] == "idle", 3, "idle after arm")


# -- 3: stop latches ---------------------------------------------------------------------
def test_stop_cancels_every_queued_goal_and_latches_until_arm(rig):
    d, c, rec = rig
    moving_to(c, rec, ACROSS)
    replies: list = []
    threads = [query_at(c, "goal", {"target": BACK if k % 2 else ACROSS}, replies)
               for k in range(8)]
    time.sleep(0.1)                          # all eight are on the daemon's queue
    stop = c.query("cmd", {"cmd": "stop"})
    stopped_at = time.monotonic()
    assert stop["accepted"] and stop["mode"] == "stopped", stop
    for t in threads:
        t.join(60)
    assert len(replies) == 8
    for r, at in replies:
        # refused as stopped, or started before the stop was served (its reply, sent by
        # another thread, may overtake the stop's by a few ms): then stopped by it
        assert (r["accepted"] and at < stopped_at + 0.2) or r.get("error") == "stopped", r
    assert sum(not r["accepted"] for r, _ in replies) >= 4    # most were still queued
    states = still_stopped(rec, 2.0)
    assert all(s["goal"] is None or s["goal"]["status"] != "moving" for s in states)
    # latched: a goal, hold and reset are refused with `stopped` and leave it stopped
    for kind, req in (("goal", {"target": BACK}), ("cmd", {"cmd": "hold"}),
                      ("cmd", {"cmd": "reset"})):
        r = c.query(kind, req, timeout=30)
        assert not r["accepted"] and r["error"] == "stopped" and "arm" in r["reason"], r
    still_stopped(rec, 0.5)
    arm(c, rec)
    moving_to(c, rec, BACK)                  # armed: it drives again
    assert c.query("cmd", {"cmd": "hold"})["accepted"]


def test_stop_while_a_goal_is_planned_cancels_it(rig):
    d, c, rec = rig
    assert c.query("field", maze())["accepted"]
    replies: list = []
    t = query_at(c, "goal", MAZE_GOAL, replies)
    time.sleep(0.3)                          # planning (it takes a second or more)
    stop = c.query("cmd", {"cmd": "stop"})
    assert stop["accepted"], stop
    t.join(60)
    (r, _), = replies
    assert not r["accepted"] and r["error"] == "stopped" and "cancelled" in r["reason"], r
    still_stopped(rec, 1.5)
    arm(c, rec)


# -- 1: nothing a goal costs runs on the loop --------------------------------------------
def test_the_loop_keeps_its_rate_while_a_large_goal_is_planned(rig):
    d, c, rec = rig
    before = rec.last()
    replies: list = []
    t = query_at(c, "goal", MAZE_GOAL, replies)
    states = rec.during(1.0)
    t.join(60)
    (r, _), = replies
    assert r["accepted"], r
    assert r["planning_ms"] > 300, r["planning_ms"]     # long enough to show a stall
    after = rec.wait(lambda s: s["mode"] == "moving", 5, "moving")
    states += [after]
    # the loop never stalled: no fault, no slot missed beyond the unrelated ones, no late
    # cycle over a few steps
    assert all(s["mode"] in ("idle", "moving") for s in states), {s["mode"] for s in states}
    assert after["missed"] - before["missed"] <= UNRELATED_MISSES, (before["missed"],
                                                                    after["missed"])
    assert max(s["timing"]["lateness"] for s in states) < 3 * STEP * 1e3
    assert c.query("cmd", {"cmd": "hold"})["accepted"]
    assert c.query("field", FIELD)["accepted"]


def test_a_route_over_the_work_bound_is_refused_with_its_reason(rig):
    d, c, rec = rig
    assert c.query("field", maze(extra=90))["accepted"]      # ~3.5 M legs x obstacles
    r = c.query("goal", MAZE_GOAL, timeout=60)
    assert not r["accepted"] and r["error"] == "route_too_complex", r
    assert "max_route_work" in r["reason"]
    assert rec.last()["mode"] == "idle"
    assert c.query("field", FIELD)["accepted"]


# -- 4: one named world model ------------------------------------------------------------
def field_id(rec: Recorder) -> dict:
    f = rec.last()["field"]
    assert set(f) == {"name", "digest", "version"} and len(f["digest"]) == 64, f
    return f


def test_every_state_names_the_active_field(rig):
    d, c, rec = rig
    before = field_id(rec)
    assert before["name"] == FIELD["name"]
    assert before["digest"] == field_digest(parse_field(FIELD))
    r = c.query("field", FIELD)                       # the same field again: a new version
    assert r["accepted"] and r["field_id"]["version"] == before["version"] + 1, r
    assert field_id(rec) == {**before, "version": before["version"] + 1}


def test_a_goal_with_another_field_is_refused_unless_it_replaces_it(rig):
    d, c, rec = rig
    before = field_id(rec)
    other = {**FIELD, "name": "fault-test-2",
             "obstacles": FIELD["obstacles"] + [{"min": [-20, 600], "max": [-18, 700]}]}
    r = c.query("goal", {"target": BACK, "field": other}, timeout=30)
    assert not r["accepted"] and r["error"] == "field_mismatch", r
    assert "replace_field" in r["reason"] and FIELD["name"] in r["reason"]
    assert field_id(rec) == before and rec.last()["mode"] == "idle"
    # a replacement refused by the field's own checks refuses the goal before planning
    inside = {**other, "obstacles": [{"min": [p - 1 for p in rec.last()["plane"]],
                                      "max": [p + 1 for p in rec.last()["plane"]]}]}
    r = c.query("goal", {"target": BACK, "field": inside, "replace_field": True}, timeout=30)
    assert not r["accepted"] and r["error"] == "start_in_obstacle", r
    assert field_id(rec) == before
    # asked to replace: the checks and reply of shovel/R/field, then planned on it
    r = c.query("goal", {"target": BACK, "field": other, "replace_field": True}, timeout=30)
    assert r["accepted"] and r["field"]["name"] == "fault-test-2", r
    now = field_id(rec)
    assert now["version"] == before["version"] + 1 and now["name"] == "fault-test-2"
    # ... and it stays the active field, said so in every reply and state
    r = c.query("goal", {"target": ACROSS}, timeout=30)
    assert r["accepted"] and r["field"] == now, r
    assert c.query("cmd", {"cmd": "hold"})["accepted"]
    assert c.query("field", FIELD)["accepted"]


def test_a_plan_made_on_an_older_field_is_refused_when_it_arrives(rig):
    d, c, rec = rig
    assert c.query("field", maze())["accepted"]
    replies: list = []
    t = query_at(c, "goal", MAZE_GOAL, replies)
    time.sleep(0.3)                                  # being planned on the maze
    newer = maze(extra=41)
    assert c.query("field", newer)["accepted"]       # replaced meanwhile
    t.join(60)
    (r, _), = replies
    assert not r["accepted"] and r["error"] == "field_changed", r
    assert field_id(rec)["digest"] == field_digest(parse_field(newer))
    assert all(s["mode"] == "idle" for s in rec.during(0.5))
    assert c.query("field", FIELD)["accepted"]


# -- 6: a goal refused after planning leaves the move going -------------------------------
def test_a_goal_refused_after_planning_leaves_the_move_going(rig):
    d, c, rec = rig
    here = rec.last()["plane"]
    target = BACK if here[0] > 0 else ACROSS
    moving = moving_to(c, rec, target)
    goal = moving["goal"]["id"]
    # across the block again, with a turning radius nothing fits: refused after planning
    blocked = ACROSS if here[0] < 4 else BACK          # the block (x 4 .. 8) in between
    r = c.query("goal", {"target": blocked, "radius": 60.0}, timeout=30)
    assert not r["accepted"] and r["error"] == "no_path", r
    states = rec.during(1.0)
    assert all(s["mode"] == "moving" and s["goal"]["id"] == goal for s in states)
    # a goal accepted mid-move takes over from where the rig is by then
    near = [states[-1]["plane"][0] + (1.5 if target[0] > 0 else -1.5), 420.65]
    r = c.query("goal", {"target": near}, timeout=30)
    assert r["accepted"], r
    s = rec.wait(lambda s: s["mode"] in ("arrived", "fault"), 30, "the new goal's arrival")
    assert s["mode"] == "arrived" and s["goal"]["id"] == r["id"], s
    assert np.allclose(s["plane"], near, atol=0.5), s["plane"]


# -- 7: degenerate geometry --------------------------------------------------------------
@pytest.mark.parametrize("request_, error, words", [
    ({"target": BACK, "replace_field": True,
      "field": {**FIELD, "obstacles": [{"min": [-20, 600], "max": [-20, 700]}]}},
     "invalid_field", "zero extent"),
    ({"target": [0.0, 700.0], "replace_field": True,     # a wall flush with both bounds
      "field": {**FIELD, "obstacles": [{"min": [-30, 600], "max": [30, 610]}]}},
     "no_path", "no collision-free route"),
    ({"target": BACK, "radius": 1e308}, "invalid_goal", "largest coordinate"),
    ({"target": BACK, "radius": 1e-300}, "invalid_field", "resolution"),
])
def test_degenerate_geometry_is_refused_with_its_reason(rig, request_, error, words):
    d, c, rec = rig
    r = c.query("goal", request_, timeout=30)
    assert not r["accepted"] and r["error"] == error and words in r["reason"], r
    assert all(s["mode"] in ("idle", "arrived") for s in rec.during(0.3))
    assert c.query("field", FIELD)["accepted"]


# -- 2: refused means not carried out ----------------------------------------------------
def test_a_request_refused_for_a_timeout_is_never_carried_out(rig):
    d, c, rec = rig
    frozen: list = []
    t = query_at(c, "sim", {"inject": "freeze", "ms": 3000}, frozen)
    time.sleep(0.2)
    r = c.query("goal", {"target": ACROSS}, timeout=30)   # the loop cannot answer in 2 s
    assert not r["accepted"] and r["error"] == "timeout" and "not carried out" in r["reason"]
    t.join(10)
    assert frozen[0][0]["accepted"]
    rec.wait_fault("loop_stalled", 5)
    assert c.query("cmd", {"cmd": "reset"})["accepted"]
    states = rec.during(2.0)
    assert states and all(s["mode"] == "idle" for s in states), {s["mode"] for s in states}


# -- 5: a frozen daemon is a fault, and the command does not stay applied ---------------
def test_sigstop_mid_move_is_loop_stalled_and_the_amplifiers_drop_the_command(rig):
    d, c, rec = rig
    here = rec.last()["plane"]
    moving = moving_to(c, rec, BACK if here[0] > 0 else ACROSS)
    rec.wait(lambda s: s["cycle"] > moving["cycle"] + 10, 3)
    last = rec.last()
    d.signal(signal.SIGSTOP)
    time.sleep(2.0)
    d.signal(signal.SIGCONT)
    s = rec.wait(lambda s: s["mode"] == "fault", 5, "the stall's fault")
    assert s["fault"] == "loop_stalled" and not any(s["inputs"].values()), s
    f = rec.wait_fault("loop_stalled", 5)
    assert "late" in f["message"]
    # 2 s of the last command would be ~5 deg or ~40 mm; the watchdog (0.1 s) and the
    # coasting after it leave a fraction of a degree, a few mm
    moved = np.abs(np.subtract(s["plane"], last["plane"]))
    assert moved[0] < 1.0 and moved[1] < 8.0, (last["plane"], s["plane"])
    assert c.query("cmd", {"cmd": "reset"})["accepted"]
    rec.wait(lambda s: s["mode"] == "idle", 3)


# -- 8: the default rig composes ---------------------------------------------------------
def test_the_default_rig_composes_plain_run_then_the_fields_goal(tmp_path):
    """Plain ``shovel run`` (the shipped rig: the loopback arm powers on mid-travel, above
    the default field) and ``shovel goal`` to the field's goal: the route enters the field
    from where the arm is, and it arrives."""
    from shovel.daemon.spawn import DaemonProcess
    from shovel.planning.coarse.field import load_field

    field = load_field(CFG.field_path)
    with DaemonProcess(tmp_path / "logs") as d:
        with d.client() as c:
            s = Recorder(c).last()
            assert s["mode"] == "idle" and s["field"]["name"] == field.name, s
        out = subprocess.run([sys.executable, "-m", "shovel.daemon", "goal",
                              *map(str, field.goal.tolist()), "--wait", "--json",
                              "--timeout", "120", "--connect", d.endpoint],
                             capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert '"arrived": true' in out.stdout


@pytest.mark.parametrize("where, words", [(["500", "16"], "outside its travel"),
                                          (["3", "30"], "inside obstacle 0")])
def test_a_sim_start_outside_the_travel_or_in_an_obstacle_is_refused_at_start(tmp_path,
                                                                             where, words):
    out = subprocess.run([sys.executable, "-m", "shovel.daemon", "run", "--log-dir",
                          str(tmp_path), "--listen", "tcp/127.0.0.1:0", "--sim-start",
                          *where], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and words in out.stderr, out.stderr[-2000:]
    assert "ready" not in out.stderr


def test_the_log_tells_it(rig):
    """Runs last: stop the daemon, then read the log: the cancelled request, the stall."""
    d, c, rec = rig
    assert d.terminate() == 0
    msgs, finalized = log_records(d.log_dir, {"/log", "/fault", "/goal", "/field"})
    assert all(finalized)
    logs = [m.data for m in msgs if m.topic == "/log"]
    assert any(x.get("event") == "request_cancelled" and x.get("kind") == "prepare_goal"
               for x in logs)
    faults = [m.data for m in msgs if m.topic == "/fault"]
    assert sum(x["kind"] == "loop_stalled" for x in faults) >= 2
    # every field change is logged whole with its identity; every plan names its field
    fields = [m.data for m in msgs if m.topic == "/field"]
    versions = [f["version"] for f in fields]
    assert versions == list(range(1, len(versions) + 1)) and len(versions) >= 8
    assert all(f["digest"] == field_digest(parse_field(f["field"])) for f in fields)
    plans = [m.data for m in log_records(d.log_dir, {"/plan"})[0]]
    assert plans and all(p["field_id"]["version"] in versions for p in plans)
    # and `shovel log plot` draws each move over the field it was planned on
    from shovel.daemon.logview import plans_by_field

    by = {"/plan": plans}
    groups = plans_by_field(by)
    assert len(groups) >= 2 and sum(len(g[2]) for g in groups) == len(plans)
    out = subprocess.run([sys.executable, "-m", "shovel.daemon", "log", "plot",
                          str(d.log_paths()[0]), str(d.log_dir / "plot.png")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and (d.log_dir / "plot.png").stat().st_size > 10_000, out
