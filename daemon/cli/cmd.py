"""``shovel cmd stop|hold|reset``: a lifecycle command to the daemon."""

from __future__ import annotations

import argparse

from shovel.daemon.cli.clientargs import add_client_options, client


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "cmd", help="send stop, hold or reset to the daemon",
        description="stop: outputs zero now (the route is abandoned); hold: hold the "
                    "current position; reset: leave a fault (the driver is re-opened) or a "
                    "stop, and hold.")
    p.add_argument("command", choices=("stop", "hold", "reset"))
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the reply (default 5)")
    add_client_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from shovel.config.errors import Rejected
    from shovel.daemon.jsonio import dumps

    with client(args) as c:
        reply = c.query("cmd", {"cmd": args.command}, timeout=args.timeout)
    if not reply.get("accepted"):
        raise Rejected(str(reply.get("reason", "rejected")), reply.get("error"), reply)
    if args.json:
        print(dumps({"ok": True, **reply}))
    else:
        print(f"{args.command}: {reply.get('reason', 'ok')} (mode {reply.get('mode', '?')})")
    return 0
