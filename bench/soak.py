"""Soak test of the daemon on the loopback rig: random reachable goals, a CPU hog, a long run.

Runs ``shovel run`` (loopback driver, the default rig and field) in a subprocess for
``--minutes`` with a CPU hog spinning beside it, and keeps sending random goals in the
field's free space (a goal the daemon refuses, e.g. unreachable with the turning limits,
is counted and another drawn). It watches every state sample for a collision: the
*measured* position (from the encoder counts) inside an obstacle by more than half a
count, the encoder's resolution (less is reported as a touch: the true position may be
outside, as the route runs along edges and through corners); it samples the
daemon's resident memory every ``--memory-every`` seconds, then stops the daemon with
SIGTERM and reads its MCAP log. It prints: goals sent / accepted / reached / refused /
timed out, collisions (must be 0), faults, overruns and missed slots, wake-up lateness
p50/p99/max, cycle compute p99/max, resident memory at the start (after a minute's
warm-up) and the end and its trend in MB per hour (must be flat), the log's size and
rate, and whether the log holds every cycle the loop ran. Not part of the test suite.

    python bench/soak.py                  # 30 minutes
    python bench/soak.py --minutes 5      # shorter
    python bench/soak.py --no-hog --json  # without the hog; JSON on stdout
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

import numpy as np
from _machine import cpu_model  # bench/_machine.py, beside this file
from loop import HOG, bench_config, pct  # bench/loop.py, beside this file

from shovel.config.rig import load_config
from shovel.daemon.logger import read_log
from shovel.daemon.spawn import DaemonProcess
from shovel.planning.coarse.field import load_field, points_in_obstacles


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` in MiB (``VmRSS`` of /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class Soak:
    """Sends random goals and checks every state sample; runs on its own thread."""

    def __init__(self, daemon: DaemonProcess, cfg, until: float, seed: int,
                 goal_timeout: float) -> None:
        self.d = daemon
        self.until = until
        self.goal_timeout = goal_timeout
        self.rng = np.random.default_rng(seed)
        self.field = load_field(cfg.field_path)
        self.axes = [cfg.axes[a] for a in cfg.plane]
        self.plane = tuple(cfg.plane)
        lo = [min(ax.to_units(ax.counts_min), ax.to_units(ax.counts_max)) for ax in self.axes]
        hi = [max(ax.to_units(ax.counts_min), ax.to_units(ax.counts_max)) for ax in self.axes]
        if self.field.bounds is not None:
            lo = np.maximum(lo, self.field.bounds[0])
            hi = np.minimum(hi, self.field.bounds[1])
        self.box = (np.asarray(lo, float), np.asarray(hi, float))
        self.lock = threading.Lock()
        self.samples = 0
        self.collision_samples = 0       # measured position inside an obstacle by more
        self.collision_episodes = 0      # than the encoder's resolution (half a count)
        self.touch_samples = 0           # inside by less: within quantization, not shown
        self.max_penetration = 0.0       # deepest, in counts of the axis it is measured on
        self.half_count = np.array([0.5 * ax.units_per_count for ax in self.axes])
        self._in_collision = False
        self.last_state: dict = {}
        self.first_cycle: int | None = None
        self.counts = dict.fromkeys(("sent", "accepted", "arrived", "refused", "timeout",
                                     "fault", "abandoned"), 0)
        self.refusals: dict[str, int] = {}
        self.faults: list[dict] = []
        self.travel_time: list[float] = []
        self.timeouts: list[dict] = []

    def on_state(self, s: dict) -> None:
        counts = s.get("axes") or {}
        try:
            p = np.array([[ax.to_units(counts[ax.name]) for ax in self.axes]], dtype=float)
        except (KeyError, TypeError):
            return
        hit = bool(points_in_obstacles(self.field.mins, self.field.maxs, p)[0])
        if hit:  # how deep, in counts: the way out of the box that takes the fewest counts
            inside = np.all((p >= self.field.mins) & (p <= self.field.maxs), axis=1)
            depth = np.minimum(p - self.field.mins, self.field.maxs - p)[inside]
            counts_out = float((depth / (2 * self.half_count)).min(axis=1).max())
            self.max_penetration = max(self.max_penetration, counts_out)
            hit = counts_out > 0.5
            self.touch_samples += not hit
        with self.lock:
            self.samples += 1
            if self.first_cycle is None:
                self.first_cycle = s.get("cycle")
            self.last_state = s
            if hit:
                self.collision_samples += 1
                if not self._in_collision:
                    self.collision_episodes += 1
            self._in_collision = hit

    def on_fault(self, f: dict) -> None:
        with self.lock:
            self.faults.append(f)

    def random_target(self) -> list[float]:
        lo, hi = self.box
        margin = 0.02 * (hi - lo)
        for _ in range(1000):
            p = self.rng.uniform(lo + margin, hi - margin)
            if not points_in_obstacles(self.field.mins, self.field.maxs, p[None, :])[0]:
                return p.tolist()
        raise RuntimeError("no free point found in the field")

    def run(self) -> None:
        with self.d.client() as c:
            c.subscribe("state", self.on_state)
            c.subscribe("fault", self.on_fault)
            while time.monotonic() < self.until:
                target = self.random_target()
                self.counts["sent"] += 1
                try:
                    r = c.query("goal", {"target": target}, timeout=30)
                except Exception as e:  # the daemon must answer; count it as a refusal
                    r = {"accepted": False, "error": type(e).__name__}
                if not r.get("accepted"):
                    self.counts["refused"] += 1
                    code = str(r.get("error", "?"))
                    self.refusals[code] = self.refusals.get(code, 0) + 1
                    if code == "fault":
                        c.query("cmd", {"cmd": "reset"}, timeout=5)
                    time.sleep(0.2)
                    continue
                self.counts["accepted"] += 1
                self.wait_goal(c, r.get("id"), time.monotonic())

    def wait_goal(self, c, goal_id, t0: float) -> None:
        while time.monotonic() < min(self.until + 60, t0 + self.goal_timeout):
            with self.lock:
                s = self.last_state
            g = s.get("goal") or {}
            if s.get("mode") == "fault":
                self.counts["fault"] += 1
                c.query("cmd", {"cmd": "reset"}, timeout=5)
                return
            if g.get("id") == goal_id and g.get("status") in ("arrived", "abandoned"):
                self.counts[g["status"]] += 1
                if g["status"] == "arrived":
                    self.travel_time.append(time.monotonic() - t0)
                return
            time.sleep(0.05)
        self.counts["timeout"] += 1
        with self.lock:
            self.timeouts.append({"id": goal_id, "sent_s_before_end": self.until - t0,
                                  "last_state": {k: self.last_state.get(k) for k in
                                                 ("cycle", "mode", "plane", "goal", "fault")}})


def soak(minutes: float, hog: bool, seed: int, memory_every: float, goal_timeout: float,
         tmp: Path) -> dict:
    cfg_path = bench_config(tmp, None)
    cfg = load_config(cfg_path)
    log_dir = tmp / "logs"
    hog_proc = subprocess.Popen([sys.executable, "-c", HOG % ((os.cpu_count() or 1) - 1)]) \
        if hog else None
    memory: list[tuple[float, float]] = []
    start = load_field(cfg.field_path).start
    try:
        d = DaemonProcess(log_dir, config=cfg_path,
                          args=["--sim-start", *map(str, start)] if start is not None else [])
        d.start()
        t_start = time.monotonic()
        until = t_start + 60.0 * minutes
        s = Soak(d, cfg, until, seed, goal_timeout)
        th = threading.Thread(target=s.run, daemon=True)
        th.start()
        next_sample = t_start
        while time.monotonic() < until and d.running():
            now = time.monotonic()
            if now >= next_sample:
                memory.append((now - t_start, rss_mb(d.proc.pid)))
                next_sample = now + memory_every
            if sys.stderr.isatty():
                print(f"\r  {(now - t_start) / 60:5.1f} / {minutes:g} min  goals "
                      f"{s.counts['arrived']}/{s.counts['accepted']}  collisions "
                      f"{s.collision_episodes}", end="", file=sys.stderr, flush=True)
            time.sleep(0.5)
        memory.append((time.monotonic() - t_start, rss_mb(d.proc.pid)))
        th.join(90)
        with s.lock:
            last = dict(s.last_state)
        code = d.terminate()
    finally:
        if hog_proc is not None:
            hog_proc.kill()
            hog_proc.wait()
    if sys.stderr.isatty():
        print(file=sys.stderr)
    files = sorted(log_dir.glob("*.mcap"), key=lambda p: (len(p.name), p.name))  # parts
    timing, states, finalized = [], 0, True
    for p in files:
        log = read_log(p, {"/timing", "/state"})
        finalized &= log.finalized
        for m in log.messages:
            if m.topic == "/timing":
                timing.append(m.data)
            else:
                states += 1
    late = [t["lateness_ms"] for t in timing]
    comp = [t["compute_ms"] for t in timing]
    t_mem = np.array([t for t, _ in memory])
    m_mem = np.array([m for _, m in memory])
    warm = t_mem >= min(60.0, t_mem[-1] / 2)
    slope = float(np.polyfit(t_mem[warm] / 3600.0, m_mem[warm], 1)[0]) \
        if warm.sum() >= 3 else float("nan")
    size = sum(p.stat().st_size for p in files)
    hours = (t_mem[-1] if len(t_mem) else 0.0) / 3600.0
    return {
        "minutes": minutes, "hog": hog, "exit_code": code,
        "goals": dict(s.counts), "refusals": s.refusals,
        "travel_s": pct(s.travel_time),
        "collision_episodes": s.collision_episodes, "collision_samples": s.collision_samples,
        "max_penetration_counts": s.max_penetration, "touch_samples": s.touch_samples,
        "state_samples_seen": s.samples, "faults": len(s.faults),
        "fault_kinds": sorted({f.get("kind", "?") for f in s.faults}),
        "overruns": timing[-1]["overruns"] if timing else None,
        "missed": timing[-1]["missed"] if timing else None,
        "lateness_ms": pct(late), "compute_ms": pct(comp),
        "rss_mb_start": float(m_mem[warm][0]) if warm.any() else float("nan"),
        "rss_mb_end": float(m_mem[-1]), "rss_mb_max": float(m_mem.max()),
        "rss_mb_by_quarter": [float(np.interp(q * t_mem[-1], t_mem, m_mem))
                              for q in (0.25, 0.5, 0.75, 1.0)],
        "timeouts": s.timeouts,
        "rss_trend_mb_per_h": slope,
        "log_files": len(files), "log_bytes": size,
        "log_mb_per_h": size / 2**20 / hours if hours else float("nan"),
        "cycles_logged": states, "cycles_run": (last.get("cycle", -1) + 1) if last else None,
        "timing_logged": len(timing), "log_finalized": finalized,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="duration (default 30)")
    ap.add_argument("--no-hog", dest="hog", action="store_false", help="no CPU hog")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random goals")
    ap.add_argument("--memory-every", type=float, default=10.0, metavar="S",
                    help="sample the daemon's memory every S seconds (default 10)")
    ap.add_argument("--goal-timeout", type=float, default=180.0, metavar="S",
                    help="a goal not reached in S seconds counts as timed out (default 180)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--keep", metavar="DIR", help="keep the rig file and the MCAP log in DIR")
    args = ap.parse_args()
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
        r = soak(args.minutes, args.hog, args.seed, args.memory_every, args.goal_timeout,
                 Path(args.keep))
    else:
        with tempfile.TemporaryDirectory(prefix="shovel-soak-") as tmp:
            r = soak(args.minutes, args.hog, args.seed, args.memory_every, args.goal_timeout,
                     Path(tmp))
    r["machine"] = f"{os.cpu_count()} CPUs, {cpu_model()}; Python {platform.python_version()}"
    if args.json:
        print(json.dumps(r))
        return 0
    g = r["goals"]
    f3 = "{:.3f} / {:.3f} / {:.3f}"
    rows = [
        ("machine", r["machine"]),
        ("duration", f"{r['minutes']:g} min, CPU hog {'on' if r['hog'] else 'off'}"),
        ("goals sent / accepted / reached", f"{g['sent']} / {g['accepted']} / {g['arrived']}"),
        ("goals refused / timed out / faulted / abandoned",
         f"{g['refused']} / {g['timeout']} / {g['fault']} / {g['abandoned']}"
         + (f" (refusals: {r['refusals']})" if r["refusals"] else "")),
        ("time to reach a goal p50 / p99 / max (s)", f3.format(*r["travel_s"])),
        ("collisions: inside an obstacle by more than half a count (episodes / samples; "
         "must be 0)",
         f"{r['collision_episodes']} / {r['collision_samples']} of {r['state_samples_seen']}"),
        ("touches: inside by at most half a count (encoder quantization), deepest",
         f"{r['touch_samples']}, {r['max_penetration_counts']:.2f} counts"),
        ("faults", f"{r['faults']} {r['fault_kinds'] or ''}"),
        ("overruns / missed slots", f"{r['overruns']} / {r['missed']}"),
        ("wake-up lateness p50 / p99 / max (ms)", f3.format(*r["lateness_ms"])),
        ("cycle compute p50 / p99 / max (ms)", f3.format(*r["compute_ms"])),
        ("resident memory start / end / max (MiB)",
         f"{r['rss_mb_start']:.1f} / {r['rss_mb_end']:.1f} / {r['rss_mb_max']:.1f}"),
        ("resident memory at 1/4, 1/2, 3/4, end of the run (MiB)",
         " / ".join(f"{m:.1f}" for m in r["rss_mb_by_quarter"])),
        ("memory trend after warm-up (MiB/h; flat ~ 0)", f"{r['rss_trend_mb_per_h']:+.2f}"),
        ("log size (files, MiB, MiB/h)",
         f"{r['log_files']}, {r['log_bytes'] / 2**20:.1f}, {r['log_mb_per_h']:.1f}"),
        ("cycles logged / run (finalized)",
         f"{r['cycles_logged']} / {r['cycles_run']} ({r['log_finalized']})"),
    ]
    print("| figure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")
    for t in r["timeouts"]:
        print(f"\ntimed out: {json.dumps(t)}")
    return 0 if r["collision_episodes"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
