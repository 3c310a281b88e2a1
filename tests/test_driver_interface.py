"""One interface suite, parametrized over the back ends, each against its simulator:
what a driver must do (ch. 2, App. B, docs/reference.md) and every fault path of the safety
layer."""

import json
import math

import pytest
from driver_harness import HARNESSES, harness_params

from shovel.config.errors import (
    AxisStalled,
    DriverFault,
    EncoderJump,
    FaultLatched,
    InvalidCommand,
    LinkLost,
    NotOpen,
    StaleReading,
    Unsupported,
)
from shovel.drivers.base import Driver, Health, Reading

STEP = 0.03


@pytest.fixture(params=harness_params())
def rig(request, cfg):
    h = HARNESSES[request.param](cfg)
    yield h
    h.close()


def run(rig, drv, commands, seconds):
    """The daemon's cycle (read, write, wait one step) for ``seconds``; the last reading."""
    r = None
    for _ in range(max(1, round(seconds / STEP))):
        r = drv.read()
        drv.write(commands)
        rig.wait(STEP)
    return drv.read() if r is not None else r


def test_read_gives_every_axis_in_counts(rig):
    drv = rig.make()
    drv.open()
    r = drv.read()
    assert isinstance(r, Reading) and set(r.counts) == set(drv.axes)
    assert all(isinstance(c, int) for c in r.counts.values())
    r2 = drv.read()
    assert r2.t >= r.t
    assert drv.health().ok and drv.health().fault is None


def test_health_is_json_and_names_the_back_end(rig):
    drv = rig.make()
    drv.open()
    drv.read()
    drv.write({"z": -0.3})
    h = drv.health()
    d = json.loads(json.dumps(h.detail))
    assert d["kind"] == rig.kind and d["writes"] == 1 and d["outputs"]["z"] == -0.3
    # the back end sustains the step it runs the loop at ([driver.serial] step: 0.08 s)
    assert d["min_step"] == drv.min_step() and d["min_step"] <= getattr(drv, "step", STEP)


def test_write_before_any_read_reads_first(rig):
    drv = rig.make()
    drv.open()
    assert drv.write({"shoulder": 0.2})["shoulder"] == 0.2
    assert drv.reads == 1 and drv.last_reading is not None


def test_not_open(rig):
    drv = rig.make()
    with pytest.raises(NotOpen):
        drv.read()
    with pytest.raises(NotOpen):
        drv.write({})


@pytest.mark.parametrize("axis", ["shoulder", "z"])
def test_command_sign_moves_the_axis(rig, axis):
    drv = rig.make()
    drv.open()
    c0 = drv.read().counts[axis]
    c1 = run(rig, drv, {axis: 0.8}, 0.4).counts[axis]
    assert c1 > c0 + 5
    c2 = run(rig, drv, {axis: -0.8}, 0.6).counts[axis]
    assert c2 < c1 - 5


def test_commands_clamped(rig):
    drv = rig.make(max_command=0.5)
    drv.open()
    drv.read()
    assert drv.write({"shoulder": 7.0, "z": -3.0}) == pytest.approx(
        {a: {"shoulder": 0.5, "z": -0.5}.get(a, 0.0) for a in drv.axes})
    assert drv.outputs["shoulder"] == 0.5
    rig.wait(STEP)
    assert drv.health().ok


def test_soft_end_stops(rig, cfg):
    zmax, smin = cfg.axes["z"].counts_max, cfg.axes["shoulder"].counts_min
    drv = rig.make(initial_counts={"z": zmax - 10, "shoulder": smin + 5})
    drv.open()
    drv.read()
    applied = drv.write({"z": 1.0, "shoulder": -0.7})     # further into both end-stops
    assert applied["z"] == 0.0 and applied["shoulder"] == 0.0
    assert drv.health().detail["end_stops"] == {"z": "max", "shoulder": "min"}
    rig.wait(STEP)
    drv.read()
    applied = drv.write({"z": -1.0, "shoulder": 0.7})     # out of them is allowed
    assert applied["z"] == -1.0 and applied["shoulder"] == 0.7


def test_stop_zeroes_and_the_axis_comes_to_rest(rig):
    drv = rig.make()
    drv.open()
    run(rig, drv, {"shoulder": 1.0, "z": 1.0}, 0.3)
    drv.stop()
    assert all(v == 0.0 for v in drv.outputs.values())
    assert rig.actuator("shoulder") == 0.0
    rig.wait(0.3)
    a = drv.read().counts
    rig.wait(0.2)
    b = drv.read().counts
    assert all(abs(a[k] - b[k]) <= 1 for k in drv.axes)


@pytest.mark.parametrize("bad", [{"shoulder": math.nan}, {"z": math.inf}, {"z": "fast"},
                                 {"wrist": 0.1}])
def test_invalid_command_faults_with_outputs_zero(rig, bad):
    drv = rig.make()
    drv.open()
    run(rig, drv, {"shoulder": 0.6}, 0.1)
    with pytest.raises(InvalidCommand):
        drv.write(bad)
    assert all(v == 0.0 for v in drv.outputs.values())
    assert rig.actuator("shoulder") == 0.0
    h = drv.health()
    assert not h.ok and h.fault == "invalid_command"
    with pytest.raises(FaultLatched):
        drv.write({"shoulder": 0.5})
    assert drv.write({}) == {a: 0.0 for a in drv.axes}   # zero is always accepted
    drv.reset()
    assert drv.health().ok
    assert drv.write({"shoulder": 0.5})["shoulder"] == 0.5


FAULTS = {"disconnect": LinkLost, "jump": EncoderJump, "stuck": AxisStalled,
          "stale": StaleReading}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault_paths(rig, fault, cfg):
    if fault not in rig.supports:
        pytest.skip(f"{rig.kind}: no {fault} on this back end")
    drv = rig.make()
    drv.open()
    run(rig, drv, {"shoulder": 0.6}, 0.15)
    rig.inject(fault, axis="shoulder")
    with pytest.raises(FAULTS[fault]) as e:
        run(rig, drv, {"shoulder": 0.6}, 1.5)          # the fault must surface within this
    assert isinstance(e.value, DriverFault)
    assert all(v == 0.0 for v in drv.outputs.values())
    h = drv.health()
    assert not h.ok and h.fault == FAULTS[fault].code
    if fault in ("jump", "stuck"):
        assert e.value.axis == "shoulder"
    if fault != "disconnect":                       # the link is up: the rig really stopped
        assert rig.actuator("shoulder") == 0.0
    with pytest.raises(DriverFault):
        drv.write({"shoulder": 0.6})
    rig.clear()
    drv.reset()
    assert drv.health().ok
    c0 = drv.read().counts["shoulder"]
    assert run(rig, drv, {"shoulder": 0.8}, 0.3).counts["shoulder"] > c0 + 3


def test_context_manager_stops_and_closes(rig):
    drv = rig.make()
    with drv:
        run(rig, drv, {"z": -0.5}, 0.1)
    assert not drv.is_open and all(v == 0.0 for v in drv.outputs.values())
    assert rig.actuator("z") == 0.0


def test_optional_capabilities_are_on_the_interface(rig):
    """Reset, a stepped clock and fault injection: present, or a typed refusal."""
    drv = rig.make()
    drv.open()
    assert drv.injected() == []
    assert drv.stepped is (rig.kind == "loopback")     # the harness steps the loopback
    if drv.injectable:
        assert set(drv.injectable) == rig.supports
        drv.inject("stuck", axis="z")
        assert drv.injected() == ["stuck:z"]
        drv.clear_faults()
        assert drv.injected() == []
    else:
        with pytest.raises(Unsupported):
            drv.inject("disconnect")
        with pytest.raises(Unsupported):
            drv.clear_faults()
    if not drv.stepped:
        with pytest.raises(Unsupported):
            drv.advance(0.01)
    assert set(drv.reset().counts) == set(drv.axes)


def test_jog_is_a_capability_bounded_by_the_travel(rig, cfg):
    """A jog moves one axis by hand about the asked distance, and is refused past the soft
    end-stops, beyond the jog limits and in fault; a back end without one says so."""
    zmin = cfg.axes["z"].counts_min
    drv = rig.make(initial_counts={"z": zmin + 300})
    drv.open()
    assert drv.homed
    try:
        job = drv.jog("z", -80, 3.0)
    except Unsupported:
        with pytest.raises(Unsupported):
            drv.home()
        return
    c0 = drv.last_reading.counts["z"]
    for _ in range(200):
        job.step()
        if job.done:
            break
        rig.wait(STEP)
    assert job.done and job.progress["ended_by"] == "distance"
    assert drv.job is None and drv.health().ok
    moved = drv.read().counts["z"] - c0
    assert -80 - 20 <= moved <= -80 + 20, moved
    rig.wait(0.2)                                         # it stays where the jog ended
    assert abs(drv.read().counts["z"] - (c0 + moved)) <= 3
    with pytest.raises(InvalidCommand, match="leaves its travel"):
        drv.jog("z", -290, 3.0)                           # into the soft end-stop
    with pytest.raises(InvalidCommand, match="at most"):
        drv.jog("z", 80, 99.0)
    with pytest.raises(InvalidCommand, match="counts"):
        drv.jog("z", 100_000, 3.0)
    with pytest.raises(InvalidCommand):
        drv.write({"wrist": 1.0})                         # a fault ...
    with pytest.raises(FaultLatched, match="reset"):
        drv.jog("z", 50, 3.0)                             # ... refuses jogs


def test_default_reset_reopens_and_reads():
    """A back end without a reset of its own: close (even if that fails), open, read."""

    class Minimal(Driver):
        axes = ("z",)

        def __init__(self):
            self.calls = []

        def open(self):
            self.calls.append("open")

        def read(self):
            self.calls.append("read")
            return Reading(0.0, {"z": 0})

        def write(self, commands):
            return {"z": 0.0}

        def stop(self):
            self.calls.append("stop")

        def close(self):
            self.calls.append("close")
            raise OSError("the link is gone")

        def health(self):
            return Health()

    d = Minimal()
    assert d.reset().counts == {"z": 0}
    assert d.calls == ["close", "open", "read"]
    assert not d.stepped and d.injectable == () and d.min_step() == 0.0
    assert d.homed and d.watch() is None                  # absolute encoders: homed
    with pytest.raises(Unsupported):
        d.home()
    with pytest.raises(Unsupported):
        d.jog("z", 10, 1.0)
