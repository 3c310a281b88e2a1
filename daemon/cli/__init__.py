"""The ``shovel`` command line.

Each subcommand lives in its own module ``shovel.daemon.cli.<name>`` with
``add_parser(subparsers)``; modules import only the standard library at the top and
their heavy dependencies (scipy, matplotlib, zenoh, piqp) inside the command, so a
command starts fast. Every :class:`~shovel.config.errors.ShovelError` becomes one
clear line on stderr (or the ``{"ok": false, ...}`` JSON with ``--json``) and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from shovel.daemon.jsonio import dumps

#: subcommand name → module; one line per command
COMMANDS: dict[str, str] = {
    "plan": "shovel.daemon.cli.plan",
    "run": "shovel.daemon.cli.run",
    "goal": "shovel.daemon.cli.goal",
    "watch": "shovel.daemon.cli.watch",
    "cmd": "shovel.daemon.cli.cmd",
    "jog": "shovel.daemon.cli.jog",
    "log": "shovel.daemon.cli.log",
    "ident": "shovel.daemon.cli.ident",
    "sim": "shovel.daemon.cli.sim",
    "study": "shovel.daemon.cli.study",
    "router": "shovel.daemon.cli.router",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="shovel",
        description="Optimal collision-free paths for a mining shovel's bucket (UMI RT100 rig).")
    # dest "subcommand": `shovel cmd` has an argument of its own named command
    sub = parser.add_subparsers(dest="subcommand", metavar="COMMAND")
    sub.required = True
    for module in COMMANDS.values():
        importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from shovel.daemon.realtime import single_threaded_math

    single_threaded_math()      # first: before any command imports numpy
    from shovel.config.errors import ShovelError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ShovelError as e:
        if getattr(args, "json", False):
            print(dumps(e.to_json()))
        else:
            print(f"shovel {args.subcommand}: {e.code}: {e.message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shovel {args.subcommand}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
