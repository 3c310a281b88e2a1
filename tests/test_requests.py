"""The loop's request handlers (shovel.daemon.requests), served without running the loop."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from shovel.config.errors import Unsupported
from shovel.config.rig import load_config
from shovel.daemon.lifecycle import Verdict
from shovel.daemon.loop import ControlLoop, LoopRequest
from shovel.daemon.requests import HANDLERS, serve_requests
from shovel.drivers.loopback import LoopbackDriver
from shovel.drivers.rt100_serial import RT100SerialDriver


class NoSolver:
    """A controller without a solver to starve (the loop's controller interface)."""

    def reset(self, counts):
        pass

    def hold(self, position=None):
        pass

    def set_plan(self, plan):
        pass

    def step(self, counts, dt):
        return SimpleNamespace(inputs={}, plane=[0.0, 0.0], reference=[])

    def limit_solver(self, max_iter):
        raise Unsupported("no solver")


def _serve(loop, kind, **args):
    req = LoopRequest(kind, args)
    loop.inbox.put(req)
    serve_requests(loop, 0.0)
    assert req.done.is_set()
    return req.result


@pytest.fixture(scope="module")
def rig():
    return load_config()


def test_every_request_the_daemon_posts_has_a_handler():
    assert set(HANDLERS) == {"cmd", "prepare_goal", "start_goal", "set_field", "snapshot",
                             "inject", "clear_faults", "home", "jog"}


def test_an_unknown_request_is_refused_not_raised(rig):
    loop = ControlLoop(rig, LoopbackDriver(rig), NoSolver())
    v = _serve(loop, "launch")
    assert isinstance(v, Verdict) and not v.accepted and v.error == "internal"
    assert "launch" in v.reason


def test_a_failing_handler_is_an_internal_refusal(rig):
    loop = ControlLoop(rig, LoopbackDriver(rig), NoSolver())
    v = _serve(loop, "cmd", command="stop")            # wrong keyword
    assert not v.accepted and v.error == "internal" and "TypeError" in v.reason


def test_fault_injection_needs_the_capability(rig):
    loop = ControlLoop(rig, RT100SerialDriver(rig, port="x"), NoSolver())
    for kind, args in (("inject", {"fault": "disconnect"}), ("clear_faults", {})):
        v = _serve(loop, kind, **args)
        assert (v.accepted, v.error, v.reason) == \
            (False, "unsupported", "this driver has no fault injection")
    v = _serve(loop, "inject", fault="solver", cycles=5)
    assert (v.accepted, v.error) == (False, "unsupported")
    assert v.reason == "this controller's solver cannot be starved"
    v = _serve(loop, "inject", fault="solver", cycles=0)
    assert (v.accepted, v.error) == (False, "invalid_request")


def test_solver_starvation_ends_after_its_cycles(rig):
    calls = []

    class Starvable(NoSolver):
        def limit_solver(self, max_iter):
            calls.append(max_iter)

    loop = ControlLoop(rig, LoopbackDriver(rig, clock="stepped"), Starvable())
    loop.start()
    assert _serve(loop, "inject", fault="solver", cycles=2).accepted
    assert calls == [1]
    for _ in range(3):
        loop.run_cycle(0.0, 0.0)
    assert calls == [1, None] and loop._starved is None
    loop.driver.close()
