"""``shovel router``: a Zenoh router for a fleet of rigs (daemon/router.py, docs/daemon.md)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router", help="run a Zenoh router that rigs and their clients connect to (a fleet)",
        description="A Zenoh router (Zenoh's own, in router mode) for a fleet: rigs connect "
                    "to it ([bus] connect, or shovel run --connect) under their own names, "
                    "clients reach a rig by --rig NAME --connect ROUTER, and `shovel watch "
                    "--all` lists every rig alive. With --zenoh-config (a file like "
                    "config/zenoh/router-tls.json5): TLS, logins and an access-control list "
                    "of who may command which rig. SIGTERM or SIGINT stops it; the rigs keep "
                    "running and reconnect when it is back.")
    p.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447, or "
                        "those of --zenoh-config)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                   help="another router to connect to (repeatable; default none)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh JSON5 configuration in mode router (TLS, logins, ACL; "
                        "docs/security.md); --listen and --connect replace its endpoints")
    p.add_argument("--max-sessions", type=int, metavar="N",
                   help="sessions at once, without --zenoh-config (default 256; the file "
                        "sets its own: transport/unicast/max_sessions)")
    p.add_argument("--max-sessions-per-user", type=int, metavar="N",
                   help="sessions one user (client certificate CN, else client address) may "
                        "hold at once; 0 = no cap (default 16)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from shovel.config.errors import InvalidConfig
    from shovel.daemon.router import ROUTER_LIMITS, ROUTER_SESSIONS_PER_USER, Router, run_router
    from shovel.daemon.spawn import watch_parent_from_env

    limits = ROUTER_LIMITS
    if args.max_sessions is not None:
        if args.zenoh_config:
            raise InvalidConfig("--max-sessions is for the built-in configuration; set "
                                "transport/unicast/max_sessions in the --zenoh-config file")
        if args.max_sessions < 1:
            raise InvalidConfig("--max-sessions must be at least 1")
        limits = replace(limits, max_sessions=args.max_sessions)
    cap = ROUTER_SESSIONS_PER_USER if args.max_sessions_per_user is None \
        else args.max_sessions_per_user
    if cap < 0:
        raise InvalidConfig("--max-sessions-per-user must be 0 (no cap) or more")
    router = Router(args.listen, args.connect, args.zenoh_config, limits, cap)
    watch_parent_from_env()   # started by RouterProcess: stop when its process is gone
    return run_router(router)
