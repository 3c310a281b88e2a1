"""``shovel cmd stop|arm|hold|reset|home``: a lifecycle command to the daemon."""

from __future__ import annotations

import argparse
import sys
import threading
import time

from shovel.daemon.cli.clientargs import add_client_options, client


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "cmd", help="send stop, arm, hold, reset or home to the daemon",
        description="stop: outputs zero now, every goal sent before it cancelled, and "
                    "latched: goals, hold, reset and jobs are refused (code stopped) "
                    "until arm; arm: release the stop latch and hold where the rig is; "
                    "hold: hold the current position; reset: leave a fault (the driver is "
                    "re-opened) and hold (stay stopped if a stop latched); home: run "
                    "the driver's homing (the RT100's counters mean nothing until then; "
                    "goals are refused with not_homed), its progress followed with --wait.")
    p.add_argument("command", choices=("stop", "arm", "hold", "reset", "home"))
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the reply (default 5)")
    p.add_argument("--wait", action="store_true",
                   help="home: follow the homing until it ends (exit 0 when homed)")
    p.add_argument("--wait-timeout", type=float, default=600.0, metavar="S",
                   help="with --wait: give up after S seconds (default 600)")
    add_client_options(p)
    p.set_defaults(func=run)


class JobWatch:
    """Follows the state stream while the daemon runs a driver job (homing, a jog)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.last: dict | None = None
        self.seen_running = False
        self.outcome: dict | None = None
        self.last_seen = time.monotonic()
        self.done = threading.Event()

    def on_state(self, s: dict) -> None:
        self.last_seen = time.monotonic()
        self.last = s
        job = s.get("job") or {}
        if job.get("kind") != self.kind:
            return
        if job.get("status") == "running":
            self.seen_running = True
        elif self.seen_running and s.get("mode") not in ("homing", "jogging"):
            self.outcome = s
            self.done.set()
        if s.get("mode") == "fault" and self.seen_running:
            self.outcome = s
            self.done.set()


def follow_job(c, watch: JobWatch, timeout: float, as_json: bool) -> dict:
    """Print the job's progress until it ends; its final state, or a typed error."""
    from shovel.config.errors import NoDaemon, WaitFailed

    t0 = time.monotonic()
    tty = sys.stderr.isatty()
    while not watch.done.wait(0.5):
        now = time.monotonic()
        if now - t0 > timeout:
            raise WaitFailed(f"{watch.kind} not done within {timeout:g} s")
        if now - watch.last_seen > 5.0:
            raise NoDaemon(f"the state stream stopped for {now - watch.last_seen:.0f} s "
                           f"(daemon gone?)")
        job = (watch.last or {}).get("job") or {}
        if not as_json and job:
            counts = ", ".join(f"{a} {v}" for a, v in (job.get("counts") or {}).items())
            line = f"{watch.kind:5s} {job.get('phase', '?'):10s} {job.get('axis') or '':9s}" \
                   f" {counts:30s} {now - t0:6.1f} s"
            print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr,
                  flush=True)
    if tty and not as_json:
        print(file=sys.stderr)
    s = watch.outcome
    job = s.get("job") or {}
    if job.get("status") != "done":
        raise WaitFailed(f"{watch.kind} {job.get('status', 'ended')}: "
                         f"{job.get('reason') or job.get('message') or s.get('fault') or ''}"
                         .rstrip(": "), code=job.get("error") or "not_done")
    return s


def run(args: argparse.Namespace) -> int:
    from shovel.config.errors import Rejected
    from shovel.daemon.jsonio import dumps

    watch = JobWatch("home")
    with client(args) as c:
        if args.wait and args.command == "home":
            c.subscribe("state", watch.on_state)
        reply = c.query("cmd", {"cmd": args.command}, timeout=args.timeout)
        if not reply.get("accepted"):
            raise Rejected(str(reply.get("reason", "rejected")), reply.get("error"), reply)
        if args.wait and args.command == "home":
            if not args.json:
                print(f"home: {reply.get('reason', 'ok')}", file=sys.stderr)
            s = follow_job(c, watch, args.wait_timeout, args.json)
            reply = {**reply, "homed": s.get("homed"), "axes": s.get("axes"),
                     "mode": s.get("mode")}
    if args.json:
        print(dumps({"ok": True, **reply}))
    elif args.wait and args.command == "home":
        print(f"homed: {', '.join(f'{a} {v}' for a, v in (reply.get('axes') or {}).items())}"
              f" (mode {reply.get('mode', '?')})")
    else:
        print(f"{args.command}: {reply.get('reason', 'ok')} (mode {reply.get('mode', '?')})")
    return 0
