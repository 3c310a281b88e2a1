"""Issue 14's pieces without the daemon: a request is served or cancelled, never both; a
late cycle is ``loop_stalled``; a stop cancels the goals that arrived before it; a route
prepared off the loop is the one the controller prepared itself (tests/test_command_path.py
tries them on the real daemon)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_requests import NoSolver

from shovel.config.errors import RouteTooComplex
from shovel.daemon.lifecycle import Mode
from shovel.daemon.loop import ControlLoop, LoopRequest
from shovel.daemon.requests import serve_requests
from shovel.drivers.loopback import LoopbackDriver
from shovel.planning.control import controller as ctl
from shovel.planning.control.corridor import route_corridors


def make_loop(cfg, **kw) -> tuple[ControlLoop, list]:
    faults: list = []
    loop = ControlLoop(cfg, LoopbackDriver(cfg, clock="stepped"), NoSolver(),
                       publish_fault=faults.append, **kw)
    loop.start()
    return loop, faults


def test_a_request_that_timed_out_is_cancelled_and_never_served(cfg):
    loop, _ = make_loop(cfg)
    # nobody serves the inbox: the poster gives up after its timeout
    v = loop.request("cmd", timeout=0.05, cmd="stop")
    assert not v.accepted and v.error == "timeout" and "not carried out" in v.reason
    serve_requests(loop, 1.0)                  # the loop gets to it later: dropped
    assert loop.mode is Mode.IDLE


def test_a_request_taken_before_the_timeout_gets_the_loops_own_answer(cfg):
    loop, _ = make_loop(cfg)
    out: list = []
    t = threading.Thread(target=lambda: out.append(loop.request("cmd", timeout=0.2,
                                                                cmd="stop")))
    loop.running = True
    t.start()
    while loop.inbox.empty():
        time.sleep(0.001)
    req: LoopRequest = loop.inbox.get()
    assert req.take()                          # the loop takes it ...
    time.sleep(0.4)                            # ... and is slow to answer: no refusal
    assert not req.cancel() and not out
    req.answer("the loop's answer")
    t.join(2)
    assert out == ["the loop's answer"]


def test_a_cycle_that_starts_late_is_loop_stalled(cfg):
    loop, faults = make_loop(cfg, max_late_steps=5)
    step = loop.step
    loop.run_cycle(0.0, 0.0)
    loop.run_cycle(step, 4.9 * step, 4.9 * step)     # late, within the bound
    assert loop.mode is Mode.IDLE
    loop.run_cycle(2.0, 0.0, 2.0 - 2 * step)         # its slot was skipped: still stalled
    assert loop.mode is Mode.FAULT and loop.lifecycle.fault_kind == "loop_stalled"
    assert faults and b"loop_stalled" in faults[0]


def test_a_stop_cancels_the_goals_that_arrived_before_it(cfg):
    loop, _ = make_loop(cfg)
    before = time.monotonic_ns()
    req = LoopRequest("cmd", {"cmd": "stop"})
    loop.inbox.put(req)
    serve_requests(loop, 0.0)
    assert req.result.accepted and loop.lifecycle.latched
    loop.inbox.put(arm := LoopRequest("cmd", {"cmd": "arm"}))
    serve_requests(loop, 0.1)
    assert arm.result.accepted and loop.mode is Mode.IDLE
    # armed again, a goal that had arrived before the stop is still cancelled ...
    loop.inbox.put(old := LoopRequest("prepare_goal", {"arrived_ns": before}))
    loop.inbox.put(new := LoopRequest("prepare_goal", {"arrived_ns": time.monotonic_ns()}))
    serve_requests(loop, 0.2)
    assert old.result["verdict"].error == "stopped"
    assert new.result["verdict"].accepted             # ... and one sent after the arm not


def test_a_route_prepared_in_chunks_has_the_corridors_of_one_call(cfg, monkeypatch):
    c = ctl.PlaneController(cfg)
    spec = c.route_spec()
    rng = np.random.default_rng(4)
    wp = np.cumsum(rng.normal(0, 1, (400, 2)), axis=0) + [0, 400]
    mins = rng.uniform([-30, 100], [30, 700], (30, 2))
    field = type("F", (), {"mins": mins, "maxs": mins + 1.0, "bounds": None})()
    monkeypatch.setattr(ctl, "CORRIDOR_CHUNK_WORK", 30 * 37)     # 37 legs a chunk
    route = ctl.prepare_waypoints(wp, field, spec)
    whole = route_corridors(wp, field.mins, field.maxs, spec.axis_box, 8, spec.backoff)
    assert route.rows == 8 and route.work == 399 * 30
    for k in ("normals", "offsets", "obstacle"):
        assert np.array_equal(getattr(route.corridors, k), getattr(whole, k)), k
    with pytest.raises(RouteTooComplex, match="max_route_work"):
        ctl.prepare_waypoints(wp, field, spec, max_work=399 * 30 - 1)
    c.install_route(route, c.prepare_mpc(route.rows))
    assert c.mode == "follow" and c.corridors is route.corridors


def test_zero_extent_obstacles_are_refused_by_the_one_field_validator():
    from shovel.config.errors import InvalidField
    from shovel.planning.coarse.field import parse_field

    for ob in ({"min": [1, 2], "max": [1, 5]}, {"min": [1, 2], "max": [4, 2]}):
        with pytest.raises(InvalidField, match="zero extent"):
            parse_field({"obstacles": [ob]})


def test_a_bound_is_a_wall_an_obstacle_flush_with_it_seals_the_passage():
    """A wall flush with both bounds leaves no way round it (before: a route of zero width
    along each bound); one unit short of a bound leaves that unit."""
    from shovel.config.errors import NoPath
    from shovel.planning.coarse.field import parse_field
    from shovel.planning.coarse.planner import plan

    def field(x1):
        return parse_field({"bounds": [0, 0, 85, 100], "obstacles": [
            {"min": [20, 30], "max": [85, 35]}, {"min": [0, 60], "max": [x1, 65]}]})

    with pytest.raises(NoPath):
        plan(field(85), start=[10, 10], goal=[10, 90])
    p = plan(field(84), start=[10, 10], goal=[10, 90])
    assert [84.0, 60.0] in p.waypoints.tolist()      # through the unit left at x 84 .. 85
    assert np.all(p.waypoints[:, 0] > 0)             # not along the bound x = 0


@pytest.mark.parametrize("radius, ok", [(0.0, True), (1e-12, True), (0.5, True),
                                        (1e-300, False), (1e-16, False), (1e13, False),
                                        (1e308, False), (float("nan"), False), (-1.0, False)])
def test_a_radius_is_checked_as_a_coordinate_is(radius, ok):
    from shovel.config.errors import InvalidField, InvalidGoal
    from shovel.daemon.goals import parse_goal_request
    from shovel.planning.coarse.field import load_field
    from shovel.planning.coarse.planner import plan

    f = load_field("narrow-passage")
    if not ok:
        with pytest.raises((InvalidField, InvalidGoal)):
            parse_goal_request({"target": [2, 44], "radius": radius}, 2, [])
            plan(f, radius=radius)
        with pytest.raises(InvalidField):
            plan(f, radius=radius)
        return
    assert parse_goal_request({"target": [2, 44], "radius": radius}, 2, []).radius == radius
    assert plan(f, radius=radius).length > 0


def test_a_refused_start_says_where_the_rig_is_and_what_to_do(cfg):
    """The user never gave a start: a planner refusal of it is about where the rig is."""
    from shovel.config.errors import GoalInObstacle, StartInObstacle
    from shovel.daemon.daemon import Daemon, DaemonSettings
    from shovel.planning.coarse.field import load_field

    d = Daemon(cfg, DaemonSettings.from_config(cfg))
    field = load_field("narrow-passage")
    e = d._where_the_rig_is(StartInObstacle("f: start (3, 30) lies inside obstacle 0"),
                            [3.0, 30.0], field)
    assert isinstance(e, StartInObstacle) and e.code == "start_in_obstacle"
    assert "the rig is at (3, 30)" in e.message and "narrow-passage" in e.message
    assert "shovel jog" in e.message and "--replace-field" in e.message
    other = GoalInObstacle("f: goal (3, 30) lies inside obstacle 0")
    assert d._where_the_rig_is(other, [1.0, 16.0], field) is other


def test_a_cycle_whose_requests_block_faults_before_it_writes(cfg):
    """A handler that blocks the loop (the injected freeze): the same cycle faults before
    its update and write, so no command computed on the old reading goes out."""
    loop, faults = make_loop(cfg, max_late_steps=2)
    loop.run_cycle(0.0, 0.0)
    loop.clock = iter(np.arange(0.0, 100.0, 0.05)).__next__   # each phase takes 50 ms
    loop.run_cycle(loop.step, 0.0, 0.0)
    assert loop.mode is Mode.FAULT and loop.lifecycle.fault_kind == "loop_stalled"
    assert b"requests took" in faults[0]
