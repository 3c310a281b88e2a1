"""The identification experiment's loop and analysis: how fast, how regular.

    .venv/bin/python bench/ident.py [--seconds S] [--json]

Rows:

* ``stepped loopback``: ``run_plan`` through the loopback driver (and its safety layer)
  on the stepped clock, as ``shovel ident --driver loopback`` runs it: microseconds per
  sample and the speed-up over real time. Peer: the same plan, controller and plant
  stepped by hand without the driver (``LoopbackPlant.step``), the floor of the loop.
* ``wall loopback`` / ``can + board sim``: the experiment on the wall clock at 1 kHz
  (the rig's path), with the CAN driver against the simulated I/O board on python-can's
  virtual bus: median and p99 of the interval between readings and missed deadlines.
* ``analysis``: Welch estimate + SK/LM fit of a 60 s record at 1 kHz.

``--realtime PRIO`` runs it all at ``SCHED_FIFO`` (where allowed). The CAN board
simulator is a Python thread in the same process at normal priority: on a busy machine
it, not the driver, is what misses the 1 ms.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import _machine  # bench/_machine.py, beside this file: before numpy (one BLAS thread)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from shovel.config.errors import IdentAborted  # noqa: E402
from shovel.config.rig import load_config  # noqa: E402
from shovel.config.settings import ident_settings, with_overrides  # noqa: E402
from shovel.drivers.registry import make_driver  # noqa: E402
from shovel.ident.experiment import run_plan  # noqa: E402
from shovel.ident.pid import PIDController  # noqa: E402
from shovel.ident.pipeline import identify  # noqa: E402
from shovel.ident.plan import plan_experiment  # noqa: E402
from shovel.planning.control.models import load_models  # noqa: E402
from shovel.planning.control.plant import LoopbackPlant


def pct(samples, q: float) -> float:
    s = sorted(samples)
    return s[min(len(s) - 1, int(q * len(s)))]


def stepped(cfg, settings, axis: str) -> dict:
    d = make_driver(cfg, "loopback", clock="stepped", axes=(axis,), noise_counts=0.5)
    d.open()
    plan = plan_experiment(cfg, axis, float(d.read().counts[axis]), settings,
                           min_step=d.min_step())
    t = time.perf_counter()
    rec = run_plan(d, plan)
    wall = time.perf_counter() - t
    d.close()
    # the peer: the same loop with the plant stepped by hand
    plant = LoopbackPlant(load_models(cfg.models_path, [axis]), 1 / settings.rate,
                          {axis: plan.start}, 0.5, 0)
    ctrl = PIDController(settings.gains_for(axis), 1 / settings.rate)
    t = time.perf_counter()
    for k in range(plan.steps):
        y = plant.counts()[axis]
        u = min(1.0, max(-1.0, ctrl.step(plan.r[k] - y) + plan.w[k]))
        plant.step({axis: u}, 1 / settings.rate)
    peer = time.perf_counter() - t
    return {"row": "stepped loopback", "samples": plan.steps,
            "us_per_sample": wall / plan.steps * 1e6, "realtime_x": plan.steps /
            settings.rate / wall, "peer_us_per_sample": peer / plan.steps * 1e6,
            "ended": rec.meta["ended"], "record": rec}


def wall_clock(cfg, settings, axis: str, driver, label: str, sim=None) -> dict:
    driver.open()
    try:
        plan = plan_experiment(cfg, axis, float(driver.read().counts[axis]), settings,
                               min_step=driver.min_step())
        try:
            rec = run_plan(driver, plan)
            ended = rec.meta["ended"]
        except IdentAborted as e:
            rec, ended = e.record, f"aborted: {e.message}"
    finally:
        driver.close()
        if sim is not None:
            sim.close()
    dt = np.diff(rec.t) * 1e3 if rec is not None and rec.t.size > 1 else np.full(1, np.nan)
    return {"row": label, "rate": settings.rate, "samples": 0 if rec is None else rec.t.size,
            "interval_median_ms": float(np.median(dt)), "interval_p99_ms": pct(dt, 0.99),
            "late": rec.meta.get("late") if rec is not None else None,
            "worst_late_ms": 1e3 * rec.meta.get("worst_late_s", 0.0) if rec is not None
            else float("nan"), "ended": ended}


def can_driver(cfg, axis: str):
    from can_board_sim import CANBoardSim

    from shovel.drivers.can_io import CANIODriver

    channel = f"bench-ident-{os.getpid()}-{next(_channels)}"
    sim = CANBoardSim(cfg, channel, watchdog_s=1.0)
    drv = CANIODriver(cfg, interface="virtual", channel=channel, mode="sync", timeout_s=0.2,
                      max_age_s=0.3)
    return drv, sim


_channels = itertools.count()


def analysis(cfg, rec, repeats: int = 5) -> dict:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        identify(rec, cfg.step)
        times.append(time.perf_counter() - t)
    return {"row": "analysis (Welch + SK/LM fit)", "record_s": rec.measured()["t"].size
            / rec.rate, "median_ms": statistics.median(times) * 1e3,
            "max_ms": max(times) * 1e3}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="wall-clock rows, s measured")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                    help="run the wall-clock rows at SCHED_FIFO PRIO (as shovel ident does "
                         "with [daemon] realtime_priority)")
    args = ap.parse_args()
    cfg = load_config()
    rt = "not requested"
    if args.realtime:
        from shovel.daemon.realtime import apply_realtime

        rt = apply_realtime(args.realtime, None, True).line()
    base = ident_settings(cfg)
    rows = []
    st = stepped(cfg, with_overrides(base, duration=60.0), "z")
    rec = st.pop("record")
    rows.append(st)
    short = replace(base, duration=args.seconds, settle=1.0, resolution=max(
        base.resolution, 2.0 / args.seconds))
    rows.append(wall_clock(cfg, short, "shoulder",
                           make_driver(cfg, "loopback", clock="wall", axes=("shoulder",)),
                           "wall loopback"))
    for rate in (1000.0, 500.0):
        drv, sim = can_driver(cfg, "shoulder")
        rows.append(wall_clock(cfg, replace(short, rate=rate), "shoulder", drv,
                               "can + board sim", sim))
    rows.append(analysis(cfg, rec))
    machine = {"cpu": _machine.cpu_model(), "nproc": os.cpu_count(),
               "python": platform.python_version(), "load": os.getloadavg()[0],
               "realtime": rt}
    if args.json:
        print(json.dumps({"machine": machine, "rows": rows}))
        return
    print(f"# {machine['cpu']}, nproc {machine['nproc']}, Python {machine['python']}, "
          f"load {machine['load']:.1f}; {machine['realtime']}")
    r = rows[0]
    print(f"{'stepped loopback (z, 63 s run)':40s} {r['us_per_sample']:7.1f} us/sample "
          f"({r['realtime_x']:.0f}x real time); peer bare plant loop "
          f"{r['peer_us_per_sample']:.1f} us/sample")
    for r in rows[1:-1]:
        print(f"{r['row'] + ' @ ' + format(r['rate'], 'g') + ' Hz':40s} interval median "
              f"{r['interval_median_ms']:.3f} ms, p99 {r['interval_p99_ms']:.3f} ms, "
              f"late {r['late']} (worst {r['worst_late_ms']:.1f} ms), {r['ended']}")
    r = rows[-1]
    print(f"{r['row'] + ' of ' + format(r['record_s'], 'g') + ' s':40s} median "
          f"{r['median_ms']:.0f} ms, max {r['max_ms']:.0f} ms")


if __name__ == "__main__":
    main()
