"""The CAN I/O adapter (App. B's dSPACE set-up) against a simulated board on a virtual
bus, and the z axis's PWM (saw-tooth + comparator, the aliasing rule)."""

import itertools
import time

import numpy as np
import pytest
from can_board_sim import CANBoardSim

from shovel.config.errors import InvalidConfig, LinkLost, ProtocolError, StaleReading
from shovel.drivers import can_io, pwm
from shovel.drivers.can_io import CANIODriver
from shovel.drivers.registry import make_driver

_n = itertools.count()


@pytest.fixture
def board(cfg, request):
    made = []

    def make(mode="sync", channels=None, initial_counts=None, **options):
        ch = f"can-test-{next(_n)}"
        sim = CANBoardSim(cfg, ch, initial_counts, mode=mode, channels=channels,
                          watchdog_s=options.pop("watchdog_s", 10.0))
        options.setdefault("timeout_s", 0.2)     # the board is a thread on a busy machine
        drv = CANIODriver(cfg, interface="virtual", channel=ch, mode=mode,
                          channels=channels, **options)
        made.append((sim, drv))
        return sim, drv
    yield make
    for sim, drv in made:
        drv.close()
        sim.close()


def settle():
    time.sleep(0.01)


def eventually(pred, timeout=1.0):
    """Poll ``pred`` until true (the board runs in another thread); its last value."""
    t_end = time.monotonic() + timeout
    while not pred() and time.monotonic() < t_end:
        time.sleep(0.002)
    return pred()


# -- the PWM (pure) ----------------------------------------------------------------------
def test_pwm_design_refuses_an_aliased_carrier():
    d = pwm.pwm_design(25000, 250)
    assert d.period_samples == 100 and d.carrier_hz == 250 and d.duty_step == 0.01
    with pytest.raises(InvalidConfig, match="too close to the board's sample rate"):
        pwm.pwm_design(25000, 12500)
    with pytest.raises(InvalidConfig, match="carrier <= 500 Hz"):
        pwm.pwm_design(25000, 1000, min_samples=50)
    with pytest.raises(InvalidConfig):
        pwm.pwm_design(25000, 0)


def test_aliasing_is_why():
    """With two samples a period the comparator gives only 0, 1/2 or 1: 0.3 and 0.45 are
    the same speed (App. B: speed variation impossible); with 100 they differ."""
    coarse = pwm.PWMDesign(25000, 2)
    fine = pwm.PWMDesign(25000, 100)
    a, b = (pwm.enable_signal(pwm.threshold(x, coarse), 2, 1000).mean() for x in (0.3, 0.45))
    assert a == b
    a, b = (pwm.enable_signal(pwm.threshold(x, fine), 100, 1000).mean() for x in (0.3, 0.45))
    assert a == pytest.approx(0.3) and b == pytest.approx(0.45)


@pytest.mark.parametrize("u", np.linspace(-1, 1, 21))
def test_duty_and_direction_across_the_range(u):
    d = pwm.pwm_design(25000, 250)
    z = pwm.z_command(u, d)
    assert z.direction == (1 if u < 0 else 0)
    assert z.enable == (abs(u) >= d.duty_step / 2)
    assert z.speed == 1 and z.period_samples == 100
    wave = pwm.enable_signal(z.level, z.period_samples, 7 * z.period_samples, start=13)
    assert wave.mean() == pytest.approx(abs(u), abs=d.duty_step / 2)   # whole periods
    assert z.drive() == pytest.approx(u, abs=d.duty_step / 2)
    # the saw-tooth rises one count a sample and wraps each period
    saw = pwm.sawtooth(250, 100)
    assert saw[0] == 0 and saw[99] == 99 and saw[100] == 0


def test_frames_round_trip():
    assert can_io.decode_encoder(can_io.encode_encoder(-3554, 70000, 9, 1)) == \
        (-3554, 70000 & 0xFFFF, 9, 1)
    assert can_io.decode_command(can_io.encode_command([32767, -32767, 5, 0])) == \
        (32767, -32767, 5, 0)
    z = pwm.ZCommand(1, 1, True, 100, 37)
    assert can_io.decode_pwm(can_io.encode_pwm(z)) == z
    with pytest.raises(ProtocolError):
        can_io.decode_encoder(b"\x00" * 5)


# -- the driver against the board --------------------------------------------------------
def test_encoder_frames_decoded_with_scale_and_offset(board, cfg):
    wiring = {"shoulder": {"encoder_scale": -4.0, "encoder_offset": 1000}}
    sim, drv = board(channels=wiring, initial_counts={"shoulder": 321, "z": -2000})
    drv.open()
    r = drv.read()
    assert r.counts["shoulder"] == 321 and r.counts["z"] == -2000
    assert sim.syncs == 1
    assert drv.health().detail["frames_in"] == len(drv.axes)


def test_amplifier_frames_and_sign(board):
    sim, drv = board(channels={"elbow": {"sign": -1}})
    drv.open()
    drv.read()
    drv.write({"shoulder": 0.5, "elbow": 0.25})
    assert eventually(lambda: sim.analog[1] != 0)
    assert sim.analog[1] == round(0.5 * 32767)
    assert sim.analog[0] == -round(0.25 * 32767)           # inverted amplifier
    assert sim.drive("shoulder") == pytest.approx(0.5, abs=1e-4)
    assert sim.drive("elbow") == pytest.approx(0.25, abs=1e-4)   # the board inverts back


def test_z_pwm_on_the_board_across_the_range(board):
    sim, drv = board()
    drv.open()
    for u in np.linspace(-1, 1, 9):
        drv.read()
        drv.write({"z": u})
        assert eventually(lambda: sim.pwm_frames and sim.pwm_frames[-1] == drv.last_z["z"])
        z = sim.pwm[0]
        assert z.direction == int(u < 0) and z.enable == (u != 0)
        assert z.level == round(abs(u) * 100) and z.period_samples == 100
        assert sim.drive("z") == pytest.approx(u, abs=0.005)     # the board's comparator
    assert drv.health().detail["pwm"]["carrier_hz"] == 250


def test_z_moves_by_pwm(board):
    sim, drv = board()
    drv.open()
    z0 = drv.read().counts["z"]
    for _ in range(15):
        drv.read()
        drv.write({"z": -0.6})
        time.sleep(0.02)
    assert drv.read().counts["z"] < z0 - 8


def test_aliased_carrier_refused_in_config(cfg):
    with pytest.raises(InvalidConfig, match="aliased"):
        make_driver(cfg, kind="can", interface="virtual", channel="x", pwm_carrier_hz=5000)


def test_bad_wiring_refused(cfg):
    with pytest.raises(InvalidConfig, match="share"):
        CANIODriver(cfg, channels={"elbow": {"encoder": 1}})
    with pytest.raises(InvalidConfig, match="mode"):
        CANIODriver(cfg, mode="poll")
    with pytest.raises(InvalidConfig, match="output must be"):
        CANIODriver(cfg, channels={"z": {"output": "dac"}})


def test_silent_board_is_a_lost_link(board):
    sim, drv = board(timeout_s=0.02)
    drv.open()
    drv.read()
    drv.write({"shoulder": 0.7})
    sim.silent = True
    t0 = time.monotonic()
    with pytest.raises(LinkLost, match="board silent"):
        drv.read()
    assert time.monotonic() - t0 < 0.2
    assert drv.outputs["shoulder"] == 0.0
    assert eventually(lambda: sim.drive("shoulder") == 0.0)   # the zero frame went out


def test_stream_mode_and_a_board_that_stops(board):
    sim, drv = board(mode="stream")
    drv.open()
    r0 = drv.read()
    time.sleep(0.05)
    r1 = drv.read()
    assert r1.t > r0.t and sim.syncs == 0
    sim.silent = True
    with pytest.raises(StaleReading):
        for _ in range(20):
            drv.read()
            drv.write({"shoulder": 0.3})
            time.sleep(0.02)
    assert drv.outputs["shoulder"] == 0.0


def test_malformed_frame_is_a_protocol_fault(board):
    sim, drv = board(mode="stream")
    drv.open()
    drv.read()
    sim.send_malformed()
    time.sleep(0.05)
    with pytest.raises(ProtocolError, match="encoder frame of 3 bytes"):
        drv.read()
    assert drv.health().fault == "protocol_error"


def test_board_watchdog_reported(board):
    sim, drv = board(watchdog_s=0.1)
    drv.open()
    drv.read()
    drv.write({"shoulder": 0.5})
    time.sleep(0.2)                                   # no commands: the board's watchdog
    drv.read()
    assert drv.health().detail["board_outputs_off"] is True
    drv.write({"shoulder": 0.5})
    settle()
    drv.read()
    assert drv.health().detail["board_outputs_off"] is False
