"""``shovel run``: the daemon (fixed-rate loop, Zenoh bus, MCAP log, sd_notify)."""

from __future__ import annotations

import argparse
import math


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run", help="run the daemon on a rig (default: the loopback rig)",
        description="Run the control daemon: the fixed-rate loop on the rig's driver, goals "
                    "and state over Zenoh, every cycle logged to an MCAP file. SIGTERM or "
                    "SIGINT stops it cleanly (outputs zero, log finalized).")
    p.add_argument("--config", metavar="PATH", help="rig file (default: config/rig.toml)")
    p.add_argument("--driver", choices=("loopback", "serial", "can", "canopen"),
                   help="driver back end (default: [driver] kind of the rig file)")
    p.add_argument("--log-dir", metavar="DIR",
                   help="folder for the MCAP logs (default: $LOGS_DIRECTORY, else [log] dir)")
    p.add_argument("--rig", metavar="NAME", help="rig name in the Zenoh keys (default: rig.name)")
    p.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint to listen on (repeatable; default: [bus] listen, "
                        "tcp/127.0.0.1:7447)")
    p.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint to connect to, e.g. a fleet's `shovel router` "
                        "(repeatable; default: [bus] connect, none)")
    p.add_argument("--sim-start", nargs="+", type=float, metavar="X",
                   help="loopback driver only: start the simulated rig at X Y (X Y Z with "
                        "three plane axes; field units) instead of the middle of its travel")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh JSON5 configuration (TLS, access control; docs/security.md); "
                        "its endpoints replace [bus] listen, --listen still overrides them")
    p.add_argument("--allow-fault-injection", action="store_true",
                   help="loopback driver only: serve shovel/R/sim, the fault injection of "
                        "tests (disconnect, stale, jump, stuck, solver); off by default, "
                        "anyone who may send a goal could use it (docs/security.md)")
    p.add_argument("--foxglove", metavar="ADDR",
                   help="the Foxglove WebSocket server's HOST:PORT, or 0 for none (default: "
                        "[viz] listen, 127.0.0.1:8765; docs/foxglove.md)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from shovel.config.errors import InvalidConfig
    from shovel.config.rig import load_config
    from shovel.daemon.daemon import Daemon, DaemonSettings
    from shovel.daemon.spawn import watch_parent_from_env

    if args.rig is not None and (not args.rig or any(c in args.rig for c in "/*?$# ")):
        raise InvalidConfig("--rig must be a plain name (no / * ? $ # or spaces)")
    cfg = load_config(args.config)
    settings = DaemonSettings.from_config(cfg, rig=args.rig, listen=args.listen,
                                          connect=args.connect,
                                          log_dir=args.log_dir, zenoh_file=args.zenoh_config,
                                          fault_injection=args.allow_fault_injection,
                                          foxglove=args.foxglove)
    if args.sim_start is not None and not all(math.isfinite(v) for v in args.sim_start):
        raise InvalidConfig("--sim-start needs finite numbers")
    watch_parent_from_env()   # started by DaemonProcess: stop when its process is gone
    return Daemon(cfg, settings, driver_kind=args.driver, sim_start=args.sim_start).run()
