"""``shovel jog AXIS DISTANCE``: drive one axis by hand (the driver's manual drive)."""

from __future__ import annotations

import argparse
import math
import sys

from shovel.daemon.cli.clientargs import add_client_options, client


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "jog", help="drive one axis by hand a distance (bring an arm into its field)",
        description="Jog AXIS by DISTANCE (its engineering units, signed: deg, mm) with the "
                    "driver's manual drive, within --seconds. The daemon refuses a jog in "
                    "fault, before homing, while moving, past the soft end-stops or beyond "
                    "the jog limits ([driver] jog_max_counts, jog_max_time_s); stop ends "
                    "it. Then the daemon holds where the axis came to rest.")
    p.add_argument("axis")
    p.add_argument("distance", type=float)
    p.add_argument("--seconds", type=float, metavar="S",
                   help="at most this long (default the configured limit)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the reply (default 5)")
    p.add_argument("--wait", action="store_true", help="follow the jog until it ends")
    add_client_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from shovel.config.errors import InvalidConfig, Rejected
    from shovel.daemon.cli.cmd import JobWatch, follow_job
    from shovel.daemon.jsonio import dumps

    if not math.isfinite(args.distance) or args.distance == 0:
        raise InvalidConfig("DISTANCE must be a finite, non-zero number")
    request: dict = {"cmd": "jog", "axis": args.axis, "distance": args.distance}
    if args.seconds is not None:
        if not math.isfinite(args.seconds) or args.seconds <= 0:
            raise InvalidConfig("--seconds must be a positive number")
        request["seconds"] = args.seconds
    watch = JobWatch("jog")
    with client(args) as c:
        if args.wait:
            c.subscribe("state", watch.on_state)
        reply = c.query("cmd", request, timeout=args.timeout)
        if not reply.get("accepted"):
            raise Rejected(str(reply.get("reason", "rejected")), reply.get("error"), reply)
        if args.wait:
            if not args.json:
                print(f"jog: {reply.get('reason', 'ok')}", file=sys.stderr)
            s = follow_job(c, watch, 120.0, args.json)
            job = s.get("job") or {}
            reply = {**reply, "moved": job.get("moved"), "ended_by": job.get("ended_by"),
                     "axes": s.get("axes"), "mode": s.get("mode")}
    if args.json:
        print(dumps({"ok": True, **reply}))
    elif args.wait:
        print(f"jog {args.axis}: moved {reply.get('moved')} counts, ended by "
              f"{reply.get('ended_by')} (mode {reply.get('mode', '?')})")
    else:
        print(f"jog: {reply.get('reason', 'ok')} (mode {reply.get('mode', '?')})")
    return 0
