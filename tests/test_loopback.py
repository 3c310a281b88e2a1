"""The loopback plant (the App. D models simulated) and the loopback driver's own parts."""

import numpy as np
import pytest

from shovel.config.errors import InvalidConfig
from shovel.drivers.base import Reading
from shovel.drivers.loopback import LoopbackDriver
from shovel.drivers.registry import DRIVERS, driver_class, make_driver
from shovel.planning.control.plant import LoopbackPlant


def test_internal_zoh_is_exact_at_the_step(models):
    """30 internal ZOH steps of 1 ms with u held == one ZOH step of 30 ms (continuous
    shoulder and z), and the elbow's discrete model is reproduced at its own 0.03 s."""
    plant = LoopbackPlant(models, internal_dt=0.001)
    coarse = {a: m.discretize(0.03) for a, m in models.items()}
    x = {a: np.zeros(m.order) for a, m in coarse.items()}
    rng = np.random.default_rng(1)
    for _ in range(50):
        u = {a: float(rng.uniform(-1, 1)) for a in models}
        plant.step(u, 0.03)
        for a, m in coarse.items():
            x[a] = m.A @ x[a] + m.B[:, 0] * u[a]
    out = plant.output()
    for a in ("shoulder", "z", "elbow"):
        assert out[a] == pytest.approx(float((coarse[a].C @ x[a])[0]), abs=1e-6), a
    elbow = LoopbackPlant({"elbow": models["elbow"]}, internal_dt=0.03)
    xe = np.zeros(models["elbow"].order)
    for _ in range(20):
        elbow.step({"elbow": 0.5}, 0.03)
        xe = models["elbow"].A @ xe + models["elbow"].B[:, 0] * 0.5
    assert elbow.output()["elbow"] == pytest.approx(float((models["elbow"].C @ xe)[0]), abs=1e-9)


def test_velocity_gain_and_quantization(models):
    plant = LoopbackPlant({"z": models["z"]}, initial_counts={"z": -1000.0})
    plant.step({"z": 1.0}, 1.0)
    y0 = plant.output()["z"]
    plant.step({"z": 1.0}, 1.0)
    assert plant.output()["z"] - y0 == pytest.approx(79, abs=1.0)   # counts/s at u = 1
    c = plant.counts()["z"]
    assert isinstance(c, int) and c == round(plant.output()["z"])


def test_noise_is_seeded_and_repeatable(models):
    def run(seed):
        p = LoopbackPlant(models, noise_counts=2.0, seed=seed)
        out = []
        for _ in range(20):
            p.step({"shoulder": 0.3}, 0.03)
            out.append(p.counts()["shoulder"])
        return out
    assert run(7) == run(7)
    assert run(7) != run(8)
    quiet = LoopbackPlant(models, noise_counts=0.0)
    quiet.step({"shoulder": 0.3}, 0.6)
    noisy = LoopbackPlant(models, noise_counts=2.0, seed=7)
    noisy.step({"shoulder": 0.3}, 0.6)
    assert noisy.output() == quiet.output()            # noise is on the measurement only


def test_hard_end_stop_holds_then_releases(models):
    p = LoopbackPlant({"z": models["z"]}, initial_counts={"z": -30.0}, limits={"z": (-3554, 0)})
    p.step({"z": 1.0}, 2.0)                             # drives into the top stop
    assert p.output()["z"] == pytest.approx(0.0, abs=1e-6)
    p.step({"z": 1.0}, 0.03)
    assert p.output()["z"] <= 1e-9
    p.step({"z": -1.0}, 1.0)                            # and comes away from it
    assert p.output()["z"] < -50


def test_set_position_is_at_rest(models):
    p = LoopbackPlant(models, initial_counts={"elbow": 123.0, "shoulder": -400.0})
    p.step({}, 1.0)
    assert p.output()["elbow"] == pytest.approx(123.0, abs=1e-6)
    assert p.output()["shoulder"] == pytest.approx(-400.0, abs=1e-6)


def test_driver_axes_and_defaults(cfg):
    d = LoopbackDriver(cfg, clock="stepped")
    assert d.axes[:2] == cfg.plane and set(d.axes) == set(cfg.axes)
    with d:
        r = d.read()
        assert isinstance(r, Reading) and r.t == 0.0
        mid = (cfg.axes["z"].counts_min + cfg.axes["z"].counts_max) / 2
        assert abs(r.counts["z"] - mid) <= 1
    # [driver.loopback] start: a plane position (field units) to power on at
    d = LoopbackDriver(cfg, clock="stepped", start=[1.0, 16.0])
    with d:
        r = d.read()
        for a, v in zip(cfg.plane, (1.0, 16.0), strict=True):
            assert abs(r.counts[a] - cfg.axes[a].to_counts(v)) <= 1
    with pytest.raises(InvalidConfig, match="outside its travel"):
        LoopbackDriver(cfg, clock="stepped", start=[500.0, 16.0])
    d = LoopbackDriver(cfg, clock="stepped", axes=["z"], initial_counts={"z": -100})
    with d:
        assert d.read().counts == {"z": -100}


def test_stepped_clock_moves_only_on_advance(cfg):
    d = LoopbackDriver(cfg, clock="stepped", command_timeout_s=0)   # no watchdog
    d.open()
    c0 = d.read().counts["shoulder"]
    d.write({"shoulder": 1.0})
    assert d.read().counts["shoulder"] == c0
    d.advance(0.5)
    r = d.read()
    assert r.t == pytest.approx(0.5) and r.counts["shoulder"] > c0 + 20
    with pytest.raises(InvalidConfig):
        LoopbackDriver(cfg).advance(0.1)


@pytest.mark.parametrize("clock", ["stepped", "wall"])
def test_amplifier_watchdog_zeroes_a_command_not_renewed(cfg, clock):
    """No command for ``command_timeout_s``: the simulated amplifiers drop every input to
    zero, as a real board's watchdog does (issue 14: a frozen loop must not leave its last
    command applied); a command renewed in time keeps driving."""
    import time

    # on the wall clock the renewals are sleeps, late on a loaded machine: a timeout of
    # 0.3 s there (the stepped clock tests the shipped 0.1 s exactly)
    timeout = 0.1 if clock == "stepped" else 0.3

    def run(renew: bool) -> float:
        d = LoopbackDriver(cfg, clock=clock, command_timeout_s=timeout)
        d.open()
        c0 = d.read().counts["shoulder"]
        for _ in range(40):                       # 1.2 s, renewed every 0.03 s or not
            if renew or _ == 0:
                d.write({"shoulder": 1.0})
            if clock == "stepped":
                d.advance(0.03)
            else:
                time.sleep(0.03)
        moved = d.read().counts["shoulder"] - c0
        assert (d.watchdog_trips > 0) is (not renew)
        d.close()
        return moved

    renewed, frozen = run(True), run(False)
    assert renewed > 60                            # ~1.2 s at full speed (77 counts/s)
    assert frozen < 0.5 * renewed                  # it coasted from the timeout, not 1.2 s


def test_stepped_runs_are_repeatable(cfg):
    def run():
        d = LoopbackDriver(cfg, clock="stepped", seed=3, noise_counts=1.0)
        d.open()
        out = []
        for k in range(30):
            out.append(dict(d.read().counts))
            d.write({"shoulder": np.sin(k / 5), "z": -0.5})
            d.advance(0.03)
        return out
    assert run() == run()


def test_wall_clock_follows_real_time(cfg):
    import time

    d = LoopbackDriver(cfg, clock="wall", command_timeout_s=0)    # one write, held 0.3 s
    d.open()
    r0 = d.read()
    d.write({"z": 1.0})
    time.sleep(0.3)
    r1 = d.read()
    elapsed = r1.t - r0.t
    assert 0.3 - 0.002 <= elapsed < 0.3 + 0.3          # whole 1 ms plant steps
    moved = r1.counts["z"] - r0.counts["z"]
    assert 79 * (elapsed - 0.1) < moved < 79 * elapsed + 1     # ~0.05 s of lag behind 79/s
    d.close()


def test_registry(cfg):
    assert set(DRIVERS) == {"loopback", "serial", "can", "canopen"}
    d = make_driver(cfg, clock="stepped", noise_counts=0.5)
    assert isinstance(d, LoopbackDriver) and d.plant.noise_counts == 0.5
    assert d.clock == "stepped"
    assert make_driver(cfg).clock == "wall"           # [driver.loopback] clock
    with pytest.raises(InvalidConfig, match="unknown driver 'usb'"):
        make_driver(cfg, kind="usb")
    with pytest.raises(InvalidConfig, match="unknown setting"):
        make_driver(cfg, bogus=1)
    with pytest.raises(InvalidConfig, match="max_age_s"):
        make_driver(cfg, max_age_s=-1)
    assert driver_class("loopback") is LoopbackDriver
    # every back end builds from the shipped config (opening needs its hardware)
    serial, can = make_driver(cfg, kind="serial"), make_driver(cfg, kind="can")
    assert serial.kind == "serial" and serial.port == "/dev/ttyUSB0"
    # the serial line cannot carry [rig] step: [driver.serial] step is the loop's with it
    assert set(serial.axes) == set(cfg.axes) and serial.min_step() <= serial.step
    assert can.kind == "can" and set(can.axes) == set(cfg.axes)
    assert can.pwm.period_samples == 100 and can.channels["z"].output == "pwm"


def test_inject_rejects_unknown(cfg):
    d = LoopbackDriver(cfg, clock="stepped")
    with pytest.raises(InvalidConfig, match="unknown fault"):
        d.inject("fire")
    with pytest.raises(InvalidConfig, match="no axis"):
        d.inject("stuck", axis="wrist")
