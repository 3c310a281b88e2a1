"""The loop's lateness while goals are taken: the old way (the route sampled, its corridors
and the QP built on the loop thread, in ``set_plan``) against issue 14's (all of it in the
planner process, the loop only swapping the finished route in), in the same run.

The loop runs in this process on the wall clock (loopback driver, the real MPC), a goal
of the maze of tests/test_command_path.py (turning radius 0.1: ~35 000 sampled legs among
50 obstacles) handed to it ``--goals`` times each way; every cycle's lateness from ~0.1 s
before each hand-over to 0.5 s after is kept. Printed per way: lateness p50, p99 and max
(ms), the worst cycle's stall in steps, the faults it caused, and the load average.

    python bench/goal_swap.py              # 5 goals each way
    python bench/goal_swap.py --goals 10
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import _machine  # noqa: F401  bench/_machine.py: before numpy (one BLAS thread)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_command_path import MAZE_GOAL, maze  # noqa: E402  (the maze of the e2e test)

from shovel.config.rig import load_config  # noqa: E402
from shovel.daemon.goals import PlannerProcess  # noqa: E402
from shovel.daemon.loop import ControlLoop  # noqa: E402
from shovel.drivers.loopback import LoopbackDriver  # noqa: E402
from shovel.planning.coarse.field import parse_field  # noqa: E402
from shovel.planning.control.controller import PlaneController  # noqa: E402


def pct(a) -> tuple[float, float, float]:
    a = np.asarray(a, dtype=float)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goals", type=int, default=5)
    args = ap.parse_args()
    cfg = load_config()
    field = parse_field(maze())
    ctl = PlaneController(cfg)
    loop = ControlLoop(cfg, LoopbackDriver(cfg, start=[0.0, 420.65166010129434]), ctl,
                       max_late_steps=1e6)            # mid-travel, where the maze is
    loop.field = field
    cycles: list[tuple[float, float]] = []
    run_cycle = loop.run_cycle

    def timed(woke, lateness, stall=None):
        cycles.append((time.monotonic(), max(lateness, stall or 0.0)))
        run_cycle(woke, lateness, stall)

    loop.run_cycle = timed
    planner = PlannerProcess(timeout=60)
    planner.start()
    loop.start()
    th = threading.Thread(target=loop.run, daemon=True)
    th.start()
    start = loop.request("prepare_goal")["start"]
    kw = dict(field=field, start=np.asarray(start).tolist(), goal=MAZE_GOAL["target"],
              radius=MAZE_GOAL["radius"], count_unpruned=False)
    windows: dict[str, list[tuple[float, float]]] = {"old: set_plan on the loop": [],
                                                       "new: swap a prepared route": []}
    faults: dict[str, list[str]] = {w: [] for w in windows}
    for i in range(2 * args.goals):
        way = list(windows)[i % 2]
        if way.startswith("old"):
            plan, route = planner.plan(**kw), None
        else:
            plan, route = planner.plan_route(ctl.route_spec(), None, **kw)
        mpc = None if route is None else ctl.prepare_mpc(route.rows)
        while loop.lifecycle.fault_kind:        # a fault the last hand-over caused, late
            faults[list(windows)[(i - 1) % 2]].append(loop.lifecycle.fault_kind)
            loop.request("cmd", cmd="reset")
            time.sleep(0.3)
        t0 = time.monotonic()
        v = loop.request("start_goal", timeout=60, goal_id=i, plan=plan,
                         target=MAZE_GOAL["target"], route=route, mpc=mpc)
        assert v.accepted, v
        time.sleep(0.5)
        windows[way].append((t0 - 0.1, time.monotonic()))
        if loop.lifecycle.fault_kind:           # the old way's stall can fault the rig
            faults[way].append(loop.lifecycle.fault_kind)
            loop.request("cmd", cmd="reset")
        loop.request("cmd", cmd="hold")
        time.sleep(0.3)
    loop.stop()
    th.join(5)
    planner.close()
    legs = route.legs
    print(f"goal: {legs} sampled legs x {len(field.mins)} obstacles; "
          f"load average {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} CPUs")
    print(f"{'way':30s} {'cycles':>7s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>9s} "
          f"{'max steps':>9s}  faults")
    for way, ws in windows.items():
        late = [lt for t, lt in cycles if any(a <= t <= b for a, b in ws)]
        p50, p99, mx = pct(np.asarray(late) * 1e3)
        print(f"{way:30s} {len(late):7d} {p50:8.3f} {p99:8.3f} {mx:9.1f} "
              f"{mx / 1e3 / cfg.step:9.1f}  {', '.join(faults[way]) or '-'}")


if __name__ == "__main__":
    main()
