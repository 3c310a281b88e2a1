"""The RT100 protocol (pure) and the serial driver against simulated boards on a real pty."""

import time
import tomllib

import pytest
from rt100_board_sim import RT100BoardSim

from shovel.config.errors import InvalidConfig, LinkLost, ProtocolError
from shovel.config.rig import default_config_path, parse_config
from shovel.drivers import rt100_protocol as proto
from shovel.drivers.registry import make_driver
from shovel.drivers.rt100_serial import RT100SerialDriver

SHOULDER, Z = proto.CONTROLLERS["shoulder"], proto.CONTROLLERS["z"]


def config(axes=None, **rig):
    path = default_config_path()
    data = tomllib.loads(path.read_text())
    data["rig"].update(rig)
    data["axes"].update(axes or {})
    return parse_config(data, path)


@pytest.fixture
def sim():
    s = RT100BoardSim({SHOULDER: 100, Z: -1000, (1, 0): 0})
    yield s
    s.close()


# -- the protocol, byte by byte ----------------------------------------------------------
@pytest.mark.parametrize("value, nibble_xor", [(0x1234, 0x1 ^ 0x2 ^ 0x3 ^ 0x4), (0, 0),
                                               (0xFFFF, 0), (-1, 0), (-2, 0x1), (0x00A5, 0xF),
                                               (2630, 0xA ^ 0x4 ^ 0x6)])
def test_checksum_is_the_xor_of_four_nibbles(value, nibble_xor):
    assert proto.checksum(value) == nibble_xor


def test_encodings():
    assert proto.read_position(2).request == b"\x4a"
    assert proto.decode_position(b"\x00\x1e\xf2") == -3554            # 0xF21E
    tx = proto.write_position(1, -2)
    assert tx.request == b"\x59\xfe\xff" and tx.expect == 0xA1 and tx.reply_len == 1
    sel, val = proto.write_parameter(1, proto.Param.SPEED, 30)
    assert sel.request == bytes((0x71, 4, 0xCC)) and sel.expect == 0xE0
    assert val.request == bytes((0x79, 30, 0)) and val.expect == 0xF0 | proto.checksum(30)
    assert proto.stop(proto.StopMode.RAMP).request == b"\x25"
    assert proto.status().request == b"\x17" and proto.status().reply_len == 3
    assert proto.decode_status(b"\x00\x01\x00")["moving"]
    assert proto.query_board().request == b"\x01"
    assert proto.decode_board(b"\x21") == 1
    with pytest.raises(proto.ProtocolViolation):
        proto.decode_board(b"\x7f")
    assert proto.switch_board().request == b"\x29" and proto.switch_board().expect == 0
    with pytest.raises(ValueError):
        proto.write_position(1, 40000)
    with pytest.raises(ValueError):
        proto.read_position(8)


def test_manual_drive_field():
    # z (controller 2) forwards is bit 4; gripper (4) backwards is bits 8-9 = 0b10
    tx = proto.manual_drive({2: proto.Drive.FORWARDS, 4: proto.Drive.BACKWARDS})
    assert tx.request == bytes((0x80, 0x10, 0x02))
    drives = proto.decode_drives(proto.encode_drives({1: 1, 3: 3}))
    assert drives[1] == proto.Drive.FORWARDS and drives[3] == proto.Drive.STOP_UNPOWERED
    assert drives[0] == proto.Drive.STOP_POWERED


def test_request_lengths_cover_every_command():
    one = [0x01, 0x29, 0x17, 0x24, 0x27, 0x48, 0x4F]
    three = [0x58, 0x5F, 0x70, 0x77, 0x78, 0x7F, 0x80]
    assert [proto.request_length(b) for b in one] == [1] * len(one)
    assert [proto.request_length(b) for b in three] == [3] * len(three)
    assert proto.request_length(0x99) is None


def test_sustained_rate_arithmetic():
    """960 bytes/s: a 0.03 s step carries 28.8 bytes; a cycle is 8 bytes an axis."""
    assert proto.BAUDRATE / proto.BITS_PER_BYTE * 0.03 == pytest.approx(28.8)
    r2 = proto.serial_rate(2, turnaround_s=0.0, margin=0.0)
    assert (r2.transactions, r2.bytes) == (4, 16)
    assert r2.cycle_s == pytest.approx(16 / 960)
    assert r2.encoder_update_hz == pytest.approx(60.0)
    r3 = proto.serial_rate(3, turnaround_s=0.002)
    assert r3.bytes == 24 and r3.cycle_s == pytest.approx(24 / 960 + 6 * 0.002)
    assert r3.min_step == pytest.approx(0.045)       # 37 ms + 20 %, rounded up to 1 ms
    assert proto.serial_rate(2).min_step <= 0.03 < r3.min_step


def test_the_reports_60_hz_gives_its_10_hz_per_encoder():
    """Ch. 2: one action a cycle at 60 Hz, shared by three motors (a read and a write
    each), is 10 Hz per encoder: a 4-byte transaction taking 1/60 s."""
    r = proto.serial_rate(3, turnaround_s=1 / 60 - 4 / 960)
    assert r.transactions_per_s == pytest.approx(60.0)
    assert r.encoder_update_hz == pytest.approx(10.0)


# -- the driver --------------------------------------------------------------------------
def test_step_follows_from_the_rate(cfg):
    with pytest.raises(InvalidConfig, match="shorter than the 0.045 s"):
        RT100SerialDriver(cfg, port="x", axes=["shoulder", "z", "elbow"])
    d = RT100SerialDriver(config(step=0.05), port="x", axes=["shoulder", "z", "elbow"])
    assert d.min_step() == pytest.approx(0.045)
    with pytest.raises(InvalidConfig, match="shorter"):
        RT100SerialDriver(config(step=0.02), port="x")
    assert RT100SerialDriver(config(step=0.02), port="x", strict_step=False).min_step() > 0.02
    assert RT100SerialDriver(config(step=0.02), port="x", step=0.05).step == 0.05
    with pytest.raises(InvalidConfig, match="controllers.shoulder must be"):
        RT100SerialDriver(cfg, port="x", axes=["shoulder"], controllers={"shoulder": [2, 1]})
    with pytest.raises(InvalidConfig, match="no controller for axis wrist"):
        RT100SerialDriver(config({"wrist": {"counts_min": -9, "counts_max": 9,
                                             "max_velocity": 1, "max_acceleration": 1}}),
                          port="x", axes=["wrist"], counts_per_s={"wrist": 1})
    with pytest.raises(InvalidConfig, match="unknown parameter"):
        RT100SerialDriver(cfg, port="x", parameters={"z": {"SPEEED": 3}})


def test_open_selects_board_1_and_writes_parameters(sim, cfg):
    sim.board = 0
    d = make_driver(cfg, kind="serial", port=sim.port,
                    parameters={"z": {"SPEED": 30, "max_force": 20}})
    d.open()
    assert sim.board == 1
    assert sim.params[(1, 2, proto.Param.SPEED)] == 30
    assert sim.params[(1, 2, proto.Param.MAX_FORCE)] == 20
    assert d.read().counts == {"shoulder": 100, "z": -1000}
    assert d.health().detail["board_status"]["1"]["moving"] is False
    d.close()


def test_no_port_and_bad_port(cfg):
    data = tomllib.loads(default_config_path().read_text())
    del data["driver"]["serial"]["port"]            # a rig file that names no port
    with pytest.raises(InvalidConfig, match="needs port"):
        RT100SerialDriver(parse_config(data, default_config_path())).open()
    d = RT100SerialDriver(cfg, port="/dev/does-not-exist")
    with pytest.raises(LinkLost, match="cannot open"):
        d.open()
    assert d.health().fault == "link_lost"


def test_command_integrates_into_a_set_point(sim, cfg):
    d = RT100SerialDriver(cfg, port=sim.port)
    d.open()
    g, T = d.gain["shoulder"], d.step
    for _ in range(10):
        d.read()
        d.write({"shoulder": 0.5})
        time.sleep(0.01)
    assert sim.sp[SHOULDER] == pytest.approx(100 + 10 * 0.5 * g * T, abs=1.0)
    assert sim.sp[Z] == -1000                          # u = 0: untouched, held
    d.close()


def test_set_point_does_not_wind_up(sim, cfg):
    sim.stick(SHOULDER)
    d = RT100SerialDriver(cfg, port=sim.port, stall_time_s=0)
    d.open()
    for _ in range(30):
        d.read()
        d.write({"shoulder": 1.0})
    assert sim.sp[SHOULDER] == pytest.approx(100 + d.max_lead["shoulder"], abs=1.0)
    d.close()


def test_cable_pulled_mid_move(sim, cfg):
    d = RT100SerialDriver(cfg, port=sim.port, timeout_s=0.1)
    d.open()
    for _ in range(10):
        d.read()
        d.write({"shoulder": 1.0, "z": -1.0})
        time.sleep(0.02)
    last_sp = dict(sim.sp)
    sim.pull_cable()
    t0 = time.monotonic()
    with pytest.raises(LinkLost, match="no reply"):
        for _ in range(3):
            d.read()
            d.write({"shoulder": 1.0, "z": -1.0})
    assert time.monotonic() - t0 < 0.5
    assert d.outputs == {"shoulder": 0.0, "z": 0.0}
    assert d.health().fault == "link_lost"
    time.sleep(0.2)
    # the board stops at the last set point it got, at most max_lead past the arm
    assert sim.pos[SHOULDER] == pytest.approx(last_sp[SHOULDER], abs=0.5)
    assert sim.moving(SHOULDER) == 0.0
    sim.plug_cable()
    d.reset()
    assert d.health().ok
    d.close()
    assert sim.stops and sim.stops[-1] == (1, proto.StopMode.DEAD)


def test_a_burst_of_garbage_is_survived(sim, cfg):
    d = RT100SerialDriver(cfg, port=sim.port)
    d.open()
    d.read()
    sim.garbage(7)
    time.sleep(0.02)
    r = d.read()
    d.write({"z": 0.5})
    assert r.counts == {"shoulder": 100, "z": -1000}
    assert d.health().ok and d.health().detail["protocol_errors"] >= 1
    d.close()


def test_a_noisy_line_is_a_protocol_fault(sim, cfg):
    d = RT100SerialDriver(cfg, port=sim.port, retries=1)
    d.open()
    d.read()
    d.write({"z": 0.5})
    sim.noisy = True
    with pytest.raises(ProtocolError):
        for _ in range(20):
            d.read()
            d.write({"z": 0.5})
    assert d.outputs == {"shoulder": 0.0, "z": 0.0}
    assert d.health().fault == "protocol_error"
    d.close()
