"""One harness per back end for the interface suite: the driver against its simulator.

A harness makes a driver (not yet open) wired to a simulated rig and knows how to let
time pass, break the rig in the ways the issue lists, and read the rig's true state.
"""

from __future__ import annotations

import itertools
import time

import pytest
from can_board_sim import CANBoardSim
from canopen_sim import CANopenRigSim
from rt100_board_sim import RT100BoardSim

from shovel.drivers import rt100_protocol as proto
from shovel.drivers.can_io import CANIODriver
from shovel.drivers.canopen_io import CANopenDriver
from shovel.drivers.loopback import LoopbackDriver
from shovel.drivers.rt100_serial import RT100SerialDriver


class LoopbackHarness:
    kind = "loopback"
    supports = set(LoopbackDriver.injectable)

    def __init__(self, cfg):
        self.cfg = cfg
        self.driver = None

    def make(self, initial_counts=None, **options):
        self.driver = LoopbackDriver(self.cfg, clock="stepped", initial_counts=initial_counts,
                                     **options)
        return self.driver

    def wait(self, dt):
        self.driver.advance(dt)

    def inject(self, fault, axis=None):
        self.driver.inject(fault, axis=axis)

    def clear(self):
        self.driver.clear_faults()

    def actuator(self, axis):
        """What the rig's amplifier of ``axis`` is driven with now (normalized)."""
        return self.driver._plant_input()[axis]

    def close(self):
        if self.driver is not None:
            self.driver.close()


class RealTimeHarness:
    """Shared by back ends whose simulator runs on the wall clock in another thread."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.driver = None
        self.sim = None
        self._last = None

    def start_counts(self, initial_counts):
        start = {a: (ax.counts_min + ax.counts_max) // 2 for a, ax in self.cfg.axes.items()}
        start.update(initial_counts or {})
        return start

    def wait(self, dt):
        """Sleep so that calls to wait come ``dt`` apart (the loop's cadence)."""
        now = time.monotonic()
        if self._last is not None:
            time.sleep(max(0.0, self._last + dt - now))
        else:
            time.sleep(dt)
        self._last = time.monotonic()

    def close(self):
        if self.driver is not None:
            self.driver.close()
        if self.sim is not None:
            self.sim.close()


class SerialHarness(RealTimeHarness):
    """The RT100 driver on a pty against two simulated boards (written from the reference,
    tests/rt100_board_sim.py) at 9600 baud line timing, already homed (the counters match
    the arm, as after a homing with the boards still powered)."""

    kind = "serial"
    supports = {"disconnect", "jump", "stuck"}     # every reading is a fresh transaction

    def make(self, initial_counts=None, **options):
        start = self.start_counts(initial_counts)
        self.sim = RT100BoardSim({proto.CONTROLLERS[a]: c for a, c in start.items()},
                                 homed=True, speed_scale=10.0, baudrate=proto.BAUDRATE,
                                 turnaround_s=0.001)
        options.setdefault("timeout_s", 0.2)
        options.setdefault("max_age_s", 0.5)      # the boards are a thread: slow when busy
        options.setdefault("assume_homed", True)
        options.setdefault("strict_step", False)  # a loaded machine slows the simulated board
        self.driver = RT100SerialDriver(self.cfg, port=self.sim.port, **options)
        return self.driver

    def key(self, axis):
        return proto.CONTROLLERS[axis]

    def inject(self, fault, axis=None):
        if fault == "disconnect":
            self.sim.pull_cable()
        elif fault == "jump":
            self.sim.jump(self.key(axis))
        elif fault == "stuck":
            self.sim.stick(self.key(axis))
        else:
            raise ValueError(fault)

    def clear(self):
        self.sim.heal()

    def actuator(self, axis):
        return self.sim.moving(self.key(axis))


_channels = itertools.count()


class CANHarness(RealTimeHarness):
    """The CAN I/O driver against a simulated I/O board on a virtual bus of its own."""

    kind = "can"
    supports = {"disconnect", "jump", "stuck", "stale"}

    def make(self, initial_counts=None, mode="sync", **options):
        channel = f"shovel-test-{next(_channels)}"
        # a long watchdog: a zero the driver failed to send must not be hidden by it
        self.sim = CANBoardSim(self.cfg, channel, initial_counts, mode=mode, watchdog_s=10.0)
        # the board is a Python thread on a shared machine: give it time to answer
        options.setdefault("timeout_s", 0.2)
        options.setdefault("max_age_s", 0.3)
        self.driver = CANIODriver(self.cfg, interface="virtual", channel=channel, mode=mode,
                                  **options)
        return self.driver

    def inject(self, fault, axis=None):
        if fault == "disconnect":
            self.sim.silent = True
        elif fault == "stale":
            self.sim.frozen = True
        elif fault == "jump":
            self.sim.jump(axis)
        elif fault == "stuck":
            self.sim.stick(axis)
        else:
            raise ValueError(fault)

    def clear(self):
        self.sim.heal()

    def actuator(self, axis):
        t_end = time.monotonic() + 0.5         # frames in flight reach the board
        while self.sim.drive(axis) != 0.0 and time.monotonic() < t_end:
            time.sleep(0.002)
        return self.sim.drive(axis)


class CANopenHarness(RealTimeHarness):
    """The CANopen driver against a simulated CiA 401 module and CiA 406 encoders (the
    canopen library's LocalNodes) on a virtual bus of its own."""

    kind = "canopen"
    # a frozen encoder that keeps answering is not detectable from 0x6004 alone (no sample
    # counter in CiA 406's position value): no "stale" here; the stall check catches it
    supports = {"disconnect", "jump", "stuck"}

    def make(self, initial_counts=None, **options):
        channel = f"shovel-co-test-{next(_channels)}"
        self.sim = CANopenRigSim(self.cfg, channel, initial_counts)
        # the module's own watchdog long: a zero the driver failed to send must not be
        # hidden by it (test_canopen_io.py tests the watchdog itself)
        options.setdefault("module_watchdog_ms", 5000)
        options.setdefault("timeout_s", 0.2)      # the nodes are threads on a busy machine
        options.setdefault("max_age_s", 0.3)
        options.setdefault("heartbeat_timeout_s", 0.5)
        self.driver = CANopenDriver(self.cfg, interface="virtual", channel=channel, **options)
        return self.driver

    def inject(self, fault, axis=None):
        if fault == "disconnect":
            self.sim.cut = True
        elif fault == "jump":
            self.sim.jump(axis)
        elif fault == "stuck":
            self.sim.stick(axis)
        else:
            raise ValueError(fault)

    def clear(self):
        self.sim.heal()

    def actuator(self, axis):
        t_end = time.monotonic() + 0.5         # frames in flight reach the module
        while self.sim.drive(axis) != 0.0 and time.monotonic() < t_end:
            time.sleep(0.002)
        return self.sim.drive(axis)


HARNESSES = {"loopback": LoopbackHarness, "serial": SerialHarness, "can": CANHarness,
             "canopen": CANopenHarness}


def harness_params() -> list:
    """The back ends' names as the interface suite's parameters; those whose simulator runs
    on the wall clock (a test takes up to a second or two) are marked ``slow``."""
    return [pytest.param(k, marks=pytest.mark.slow) if issubclass(h, RealTimeHarness) else k
            for k, h in sorted(HARNESSES.items())]

