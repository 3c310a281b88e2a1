"""The options every client command shares: ``--rig NAME`` and ``--connect ENDPOINT``."""

from __future__ import annotations

import argparse

DEFAULT_RIG = "rt100"
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def add_client_options(p: argparse.ArgumentParser, json_flag: bool = True) -> None:
    p.add_argument("--rig", metavar="NAME", default=DEFAULT_RIG,
                   help=f"rig name in the Zenoh keys (default: {DEFAULT_RIG})")
    p.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help=f"the daemon's Zenoh endpoint (repeatable; default: {DEFAULT_CONNECT})")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh JSON5 configuration (TLS, credentials; see docs/security.md); "
                        "--connect replaces its endpoints")
    if json_flag:
        p.add_argument("--json", action="store_true", help="print JSON")


def client(args: argparse.Namespace):
    """A :class:`~shovel.daemon.bus.BusClient` for the command's options."""
    from shovel.daemon.bus import BusClient

    if not args.rig or any(c in args.rig for c in "/*?$# "):
        from shovel.config.errors import InvalidConfig

        raise InvalidConfig("--rig must be a plain name (no / * ? $ # or spaces)")
    connect = args.connect or (None if args.zenoh_config else [DEFAULT_CONNECT])
    return BusClient(args.rig, connect, args.zenoh_config)
