"""The daemon's loop timing on the loopback rig: idle machine, then a CPU hog on the other core,
each with the Foxglove server off and with it on and a client connected.

Runs ``shovel run`` (loopback driver, the default rig) in a subprocess for ``--seconds``
per condition with goals going back and forth through the narrow-passage field, then
reads the run's MCAP ``/timing`` topic and prints, per condition: wake-up lateness
p50/p99/max, cycle compute p50/p99/max, the solve time, overruns and missed slots.
The peer measured in the same run is a bare Python loop sleeping to the same absolute
deadlines with no work (what the interpreter and kernel give at best).

"Foxglove on" runs the daemon's Foxglove server (daemon/viz.py) with a client connected
the whole time (@foxglove/ws-protocol's, tests/foxglove_client; ``make venv`` installs
it) that subscribes to every topic and decodes every message; "off" is ``--foxglove 0``
(the scene is still built and logged). The rows side by side are the cost to the loop.

Targets at 0.03 s: lateness p99 < 1 ms, compute p99 < 3 ms, zero overruns.

"Daemon CPU" is the daemon process's user + system time over the condition's goals, per
second (its threads; not the planner process). The daemon keeps numpy's and scipy's BLAS
to one thread (``single_threaded_math``, daemon/realtime.py) unless the environment says
otherwise, so the way before that is ``OPENBLAS_NUM_THREADS=2 OMP_NUM_THREADS=2
python bench/loop.py``.

    python bench/loop.py                 # 5 min per condition
    python bench/loop.py --seconds 60    # shorter
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import _machine  # bench/_machine.py, beside this file: before numpy (one BLAS thread)
import numpy as np

from shovel.config.rig import default_config_path, load_config
from shovel.daemon.logger import read_log
from shovel.daemon.spawn import DaemonProcess

HOG = "import os\nos.sched_setaffinity(0, {%d})\nwhile True:\n    pass\n"


def pct(a) -> tuple[float, float, float]:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return (float("nan"),) * 3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def bench_config(tmp: Path, loop_cpu: int | None) -> Path:
    """The default rig file with the loop thread pinned to ``loop_cpu``."""
    text = default_config_path().read_text()
    if loop_cpu is not None:
        text = text.replace("cpus = []", f"cpus = [{loop_cpu}]")
    field_line = 'path = "config/fields/narrow-passage.json"'
    root = default_config_path().parent.parent
    text = text.replace(field_line, f'path = "{root / "config/fields/narrow-passage.json"}"')
    text = text.replace('path = "models/rt100.toml"',
                        f'path = "{default_config_path().parent / "models/rt100.toml"}"')
    p = tmp / "bench-rig.toml"
    p.write_text(text)
    return p


def goal_points(cfg) -> list[list[float]]:
    """Two free points of the default field to go back and forth between."""
    field = json.loads(Path(cfg.field_path).read_text()) if cfg.field_path else {}
    pts = [field.get("goal"), field.get("start")]
    return [p for p in pts if p] or [[10.0, -300.0], [-10.0, -600.0]]


class GoalDriver(threading.Thread):
    """Keeps goals going: the next one as soon as the last arrived (or was refused)."""

    def __init__(self, daemon: DaemonProcess, points: list[list[float]], until: float):
        super().__init__(daemon=True)
        self.d, self.points, self.until = daemon, points, until
        self.sent = self.accepted = self.arrived = self.rejected = 0
        self.mode = None
        self.goal = None

    def on_state(self, s: dict) -> None:
        self.mode = s.get("mode")
        self.goal = s.get("goal")

    def run(self) -> None:
        with self.d.client() as c:
            c.subscribe("state", self.on_state)
            k = 0
            current = None
            while time.monotonic() < self.until:
                g = self.goal or {}
                if current is None or (g.get("id") == current and
                                       g.get("status") in ("arrived", "fault", "abandoned")):
                    if current is not None and g.get("status") == "arrived":
                        self.arrived += 1
                    target = self.points[k % len(self.points)]
                    k += 1
                    self.sent += 1
                    try:
                        r = c.query("goal", {"target": target}, timeout=20)
                    except Exception:
                        r = {"accepted": False}
                    if r.get("accepted"):
                        self.accepted += 1
                        current = r.get("id")
                    else:
                        self.rejected += 1
                        current = None
                        time.sleep(0.5)
                time.sleep(0.05)


CLIENT = Path(__file__).resolve().parent.parent / "tests" / "foxglove_client"
TOPICS = ("/state", "/command", "/timing", "/fault", "/goal", "/plan", "/log", "/scene",
          "/scene/live")


def foxglove_client(url: str, seconds: float) -> subprocess.Popen:
    """The Foxglove client subscribed to every topic for ``seconds`` (quiet: it decodes
    each message and prints only the counts when it stops)."""
    spec = {"subscribe": {t: 10**9 for t in TOPICS}, "quiet": True}
    return subprocess.Popen(["node", str(CLIENT / "client.js"), url, json.dumps(spec),
                             str(seconds)], stdout=subprocess.PIPE, text=True)


def client_counts(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate(timeout=30)
    last = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    return last[-1].get("got", {}) if last else {}


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (its threads, not its children)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_condition(name: str, seconds: float, hog_cpu: int | None, loop_cpu: int | None,
                  tmp: Path, foxglove: bool = False) -> dict:
    cfg_path = bench_config(tmp, loop_cpu)
    cfg = load_config(cfg_path)
    log_dir = tmp / name
    hog = None
    if hog_cpu is not None:
        hog = subprocess.Popen([sys.executable, "-c", HOG % hog_cpu])
    try:
        field = json.loads(Path(cfg.field_path).read_text())
        d = DaemonProcess(log_dir, config=cfg_path, foxglove=None if foxglove else "0",
                          args=["--sim-start", *map(str, field["start"])]).start()
        client = foxglove_client(f"ws://{d.foxglove}", seconds + 2) if foxglove else None
        try:
            driver = GoalDriver(d, goal_points(cfg), time.monotonic() + seconds)
            cpu0, wall0 = cpu_seconds(d.proc.pid), time.monotonic()
            driver.start()
            driver.join(seconds + 30)
            cpu_share = (cpu_seconds(d.proc.pid) - cpu0) / (time.monotonic() - wall0)
        finally:
            d.terminate()
        received = client_counts(client) if client is not None else {}
        if client is not None:
            print(f"    {name}: the Foxglove client received "
                  f"{sum(received.values())} messages: "
                  + ", ".join(f"{t} {n}" for t, n in received.items()), file=sys.stderr)
        peer = peer_loop(min(seconds, 60.0), cfg.step, loop_cpu)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    msgs = [m for p in sorted(log_dir.glob("*.mcap"))
            for m in read_log(p, {"/timing", "/log"}).messages]
    timing = [m.data for m in msgs if m.topic == "/timing"]
    gcs = [m.data for m in msgs if m.topic == "/log" and m.data.get("event") == "gc"]
    goals = [m.data for p in sorted(log_dir.glob("*.mcap"))
             for m in read_log(p, {"/goal"}).messages if m.data.get("event") == "accepted"]
    starts = sorted(t["cycle"] for t in timing if t["phases"].get("requests", 0) > 0.5)
    worst = sorted(timing, key=lambda t: -(t["lateness_ms"] + t["compute_ms"]))[:5]
    for t in worst:
        ph = ", ".join(f"{k} {v:.2f}" for k, v in t["phases"].items() if v > 0.3)
        near = min((t["cycle"] - c for c in starts if c <= t["cycle"]), default=None)
        print(f"    {name} worst: cycle {t['cycle']}: lateness {t['lateness_ms']:.2f} ms, "
              f"compute {t['compute_ms']:.2f} ms ({ph}); "
              f"{near if near is not None else '-'} cycles after a request", file=sys.stderr)
    print(f"    {name}: {len(goals)} goals accepted", file=sys.stderr)
    if gcs:
        print(f"    {name}: {len(gcs)} collections > 2 ms, longest "
              f"{max(g['ms'] for g in gcs):.1f} ms", file=sys.stderr)
    late = [t["lateness_ms"] for t in timing]
    comp = [t["compute_ms"] for t in timing]
    solve = [t["phases"].get("solve", np.nan) for t in timing]
    pub = [t["phases"].get("publish", np.nan) for t in timing]
    rt = next((line for line in d.stderr().splitlines() if "real-time" in line), "")
    return {"name": name, "cycles": len(timing), "lateness": pct(late), "compute": pct(comp),
            "solve": pct(solve), "publish": pct(pub),
            "overruns": timing[-1]["overruns"] if timing else None,
            "missed": timing[-1]["missed"] if timing else None,
            "goals": (driver.accepted, driver.arrived, driver.rejected), "peer": peer,
            "received": sum(received.values()), "cpu": cpu_share,
            "realtime": rt.split("real-time: ", 1)[-1]}


def peer_loop(seconds: float, step: float, cpu: int | None) -> tuple[float, float, float]:
    """A bare loop on absolute deadlines, no work: lateness p50/p99/max in ms."""
    code = f"""
import os, time, json
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
except OSError:
    pass
{"os.sched_setaffinity(0, {%d})" % cpu if cpu is not None else ""}
import ctypes
ctypes.CDLL(None).prctl(29, 1000, 0, 0, 0)
step = {step!r}; n = int({seconds!r} / step); t0 = time.monotonic(); late = []
for k in range(1, n + 1):
    d = t0 + k * step
    r = d - time.monotonic()
    if r > 0:
        time.sleep(r)
    late.append((time.monotonic() - d) * 1e3)
print(json.dumps(late))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=seconds + 30)
    return pct(json.loads(out.stdout))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=300.0,
                    help="duration per condition (default 300)")
    ap.add_argument("--loop-cpu", type=int, default=0,
                    help="CPU for the loop thread (the hog takes another; default 0)")
    ap.add_argument("--no-hog", action="store_true",
                    help="only the idle machine (Foxglove off and on)")
    args = ap.parse_args()
    ncpu = os.cpu_count() or 1
    hog_cpu = (args.loop_cpu + 1) % ncpu if ncpu > 1 else 0
    print(f"machine: {ncpu} CPUs, {_machine.cpu_model()}; Python {platform.python_version()}; "
          f"{args.seconds:g} s per condition; loop thread on CPU {args.loop_cpu}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="shovel-bench-") as tmp:
        loads = [("idle", None)] + ([] if args.no_hog else [(f"hog on CPU {hog_cpu}", hog_cpu)])
        for (load, hog), fox in [(lh, f) for lh in loads for f in (False, True)]:
            name = f"{load}, Foxglove {'on + client' if fox else 'off'}"
            r = run_condition(name.replace(" ", "-").replace(",", "").replace("+", ""),
                              args.seconds, hog, args.loop_cpu, Path(tmp), foxglove=fox)
            r["name"] = name
            rows.append(r)
            print(f"  {name}: done ({r['cycles']} cycles; real-time: {r['realtime']})",
                  file=sys.stderr)
    print()
    print("| condition | cycles | lateness p50 / p99 / max (ms) | compute p50 / p99 / max (ms) "
          "| solve p50 / p99 / max (ms) | publish p99 (ms) | overruns | missed | goals "
          "accepted / arrived | daemon CPU (s per s) | Foxglove messages received "
          "| peer: bare sleep loop lateness p50 / p99 / max (ms) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        f = "{:.3f} / {:.3f} / {:.3f}"
        print(f"| {r['name']} | {r['cycles']} | {f.format(*r['lateness'])} | "
              f"{f.format(*r['compute'])} | {f.format(*r['solve'])} | {r['publish'][1]:.3f} | "
              f"{r['overruns']} | {r['missed']} | {r['goals'][0]} / {r['goals'][1]} | "
              f"{r['cpu']:.2f} | {r['received'] if 'Foxglove on' in r['name'] else '-'} | "
              f"{f.format(*r['peer'])} |")
    ok = all(r["lateness"][1] < 1.0 and r["compute"][1] < 3.0 and r["overruns"] == 0
             for r in rows)
    print(f"\ntargets (lateness p99 < 1 ms, compute p99 < 3 ms, 0 overruns): "
          f"{'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
