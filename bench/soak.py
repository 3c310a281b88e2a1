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

Scenarios of the log and the bus under pressure (docs/reliability.md, "The log and the bus
under pressure"), each printing its own table:

    python bench/soak.py --scenario flood            # refused 250 kB goals at 20/s, 150 s,
                                                     # with the CPU hog (--no-hog: without)
    python bench/soak.py --scenario flood --kill     # ... and SIGKILL at the end
    python bench/soak.py --scenario fanout           # the state put with 0, 50, 300 sessions
    python bench/soak.py --scenario writer           # where the MCAP writer's time goes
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


# -- the log and the bus under pressure --------------------------------------------------------

def refused_goal(seed: int = 1, n: int = 12_500) -> bytes:
    """A goal that decodes and is refused (an unknown key holding 250 kB of random numbers):
    costly to encode whole and incompressible, the worst case for the log."""
    rng = np.random.default_rng(seed)
    return json.dumps({"target": [1.0, 2.0], "pad": rng.random(n).tolist()}).encode()


def flood(seconds: float, rate: float, kill: bool, hog: bool, tmp: Path) -> dict:
    """Refused goals at ``rate`` a second for ``seconds`` against the daemon; then SIGTERM
    (or SIGKILL) and the log read back."""
    import re
    import signal

    payload = refused_goal()
    cfg_path = bench_config(tmp, None)
    log_dir = tmp / "logs"
    hog_proc = subprocess.Popen([sys.executable, "-c", HOG % ((os.cpu_count() or 1) - 1)]) \
        if hog else None
    replies: dict[str, int] = {}
    lock = threading.Lock()
    seen: dict = {"last": None, "max_lag_ms": 0.0, "first": None}

    def on_reply(reply) -> None:
        if reply.ok is None:
            return
        r = json.loads(reply.ok.payload.to_bytes())
        with lock:
            k = "accepted" if r.get("accepted") else str(r.get("error"))
            replies[k] = replies.get(k, 0) + 1

    def on_state(st: dict) -> None:
        with lock:
            seen["first"] = seen["first"] or st
            seen["last"] = st
            seen["max_lag_ms"] = max(seen["max_lag_ms"], st.get("log_lag_ms") or 0.0)

    memory: list[float] = []
    try:
        d = DaemonProcess(log_dir, config=cfg_path).start()
        with d.client() as c:
            c.subscribe("state", on_state)
            time.sleep(2.0)
            memory.append(rss_mb(d.proc.pid))
            t0 = time.monotonic()
            sent = 0
            next_mem = t0 + 1.0
            while time.monotonic() < t0 + seconds:
                wait = t0 + sent / rate - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                c.session.get(c.keys.goal, on_reply, payload=payload, timeout=10)
                sent += 1
                if time.monotonic() >= next_mem:
                    memory.append(rss_mb(d.proc.pid))
                    next_mem += 1.0
            time.sleep(0.3)
            with lock:
                last = dict(seen["last"])
                first = dict(seen["first"])
            memory.append(rss_mb(d.proc.pid))
            if kill:
                d.signal(signal.SIGKILL)
                code = d.wait(20)
            else:
                code = d.terminate(60)
    finally:
        if hog_proc is not None:
            hog_proc.kill()
            hog_proc.wait()
    files = sorted(log_dir.glob("*.mcap"), key=lambda p: (len(p.name), p.name))
    msgs, finalized = [], True
    for p in files:
        log = read_log(p, {"/state", "/goal", "/log", "/timing"})
        finalized &= log.finalized
        msgs += log.messages
    cycles = [m.data["cycle"] for m in msgs if m.topic == "/state"]
    phases = [m.data["phases"] for m in msgs if m.topic == "/timing"]
    refused = [m for m in msgs if m.topic == "/goal" and m.data.get("event") == "rejected"]
    closed = next((m.data for m in reversed(msgs)
                   if m.topic == "/log" and m.data.get("event") == "closed"), None)
    ran = re.search(r"cycles=(\d+)", d.stderr().split("stopping", 1)[-1])
    size = sum(p.stat().st_size for p in files)
    step = load_config(cfg_path).step
    return {
        "seconds": seconds, "rate": rate, "kill": kill, "hog": hog, "exit_code": code,
        "payload_bytes": len(payload), "sent": sent, "replies": replies,
        "refused_logged": len(refused),
        "refused_record_bytes_max": max((len(json.dumps(m.data)) for m in refused), default=0),
        "closed": closed, "finalized": finalized, "log_bytes": size,
        "log_kb_per_s": size / 1024 / (len(cycles) * step) if cycles else float("nan"),
        "rss_mb": (memory[0], max(memory), memory[-1]),
        "overruns": last["overruns"] - first["overruns"],
        "missed": last["missed"] - first["missed"],
        "max_log_lag_ms": seen["max_lag_ms"],
        "log_phase_ms": pct([p.get("log", np.nan) for p in phases]),
        "publish_phase_ms": pct([p.get("publish", np.nan) for p in phases]),
        "cycles_logged": len(cycles),
        "gaps": sum(b != a + 1 for a, b in zip(cycles, cycles[1:], strict=False)),
        "cycles_run": int(ran.group(1)) if ran and not kill else last["cycle"] + 1,
        "lost_at_kill_s": (last["cycle"] - cycles[-1]) * step if kill and cycles else None,
    }


def print_flood(r: dict) -> None:
    c = r["closed"] or {}
    rows = [
        ("machine", r["machine"]),
        ("flood", f"{r['sent']} refused goals of {r['payload_bytes'] / 1024:.0f} kB at "
                  f"{r['rate']:g}/s for {r['seconds']:g} s, CPU hog {'on' if r['hog'] else 'off'}"
                  f", then {'SIGKILL' if r['kill'] else 'SIGTERM'}"),
        ("replies", json.dumps(r["replies"])),
        ("refusals logged (largest record) / suppressed (bytes)",
         f"{r['refused_logged']} ({r['refused_record_bytes_max']} B) / "
         + (f"{c['refused']['suppressed']} ({c['refused']['suppressed_bytes'] / 2**20:.0f} MiB)"
            if c else "-")),
        ("log size, rate", f"{r['log_bytes'] / 2**20:.2f} MiB, {r['log_kb_per_s']:.1f} kB/s"),
        ("resident memory before / max / after (MiB)",
         " / ".join(f"{m:.0f}" for m in r["rss_mb"])),
        ("overruns / missed slots during the flood", f"{r['overruns']} / {r['missed']}"),
        ("the loop's log / publish phase p50 / p99 (ms)",
         "{:.3f} / {:.3f}; {:.3f} / {:.3f}".format(*r["log_phase_ms"][:2],
                                                 *r["publish_phase_ms"][:2])),
        ("writer lag, max (state log_lag_ms; closing record)",
         f"{r['max_log_lag_ms']:.1f} ms; " + (f"{1e3 * c['max_lag_s']:.1f} ms" if c else "-")),
        ("cycles logged / run (gaps), finalized",
         f"{r['cycles_logged']} / {r['cycles_run']} ({r['gaps']}), {r['finalized']}"),
        ("dropped: queue full / at close", f"{c.get('dropped', '-')} / "
                                           f"{c.get('dropped_at_close', '-')}"),
        ("writer time: add / chunk / fsync (s)",
         " / ".join(f"{v:.2f}" for v in c["writer_s"].values()) if c else "-"),
    ]
    if r["kill"]:
        rows.append(("lost at SIGKILL (last cycle seen - last logged)",
                     f"{r['lost_at_kill_s']:.3f} s"))
    print("| figure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


def writer_profile(cycles: int, tmp: Path) -> dict:
    """Where the MCAP writer's time goes, per cycle of the daemon's records (a /state as the
    loop encodes it, a /command, a /timing), in-process: the encoding the old writer did
    on its thread (``jsonio.dumps``, pure Python over every element, then ``json``) against
    the encoding now done by the caller (``jsonio.encode``), then the writer's phases."""
    from shovel.daemon.jsonio import dumps, encode
    from shovel.daemon.logger import McapLogger

    state = {"t": 1234.5, "cycle": 1, "mode": "moving", "plane": [4.5, 30.25],
             "axes": {"shoulder": 1234, "z": -4567, "elbow": 12, "wrist": 0, "grip": 7},
             "reference": [[4.5 + 0.01 * k, 30.25 - 0.02 * k] for k in range(5)],
             "inputs": {"shoulder": 0.31, "z": -0.12, "elbow": 0.0, "wrist": 0.0, "grip": 0.0},
             "timing": {k: 0.123 for k in ("read", "requests", "estimate", "reference", "solve",
                                           "write", "lateness", "publish", "log", "compute")},
             "overruns": 0, "missed": 0, "status": "solved",
             "goal": {"id": 3, "status": "moving", "target": [6.0, 5.0]}, "hold": None,
             "faults": 0, "fault": None, "log_lag_ms": 0.1}
    command = {"t": 1234.5, "cycle": 1, "inputs": state["inputs"], "status": "solved",
               "fallback": False, "slack_active": False, "written": True}
    timing = {"t": 1234.5, "cycle": 1, "dt": 0.03, "lateness_ms": 0.05, "compute_ms": 2.1,
              "phases": state["timing"], "overruns": 0, "missed": 0}
    rng = np.random.default_rng(0)

    def vary(k: int) -> tuple[dict, dict, dict]:
        """The records of cycle k, with changing numbers (as compressible as a run's)."""
        u = rng.uniform(-1, 1, 2).tolist()
        ph = {p: float(v) for p, v in zip(state["timing"], rng.gamma(2.0, 0.1, 10),
                                            strict=True)}
        st = {**state, "t": 1234.5 + 0.03 * k, "cycle": k,
              "plane": (np.array([4.5, 30.25]) + rng.normal(0, 1e-3, 2)).tolist(),
              "axes": {a: int(v) + k % 7 for a, v in state["axes"].items()},
              "inputs": {**state["inputs"], "shoulder": u[0], "z": u[1]}, "timing": ph}
        return (st, {**command, "t": st["t"], "cycle": k, "inputs": st["inputs"]},
                {**timing, "t": st["t"], "cycle": k, "phases": ph,
                 "lateness_ms": float(rng.gamma(2.0, 0.05)), "dt": 0.03 + rng.normal(0, 1e-4)})

    batch = [vary(k) for k in range(cycles)]

    def per_cycle_us(fn, n: int = 3000) -> float:
        """The encoding of a cycle's /command and /timing (its /state is encoded once, by
        the loop, for the bus and the log alike, now as before)."""
        t0 = time.perf_counter()
        for _, cmd, tim in batch[:n]:
            fn(cmd)
            fn(tim)
        return (time.perf_counter() - t0) / n * 1e6

    old_encode = per_cycle_us(lambda r: dumps(r).encode())
    new_encode = per_cycle_us(encode)
    log = McapLogger(tmp / "writer", flush_interval=0.25)
    for st, cmd, tim in batch:   # queued first, then written as fast as the writer goes
        log.log("/state", encode(st))
        log.log("/command", cmd)
        log.log("/timing", tim)
    t0 = time.perf_counter()
    log.start()
    log.flush(timeout=300)
    wall = time.perf_counter() - t0
    log.close()
    w = log.stats.writer_s
    return {"cycles": cycles, "encode_old_us": old_encode, "encode_new_us": new_encode,
            "writer_us": {k: v / cycles * 1e6 for k, v in w.items()},
            "writer_wall_us": wall / cycles * 1e6,
            "file_bytes_per_cycle": log.path.stat().st_size / cycles}


def print_writer(r: dict) -> None:
    w = r["writer_us"]
    other = r["writer_wall_us"] - sum(w.values())
    rows = [
        ("machine", r["machine"]),
        ("encode a cycle's /command and /timing: old (jsonio.dumps, on the writer) / now "
         "(jsonio.encode, by the loop)", f"{r['encode_old_us']:.1f} / {r['encode_new_us']:.1f} us"),
        ("writer per cycle: mcap add_message (chunks closed by size: zstd and write "
         "included) / chunk closed by time / fsync / the rest (queue, bookkeeping)",
         f"{w['add']:.1f} / {w['chunk']:.1f} / {w['fsync']:.1f} / {other:.1f} us"),
        ("writer per cycle, wall", f"{r['writer_wall_us']:.1f} us "
                                   f"({r['writer_wall_us'] / 30000 * 100:.2f} % of a 30 ms cycle)"),
        ("file per cycle", f"{r['file_bytes_per_cycle']:.0f} B"),
    ]
    print(f"| figure ({r['cycles']} cycles) | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


def fanout(counts: list[int], tmp: Path, window: float = 8.0) -> dict:
    """The state put's cost on the loop against the number of subscriber sessions: the
    daemon's ``publish`` phase (its loop hands the state to the publisher thread) with N
    sessions subscribed, and, for the same N, a bare ``put`` on a publisher of this
    process with N sessions subscribed (what the loop paid when it put the state itself,
    the old way)."""
    import zenoh

    from shovel.daemon.bus import zenoh_config
    from shovel.daemon.spawn import free_endpoint

    cfg_path = bench_config(tmp, None)
    text = cfg_path.read_text()
    text = text.replace("max_sessions = 32 ", "max_sessions = 1000 ")
    text = text.replace("max_sessions_per_user = 8 ", "max_sessions_per_user = 0 ")
    cfg_path.write_text(text)

    def subscribers(endpoint: str, key: str, n: int) -> subprocess.Popen:
        """``n`` client sessions subscribed to ``key`` in a child process (as watchers are
        other processes, on other machines); they close when its stdin does."""
        code = ("import sys, zenoh\nfrom shovel.daemon.bus import zenoh_config\n"
                f"s = [zenoh.open(zenoh_config(None, [{endpoint!r}], 'client')) "
                f"for _ in range({n})]\n"
                f"subs = [z.declare_subscriber({key!r}, zenoh.handlers.RingChannel(1)) "
                "for z in s]\nprint('ready', flush=True)\nsys.stdin.read()\n"
                "[z.close() for z in s]\n")
        p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
        assert p.stdout.readline().strip() == "ready"
        return p

    def close(p: subprocess.Popen) -> None:
        p.stdin.close()
        p.wait(60)

    d = DaemonProcess(tmp / "logs", config=cfg_path).start()
    windows, direct = {}, {}
    payload = json.dumps({"cycle": 1, "pad": "x" * 1100}).encode()   # a state's size
    try:
        for n in counts:
            subs = subscribers(d.endpoint, f"shovel/{d.rig}/state", n)
            time.sleep(3.0)
            t0 = time.time_ns()
            time.sleep(window)
            windows[n] = (t0, time.time_ns())
            close(subs)
            # the old way, measured here: a put with n sessions subscribed
            ep = free_endpoint()
            pcfg = zenoh_config([ep], None, "peer")
            pcfg.insert_json5("transport/unicast/max_sessions", "1000")
            peer = zenoh.open(pcfg)
            pub = peer.declare_publisher("bench/state",
                                         congestion_control=zenoh.CongestionControl.DROP,
                                         express=True)
            subs = subscribers(ep, "bench/state", n)
            time.sleep(2.0)
            took = []
            for _ in range(int(window / 0.03)):
                t = time.perf_counter()
                pub.put(payload)
                took.append((time.perf_counter() - t) * 1e3)
                time.sleep(0.03)
            direct[n] = pct(took)
            close(subs)
            peer.close()
    finally:
        d.terminate(60)
    msgs = [m for p in sorted((tmp / "logs").glob("*.mcap"))
            for m in read_log(p, {"/timing"}).messages]
    rows = []
    for n in counts:
        t0, t1 = windows[n]
        tm = [m.data for m in msgs if t0 <= m.log_time <= t1]
        rows.append({"sessions": n, "cycles": len(tm),
                     "publish_ms": pct([t["phases"].get("publish", np.nan) for t in tm]),
                     "lateness_ms": pct([t["lateness_ms"] for t in tm]),
                     "missed": tm[-1]["missed"] - tm[0]["missed"] if tm else None,
                     "direct_put_ms": direct[n]})
    return {"rows": rows, "window_s": window}


def print_fanout(r: dict) -> None:
    f = "{:.3f} / {:.3f}"
    print(f"machine: {r['machine']}; {r['window_s']:g} s per count\n")
    print("| subscriber sessions | daemon loop: publish phase p50 / p99 (ms) | loop lateness "
          "p50 / p99 (ms) | missed slots | the old way: put on the caller's thread p50 / p99 "
          "(ms) |\n|---|---|---|---|---|")
    for row in r["rows"]:
        print(f"| {row['sessions']} | {f.format(*row['publish_ms'][:2])} | "
              f"{f.format(*row['lateness_ms'][:2])} | {row['missed']} | "
              f"{f.format(*row['direct_put_ms'][:2])} |")


def pressure(args: argparse.Namespace) -> int:
    machine = f"{os.cpu_count()} CPUs, {_machine.cpu_model()}; " \
              f"Python {platform.python_version()}; load {os.getloadavg()[0]:.2f} at the start"
    with tempfile.TemporaryDirectory(prefix="shovel-soak-") as tmp:
        if args.scenario == "flood":
            r = flood(args.seconds, args.rate, args.kill, args.hog, Path(tmp))   # hog: as soak
        elif args.scenario == "writer":
            r = writer_profile(30_000, Path(tmp))
        else:
            r = fanout(args.sessions, Path(tmp))
    r["machine"] = machine + f", {os.getloadavg()[0]:.2f} at the end"
    if args.json:
        print(json.dumps(r))
    else:
        {"flood": print_flood, "writer": print_writer, "fanout": print_fanout}[args.scenario](r)
    return 0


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
    ap.add_argument("--scenario", choices=("goals", "flood", "fanout", "writer"),
                    default="goals", help="goals: the soak (default); flood: refused goals; "
                    "fanout: the state put against subscriber sessions; writer: the logger")
    ap.add_argument("--seconds", type=float, default=150.0,
                    help="flood: how long (default 150)")
    ap.add_argument("--rate", type=float, default=20.0, help="flood: goals a second (20)")
    ap.add_argument("--kill", action="store_true", help="flood: end with SIGKILL")
    ap.add_argument("--sessions", type=int, nargs="+", default=[0, 50, 300],
                    help="fanout: subscriber session counts (default 0 50 300)")
    args = ap.parse_args()
    if args.scenario != "goals":
        return pressure(args)
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
        r = soak(args.minutes, args.hog, args.seed, args.memory_every, args.goal_timeout,
                 Path(args.keep))
    else:
        with tempfile.TemporaryDirectory(prefix="shovel-soak-") as tmp:
            r = soak(args.minutes, args.hog, args.seed, args.memory_every, args.goal_timeout,
                     Path(tmp))
    r["machine"] = (f"{os.cpu_count()} CPUs, {_machine.cpu_model()}; "
                    f"Python {platform.python_version()}")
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
