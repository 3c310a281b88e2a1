"""The loop's scheduler and cycle, on the real loopback driver.

The controller here is a test-only proportional controller towards a point (the real MPC
is exercised end to end in test_daemon_e2e.py); it lets these tests check the
scheduling and the lifecycle without depending on the MPC's tuning.
"""

from __future__ import annotations

import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from shovel.config.errors import Unsupported
from shovel.daemon.lifecycle import Lifecycle, Mode
from shovel.daemon.loop import ControlLoop, Scheduler
from shovel.drivers.loopback import LoopbackDriver


class PointController:
    """Test-only: u = gain·(target − position) per plane axis, clipped to [-1, 1]."""

    def __init__(self, cfg, gains=(1.0, 0.1), slow_cycles=()):
        self.cfg = cfg
        self.plane = tuple(cfg.plane)
        self.gains = np.array(gains)
        self.target = None
        self.dts: list[float] = []
        self.slow_cycles = set(slow_cycles)
        self.resets = 0

    def reset(self, counts):
        self.resets += 1

    def hold(self, position=None):
        self.target = np.asarray(position, dtype=float)

    def set_plan(self, plan):
        self.target = np.asarray(plan.waypoints[-1], dtype=float)

    def limit_solver(self, max_iter):
        raise Unsupported("PointController has no solver")

    def step(self, counts, dt):
        if len(self.dts) in self.slow_cycles:
            time.sleep(0.075)   # a cycle that overruns by more than a whole period
        self.dts.append(dt)
        p = np.array([self.cfg.axes[a].to_units(counts[a]) for a in self.plane])
        u = np.clip(self.gains * (self.target - p), -1, 1)
        return SimpleNamespace(inputs=dict(zip(self.plane, u.tolist(), strict=True)), plane=p,
                               reference=np.array([self.target]), solve_ms=0.01,
                               estimate_ms=0.01, status="solved", fallback=False,
                               slack_active=False,
                               arrived_distance=float(np.linalg.norm(self.target - p)))


def test_scheduler_runs_late_cycles_at_once_and_keeps_the_grid():
    s = Scheduler(step=0.03, origin=100.0)
    assert s.next_slot(100.01) == pytest.approx(100.03)      # on time: sleep to slot 1
    assert (s.overruns, s.missed) == (0, 0)
    # the cycle of slot 1 ended after slot 2's deadline: slot 2 runs at once, no slot lost
    assert s.next_slot(100.065) == pytest.approx(100.06)
    assert (s.slot, s.overruns, s.missed) == (2, 1, 0)
    assert s.next_slot(100.07) == pytest.approx(100.09)      # back on the original grid
    # a stall of several periods: the slots that went by are skipped, not run in a burst
    assert s.next_slot(100.2) == pytest.approx(100.18)
    assert (s.slot, s.overruns, s.missed) == (6, 2, 2)
    assert s.next_slot(100.185) == pytest.approx(100.21)


def _loop(cfg, controller, records=None, faults=None, **kw):
    drv = LoopbackDriver(cfg)
    log = None
    if records is not None:
        def log(topic, msg, t_ns=None):
            records.append((topic, json.loads(msg) if isinstance(msg, bytes) else msg))
            return True
    pub_fault = (lambda b: faults.append(json.loads(b)) or True) if faults is not None else None
    return ControlLoop(cfg, drv, controller, Lifecycle(tolerance=0.5, settle_time=0.1,
                                                       arrived_time=0.2),
                       log=log, publish_fault=pub_fault, **kw), drv


def test_loop_keeps_absolute_deadlines_and_times_every_phase(cfg):
    ctl = PointController(cfg)
    records = []
    # the overrun policy under load is tested here, not the stall fault a loaded machine
    # may raise past [daemon] max_late_steps (tests/test_command_path_parts.py)
    loop, drv = _loop(cfg, ctl, records, max_late_steps=1e6)
    loop.start()
    assert loop.mode is Mode.IDLE
    assert len(ctl.dts) == 2   # the warm-up steps (nominal and late dt), outputs unwritten
    assert all(u == 0.0 for u in drv.outputs.values())
    ctl.dts.clear()
    loop.run(duration=1.2)
    drv.close()
    timing = [m for t, m in records if t == "/timing"]
    states = [m for t, m in records if t == "/state"]
    assert len(states) == len(timing) == loop.cycle
    # The grid has a slot every step from the origin. A cycle that ends past the next
    # deadline (load) makes the next run at once, and the slots that went by meanwhile are
    # skipped and counted (daemon/loop.py, overrun policy): so how many cycles 1.2 s holds
    # depends on the machine, but the n-th cycle ran in slot n + (slots skipped before it),
    # every slot up to the last cycle's is a cycle or a skip, and the run stopped at the
    # first cycle to end past its duration.
    sch = loop.scheduler
    missed = np.array([m["missed"] for m in timing])
    slot = np.arange(loop.cycle) + missed
    assert np.all(np.diff(missed) >= 0) and [s["missed"] for s in states] == missed.tolist()
    assert loop.cycle + sch.missed == sch.slot + 1 == slot[-1] + 1
    assert sch.slot * cfg.step < 1.2 + cfg.step
    # absolute deadlines: the n-th wake-up is at origin + slot·step, lateness does not add up
    wake = np.array([s["t"] for s in states])
    late = wake - (sch.origin + slot * cfg.step)
    assert np.allclose(late * 1e3, [m["lateness_ms"] for m in timing], atol=1e-6)
    assert np.all(late >= 0)
    # relative sleeps ("now + step") would wake a cycle no earlier than the last one's
    # lateness plus its work, so lateness would only grow from slot to slot (~0.3 ms a
    # cycle on a quiet machine, more under load); on the grid each cycle's is its own
    compute = np.array([m["compute_ms"] for m in timing]) / 1e3
    next_slot = np.diff(slot) == 1
    assert np.any(late[1:][next_slot] < (late[:-1] + compute[:-1])[next_slot])
    assert set(states[0]["timing"]) >= {"read", "estimate", "reference", "solve", "write",
                                        "publish", "lateness"}
    assert set(timing[0]["phases"]) >= {"read", "requests", "estimate", "solve", "write",
                                        "publish", "log"}
    assert {s["mode"] for s in states} == {"idle"}
    assert [s["cycle"] for s in states] == list(range(loop.cycle))
    # the controller got the true time between readings, which is the time between the
    # wake-ups on the whole (a step, or more across skipped slots)
    assert ctl.dts == [m["dt"] for m in timing]
    assert abs(np.median(np.diff(wake) - ctl.dts[1:])) < 0.002


def test_overrun_is_counted_and_the_controller_gets_the_true_dt(cfg):
    ctl = PointController(cfg, slow_cycles={10})
    records = []
    loop, drv = _loop(cfg, ctl, records)
    loop.start()
    ctl.dts.clear()
    loop.run(max_cycles=25)
    drv.close()
    sch = loop.scheduler
    assert sch.overruns >= 1 and sch.missed >= 1
    # the cycle after the slow one is told how long it really was (> 2 steps)
    assert ctl.dts[11] > 2 * cfg.step
    # and the later ones the time between their readings again: between their wake-ups,
    # a step on a quiet machine (a machine under load may skip more slots, or wake late)
    wake = np.array([m["t"] for t, m in records if t == "/state"])
    assert abs(np.median(np.diff(wake)[12:] - ctl.dts[13:])) < 0.002


def test_fault_mid_move_zeroes_outputs_within_the_cycle_and_needs_reset(cfg):
    ctl = PointController(cfg)
    records, faults = [], []
    loop, drv = _loop(cfg, ctl, records, faults)
    loop.start()
    t = threading.Thread(target=loop.run, kwargs={"duration": 20.0})
    t.start()
    try:
        start = loop.request("prepare_goal")["start"]
        plan = SimpleNamespace(waypoints=np.array([start, start + [20.0, -50.0]]),
                               length=53.85)
        v = loop.request("start_goal", goal_id=1, plan=plan, target=start + [20.0, -50.0],
                         start=start)
        assert v.accepted and loop.mode is Mode.MOVING
        time.sleep(0.4)
        assert any(abs(u) > 0.5 for u in drv.outputs.values())   # moving hard
        assert loop.request("inject", fault="disconnect").accepted
        deadline = time.monotonic() + 1.0
        while loop.mode is not Mode.FAULT and time.monotonic() < deadline:
            time.sleep(0.005)
        assert loop.mode is Mode.FAULT
        assert all(u == 0.0 for u in drv.outputs.values())
        assert faults and faults[0]["kind"] == "link_lost" and faults[0]["mode"] == "moving"
        assert not loop.request("cmd", cmd="hold").accepted
        assert not loop.request("cmd", cmd="reset").accepted  # the link is still down
        assert loop.mode is Mode.FAULT
        assert loop.request("clear_faults").accepted
        v = loop.request("cmd", cmd="reset")
        assert v.accepted, v.reason
        assert loop.mode is Mode.IDLE
    finally:
        loop.stop()
        t.join(5)
        drv.close()
    fault_cycle = next(m["cycle"] for tp, m in records if tp == "/fault")
    cmds = {m["cycle"]: m for tp, m in records if tp == "/command"}
    states = {m["cycle"]: m for tp, m in records if tp == "/state"}
    # the fault's own cycle writes nothing non-zero, nor does any later cycle until reset
    assert all(u == 0.0 for u in cmds[fault_cycle]["inputs"].values())
    assert not cmds[fault_cycle]["written"]
    assert states[fault_cycle]["mode"] == "fault"
    assert states[fault_cycle - 1]["mode"] == "moving"
    assert states[fault_cycle]["goal"]["status"] == "fault"


def test_arrival_after_settle_then_idle(cfg):
    ctl = PointController(cfg)
    records = []
    loop, drv = _loop(cfg, ctl, records)
    loop.start()
    t = threading.Thread(target=loop.run, kwargs={"duration": 20.0})
    t.start()
    try:
        start = loop.request("prepare_goal")["start"]
        target = start + [1.0, 0.0]
        plan = SimpleNamespace(waypoints=np.array([start, target]), length=1.0)
        assert loop.request("start_goal", goal_id=3, plan=plan, target=target).accepted
        deadline = time.monotonic() + 8
        while loop.mode is not Mode.IDLE and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        loop.stop()
        t.join(5)
        drv.close()
    modes = [m["mode"] for tp, m in records if tp == "/state"]
    assert "arrived" in modes and modes[-1] == "idle"
    first_arrived = modes.index("arrived")
    assert set(modes[first_arrived:]) == {"arrived", "idle"}
    goal_events = [m for tp, m in records if tp == "/goal"]
    assert goal_events[-1]["event"] == "arrived" and goal_events[-1]["id"] == 3
