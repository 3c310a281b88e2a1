"""Homing and jogging through the daemon's loop: the lifecycle's modes, the requests, the
loop's job phases, the refusals (not homed, busy, in fault), stop and hold ending a job, a
fault found while in fault; the bus request's parsing; the entry into the field from a
home pose outside it. The loopback driver on its stepped clock stands in for the rig (the
serial back end's own procedures: tests/test_rt100.py)."""

import numpy as np
import pytest
from test_requests import NoSolver

from shovel.config.errors import InvalidGoal, MovedAfterStop
from shovel.daemon.jobs import entry_field, parse_job_request, rig_for_driver
from shovel.daemon.lifecycle import Lifecycle, Mode
from shovel.daemon.loop import ControlLoop, LoopRequest
from shovel.drivers.base import home_counts
from shovel.drivers.loopback import LoopbackDriver

STEP = 0.03


class Hold(NoSolver):
    """The loop's controller interface without a solver, counting its resets."""

    resets = 0

    def reset(self, counts):
        self.resets += 1


class Unhomed(LoopbackDriver):
    """A simulated rig whose counts mean nothing until homed (as the RT100's)."""

    def _needs_homing(self):
        return True


class Runaway(LoopbackDriver):
    """A simulated rig that reports an axis moving after its stop, once asked to."""

    runaway = False

    def _watch(self):
        return MovedAfterStop("shoulder moved 300 counts after the stop", axis="shoulder") \
            if self.runaway else None


def make_loop(cfg, driver_cls=LoopbackDriver, **kw):
    drv = driver_cls(cfg, clock="stepped", **kw)
    published = {"faults": []}
    loop = ControlLoop(cfg, drv, Hold(), publish_fault=published["faults"].append)
    loop.start()
    return loop, drv, published


def post(loop, kind, **args):
    req = LoopRequest(kind, args)
    loop.inbox.put(req)
    return req


def cycle(loop, n=1):
    for _ in range(n):
        loop.driver.advance(STEP)
        loop.run_cycle(loop.driver.plant.t, 0.0)


def answer(loop, kind, **args):
    req = post(loop, kind, **args)
    cycle(loop)
    return req.result


def run_job(loop, limit=20000):
    for _ in range(limit):
        cycle(loop)
        if loop.mode not in (Mode.HOMING, Mode.JOGGING):
            return loop.job_state
    raise AssertionError(f"job still running: {loop.job_state}")


# -- the lifecycle -----------------------------------------------------------------------
def test_lifecycle_jobs_and_refusals():
    lc = Lifecycle()
    assert lc.job_verdict("home").error == "not_ready"
    lc.ready(0.0)
    assert lc.job_verdict("home").accepted
    lc.start_job(1.0, "home")
    assert lc.mode is Mode.HOMING and not lc.outputs_enabled
    assert lc.job_verdict("jog").error == "busy"
    assert lc.goal_verdict().error == "busy"
    lc.job_done(2.0, "home done")
    assert lc.mode is Mode.IDLE
    lc.homed = False
    v = lc.goal_verdict()
    assert not v.accepted and v.error == "not_homed" and "shovel cmd home" in v.reason
    assert not lc.start_goal(3.0, 1).accepted and lc.mode is Mode.IDLE
    lc.homed = True
    lc.start_goal(3.0, 1)
    assert lc.job_verdict("jog").error == "busy"          # moving: stop or hold first
    lc.command(4.0, "stop")
    assert lc.job_verdict("jog").error == "stopped"       # the stop latches: arm first
    lc.command(4.5, "arm")
    assert lc.job_verdict("jog").accepted
    lc.start_job(5.0, "jog")
    lc.command(6.0, "stop")
    assert lc.mode is Mode.STOPPED
    lc.fault(7.0, "link_lost")
    assert lc.job_verdict("home").error == "fault"
    with pytest.raises(RuntimeError):
        lc.job_done(8.0, "x")


# -- through the loop --------------------------------------------------------------------
def test_home_runs_in_the_loop_and_leaves_the_rig_at_the_home_pose(cfg):
    loop, drv, _ = make_loop(cfg)
    v = answer(loop, "home")
    assert v.accepted and loop.mode is Mode.HOMING
    state = loop._state(0.0, {}, None, {}, 0.0)
    assert state["mode"] == "homing" and state["job"]["kind"] == "home"
    job = run_job(loop)
    assert job["status"] == "done" and loop.mode is Mode.IDLE and loop.job is None
    home = {a: home_counts(cfg, a) for a in drv.axes}
    assert all(abs(loop.counts[a] - home[a]) <= 2 for a in drv.axes), loop.counts
    assert loop.controller.resets >= 2                    # the hold starts from the pose
    state = loop._state(0.0, {}, None, {}, 0.0)
    assert state["homed"] is True and state["job"]["status"] == "done"


def test_goals_are_refused_until_homed(cfg):
    loop, drv, _ = make_loop(cfg, Unhomed)
    assert not loop.lifecycle.homed
    v = answer(loop, "prepare_goal")["verdict"]
    assert not v.accepted and v.error == "not_homed"
    v = answer(loop, "jog", axis="z", counts=-50, seconds=2.0)
    assert not v.accepted and v.error == "invalid_command" and "not homed" in v.reason
    assert answer(loop, "home").accepted
    assert answer(loop, "prepare_goal")["verdict"].error == "busy"
    run_job(loop)
    assert loop.lifecycle.homed and answer(loop, "prepare_goal")["verdict"].accepted


def test_a_jog_moves_the_axis_and_the_loop_holds_where_it_ended(cfg):
    loop, drv, _ = make_loop(cfg)
    z0 = loop.counts["z"]
    assert answer(loop, "jog", axis="z", counts=-120, seconds=8.0).accepted
    assert loop.mode is Mode.JOGGING
    job = run_job(loop)
    assert job["status"] == "done" and job["ended_by"] == "distance"
    assert -140 <= loop.counts["z"] - z0 <= -100
    assert loop.mode is Mode.IDLE and drv._plant_input()["z"] == 0.0
    v = answer(loop, "jog", axis="z", counts=-5000, seconds=1.0)
    assert not v.accepted and v.error == "invalid_command"


@pytest.mark.parametrize("cmd, mode", [("stop", Mode.STOPPED), ("hold", Mode.IDLE)])
def test_stop_or_hold_ends_a_job_at_once(cfg, cmd, mode):
    loop, drv, _ = make_loop(cfg)
    answer(loop, "jog", axis="shoulder", counts=300, seconds=8.0)
    cycle(loop, 10)
    assert drv._plant_input()["shoulder"] != 0.0
    resets = loop.controller.resets
    v = answer(loop, "cmd", cmd=cmd)
    assert v.accepted and loop.mode is mode
    assert loop.job is None and drv.job is None
    assert loop.job_state["status"] == "cancelled"
    assert drv._plant_input()["shoulder"] == 0.0          # in the same cycle
    if cmd == "hold":
        assert loop.controller.resets > resets            # the hold starts where the rig is


def test_a_job_that_fails_is_the_loops_fault(cfg):
    loop, drv, faults = make_loop(cfg)
    drv.inject("stuck", axis="z")
    answer(loop, "jog", axis="z", counts=-100, seconds=8.0)
    run_job(loop)
    assert loop.mode is Mode.FAULT and loop.lifecycle.fault_kind == "axis_stalled"
    assert loop.job_state["status"] == "failed" and loop.job_state["error"] == "axis_stalled"
    assert len(faults["faults"]) == 1


def test_a_rig_moving_after_the_stop_is_a_fault_of_its_own_while_in_fault(cfg):
    loop, drv, faults = make_loop(cfg, Runaway)
    drv.inject("jump", axis="z")
    cycle(loop, 2)
    assert loop.mode is Mode.FAULT and loop.lifecycle.fault_kind == "encoder_jump"
    drv.runaway = True
    cycle(loop, 3)
    assert loop.lifecycle.fault_kind == "moved_after_stop"
    kinds = [f for f in faults["faults"]]
    assert len(kinds) == 2 and b"moved_after_stop" in kinds[1]   # its own record, once


# -- the bus request and the entry into the field ----------------------------------------
def test_job_requests_are_parsed_into_counts(cfg):
    drv = LoopbackDriver(cfg, clock="stepped")
    assert parse_job_request({"cmd": "home"}, cfg, drv) == {}
    args = parse_job_request({"cmd": "jog", "axis": "z", "distance": -10.0}, cfg, drv)
    assert args == {"axis": "z", "counts": round(-10 / cfg.axes["z"].units_per_count),
                    "seconds": drv.safety.jog_max_time_s}
    assert parse_job_request({"cmd": "jog", "axis": "shoulder", "distance": 1,
                              "seconds": 2}, cfg, drv)["counts"] == 29
    for bad, why in [({"cmd": "home", "x": 1}, "unknown key"),
                     ({"cmd": "jog", "axis": "wrist", "distance": 1}, "axis"),
                     ({"cmd": "jog", "axis": "z", "distance": float("nan")}, "distance"),
                     ({"cmd": "jog", "axis": "z", "distance": True}, "distance"),
                     ({"cmd": "jog", "axis": "z", "distance": 0.01}, "less than a count"),
                     ({"cmd": "jog", "axis": "z", "distance": 5, "seconds": -1}, "seconds")]:
        with pytest.raises(InvalidGoal, match=why):
            parse_job_request(bad, cfg, drv)


def test_the_serial_back_end_sets_the_loops_step(cfg):
    from shovel.drivers.rt100_serial import RT100SerialDriver

    assert rig_for_driver(cfg, LoopbackDriver(cfg, clock="stepped")) is cfg
    run = rig_for_driver(cfg, RT100SerialDriver(cfg, port="x"))
    assert run.step == 0.08 and cfg.step == 0.03


def test_a_goal_from_the_home_pose_enters_the_field_around_its_obstacles(cfg):
    """Homing leaves z 60 mm up, above the default field (bounds 0..48 mm): the goal's
    route is planned on the field grown to take the start in, and avoids the barrier."""
    from shovel.daemon.goals import plane_travel
    from shovel.planning.coarse.field import load_field, points_in_obstacles
    from shovel.planning.coarse.planner import plan

    field = load_field("narrow-passage")
    travel = plane_travel(cfg)
    home = np.array([cfg.axes[a].to_units(home_counts(cfg, a)) for a in cfg.plane])
    assert home[1] == pytest.approx(60.0, abs=0.1) and home[1] > field.bounds[1][1]
    entered = entry_field(field, home, travel)
    assert np.allclose(entered.bounds[1], [12, home[1]]) and entered.n == field.n
    assert entry_field(field, [1.0, 16.0], travel) is field          # inside: unchanged
    assert entry_field(field, [1.0, 5000.0], travel) is field        # beyond the travel
    # a start under the barrier, outside the bounds below: the route goes around it
    low = np.array([3.0, -20.0])
    p = plan(entry_field(field, low, travel), start=low, goal=field.goal)
    assert np.allclose(p.waypoints[-1], field.goal)
    seg = np.linspace(p.waypoints[:-1], p.waypoints[1:], 50).reshape(-1, 2)
    assert not points_in_obstacles(field.mins, field.maxs, seg).any()
    p = plan(entry_field(field, home, travel), start=home, goal=field.goal)
    assert np.allclose(p.waypoints[0], home) and np.allclose(p.waypoints[-1], field.goal)


def test_jog_cli_checks_its_numbers_before_connecting(capsys):
    from shovel.daemon.cli import main

    assert main(["jog", "z", "0"]) == 2
    assert "non-zero" in capsys.readouterr().err
    assert main(["jog", "z", "5", "--seconds", "-1"]) == 2
