"""The RT100 protocol (pure) and the serial driver against the simulated boards on a real
pseudo-terminal (pyserial on the slave, tests/rt100_board_sim.py on the master; the
simulator is written from the public reverse-engineering, BarnabyShearer/rt100, not from
the driver)."""

import time
import tomllib

import numpy as np
import pytest
from rt100_board_sim import MAX_FORCE, SPEED, RT100BoardSim

from shovel.config.errors import (
    DriverFault,
    EncoderJump,
    FaultLatched,
    HomingFailed,
    InvalidCommand,
    InvalidConfig,
    LinkLost,
    LinkTooSlow,
    MovedAfterStop,
    ProtocolError,
    StopFailed,
)
from shovel.config.rig import default_config_path, parse_config
from shovel.drivers import rt100_protocol as proto
from shovel.drivers.registry import make_driver
from shovel.drivers.rt100_serial import RT100SerialDriver

SH, Z, EL = proto.CONTROLLERS["shoulder"], proto.CONTROLLERS["z"], proto.CONTROLLERS["elbow"]
STEP = 0.08


def config(axes=None, serial=None, **rig):
    path = default_config_path()
    data = tomllib.loads(path.read_text())
    data["rig"].update(rig)
    data["axes"].update(axes or {})
    data["driver"]["serial"].update(serial or {})
    return parse_config(data, path)


def board(positions=None, **kw):
    kw.setdefault("baudrate", proto.BAUDRATE)
    kw.setdefault("turnaround_s", 0.0005)
    kw.setdefault("speed_scale", 5.0)
    return RT100BoardSim(positions if positions is not None else {SH: 300, Z: -1000, EL: 100},
                         **kw)


@pytest.fixture
def sim():
    s = board(homed=True)
    yield s
    s.close()


def driver(cfg, sim, **kw):
    kw.setdefault("assume_homed", True)
    # the boards are a thread of this process: on a loaded machine they answer late
    kw.setdefault("timeout_s", 0.15)
    kw.setdefault("max_age_s", 0.5)
    return RT100SerialDriver(cfg, port=sim.port, **kw)


def cycles(d, commands, n, step=STEP):
    """The daemon's cycle: read, write, wait out the step."""
    r = None
    for _ in range(n):
        t = time.monotonic()
        r = d.read()
        d.write(commands)
        time.sleep(max(0.0, t + step - time.monotonic()))
    return r


def finish(job, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not job.done:
        assert time.monotonic() < deadline, f"job not done: {job.progress}"
        job.step()
        time.sleep(0.01)
    return job.progress


def frames(sim, first=None):
    return [f for f in sim.log if first is None or f[0] in first]


# -- the protocol, byte by byte ----------------------------------------------------------
@pytest.mark.parametrize("value, nibble_xor", [(0x1234, 0x1 ^ 0x2 ^ 0x3 ^ 0x4), (0, 0),
                                               (0xFFFF, 0), (-1, 0), (-2, 0x1), (0x00A5, 0xF),
                                               (2630, 0xA ^ 0x4 ^ 0x6)])
def test_checksum_is_the_xor_of_four_nibbles(value, nibble_xor):
    assert proto.checksum(value) == nibble_xor


def test_encodings_follow_the_reference():
    assert proto.read_position(2).request == b"\x4a"
    assert proto.decode_position(b"\x00\x1e\xf2") == -3554            # 0xF21E
    tx = proto.define_position(1, -2)                                 # sets the counter
    assert tx.request == b"\x59\xfe\xff" and tx.expect == 0xA1 and tx.reply_len == 1
    sel, val = proto.write_parameter(1, proto.Param.SPEED, 30)
    assert sel.request == bytes((0x71, 4, 0xCC)) and sel.expect == 0xE0
    assert val.request == bytes((0x79, 30, 0)) and val.expect == 0xF0 | proto.checksum(30)
    sel, val = proto.new_position(2, -100)                            # a move's target
    assert sel.request == bytes((0x72, 3, 0xCC)) and val.request == b"\x7a\x9c\xff"
    # the reference's starts: 0xAC to board 0 (wrist 2, 3), 0xBF to board 1 (0..4)
    assert proto.start([2, 3]).request == b"\xac" and proto.start(range(5)).request == b"\xbf"
    assert proto.start([1]).optional and proto.start([1]).expect is None
    assert proto.stop(proto.StopMode.RAMP).request == b"\x25"
    assert proto.stop().expect == 0x00                                # a checked stop
    st = proto.status()
    assert st.request == b"\x17" and st.reply_len == 2 and st.more
    assert proto.decode_status(b"\x00\x01")["moving"]
    assert not proto.decode_status(b"\x00\x00\x07")["moving"]
    assert proto.switch_board().request == b"\x29" and proto.switch_board().expect == 0
    assert proto.identify().request == b"\x01" and proto.decode_board(b"\x21") == 1
    with pytest.raises(proto.ProtocolViolation):
        proto.decode_board(b"\x7f")
    assert proto.resync_bytes() == b"\x00\x00"
    with pytest.raises(ValueError):
        proto.define_position(1, 40000)
    with pytest.raises(ValueError):
        proto.read_position(5)
    with pytest.raises(ValueError):
        proto.start([])


def test_manual_drive_field():
    # z (controller 2) forwards is bit 4; gripper (4) backwards is bits 8-9 = 0b10
    tx = proto.manual_drive({2: proto.Drive.FORWARDS, 4: proto.Drive.BACKWARDS})
    assert tx.request == bytes((0x80, 0x10, 0x02)) and tx.expect == 0x00
    drives = proto.decode_drives(proto.encode_drives({1: 1, 3: 3}))
    assert drives[1] == proto.Drive.FORWARDS and drives[3] == proto.Drive.STOP_UNPOWERED
    assert drives[0] == proto.Drive.STOP_POWERED


def test_request_lengths_cover_every_command():
    one = [0x00, 0x01, 0x29, 0x17, 0x24, 0x27, 0x48, 0x4F, 0xA1, 0xBF]
    three = [0x58, 0x5F, 0x70, 0x77, 0x78, 0x7F, 0x80]
    assert [proto.request_length(b) for b in one] == [1] * len(one)
    assert [proto.request_length(b) for b in three] == [3] * len(three)
    assert proto.request_length(0x99) is None and proto.request_length(0xA0) is None


def test_the_step_moves_sustain_for_two_and_three_axes():
    """Per axis a read (1 + 3 bytes) and a NEW_POSITION (2 x (3 + 1)), a start (1 + 1) a
    board: 26 bytes for two axes, 38 for three, at 960 bytes/s, plus a turnaround per
    transaction and 20 % for the host."""
    assert proto.BAUDRATE / proto.BITS_PER_BYTE == 960
    r2 = proto.serial_rate(2, turnaround_s=0.0, margin=0.0)
    assert (r2.transactions, r2.bytes) == (7, 26) and r2.cycle_s == pytest.approx(26 / 960)
    r2 = proto.serial_rate(2, turnaround_s=0.002)
    assert r2.cycle_s == pytest.approx(26 / 960 + 7 * 0.002) and r2.min_step == 0.05
    r3 = proto.serial_rate(3, turnaround_s=0.002)
    assert (r3.transactions, r3.bytes) == (10, 38) and r3.min_step == 0.072
    assert proto.serial_rate(3, turnaround_s=0.0).min_step == 0.048
    # an axis on the other board adds a switch (0x29, 0x01) per board and a second start
    two = proto.serial_rate([(1, 1), (1, 2), (0, 2)], turnaround_s=0.002)
    assert two.boards == 2 and two.transactions == 10 + 1 + 4
    # the default 0.03 s step carries 28.8 bytes: not even two axes' 26 with turnarounds
    assert r2.min_step > 0.03


# -- configuration -----------------------------------------------------------------------
def test_the_step_the_line_cannot_carry_is_refused(cfg):
    with pytest.raises(InvalidConfig, match="shorter than the 0.072 s"):
        RT100SerialDriver(config(serial={"step": 0.03}), port="x")
    d = RT100SerialDriver(cfg, port="x")                       # [driver.serial] step = 0.08
    assert d.step == 0.08 and d.min_step() == 0.072
    assert RT100SerialDriver(config(serial={"step": 0.03}), port="x",
                             strict_step=False).min_step() > 0.03
    with pytest.raises(InvalidConfig, match="controllers.shoulder must be"):
        RT100SerialDriver(cfg, port="x", controllers={"shoulder": [2, 1]})
    with pytest.raises(InvalidConfig, match="another axis's"):
        RT100SerialDriver(cfg, port="x", controllers={"shoulder": [1, 2]})
    with pytest.raises(InvalidConfig, match="unknown parameter"):
        RT100SerialDriver(cfg, port="x", parameters={"z": {"SPEEED": 3}})
    with pytest.raises(InvalidConfig, match="stop_mode"):
        RT100SerialDriver(cfg, port="x", stop_mode="free_off")   # "Allow power", not a stop


def test_the_drivers_axes_are_the_controllers_checked_at_load(cfg):
    """`--driver serial` on the shipped rig crashed the controller (KeyError 'elbow'): the
    driver now drives every configured axis, and a rig file whose list lacks one is
    refused as it loads."""
    from shovel.daemon.jobs import rig_for_driver
    from shovel.daemon.loop import ControlLoop
    from shovel.planning.control.controller import PlaneController

    with pytest.raises(InvalidConfig, match=r"\[driver.serial\] axes lacks elbow"):
        config(serial={"axes": ["shoulder", "z"]})
    with pytest.raises(InvalidConfig, match="names wrist, which has no"):
        config(serial={"axes": ["shoulder", "z", "elbow", "wrist"]})
    s = board(homed=True)
    try:
        d = make_driver(cfg, kind="serial", port=s.port)
        run_cfg = rig_for_driver(cfg, d)
        assert run_cfg.step == 0.08 and set(d.axes) == set(cfg.axes)
        loop = ControlLoop(run_cfg, d, PlaneController(run_cfg))
        loop.start()
        for _ in range(3):
            loop.run_cycle(time.monotonic(), 0.0)
        assert loop.mode.value == "idle" and loop.faults == 0, loop.lifecycle.fault_kind
        assert set(loop.counts) == {"shoulder", "z", "elbow"}
        d.close()
    finally:
        s.close()


# -- opening, moving ---------------------------------------------------------------------
def test_open_starts_the_line_and_selects_boards_as_the_reference(cfg):
    s = board(homed=True)
    s.board = 0
    try:
        d = driver(cfg, s, parameters={"z": {"SPEED": 30, "max_force": 20}})
        d.open()
        log = s.log
        assert log[0] == b"\x00"                            # start-up byte, then a flush
        for i, f in enumerate(log):                        # 0x01 only right after 0x29
            if f == b"\x01":
                assert log[i - 1] == b"\x29"
        assert s.board == 1
        assert s.axes[Z].params[SPEED] == 30 and s.axes[Z].params[MAX_FORCE] == 20
        assert d.read().counts == {"shoulder": 300, "z": -1000, "elbow": 100}
        h = d.health().detail
        assert h["board_status"]["1"]["moving"] is False
        assert 0 <= h["measured_turnaround_s"] < 0.01 and h["min_step"] <= d.step
        d.close()
    finally:
        s.close()


def test_a_lone_identify_goes_unanswered_so_the_driver_never_sends_one(sim):
    import serial

    p = serial.Serial(sim.port, proto.BAUDRATE, timeout=0.1)
    p.write(b"\x01")
    assert p.read(1) == b""                                # unanswered
    p.write(b"\x29")
    assert p.read(1) == b"\x00"
    p.write(b"\x01")
    assert p.read(1) == b"\x20"                            # board 0 listens after one switch
    p.close()


def test_moves_are_new_position_and_start_and_really_move_the_arm(sim, cfg):
    d = driver(cfg, sim)
    d.open()
    p0 = sim.position(SH)
    cycles(d, {"shoulder": 0.5}, 12)
    moved = sim.position(SH) - p0
    g = d.gain["shoulder"]
    assert moved == pytest.approx(12 * 0.5 * g * STEP, abs=0.3 * 12 * 0.5 * g * STEP)
    assert d.read().counts["shoulder"] == sim.counter(SH)     # the counter is the arm's
    log = sim.log
    assert bytes((0x71, 3, 0xCC)) in log                      # NEW_POSITION of controller 1
    assert any(f[0] == 0x79 for f in log)
    assert b"\xa2" in log                                     # start, bit 1: the shoulder
    assert not frames(sim, range(0x58, 0x60))                 # never a counter definition
    assert sim.position(Z) == -1000                           # u = 0: untouched
    d.close()


def test_targets_do_not_wind_up_and_zeros_stop_both_boards(sim, cfg):
    sim.stick(SH)
    d = driver(cfg, sim, stall_time_s=0)
    d.open()
    cycles(d, {"shoulder": 1.0}, 15)
    assert d._sent["shoulder"] == pytest.approx(300 + d.max_lead["shoulder"], abs=1.5)
    sim.heal()
    n = len(sim.stops)
    d.write({})                                               # zeros after a move
    assert sorted(sim.stops[n:]) == [(0, 0), (1, 0)]
    assert sim.moving(SH) == 0.0
    d.write({})                                               # nothing more to stop
    assert len(sim.stops) == n + 2
    d.close()


def test_starts_that_go_unanswered_still_move_without_resyncs(cfg):
    s = board(homed=True, start_reply=False, status_bytes=2)
    try:
        d = driver(cfg, s)
        d.open()                                              # a 2-byte status is enough
        p0 = s.position(Z)
        cycles(d, {"z": -0.8}, 8)
        assert s.position(Z) < p0 - 20
        h = d.health().detail
        assert h["unanswered_starts"] >= 1 and h["resyncs"] == 0 and h["protocol_errors"] == 0
        assert d.health().ok
        d.close()
    finally:
        s.close()


# -- homing and jogging ------------------------------------------------------------------
def test_counters_read_zero_at_power_on_and_homing_defines_them(cfg):
    """Homing as the reference does it: power allowed, SPEED 150 and MAX_FORCE 30, each
    axis (z, shoulder, elbow) driven forwards into its end stop three times, its counter
    defined there at its maximum, moved to its home count (z last)."""
    s = board({SH: 2300, Z: -400, EL: 1900}, homed=False, speed_scale=20.0)
    try:
        d = driver(cfg, s, assume_homed=False, home_settle_s=0.15)
        d.open()
        assert not d.homed and d.read().counts == {"shoulder": 0, "z": 0, "elbow": 0}
        n = len(s.log)
        job = d.home()
        phases = []
        deadline = time.monotonic() + 30
        while not job.done:
            assert time.monotonic() < deadline
            p = job.step()
            phases.append((p["phase"], p.get("axis")))
            time.sleep(0.01)
        log = s.log[n:]
        assert log[:1] == [b"\x27"] or b"\x27" in log[:4]                 # "Allow power"
        for c in (0, 1, 2):
            assert bytes((0x70 + c, SPEED, 0xCC)) in log and bytes((0x78 + c, 150, 0)) in log
            assert bytes((0x70 + c, MAX_FORCE, 0xCC)) in log
        defines = [f for f in log if 0x58 <= f[0] < 0x60]
        assert defines == [b"\x5a\x00\x00", b"\x59" + (2630).to_bytes(2, "little"),
                           b"\x58" + (2206).to_bytes(2, "little")]        # z, shoulder, elbow
        assert bytes((0x80, 0x10, 0x00)) in log                            # z forwards
        order = [a for ph, a in phases if ph == "defined"]
        assert order == ["z", "shoulder", "elbow"]
        assert [a for ph, a in phases if ph == "to_home"][-1] == "z"       # z moves last
        assert d.homed and d.job is None
        r = d.read().counts
        assert r == {"shoulder": 0, "z": -3129, "elbow": 0}                # the home pose
        for key, a in ((SH, "shoulder"), (Z, "z"), (EL, "elbow")):
            assert s.position(key) == pytest.approx(r[a], abs=1)          # counter == arm
        d.close()
    finally:
        s.close()


def test_homing_fails_when_an_axis_never_comes_to_rest(cfg):
    s = board(homed=False)
    s.axes[Z].hi = 1e9                                        # no end stop to stop it
    try:
        d = driver(cfg, s, assume_homed=False, home_timeout_s=0.6)
        d.open()
        job = d.home()
        with pytest.raises(HomingFailed, match="z did not come to rest"):
            finish(job, 10)
        assert not d.homed and d.health().fault == "homing_failed"
        assert s.moving(Z) == 0.0                             # the stop ended the drive
        d.close()
    finally:
        s.close()


def test_jog_moves_one_axis_its_distance_within_bounds(sim, cfg):
    """A jog is a move of one axis (NEW_POSITION and start): the board's trajectory ends
    it at the target — even if the link goes mid-jog — and a stop ends it in time."""
    d = driver(cfg, sim, jog_max_counts=2000)
    d.open()
    n = len(sim.log)
    p = finish(d.jog("z", -100, 3.0))
    assert p["ended_by"] == "distance" and p["moved"] == -100
    assert bytes((0x72, 3, 0xCC)) in sim.log[n:] and b"\xa4" in sim.log[n:]
    here = sim.position(Z)
    time.sleep(0.2)
    assert sim.position(Z) == pytest.approx(here, abs=1)      # at rest after the jog
    n = len(sim.stops)
    p = finish(d.jog("shoulder", 1500, 0.25))                 # the time bound: a stop
    assert p["ended_by"] == "time" and 0 < p["moved"] < 1500 and len(sim.stops) == n + 2
    z = sim.position(Z)
    job = d.jog("z", -200, 3.0)
    job.step()
    sim.pull_cable()                                          # the link lost mid-jog ...
    time.sleep(0.6)
    assert sim.position(Z) == pytest.approx(z - 200, abs=1)   # ... it ends at its target
    sim.plug_cable()
    d.reset()
    with pytest.raises(InvalidCommand, match="leaves its travel"):
        d.jog("z", 1400, 3.0)                                 # past z's top end-stop
    with pytest.raises(InvalidCommand, match="1 .. 2000 counts"):
        d.jog("z", -2001, 3.0)
    d.close()
    d = driver(cfg, sim, assume_homed=False)
    d.open()
    with pytest.raises(InvalidCommand, match="not homed"):
        d.jog("z", -50, 1.0)
    d.close()


# -- the line in trouble -----------------------------------------------------------------
def test_a_flipped_read_bit_never_takes_the_stop_as_its_arguments(cfg):
    """The issue's case: a read 0x49 arrives as 0x59 (define the shoulder's counter, 3
    bytes). The read times out; the line is resynchronised — two 0x00 complete the frame —
    before any other byte; the stop reaches both boards and is acknowledged; the counter
    that was redefined shows as an encoder jump, and the rig is no longer homed."""
    s = board(homed=True, speed_scale=1.0)
    try:
        d = driver(cfg, s)
        d.open()
        cycles(d, {"shoulder": 0.6}, 4)
        s.flip_next(0x49, 0x59)
        with pytest.raises(DriverFault) as e:
            cycles(d, {"shoulder": 0.6}, 4)
        assert isinstance(e.value, EncoderJump)
        log = s.log
        k = next(i for i, f in enumerate(log) if f[0] == 0x59)
        assert log[k] == b"\x59\x00\x00"                      # completed by the resync
        assert not any(f[0] in range(0x58, 0x60) and 0x24 in f[1:] for f in log)
        assert sorted(set(s.stops[-2:])) == [(0, 0), (1, 0)]  # both boards acknowledged
        here = s.position(SH)
        time.sleep(0.3)
        assert s.position(SH) == pytest.approx(here, abs=1)   # and the shoulder rests
        assert not d.homed and d.health().fault == "encoder_jump"
        assert d.health().detail["resyncs"] >= 1
        d.close()
    finally:
        s.close()


def test_a_stop_is_repeated_until_acknowledged(sim, cfg):
    d = driver(cfg, sim)
    d.open()
    cycles(d, {"z": 0.5}, 3)
    sim.flip_next(0x24, 0x34)                                 # the first stop is lost
    d.stop()
    assert d.health().ok and sorted(sim.stops[-2:]) == [(0, 0), (1, 0)]
    assert d.health().detail["resyncs"] >= 1
    cycles(d, {"z": 0.5}, 2)
    for _ in range(2 * d.stop_attempts):                      # a board that never hears it
        sim.flip_next(0x24, 0x34)
    with pytest.raises(StopFailed, match="not acknowledged"):
        d.stop()
    assert d.health().fault == "stop_failed"
    d.close()


def test_an_axis_moving_after_an_acknowledged_stop_is_a_fault_of_its_own(sim, cfg):
    d = driver(cfg, sim)
    d.open()
    cycles(d, {"z": 0.5}, 3)
    d.stop()                                                  # acknowledged ...
    sim.ignore_stops = True
    sim.runaway(SH, +1)                                       # ... and the shoulder drives on
    n = len(sim.stops)
    with pytest.raises(MovedAfterStop, match="shoulder moved"):
        cycles(d, {}, 20)                                     # a stopped loop reads
    assert d.health().fault == "moved_after_stop" and len(sim.stops) > n   # stop repeated
    # in fault the loop does not read: the watch finds it, once, and repeats the stop
    sim.heal()
    sim.ignore_stops = False
    d.reset()
    with pytest.raises(InvalidCommand):
        d.write({"wrist": 1.0})                               # a fault, the boards stopped
    assert d.watch() is None                                  # at rest: nothing to report
    sim.ignore_stops = True
    sim.runaway(Z, -1)
    time.sleep(0.2)
    found = d.watch()
    assert isinstance(found, MovedAfterStop) and found.axis == "z"
    assert d.health().fault == "moved_after_stop"
    n = len(sim.stops)
    time.sleep(0.1)
    assert d.watch() is None and len(sim.stops) > n          # reported once, stop repeated
    sim.ignore_stops = False
    d.close()


def test_a_stray_byte_misaligns_one_read_and_the_retry_waits_for_the_line(sim, cfg):
    d = driver(cfg, sim)
    d.open()
    d.read()
    sim.stray(b"\x7f")                 # the next reply: 7f 00 2c | 01 -> misaligned
    r = d.read()
    assert r.counts == {"shoulder": 300, "z": -1000, "elbow": 100}
    h = d.health()
    assert h.ok and h.detail["protocol_errors"] == 1 and h.detail["resyncs"] == 1
    assert d.read().counts == r.counts and d.health().detail["protocol_errors"] == 1
    sim.garbage(7)                     # a burst between transactions: flushed
    time.sleep(0.02)
    assert d.read().counts == r.counts and d.health().ok
    d.close()


def test_a_noisy_line_is_a_protocol_fault(sim, cfg):
    d = driver(cfg, sim, retries=1)
    d.open()
    cycles(d, {"z": 0.5}, 2)
    sim.noisy = True
    with pytest.raises(ProtocolError):
        cycles(d, {"z": 0.5}, 10)
    assert all(v == 0.0 for v in d.outputs.values())
    assert d.health().fault == "protocol_error"
    d.close()


def test_cable_pulled_mid_move(sim, cfg):
    d = driver(cfg, sim, timeout_s=0.05)
    d.open()
    cycles(d, {"shoulder": 1.0, "z": -1.0}, 8)
    target = d._sent["shoulder"]
    sim.pull_cable()
    t0 = time.monotonic()
    with pytest.raises(LinkLost, match="no reply"):
        cycles(d, {"shoulder": 1.0, "z": -1.0}, 3)
    assert time.monotonic() - t0 < 1.5                        # stops tried on a dead line
    assert d.outputs == {"shoulder": 0.0, "z": 0.0, "elbow": 0.0}
    assert d.health().fault == "link_lost"
    time.sleep(0.3)
    # the board ends at the last target it got, at most max_lead past the arm
    assert sim.position(SH) == pytest.approx(target, abs=1)
    assert sim.moving(SH) == 0.0
    sim.plug_cable()
    d.reset()
    assert d.health().ok and d.homed
    d.close()
    assert sorted(sim.stops[-2:]) == [(0, 0), (1, 0)]


def test_unplug_and_replug_then_reset_reopens_the_port(cfg):
    """The USB adapter pulled and put back: the old handle is dead for good; reset closes
    and reopens the port. The boards kept power, so the rig stays homed; boards that lost
    power read 0 again, and the driver says it must home again."""
    s = board(homed=True)
    try:
        d = driver(cfg, s)
        d.open()
        cycles(d, {"z": 0.5}, 3)
        s.unplug()
        with pytest.raises(LinkLost):
            d.read()
        with pytest.raises(LinkLost):
            d.reset()                                         # still unplugged
        s.replug()
        r = d.reset()
        assert d.health().ok and d.homed
        assert r.counts["z"] == s.counter(Z)
        cycles(d, {"z": -0.5}, 3)                             # it moves again
        s.unplug()
        s.power_cycle()
        s.replug()
        with pytest.raises(LinkLost):
            d.read()
        d.reset()
        assert d.health().ok and not d.homed
        assert "home again" in " ".join(d.health().detail["warnings"])
        d.close()
    finally:
        s.close()


def test_a_slow_board_is_measured_at_open_and_refused(cfg):
    s = board(homed=True, turnaround_s=0.015)
    try:
        d = driver(cfg, s)
        with pytest.raises(LinkTooSlow, match=r"measured board turnaround 1[5-9]\.\d ms"):
            d.open()
        assert d.health().fault == "link_too_slow"
        d = driver(cfg, s, strict_step=False)
        d.open()
        h = d.health().detail
        assert h["min_step"] > d.step and "shorter than" in h["warnings"][0]
        assert d.read().counts["z"] == -1000                  # it works, slowly
        d.close()
    finally:
        s.close()


def test_jog_and_home_are_refused_in_fault(sim, cfg):
    d = driver(cfg, sim)
    d.open()
    with pytest.raises(InvalidCommand):
        d.write({"wrist": 1.0})
    with pytest.raises(FaultLatched, match="reset"):
        d.jog("z", -50, 1.0)
    with pytest.raises(FaultLatched, match="reset"):
        d.home()
    d.close()


# -- the real daemon ---------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.e2e
def test_the_daemon_homes_the_arm_and_the_default_goal_arrives(tmp_path):
    """`shovel run --driver serial` on the shipped rig file with the port changed, against
    the boards on a pty (real Zenoh, real MCAP): goals refused until homed, `shovel cmd
    home --wait`, then the default field's goal arrives, its route entering the field from
    the home pose above it without touching an obstacle; `shovel jog`.

    One more change than the port, for this shared test machine: the pty's bytes pass
    through kernel workers that other processes' real-time threads can hold off for a
    quarter of a second, so the reply timeout is 0.3 s and a reading may be 0.4 s old (a
    real adapter's board answers within milliseconds; the shipped 0.05 s and 0.1 s), and the
    step is 0.1 s: the board's turnaround is measured at open, and on a loaded machine the
    pty's adds up to 3 ms to the simulated board's 2 ms, past what the shipped 0.08 s
    sustains for three axes (the daemon then refuses to start, `link_too_slow`, as it
    should; `test_the_step_the_line_cannot_carry_is_refused` covers that)."""
    import json
    import subprocess
    import sys

    from rig_watch import rig_file

    from shovel.daemon.logger import read_log
    from shovel.daemon.spawn import DaemonProcess
    from shovel.planning.coarse.field import load_field, points_in_obstacles

    field = load_field("narrow-passage")
    s = board({SH: 1200, Z: -2500, EL: -400}, homed=False, speed_scale=20.0, realtime=True)
    try:
        rig = rig_file(tmp_path, port=f'"{s.port}"', max_age_s="0.4")
        text = rig.read_text()
        serial_timeout = [line for line in text.splitlines()
                          if line.startswith("timeout_s = 0.05") and "retried" in line]
        assert len(serial_timeout) == 1
        step = [line for line in text.splitlines() if line.startswith("step = 0.08")]
        assert len(step) == 1
        rig.write_text(text.replace(serial_timeout[0], "timeout_s = 0.3")
                       .replace(step[0], "step = 0.1"))
        with DaemonProcess(tmp_path / "logs", config=rig, driver="serial") as d:
            assert "runs the loop at 0.1 s" in d.stderr() and "not homed" in d.stderr()
            cli = [sys.executable, "-m", "shovel.daemon"]
            with d.client() as c:
                states, faults = [], []
                c.subscribe("state", states.append)
                c.subscribe("fault", faults.append)
                goal = {"target": field.goal.tolist()}
                r = c.query("goal", goal, timeout=10)
                assert not r["accepted"] and r["error"] == "not_homed", r
                home = subprocess.run(cli + ["cmd", "home", "--wait", "--connect", d.endpoint],
                                      capture_output=True, text=True, timeout=90)
                assert home.returncode == 0, home.stderr[-2000:]
                assert "homed: shoulder 0, z -3129, elbow 0" in home.stdout
                assert any(st.get("mode") == "homing" for st in states)
                r = c.query("goal", goal, timeout=30)
                assert r["accepted"], (r, d.stderr()[-1500:])
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline and not any(
                        (st.get("goal") or {}).get("status") == "arrived" for st in states):
                    time.sleep(0.2)
                assert any((st.get("goal") or {}).get("status") == "arrived"
                           for st in states), (states[-1], faults, d.stderr()[-1500:])
                assert not faults, (faults, d.stderr()[-1500:])
                jog = subprocess.run(cli + ["jog", "z", "2", "--wait", "--json",
                                            "--connect", d.endpoint],
                                     capture_output=True, text=True, timeout=60)
                assert jog.returncode == 0, jog.stderr[-2000:]
                out = json.loads(jog.stdout)
                assert out["ended_by"] == "distance" and 4 <= out["moved"] <= 11
        # the arm is really there: the counters are the arm's after homing
        target = [cfg_axis.to_counts(v) for cfg_axis, v in
                  zip([load_config_axes()["shoulder"], load_config_axes()["z"]],
                      field.goal, strict=True)]
        assert s.position(SH) == pytest.approx(target[0], abs=4)
        assert s.position(Z) == pytest.approx(target[1] + out["moved"], abs=4)
        log = read_log(d.log_paths()[0], ["/goal", "/state", "/log"])
        events = [m.data for m in log.messages if m.topic == "/goal"]
        assert any(e.get("event") == "arrived" for e in events)
        homing = [m.data for m in log.messages if m.topic == "/log"
                  and m.data.get("event") == "home"]
        assert [h["status"] for h in homing] == ["started", "done"]
        moving = np.array([m.data["plane"] for m in log.messages if m.topic == "/state"
                           and m.data["mode"] == "moving"])
        assert len(moving) > 5
        inside = (moving[:, 1] <= field.bounds[1][1])
        assert not points_in_obstacles(field.mins, field.maxs, moving[inside]).any()
    finally:
        s.close()


def load_config_axes():
    from shovel.config.rig import load_config

    return load_config().axes
