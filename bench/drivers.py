"""Driver round trips: one read + one write per back end, against its simulator.

    .venv/bin/python bench/drivers.py [--cycles N] [--json]

Prints median and p99 of the time of ``read()`` + ``write()`` for each back end, and the
same exchange done by hand on the bare transport (pyserial transactions, python-can
frames; for CANopen the SYNC, TPDOs, RPDO and heartbeat) as the peer: the difference is the
cost of the driver and its safety layer. The CANopen row runs against the canopen library's
LocalNodes (tests/canopen_sim.py) beside the hand-made CAN layout's board. The serial rows
run against the simulated boards (tests/rt100_board_sim.py) with 9600-baud line timing (a
pty has none) and without; a serial cycle is a position read, a move (NEW_POSITION, two
frames) per axis and a start; the predicted cycle is
:func:`shovel.drivers.rt100_protocol.serial_rate` with the turnaround measured at open.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import _machine  # bench/_machine.py, beside this file: before numpy (one BLAS thread)

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from can_board_sim import CANBoardSim  # noqa: E402
from canopen_sim import CANopenRigSim  # noqa: E402
from rt100_board_sim import RT100BoardSim  # noqa: E402

from shovel.config.rig import load_config  # noqa: E402
from shovel.drivers import can_io  # noqa: E402
from shovel.drivers import rt100_protocol as proto  # noqa: E402
from shovel.drivers.registry import make_driver  # noqa: E402


def stats(samples: list[float]) -> dict:
    s = sorted(samples)
    return {"n": len(s), "median_ms": statistics.median(s) * 1e3,
            "p99_ms": s[min(len(s) - 1, int(0.99 * len(s)))] * 1e3}


def time_driver(drv, cycles: int, command) -> list[float]:
    out = []
    drv.open()
    try:
        for k in range(cycles):
            t = time.perf_counter()
            drv.read()
            drv.write(command(k))
            out.append(time.perf_counter() - t)
    finally:
        drv.close()
    return out


def wave(axes):
    return lambda k: {a: 0.3 if (k // 20) % 2 else -0.3 for a in axes}


def bench_loopback(cfg, cycles):
    drv = make_driver(cfg, kind="loopback", clock="wall")
    return time_driver(drv, cycles, wave(drv.axes))


def bench_serial(cfg, cycles, baud):
    """The serial driver's cycle (read every axis, a move for every axis, a start) against
    the simulated boards, and the same bytes by hand on a bare pyserial port."""
    start = {proto.CONTROLLERS[a]: (ax.counts_min + ax.counts_max) // 2
             for a, ax in cfg.axes.items()}
    sim = RT100BoardSim(start, homed=True, baudrate=baud,
                        turnaround_s=0.001 if baud else 0.0)
    try:
        # a gain so high, and a command flipping every cycle, that every write changes
        # every target: each cycle sends every move, as the peer does
        drv = make_driver(cfg, kind="serial", port=sim.port, assume_homed=True,
                          strict_step=False, max_lead_counts=50, timeout_s=0.3,
                          max_age_s=0.5,          # a shared machine may stall the board
                          counts_per_s={a: 1e6 for a in cfg.axes})
        t_drv = time_driver(drv, cycles, lambda k: {a: 0.3 if k % 2 else -0.3
                                                     for a in drv.axes})
        drv.measured_tps = drv.rate.transactions / statistics.median(t_drv)
        import serial

        s = serial.Serial(sim.port, proto.BAUDRATE, timeout=0.1)
        ctrls = [proto.CONTROLLERS[a][1] for a in drv.axes]
        t_raw = []
        for k in range(cycles):
            t = time.perf_counter()
            for c in ctrls:
                s.write(proto.read_position(c).request)
                s.read(3)
            for c in ctrls:                   # a fresh target each cycle, as the driver's
                for tx in proto.new_position(c, (k % 2) * 10 - 5):
                    s.write(tx.request)
                    s.read(1)
            s.write(proto.start(ctrls).request)
            s.read(1)
            t_raw.append(time.perf_counter() - t)
        s.close()
        return t_drv, t_raw, drv
    finally:
        sim.close()


def bench_can(cfg, cycles):
    import can

    ch = f"bench-{os.getpid()}"
    sim = CANBoardSim(cfg, ch)
    try:
        drv = make_driver(cfg, kind="can", interface="virtual", channel=ch)
        t_drv = time_driver(drv, cycles, wave(drv.axes))
        bus = can.Bus(interface="virtual", channel=ch)
        t_raw = []
        n = len(sim.wiring)
        for k in range(cycles):
            t = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x080, data=bytes((k & 0xFF,)),
                                 is_extended_id=False))
            got = 0
            while got < n:
                m = bus.recv(timeout=0.05)
                if m is None:
                    break
                got += 0x180 <= m.arbitration_id < 0x190
            bus.send(can.Message(arbitration_id=0x200, data=can_io.encode_command([0] * 4),
                                 is_extended_id=False))
            bus.send(can.Message(arbitration_id=0x210, data=bytes(6), is_extended_id=False))
            t_raw.append(time.perf_counter() - t)
        bus.shutdown()
        return t_drv, t_raw
    finally:
        sim.close()


def bench_canopen(cfg, cycles):
    """The CANopen driver (SYNC, three TPDOs, one RPDO, this host's heartbeat) against the
    simulated CiA 401 module and CiA 406 encoders; the peer does the same frames on a bare
    python-can bus (started by the driver, so the nodes are configured and operational)."""
    import can

    from shovel.drivers.canopen_io import HEARTBEAT_BASE, OPERATIONAL

    ch = f"bench-co-{os.getpid()}"
    sim = CANopenRigSim(cfg, ch)
    try:
        drv = make_driver(cfg, kind="canopen", interface="virtual", channel=ch)
        t_drv = time_driver(drv, cycles, wave(drv.axes))
        drv.open()                                # configured and started, then let go of
        s = drv.settings
        tpdos = {0x180 + c.encoder_node for c in drv.channels.values()}
        rpdo = 0x200 + s.io_node
        beat = HEARTBEAT_BASE + s.master_node
        bus = can.Bus(interface="virtual", channel=ch)
        t_raw = []
        for _ in range(cycles):
            t = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            bus.send(can.Message(arbitration_id=beat, data=bytes((OPERATIONAL,)),
                                 is_extended_id=False))
            got = set()
            while got != tpdos:
                m = bus.recv(timeout=0.05)
                if m is None:
                    break
                if m.arbitration_id in tpdos:
                    got.add(m.arbitration_id)
            bus.send(can.Message(arbitration_id=rpdo, data=bytes(7), is_extended_id=False))
            t_raw.append(time.perf_counter() - t)
        bus.shutdown()
        drv.close()
        return t_drv, t_raw
    finally:
        sim.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cfg = load_config()
    rows = []
    rows.append(("loopback (wall clock, 3 axes)", stats(bench_loopback(cfg, a.cycles * 10)),
                 None))
    drv_s, raw_s, serial_drv = bench_serial(cfg, a.cycles // 3, proto.BAUDRATE)
    rate = serial_drv.rate
    n = rate.transactions
    rows.append((f"serial, 9600 baud line timing, {rate.axes} axes", stats(drv_s), None))
    rows.append((f"  peer: bare pyserial, same {n} transactions", stats(raw_s), None))
    drv_f, raw_f, _ = bench_serial(cfg, a.cycles, None)
    rows.append(("serial, pty speed (no line timing)", stats(drv_f), None))
    rows.append((f"  peer: bare pyserial, same {n} transactions", stats(raw_f), None))
    drv_c, raw_c = bench_can(cfg, a.cycles)
    rows.append(("can (virtual bus, sync, 3 axes)", stats(drv_c), None))
    rows.append(("  peer: bare python-can, same frames", stats(raw_c), None))
    drv_o, raw_o = bench_canopen(cfg, a.cycles)
    rows.append(("canopen (virtual bus, SYNC + 3 TPDO + RPDO)", stats(drv_o), None))
    rows.append(("  peer: bare python-can, same frames", stats(raw_o), None))
    machine = f"{os.cpu_count()} x {_machine.cpu_model()}, Python {platform.python_version()}"
    if a.json:
        print(json.dumps({"machine": machine, "serial_rate": rate.to_json(),
                          "serial_measured_transactions_per_s": serial_drv.measured_tps,
                          "rows": [{"name": n, **s} for n, s, _ in rows]}))
        return 0
    print(f"machine: {machine}")
    print(f"{'read + write round trip':46s} {'n':>6s} {'median ms':>10s} {'p99 ms':>10s}")
    for name, s, _ in rows:
        print(f"{name:46s} {s['n']:6d} {s['median_ms']:10.3f} {s['p99_ms']:10.3f}")
    print(f"\nserial prediction ({rate.axes} axes, measured turnaround "
          f"{rate.turnaround_s * 1e3:.2f} ms): {rate.bytes} bytes, "
          f"{rate.transactions} transactions, cycle {rate.cycle_s * 1e3:.1f} ms, "
          f"{rate.transactions_per_s:.0f} transactions/s, each encoder "
          f"{rate.encoder_update_hz:.0f} Hz, min step {rate.min_step * 1e3:.0f} ms")
    print(f"serial measured (9600 baud line timing): {serial_drv.measured_tps:.0f} "
          f"transactions/s, each encoder {serial_drv.measured_tps / rate.transactions:.0f} Hz")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
