"""Injected faults on a running daemon (loopback rig, real Zenoh, real MCAP).

One daemon serves the scenarios in turn; each starts a move across the field, breaks
something through the loopback rig's fault-injection key (``shovel/R/sim``), and checks
the reaction of docs/reliability.md: outputs at zero, the fault published on
``shovel/R/fault`` and in the state, the loop keeping its rate, recovery by ``reset``.
The last test stops the daemon and checks the MCAP log: every cycle the loop ran is
there, each fault was detected within its bound after its injection, and the outputs
written were zero from the fault's cycle until the reset.
"""

from __future__ import annotations

import math
import re
import signal

import pytest
from rig_watch import (
    FIELD,
    MID_TRAVEL,
    Recorder,
    assert_every_cycle,
    log_records,
    rig_file,
    running_rig,
    start_move,
    zero_outputs,
)

from shovel.config.rig import load_config
from shovel.daemon.spawn import DaemonProcess

pytestmark = [pytest.mark.slow, pytest.mark.e2e]   # the real daemon in a subprocess

CFG = load_config()
STEP = CFG.step
SAFETY = CFG.driver.safety
MAX_FALLBACK = CFG.daemon.max_fallback_cycles
#: fault injected -> (fault kind, most cycles from the injection to the fault)
EXPECTED = {
    "disconnect": ("link_lost", 1),
    "jump": ("encoder_jump", 1),
    "stale": ("stale_reading", math.ceil(SAFETY.max_age_s / STEP) + 1),
    "stuck": ("axis_stalled", math.ceil(SAFETY.stall_time_s / STEP) + 2),
    "solver": ("solver_failed", MAX_FALLBACK + 1),
}
#: at 0.03 s a cycle, the states that must arrive in a second even on a busy machine
RATE_FLOOR = 0.75 / STEP


@pytest.fixture(scope="module")
def shared_rig(tmp_path_factory):
    with running_rig(tmp_path_factory.mktemp("faults"), fault_injection=True) as r:
        yield r


@pytest.fixture
def rig(shared_rig):
    """The module's daemon, out of any fault an earlier test failed to clear (so that one
    failure is reported once, not again by every test after it)."""
    d, c, rec = shared_rig
    if rec.last()["mode"] == "fault":
        assert c.query("sim", {"clear": True})["accepted"]
        reset(c, rec)
    return shared_rig


def fault_state(rec: Recorder, kind: str, cycles: int) -> dict:
    s = rec.wait(lambda s: s["mode"] == "fault", timeout=cycles * STEP + 3.0,
                 what=f"{kind} fault")
    assert s["fault"] == kind, s["fault"]
    assert zero_outputs(s), s["inputs"]
    return s


def keeps_rate_with_zero_outputs(rec: Recorder) -> None:
    after = rec.during(1.0)
    assert len(after) >= RATE_FLOOR, f"only {len(after)} states in 1 s"
    cycles = [s["cycle"] for s in after]
    assert cycles == sorted(cycles)
    assert all(s["mode"] == "fault" and zero_outputs(s) for s in after)


def reset(c, rec: Recorder) -> dict:
    r = c.query("cmd", {"cmd": "reset"})
    assert r["accepted"], r
    return rec.wait(lambda s: s["mode"] == "idle", 3, "idle after reset")


@pytest.mark.parametrize("fault", ["disconnect", "stale", "jump", "stuck"])
def test_driver_fault_mid_move(rig, fault):
    d, c, rec = rig
    start_move(c, rec)
    r = c.query("sim", {"inject": fault, "axis": "shoulder"})
    assert r["accepted"], r
    kind, cycles = EXPECTED[fault]
    fault_state(rec, kind, cycles)
    keeps_rate_with_zero_outputs(rec)
    rec.wait_fault(kind)                                        # published on its key
    if fault in ("disconnect", "stale"):                       # still broken: no way out
        r = c.query("cmd", {"cmd": "reset"})
        assert not r["accepted"] and "reset failed" in r["reason"], r
        assert rec.last()["mode"] == "fault"
    assert c.query("sim", {"clear": True})["accepted"]
    s = reset(c, rec)
    assert s["fault"] is None or s["mode"] == "idle"
    start_move(c, rec)                                          # and it drives again
    assert c.query("cmd", {"cmd": "hold"})["accepted"]


def test_solver_fails_briefly_the_move_goes_on(rig):
    d, c, rec = rig
    start_move(c, rec)
    r = c.query("sim", {"inject": "solver", "cycles": MAX_FALLBACK // 2})
    assert r["accepted"], r
    seen = rec.during(1.0)
    status = [(s["cycle"], s["mode"], s["status"]) for s in seen]
    assert any(st == "fallback" for _, _, st in status), status   # the solver did fail
    assert all(m == "moving" for _, m, _ in status), status       # ... and the move went on
    assert len(seen) >= RATE_FLOOR, status
    assert any(st == "solved" for _, _, st in status[-5:]), status
    assert c.query("cmd", {"cmd": "hold"})["accepted"]


def test_solver_fails_for_long_safe_stop(rig):
    d, c, rec = rig
    start_move(c, rec)
    starve = 3 * MAX_FALLBACK
    assert c.query("sim", {"inject": "solver", "cycles": starve})["accepted"]
    kind, cycles = EXPECTED["solver"]
    s = fault_state(rec, kind, cycles)
    rec.wait_fault(kind)
    keeps_rate_with_zero_outputs(rec)
    rec.wait(lambda x: x["cycle"] > s["cycle"] + starve, starve * STEP + 3)
    reset(c, rec)
    assert rec.wait(lambda x: x["status"] == "hold", 3)


def test_log_holds_every_cycle_and_each_reaction(rig):
    """Runs last: stop the daemon, then read its log."""
    d, c, rec = rig
    assert d.terminate() == 0
    m = re.search(r"stopping \(SIGTERM\): .*cycles=(\d+)", d.stderr())
    assert m, d.stderr()[-2000:]
    loop_cycles = int(m.group(1))
    msgs, finalized = log_records(d.log_dir, {"/state", "/command", "/fault", "/log"})
    assert all(finalized)
    states = [x.data for x in msgs if x.topic == "/state"]
    assert_every_cycle([s["cycle"] for s in states])
    assert len(states) == loop_cycles                  # the loop's own count, every one
    commands = {x.data["cycle"]: x.data for x in msgs if x.topic == "/command"}
    assert len(commands) == loop_cycles
    injects = [x.data for x in msgs if x.topic == "/log" and x.data.get("event") == "inject"]
    faults = [x.data for x in msgs if x.topic == "/fault"]
    assert len(injects) == 6
    for inj in injects:
        kind, most = EXPECTED[inj["fault"]]
        after = [f for f in faults if f["cycle"] >= inj["cycle"]]
        if inj["fault"] == "solver" and inj["cycles"] <= MAX_FALLBACK:
            assert not after or after[0]["cycle"] > inj["cycle"] + inj["cycles"] + 5
            continue
        f = after[0]
        print(f"{inj['fault']:10s} injected in cycle {inj['cycle']}, {f['kind']} in cycle "
              f"{f['cycle']} (+{f['cycle'] - inj['cycle']}, bound {most})")
        assert f["kind"] == kind
        assert f["cycle"] - inj["cycle"] <= most, (inj, f)
        # from the fault's cycle until the reset, every output written or held is zero
        resumed = next(s["cycle"] for s in states
                       if s["cycle"] > f["cycle"] and s["mode"] != "fault")
        for k in range(f["cycle"], resumed):
            assert all(u == 0.0 for u in commands[k]["inputs"].values()), commands[k]
            assert states[k]["mode"] == "fault"


def test_sigkill_mid_move_leaves_every_cycle_up_to_the_last_chunk(tmp_path):
    d = DaemonProcess(tmp_path, args=MID_TRAVEL).start()
    try:
        with d.client() as c:
            rec = Recorder(c)
            start_move(c, rec)
            last = rec.during(0.5)[-1]["cycle"]
            d.signal(signal.SIGKILL)
            d.wait(10)
    finally:
        d.kill()
    msgs, finalized = log_records(tmp_path, {"/state", "/goal"})
    assert finalized == [False]
    cycles = [x.data["cycle"] for x in msgs if x.topic == "/state"]
    assert_every_cycle(cycles)
    flush = CFG.log.flush_interval
    assert cycles[-1] >= last - math.ceil(2 * flush / STEP) - 2, (cycles[-1], last)
    assert any(x.data.get("event") == "accepted" for x in msgs if x.topic == "/goal")


def test_field_for_tests_is_valid_for_the_rig():
    from shovel.planning.coarse.field import parse_field

    f = parse_field(FIELD)
    assert f.n == 1 and f.dim == len(CFG.plane)


def test_no_progress_is_a_fault(tmp_path):
    """Both plane axes stuck, the driver's own stall check off: only the loop's progress
    watch can tell that the rig goes nowhere."""
    cfg = rig_file(tmp_path, stall_time_s="0.0", progress_timeout="1.5")
    with DaemonProcess(tmp_path / "logs", config=cfg, fault_injection=True,
                       args=MID_TRAVEL) as d, d.client() as c:
        rec = Recorder(c)
        start_move(c, rec)
        for axis in CFG.plane:
            assert c.query("sim", {"inject": "stuck", "axis": axis})["accepted"]
        s = rec.wait(lambda s: s["mode"] == "fault", 1.5 + 3.0, "no_progress fault")
        assert s["fault"] == "no_progress" and zero_outputs(s), s
        assert "no progress" in rec.wait_fault("no_progress")["message"]
        assert c.query("sim", {"clear": True})["accepted"]
        reset(c, rec)
        start_move(c, rec)                      # the axes move again: no fault
        assert all(x["mode"] == "moving" for x in rec.during(1.0))


def test_goal_through_the_slot_never_hangs(tmp_path):
    """A goal whose route runs diagonally through the narrow passage's slot: the MPC
    livelocked there (solving, commanding, going nowhere) while the route touched a
    corner on each side of the slot and its tightened corridor was empty (issue 18). The
    daemon now plans with the controller's clearance, and the goal arrives; the
    no_progress fault stays the guard that a goal never stays ``moving`` past the
    progress timeout."""
    timeout = 3.0
    cfg = rig_file(tmp_path, progress_timeout=str(timeout))
    start, target = [4.796819786168172, 42.9045857072358], [6.269968059589478, 5.058154302548213]
    with DaemonProcess(tmp_path / "logs", config=cfg,
                       args=["--sim-start", *map(str, start)]) as d, d.client() as c:
        rec = Recorder(c)
        r = c.query("goal", {"target": target}, timeout=30)
        assert r["accepted"], r
        length = r["plan"]["length"]
        speed = min(CFG.axes[a].max_velocity for a in CFG.plane)
        end = rec.wait(lambda s: s["mode"] in ("arrived", "fault"),
                       length / speed * 3 + timeout + 5, "the goal's end")
        assert end["mode"] == "arrived", end
