"""The CANopen back end (CiA 401 I/O module, CiA 406 encoders) against the canopen library's
own LocalNodes on a virtual bus (tests/canopen_sim.py): start-up by SDO, the PDOs, the
heartbeats both ways, EMCY, a refused SDO, the module's own watchdog, the z PWM."""

import itertools
import time
from pathlib import Path

import numpy as np
import pytest
from canopen_sim import CANopenRigSim

from shovel.config.errors import (
    DeviceEmergency,
    DeviceRefused,
    DriverFault,
    HeartbeatLost,
    InvalidConfig,
    LinkLost,
)
from shovel.config.rig import load_config
from shovel.drivers import canopen_io as co
from shovel.drivers import pwm
from shovel.drivers.canopen_io import CANopenDriver
from shovel.drivers.registry import make_driver

_n = itertools.count()
IO, ELBOW, SHOULDER, Z = 0x10, 0x11, 0x12, 0x13


@pytest.fixture
def rig(cfg):
    made = []

    def make(channels=None, initial_counts=None, sim_channels=None, before=None, **options):
        ch = f"canopen-test-{next(_n)}"
        sim = CANopenRigSim(cfg, ch, initial_counts,
                             channels=channels if sim_channels is None else sim_channels)
        if before is not None:
            before(sim)
        # the nodes are threads on a busy 2-core machine, stalled 100-300 ms at times: the
        # tests give every watchdog room (a test of a limit sets its own)
        options.setdefault("timeout_s", 0.2)
        options.setdefault("heartbeat_timeout_s", 0.6)
        options.setdefault("module_watchdog_ms", 400)
        options.setdefault("max_age_s", 0.4)   # a stalled encoder thread: not a stale link
        drv = CANopenDriver(cfg, interface="virtual", channel=ch, channels=channels, **options)
        made.append((sim, drv))
        return sim, drv
    yield make
    for sim, drv in made:
        drv.close()
        sim.close()


def eventually(pred, timeout=1.0):
    """Poll ``pred`` until true (the nodes run in other threads); its last value."""
    t_end = time.monotonic() + timeout
    while not pred() and time.monotonic() < t_end:
        time.sleep(0.002)
    return pred()


def cycles(drv, commands, n, dt=0.02):
    for _ in range(n):
        drv.read()
        drv.write(commands)
        time.sleep(dt)


# -- the pure core ------------------------------------------------------------------------
def test_position_values_round_trip_with_sign_scale_and_offset():
    ch = co.Channel("z", Z, "pwm", 1, 1, 1, 0, 1, encoder_scale=-4.0, encoder_offset=1000)
    for counts in (-3554, -1, 0, 1, 2630):
        raw = co.position_of(counts, ch)
        assert 0 <= raw <= 0xFFFFFFFF                 # UNSIGNED32 on the bus
        assert co.counts_of(raw, ch) == counts
    assert co.signed32(0xFFFFFFFF) == -1 and co.signed32(0x7FFFFFFF) == 2**31 - 1


def test_rpdo_layout_and_output_values():
    d = pwm.pwm_design(25000, 250)
    chans = {"elbow": co.Channel("elbow", ELBOW, "analog", 1, 1, 1, 0, 1, sign=-1.0),
             "shoulder": co.Channel("shoulder", SHOULDER, "analog", 2, 1, 1, 0, 1),
             "z": co.Channel("z", Z, "pwm", 1, 1, 1, 0, 1)}
    assert co.rpdo_layout(chans, 0x2101) == [(0x6411, 1, 16), (0x6411, 2, 16),
                                              (0x6200, 1, 8), (0x2101, 1, 16)]
    values, zs = co.output_values(chans, {"shoulder": 0.5, "elbow": 0.25, "z": -0.3}, d,
                                  32767, 0x2101)
    assert values[(0x6411, 2)] == round(0.5 * 32767)
    assert values[(0x6411, 1)] == -round(0.25 * 32767)      # inverted amplifier
    assert values[(0x2101, 1)] == 30 and zs["z"].direction == 1
    assert values[(0x6200, 1)] == 0b11                        # speed (bit 0), direction (bit 1)
    values, _ = co.output_values(chans, {}, d, 32767, 0x2101)
    assert values == {(0x6411, 1): 0, (0x6411, 2): 0, (0x2101, 1): 0, (0x6200, 1): 0b01}
    assert co.consumer_entry(0x7F, 100) == 0x007F0064
    assert co.frame_bits(8) == 47 + 64 + 24


# -- configuration --------------------------------------------------------------------------
def test_configuration_refused_with_reasons(cfg, tmp_path):
    with pytest.raises(InvalidConfig, match="shorter than two loop steps"):
        CANopenDriver(cfg, module_watchdog_ms=50)
    with pytest.raises(InvalidConfig, match="must exceed the nodes' heartbeat period"):
        CANopenDriver(cfg, heartbeat_ms=200, heartbeat_timeout_s=0.1)
    with pytest.raises(InvalidConfig, match="share an encoder node"):
        CANopenDriver(cfg, channels={"elbow": {"encoder_node": SHOULDER}})
    with pytest.raises(InvalidConfig, match="node IDs of their own"):
        CANopenDriver(cfg, io_node=ELBOW)
    with pytest.raises(InvalidConfig, match="rpdo_transmission must be"):
        CANopenDriver(cfg, rpdo_transmission=250)
    with pytest.raises(InvalidConfig, match="no EDS file"):
        CANopenDriver(cfg, io_eds="nowhere.eds")
    # a module without a PWM object: refused naming the object, before any bus traffic
    text = co.IO_EDS.read_text()
    cut = text[:text.index("[2101]")] + text[text.index("[2102]"):]
    eds = tmp_path / "no-pwm.eds"
    eds.write_text(cut)
    with pytest.raises(InvalidConfig, match=r"no-pwm.eds has no 0x2101 sub 1 \(PWM level"):
        CANopenDriver(cfg, io_eds=str(eds))
    # ... fine when z is not on the module
    assert CANopenDriver(cfg, io_eds=str(eds), axes=["shoulder", "elbow"]).layout == \
        [(0x6411, 1, 16), (0x6411, 2, 16)]


def test_rig_file_table_is_read_strictly(tmp_path):
    base = Path("config/rig.toml").read_text()
    p = tmp_path / "rig.toml"
    p.write_text(base.replace("[driver.canopen.channels]\n",
                              "[driver.canopen.channels]\nwrist = { encoder_node = 5 }\n"))
    with pytest.raises(InvalidConfig, match=r"\[driver.canopen.channels\]: unknown axis"):
        load_config(p)
    p.write_text(base.replace("io_node = 0x10", "io_node = 0x10\nnode_guarding = true"))
    with pytest.raises(InvalidConfig, match="unknown setting.*node_guarding"):
        load_config(p)
    cfg = load_config()
    d = make_driver(cfg, kind="canopen")
    assert d.kind == "canopen" and d.settings.io_node == 0x10 and d.module_watchdog_ms == 100
    assert d.channels["z"].output == "pwm" and d.pwm.period_samples == 100


# -- start-up ---------------------------------------------------------------------------------
def unsafe_module(sim):
    """A module whose stored configuration would keep its outputs on a failure, a wrong PWM
    period and its second RPDO valid: the driver's start-up must overwrite all of it."""
    sim.preset(IO, 0x6443, 1, 0)
    sim.preset(IO, 0x6443, 2, 0)
    sim.preset(IO, 0x6444, 2, 0x40000000)
    sim.preset(IO, 0x6206, 1, 0x00)
    sim.preset(IO, 0x2102, 1, 77)
    sim.preset(IO, 0x2100, 1, 37)


def test_startup_configures_pdos_and_watchdog_by_sdo(rig):
    sim, drv = rig(before=unsafe_module)
    assert sim.state(IO) == "PRE-OPERATIONAL" and sim.value(SHOULDER, 0x1800, 2) == 254
    drv.open()
    for node in (IO, ELBOW, SHOULDER, Z):
        assert sim.state(node) == "OPERATIONAL"
        assert sim.value(node, 0x1017) == 20                  # producer heartbeat time
    for node in (ELBOW, SHOULDER, Z):                         # CiA 406: 0x6004 on every SYNC
        assert sim.value(node, 0x1800, 1) == 0x180 + node     # valid (bit 31 clear)
        assert sim.value(node, 0x1800, 2) == 1
        assert sim.value(node, 0x1A00, 0) == 1 and sim.value(node, 0x1A00, 1) == 0x60040020
        assert sim.value(node, 0x1801, 1) & (1 << 31)         # TPDO2 switched off
    assert sim.value(IO, 0x1400, 1) == 0x200 + IO and sim.value(IO, 0x1400, 2) == 255
    assert [sim.value(IO, 0x1600, k) for k in range(sim.value(IO, 0x1600, 0) + 1)] == \
        [4, 0x64110110, 0x64110210, 0x62000108, 0x21010110]
    assert sim.value(IO, 0x1401, 1) & (1 << 31)               # RPDO2 switched off
    # the hardware watchdog: this host's heartbeat consumed, error values all zero
    assert sim.value(IO, 0x1016, 1) == (0x7F << 16) | 400   # the fixture's watchdog time
    assert [sim.value(IO, 0x6443, k) for k in (1, 2)] == [1, 1]
    assert [sim.value(IO, 0x6444, k) for k in (1, 2)] == [0, 0]
    assert sim.value(IO, 0x6206, 1) == 0xFF and sim.value(IO, 0x6207, 1) == 0
    assert sim.value(IO, 0x2102, 1) == 0 and sim.value(IO, 0x2100, 1) == 100
    r = drv.read()
    assert set(r.counts) == {"shoulder", "z", "elbow"} and sim.syncs == 1
    h = drv.health().detail
    assert {n["state"] for n in h["nodes"].values()} == {"OPERATIONAL"}
    assert h["rpdo"] == ["0x6411:01/16", "0x6411:02/16", "0x6200:01/8", "0x2101:01/16"]
    drv.close()
    assert sim.state(IO) == "STOPPED"                          # CiA 401: outputs at error values


def test_encoder_scaling_and_negative_positions(rig):
    wiring = {"z": {"encoder_scale": -4.0, "encoder_offset": 1000}}
    sim, drv = rig(channels=wiring, initial_counts={"z": -2000, "shoulder": -2000})
    drv.open()
    r = drv.read()
    assert r.counts["z"] == -2000 and r.counts["shoulder"] == -2000
    assert sim.value(SHOULDER, 0x6004) == (-2000) & 0xFFFFFFFF     # UNSIGNED32 on the bus


def test_a_refused_sdo_is_a_typed_fault_and_the_module_is_not_started(rig):
    sim, drv = rig(before=lambda s: s.refuse(IO, 0x6443, 2, 0x06090030))
    with pytest.raises(DeviceRefused, match=r"node 16 \(I/O module\) refused writing 0x6443:02 "
                                            r"\(analogue output error mode.*0x06090030"):
        drv.open()
    assert drv.health().fault == "device_refused" and not drv.is_open
    assert sim.state(IO) != "OPERATIONAL"
    sim._refused.clear()
    drv.open()                                             # the module relents: a fresh start
    assert drv.read() and sim.state(IO) == "OPERATIONAL"


def test_wrong_device_at_a_node_id_and_a_missing_node(rig):
    sim, drv = rig(io_node=0x20, sdo_timeout_s=0.05)
    with pytest.raises(LinkLost, match=r"node 32 \(I/O module\).*no SDO answer"):
        drv.open()                                         # nothing answers at node 0x20
    assert sim.state(SHOULDER) != "OPERATIONAL"            # nothing was started
    sim2, drv2 = rig(io_node=ELBOW, channels={"elbow": {"encoder_node": IO}}, sim_channels={})
    with pytest.raises(DeviceRefused, match="node 16 is not a CiA 406 device"):
        drv2.open()                                        # the module where an encoder is


def test_mapping_a_non_mappable_object_is_refused_by_the_device(rig):
    """The simulated devices refuse what their EDS forbids (PDOMapping=0), like a real one:
    a PWM error level (0x2102) where the level should be."""
    sim, drv = rig(pwm_level_index=0x2102)
    with pytest.raises(DeviceRefused, match=r"RPDO1 \(the outputs\).*0x06040041"):
        drv.open()


# -- faults -------------------------------------------------------------------------------------
def test_lost_heartbeat_is_a_fault_with_outputs_zero(rig):
    sim, drv = rig()
    drv.open()
    cycles(drv, {"shoulder": 0.6}, 5)
    assert eventually(lambda: sim.terminal(0x6411, 2) == round(0.6 * 32767))
    sim.stop_heartbeat(SHOULDER)
    t0 = time.monotonic()
    with pytest.raises(HeartbeatLost, match=r"heartbeat of node 18 \(shoulder encoder\) lost"):
        cycles(drv, {"shoulder": 0.6}, 100)
    assert time.monotonic() - t0 < 1.0
    assert drv.health().fault == "heartbeat_lost" and isinstance(drv.fault, LinkLost)
    assert drv.outputs["shoulder"] == 0.0
    assert eventually(lambda: sim.terminal(0x6411, 2) == 0)   # the zero RPDO went out
    drv.reset()                                                # start-up again: 0x1017 anew
    cycles(drv, {"shoulder": 0.4}, 3)
    assert drv.health().ok and eventually(lambda: sim.terminal(0x6411, 2) == round(0.4 * 32767))


def test_emcy_is_a_fault_and_an_error_reset_is_not(rig):
    sim, drv = rig()
    drv.open()
    sim.emergency(Z, 0x0000)                                   # "error reset / no error"
    cycles(drv, {"z": -0.5}, 3)
    assert drv.health().ok and drv.health().detail["emcy"][0]["code"] == 0
    sim.emergency(IO, 0x2310, register=0x03)
    with pytest.raises(DeviceEmergency, match=r"EMCY from node 16 \(I/O module\): code 0x2310 "
                                              r"\(Current\), error register 0x03"):
        cycles(drv, {"z": -0.5}, 20)
    assert drv.health().fault == "device_emergency"
    assert eventually(lambda: sim.terminal(0x2101, 1) == 0)   # enable held low


def test_module_zeroes_its_outputs_when_the_host_goes_silent(rig):
    """The hardware watchdog: the loop freezes (no read, no write), the module's consumer
    heartbeat times out and it applies the error values the driver set at start-up (over a
    stored configuration that would have kept the outputs), sends EMCY 0x8130 and leaves
    OPERATIONAL; the driver reports it when the loop comes back, and a reset recovers."""
    sim, drv = rig(before=unsafe_module)
    drv.open()
    cycles(drv, {"shoulder": 0.6, "z": -0.5}, 8)
    assert eventually(lambda: sim.terminal(0x6411, 2) != 0 and sim.terminal(0x2101, 1) == 50)
    assert sim.heartbeat_events == 0                           # 8 cycles of 20 ms: held
    assert sim.terminal(0x6200, 1) == 0b11
    t0 = drv._last_beat                                        # the loop froze after this
    assert eventually(lambda: sim.heartbeat_events == 1, timeout=2.0)
    assert time.monotonic() - t0 >= 0.399                      # not before its 400 ms
    assert sim.terminal(0x6411, 2) == 0 and sim.terminal(0x2101, 1) == 0
    assert sim.terminal(0x6200, 1) == 0 and sim.drive("shoulder") == sim.drive("z") == 0.0
    assert (IO, 0x8130) in sim.emcy_sent and sim.state(IO) == "PRE-OPERATIONAL"
    with pytest.raises((DeviceEmergency, HeartbeatLost)) as e:
        for _ in range(50):                                    # the loop's next cycles
            drv.read()
            time.sleep(0.01)
    assert isinstance(e.value, DriverFault)
    assert "0x8130" in str(e.value) or "PRE-OPERATIONAL" in str(e.value)
    drv.reset()
    cycles(drv, {"shoulder": 0.3}, 3)
    assert sim.state(IO) == "OPERATIONAL"
    assert eventually(lambda: sim.terminal(0x6411, 2) == round(0.3 * 32767))


@pytest.mark.parametrize("fault", ["cut", "crash"])
def test_module_watchdog_after_a_cable_pull_or_a_crashed_host(rig, fault):
    sim, drv = rig()
    drv.open()
    cycles(drv, {"shoulder": 0.6}, 5)
    assert eventually(lambda: sim.terminal(0x6411, 2) != 0)
    if fault == "cut":
        sim.cut = True
    else:
        drv._net.disconnect()                                  # the process dies: no zero sent
        drv._net = None
    assert eventually(lambda: sim.heartbeat_events == 1, timeout=2.0)
    assert sim.terminal(0x6411, 2) == 0 and sim.drive("shoulder") == 0.0


# -- the z PWM over the bus -------------------------------------------------------------------
def test_z_pwm_duty_across_the_range(rig):
    sim, drv = rig(before=unsafe_module)
    drv.open()
    assert sim.terminal(0x2100, 1) == 100                      # period by SDO (was 37)
    for u in np.linspace(-1, 1, 9):
        drv.read()
        drv.write({"z": u})
        level = round(abs(u) * 100)
        assert eventually(lambda lv=level: sim.terminal(0x2101, 1) == lv)
        bits = sim.terminal(0x6200, 1)
        assert bits & 0b01 == 1 and (bits >> 1) & 1 == int(u < 0)   # speed, direction
        assert sim.drive("z") == pytest.approx(u, abs=0.005)  # the module's comparator
        assert drv.last_z["z"].level == level
    assert drv.health().detail["pwm"]["carrier_hz"] == 250


def test_z_moves_by_pwm(rig):
    sim, drv = rig()
    drv.open()
    z0 = drv.read().counts["z"]
    cycles(drv, {"z": -0.6}, 15)
    assert drv.read().counts["z"] < z0 - 8


def test_synchronous_rpdo_applies_at_the_next_sync(rig):
    sim, drv = rig(rpdo_transmission=1)
    drv.open()
    drv.read()
    drv.write({"shoulder": 0.5})
    time.sleep(0.05)
    assert sim.terminal(0x6411, 2) == 0 and sim.rpdos >= 1    # received, held for the SYNC
    drv.read()
    assert eventually(lambda: sim.terminal(0x6411, 2) == round(0.5 * 32767))


# -- the daemon's loop on the CANopen rig ---------------------------------------------------
@pytest.mark.slow
def test_the_control_loop_keeps_the_module_alive_and_a_fault_lets_its_watchdog_fire(rig, cfg):
    """The real fixed-rate loop (daemon/loop.py) on the CANopen rig: its cycles are the
    module's heartbeat (no watchdog event over many 100 ms windows); an EMCY is a loop fault
    (device_emergency, published), after which the loop does no I/O at all, so the module's
    own watchdog zeroes the outputs a second time, by itself."""
    from test_loop import PointController

    from shovel.daemon.lifecycle import Lifecycle
    from shovel.daemon.loop import ControlLoop, Mode

    # a loaded 2-core machine stalls threads ~100-300 ms: the simulated nodes' heartbeat
    # threads as much as the loop, so both watchdogs get room (what is tested is that the
    # loop's cycles keep the module alive, not how fast a loss is seen)
    sim, drv = rig(module_watchdog_ms=250, heartbeat_timeout_s=1.0)
    faults = []
    loop = ControlLoop(cfg, drv, PointController(cfg), Lifecycle(tolerance=0.5),
                       publish_fault=lambda b: faults.append(b) or True)
    loop.start()
    loop.run(duration=1.0)
    assert loop.mode is Mode.IDLE and loop.cycle >= 10, faults
    assert sim.syncs >= loop.cycle and sim.heartbeat_events == 0
    assert sim.state(IO) == "OPERATIONAL"
    sim.emergency(IO, 0x2310)
    loop.run(duration=0.3)
    assert loop.mode is Mode.FAULT and b"device_emergency" in faults[-1]
    assert eventually(lambda: sim.heartbeat_events == 1, timeout=2.0)
    assert sim.state(IO) == "PRE-OPERATIONAL" and sim.drive("shoulder") == 0.0
    assert sim.value(IO, 0x1016, 1) == (0x7F << 16) | 250
