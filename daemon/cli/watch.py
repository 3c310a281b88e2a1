"""``shovel watch``: a live one-screen view of the daemon's state stream."""

from __future__ import annotations

import argparse
import sys
import threading
import time

from shovel.daemon.cli.clientargs import add_client_options, client


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "watch", help="live view of the daemon: field, goal and distance to go, mode, "
                      "faults, positions, timing",
        description="Follow shovel/RIG/state. On a terminal the screen is redrawn a few "
                    "times a second until Ctrl-C; otherwise (or with --count) one block is "
                    "printed per shown state.")
    p.add_argument("--all", action="store_true",
                   help="every rig alive (a fleet behind `shovel router`): one line each "
                        "with mode, position, goal and faults; --rig is not used")
    p.add_argument("--count", type=int, metavar="N", help="show N states, then exit")
    p.add_argument("--once", action="store_true", help="show one state, then exit")
    p.add_argument("--rate", type=float, default=5.0, metavar="HZ",
                   help="screen updates per second (default 5)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="give up if no state arrives for S seconds (with --all: if no rig is "
                        "alive; default 5)")
    add_client_options(p)
    p.set_defaults(func=run)


def _num(v, fmt: str = "{:+.3f}") -> str:
    return "-" if v is None else fmt.format(v)


def _duration(s) -> str:
    """``1:02:03`` / ``2:03`` / ``4.2 s`` (seconds, or "-")."""
    if not isinstance(s, (int, float)) or s != s or s < 0:
        return "-"
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(int(s), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def _field(f) -> str:
    """The active field as the state names it: its name, and its version and digest when
    the state carries them."""
    if isinstance(f, str):
        return f
    if not isinstance(f, dict) or not f.get("name"):
        return "-"
    extra = [f"v{f['version']}" if f.get("version") is not None else "",
             str(f["digest"])[:12] if f.get("digest") else ""]
    return " ".join([str(f["name"])] + [e for e in extra if e])


def render(s: dict, rig: str) -> str:
    """The one-screen text of one state message: the active field, the goal (distance
    still to go along the route, time since it was accepted), the mode and the faults,
    the time since the daemon started; then positions, counts, inputs and timing."""
    lines = [f"shovel {rig}   mode {s.get('mode', '?'):8s} cycle {s.get('cycle', '?')}   "
             f"up {_duration(s.get('since_start'))}   status {s.get('status', '-')}",
             f"field      {_field(s.get('field'))}"]
    g = s.get("goal")
    if g:
        tgt = ", ".join(f"{v:.2f}" for v in g.get("target", []))
        lines.append(f"goal {g.get('id')} {g.get('status')}  target ({tgt})  "
                     f"to go {_num(g.get('remaining'), '{:.2f}')} of "
                     f"{_num(g.get('length'), '{:.2f}')}  since {_duration(g.get('elapsed'))}")
    else:
        lines.append("goal       none")
    f = s.get("field")
    if isinstance(f, dict):
        lines.append(f"field      {f.get('name')!r} version {f.get('version')}  "
                     f"digest {str(f.get('digest') or '-')[:12]}")
    fault = s.get("fault")
    lines.append(f"faults {s.get('faults', 0)}" + (f"   FAULT: {fault}" if fault else "")
                 + ("   not homed" if s.get("homed") is False else ""))
    plane = s.get("plane") or []
    ref = s.get("reference") or []
    ref0 = ref[0] if ref else None
    lines.append("plane      " + "  ".join(f"{v:10.3f}" for v in plane))
    if ref0:
        lines.append("reference  " + "  ".join(f"{v:10.3f}" for v in ref0))
    if s.get("hold") and s.get("mode") in ("idle", "arrived"):
        lines.append("holding at " + "  ".join(f"{v:10.3f}" for v in s["hold"]))
    axes = s.get("axes") or {}
    lines.append("counts     " + "  ".join(f"{a} {v}" for a, v in axes.items()))
    inputs = s.get("inputs") or {}
    lines.append("inputs     " + "  ".join(f"{a} {v:+.3f}" for a, v in inputs.items()))
    tm = s.get("timing") or {}
    order = ("lateness", "read", "estimate", "reference", "solve", "write", "publish", "log",
             "compute")
    lines.append("timing ms  " + "  ".join(f"{k} {tm[k]:.3f}" for k in order if k in tm))
    lines.append(f"overruns {s.get('overruns', 0)}   missed {s.get('missed', 0)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from shovel.config.errors import NoDaemon
    from shovel.daemon.jsonio import dumps

    if args.all:
        from shovel.daemon.cli.watch_all import run_all

        return run_all(args)
    count = 1 if args.once else args.count
    if count is not None and count < 1:
        count = 1
    live = count is None and sys.stdout.isatty() and not args.json
    latest: dict = {}
    fresh = threading.Event()

    def on_state(s: dict) -> None:
        latest["s"] = s
        fresh.set()

    shown = 0
    period = 1.0 / max(0.1, args.rate)
    with client(args) as c:
        c.subscribe("state", on_state)
        last = time.monotonic()
        try:
            while count is None or shown < count:
                if not fresh.wait(args.timeout):
                    rigs = [r for r in c.rigs() if r != args.rig]
                    hint = (f"; the rig(s) there: {', '.join(rigs)} (choose one with --rig)"
                            if rigs else "")
                    raise NoDaemon(f"no state on shovel/{args.rig}/state for "
                                   f"{args.timeout:g} s{hint}")
                fresh.clear()
                s = latest["s"]
                if args.json:
                    print(dumps(s), flush=True)
                elif live:
                    sys.stdout.write("\x1b[H\x1b[2J" + render(s, args.rig) + "\n")
                    sys.stdout.flush()
                else:
                    print(render(s, args.rig) + "\n", flush=True)
                shown += 1
                wait = period - (time.monotonic() - last)
                if wait > 0 and (count is None or shown < count):
                    time.sleep(wait)
                last = time.monotonic()
        except KeyboardInterrupt:
            return 0
    return 0
