"""``make demo``: the daemon on the loopback rig drives the bucket through the narrow passage.

1. plans the rig's default field (report figs. 4.4, 4.8) and draws the route
   (``out/demo/narrow-passage.png``, the planner's picture);
2. starts ``shovel run`` on the loopback rig in a subprocess, on a free loopback port,
   logging to ``out/demo/logs/``;
3. sends the field's goal over Zenoh and follows the state stream until the bucket has
   arrived (printing its progress);
4. stops the daemon with SIGTERM (outputs zero, log finalized), summarizes and plots the
   MCAP log, and says how to open it in Foxglove.

Bounded: gives up after ``--timeout`` seconds (default 120).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:7.2f}" for v in p) + ")"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shovel.daemon.cli.demo", description=__doc__)
    ap.add_argument("out", nargs="?", default="out/demo", help="output folder (out/demo)")
    ap.add_argument("--timeout", type=float, default=120.0)
    args = ap.parse_args(argv)

    import numpy as np

    from shovel.config.rig import load_config
    from shovel.daemon.cli import main as cli_main
    from shovel.daemon.logview import load, plot_log, summary_text
    from shovel.daemon.spawn import DaemonProcess
    from shovel.planning.coarse.field import load_field

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config()
    field = load_field(cfg.field_path)
    target = field.goal.tolist()
    t_end = time.monotonic() + args.timeout

    print(f"shovel demo: 1. the coarse plan of {cfg.field_path.name} (report figs. 4.4, 4.8)")
    cli_main(["plan", str(cfg.field_path), "--plot", str(out / f"{field.name}.png")])

    log_dir = out / "logs"
    for old in log_dir.glob("*.mcap"):
        old.unlink()
    # the simulated rig starts at the field's start (a real one would be sent there first)
    d = DaemonProcess(log_dir, args=["--sim-start", *map(str, field.start.tolist())])
    print(f"\nshovel demo: 2. starting the daemon on the loopback rig: {' '.join(d.command()[1:])}")
    d.start(timeout=60)
    print(f"   up (pid {d.proc.pid}), listening on {d.endpoint}, rig {d.rig!r}")
    arrived = False
    try:
        with d.client() as c:
            latest: dict = {}
            got = threading.Event()

            def on_state(s: dict) -> None:
                latest["s"] = s
                got.set()

            c.subscribe("state", on_state)
            got.wait(5)
            s0 = latest.get("s", {})
            print(f"   mode {s0.get('mode')}, bucket at {_fmt(s0.get('plane', []))} "
                  f"(shoulder deg, z mm)")
            print(f"\nshovel demo: 3. goal {target} through the narrow passage "
                  f"(shovel/{d.rig}/goal)")
            reply = c.query("goal", {"target": target}, timeout=30)
            if not reply.get("accepted"):
                print(f"   refused: {reply.get('error')}: {reply.get('reason')}")
                return 1
            gid = reply["id"]
            wp = reply["plan"]["waypoints"]
            print(f"   accepted as goal {gid}: {reply['reason']} (planned in "
                  f"{reply['planning_ms']:.0f} ms)")
            print("   route: " + " -> ".join(_fmt(p) for p in wp))
            t0 = time.monotonic()
            last_print = 0.0
            while time.monotonic() < t_end:
                time.sleep(0.05)
                s = latest.get("s") or {}
                g = s.get("goal") or {}
                now = time.monotonic()
                if g.get("id") == gid and g.get("status") in ("arrived", "fault",
                                                               "abandoned"):
                    arrived = g["status"] == "arrived"
                    print(f"   {now - t0:5.1f} s  {g['status']} at {_fmt(s['plane'])}, "
                          f"{np.linalg.norm(np.subtract(s['plane'], target)):.2f} from "
                          f"the goal; overruns {s.get('overruns')}")
                    break
                if now - last_print >= 0.5 and s:
                    last_print = now
                    dist = np.linalg.norm(np.subtract(s["plane"], target))
                    tm = s.get("timing", {})
                    print(f"   {now - t0:5.1f} s  {s['mode']:8s} {_fmt(s['plane'])}  "
                          f"{dist:6.2f} to go  solve {tm.get('solve', 0):.2f} ms  "
                          f"cycle {tm.get('compute', 0):.2f} ms", flush=True)
            else:
                print(f"   not arrived within {args.timeout:g} s")
    finally:
        print("\nshovel demo: 4. stopping the daemon (SIGTERM)")
        rc = d.terminate(timeout=30)
        print(f"   exit code {rc}")
    paths = d.log_paths()
    if not paths:
        print("   no log file?")
        return 1
    contents, summary = load(paths[0])
    print("\n" + summary_text(summary))
    png = plot_log(contents, out / "demo-run.png", title=paths[0].name)
    print(f"\nThe MCAP log: {paths[0].resolve()}")
    print(f"Its plot:     {png.resolve()}  (shovel log plot FILE OUT.png)")
    print("Open the log in Foxglove: https://app.foxglove.dev (or Foxglove desktop) -> "
          "Open local file -> pick the .mcap.\n  Plot panel: /state.plane[0], "
          "/state.plane[1] and /state.reference[0][0], /state.reference[0][1];\n  "
          "/timing.phases.solve for solve times; Raw Messages on /goal, /plan, /fault.")
    return 0 if arrived else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
